"""Lawson edge flips: a parallel, jit-compiled implementation and a sequential oracle.

One pass (``000_6d9cd82716772d5f.txt`` "The Lawson Flip algorithm"):

1. every unconstrained interior edge is tested: with $t = (a, b, c)$ and the triangle
   $s$ across edge $bc$ holding the fourth point $d$, the edge is *illegal* when the
   lifted $d'$ lies strictly below the plane through $a', b', c'$ (the in-circle test for
   $u=\\|x\\|^2$; the lifted-plane test of ``002_37b963742fc69a97.txt`` §2, Theorem 2.6 for
   a convex $u$ and Theorem 2.4 for $x^T H x$) and the quadrilateral $abdc$ is strictly
   convex;
2. a conflict-free batch is chosen: each triangle votes for its illegal edge of smallest
   pseudo-random priority, and an edge is flipped when both of its triangles voted for
   it. The globally smallest candidate always wins both votes, so every pass with a
   violation flips at least one edge; the priorities are re-hashed every pass so chains
   of candidates do not serialise;
3. the whole batch is flipped at once (the two triangle rows are rewritten in place, so
   the triangle count is unchanged) and adjacency is repaired with one vectorised remap.

Passes repeat in a `lax.while_loop` until none remains. Every flip lowers the lifted
surface strictly, so an edge once flipped away never returns and at most
$\\binom{n}{2}$ flips happen in total (seed 000, "Termination"); a batch of disjoint flips
is a sequence of such flips. Ties (relative to `rtol`) are never flipped, so the loop also
ends on cocircular input.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Int

from ._dtype import cast_floating, for_predicates, predicate_dtype
from ._fast import compact_indices, corner_xy
from ._functions import AbstractConvexFunction, SquaredNorm, as_convex_function
from ._geometry import lifted_orient, lifted_orient_rel, orient2d
from ._mesh import Mesh


DEFAULT_RTOL = 1e-10
"""Relative tolerance of the flip predicates: a determinant must exceed `rtol` times its
permanent. Large enough that scaling the coordinates by $10^{\\pm 6}$ or shifting them by
$10^3$ does not change a decision, small enough to be far below any real violation."""

# NumPy, not JAX: a JAX array made at import would start JAX's backend, and
# `jax.distributed.initialize` must run before that (`_shard.py`)
_NEXT = np.array([1, 2, 0], dtype=np.int32)
_PREV = np.array([2, 0, 1], dtype=np.int32)


def _hash32(x: Array) -> Array:
    """A 32-bit integer mix (lowbias32), elementwise on uint32."""
    x = x ^ (x >> jnp.uint32(16))
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> jnp.uint32(15))
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> jnp.uint32(16))


def is_illegal(a, b, c, d, lift: AbstractConvexFunction, rtol):
    """Whether edge $bc$ of $t=(a,b,c)$, with opposite point $d$, must be flipped.

    Illegal means: $d'$ strictly below the lifted plane of $t$ (beyond `rtol`) and both
    triangles after the flip, $(a, b, d)$ and $(a, d, c)$, strictly counter-clockwise.
    Works on NumPy and JAX arrays of shape `(..., 2)` alike.
    """
    det, perm = lifted_orient(
        a, b, c, d, lift.bregman(a, d), lift.bregman(b, d), lift.bregman(c, d)
    )
    o1, p1 = orient2d(a, b, d)
    o2, p2 = orient2d(a, d, c)
    return (det > rtol * perm) & (o1 > rtol * p1) & (o2 > rtol * p2)


def _opposite(tri, nbr):
    """For every half-edge $(t, k)$: the neighbour $s$ across it (`-1` on the boundary)
    and the vertex $d$ of $s$ opposite the shared edge, found as the vertex sum of $s$
    minus the two shared vertices (one gather of a `(T,)` array instead of the
    `(T, 3, 3)` neighbour rows)."""
    total = jnp.sum(tri, axis=1, dtype=tri.dtype)
    d = total[jnp.maximum(nbr, 0)] - tri[:, _NEXT] - tri[:, _PREV]
    return nbr, d


_SMALL_CAPACITY = 1024
"""Buffer of the passes of `flip_to_delaunay` that have at most this many candidates."""


def default_capacity(n_triangles: int) -> int:
    """Default number of candidate edges one pass may flip: $\\max(1024, T/8)$, at most $3T$."""
    return int(min(3 * n_triangles, max(1024, n_triangles // 8)))


def _illegal_xy(a, b, c, d, lift: AbstractConvexFunction, rtol):
    """`is_illegal` on points given as `(x, y)` pairs of same-shape arrays (no `(..., 2)`
    arrays: XLA's CPU loops vectorise over the separate coordinates).

    Evaluated in float64 for float32 points (`_dtype.py`): a float32 determinant's
    rounding error is far above `rtol`, and a wrong decision could flip back and forth
    or invert a triangle."""
    a, b, c, d = (tuple(for_predicates(x) for x in v) for v in (a, b, c, d))
    rtol = for_predicates(jnp.asarray(rtol))
    if not isinstance(lift, SquaredNorm):
        lift = cast_floating(lift, predicate_dtype())
    adx, ady = a[0] - d[0], a[1] - d[1]
    bdx, bdy = b[0] - d[0], b[1] - d[1]
    cdx, cdy = c[0] - d[0], c[1] - d[1]
    if isinstance(lift, SquaredNorm):
        ha, hb, hc = adx * adx + ady * ady, bdx * bdx + bdy * bdy, cdx * cdx + cdy * cdy
    else:
        dv = jnp.stack(d, -1)
        ha, hb, hc = (lift.bregman(jnp.stack(x, -1), dv) for x in (a, b, c))
    det, perm = lifted_orient_rel(adx, ady, bdx, bdy, cdx, cdy, ha, hb, hc)
    # orient(a, b, d) and orient(a, d, c), each relative to its last point (`orient2d`)
    o1, p1 = adx * bdy, ady * bdx
    acx, acy = a[0] - c[0], a[1] - c[1]
    o2, p2 = acx * (d[1] - c[1]), acy * (d[0] - c[0])
    return (
        (det > rtol * perm)
        & (o1 - p1 > rtol * (jnp.abs(o1) + jnp.abs(p1)))
        & (o2 - p2 > rtol * (jnp.abs(o2) + jnp.abs(p2)))
    )


def _candidates(mesh: Mesh, lift: AbstractConvexFunction, rtol):
    """`(s, d, mask)`: neighbours, opposite vertices and the `(T, 3)` mask of illegal
    unconstrained interior edges, each edge counted once (by its lower-index triangle)."""
    tri = mesh.triangles
    s, d = _opposite(tri, mesh.neighbors)
    t = jnp.arange(tri.shape[0], dtype=jnp.int32)[:, None]
    owner = (s >= 0) & (t < s) & ~mesh.constrained
    xs, ys = corner_xy(mesh.points, tri)
    px, py = mesh.points[:, 0], mesh.points[:, 1]
    cols = []
    for k in range(3):
        i1, i2 = (k + 1) % 3, (k + 2) % 3
        dk = d[:, k]
        cols.append(
            _illegal_xy(
                (xs[k], ys[k]), (xs[i1], ys[i1]), (xs[i2], ys[i2]), (px[dk], py[dk]), lift, rtol
            )
        )
    return s, d, owner & jnp.stack(cols, axis=-1)


def _flip_pass(
    mesh: Mesh, lift: AbstractConvexFunction, rtol, pass_index, capacity: int, candidates=None
):
    """One pass. With `candidates` (`_candidates(mesh, lift, rtol)`, already computed),
    also returns the candidates of the new mesh, updated locally."""
    tri = mesh.triangles
    nbr = mesh.neighbors
    con = mesh.constrained
    T = tri.shape[0]
    s, d, cand = _candidates(mesh, lift, rtol) if candidates is None else candidates
    cand = cand.reshape(-1)

    # Compact the candidates into a fixed-capacity buffer, so that the flip itself costs
    # O(capacity) instead of O(T). Candidates beyond the capacity wait for a later pass.
    K = capacity
    e, valid, _ = compact_indices(cand, K)
    e = jnp.where(valid, e, 0)
    te = e // 3
    ke = e % 3
    se = jnp.maximum(s.reshape(-1)[e], 0)
    je = jnp.argmax(nbr[se] == te[:, None], axis=-1).astype(jnp.int32)  # slot of t in s
    ae = tri[te, ke]
    nk, pk = (ke + 1) % 3, (ke + 2) % 3  # _NEXT[ke], _PREV[ke]
    be = tri[te, nk]
    ce = tri[te, pk]
    de = d.reshape(-1)[e]

    # Conflict-free batch: each triangle votes for its candidate of smallest
    # (hash, edge id); a candidate wins when both of its triangles vote for it.
    salt = jnp.asarray(pass_index, dtype=jnp.uint32) * jnp.uint32(0x9E3779B9)
    big_h = jnp.uint32(0xFFFFFFFF)
    h = jnp.where(valid, _hash32(e.astype(jnp.uint32) ^ salt), big_h)
    tv = jnp.where(valid, te, T)  # index T is out of range: dropped by the scatters
    sv = jnp.where(valid, se, T)
    best_h = jnp.full(T, big_h).at[tv].min(h, mode="drop").at[sv].min(h, mode="drop")
    ok_t = valid & (best_h[te] == h)
    ok_s = valid & (best_h[se] == h)
    big_i = jnp.int32(3 * T)
    best_i = (
        jnp.full(T, big_i)
        .at[tv]
        .min(jnp.where(ok_t, e, big_i), mode="drop")
        .at[sv]
        .min(jnp.where(ok_s, e, big_i), mode="drop")
    )
    sel = ok_t & ok_s & (best_i[te] == e) & (best_i[se] == e)
    n_sel = jnp.sum(sel, dtype=jnp.int32)

    # New rows. t: (a, b, c), s: (d, c, b) rotated by j. After the flip
    # t' = (a, b, d), s' = (d, c, a); outer neighbours move with their edges.
    nj, pj = (je + 1) % 3, (je + 2) % 3
    n_ab = nbr[te, pk]
    n_ca = nbr[te, nk]
    n_bd = nbr[se, nj]
    n_dc = nbr[se, pj]
    c_ab = con[te, pk]
    c_ca = con[te, nk]
    c_bd = con[se, nj]
    c_dc = con[se, pj]
    false = jnp.zeros_like(c_ab)
    it = jnp.where(sel, te, T)
    is_ = jnp.where(sel, se, T)
    tri = (
        tri.at[it]
        .set(jnp.stack([ae, be, de], axis=-1), mode="drop")
        .at[is_]
        .set(jnp.stack([de, ce, ae], axis=-1), mode="drop")
    )
    nbr = (
        nbr.at[it]
        .set(jnp.stack([n_bd, se, n_ab], axis=-1), mode="drop")
        .at[is_]
        .set(jnp.stack([n_ca, te, n_dc], axis=-1), mode="drop")
    )
    con = (
        con.at[it]
        .set(jnp.stack([c_bd, false, c_ab], axis=-1), mode="drop")
        .at[is_]
        .set(jnp.stack([c_ca, false, c_dc], axis=-1), mode="drop")
    )

    # Repair adjacency on the rows a flip can touch (the two flipped triangles and their
    # four outer neighbours): a reference to a flipped triangle x stays if x still holds
    # the shared edge, otherwise the edge moved to x's partner. Rows listed twice get the
    # same value, and the rewritten rows (filled with pre-flip ids above) are fixed too.
    partner = jnp.full(T, -1, dtype=jnp.int32).at[it].set(se, mode="drop")
    partner = partner.at[is_].set(te, mode="drop")
    rows = jnp.concatenate([te, se, n_ab, n_ca, n_bd, n_dc])
    keep = jnp.tile(sel, 6) & (rows >= 0)
    rows_safe = jnp.where(keep, rows, 0)
    x = nbr[rows_safe]  # (6K, 3)
    xs = jnp.maximum(x, 0)
    moved = (x >= 0) & (partner[xs] >= 0)
    row_tri = tri[rows_safe]
    e0 = row_tri[:, _NEXT][:, :, None]
    e1 = row_tri[:, _PREV][:, :, None]
    other = tri[xs]  # (6K, 3, 3)
    holds = jnp.any(other == e0, axis=-1) & jnp.any(other == e1, axis=-1)
    fixed = jnp.where(moved & ~holds, partner[xs], x)
    nbr = nbr.at[jnp.where(keep, rows, T)].set(fixed, mode="drop")
    new = mesh.replace(triangles=tri, neighbors=nbr, constrained=con)
    if candidates is None:
        return new, n_sel
    # The points do not move while flipping, so only edges of the rewritten rows and of
    # their outer neighbours can change status; every such edge joins two of these
    # rows, so re-testing the listed rows updates the candidates in O(capacity), not
    # O(T) (the edge's status lives in its lower-index row, which is listed too).
    d_rows, c_rows = _candidates_of_rows(new, rows_safe, lift, rtol)
    dst = jnp.where(keep, rows, T)
    d = d.at[dst].set(d_rows, mode="drop")
    cand = cand.reshape(T, 3).at[dst].set(c_rows, mode="drop")
    return new, n_sel, (nbr, d, cand)


def _candidates_of_rows(mesh: Mesh, rows, lift, rtol):
    """`_candidates` restricted to the triangle rows `rows`: `(d, mask)`, each
    `(len(rows), 3)`."""
    tri = mesh.triangles
    r_tri = tri[rows]
    r_nbr = mesh.neighbors[rows]
    total = jnp.sum(tri[jnp.maximum(r_nbr, 0)], axis=-1, dtype=tri.dtype)
    d = total - r_tri[:, _NEXT] - r_tri[:, _PREV]
    owner = (r_nbr >= 0) & (rows[:, None] < r_nbr) & ~mesh.constrained[rows]
    px, py = mesh.points[:, 0], mesh.points[:, 1]
    a = (px[r_tri], py[r_tri])
    b = (px[r_tri[:, _NEXT]], py[r_tri[:, _NEXT]])
    c = (px[r_tri[:, _PREV]], py[r_tri[:, _PREV]])
    return d, owner & _illegal_xy(a, b, c, (px[d], py[d]), lift, rtol)


def count_illegal(mesh: Mesh, lift=None, *, rtol: float = DEFAULT_RTOL) -> Int[Array, ""]:
    """Number of unconstrained interior edges that are not locally Delaunay for `lift`.

    Zero means the mesh is Delaunay (for `lift`): locally Delaunay everywhere is globally
    Delaunay (``000_6d9cd82716772d5f.txt`` "The result is a DT").
    """
    lift = as_convex_function(lift)
    return _count_illegal(mesh, lift, jnp.asarray(rtol, dtype=mesh.points.dtype))


@eqx.filter_jit
def _count_illegal(mesh, lift, rtol):
    _, _, cand = _candidates(mesh, lift, rtol)
    return jnp.sum(cand, dtype=jnp.int32)


def flip_pass(
    mesh: Mesh,
    lift=None,
    *,
    rtol: float = DEFAULT_RTOL,
    pass_index: int | Int[ArrayLike, ""] = 0,
    capacity: int | None = None,
) -> tuple[Mesh, Int[Array, ""]]:
    """One parallel Lawson pass: flip a conflict-free batch of illegal edges.

    **Arguments:**

    - `mesh`: the triangulation.
    - `lift`: `None` (Delaunay, $u = \\|x\\|^2$), a `(2, 2)` matrix $H$ ($DT_H$), an
      `AbstractConvexFunction` or a convex callable ($DT_u$).
    - `rtol`: relative tolerance of the predicates; ties are never flipped.
    - `pass_index`: salt of the batch priorities (use a new value per pass).
    - `capacity`: most candidate edges considered in one pass (static; default
      `default_capacity(T)`); the rest wait for the next pass.

    **Returns:** `(mesh, n_flipped)`, the same shapes as the input.
    """
    lift = as_convex_function(lift)
    dtype = mesh.points.dtype
    capacity = _check_capacity(capacity, mesh.n_triangles)
    return _jit_flip_pass(
        mesh, lift, jnp.asarray(rtol, dtype=dtype), jnp.asarray(pass_index), capacity
    )


def _check_capacity(capacity, n_triangles):
    if capacity is None:
        return default_capacity(n_triangles)
    if not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"`capacity` must be a positive integer, got {capacity!r}.")
    return min(capacity, 3 * n_triangles)


@eqx.filter_jit
def _jit_flip_pass(mesh, lift, rtol, pass_index, capacity):
    return _flip_pass(mesh, lift, rtol, pass_index, capacity)


def flip_to_delaunay(
    mesh: Mesh,
    lift=None,
    *,
    rtol: float = DEFAULT_RTOL,
    max_passes: int | None = None,
    capacity: int | None = None,
) -> tuple[Mesh, Int[Array, ""]]:
    """Flip until every unconstrained edge is locally Delaunay (jit-compiled Lawson flips).

    For $u = \\|x\\|^2$ the result is the (constrained) Delaunay triangulation of the
    points (``000_6d9cd82716772d5f.txt``, Theorem of "The Lawson Flip algorithm"); for a
    convex $u$ or a metric $H$, the lifted-plane criterion gives $DT_u$ / $DT_H$
    (``002_37b963742fc69a97.txt`` §2, Theorems 2.4 and 2.6). Compiles once per mesh shape
    and lift type; connectivity changes never retrace.

    **Arguments:**

    - `mesh`: any valid triangulation.
    - `lift`: as in `flip_pass`.
    - `rtol`: relative tolerance of the predicates.
    - `max_passes`: safety cap on the number of passes (default: $3T + 100$; never reached
      in exact arithmetic since each pass flips at least one edge and the flips are
      bounded by $\\binom{n}{2}$).
    - `capacity`: as in `flip_pass`.

    **Returns:** `(mesh, n_flips)` with `n_flips` the total number of flips.
    """
    lift = as_convex_function(lift)
    if max_passes is None:
        max_passes = 3 * mesh.n_triangles + 100
    if not (isinstance(rtol, float | int) and rtol >= 0):
        raise ValueError(f"`rtol` must be a non-negative number, got {rtol!r}.")
    dtype = mesh.points.dtype
    capacity = _check_capacity(capacity, mesh.n_triangles)
    return _flip_loop(mesh, lift, jnp.asarray(rtol, dtype=dtype), jnp.asarray(max_passes), capacity)


@eqx.filter_jit
def _flip_loop(mesh, lift, rtol, max_passes, capacity):
    # one full candidate test, then each pass flips the candidates and re-tests only the
    # rows it touched; a mesh that is already Delaunay (most calls inside an
    # optimisation, once it has settled) costs the one test and no pass
    def cond(carry):
        _, cand, passes, _ = carry
        return jnp.any(cand[2]) & (passes < max_passes)

    small = min(_SMALL_CAPACITY, capacity)

    def body(carry):
        m, cand, passes, total = carry
        if small < capacity:
            # the usual late pass has a few candidates: a small buffer is much cheaper
            m, n, cand = jax.lax.cond(
                jnp.sum(cand[2], dtype=jnp.int32) <= small,
                lambda m: _flip_pass(m, lift, rtol, passes, small, cand),
                lambda m: _flip_pass(m, lift, rtol, passes, capacity, cand),
                m,
            )
        else:
            m, n, cand = _flip_pass(m, lift, rtol, passes, capacity, cand)
        return m, cand, passes + 1, total + n

    init = (
        mesh,
        _candidates(mesh, lift, rtol),
        jnp.asarray(0, dtype=max_passes.dtype),
        jnp.int32(0),
    )
    mesh, _, _, total = jax.lax.while_loop(cond, body, init)
    return mesh, total


def flip_to_delaunay_reference(mesh: Mesh, lift=None, *, rtol: float = DEFAULT_RTOL):
    """Plain sequential Lawson flips on the host: the test oracle for `flip_to_delaunay`.

    A stack of edges; an illegal edge is flipped and the four outer edges of its
    quadrilateral are pushed again. Same predicate as the parallel version.

    **Returns:** `(triangles, n_flips)` with `triangles` a NumPy `(n_triangles, 3)` array.
    """
    lift = as_convex_function(lift)
    pts = np.asarray(mesh.points)
    tris = [tuple(int(v) for v in row) for row in np.asarray(mesh.triangles)]
    constrained = {tuple(sorted(e)) for e in mesh.constrained_edges().tolist()}
    # directed edge (u, v) -> triangle index holding it with the interior on its left
    owner: dict[tuple[int, int], int] = {}
    for ti, (p, q, r) in enumerate(tris):
        owner[(p, q)] = ti
        owner[(q, r)] = ti
        owner[(r, p)] = ti
    stack = [e for e in owner if e[0] < e[1]]
    flips = 0
    while stack:
        b, c = stack.pop()
        if (b, c) not in owner or (c, b) not in owner or tuple(sorted((b, c))) in constrained:
            continue
        t = owner[(b, c)]
        s = owner[(c, b)]
        a = next(v for v in tris[t] if v not in (b, c))
        d = next(v for v in tris[s] if v not in (b, c))
        if not bool(is_illegal(pts[a], pts[b], pts[c], pts[d], lift, rtol)):
            continue
        for e in ((a, b), (b, c), (c, a)):
            owner.pop(e, None)
        for e in ((d, c), (c, b), (b, d)):
            owner.pop(e, None)
        tris[t] = (a, b, d)
        tris[s] = (d, c, a)
        for e in ((a, b), (b, d), (d, a)):
            owner[e] = t
        for e in ((d, c), (c, a), (a, d)):
            owner[e] = s
        flips += 1
        stack.extend([(a, b), (b, d), (d, c), (c, a)])
    return np.asarray(tris, dtype=np.int64), flips
