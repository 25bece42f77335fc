"""Voronoi cells as the dual of a Delaunay mesh, clipped exactly to a convex polygon.

``000_6d9cd82716772d5f.txt`` "Voronoi cell": $V_i = \\{q : \\|q - p_i\\| \\le \\|q - p\\|\\}$. For a
Delaunay triangulation, the cell of an interior site is the polygon of the circumcenters
of its incident triangles in counter-clockwise order; the cell of a hull site is that chain
closed by the two bisector rays of its hull edges. Each cell is then intersected with the
convex domain $\\Omega$, one half-plane at a time (Sutherland–Hodgman).

Static shapes: every cell is a polygon with a fixed number of vertex slots, padded by
repeating its last vertex (zero-length edges change no integral). A vertex whose degree
exceeds `max_degree` cannot be represented; it is flagged in `VoronoiCells.overflow` and the
energies refuse such a mesh (`eqx.error_if`) instead of returning a wrong value.

The construction assumes the mesh is Delaunay (flip first): on a non-Delaunay mesh the
circumcenter chain is not the Voronoi cell.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._geometry import circumcenters
from ._mesh import Mesh
from ._quadrature import triangle_quadrature


class VoronoiCells(eqx.Module):
    """Clipped Voronoi cells of all sites, as padded polygons.

    **Fields:**

    - `polygons`: `(n_points, n_slots, 2)` counter-clockwise vertices, padded by repeating
      the last one.
    - `degree`: `(n_points,)` number of incident triangles of each site.
    - `overflow`: `(n_points,)` sites whose degree exceeded `max_degree` (their polygon is
      truncated and must not be used).
    """

    polygons: Float[Array, "n_points n_slots 2"]
    degree: Int[Array, " n_points"]
    overflow: Bool[Array, " n_points"]


def halfplanes(domain) -> Float[Array, "n_edges 2 2"]:
    """The edges `(a, b)` of a convex polygon, counter-clockwise: $\\Omega$ is left of each.

    **Raises:** `ValueError` when the domain is not convex.
    """
    if not domain.is_convex:
        raise ValueError(
            "`domain` is not convex: clipped Voronoi cells (all sites free) need a convex "
            "domain; use the interior-cells (mesh-smoothing) CVT on non-convex domains."
        )
    v = np.asarray(domain.vertices, dtype=np.float64)
    return jnp.asarray(np.stack([v, np.roll(v, -1, axis=0)], axis=1))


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
    v = tri.reshape(-1)
    t = jnp.repeat(jnp.arange(T, dtype=jnp.int32), 3)
    k = jnp.tile(jnp.arange(3, dtype=jnp.int32), T)
    cen = jnp.mean(pts[tri], axis=1)
    d = cen[t] - pts[v]
    theta = jnp.arctan2(d[:, 1], d[:, 0])
    first = nbr[t, (k + 2) % 3] < 0  # no clockwise predecessor: the ring starts here
    ref = jnp.full(N, -jnp.pi, dtype=pts.dtype).at[jnp.where(first, v, N)].set(theta, mode="drop")
    key = jnp.mod(theta - ref[v], 2 * jnp.pi)
    key = jnp.where(first, -1.0, key)  # exactly first even after rounding
    order = jnp.lexsort((key, v))
    degree = jnp.zeros(N, dtype=jnp.int32).at[v].add(1)
    start = jnp.cumsum(degree) - degree
    vs = v[order]
    rank = jnp.arange(3 * T, dtype=jnp.int32) - start[vs]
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
        return VoronoiCells(polygons=polys, degree=degree, overflow=overflow)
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
    far = 4.0 * (
        jnp.linalg.norm(span) + jnp.max(jnp.abs(pts - jnp.mean(pts, axis=0, keepdims=True)))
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
    return VoronoiCells(polygons=polys, degree=degree, overflow=overflow)


def cell_moments(cells: VoronoiCells, sites: Float[Array, "n_points 2"], rho, degree: int = 4):
    """Mass $m_i = \\int_{V_i} \\rho$, first moment $\\int_{V_i} x\\rho$ and the CVT term
    $\\int_{V_i} \\rho\\|x - p_i\\|^2$ of every cell, by quadrature on the fan of triangles
    $(p_i, v_k, v_{k+1})$ (signed areas, so the fan is exact for any simple polygon).

    **Returns:** `(mass (N,), first_moment (N, 2), energy (N,))`.
    """
    bary, w = triangle_quadrature(degree)
    poly = cells.polygons
    nxt = jnp.roll(poly, -1, axis=1)
    p0 = sites[:, None, :]
    e1 = poly - p0
    e2 = nxt - p0
    area = 0.5 * (e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0])  # (N, S)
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
