"""The triangulation pytree: points, CCW triangles, adjacency, boundary tags, constraints.

Everything is built once on the host with NumPy (`Mesh.from_arrays`). Afterwards the
shapes never change: a flip rewrites rows of `triangles`, `neighbors` and `constrained` in
place, a point update rewrites `points`. That is what lets every later operation run under
`jax.jit` without recompiling when the connectivity changes.

Conventions (``000_6d9cd82716772d5f.txt`` "Definition" of a triangulation):

- `triangles[t] = (v0, v1, v2)` is counter-clockwise.
- Local edge `k` of triangle `t` is the edge *opposite* vertex `k`, i.e. the directed
  edge `(v[k+1], v[k+2])` (indices mod 3); with CCW triangles the interior lies to its
  left.
- `neighbors[t, k]` is the triangle across local edge `k`, or `-1` on the boundary.
- `constrained[t, k]` marks edges that flips never touch: the domain boundary, hole
  boundaries and user segments.
- A *padding* triangle (`pad_mesh`, added by `shard_mesh` so that the triangle count
  divides by the device count) is a row `(v, v, v)`: zero area, no neighbour, every edge
  constrained, so it takes part in no energy, flip or metric (`is_padding`;
  `strip_padding` removes it). No real triangle repeats a vertex.
"""

from __future__ import annotations

import dataclasses
import enum

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpy.typing as npt
from jaxtyping import Array, ArrayLike, Bool, Float, Int

# is_padding is defined beside the geometry (circumcenters needs it); callers import it here
from ._geometry import cross2, is_padding
from ._validate import as_points


class VertexKind(enum.IntEnum):
    """Per-vertex boundary tag stored in `Mesh.vertex_kind`."""

    INTERIOR = 0
    """Free to move anywhere."""
    SLIDING = 1
    """On the boundary, free to slide along the segment `Mesh.vertex_segment`."""
    CORNER = 2
    """A corner of the boundary; fixed."""
    FIXED = 3
    """Fixed by the user, or an end point of a constrained interior segment."""
    GHOST = 4
    """A far auxiliary vertex that carries the hull of free sites (`free_site_mesh`);
    fixed, its cell misses the domain, and its triangles count in no quality metric."""


_NEXT = np.array([1, 2, 0])
_PREV = np.array([2, 0, 1])


class Mesh(eqx.Module):
    """A 2D triangulation with static shapes, usable inside `jax.jit` and `jax.vmap`.

    Build one with `Mesh.from_arrays`, `diffmesh.delaunay` or `diffmesh.initial_mesh`;
    the plain constructor performs no validation.

    **Fields:**

    - `points`: `(n_points, 2)` vertex coordinates.
    - `triangles`: `(n_triangles, 3)` int32 vertex indices, counter-clockwise.
    - `neighbors`: `(n_triangles, 3)` int32, triangle across the edge opposite each
      vertex, `-1` on the boundary.
    - `constrained`: `(n_triangles, 3)` bool, edges that flips must not change.
    - `vertex_kind`: `(n_points,)` int32 `VertexKind` values.
    - `vertex_segment`: `(n_points,)` int32 index into `segments` for sliding vertices,
      `-1` otherwise.
    - `segments`: `(n_segments, 2, 2)` boundary segments (start, end) that sliding
      vertices move along.
    """

    points: Float[Array, "n_points 2"]
    triangles: Int[Array, "n_triangles 3"]
    neighbors: Int[Array, "n_triangles 3"]
    constrained: Bool[Array, "n_triangles 3"]
    vertex_kind: Int[Array, " n_points"]
    vertex_segment: Int[Array, " n_points"]
    segments: Float[Array, "n_segments 2 2"]

    @property
    def n_points(self) -> int:
        return self.points.shape[0]

    @property
    def n_triangles(self) -> int:
        return self.triangles.shape[0]

    def with_points(self, points: Float[ArrayLike, "n_points 2"]) -> Mesh:
        """The same connectivity and tags with new vertex positions."""
        points = jnp.asarray(points, dtype=self.points.dtype)
        if points.shape != self.points.shape:
            raise ValueError(f"`points` must have shape {self.points.shape}, got {points.shape}.")
        return eqx.tree_at(lambda m: m.points, self, points)

    def replace(self, **fields) -> Mesh:
        """The same mesh with some fields replaced (no validation: for code that keeps the
        invariants, such as flips and renumberings)."""
        return dataclasses.replace(self, **fields)

    def edges(self) -> np.ndarray:
        """Unique undirected edges `(n_edges, 2)`, smaller index first (host NumPy;
        padding triangles have none)."""
        tri = host_array(self.triangles)
        return unique_edges(tri[~is_padding(tri)])

    def boundary_edges(self) -> np.ndarray:
        """Directed boundary edges `(n_boundary, 2)`, interior on the left (host NumPy)."""
        tri = host_array(self.triangles)
        nbr = host_array(self.neighbors)
        t, k = np.nonzero((nbr < 0) & ~is_padding(tri)[:, None])
        return np.stack([tri[t, _NEXT[k]], tri[t, _PREV[k]]], axis=1)

    def constrained_edges(self) -> np.ndarray:
        """Unique undirected constrained edges `(n, 2)`, smaller index first (host NumPy)."""
        tri = host_array(self.triangles)
        t, k = np.nonzero(host_array(self.constrained) & ~is_padding(tri)[:, None])
        e = np.stack([tri[t, _NEXT[k]], tri[t, _PREV[k]]], axis=1)
        return np.unique(np.sort(e, axis=1), axis=0).reshape(-1, 2)

    @classmethod
    def from_arrays(
        cls,
        points: npt.ArrayLike,
        triangles: npt.ArrayLike,
        *,
        domain=None,
        constrained_edges: npt.ArrayLike | None = None,
        fixed: npt.ArrayLike | None = None,
        collinear_tol: float = 1e-8,
        dtype=None,
    ) -> Mesh:
        """Validate a triangulation and build its adjacency and boundary tags.

        Clockwise triangles are reoriented. Boundary vertices are inferred from the edges
        that belong to one triangle only. Without a `domain`, a boundary vertex is a
        corner when its two boundary edges turn by more than `collinear_tol` (as the sine
        of the turning angle) and slides otherwise, along the straight chain of boundary
        edges between its two neighbouring corners. With a `domain`
        (`diffmesh.Polygon`), every boundary vertex must lie on the domain's boundary; it
        is a corner where two domain segments meet and slides along its domain segment
        otherwise.

        **Arguments:**

        - `points`: `(n_points, 2)` coordinates, finite.
        - `triangles`: `(n_triangles, 3)` vertex indices, each vertex used at least once.
        - `domain`: optional `Polygon` to tag the boundary against.
        - `constrained_edges`: optional `(k, 2)` vertex pairs (existing edges) that flips
          must keep; their vertices become `VertexKind.FIXED`.
        - `fixed`: optional vertex indices to mark `VertexKind.FIXED`.
        - `collinear_tol`: tolerance of the corner test without a domain.
        - `dtype`: floating dtype of `points` (default: that of the input, or float64).

        **Returns:** a `Mesh`.

        **Raises:** `ValueError` naming the argument and the problem.
        """
        pts = as_points(points, "points", dtype=dtype)
        n = pts.shape[0]
        tri = _as_triangles(triangles, n)
        tri = _orient_ccw(pts, tri)
        nbr = build_neighbors(tri, n)
        _check_vertex_stars(pts, tri, nbr)
        boundary = nbr < 0
        bt, bk = np.nonzero(boundary)
        b_from = tri[bt, _NEXT[bk]]
        b_to = tri[bt, _PREV[bk]]
        if np.bincount(b_from, minlength=n).max(initial=0) > 1:
            v = int(np.argmax(np.bincount(b_from, minlength=n)))
            raise ValueError(
                f"`triangles`: vertex {v} has more than two boundary edges (the mesh is "
                "pinched there and is not a manifold with boundary)."
            )
        _check_boundary_loops(pts, tri, nbr, b_from, b_to)
        nxt = np.full(n, -1, dtype=np.int64)
        prv = np.full(n, -1, dtype=np.int64)
        nxt[b_from] = b_to
        prv[b_to] = b_from
        on_boundary = nxt >= 0
        if domain is None:
            kind, seg_of, segments = _tag_from_geometry(pts, nxt, prv, collinear_tol)
        else:
            kind, seg_of, segments = _tag_from_domain(pts, tri, on_boundary, domain)
        constrained = boundary.copy()
        if constrained_edges is not None:
            ce = _as_edges(constrained_edges, n, "constrained_edges")
            t_idx, k_idx = _locate_edges(tri, ce, "constrained_edges")
            constrained[t_idx, k_idx] = True
            other = nbr[t_idx, k_idx]
            inner = other >= 0
            # The twin half-edge carries the same flag so the check is symmetric.
            tw_t = other[inner]
            tw_k = np.argmax(nbr[tw_t] == t_idx[inner][:, None], axis=1)
            constrained[tw_t, tw_k] = True
            ends = np.unique(ce)
            free = kind[ends] != VertexKind.CORNER
            kind[ends[free]] = VertexKind.FIXED
            seg_of[ends[free]] = -1
        if fixed is not None:
            f = np.asarray(fixed)
            if f.size and (not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= n):
                raise ValueError(f"`fixed` must hold vertex indices in [0, {n}).")
            f = f.astype(np.int64).reshape(-1)
            kind[f] = VertexKind.FIXED
            seg_of[f] = -1
        return cls(
            points=device_array(pts),
            triangles=device_array(tri, np.int32),
            neighbors=device_array(nbr, np.int32),
            constrained=device_array(constrained),
            vertex_kind=device_array(kind, np.int32),
            vertex_segment=device_array(seg_of, np.int32),
            segments=device_array(np.asarray(segments, dtype=pts.dtype).reshape(-1, 2, 2)),
        )


def device_array(x, dtype=None) -> jax.Array:
    """Host data `x` (NumPy or a scalar) as a `jax.Array` on the default device, by
    `jax.device_put`: `jnp.asarray` of a NumPy array compiles and runs a small program
    per shape and dtype (jax 0.10: `lax.stage`, `convert_element_type`), about 10 ms each
    in a fresh process, for a copy that `device_put` makes without one. A `jax.Array`
    or tracer goes through `jnp.asarray`."""
    if isinstance(x, jax.Array | jax.core.Tracer):
        return jnp.asarray(x, dtype=dtype)
    return jax.device_put(np.asarray(x, dtype=dtype))


def host_array(x) -> np.ndarray:
    """`x` as a host NumPy array, also when it is a global `jax.Array` whose shards live
    on other processes (`jax.distributed`): then it is gathered from all of them
    (`multihost_utils.process_allgather`, a collective: every process must call it)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated:
        from jax.experimental import multihost_utils  # noqa: PLC0415

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def pad_mesh(mesh: Mesh, multiple: int) -> Mesh:
    """The same mesh with padding triangles appended so that its triangle count is a
    multiple of `multiple` (host NumPy; `mesh` itself when it already is).

    A padding triangle is the row `(v, v, v)` with `v` a vertex of the mesh's boundary,
    neighbours `-1` and every edge constrained: its area is zero, no real triangle has it
    as a neighbour, and the kernels recognise it (`is_padding`), so it takes part in no
    energy, gradient, flip, inversion count or quality metric. `v` is a boundary vertex
    so that code that reads `neighbors < 0` as "on the hull" learns nothing new.
    `strip_padding` removes the rows again.
    """
    if isinstance(multiple, bool) or not isinstance(multiple, int | np.integer) or multiple < 1:
        raise ValueError(f"`multiple` must be a positive integer, got {multiple!r}.")
    n_pad = -mesh.n_triangles % int(multiple)
    if n_pad == 0:
        return mesh
    tri = host_array(mesh.triangles)
    nbr = host_array(mesh.neighbors)
    real = ~is_padding(tri)
    t, k = np.nonzero((nbr < 0) & real[:, None])
    v = int(tri[t[0], _NEXT[k[0]]]) if t.size else int(tri[real][0, 0])
    return mesh.replace(
        triangles=jnp.asarray(np.concatenate([tri, np.full((n_pad, 3), v)]), dtype=jnp.int32),
        neighbors=jnp.asarray(np.concatenate([nbr, np.full((n_pad, 3), -1)]), dtype=jnp.int32),
        constrained=jnp.asarray(
            np.concatenate([host_array(mesh.constrained), np.ones((n_pad, 3), dtype=bool)])
        ),
        **{f: jnp.asarray(host_array(getattr(mesh, f))) for f in _VERTEX_FIELDS},
    )


_VERTEX_FIELDS = ("points", "vertex_kind", "vertex_segment", "segments")


def strip_padding(mesh: Mesh) -> Mesh:
    """The mesh without its padding triangles (`pad_mesh`), the neighbour indices
    renumbered, every array on the host's default device (gathered from all processes
    for a mesh sharded across them). A mesh without padding keeps its triangle rows."""
    tri = host_array(mesh.triangles)
    nbr = host_array(mesh.neighbors)
    keep = ~is_padding(tri)
    new_id = np.cumsum(keep) - 1
    nbr = nbr[keep]
    nbr = np.where(nbr >= 0, new_id[np.maximum(nbr, 0)], -1)
    return mesh.replace(
        triangles=jnp.asarray(tri[keep], dtype=jnp.int32),
        neighbors=jnp.asarray(nbr, dtype=jnp.int32),
        constrained=jnp.asarray(host_array(mesh.constrained)[keep]),
        **{f: jnp.asarray(host_array(getattr(mesh, f))) for f in _VERTEX_FIELDS},
    )


def _hilbert_keys(pts: np.ndarray, bits: int = 16) -> np.ndarray:
    """Position of every point along a Hilbert curve over its bounding box."""
    lo = pts.min(axis=0)
    span = np.maximum(pts.max(axis=0) - lo, np.finfo(np.float64).tiny)
    q = ((pts - lo) / span * (2**bits - 1)).astype(np.int64)
    x, y = q[:, 0].copy(), q[:, 1].copy()
    d = np.zeros(len(pts), dtype=np.int64)
    s = 1 << (bits - 1)
    while s > 0:  # one step per bit level (16), vectorised over the points
        rx = (x & s) > 0
        ry = (y & s) > 0
        d += s * s * ((3 * rx) ^ ry)
        flip = ~ry
        swap_x = np.where(flip & rx, s - 1 - x, x)
        swap_y = np.where(flip & rx, s - 1 - y, y)
        x, y = np.where(flip, swap_y, swap_x), np.where(flip, swap_x, swap_y)
        s >>= 1
    return d


def spatial_order(mesh: Mesh) -> tuple[Mesh, np.ndarray]:
    """The same mesh with vertices numbered along a Hilbert curve and triangles sorted by
    their first vertex, so that the gathers and scatters of every pass touch memory
    nearly in order (host NumPy, once per optimisation).

    **Returns:** `(mesh, order)` with `mesh.points == original.points[order]`; undo with
    `restore_order`.
    """
    pts = host_array(mesh.points)
    order = np.argsort(_hilbert_keys(pts.astype(np.float64)), kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    tri = rank[host_array(mesh.triangles)]
    # padding triangles (`pad_mesh`) stay last, so the real rows keep their numbering
    key = np.where(is_padding(tri), order.size, tri.min(axis=1))
    t_order = np.argsort(key, kind="stable")
    t_rank = np.empty_like(t_order)
    t_rank[t_order] = np.arange(t_order.size)
    nbr = host_array(mesh.neighbors)[t_order]
    nbr = np.where(nbr >= 0, t_rank[np.maximum(nbr, 0)], -1)
    out = mesh.replace(
        points=device_array(pts[order]),
        triangles=device_array(tri[t_order], np.int32),
        neighbors=device_array(nbr, np.int32),
        constrained=device_array(host_array(mesh.constrained)[t_order]),
        vertex_kind=device_array(host_array(mesh.vertex_kind)[order]),
        vertex_segment=device_array(host_array(mesh.vertex_segment)[order]),
        segments=device_array(host_array(mesh.segments)),
    )
    return out, order


def restore_order(mesh: Mesh, order: np.ndarray) -> Mesh:
    """Undo `spatial_order` on the vertex numbering (triangle rows keep their order)."""
    n = order.size
    pts = np.empty_like(host_array(mesh.points))
    pts[order] = host_array(mesh.points)
    kind = np.empty(n, dtype=np.int32)
    kind[order] = host_array(mesh.vertex_kind)
    seg = np.empty(n, dtype=np.int32)
    seg[order] = host_array(mesh.vertex_segment)
    return mesh.replace(
        points=device_array(pts),
        triangles=device_array(order[host_array(mesh.triangles)], np.int32),
        neighbors=device_array(host_array(mesh.neighbors)),
        constrained=device_array(host_array(mesh.constrained)),
        vertex_kind=device_array(kind),
        vertex_segment=device_array(seg),
        segments=device_array(host_array(mesh.segments)),
    )


def unique_edges(tri: np.ndarray) -> np.ndarray:
    e = np.concatenate([tri[:, [1, 2]], tri[:, [2, 0]], tri[:, [0, 1]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _as_triangles(triangles, n: int) -> np.ndarray:
    tri = np.asarray(triangles)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ValueError(f"`triangles` must have shape (n_triangles, 3), got {tri.shape}.")
    if tri.shape[0] == 0:
        raise ValueError("`triangles` is empty.")
    if not np.issubdtype(tri.dtype, np.integer):
        if np.issubdtype(tri.dtype, np.floating) and np.all(tri == np.round(tri)):
            tri = tri.astype(np.int64)
        else:
            raise ValueError(f"`triangles` must hold integer indices, got dtype {tri.dtype}.")
    tri = tri.astype(np.int64)
    bad = (tri < 0) | (tri >= n)
    if bad.any():
        t = int(np.flatnonzero(bad.any(axis=1))[0])
        raise ValueError(
            f"`triangles` row {t} = {tri[t].tolist()} has a vertex index out of range [0, {n})."
        )
    rep = (tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 0] == tri[:, 2])
    if rep.any():
        t = int(np.flatnonzero(rep)[0])
        raise ValueError(f"`triangles` row {t} = {tri[t].tolist()} repeats a vertex.")
    srt = np.sort(tri, axis=1)
    _, first, counts = np.unique(srt, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup = srt[first[counts > 1][0]]
        raise ValueError(f"`triangles` lists triangle {dup.tolist()} more than once.")
    used = np.zeros(n, dtype=bool)
    used[tri.reshape(-1)] = True
    if not used.all():
        idx = np.flatnonzero(~used)
        raise ValueError(
            f"`points` rows {idx[:10].tolist()} are not vertices of any triangle in `triangles`."
        )
    return tri


def _orient_ccw(pts: np.ndarray, tri: np.ndarray) -> np.ndarray:
    p0, p1, p2 = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    e1 = p1 - p0
    e2 = p2 - p0
    cross = cross2(e1, e2)
    longest = np.max(np.stack([(e1**2).sum(1), (e2**2).sum(1), ((p2 - p1) ** 2).sum(1)]), axis=0)
    degenerate = np.abs(cross) <= 1e-13 * longest
    if degenerate.any():
        idx = np.flatnonzero(degenerate)
        raise ValueError(
            f"`triangles` rows {idx[:10].tolist()} are degenerate (zero area: collinear "
            "or coincident vertices)."
        )
    tri = tri.copy()
    cw = cross < 0
    tri[cw] = tri[cw][:, [0, 2, 1]]
    return tri


def build_neighbors(tri: np.ndarray, n: int) -> np.ndarray:
    """Neighbour across each local edge, by sorting undirected edge keys (host NumPy).

    **Raises:** `ValueError` for an edge shared by more than two triangles, or by two
    triangles that traverse it in the same direction (overlapping triangles).
    """
    T = tri.shape[0]
    a = tri[:, _NEXT].reshape(-1)
    b = tri[:, _PREV].reshape(-1)
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    key = lo * n + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, ks.size])
    if (counts > 2).any():
        k = ks[starts[np.argmax(counts > 2)]]
        raise ValueError(
            f"`triangles`: edge ({k // n}, {k % n}) is shared by more than two triangles."
        )
    nbr = np.full(3 * T, -1, dtype=np.int64)
    pair = starts[counts == 2]
    h1 = order[pair]
    h2 = order[pair + 1]
    same_dir = a[h1] == a[h2]
    if same_dir.any():
        i = h1[np.argmax(same_dir)]
        raise ValueError(
            f"`triangles`: triangles {h1[np.argmax(same_dir)] // 3} and "
            f"{h2[np.argmax(same_dir)] // 3} overlap along edge ({a[i]}, {b[i]})."
        )
    nbr[h1] = h2 // 3
    nbr[h2] = h1 // 3
    return nbr.reshape(T, 3)


def _corner_angles(pts, tri):
    p = pts[tri]
    ang = np.empty(tri.shape)
    for k in range(3):  # the three corners of a triangle, not a loop over triangles
        u = p[:, _NEXT[k]] - p[:, k]
        v = p[:, _PREV[k]] - p[:, k]
        cross = cross2(u, v)
        ang[:, k] = np.arctan2(np.abs(cross), (u * v).sum(1))
    return ang


def _check_vertex_stars(pts, tri, nbr):
    """Angle sums: $2\\pi$ around interior vertices, below $2\\pi$ on the boundary.

    With all triangles CCW and every edge manifold, a larger sum means the star of the
    vertex wraps around it more than once: the triangles overlap.
    """
    n = pts.shape[0]
    total = np.bincount(tri.reshape(-1), weights=_corner_angles(pts, tri).reshape(-1), minlength=n)
    bt, bk = np.nonzero(nbr < 0)
    on_b = np.zeros(n, dtype=bool)
    on_b[tri[bt, _NEXT[bk]]] = True
    bad = (~on_b & (np.abs(total - 2 * np.pi) > 1e-6)) | (on_b & (total > 2 * np.pi - 1e-9))
    if bad.any():
        v = np.flatnonzero(bad)
        raise ValueError(
            f"`triangles` overlap: the triangles around vertices {v[:10].tolist()} do not "
            "cover a single disk."
        )


def _check_boundary_loops(pts, tri, nbr, b_from, b_to, chunk=2048):
    """Overlaps that no vertex star shows: boundary edges that cross, and a connected
    component inside another (two triangles that share no vertex).

    With every star a single disk (`_check_vertex_stars`), the mesh maps each component
    onto the plane locally one-to-one; it is one-to-one overall when the boundary curves
    neither cross nor touch, and no component lies inside another one's region (winding
    number 0 of one of its boundary vertices about the other components' boundaries).
    """
    p = pts.astype(np.float64)
    a, b = p[b_from], p[b_to]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    m = len(b_from)
    for start in range(0, m, chunk):
        i = np.arange(start, min(start + chunk, m))
        # bounding boxes first: most pairs are far apart
        near = np.all(lo[i, None] <= hi[None, :], axis=-1) & np.all(
            lo[None, :] <= hi[i, None], axis=-1
        )
        ii, jj = np.nonzero(near)
        ii = i[ii]
        keep = ii < jj
        ii, jj = ii[keep], jj[keep]
        shared = (
            (b_from[ii] == b_from[jj])
            | (b_from[ii] == b_to[jj])
            | (b_to[ii] == b_from[jj])
            | (b_to[ii] == b_to[jj])
        )
        ii, jj = ii[~shared], jj[~shared]
        if ii.size == 0:
            continue
        d1 = cross2(b[ii] - a[ii], a[jj] - a[ii])
        d2 = cross2(b[ii] - a[ii], b[jj] - a[ii])
        d3 = cross2(b[jj] - a[jj], a[ii] - a[jj])
        d4 = cross2(b[jj] - a[jj], b[ii] - a[jj])
        # proper crossings and touchings (an end point on the other edge) both overlap
        hit = (d1 * d2 <= 0) & (d3 * d4 <= 0)
        if hit.any():
            k = int(np.argmax(hit))
            raise ValueError(
                "`triangles` overlap: boundary edges "
                f"({b_from[ii[k]]}, {b_to[ii[k]]}) and ({b_from[jj[k]]}, {b_to[jj[k]]}) cross."
            )
    # components, by triangle adjacency
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t, k = np.nonzero(nbr >= 0)
    graph = coo_matrix((np.ones(t.size), (t, nbr[t, k])), shape=(len(tri), len(tri)))
    n_comp, label = connected_components(graph, directed=False)
    if n_comp == 1:
        return
    comp_of_edge = label[np.nonzero(nbr < 0)[0]]
    for c in range(n_comp):
        mine = comp_of_edge == c
        if not mine.any():
            continue
        x = p[b_from[np.argmax(mine)]]
        u, v = a[~mine] - x, b[~mine] - x
        winding = np.sum(np.arctan2(cross2(u, v), np.sum(u * v, axis=1))) / (2 * np.pi)
        if abs(winding) > 0.5:
            raise ValueError(
                f"`triangles` overlap: the component with vertex {int(b_from[np.argmax(mine)])} "
                "lies inside another component."
            )


def _tag_from_geometry(pts, nxt, prv, tol):
    n = pts.shape[0]
    kind = np.zeros(n, dtype=np.int64)
    seg_of = np.full(n, -1, dtype=np.int64)
    bv = np.flatnonzero(nxt >= 0)
    e_in = pts[bv] - pts[prv[bv]]
    e_out = pts[nxt[bv]] - pts[bv]
    norm = np.linalg.norm(e_in, axis=1) * np.linalg.norm(e_out, axis=1)
    sin = cross2(e_in, e_out) / norm
    cos = (e_in * e_out).sum(1) / norm
    straight = (np.abs(sin) <= tol) & (cos > 0)
    is_corner = np.zeros(n, dtype=bool)
    is_corner[bv[~straight]] = True
    kind[bv] = np.where(straight, VertexKind.SLIDING, VertexKind.CORNER)
    # Label every boundary vertex with the last corner behind it by pointer doubling:
    # log2(boundary length) vectorised rounds instead of a walk along the boundary.
    label = np.where(is_corner, np.arange(n), -1)
    anc = prv.copy()
    todo = (nxt >= 0) & (label < 0)
    while todo.any():
        label[todo] = label[anc[todo]]
        anc[todo] = anc[anc[todo]]
        todo = (nxt >= 0) & (label < 0)
        if (anc[todo] < 0).any():  # pragma: no cover - a closed loop always has corners
            raise ValueError("a boundary loop of `triangles` has no corner.")
    corners = np.flatnonzero(is_corner)
    seg_index = np.full(n, -1, dtype=np.int64)
    seg_index[corners] = np.arange(corners.size)
    end = np.full(n, -1, dtype=np.int64)
    closes = (nxt >= 0) & is_corner[np.maximum(nxt, 0)]
    end[label[closes]] = nxt[closes]
    segments = np.stack([pts[corners], pts[end[corners]]], axis=1)
    sliding = bv[straight]
    seg_of[sliding] = seg_index[label[sliding]]
    return kind, seg_of, segments


def point_segment_distance(x: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Distances `(n_x, n_seg)` from points `(n_x, 2)` to segments `(n_seg, 2, 2)`."""
    a = seg[None, :, 0]
    d = seg[None, :, 1] - a
    w = x[:, None, :] - a
    t = np.clip((w * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(w - t[..., None] * d, axis=-1)


def _tag_from_domain(pts, tri, on_boundary, domain):
    n = pts.shape[0]
    segs = np.asarray(domain.segments(), dtype=pts.dtype)
    kind = np.zeros(n, dtype=np.int64)
    seg_of = np.full(n, -1, dtype=np.int64)
    bv = np.flatnonzero(on_boundary)
    tol = 1e-9 * domain.diameter
    chunk = max(1, 2_000_000 // max(1, segs.shape[0]))
    for s in range(0, bv.size, chunk):  # chunks bound the (vertices x segments) matrix
        rows = bv[s : s + chunk]
        on = point_segment_distance(pts[rows], segs) <= tol
        cnt = on.sum(1)
        if (cnt == 0).any():
            v = rows[np.argmax(cnt == 0)]
            raise ValueError(
                f"mesh boundary vertex {v} at {pts[v].tolist()} is not on the boundary of "
                "`domain`: the mesh does not match the domain."
            )
        kind[rows] = np.where(cnt >= 2, VertexKind.CORNER, VertexKind.SLIDING)
        seg_of[rows] = np.where(cnt == 1, np.argmax(on, axis=1), -1)
    p = pts[tri].astype(np.float64)
    e1 = p[:, 1] - p[:, 0]
    e2 = p[:, 2] - p[:, 0]
    area = 0.5 * cross2(e1, e2).sum()
    # float32 coordinates of the boundary are off the domain by their rounding
    if abs(area - domain.area) > max(1e-8, 64 * np.finfo(pts.dtype).eps) * domain.area:
        raise ValueError(
            f"the mesh covers area {area:.12g} but `domain` has area {domain.area:.12g}: the "
            "mesh does not match the domain."
        )
    return kind, seg_of, segs


def _as_edges(edges, n, name):
    e = np.asarray(edges)
    if e.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if e.ndim != 2 or e.shape[1] != 2 or not np.issubdtype(e.dtype, np.integer):
        raise ValueError(f"`{name}` must be an integer array of shape (k, 2), got {e.shape}.")
    if e.min() < 0 or e.max() >= n:
        raise ValueError(f"`{name}` has a vertex index out of range [0, {n}).")
    return e.astype(np.int64)


def _locate_edges(tri, edges, name):
    """The (triangle, local edge) of one half-edge of each undirected edge in `edges`."""
    a = tri[:, _NEXT].reshape(-1)
    b = tri[:, _PREV].reshape(-1)
    n = int(max(tri.max(), edges.max(initial=0))) + 1
    key = np.minimum(a, b) * n + np.maximum(a, b)
    order = np.argsort(key)
    want = np.minimum(edges[:, 0], edges[:, 1]) * n + np.maximum(edges[:, 0], edges[:, 1])
    pos = np.clip(np.searchsorted(key[order], want), 0, key.size - 1)
    missing = key[order][pos] != want
    if missing.any():
        e = edges[np.argmax(missing)]
        raise ValueError(f"`{name}`: ({e[0]}, {e[1]}) is not an edge of the triangulation.")
    h = order[pos]
    return h // 3, h % 3


def check_mesh(mesh: Mesh, reference: Mesh | None = None) -> list[str]:
    """Consistency problems of `mesh`, as messages (an empty list means consistent).

    Checks: index range; every triangle strictly counter-clockwise; `neighbors` equal to
    the adjacency recomputed from `triangles` (so symmetric, no duplicate or missing
    edges, every edge in at most two triangles); constrained flags equal on both sides of
    an edge and set on every boundary edge; no overlapping triangles (vertex stars that
    wrap twice, crossing boundary curves, a component inside another); with a `reference`
    mesh (e.g. before flips),
    the same points and the same constrained and boundary edges. Padding triangles
    (`pad_mesh`) must have no neighbour and every edge constrained; the checks above
    apply to the other triangles.
    """
    problems: list[str] = []
    pts = host_array(mesh.points)
    tri = host_array(mesh.triangles)
    n = pts.shape[0]
    if tri.min() < 0 or tri.max() >= n:
        return ["triangle index out of range"]
    pad = is_padding(tri)
    if pad.any():
        nbr = host_array(mesh.neighbors)
        bad = pad & ((nbr >= 0).any(axis=1) | ~host_array(mesh.constrained).all(axis=1))
        if bad.any() or np.isin(nbr[~pad], np.flatnonzero(pad)).any():
            return ["padding triangles must have no neighbour and every edge constrained"]
        mesh = strip_padding(mesh)
        tri = host_array(mesh.triangles)
    if reference is not None and is_padding(host_array(reference.triangles)).any():
        reference = strip_padding(reference)
    nbr = host_array(mesh.neighbors)
    con = host_array(mesh.constrained)
    p = pts[tri]
    e1 = p[:, 1] - p[:, 0]
    e2 = p[:, 2] - p[:, 0]
    cross = cross2(e1, e2)
    if (cross <= 0).any():
        problems.append(f"{int((cross <= 0).sum())} triangles are not strictly CCW")
    srt = np.sort(tri, axis=1)
    if np.unique(srt, axis=0).shape[0] != tri.shape[0]:
        problems.append("duplicate triangles")
    try:
        expected = build_neighbors(tri, n)
    except ValueError as e:
        problems.append(f"adjacency: {e}")
    else:
        if not np.array_equal(expected, nbr):
            bad = int((expected != nbr).sum())
            problems.append(f"neighbors disagree with the triangles on {bad} half-edges")
    inner = nbr >= 0
    t, k = np.nonzero(inner)
    s = nbr[t, k]
    back = nbr[s] == t[:, None]
    if not back.any(axis=1).all():
        problems.append("neighbors are not symmetric")
    else:
        j = np.argmax(back, axis=1)
        if not np.array_equal(con[t, k], con[s, j]):
            problems.append("constrained flags differ across an edge")
    if not con[~inner].all():
        problems.append("a boundary edge is not constrained")
    if not problems:
        # overlaps: stars that wrap twice, boundary curves that cross, nested components
        bt, bk = np.nonzero(~inner)
        try:
            _check_vertex_stars(pts, tri, nbr)
            _check_boundary_loops(pts, tri, nbr, tri[bt, _NEXT[bk]], tri[bt, _PREV[bk]])
        except ValueError as e:
            problems.append(str(e).replace("`triangles` ", "triangles "))
    if reference is not None:
        if not np.array_equal(host_array(reference.points), pts):
            problems.append("points changed")
        if not np.array_equal(reference.constrained_edges(), mesh.constrained_edges()):
            problems.append("constrained edges changed")
        rb = np.unique(np.sort(reference.boundary_edges(), axis=1), axis=0)
        mb = np.unique(np.sort(mesh.boundary_edges(), axis=1), axis=0)
        if not np.array_equal(rb, mb):
            problems.append("boundary edges changed")
        if tri.shape != reference.triangles.shape:
            problems.append("triangle count changed")
    return problems
