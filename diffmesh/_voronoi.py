"""Voronoi cells as the dual of a Delaunay mesh, clipped exactly to a convex polygon.

``000_6d9cd82716772d5f.txt`` "Voronoi cell": $V_i = \\{q : \\|q - p_i\\| \\le \\|q - p\\|\\}$. For a
Delaunay triangulation, the cell of an interior site is the polygon of the circumcenters
of its incident triangles in counter-clockwise order; the cell of a hull site is that chain
closed by the two bisector rays of its hull edges. Each cell is then intersected with the
convex domain $\\Omega$, one half-plane at a time (Sutherland–Hodgman).

Static shapes: every cell is a polygon with a fixed number of vertex slots, padded by
repeating its last vertex (zero-length edges change no integral). A vertex whose degree
exceeds `max_degree` cannot be represented; it is flagged in `VoronoiCells.overflow` and the
energies refuse such a mesh instead of returning a wrong value: a `ValueError` before
compiling when the connectivity is concrete (`CVTEnergy._host_checked`, which keeps host
callbacks out of the program, so the persistent cache can hold it), `eqx.error_if` inside
a program whose triangles are traced.

The construction assumes the mesh is Delaunay (flip first): on a non-Delaunay mesh the
circumcenter chain is not the Voronoi cell.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._fast import compact_indices, corner_xy, scatter_columns
from ._geometry import circumcenters, cross2
from ._mesh import _NEXT, _PREV, Mesh, is_padding
from ._quadrature import triangle_quadrature


class VoronoiCells(eqx.Module):
    """Clipped Voronoi cells of all sites, as padded polygons.

    **Fields:**

    - `polygons`: `(n_points, n_slots, 2)` counter-clockwise vertices, padded by repeating
      the last one.
    - `vertex_degree`: `(n_points,)` number of incident triangles of each site.
    - `overflow`: `(n_points,)` sites whose degree exceeded `max_degree` (their polygon is
      truncated and must not be used).
    """

    polygons: Float[Array, "n_points n_slots 2"]
    vertex_degree: Int[Array, " n_points"]
    overflow: Bool[Array, " n_points"]


def halfplanes(domain) -> Float[Array, "n_edges 2 2"]:
    """The edges `(a, b)` of a convex polygon, counter-clockwise: $\\Omega$ is left of each.

    **Raises:** `ValueError` when the domain is not convex.
    """
    if not domain.is_convex:
        raise ValueError(
            "`domain` is not convex: clipped Voronoi cells (all sites free) need a convex "
            "domain; a non-convex domain uses `polygon_clip` (cells cut by its boundary)."
        )
    v = np.asarray(domain.vertices, dtype=np.float64)
    return jnp.asarray(np.stack([v, np.roll(v, -1, axis=0)], axis=1))


class PolygonClip(eqx.Module):
    """A polygonal $\\Omega$ of any shape (holes allowed) as the fan algorithm clips to it:
    a convex partition and the boundary.

    $\\mathbf 1_{K \\cap \\Omega} = \\sum_j \\mathbf 1_{K \\cap \\Omega_j}$ for the triangles
    $\\Omega_j$ of a triangulation of $\\Omega$ (disjoint interiors), and each $K \\cap
    \\Omega_j$ is a convex clip, so a fan piece is clipped exactly to a non-convex domain.

    **Fields:**

    - `parts`: `(n_parts, 3, 2, 2)` the edges of each triangle of $\\Omega$ (counter-clockwise,
      $\\Omega_j$ on their left), as `halfplanes` gives them for a convex domain.
    - `segments`: `(n_segments, 2, 2)` the boundary segments of $\\Omega$.
    - `corners`: `(n_corners, 2)` the vertices of $\\Omega$.
    """

    parts: Float[Array, "n_parts 3 2 2"]
    segments: Float[Array, "n_segments 2 2"]
    corners: Float[Array, "n_corners 2"]


def polygon_clip(domain) -> PolygonClip:
    """`PolygonClip` of a `Polygon`: its constrained triangulation by Shewchuk's Triangle
    (no added points) as the convex parts."""
    from ._initial import _triangulate, boundary_points

    verts, segs = boundary_points(domain, np.inf)  # the loops' own vertices and segments
    pts, tri = _triangulate(domain, verts, segs, "pQ")
    if pts.shape[0] != verts.shape[0]:  # pragma: no cover - "p" without "q"/"a" adds none
        raise ValueError("triangulating `domain` added points; its boundary self-touches.")
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    ccw = cross2(b - a, c - a) > 0
    b, c = np.where(ccw[:, None], b, c), np.where(ccw[:, None], c, b)
    parts = np.stack([np.stack([a, b], 1), np.stack([b, c], 1), np.stack([c, a], 1)], 1)
    return PolygonClip(
        parts=jnp.asarray(parts),
        segments=jnp.asarray(domain.segments()),
        corners=jnp.asarray(np.concatenate(domain.loops)),
    )


def vertex_rings(mesh: Mesh, max_degree: int):
    """Incident triangles of every vertex in counter-clockwise order, `(n_points, max_degree)`.

    For a boundary vertex the ring starts at the triangle that holds its outgoing boundary
    edge. Built by one sort of all corners by (vertex, angle of the triangle's centroid
    seen from the vertex); no loop over vertices.

    **Returns:** `(ring, degree, start_open)`: ring triangle ids (`-1` padding), the
    degree, and whether the vertex is on the boundary (its ring is open).
    """
    tri = mesh.triangles
    nbr = mesh.neighbors
    pts = mesh.points
    T = tri.shape[0]
    N = pts.shape[0]
    t = jnp.repeat(jnp.arange(T, dtype=jnp.int32), 3)
    k = jnp.tile(jnp.arange(3, dtype=jnp.int32), T)
    # the corners of padding rows (`pad_mesh`) belong to no vertex: vertex N sorts them
    # last and every scatter below drops them
    real = ~jnp.repeat(is_padding(tri), 3)
    v_pts = tri.reshape(-1)
    v = jnp.where(real, v_pts, N)
    cen = jnp.mean(pts[tri], axis=1)
    d = cen[t] - pts[v_pts]
    theta = jnp.arctan2(d[:, 1], d[:, 0])
    first = (nbr[t, (k + 2) % 3] < 0) & real  # no clockwise predecessor: the ring starts here
    ref = jnp.full(N, -jnp.pi, dtype=pts.dtype).at[jnp.where(first, v, N)].set(theta, mode="drop")
    key = jnp.mod(theta - ref[v], 2 * jnp.pi)
    key = jnp.where(first, -1.0, key)  # exactly first even after rounding
    order = jnp.lexsort((key, v))
    degree = jnp.zeros(N, dtype=jnp.int32).at[v].add(1, mode="drop")
    start = jnp.cumsum(degree) - degree
    vs = v[order]
    rank = jnp.arange(3 * T, dtype=jnp.int32) - start.at[vs].get(mode="fill", fill_value=0)
    ring = jnp.full((N, max_degree), -1, dtype=jnp.int32)
    ring = ring.at[vs, jnp.where(rank < max_degree, rank, max_degree)].set(t[order], mode="drop")
    is_open = jnp.zeros(N, dtype=bool).at[jnp.where(first, v, N)].set(True, mode="drop")
    return ring, degree, is_open


def _clip(poly, a, b):
    """Sutherland–Hodgman: the part of polygon `poly (M, 2)` left of the line a -> b."""
    M = poly.shape[0]
    nxt = jnp.roll(poly, -1, axis=0)
    e = b - a

    def side(x):
        return e[0] * (x[..., 1] - a[1]) - e[1] * (x[..., 0] - a[0])

    s0 = side(poly)
    s1 = side(nxt)
    in0 = s0 >= 0
    in1 = s1 >= 0
    cross = in0 != in1
    tpar = s0 / jnp.where(cross, s0 - s1, 1.0)
    inter = poly + tpar[:, None] * (nxt - poly)
    vals = jnp.stack([poly, inter], axis=1).reshape(2 * M, 2)
    keep = jnp.stack([in0, cross], axis=1).reshape(2 * M)
    pos = jnp.cumsum(keep) - 1
    n = pos[-1] + 1
    out = jnp.zeros((M + 1, 2), poly.dtype).at[jnp.where(keep, pos, M + 1)].set(vals, mode="drop")
    last = out[jnp.maximum(n - 1, 0)]
    slot = jnp.arange(M + 1)
    return jnp.where((slot < n)[:, None], out, last[None, :])


def voronoi_cells(
    mesh: Mesh, edges: Float[Array, "n_edges 2 2"] | None, max_degree: int = 16
) -> VoronoiCells:
    """The Voronoi cells of the mesh vertices, clipped to the convex polygon `edges`.

    **Arguments:**

    - `mesh`: a Delaunay `Mesh` of the sites.
    - `edges`: `halfplanes(domain)` of a convex domain, or `None` for unclipped cells of
      interior sites (the mesh-smoothing variant; hull sites then get empty cells).
    - `max_degree`: static ring capacity.
    """
    pts = mesh.points
    ring, degree, is_open = vertex_rings(mesh, max_degree)
    cc = circumcenters(pts, mesh.triangles)
    valid = ring >= 0
    chain = cc[jnp.maximum(ring, 0)]  # (N, D, 2)
    n_valid = jnp.minimum(degree, max_degree)
    last = jnp.take_along_axis(chain, jnp.maximum(n_valid - 1, 0)[:, None, None], axis=1)
    chain = jnp.where(valid[..., None], chain, last)
    overflow = degree > max_degree
    if edges is None:
        # Interior cells only; hull sites collapse to their own position (zero area).
        polys = jnp.where(is_open[:, None, None], pts[:, None, :], chain)
        return VoronoiCells(polygons=polys, vertex_degree=degree, overflow=overflow)
    # Hull sites: close the chain with points far out along the two bisector rays.
    tri = mesh.triangles
    t_first = ring[:, 0]
    t_last = jnp.take_along_axis(ring, jnp.maximum(n_valid - 1, 0)[:, None], axis=1)[:, 0]
    idx = jnp.arange(pts.shape[0], dtype=tri.dtype)

    def other_vertex(t, offset):
        row = tri[jnp.maximum(t, 0)]
        kk = jnp.argmax(row == idx[:, None], axis=1)
        return row[jnp.arange(row.shape[0]), (kk + offset) % 3]

    a = pts[other_vertex(t_first, 1)]  # outgoing boundary edge v -> a
    b = pts[other_vertex(t_last, 2)]  # incoming boundary edge b -> v
    span = jnp.max(edges.reshape(-1, 2), axis=0) - jnp.min(edges.reshape(-1, 2), axis=0)
    # no gradient: the clipped cell does not depend on how far out the rays' ends lie.
    # Differentiated, the max's ties (a whole side of hull sites at one |x - mean|) are
    # found by comparing a recomputed operand with the max; a compiler that fuses the
    # recomputation differently (XLA CPU at optimisation level 0) finds none, and the
    # tie count 0 made 0/0 = NaN in every hull site's gradient row
    far = jax.lax.stop_gradient(
        4.0 * (jnp.linalg.norm(span) + jnp.max(jnp.abs(pts - jnp.mean(pts, axis=0, keepdims=True))))
    )
    d1 = a - pts
    n1 = jnp.stack([d1[:, 1], -d1[:, 0]], axis=1)
    d2 = pts - b
    n2 = jnp.stack([d2[:, 1], -d2[:, 0]], axis=1)

    def unit(x):
        return x / jnp.maximum(jnp.linalg.norm(x, axis=1, keepdims=True), 1e-300)

    f1 = chain[:, 0] + far * unit(n1)
    f2 = last[:, 0] + far * unit(n2)
    open_poly = jnp.concatenate([f1[:, None], chain, f2[:, None]], axis=1)
    closed_poly = jnp.concatenate([chain, last, last], axis=1)
    polys = jnp.where(is_open[:, None, None], open_poly, closed_poly)
    for e in range(edges.shape[0]):  # the domain's few edges; every cell at once
        polys = jax.vmap(_clip, in_axes=(0, None, None))(polys, edges[e, 0], edges[e, 1])
    return VoronoiCells(polygons=polys, vertex_degree=degree, overflow=overflow)


def cell_moments(cells: VoronoiCells, sites: Float[Array, "n_points 2"], rho, quad_degree: int = 4):
    """Mass $m_i = \\int_{V_i} \\rho$, first moment $\\int_{V_i} x\\rho$ and the CVT term
    $\\int_{V_i} \\rho\\|x - p_i\\|^2$ of every cell, by quadrature on the fan of triangles
    $(p_i, v_k, v_{k+1})$ (signed areas, so the fan is exact for any simple polygon).

    **Returns:** `(mass (N,), first_moment (N, 2), energy (N,))`.
    """
    bary, w = triangle_quadrature(quad_degree, sites.dtype)
    poly = cells.polygons
    nxt = jnp.roll(poly, -1, axis=1)
    p0 = sites[:, None, :]
    e1 = poly - p0
    e2 = nxt - p0
    area = 0.5 * cross2(e1, e2)  # (N, S)
    # quadrature points x = p0 + l1 e1 + l2 e2
    x = (
        p0[:, :, None, :]
        + bary[None, None, :, 1:2] * e1[:, :, None, :]
        + bary[None, None, :, 2:3] * e2[:, :, None, :]
    )
    r = rho(x)  # (N, S, Q)
    wa = area[..., None] * w[None, None, :]
    mass = jnp.sum(wa * r, axis=(1, 2))
    first = jnp.sum((wa * r)[..., None] * x, axis=(1, 2))
    dx = x - p0[:, :, None, :]
    energy = jnp.sum(wa * r * jnp.sum(dx * dx, axis=-1), axis=(1, 2))
    return mass, first, energy


# --------------------------------------------------------------------------------------
# Cell moments without cells: the signed fan of each triangle (the fast path)
# --------------------------------------------------------------------------------------


SMALL_MESH = 8192
"""Triangle count up to which `fan_moments` compiles one clipping buffer, not two."""


def default_clip_capacity(n_triangles: int) -> int:
    """Static number of triangles whose circumcenter may leave $\\Omega$ (see
    `fan_moments`): $\\max(256, 12\\lceil\\sqrt{T}\\rceil)$, about four per boundary edge of
    a uniform mesh of the square, capped at $T$."""
    return int(min(n_triangles, max(256, 12 * int(np.ceil(np.sqrt(n_triangles))))))


def _triangle_moments(a, b, c, rho, quad_degree):
    """Signed $\\int \\rho$, $\\int \\rho (x - a)$, $\\int \\rho \\|x - a\\|^2$ over triangles
    `(a, b, c)`, each given as an `(x, y)` pair of same-shape arrays (separate
    coordinates keep XLA's CPU loops vectorised). Closed form for `rho=None` (uniform 1).

    **Returns:** `(mass, (first_x, first_y), second)`.
    """
    e1x, e1y = b[0] - a[0], b[1] - a[1]
    e2x, e2y = c[0] - a[0], c[1] - a[1]
    area = 0.5 * (e1x * e2y - e1y * e2x)
    if rho is None:
        third = area / 3.0
        second = (area / 6.0) * (
            e1x * e1x + e1y * e1y + e2x * e2x + e2y * e2y + e1x * e2x + e1y * e2y
        )
        return area, (third * (e1x + e2x), third * (e1y + e2y)), second
    bary, w = triangle_quadrature(quad_degree, e1x.dtype)
    lead = (1,) * e1x.ndim
    l1, l2, w = (
        bary[:, 1].reshape(lead + (-1,)),
        bary[:, 2].reshape(lead + (-1,)),
        w.reshape(lead + (-1,)),
    )
    dx = e1x[..., None] * l1 + e2x[..., None] * l2  # (..., Q)
    dy = e1y[..., None] * l1 + e2y[..., None] * l2
    x = jnp.stack([a[0][..., None] + dx, a[1][..., None] + dy], axis=-1)
    wr = (area[..., None] * w) * rho(x)
    return (
        jnp.sum(wr, axis=-1),
        (jnp.sum(wr * dx, axis=-1), jnp.sum(wr * dy, axis=-1)),
        jnp.sum(wr * (dx * dx + dy * dy), axis=-1),
    )


CLIP_SIDE_TOL = 1e-12
"""Edge lengths outside a half-plane within which a point counts as inside it
(`_clip_segments`, and its host mirror in `_host_lloyd`)."""


def _clip_segments(ux, uy, wx, wy, a, b, slot: int | None = None):
    """Clip closed chains of segments `(u -> w)` (one chain per row of the leading axes,
    segments on the last axis) to the half-plane left of the line `a -> b`.

    A chain bounding a convex polygon (of either orientation) leaves the half-plane at
    most once and re-enters at most once, so the clipped chain is every segment cut to
    the half-plane (segments wholly outside collapse to a point) plus one closing
    segment from the exit point to the entry point. No compaction and no scatter (the
    Sutherland-Hodgman `_clip` needs both); fan integrals over the chain are unchanged
    by its degenerate segments. Returns the chains with one more segment each, or, with
    `slot`, the chains of the same length with the closing segment in that slot (which
    must hold a degenerate segment).
    """
    ex, ey = b[0] - a[0], b[1] - a[1]
    su = ex * (uy - a[1]) - ey * (ux - a[0])
    sw = ex * (wy - a[1]) - ey * (wx - a[0])
    # a point within CLIP_SIDE_TOL edge lengths outside counts as inside. A boundary vertex's
    # side is +-1e-17 and is computed twice, as the end of one segment and the start of
    # the next; when the two are fused differently (XLA CPU at optimisation level 0) the
    # exact `>= 0` split them, the chain left the half-plane without re-entering, and
    # a cell lost mass (a hexagon: 8.6e-5 of one vertex's 9.2e-4)
    tol = CLIP_SIDE_TOL * (ex * ex + ey * ey)
    uin, win = su >= -tol, sw >= -tol
    crosses = uin != win
    t = su / jnp.where(crosses, su - sw, 1.0)
    hx, hy = ux + t * (wx - ux), uy + t * (wy - uy)
    nux = jnp.where(uin, ux, jnp.where(win, hx, ux))
    nuy = jnp.where(uin, uy, jnp.where(win, hy, uy))
    nwx = jnp.where(win, wx, jnp.where(uin, hx, ux))
    nwy = jnp.where(win, wy, jnp.where(uin, hy, uy))
    leave, enter = uin & ~win, ~uin & win
    zero = jnp.zeros_like(hx)
    close = (
        jnp.sum(jnp.where(leave, hx, zero), -1, keepdims=True),
        jnp.sum(jnp.where(leave, hy, zero), -1, keepdims=True),
        jnp.sum(jnp.where(enter, hx, zero), -1, keepdims=True),
        jnp.sum(jnp.where(enter, hy, zero), -1, keepdims=True),
    )
    has = jnp.any(leave, axis=-1, keepdims=True)
    # no crossing: a degenerate closing segment at the chain's first point
    cx0 = jnp.where(has, close[0], ux[..., :1])
    cy0 = jnp.where(has, close[1], uy[..., :1])
    cx1 = jnp.where(has, close[2], ux[..., :1])
    cy1 = jnp.where(has, close[3], uy[..., :1])
    if slot is None:
        cat = jnp.concatenate
        return (
            cat([nux, cx0], -1),
            cat([nuy, cy0], -1),
            cat([nwx, cx1], -1),
            cat([nwy, cy1], -1),
        )
    # a fixed-length chain: the closing segment overwrites the spare (degenerate) `slot`
    return tuple(
        v.at[..., slot : slot + 1].set(c)
        for v, c in zip((nux, nuy, nwx, nwy), (cx0, cy0, cx1, cy1), strict=True)
    )


def fan_moments(
    points: Float[Array, "n_points 2"],
    triangles: Int[Array, "n_triangles 3"],
    rho,
    edges: Float[Array, "n_edges 2 2"] | PolygonClip | None,
    quad_degree: int = 4,
    capacity: int | None = None,
):
    """Moments of every Voronoi cell (clipped to $\\Omega$) as sums over triangles, with no
    cell polygon and no ring ordering.

    ``000_6d9cd82716772d5f.txt`` "Voronoi cell", dual of the Delaunay triangulation. In a
    triangle $(p_i, p_j, p_k)$ with circumcenter $c$ and edge midpoints $m_{ij}, m_{ik}$, the
    part attributed to $p_i$ is the signed quadrilateral $(p_i, m_{ij}, c, m_{ik})$. The
    midpoint $m_{ij}$ lies on the bisector of $p_ip_j$ with the circumcenters of both
    triangles of that edge, so summed over the triangles around $p_i$ the midpoints cancel
    and the signed fan is exactly the circumcenter polygon of the cell; for a hull site it
    is the cell cut by its two hull edges. Hence, for any $\\Omega$ contained in the hull of
    the sites (the mesh covers $\\Omega$),
    $\\mathbf 1_{V_i \\cap \\Omega} = \\sum_\\tau \\pm \\mathbf 1_{\\text{piece} \\cap \\Omega}$.
    A piece lies in a convex $\\Omega$ unless its circumcenter does not, so only triangles
    whose circumcenter is outside $\\Omega$ are clipped (`_clip_segments`), at most
    `capacity` of them, compacted; the rest use the closed form (uniform $\\rho$) or
    quadrature of `quad_degree` on each piece. Everything is differentiable.

    **Arguments:**

    - `points`, `triangles`: a Delaunay mesh covering $\\Omega$.
    - `rho`: an `AbstractDensity`, or `None` for $\\rho = 1$ (closed form).
    - `edges`: `halfplanes(domain)`; or `polygon_clip(domain)` for any polygon (the
      pieces of the triangles `_leaves_polygon` flags are clipped to each convex part of
      $\\Omega$ and summed: every cell cut by $\\partial\\Omega$, hull sites' included);
      or `None` for no clipping.
    - `capacity`: static bound on the number of clipped triangles (default
      `default_clip_capacity(T)`).

    **Returns:** `(mass (N,), first (N, 2), second (N,), n_clipped)` with
    $\\int_{V_i\\cap\\Omega}\\rho$, $\\int \\rho (x - p_i)$, $\\int \\rho\\|x - p_i\\|^2$ and the
    number of triangles that needed clipping (more than `capacity` means the moments are
    wrong; `CVTEnergy` refuses them).
    """
    N = points.shape[0]
    T = triangles.shape[0]
    # one (T,) array per corner coordinate: XLA's CPU loops vectorise over triangles
    # (a (3, T) layout with rolls across corners fused into loops that did not)
    xs, ys = corner_xy(points, triangles)
    e1x, e1y, e2x, e2y = xs[1] - xs[0], ys[1] - ys[0], xs[2] - xs[0], ys[2] - ys[0]
    l1 = e1x * e1x + e1y * e1y
    l2 = e2x * e2x + e2y * e2y
    two_cross = 2.0 * (e1x * e2y - e1y * e2x)
    # a padding row (v, v, v) (`pad_mesh`): its circumcenter is taken at v, not 0/0, so
    # its six pieces are the point v and add exact zeros (and zero gradients)
    pad = is_padding(triangles)
    two_cross = jnp.where(pad, 1.0, two_cross)
    ccx = xs[0] + (e2y * l1 - e1y * l2) / two_cross  # circumcenter, as in `circumcenters`
    ccy = ys[0] + (e1x * l2 - e2x * l1) / two_cross
    outside = None
    if isinstance(edges, PolygonClip):
        outside = _leaves_polygon(xs, ys, ccx, ccy, edges) & ~pad
    elif edges is not None:
        a_e = edges[:, 0]
        d_e = edges[:, 1] - edges[:, 0]
        for k in range(edges.shape[0]):
            side = d_e[k, 0] * (ccy - a_e[k, 1]) - d_e[k, 1] * (ccx - a_e[k, 0])
            outside = side < 0 if outside is None else outside | (side < 0)
        outside = outside & ~pad
    cols = [[], [], [], []]  # mass, first x, first y, second; one (T,) array per corner
    for k in range(3):
        p = (xs[k], ys[k])
        nxt = (0.5 * (xs[k] + xs[(k + 1) % 3]), 0.5 * (ys[k] + ys[(k + 1) % 3]))
        prv = (0.5 * (xs[k] + xs[(k + 2) % 3]), 0.5 * (ys[k] + ys[(k + 2) % 3]))
        # two pieces per corner: (p, m_next, c) and (p, c, m_prev)
        m1, (f1x, f1y), s1 = _triangle_moments(p, nxt, (ccx, ccy), rho, quad_degree)
        m2, (f2x, f2y), s2 = _triangle_moments(p, (ccx, ccy), prv, rho, quad_degree)
        for col, v in zip(cols, (m1 + m2, f1x + f2x, f1y + f2y, s1 + s2), strict=True):
            # clipped triangles contribute through the compacted pass below instead
            col.append(v if outside is None else jnp.where(outside, 0.0, v))
    out = scatter_columns(cols, triangles, N)
    n_clipped = jnp.int32(0)
    if edges is not None:
        polygon = isinstance(edges, PolygonClip)
        # convex: one region, its half-planes; any polygon: the convex parts, summed
        regions = edges.parts if polygon else edges[None]
        K = default_clip_capacity(T) if capacity is None else min(int(capacity), T)
        n_clipped = jnp.sum(outside, dtype=jnp.int32)

        # about 0.35 sqrt(T) triangles are clipped in a uniform mesh of a square: chunks
        # of sqrt(T) (one serves nearly every call) up to the capacity, one compiled
        # body. A second buffer of the full capacity behind a `lax.cond` doubled the
        # clipping's compile time (1.2 s more per copy at T = 4e4). Below SMALL_MESH
        # triangles one buffer of the capacity
        size = K if T <= SMALL_MESH else min(K, max(64, int(np.ceil(np.sqrt(T)))))
        n_chunks = -(-K // size)

        # rematerialised under reverse-mode autodiff: a `lax.cond`'s linearisation keeps
        # (zero-filled) residuals of the branch not taken, and those of the clipping are
        # many arrays of the buffer's size
        @jax.checkpoint
        def chunk(offset):
            idx, used, _ = compact_indices(outside, size, offset=offset)
            return _clipped_moments(
                xs, ys, ccx, ccy, idx, used, triangles, regions, rho, quad_degree
            )

        if n_chunks == 1:
            kv, owner = chunk(jnp.int32(0))
        else:

            def body(_, j):
                offset = j * size
                skip = lambda offset: (  # noqa: E731
                    jnp.zeros((3, size, 4), xs[0].dtype),
                    jnp.zeros((3, size), triangles.dtype),
                )
                return None, jax.lax.cond(offset < jnp.minimum(n_clipped, K), chunk, skip, offset)

            _, (kv, owner) = jax.lax.scan(body, None, jnp.arange(n_chunks, dtype=jnp.int32))
        out = out.at[owner.reshape(-1)].add(kv.reshape(-1, 4))
    return out[:, 0], out[:, 1:3], out[:, 3], n_clipped


def _orient(px, py, qx, qy, rx, ry):
    return (qx - px) * (ry - py) - (qy - py) * (rx - px)


def _leaves_polygon(xs, ys, ccx, ccy, clip: PolygonClip):
    """Triangles whose fan pieces may leave the polygon $\\Omega$ (`(T,)` bool).

    The pieces of a triangle $\\tau$ lie in $K = \\tau \\cup \\bigcup_k (c, p_k, p_{k+1})$,
    and $\\tau \\subset \\bar\\Omega$. If $c \\in \\bar\\Omega$ and $K \\not\\subset
    \\bar\\Omega$, then $\\partial\\Omega$ meets the interior of some $(c, p_k, p_{k+1})$: a
    corner of $\\Omega$ is inside it, or a boundary segment crosses one of its sides
    $(c, p_k)$ (it cannot cross a mesh edge). So: $c$ outside every part, or a proper
    crossing, or a corner strictly inside. Degenerate contacts are not flagged; they
    leave pieces of zero area outside.
    """
    a = clip.parts[None, :, :, 0]  # (1, P, 3, 2)
    d = clip.parts[None, :, :, 1] - a
    side = d[..., 0] * (ccy[:, None, None] - a[..., 1]) - d[..., 1] * (
        ccx[:, None, None] - a[..., 0]
    )
    flag = ~jnp.any(jnp.all(side >= 0, axis=-1), axis=-1)
    # (1, E) rows against (T, 1) columns
    ax, ay = clip.segments[None, :, 0, 0], clip.segments[None, :, 0, 1]
    bx, by = clip.segments[None, :, 1, 0], clip.segments[None, :, 1, 1]
    vx, vy = clip.corners[None, :, 0], clip.corners[None, :, 1]
    cx, cy = ccx[:, None], ccy[:, None]
    for k in range(3):
        px, py = xs[k][:, None], ys[k][:, None]
        qx, qy = xs[(k + 1) % 3][:, None], ys[(k + 1) % 3][:, None]
        o1 = _orient(cx, cy, px, py, ax, ay)
        o2 = _orient(cx, cy, px, py, bx, by)
        o3 = _orient(ax, ay, bx, by, cx, cy)
        o4 = _orient(ax, ay, bx, by, px, py)
        flag = flag | jnp.any((o1 * o2 < 0) & (o3 * o4 < 0), axis=-1)
        s1 = _orient(cx, cy, px, py, vx, vy)
        s2 = _orient(px, py, qx, qy, vx, vy)
        s3 = _orient(qx, qy, cx, cy, vx, vy)
        inside = ((s1 > 0) & (s2 > 0) & (s3 > 0)) | ((s1 < 0) & (s2 < 0) & (s3 < 0))
        flag = flag | jnp.any(inside, axis=-1)
    return flag


def _clipped_moments(xs, ys, ccx, ccy, idx, used, triangles, regions, rho, quad_degree):
    """The fan moments of the triangles `idx` (`used` marks the real entries; the others
    add zeros), their pieces clipped to each convex region of `regions`
    `(R, n_edges, 2, 2)` and summed over the regions (whose interiors are disjoint).

    **Returns:** `(moments (3, size, 4), owner (3, size))`: per corner of each triangle,
    the mass, first moments and second moment of its vertex's pieces, and that vertex.
    """
    T = triangles.shape[0]
    safe = jnp.minimum(idx, T - 1)
    X = jnp.stack([x[safe] for x in xs])  # (3, size)
    Y = jnp.stack([y[safe] for y in ys])
    cx, cy = jnp.broadcast_to(ccx[safe], X.shape), jnp.broadcast_to(ccy[safe], X.shape)
    nx, ny = 0.5 * (X + X[_NEXT]), 0.5 * (Y + Y[_NEXT])
    qx, qy = 0.5 * (X + X[_PREV]), 0.5 * (Y + Y[_PREV])
    # the 2 pieces of every corner as closed chains of 3 segments, (3, size, 2, 3)
    vx = jnp.stack([jnp.stack([X, nx, cx], -1), jnp.stack([X, cx, qx], -1)], 2)
    vy = jnp.stack([jnp.stack([Y, ny, cy], -1), jnp.stack([Y, cy, qy], -1)], 2)
    seg0 = (vx, vy, jnp.roll(vx, -1, axis=-1), jnp.roll(vy, -1, axis=-1))
    ax = jnp.broadcast_to(X[:, :, None, None], vx.shape[:-1] + (1,))
    ay = jnp.broadcast_to(Y[:, :, None, None], vx.shape[:-1] + (1,))

    def region_moments(seg, edges, fixed):
        n = seg[0].shape[-1] - edges.shape[0]
        for e in range(edges.shape[0]):
            seg = _clip_segments(*seg, edges[e, 0], edges[e, 1], n + e if fixed else None)
        ux, uy, wx, wy = seg
        km, (kfx, kfy), ks = _triangle_moments((ax, ay), (ux, uy), (wx, wy), rho, quad_degree)
        return jnp.stack([km, kfx, kfy, ks], axis=-1).sum(axis=(2, 3))  # (3, size, 4)

    if regions.shape[0] == 1:
        kv = region_moments(seg0, regions[0], fixed=False)
    else:
        # many parts: one compiled body scanned over them (unrolled, compile time grew
        # with the parts), on chains with spare degenerate slots for the closing segments
        n_spare = regions.shape[1]

        def spare(v):  # degenerate segments at the chain's first point
            return jnp.broadcast_to(v[..., :1], v.shape[:-1] + (n_spare,))

        seg_fixed = tuple(
            jnp.concatenate([s, spare(v)], -1) for s, v in zip(seg0, (vx, vy, vx, vy), strict=True)
        )

        def body(acc, edges):
            return acc + region_moments(seg_fixed, edges, fixed=True), None

        kv, _ = jax.lax.scan(body, jnp.zeros(X.shape + (4,), X.dtype), regions)
    kv = jnp.where(used[None, :, None], kv, 0.0)
    return kv, triangles[safe].T
