"""Boundary rebalancing: give each boundary segment the number of vertices the energy's
optimum puts there, before the method runs.

Why: no method moves a vertex between the boundary and the interior (the tags and the
triangle count are static under jit), so a start with too many or too few boundary
vertices keeps them. The optimal CVT cells are regular hexagons of spacing
$h = (2 |\\Omega| / (\\sqrt3 N))^{1/2}$ (``000_6d9cd82716772d5f.txt`` "Centroidal Voronoi
tessellation"), with vertex density $\\propto \\rho^{1/2}$ for a density $\\rho$ in 2-D
(Gersho). The same holds for ODT with $u = \\|x\\|^2$: its optimum has asymptotically
equal edges (``002_37b963742fc69a97.txt`` §4, Theorem 4.2), and $\\rho^{1/2}$ minimises the
weighted error $\\int \\rho\\,h^2$ over spacings with $\\int h^{-2}$ fixed. Issue 12's
benchmark start puts $\\lfloor 4\\sqrt N \\rceil / 4$ vertices on each side of the unit
square, 7 % more than $1/h$ at $N = 10^4$: measured (experiments/boundary_count.py,
seeds 0-2, 300 steps), CVT L-BFGS ends at $N E$ 0.16501-0.16510 from it and
0.16462-0.16470 from the same start with $\\lfloor 1/h \\rceil$ per side.

The rebalance moves the surplus boundary vertices of a segment into the interior and
the interior vertices nearest a segment short of vertices onto it, re-spaces each changed
segment's vertices at the local spacing, and re-triangulates (Triangle's constrained
Delaunay triangulation, the boundary kept). The vertex count is kept; the triangle count
changes with the boundary count ($N_T = 2N - N_\\partial - 2 + 2 \\cdot$ holes). Host NumPy,
nothing compiled.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._density import Uniform, as_density
from ._domain import Polygon
from ._host_lloyd import host_delaunay
from ._initial import _spacing, _weighted_spacing
from ._mesh import Mesh, VertexKind, host_array, point_segment_distance


__all__ = ["boundary_targets", "rebalance_boundary", "vertex_weight"]

TOLERANCE = 0.02
"""A segment is rebalanced when its vertex count is off its target by more than this
fraction of the target, and by more than one: the rounding of a start made at the
hexagonal spacing (`initial_mesh`) is left alone."""


def vertex_weight(rho):
    """$\\rho^{1/2}$ on the host: the vertex density of a CVT for $\\rho$ in 2-D
    (``000_6d9cd82716772d5f.txt`` "Centroidal Voronoi tessellation"; Gersho's
    conjecture, $\\rho^{d/(d+2)}$), the coarse start's interior distribution. Lloyd
    moves vertices locally, so a uniform start reaches the graded optimum slowly:
    measured at n = 1e4 with $\\rho = 1 + 15x$ (seed 1), the vertices left of x = 0.5
    over those right of it came out 0.928 from a uniform start, 0.622 from this one,
    against 0.606 for $\\rho^{1/2}$. The start's boundary points are graded too
    (`initial_mesh(weight=...)`): with the interior alone graded, the sides kept the
    mean spacing and the sparse side's boundary triangles ended at 27.5 degrees (37.8
    with both). `None` for a uniform $\\rho$ (`None` or `Uniform`): the uniform spacing."""
    density = as_density(rho)
    if isinstance(density, Uniform):
        return None
    return lambda x: np.sqrt(np.maximum(np.asarray(density(jnp.asarray(x))), 0.0))


def _spacing_of(domain: Polygon, n: int, weight):
    """The local hexagonal spacing of `n` vertices (a host callable `(k, 2) -> (k,)`),
    uniform or with vertex density $\\propto$ `weight`."""
    if weight is None:
        h = _spacing(domain, n)
        return lambda x: np.full(np.asarray(x).shape[0], h)
    return _weighted_spacing(domain, n, weight, np.random.default_rng(0))


def boundary_targets(domain: Polygon, n: int, weight=None) -> tuple[np.ndarray, np.ndarray]:
    """The number of sliding (non-corner) vertices each segment of `domain` gets at the
    hexagonal spacing of `n` vertices, and the cumulative spacing integral along it.

    Each segment $s$ has $\\int_s ds / h$ gaps, rounded so that every loop's total is the
    rounded total of its segments (the running integral is rounded, not each segment),
    and at least one.

    **Arguments:** `domain`; `n`: the vertex count; `weight`: `None` (uniform) or a host
    callable of the vertex density ($\\rho^{1/2}$).

    **Returns:** `(counts, cum)`: `(n_segments,)` sliding vertices per segment, and
    `(n_segments, S)` the running integral of $1/h$ at `S` evenly spaced parameters of
    each segment (for placing them).
    """
    spacing = _spacing_of(domain, n, weight)
    segs = np.asarray(domain.segments(), dtype=np.float64)
    a, b = segs[:, 0], segs[:, 1]
    s = np.linspace(0.0, 1.0, 129)
    x = a[:, None, :] + s[None, :, None] * (b - a)[:, None, :]
    inv = 1.0 / np.asarray(spacing(x.reshape(-1, 2)), dtype=np.float64).reshape(x.shape[:2])
    g = inv * np.linalg.norm(b - a, axis=1)[:, None]
    step = 0.5 * (g[:, 1:] + g[:, :-1]) / (s.size - 1)
    cum = np.concatenate([np.zeros((g.shape[0], 1)), np.cumsum(step, axis=1)], axis=1)
    counts = np.empty(segs.shape[0], dtype=np.int64)
    start = 0
    for loop in domain.loops:  # the domain's few loops
        idx = np.arange(start, start + loop.shape[0])
        run = np.concatenate([[0.0], np.cumsum(cum[idx, -1])])
        gaps = np.maximum(1, np.diff(np.round(run)).astype(np.int64))
        counts[idx] = gaps - 1
        start += loop.shape[0]
    return counts, cum


def _placed(seg: np.ndarray, cum: np.ndarray, k: int) -> np.ndarray:
    """`k` points strictly inside the segment `seg` (`(2, 2)`) where its spacing integral
    `cum` passes `1, ..., k` times its total over `k + 1`."""
    s = np.linspace(0.0, 1.0, cum.size)
    t = np.interp(cum[-1] * np.arange(1, k + 1) / (k + 1), cum, s)
    return seg[0] + t[:, None] * (seg[1] - seg[0])


def _loop_chain(points, kind, seg_of, domain: Polygon) -> np.ndarray:
    """The boundary edges `(m, 2)` of the vertices on `domain`'s boundary: each loop's
    corners and sliding vertices in order along it."""
    segs = np.asarray(domain.segments(), dtype=np.float64)
    corners = np.flatnonzero(kind == VertexKind.CORNER)
    start_of = segs[:, 0]
    # each segment's start corner: the corner vertex at its start point
    d = np.linalg.norm(points[corners][:, None, :] - start_of[None], axis=-1)
    corner_at = corners[np.argmin(d, axis=0)]
    sliding = np.flatnonzero(kind == VertexKind.SLIDING)
    s = seg_of[sliding]
    vec = segs[s, 1] - segs[s, 0]
    t = np.sum((points[sliding] - segs[s, 0]) * vec, axis=1) / np.sum(vec * vec, axis=1)
    # per segment: its start corner (parameter -1), then its sliding vertices by parameter
    key_seg = np.concatenate([np.arange(segs.shape[0]), s])
    key_t = np.concatenate([np.full(segs.shape[0], -1.0), t])
    vert = np.concatenate([corner_at, sliding])
    order = np.lexsort((key_t, key_seg))
    chain, seg_sorted = vert[order], key_seg[order]
    edges = []
    start = 0
    for loop in domain.loops:  # each loop closes on its first corner
        in_loop = (seg_sorted >= start) & (seg_sorted < start + loop.shape[0])
        c = chain[in_loop]
        edges.append(np.stack([c, np.roll(c, -1)], axis=1))
        start += loop.shape[0]
    return np.concatenate(edges)


def rebalance_boundary(
    mesh: Mesh, domain: Polygon, weight=None, *, tolerance: float = TOLERANCE
) -> tuple[Mesh, dict]:
    """Give each boundary segment of `mesh` its target number of vertices
    (`boundary_targets` for `mesh.n_points` vertices), keeping the vertex count.

    On a segment with a surplus the extra vertices become interior vertices, each at the
    centroid of one of the triangles that should hold the most vertices (area over
    $h^2$ at its centroid, none touching a changed vertex); a segment short of vertices
    takes the interior vertices nearest to it. Every changed segment's sliding vertices
    are then spaced at the local spacing, and the mesh is re-triangulated to the
    constrained Delaunay triangulation of its points (Triangle). Segments within
    `tolerance` of their target (and off by at most one) are left as they are; when all
    are, `mesh` itself is returned.

    **Arguments:** `mesh`: a valid, unsharded, unpadded mesh whose boundary lies on
    `domain`, without ghost vertices or constrained interior edges; `domain`: its
    `Polygon`; `weight`: `None` or the vertex density (`boundary_targets`);
    `tolerance`: see above.

    **Returns:** `(mesh, record)`: the mesh (the same vertex count, new positions and tags
    for the moved vertices, a new triangulation) and `dict(to_interior, to_boundary,
    boundary_before, boundary_after)` (vertex counts; the boundary counts include the
    corners).
    """
    points = host_array(mesh.points)
    dtype = points.dtype
    p = points.astype(np.float64)
    kind = host_array(mesh.vertex_kind).astype(np.int64)
    seg_of = host_array(mesh.vertex_segment).astype(np.int64)
    segs = np.asarray(domain.segments(), dtype=np.float64)
    target, cum = boundary_targets(domain, p.shape[0], weight)
    sliding = kind == VertexKind.SLIDING
    have = np.bincount(seg_of[sliding], minlength=segs.shape[0])
    delta = target - have
    off = (np.abs(delta) > 1) & (np.abs(delta) > tolerance * np.maximum(target, 1))
    boundary_before = int(np.sum(kind != VertexKind.INTERIOR))
    record = dict(
        to_interior=0,
        to_boundary=0,
        boundary_before=boundary_before,
        boundary_after=boundary_before,
    )
    if not off.any():
        return mesh, record
    interior = kind == VertexKind.INTERIOR
    free = interior.copy()  # interior vertices not yet taken onto a segment
    released, taken = [], []
    new_p = p.copy()
    for s in np.flatnonzero(off):  # the domain's segments that change
        on_s = np.flatnonzero(sliding & (seg_of == s))
        vec = segs[s, 1] - segs[s, 0]
        if delta[s] < 0:
            t = (p[on_s] - segs[s, 0]) @ vec
            on_s = on_s[np.argsort(t)]
            # the surplus taken evenly along the segment, not from one end
            pick = on_s[np.linspace(0, on_s.size - 1, -delta[s]).round().astype(np.int64)]
            pick = np.unique(pick)
            while pick.size < -delta[s]:  # rounding merged picks: fill with the rest
                pick = np.union1d(pick, np.setdiff1d(on_s, pick)[: -delta[s] - pick.size])
            released.append(pick)
            keep = np.setdiff1d(on_s, pick)
        else:
            cand = np.flatnonzero(free)
            dist = point_segment_distance(p[cand], segs[s : s + 1])[:, 0]
            grab = cand[np.argsort(dist, kind="stable")[: delta[s]]]
            free[grab] = False
            taken.append(grab)
            keep = np.concatenate([on_s, grab])
        keep = keep[np.argsort((p[keep] - segs[s, 0]) @ vec)]
        new_p[keep] = _placed(segs[s], cum[s], keep.size)
        kind[keep] = VertexKind.SLIDING
        seg_of[keep] = s
    released = np.concatenate(released) if released else np.zeros(0, np.int64)
    taken = np.concatenate(taken) if taken else np.zeros(0, np.int64)
    if released.size:
        tri = host_array(mesh.triangles).astype(np.int64)
        spacing = _spacing_of(domain, p.shape[0], weight)
        c = p[tri].mean(axis=1)
        e1, e2 = p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
        area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        want = area / np.asarray(spacing(c), dtype=np.float64) ** 2
        changed = np.zeros(p.shape[0], bool)
        changed[np.concatenate([released, taken])] = True
        # a triangle with a boundary vertex could hold a point the boundary moved onto
        touched = changed[tri].any(axis=1) | (kind[tri] != VertexKind.INTERIOR).any(axis=1)
        want = np.where(touched, -np.inf, want)
        best = np.argsort(-want, kind="stable")[: released.size]
        if not np.isfinite(want[best]).all():
            raise ValueError("`rebalance_boundary`: the mesh has too few interior triangles.")
        new_p[released] = c[best]
        kind[released] = VertexKind.INTERIOR
        seg_of[released] = -1
    edges = _loop_chain(new_p, kind, seg_of, domain)
    tri, nbr = host_delaunay(domain, new_p, edges)
    out = Mesh(
        points=jnp.asarray(new_p, dtype=dtype),
        triangles=jnp.asarray(tri, jnp.int32),
        neighbors=jnp.asarray(nbr, jnp.int32),
        constrained=jnp.asarray(nbr < 0),
        vertex_kind=jnp.asarray(kind, jnp.int32),
        vertex_segment=jnp.asarray(seg_of, jnp.int32),
        segments=mesh.segments,
    )
    after = int(np.sum(kind != VertexKind.INTERIOR))
    record = dict(
        to_interior=int(released.size),
        to_boundary=int(taken.size),
        boundary_before=boundary_before,
        boundary_after=after,
    )
    return out, record
