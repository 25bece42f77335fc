"""Point location and the post office problem: the triangle that holds a query, the
vertex nearest to it, and the P1 interpolant there.

The post office problem (``000_6d9cd82716772d5f.txt`` "Post Office Problem"): for sites
$p_1, \\dots, p_n$ and a query $q$, the nearest site is the one whose Voronoi cell
$VP(i) = \\{q : \\|q - p_i\\| \\le \\|q - p_j\\|\\ \\forall j\\}$ contains $q$. Answering
"in loops" costs $O(n)$ per query; the lecture's remedy is to partition the plane into
regions on which the answer is known. Both searches here partition it into the cells of
a uniform grid and keep with each cell the few candidates that can answer a query there:

- `locate`: each cell lists the triangles whose bounding boxes meet it. A triangle that
  contains $q$ is listed in $q$'s cell, so testing that list is exact for any
  triangulation; non-convex domains and holes need nothing special (a walk through
  `neighbors` would leave such a mesh through its boundary).
- `nearest_vertex`: each cell lists its vertices. The nearest vertex among the
  $3\\times 3$ cells around $q$ is the nearest of all when it is closer than the border of
  that block, since every other vertex lies beyond it. The queries without that
  certificate search a $5\\times 5$ block, then (in a hole, far outside) every vertex, so
  the answer is exact for any point set: the mesh need not be Delaunay.

Everything is built inside `jax.jit` with static shapes; the public functions pad the
mesh and the queries to one of 8 sizes per doubling (NaN points, zero-area triangles, NaN
queries, all ignored), so meshes and query sets of similar size share one compiled
program. The cell counts follow the array shapes; the list capacity of `locate` is a
fixed multiple of the triangle count, and the cells grow until the lists fit it. The
fast path reads a fixed window of each list, one entry of every query per step; a query
whose list is longer, or that has no certificate, is finished by a slower exact path on
the compacted few.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._dtype import for_predicates
from ._mesh import Mesh
from ._validate import nodal_values


_TRI_CELLS = 1.0
"""Grid cells per triangle for `locate`."""
_TRI_CAPACITY = 8
"""Entries of the triangle lists, per triangle; the cells grow by 5/4 until the bounding
boxes fit (at one cell every box fits, so a mesh of very unequal triangles fits too)."""
_TRI_WINDOW = 12
"""List entries the fast path of `locate` tests per query."""
_VERT_PER_CELL = 2.0
"""Vertices per grid cell for `nearest_vertex`."""
_VERT_WINDOW = 14
"""Vertices the fast path of `nearest_vertex` reads per row of the $3\\times 3$ block."""
_CHUNK = 1024
"""Queries per chunk of the slow paths."""
_SCAN = 1 << 22
"""Query-vertex pairs per chunk of the full scan (at most 32 queries a chunk)."""


# ------------------------------------------------------------------------ shared pieces


def _make_grid(lo, hi, n_cells: int):
    """`(lo, size, dims)`: at most `n_cells` cells over the box `[lo, hi]`, near square."""
    span = jnp.maximum(hi - lo, jnp.finfo(lo.dtype).tiny)
    gx = jnp.clip(jnp.round(jnp.sqrt(n_cells * span[0] / span[1])), 1, n_cells)
    gy = jnp.clip(jnp.floor(n_cells / gx), 1, n_cells)
    dims = jnp.stack([gx, gy]).astype(jnp.int32)
    return lo, span / dims.astype(lo.dtype), dims


def _cell_of(grid, x):
    """Integer cell coordinates `(..., 2)` of points `x`, clipped to the grid (0 for a
    coordinate that is not finite). Monotone in `x`, so a box's cells bracket those of
    the points inside it."""
    lo, size, dims = (jnp.reshape(a, (1,) * (x.ndim - 1) + (2,)) for a in grid)
    c = jnp.floor((x - lo) / size)
    c = jnp.where(jnp.isfinite(c), c, 0.0)
    return jnp.clip(c, 0, (dims - 1).astype(c.dtype)).astype(jnp.int32)


def _sort_by_key(key, payload):
    """`(key, payload)` sorted by `key` (non-negative int32 both): one sort of packed
    int64 words when x64 is on, several times faster on CPU than a sort with a payload."""
    if jax.config.jax_enable_x64:
        packed = jnp.sort((key.astype(jnp.int64) << 32) | payload.astype(jnp.int64))
        return (packed >> 32).astype(jnp.int32), (packed & 0xFFFFFFFF).astype(jnp.int32)
    return jax.lax.sort((key, payload), num_keys=1)


def _starts(sorted_key, n_cells: int):
    """CSR offsets: the first position of every key `0 .. n_cells` in a sorted array."""
    return jnp.searchsorted(sorted_key, jnp.arange(n_cells + 1, dtype=jnp.int32)).astype(jnp.int32)


def _best_in_windows(score, data, lists, window: int):
    """The entry with the best score among the first `window` entries of each query's
    lists, in two passes: the best score, then the last entry that attains it.

    `score(data, r)` scores entry indices `r (Q,)`; `lists` is a sequence of
    `(first, count)` pairs of `(Q,)` arrays. Returns `at (Q,)`, `-1` where no entry
    attains the best (an empty list, or a second pass that rounded differently).

    Each step of a pass is one fused loop over the queries, and the best score is not
    returned, so the second pass is its only consumer. Tracking the argmax in one pass,
    or unrolling the passes (the compiler then shares the gathers of both and stores
    them), is several times slower on CPU.
    """
    shape = lists[0][0].shape

    def first_pass(j, best):
        for first, count in lists:
            best = jnp.maximum(best, jnp.where(j < count, score(data, first + j), -jnp.inf))
        return best

    best = jax.lax.fori_loop(0, window, first_pass, jnp.full(shape, -jnp.inf))

    def second_pass(j, at):
        for first, count in lists:
            r = first + j
            at = jnp.maximum(at, jnp.where((j < count) & (score(data, r) >= best), r, -1))
        return at

    return jax.lax.fori_loop(0, window, second_pass, jnp.full(shape, -1, jnp.int32))


def _best_in_lists(score, lists):
    """The entry with the best score in whole lists, one entry of every list per step
    (for a chunk of queries): `(best, at)`, `at = -1` for empty lists."""
    shape = lists[0][0].shape
    longest = jnp.max(jnp.stack([count for _, count in lists]))

    def step(j, carry):
        b, a = carry
        for first, count in lists:
            s = jnp.where(j < count, score(first + j), -jnp.inf)
            better = s > b
            b, a = jnp.where(better, s, b), jnp.where(better, first + j, a)
        return b, a

    init = (jnp.full(shape, -jnp.inf), jnp.full(shape, -1, jnp.int32))
    return jax.lax.fori_loop(0, longest, step, init)


def _over_chunks(mask, chunk: int, body, carry):
    """`carry = body(idx, carry)` over the positions where `mask` holds, `chunk` at a
    time. `idx` is padded with `mask.size` (out of range: gather with `_take`, scatter
    with `mode="drop"`). Free when `mask` holds nowhere."""
    n = mask.shape[0]
    count = jnp.sum(mask, dtype=jnp.int32)

    def run(c):
        pad = -n % chunk
        idx = jnp.nonzero(mask, size=n, fill_value=n)[0].astype(jnp.int32)
        idx = jnp.concatenate([idx, jnp.full((pad,), n, jnp.int32)])

        def step(state):
            i, c = state
            sl = jax.lax.dynamic_slice(idx, (i * chunk,), (chunk,))
            return i + 1, body(sl, c)

        return jax.lax.while_loop(lambda s: s[0] * chunk < count, step, (jnp.int32(0), c))[1]

    return jax.lax.cond(count > 0, run, lambda c: c, carry)


def _take(x, idx):
    """`x[idx]` with indices past the end clipped (the padding of `_over_chunks`)."""
    return x[jnp.minimum(idx, x.shape[0] - 1)]


def _in_cell_order(grid, q):
    """The queries sorted by grid cell (row-major), their cells, and the function that
    puts per-query results back in the input order. Queries of one cell read the same
    lists, so in this order the lists are read from cache."""
    c = _cell_of(grid, q)
    cell = c[:, 1] * grid[2][0] + c[:, 0]
    cell, perm = _sort_by_key(cell, jnp.arange(q.shape[0], dtype=jnp.int32))

    def unsort(x):
        return jnp.zeros_like(x).at[perm].set(x, unique_indices=True)

    return q[perm], cell, unsort


def _bucket(n: int) -> int:
    """The size an axis of `n` is padded to: 8 sizes per doubling, at least 64."""
    if n <= 64:
        return 64
    step = 1 << (n.bit_length() - 4)
    return -(-n // step) * step


def _padded(x, n: int, fill):
    """`x` with rows of `fill` appended up to `_bucket(n)` rows."""
    extra = _bucket(n) - n
    return jnp.concatenate([x, jnp.full((extra,) + x.shape[1:], fill, x.dtype)])


# ----------------------------------------------------------------------------- locate


def _triangle_lists(pts, tri):
    """The triangle lists of the grid: `(grid, starts, maps, owner)`.

    Entries `starts[c]:starts[c+1]` belong to cell `c` (row-major); `owner` is their
    triangle and `maps` six columns `(a, e_1, e_2)` with which the barycentric
    coordinates of $q$ are $\\lambda_1 = (q - a) \\times e_2$,
    $\\lambda_2 = e_1 \\times (q - a)$, $\\lambda_0 = 1 - \\lambda_1 - \\lambda_2$.
    """
    T = tri.shape[0]
    n_cells = max(1, int(_TRI_CELLS * T))
    cap = _TRI_CAPACITY * T
    p0, p1, p2 = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    blo = jnp.minimum(jnp.minimum(p0, p1), p2)
    bhi = jnp.maximum(jnp.maximum(p0, p1), p2)
    lo, size0, dims0 = _make_grid(jnp.min(blo, axis=0), jnp.max(bhi, axis=0), n_cells)
    span = size0 * dims0.astype(size0.dtype)

    def grid_of(dims):
        return lo, span / dims.astype(span.dtype), dims

    def spans(dims):
        g = grid_of(dims)
        c0 = _cell_of(g, blo)
        ext = _cell_of(g, bhi) - c0 + 1
        return c0, ext, jnp.sum(ext[:, 0] * ext[:, 1], dtype=jnp.int32)

    dims = jax.lax.while_loop(
        lambda d: spans(d)[2] > cap,
        lambda d: jnp.maximum((d * 4) // 5, 1),
        dims0,
    )
    c0, ext, total = spans(dims)
    count = ext[:, 0] * ext[:, 1]
    offset = jnp.cumsum(count) - count
    slot = jnp.arange(cap, dtype=jnp.int32)
    owner = jnp.zeros(cap, jnp.int32).at[offset].set(jnp.arange(T, dtype=jnp.int32), mode="drop")
    owner = jax.lax.cummax(owner)
    local = slot - offset[owner]
    ix = c0[owner, 0] + local % ext[owner, 0]
    iy = c0[owner, 1] + local // ext[owner, 0]
    u = p1 - p0
    v = p2 - p0
    det = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    # a triangle of zero area (the padding rows of `pad_mesh`) is in no list
    key = jnp.where((slot < total) & (det[owner] != 0), iy * dims[0] + ix, n_cells)
    key, owner = _sort_by_key(key, owner)
    inv = 1.0 / jnp.where(det != 0, det, 1.0)
    cols = (p0[:, 0], p0[:, 1], u[:, 0] * inv, u[:, 1] * inv, v[:, 0] * inv, v[:, 1] * inv)
    maps = tuple(c[owner] for c in cols)
    return grid_of(dims), _starts(key, n_cells), maps, owner


def _min_barycentric(maps, r, qx, qy):
    """Smallest barycentric coordinate of the queries in the triangles of entries `r`."""
    ax, ay, ux, uy, vx, vy = (_take(m, r) for m in maps)
    dx = qx - ax
    dy = qy - ay
    l1 = dx * vy - dy * vx
    l2 = ux * dy - uy * dx
    return jnp.minimum(jnp.minimum(l1, l2), 1.0 - l1 - l2)


def locate_index(
    points: Float[Array, "n_points 2"],
    triangles: Int[Array, "n_triangles 3"],
    queries: Float[Array, "n_queries 2"],
) -> Int[Array, " n_queries"]:
    """The triangle containing each query, `-1` outside (float64 decisions)."""
    pts = for_predicates(points)
    tol = 64 * float(jnp.finfo(pts.dtype).eps)
    grid, starts, maps, owner = _triangle_lists(pts, triangles)
    q, cell, unsort = _in_cell_order(grid, for_predicates(queries))
    first = starts[cell]
    count = starts[cell + 1] - first
    qx, qy = q[:, 0], q[:, 1]
    finite = jnp.all(jnp.isfinite(q), axis=1)
    at = _best_in_windows(
        lambda m, r: _min_barycentric(m, r, qx, qy), maps, [(first, count)], _TRI_WINDOW
    )
    best = jnp.where(at >= 0, _min_barycentric(maps, at, qx, qy), -jnp.inf)
    # a longer list, or (never seen) a second pass that did not find the best again
    slow = finite & ((count > _TRI_WINDOW) | ((at < 0) & (count > 0)))

    def finish(idx, state):
        b, a = state
        qxi, qyi = _take(qx, idx), _take(qy, idx)
        lists = [(_take(first, idx), jnp.where(idx < q.shape[0], _take(count, idx), 0))]
        bi, ai = _best_in_lists(lambda r: _min_barycentric(maps, r, qxi, qyi), lists)
        return b.at[idx].set(bi, mode="drop"), a.at[idx].set(ai, mode="drop")

    best, at = _over_chunks(slow, _CHUNK, finish, (best, at))
    inside = finite & (at >= 0) & (best >= -tol)
    return unsort(jnp.where(inside, _take(owner, jnp.maximum(at, 0)), -1))


def barycentric(
    points: Float[Array, "n_points 2"],
    triangles: Int[Array, "n_triangles 3"],
    t: Int[Array, " n_queries"],
    queries: Float[Array, "n_queries 2"],
) -> Float[Array, "n_queries 3"]:
    """Barycentric coordinates of the queries in triangles `t`, NaN where `t < 0`.

    $\\lambda_k = \\operatorname{orient}(q, p_{k+1}, p_{k+2}) /
    \\operatorname{orient}(p_0, p_1, p_2)$ (indices mod 3, each coordinate from its own
    determinant), differentiable in `points` and `queries`.
    """
    ok = t >= 0
    p = points[triangles[jnp.maximum(t, 0)]]
    p0, p1, p2 = p[:, 0], p[:, 1], p[:, 2]
    q = jnp.where(ok[:, None], queries.astype(points.dtype), p0)

    def orient(a, b, c):
        return (a[:, 0] - c[:, 0]) * (b[:, 1] - c[:, 1]) - (a[:, 1] - c[:, 1]) * (b[:, 0] - c[:, 0])

    det = orient(p0, p1, p2)
    lam = jnp.stack([orient(q, p1, p2), orient(p0, q, p2), orient(p0, p1, q)], axis=1)
    return jnp.where(ok[:, None], lam / det[:, None], jnp.nan)


_locate_index = jax.jit(locate_index)
_barycentric = jax.jit(barycentric)


def _locate(points, triangles, queries):
    # Padded to a few sizes per doubling, so that similar meshes and query counts share
    # one compiled search: NaN points (unused), triangles `(0, 0, 0)` (zero area: in no
    # list) and NaN queries (outside). Without tracers under `jax.grad`: the search has
    # no derivative, and so its compiled program serves every call.
    pts = jax.lax.stop_gradient(points)
    q = jax.lax.stop_gradient(queries)
    n_q = q.shape[0]
    t = _locate_index(
        _padded(pts, pts.shape[0], jnp.nan),
        _padded(triangles, triangles.shape[0], 0),
        _padded(q, n_q, jnp.nan),
    )[:n_q]
    return t, _barycentric(points, triangles, t, queries)


# ---------------------------------------------------------------------- nearest vertex


def _vertex_lists(pts):
    """The vertex lists of the grid: `(grid, starts, x, y, order)` with the coordinates
    `x, y` of the vertices in cell order and `order` their vertex indices."""
    N = pts.shape[0]
    n_cells = max(1, int(N / _VERT_PER_CELL))
    real = jnp.all(jnp.isfinite(pts), axis=1, keepdims=True)  # NaN rows: `_padded`
    lo = jnp.min(jnp.where(real, pts, jnp.inf), axis=0)
    grid = _make_grid(lo, jnp.max(jnp.where(real, pts, -jnp.inf), axis=0), n_cells)
    c = _cell_of(grid, pts)
    key = jnp.where(real[:, 0], c[:, 1] * grid[2][0] + c[:, 0], n_cells)
    key, order = _sort_by_key(key, jnp.arange(N, dtype=jnp.int32))
    return grid, _starts(key, n_cells), pts[order, 0], pts[order, 1], order


def _block(grid, starts, c, radius: int):
    """The rows of the block of `(2 radius + 1)^2` cells around cells `c`, clipped to the
    grid, as `(first, count)` ranges of the vertex lists: a row of cells is one range."""
    lo, size, dims = grid
    x0 = jnp.maximum(c[:, 0] - radius, 0)
    x1 = jnp.minimum(c[:, 0] + radius, dims[0] - 1)
    rows = []
    for dy in range(-radius, radius + 1):
        y = c[:, 1] + dy
        inside = (y >= 0) & (y < dims[1])
        yc = jnp.clip(y, 0, dims[1] - 1)
        first = starts[yc * dims[0] + x0]
        rows.append((first, jnp.where(inside, starts[yc * dims[0] + x1 + 1] - first, 0)))
    return rows


def _block_gap(grid, c, q, radius: int):
    """The distance from each query to the nearest side of its block (`_block`) that has
    cells beyond it: every vertex outside the block is at least that far away."""
    lo, size, dims = grid
    blo = lo[None] + (c - radius).astype(q.dtype) * size[None]
    bhi = lo[None] + (c + radius + 1).astype(q.dtype) * size[None]
    sides = [
        jnp.where(c[:, 0] > radius, q[:, 0] - blo[:, 0], jnp.inf),
        jnp.where(c[:, 1] > radius, q[:, 1] - blo[:, 1], jnp.inf),
        jnp.where(c[:, 0] < dims[0] - 1 - radius, bhi[:, 0] - q[:, 0], jnp.inf),
        jnp.where(c[:, 1] < dims[1] - 1 - radius, bhi[:, 1] - q[:, 1], jnp.inf),
    ]
    gap = jnp.maximum(jnp.min(jnp.stack(sides, axis=1), axis=1), 0.0)
    # a vertex on a cell border may round into the cell beyond: keep a relative margin
    return gap * (1.0 - 1e-9)


def nearest_index(
    points: Float[Array, "n_points 2"], queries: Float[Array, "n_queries 2"]
) -> Int[Array, " n_queries"]:
    """The nearest point to each query, `-1` for a query that is not finite."""
    pts = for_predicates(points)
    N = pts.shape[0]
    grid, starts, xs, ys, order = _vertex_lists(pts)
    # (sorting the queries by cell, as `locate_index` does, did not pay here: the vertex
    # lists are small enough to stay in cache)
    q = for_predicates(queries)
    c = _cell_of(grid, q)
    qx, qy = q[:, 0], q[:, 1]
    finite = jnp.all(jnp.isfinite(q), axis=1)

    def neg_d2(xy, r, qx, qy):
        return -((_take(xy[0], r) - qx) ** 2 + (_take(xy[1], r) - qy) ** 2)

    rows = _block(grid, starts, c, 1)
    at = _best_in_windows(lambda xy, r: neg_d2(xy, r, qx, qy), (xs, ys), rows, _VERT_WINDOW)
    fits = jnp.all(jnp.stack([n <= _VERT_WINDOW for _, n in rows]), axis=0)
    d2 = -neg_d2((xs, ys), at, qx, qy)
    sure = fits & (at >= 0) & (d2 < _block_gap(grid, c, q, 1) ** 2)

    def wider(idx, state):
        a, s = state
        qi = jnp.stack([_take(qx, idx), _take(qy, idx)], axis=1)
        ci = _take(c, idx)
        bi, ai = _best_in_lists(
            lambda r: neg_d2((xs, ys), r, qi[:, 0], qi[:, 1]), _block(grid, starts, ci, 2)
        )
        si = (ai >= 0) & (-bi < _block_gap(grid, ci, qi, 2) ** 2)
        return a.at[idx].set(ai, mode="drop"), s.at[idx].set(si, mode="drop")

    at, sure = _over_chunks(finite & ~sure, _CHUNK, wider, (at, sure))

    def scan_all(idx, a):
        dx = _take(qx, idx)[:, None] - xs[None, :]
        dy = _take(qy, idx)[:, None] - ys[None, :]
        d2 = dx * dx + dy * dy
        d2 = jnp.where(jnp.isnan(d2), jnp.inf, d2)  # the padding rows
        b = jnp.min(d2, axis=1)
        ai = jnp.max(jnp.where(d2 <= b[:, None], jnp.arange(N, dtype=jnp.int32)[None], -1), axis=1)
        return a.at[idx].set(ai, mode="drop")

    chunk = max(8, min(32, _SCAN // N))
    at = _over_chunks(finite & ~sure, chunk, scan_all, at)
    return jnp.where(finite, _take(order, jnp.maximum(at, 0)), -1)


_nearest_index = jax.jit(nearest_index)


def _nearest(points, queries):
    pts = jax.lax.stop_gradient(points)
    n_q = queries.shape[0]
    out = _nearest_index(_padded(pts, pts.shape[0], jnp.nan), _padded(queries, n_q, jnp.nan))
    return out[:n_q]


# ------------------------------------------------------------------------- public API


def _as_queries(queries) -> Array:
    shape = jnp.shape(queries)
    if len(shape) != 2 or shape[1] != 2:
        raise ValueError(f"`queries` must have shape (n_queries, 2), got {tuple(shape)}.")
    q = jnp.asarray(queries)
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    return q


def locate(
    mesh: Mesh, queries: Float[ArrayLike, "..."]
) -> tuple[Int[Array, " n_queries"], Float[Array, "n_queries 3"]]:
    """The triangle of `mesh` holding each query, and the barycentric coordinates there.

    Point location by a uniform grid whose cells list the triangles that meet them: the
    plane partitioned into regions, each with the few triangles that can answer a query
    there (``000_6d9cd82716772d5f.txt`` "Post Office Problem"). Exact for any valid
    triangulation, non-convex domains and holes included: a query inside a triangle
    finds it; one on an edge or a vertex gets one of the triangles there, with every
    coordinate $\\ge -64\\,\\varepsilon$ (a query outside by less than that counts as
    on the edge); one outside every triangle, or not finite, gets `-1`. The coordinates
    $\\lambda_k = \\operatorname{orient}(q, p_{k+1}, p_{k+2}) /
    \\operatorname{orient}(p_0, p_1, p_2)$ are differentiable in `mesh.points` and
    `queries`; the choice of triangle is piecewise constant and carries no derivative.
    The decisions are taken in float64. Jit-compiled; the mesh and the queries are padded
    to one of 8 sizes per doubling, so similar sizes share one compilation.

    **Arguments:**

    - `mesh`: a `Mesh`.
    - `queries`: `(n_queries, 2)` points.

    **Returns:** `(triangle, barycentric)`: `(n_queries,)` int32 triangle indices (`-1`
    outside), and `(n_queries, 3)` coordinates in the order of `mesh.triangles[t]` (NaN
    outside).

    **Raises:** `ValueError` if `queries` is not of shape `(n_queries, 2)`.
    """
    return _locate(mesh.points, mesh.triangles, _as_queries(queries))


def nearest_vertex(mesh: Mesh, queries: Float[ArrayLike, "..."]) -> Int[Array, " n_queries"]:
    """The vertex of `mesh` nearest to each query: the post office problem.

    ``000_6d9cd82716772d5f.txt`` "Post Office Problem": the nearest site is the one whose
    Voronoi cell $VP(i) = \\{q : \\|q - p_i\\| \\le \\|q - p_j\\|\\ \\forall j\\}$ contains
    $q$. Answered by a uniform grid of vertex lists: the nearest vertex in the
    $3\\times 3$ cells around $q$ is the nearest of all when it is closer than the border
    of that block; a query without that certificate searches $5\\times 5$ cells, then
    (in a hole, far outside the mesh) every vertex. Exact for any mesh, Delaunay or not
    (only the points are used); of tied vertices, any one. Jit-compiled and padded as in
    `locate`.

    **Arguments:**

    - `mesh`: a `Mesh`.
    - `queries`: `(n_queries, 2)` points.

    **Returns:** `(n_queries,)` int32 vertex indices, `-1` for a query that is not finite.

    **Raises:** `ValueError` if `queries` is not of shape `(n_queries, 2)`.
    """
    return _nearest(mesh.points, _as_queries(queries))


def interpolate(
    mesh: Mesh, values: Float[ArrayLike, "..."], queries: Float[ArrayLike, "..."]
) -> Float[Array, " n_queries *k"]:
    """The P1 interpolant of per-vertex `values` at the queries.

    $f_I(q) = \\sum_k \\lambda_k(q)\\, f(p_{t_k})$ on the triangle $t$ that contains $q$
    (`locate`): the piecewise linear interpolant $f_{I,\\mathcal{T}}$ of
    ``002_37b963742fc69a97.txt`` §2, which reproduces affine functions; NaN outside the
    mesh. Differentiable in `values` (the derivative is the barycentric weights) and in
    `mesh.points` (through the coordinates, the located triangles held fixed).

    **Arguments:**

    - `mesh`: a `Mesh`.
    - `values`: `(n_points,)` or `(n_points, k)` values at the vertices.
    - `queries`: `(n_queries, 2)` points.

    **Returns:** `(n_queries,)` or `(n_queries, k)`.

    **Raises:** `ValueError` if `values` does not have one row per vertex or (when not
    traced) is not finite, or if `queries` is not of shape `(n_queries, 2)`.
    """
    q = _as_queries(queries)
    v = nodal_values(values, mesh.n_points, max_ndim=2)
    if not jnp.issubdtype(v.dtype, jnp.floating):
        v = v.astype(mesh.points.dtype)
    t, lam = _locate(mesh.points, mesh.triangles, q)
    return _combine(mesh.triangles, v, t, lam)


@jax.jit
def _combine(triangles, values, t, lam):
    ok = t >= 0
    dtype = jnp.promote_types(values.dtype, lam.dtype)
    vt = values[triangles[jnp.maximum(t, 0)]].astype(dtype)  # (Q, 3) or (Q, 3, k)
    w = jnp.where(ok[:, None], lam, 0.0).astype(dtype)
    w = w.reshape(w.shape + (1,) * (vt.ndim - 2))
    out = jnp.sum(w * vt, axis=1)
    return jnp.where(ok.reshape(ok.shape + (1,) * (out.ndim - 1)), out, jnp.nan)
