"""Angle improvement: lift the smallest angles of an optimised mesh by moving the
vertices of its worst triangles, then re-triangulate to Delaunay.

Why: the ODT energy's minima put a triangle of 31-34 degrees at the domain's corners on
some starts (issue 12: seeds 3, 7, 8 at N = 1e4, seed 0 at 1e5; every one at a 90-degree
corner of the unit square, between the corner, its boundary neighbours and the nearest
interior vertex). Moving that interior vertex by about 0.2 of the spacing raises its
patch to 39-40 degrees at an energy cost of one vertex's share. This is the
optimisation-based smoothing of mesh generators (the vertex goes to where the smallest
angle of its patch is largest), applied only where a triangle is below the target.

Each sweep moves an independent set of vertices (no two share a triangle), so every
triangle changes through one vertex at most and its patch's smallest angle does not
decrease: the mesh's smallest angle never goes down. The constrained Delaunay
triangulation of the moved points (Triangle, the boundary segments kept) maximises the
smallest angle over the triangulations of those points (``000_6d9cd82716772d5f.txt``
"Delaunay triangulation", the max-min angle property), so the re-triangulation does not
lower it either. Host NumPy, vectorised over the moved vertices: nothing is compiled.
"""

from __future__ import annotations

import numpy as np

from ._domain import Polygon
from ._geometry import is_padding
from ._host_lloyd import host_delaunay, retriangulated
from ._mesh import Mesh, VertexKind, host_array
from ._metrics import host_angles


__all__ = ["improve_angles"]

_DIRECTIONS = np.stack([np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)], axis=1)
_SEARCH_STEPS = 14


def _patch_min_angle(q, a, b, owner, n_owner):
    """The smallest angle (degrees) of the triangles `(q[owner], a, b)` per owner,
    `-inf` for an owner with a triangle that is not counter-clockwise. `q`: `(V, K, 2)`
    candidate positions; `a`, `b`: `(I, 2)` the other corners of each incidence, in
    counter-clockwise order; `owner`: `(I,)` sorted, into `range(n_owner)`."""
    x = q[owner]  # (I, K, 2)
    a, b = a[:, None, :], b[:, None, :]
    corners = ((x, a, b), (a, b, x), (b, x, a))
    worst = None
    for p0, p1, p2 in corners:
        u, w = p1 - p0, p2 - p0
        cross = u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]
        ang = np.degrees(np.arctan2(cross, (u * w).sum(-1)))
        # a clockwise (inverted) or flat triangle has cross <= 0: angle <= 0 here
        ang = np.where(cross > 0, ang, -np.inf)
        worst = ang if worst is None else np.minimum(worst, ang)
    out = np.full((n_owner, q.shape[1]), np.inf)
    np.minimum.at(out, owner, worst)
    return out


def _independent(cand, priority, freedom, tri):
    """The candidates (bool per vertex) that have the lowest `(priority, -freedom,
    index)` among the candidates of every triangle they belong to: no two share a
    triangle. The three vertices of the worst triangle tie on `priority`; the one with
    the most freedom to move (interior before sliding) goes first."""
    n = priority.shape[0]
    order = np.lexsort((np.arange(n), -freedom, priority))
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    rank = np.where(cand, rank, n)
    best = rank[tri].min(axis=1)  # the lowest-ranked candidate of each triangle
    ok = np.ones(n, bool)
    t, k = np.nonzero(cand[tri])
    v = tri[t, k]
    np.logical_and.at(ok, v, best[t] == rank[v])
    return cand & ok


def _sweep(p, tri, basis, target, stuck):
    """One sweep: the vertices of the triangles below `target` (those with a move
    `basis`, not `stuck`), an independent set of them by worst angle, each moved by a
    compass search to where its patch's smallest angle is largest. A chosen vertex that
    cannot improve its patch is marked in `stuck` (another vertex of its triangle goes
    next). Returns `(moved, candidates)` counts."""
    ang = host_angles(p, tri).min(axis=1)
    bad = ang < target
    freedom = np.linalg.matrix_rank(basis) if basis.size else np.zeros(0, int)
    cand = np.zeros(p.shape[0], bool)
    cand[tri[bad].ravel()] = True
    cand &= (freedom > 0) & ~stuck
    if not cand.any():
        return 0, 0
    priority = np.full(p.shape[0], np.inf)
    np.minimum.at(priority, tri.ravel(), np.repeat(ang, 3))
    chosen = np.flatnonzero(_independent(cand, priority, freedom, tri))
    index = np.full(p.shape[0], -1)
    index[chosen] = np.arange(chosen.size)
    t, k = np.nonzero(index[tri] >= 0)
    owner = index[tri[t, k]]
    order = np.argsort(owner, kind="stable")
    t, k, owner = t[order], k[order], owner[order]
    a, b = p[tri[t, (k + 1) % 3]], p[tri[t, (k + 2) % 3]]
    # directions in each vertex's own frame: the plane (interior), its segment (sliding)
    dirs = np.einsum("kc,vcd->vkd", _DIRECTIONS, basis[chosen])  # (V, 8, 2)
    length = np.linalg.norm(a - p[tri[t, k]], axis=1)
    step = np.zeros(chosen.size)
    np.add.at(step, owner, length)
    step *= 0.25 / np.bincount(owner, minlength=chosen.size)
    x = p[chosen]
    f = _patch_min_angle(x[:, None, :], a, b, owner, chosen.size)[:, 0]
    for _ in range(_SEARCH_STEPS):
        q = x[:, None, :] + step[:, None, None] * dirs
        fq = _patch_min_angle(q, a, b, owner, chosen.size)
        j = np.argmax(fq, axis=1)
        best = fq[np.arange(chosen.size), j]
        better = best > f + 1e-9
        x = np.where(better[:, None], q[np.arange(chosen.size), j], x)
        f = np.where(better, best, f)
        step = np.where(better, step, 0.5 * step)
    moved = np.any(x != p[chosen], axis=1)
    stuck[chosen[~moved]] = True
    p[chosen] = x
    return int(moved.sum()), int(cand.sum())


def _move_basis(mesh: Mesh, hold_sliding: bool) -> np.ndarray:
    """`(n, 2, 2)`: two directions each vertex may move along: the axes for interior
    vertices, its segment's unit tangent (and zero) for sliding ones (zeros with
    `hold_sliding`), zeros for corners and fixed vertices."""
    kind = host_array(mesh.vertex_kind)
    n = kind.shape[0]
    basis = np.zeros((n, 2, 2))
    inner = kind == VertexKind.INTERIOR
    basis[inner] = np.eye(2)
    sliding = np.flatnonzero(kind == VertexKind.SLIDING)
    if hold_sliding or sliding.size == 0:
        return basis
    seg = host_array(mesh.segments)[host_array(mesh.vertex_segment)[sliding]]
    tangent = seg[:, 1] - seg[:, 0]
    basis[sliding, 0] = tangent / np.linalg.norm(tangent, axis=1, keepdims=True)
    return basis


def improve_angles(
    mesh: Mesh,
    domain: Polygon,
    *,
    target: float = 35.0,
    sweeps: int = 20,
    hold_sliding: bool = False,
) -> tuple[Mesh, dict]:
    """Raise the angles below `target` (degrees) by moving the vertices of those
    triangles, then re-triangulate to the constrained Delaunay triangulation.

    Each sweep moves an independent set of the vertices of the triangles below `target`
    to where the smallest angle of its patch is largest (a compass search at the fixed
    connectivity, every triangle kept counter-clockwise): interior vertices in the plane,
    sliding vertices along their segment (so they stay on it; not at all with
    `hold_sliding`), corners and fixed vertices not at all. The
    mesh's smallest angle never decreases (module docstring). Stops after `sweeps`
    sweeps, or when no triangle is below `target` or none of its vertices can improve it.

    **Arguments:** `mesh`: a valid, unsharded, unpadded mesh whose boundary lies on
    `domain`; `domain`: its `Polygon`; `target`: the angle below which a triangle's
    vertices move; `sweeps`: most sweeps; `hold_sliding`: keep the boundary vertices
    where they are (`boundary="fixed"`).

    **Returns:** `(mesh, record)`: the mesh (same vertices in the same order and tags,
    new positions for the moved ones, Delaunay connectivity) and
    `dict(sweeps, moved, min_angle_before, min_angle_after)`.
    """
    tri = host_array(mesh.triangles).astype(np.int64)
    if is_padding(tri).any():
        raise ValueError("`improve_angles` needs a mesh without padding triangles.")
    p = host_array(mesh.points).astype(np.float64)
    before = float(host_angles(p, tri).min())
    basis = _move_basis(mesh, hold_sliding)
    stuck = np.zeros(p.shape[0], bool)
    moved, done = 0, 0
    for _ in range(sweeps):
        m, c = _sweep(p, tri, basis, target, stuck)
        if c == 0:
            break
        done += 1
        moved += m
    out = mesh
    if moved:
        # sliding vertices moved along their segment's exact direction: back onto the
        # segment line to rounding, the same as the loop's projection
        kind = host_array(mesh.vertex_kind)
        shifted = np.any(p != host_array(mesh.points), axis=1)
        sliding = np.flatnonzero((kind == VertexKind.SLIDING) & shifted)
        seg = host_array(mesh.segments)[host_array(mesh.vertex_segment)[sliding]]
        s0, d = seg[:, 0], seg[:, 1] - seg[:, 0]
        s = ((p[sliding] - s0) * d).sum(1) / (d * d).sum(1)
        p[sliding] = s0 + s[:, None] * d
        tri2, nbr = host_delaunay(domain, p, mesh.boundary_edges())
        out = retriangulated(mesh, p, tri2, nbr)
    after = float(host_angles(host_array(out.points), host_array(out.triangles)).min())
    return out, dict(sweeps=done, moved=moved, min_angle_before=before, min_angle_after=after)
