"""Lloyd's iteration on the host (NumPy and Triangle): the coarse level of
`generate_mesh`, which then compiles nothing.

Why on the host: at the coarse level (about 1,500 vertices) one jit-compiled loop costs
about 10 s of XLA compilation on the 2-core machine and well under a second to run, while
a NumPy iteration there costs a few milliseconds. Only the finest level, where the work
is, is compiled.

The cell of an interior vertex $p_i$ of a Delaunay triangulation is the polygon of the
circumcentres $c_t$ of its triangles (``000_6d9cd82716772d5f.txt`` "Voronoi diagram",
duality with the Delaunay triangulation). It is the union, with signs, of the pieces
$(p_i, m_{ij}, c_t, m_{ik})$ of its triangles $t = (i, j, k)$ ($m$ the edge midpoints):
the segments $p_i m_{ij}$ cancel between the two triangles of an edge, and $m_{ij}$ lies
on the Voronoi edge $c_t c_{t'}$ (the bisector of $p_i p_j$), so it adds no area. A
negative piece (an obtuse angle) is what makes the sum exact. Lloyd moves each interior
vertex to its cell's centroid (``000_6d9cd82716772d5f.txt`` "Centroidal Voronoi
tessellation"), boundary vertices held.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._domain import Polygon
from ._initial import triangle_output
from ._mesh import Mesh
from ._metrics import host_min_angle
from ._voronoi import CLIP_SIDE_TOL


__all__ = ["cell_moments", "host_cvt_evaluation", "host_delaunay", "host_lloyd", "retriangulated"]


def host_delaunay(
    domain: Polygon, points: np.ndarray, segments: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The constrained Delaunay triangulation of `points` in `domain` with the boundary
    `segments` (vertex pairs), by Triangle on the host (five times faster than Qhull at
    1,600 points: 1.2 against 6.2 ms). **Returns:** `(triangles, neighbours)`, both
    `(n_triangles, 3)`: counter-clockwise triangles, and the triangle across the edge
    opposite each corner (-1 on the boundary)."""
    out = triangle_output(domain, points, segments, "pQn")
    if out["vertices"].shape[0] != points.shape[0]:
        raise ValueError("Triangle inserted points into the constrained triangulation.")
    return np.asarray(out["triangles"], np.int64), np.asarray(out["neighbors"], np.int64)


def retriangulated(mesh: Mesh, points, tri, nbr) -> Mesh:
    """`mesh` (a `Mesh`) with new points and a new triangulation of them (Triangle's
    counter-clockwise triangles and neighbours, as `host_delaunay` returns them) whose
    boundary edges, vertex tags and segments are `mesh`'s: its boundary vertices stay on
    their segments, so its boundary edges are the constrained segments Triangle kept."""
    nbr = np.asarray(nbr)
    return Mesh(
        points=jnp.asarray(points, dtype=mesh.points.dtype),
        triangles=jnp.asarray(tri, dtype=jnp.int32),
        neighbors=jnp.asarray(nbr, dtype=jnp.int32),
        constrained=jnp.asarray(nbr < 0),
        vertex_kind=mesh.vertex_kind,
        vertex_segment=mesh.vertex_segment,
        segments=mesh.segments,
    )


def _cross(u, v):
    return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]


def _corners(points, tri):
    """One contiguous `(T,)` array per corner and coordinate: NumPy's per-call cost, not
    its arithmetic, is the price at the coarse level's 3,000 triangles."""
    x = [np.ascontiguousarray(points[tri[:, k], 0]) for k in range(3)]
    y = [np.ascontiguousarray(points[tri[:, k], 1]) for k in range(3)]
    return x, y


def _circumcentres(x, y):
    """The circumcentres `(ccx, ccy)` of the triangles with corners `x`, `y` (`_corners`)."""
    abx, aby, acx, acy = x[1] - x[0], y[1] - y[0], x[2] - x[0], y[2] - y[0]
    ab2, ac2 = abx * abx + aby * aby, acx * acx + acy * acy
    d = 2.0 * (abx * acy - aby * acx)
    return x[0] + (acy * ab2 - aby * ac2) / d, y[0] + (abx * ac2 - acx * ab2) / d


def cell_moments(
    points: np.ndarray, tri: np.ndarray, nbr: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area, first moment and second moment about the site of each vertex's fan cell
    (module docstring), cut at the mesh boundary: `(area (n,), moment (n, 2),
    second (n,))`, $\\int_{V_i} 1$, $\\int_{V_i} x$, $\\int_{V_i} |x - p_i|^2$.

    The cut: where a triangle $(i, j, k)$'s circumcentre lies beyond its own boundary
    edge $jk$ (the angle at $i$ obtuse), the triangle's part of each cell ends at that
    edge: $i$'s piece is $(p_i, m_{ij}, x_1, x_2, m_{ik})$, $j$'s $(p_j, x_1, m_{ji})$
    and $k$'s $(p_k, m_{ki}, x_2)$, with $x_1, x_2$ where the bisectors of $ij$ and
    $ik$ meet $jk$. Uncut, the fans of the vertices next to the boundary reach outside
    the domain and Lloyd pulls them onto it (measured: min angle 1.3 degrees after 300
    iterations from a random start of 1,631 vertices). Exact clipped Voronoi cells at
    every vertex of a Delaunay mesh whose circumcentres leave the domain only through
    their own boundary edges."""
    n = points.shape[0]
    x, y = _corners(points, tri)
    ccx, ccy = _circumcentres(x, y)
    mx = [0.5 * (x[k] + x[(k + 1) % 3]) for k in range(3)]  # edge (k, k+1)
    my = [0.5 * (y[k] + y[(k + 1) % 3]) for k in range(3)]
    # each corner's piece as the fan (v, A, B, C, D), its own arrays: uncut
    # (v, m1, cc, cc, m2)
    fan = [
        [
            [a.copy(), b.copy()]
            for a, b in ((mx[k], my[k]), (ccx, ccy), (ccx, ccy), (mx[k - 1], my[k - 1]))
        ]
        for k in range(3)
    ]
    for k in range(3):
        i, j, h = k, (k + 1) % 3, (k + 2) % 3
        # the edge j -> h opposite i has the triangle on its left: depth < 0 is beyond
        ex, ey = x[h] - x[j], y[h] - y[j]
        depth = ex * (ccy - y[j]) - ey * (ccx - x[j])
        cut = np.flatnonzero((nbr[:, k] < 0) & (depth < 0))
        if not cut.size:
            continue
        cx, cy, dc = ccx[cut], ccy[cut], depth[cut]
        ox, oy, ecx, ecy = x[j][cut], y[j][cut], ex[cut], ey[cut]
        xs = []
        for m in (i, h):  # the midpoints of ij and ki, on the bisectors through cc
            qx, qy = mx[m][cut], my[m][cut]
            dq = ecx * (qy - oy) - ecy * (qx - ox)  # > 0: an edge at an inner vertex
            t = dq / (dq - dc)
            xs.append((qx + t * (cx - qx), qy + t * (cy - qy)))
        x1, x2 = xs
        # i: (p_i, m_ij, x1, x2, m_ik); j: (p_j, x1, m_ji); k: (p_k, m_ki, x2)
        for (c, q), pt in (
            [((i, 1), x1), ((i, 2), x2)]
            + [((j, q), x1) for q in range(3)]
            + [((h, q), x2) for q in (1, 2, 3)]
        ):
            fan[c][q][0][cut], fan[c][q][1][cut] = pt
    area = np.zeros(n)
    moment = np.zeros((n, 2))
    second = np.zeros(n)
    for k in range(3):
        vx, vy = x[k], y[k]
        a_k = m_x = m_y = s_k = 0.0
        for q in range(3):
            ux, uy = fan[k][q][0] - vx, fan[k][q][1] - vy
            wx, wy = fan[k][q + 1][0] - vx, fan[k][q + 1][1] - vy
            s = 0.5 * (ux * wy - uy * wx)
            a_k = a_k + s
            m_x = m_x + s * (vx + (ux + wx) / 3.0)
            m_y = m_y + s * (vy + (uy + wy) / 3.0)
            # the triangle (0, u, w): A / 6 (|u|^2 + |w|^2 + u . w)
            s_k = s_k + s / 6.0 * (ux * ux + uy * uy + wx * wx + wy * wy + ux * wx + uy * wy)
        at = tri[:, k]
        area += np.bincount(at, a_k, n)
        moment[:, 0] += np.bincount(at, m_x, n)
        moment[:, 1] += np.bincount(at, m_y, n)
        second += np.bincount(at, s_k, n)
    return area, moment, second


def host_cvt_evaluation(
    points: np.ndarray, tri: np.ndarray, nbr: np.ndarray, edges: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """The CVT energy for $\\rho = 1$ on a convex domain, its gradient
    $2 m_i (p_i - c_i)$ and the centroids $c_i$: the fan algorithm of `CVTEnergy`
    (`_voronoi.fan_moments`) on the host, `(energy, gradient (n, 2), centroid (n, 2))`.

    As there, a triangle whose circumcentre is in $\\Omega$ adds its pieces whole
    (`cell_moments`, which then cuts nothing: a circumcentre beyond a boundary edge is
    outside a convex $\\Omega$), and the pieces of the others are clipped to $\\Omega$
    (`_clipped_pieces`). `edges`: the domain's counter-clockwise edges `(n_edges, 2, 2)`
    (`halfplanes`)."""
    cc = np.stack(_circumcentres(*_corners(points, tri)), 1)
    outside = np.zeros(len(tri), bool)
    for a, b in edges:
        outside |= _cross(np.broadcast_to(b - a, cc.shape), cc - a) < 0
    area, moment, second = cell_moments(points, tri[~outside], nbr[~outside])
    if outside.any():
        a2, m2, s2 = _clipped_pieces(points, tri[outside], cc[outside], edges)
        area, moment, second = area + a2, moment + m2, second + s2
    centroid = moment / area[:, None]
    return float(second.sum()), 2.0 * area[:, None] * (points - centroid), centroid


def host_odt_evaluation(
    points: np.ndarray, tri: np.ndarray, nbr: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """The closed-form ODT energy ($u = \\|x\\|^2$, $\\rho = 1$), its gradient at interior
    vertices and the ODT update, on the host: `internal.odt_closed_form_fused` in NumPy,
    term for term (``001_29beb783ef663dcb.txt`` Lemma 5:
    $E = \\sum_\\tau \\frac{|\\tau|}{12} \\sum_{e\\subset\\tau}\\ell_e^2$; the update
    $p_i^* = \\sum_{\\tau\\ni p_i} |\\tau|\\,c'_\\tau / \\sum_{\\tau\\ni p_i} |\\tau|$, $c'$ the
    circumcentre, or the centroid for an obtuse triangle with a boundary edge), the
    per-vertex sums in another order: equal to it to rounding.

    **Returns:** `(energy, gradient (n, 2), update (n, 2))`.
    """
    n = points.shape[0]
    P = points[tri]
    xs, ys = P[:, :, 0].T, P[:, :, 1].T
    e1x, e1y = xs[1] - xs[0], ys[1] - ys[0]
    e2x, e2y = xs[2] - xs[0], ys[2] - ys[0]
    fx, fy = xs[2] - xs[1], ys[2] - ys[1]
    two_area = e1x * e2y - e1y * e2x
    area = 0.5 * two_area
    l1, l2, l3 = e1x * e1x + e1y * e1y, e2x * e2x + e2y * e2y, fx * fx + fy * fy
    energy = float(np.sum(area * (l1 + l2 + l3)) / 12.0)
    denom2 = 2.0 * np.where(two_area == 0, 1.0, two_area)
    ux = (e2y * l1 - e1y * l2) / denom2
    uy = (e1x * l2 - e2x * l1) / denom2
    obtuse = (e1x * e2x + e1y * e2y < 0) | (fx * e1x + fy * e1y > 0) | (fx * e2x + fy * e2y < 0)
    centroid = (nbr < 0).any(axis=1) & obtuse
    vx = np.where(centroid, (e1x + e2x) / 3.0, ux)
    vy = np.where(centroid, (e1y + e2y) / 3.0, uy)
    cols = [area, area * (xs[0] + vx), area * (ys[0] + vy), area * (ux - vx), area * (uy - vy)]
    flat = tri.ravel()
    sums = np.stack([np.bincount(flat, weights=np.repeat(c, 3), minlength=n) for c in cols], axis=1)
    denom, num = sums[:, 0], sums[:, 1:3]
    safe = np.where(denom > 0, denom, 1.0)
    update = np.where((denom > 0)[:, None], num / safe[:, None], points)
    grad = (2.0 / 3.0) * (denom[:, None] * points - num - sums[:, 3:5])
    return energy, grad, update


def _clipped_pieces(points, tri, cc, edges):
    """Area, first moment and second moment about their vertex of the pieces of the
    triangles `tri` (circumcentres `cc`) clipped to the convex domain, summed per vertex.

    Each corner's piece is the two triangles $(p, m_{next}, c)$ and $(p, c, m_{prev})$, as
    in `fan_moments`; each is a closed chain of segments, clipped to one half-plane after
    another. A chain bounding a convex polygon (either orientation) leaves a half-plane
    at most once and re-enters at most once: every segment is cut to the half-plane (one
    wholly outside collapses to a point) and one segment closes the chain from the exit
    to the entry. Its integrals are then sums over its segments of the triangles they
    make with the vertex."""
    n = points.shape[0]
    P = points[tri]
    us, ws, origin, owner = [], [], [], []
    for k in range(3):
        v = P[:, k]
        nxt, prv = 0.5 * (v + P[:, (k + 1) % 3]), 0.5 * (v + P[:, (k + 2) % 3])
        for a, b in ((nxt, cc), (cc, prv)):
            us.append(np.stack([v, a, b], 1))
            ws.append(np.stack([a, b, v], 1))
            origin.append(v)
            owner.append(tri[:, k])
    U, W = np.concatenate(us), np.concatenate(ws)
    for a, b in edges:
        e = b - a
        su = e[0] * (U[..., 1] - a[1]) - e[1] * (U[..., 0] - a[0])
        sw = e[0] * (W[..., 1] - a[1]) - e[1] * (W[..., 0] - a[0])
        tol = CLIP_SIDE_TOL * (e[0] * e[0] + e[1] * e[1])  # as `_voronoi._clip_segments`
        uin, win = (su >= -tol)[..., None], (sw >= -tol)[..., None]
        t = su / np.where(uin[..., 0] != win[..., 0], su - sw, 1.0)
        H = U + t[..., None] * (W - U)
        leave, enter = uin & ~win, ~uin & win
        has = leave.any(1)
        exit_ = np.where(has, (H * leave).sum(1), U[:, 0])
        entry = np.where(has, (H * enter).sum(1), U[:, 0])
        U, W = (
            np.concatenate([np.where(uin, U, np.where(win, H, U)), exit_[:, None]], 1),
            np.concatenate([np.where(win, W, np.where(uin, H, U)), entry[:, None]], 1),
        )
    o = np.concatenate(origin)[:, None]
    u, w = U - o, W - o
    s = 0.5 * (u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0])
    first = (s[..., None] * (o + (u + w) / 3.0)).sum(1)
    sec = (s / 6.0 * ((u * u).sum(-1) + (w * w).sum(-1) + (u * w).sum(-1))).sum(1)
    at = np.concatenate(owner)
    moment = np.stack([np.bincount(at, first[:, c], n) for c in range(2)], 1)
    return np.bincount(at, s.sum(1), n), moment, np.bincount(at, sec, n)


def _edge_keys(tri: np.ndarray, n: int) -> np.ndarray:
    """Sorted keys of the edges, each once: of a consistently oriented mesh's half-edges
    $a \\to b$ those with $a < b$ hold every interior edge once (its twin runs the other
    way) and half the boundary ones, which never change here. A sort, not `np.unique`:
    at 1e5 vertices the unique was 0.8 s of 1.9 s for three polish steps."""
    a = tri.ravel()
    b = tri[:, [1, 2, 0]].ravel()
    up = a < b
    return np.sort(a[up] * n + b[up])


def _n_new(keys: np.ndarray, old: np.ndarray) -> int:
    """How many of the sorted `keys` are not in the sorted `old`."""
    at = np.minimum(np.searchsorted(old, keys), old.size - 1)
    return int((old[at] != keys).sum())


def host_lloyd(
    domain: Polygon,
    points: np.ndarray,
    held: np.ndarray,
    segments: np.ndarray,
    *,
    steps: int,
    tol: float = 1e-4,
    triangulation: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, dict]:
    """Lloyd's iteration with re-triangulation, the vertices `held` held.

    $p_i \\leftarrow \\int_{V_i} x\\,dx / |V_i|$ for the interior vertices, the cells
    those of the Delaunay triangulation of the current points (module docstring). A
    vertex whose centroid falls outside `domain` (a cell cut by the boundary, where the
    fan is not the clipped cell) stays put that iteration.

    **Arguments:** `domain`; `points` `(n, 2)`; `held`: `(n,)` bool, the boundary;
    `segments`: the boundary segments (vertex pairs); `steps`: most iterations; `tol`:
    stop when no vertex moves more than `tol` times the mean spacing; `triangulation`:
    `(triangles, neighbours)` of `points` when they are already Delaunay (as
    `host_delaunay` returns them), to skip the first triangulation.

    **Returns:** `(points, triangles, neighbours, converged, history)`, the triangles
    Delaunay for the returned points (`host_delaunay`'s), `converged` whether the `tol`
    test stopped it; `history` holds the `Solution.history` keys (one entry more than
    the iterations run), entry `k` after iteration `k`: `energy` $\\sum_i \\int_{V_i} |x - p_i|^2$ (the CVT energy
    for $\\rho = 1$), `grad_norm` $\\max |2 |V_i| (p_i - c_i)|$ over the interior
    vertices, `max_displacement`, `flips` (edges of the new triangulation not in the
    old), `min_angle_deg`, `n_inverted` (0: each triangulation is fresh), `step_size`
    (1, Lloyd's full step) and `reset` (0).
    """
    p = np.array(points, dtype=np.float64)
    n = p.shape[0]
    h = np.sqrt(domain.area / n)
    inner = np.flatnonzero(~np.asarray(held, bool))
    if triangulation is None:
        triangulation = host_delaunay(domain, p, segments)
    tri, nbr = (np.asarray(a, np.int64) for a in triangulation)
    rows = []

    def record(area, moment, second, move, flips):
        c = moment[inner] / area[inner, None]
        g = 2.0 * area[inner, None] * (p[inner] - c)
        rows.append(
            (
                second.sum(),
                np.abs(g).max(initial=0.0),
                move,
                flips,
                host_min_angle(p, tri),
            )
        )
        return c

    area, moment, second = cell_moments(p, tri, nbr)
    centroid = record(area, moment, second, 0.0, 0)
    keys = _edge_keys(tri, n)
    converged = False
    for _ in range(steps):
        ok = np.isfinite(centroid).all(1) & domain.contains(centroid)
        new = np.where(ok[:, None], centroid, p[inner])
        move = float(np.abs(new - p[inner]).max(initial=0.0))
        p[inner] = new
        tri, nbr = host_delaunay(domain, p, segments)
        old, keys = keys, _edge_keys(tri, n)
        flips = _n_new(keys, old)
        area, moment, second = cell_moments(p, tri, nbr)
        centroid = record(area, moment, second, move, flips)
        if move <= tol * h:
            converged = True
            break
    cols = np.asarray(rows, dtype=np.float64).T
    history = dict(
        energy=cols[0],
        grad_norm=cols[1],
        max_displacement=cols[2],
        flips=cols[3].astype(np.int64),
        min_angle_deg=cols[4],
        n_inverted=np.zeros(len(rows), np.int64),
        step_size=np.where(np.arange(len(rows)) > 0, 1.0, 0.0),
        reset=np.zeros(len(rows), bool),
    )
    return p, tri, nbr, converged, history
