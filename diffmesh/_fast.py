"""Single-pass kernels for the hot paths of the optimisation loop.

Each kernel reads the corner coordinates of every triangle once and produces everything an
iteration needs from that pass, with at most one scatter to the vertices. They compute the
same quantities as the reference functions they stand in for (`odt_energy_closed_form`,
`jax.grad` of it and `odt_update`; `min_angle`, `count_inverted`, `local_spacing`) and are
tested against them to 1e-12 (tests/test_fast.py).

Why a separate layout: on XLA's CPU backend, `(T, 3, 2)` arrays combined with
`jnp.roll` / `jnp.stack` across the corner axis fuse into loops that do not vectorise:
a concatenation along the minor axis is evaluated inside the producer loop, one branch
per element, and shared terms are recomputed per output column. Measured at N = 1e5:
33 ms for the ODT energy, gradient and update written that way, 7.3 ms with one `(T,)`
array per corner coordinate and one scatter of per-triangle values (benchmarks/README.md,
"where the time goes").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._dtype import for_predicates
from ._mesh import is_padding


def corner_xy(points, triangles):
    """`(xs, ys)`: for each corner k, the `(n_triangles,)` x and y coordinates."""
    px, py = points[:, 0], points[:, 1]
    xy = (
        tuple(px[triangles[:, k]] for k in range(3)),
        tuple(py[triangles[:, k]] for k in range(3)),
    )
    # materialised once: left to itself XLA may fuse a gather into every consumer and
    # redo it there (measured: 20-30 ms instead of 4 for `loop_metrics` at N = 1e5)
    return jax.lax.optimization_barrier(xy)


def scatter_columns(columns, triangles, n_points: int):
    """Sum per-corner values to the vertices: `columns[c][k]` is the `(T,)` value of
    column `c` at corner `k` (or one `(T,)` array for all three corners). Returns
    `(n_points, n_columns)`.

    One block per corner, added by three chained scatters, each block stacked along
    its leading axis and transposed: XLA evaluates a concatenation along the minor axis
    inside the producer loop, one branch per element (measured at N = 1e5 for the fan
    moments: 20 ms with one concatenated `(3T, 4)` block, 15 ms with `(T, 4)` blocks
    stacked on the last axis, 12 ms like this).
    """
    out = jnp.zeros((n_points, len(columns)), dtype=jnp.result_type(*jax.tree.leaves(columns)))
    for k in range(3):
        block = jnp.stack([col[k] if isinstance(col, tuple | list) else col for col in columns])
        out = out.at[triangles[:, k]].add(block.T)
    return out


def odt_closed_form_fused(
    points: Float[Array, "n_points 2"],
    triangles: Int[Array, "n_triangles 3"],
    boundary_triangles: Bool[Array, " n_triangles"],
):
    """The closed-form ODT energy ($u = \\|x\\|^2$, $\\rho = 1$), its gradient at interior
    vertices and the ODT vertex update, in one pass with one scatter of per-triangle
    values.

    $E = \\sum_\\tau \\frac{|\\tau|}{12} S_\\tau$ with $S_\\tau = \\sum_{e\\subset\\tau}\\ell_e^2$
    (``001_29beb783ef663dcb.txt`` Lemma 5). The update is
    $p_i^* = \\sum_{\\tau\\ni p_i} |\\tau|\\,c'_\\tau / \\sum_{\\tau \\ni p_i} |\\tau|$ with $c'$ the
    circumcenter, or the centroid for an obtuse triangle in `boundary_triangles`
    (as `odt_update`). At an interior vertex the gradient is
    $\\nabla_{p_i} E = \\tfrac23 \\sum_{\\tau \\ni p_i} |\\tau|\\,(p_i - c_\\tau)$: the seed's gradient
    $\\frac13\\sum(\\nabla_{p_i}|\\tau|(u_j + u_k) + 2|\\tau| p_i)$
    (``000_6d9cd82716772d5f.txt``, ODT, using $\\sum_{\\tau\\ni p_i}\\nabla_{p_i}|\\tau| = 0$ in a
    closed star) with its minimiser $p_i^*$ written in. Every value scattered is a
    per-triangle one, so nothing is computed per corner.

    **Returns:** `(energy, gradient (N, 2), update (N, 2))`. The gradient rows of boundary
    vertices are not the energy's (the star is open there); a vertex in no triangle
    keeps its position.
    """
    n = points.shape[0]
    xs, ys = corner_xy(points, triangles)
    e1x, e1y = xs[1] - xs[0], ys[1] - ys[0]
    e2x, e2y = xs[2] - xs[0], ys[2] - ys[0]
    fx, fy = xs[2] - xs[1], ys[2] - ys[1]
    two_area = e1x * e2y - e1y * e2x
    area = 0.5 * two_area
    l1 = e1x * e1x + e1y * e1y
    l2 = e2x * e2x + e2y * e2y
    l3 = fx * fx + fy * fy
    energy = jnp.sum(area * (l1 + l2 + l3)) / 12.0
    # a zero-area triangle (a padding row `(v, v, v)`, `pad_mesh`) has weight 0: its
    # circumcenter is taken at p0 instead of 0/0, which would spread NaN to its vertex
    denom2 = 2.0 * jnp.where(two_area == 0, 1.0, two_area)
    ux = (e2y * l1 - e1y * l2) / denom2  # circumcenter - p0, as `circumcenters`
    uy = (e1x * l2 - e2x * l1) / denom2
    # obtuse at a corner: the two edges leaving it have a negative dot product
    obtuse = (e1x * e2x + e1y * e2y < 0) | (fx * e1x + fy * e1y > 0) | (fx * e2x + fy * e2y < 0)
    centroid = boundary_triangles & obtuse
    vx = jnp.where(centroid, (e1x + e2x) / 3.0, ux)
    vy = jnp.where(centroid, (e1y + e2y) / 3.0, uy)
    cols = [area, area * (xs[0] + vx), area * (ys[0] + vy), area * (ux - vx), area * (uy - vy)]
    sums = scatter_columns(cols, triangles, n)
    denom = sums[:, 0]
    num = sums[:, 1:3]
    safe = jnp.where(denom > 0, denom, 1.0)
    update = jnp.where((denom > 0)[:, None], num / safe[:, None], points)
    grad = (2.0 / 3.0) * (denom[:, None] * points - num - sums[:, 3:5])
    return energy, grad, update


def loop_metrics(
    points: Float[Array, "n_points 2"],
    triangles: Int[Array, "n_triangles 3"],
    displacement: Float[Array, " n_points"],
    rtol: float = 1e-12,
    mask: Bool[Array, " n_triangles"] | None = None,
):
    """The per-iteration history metrics in one gather pass, no scatter.

    - min angle (degrees): the smallest angle of a triangle has the largest cosine, so
      $\\min\\angle = \\arccos \\max_{\\tau,k} \\cos\\theta_{\\tau k}$: one `arccos` for the
      whole mesh (`min_angle` takes $3T$);
    - inverted count, as `count_inverted`;
    - $\\max_i |\\Delta p_i| / h_i$ with $h_i$ the shortest edge at $p_i$ (`local_spacing`):
      $\\max_i \\max_{e \\ni i} |\\Delta p_i|/\\ell_e$, taken over the two edges of each corner.

    `mask`: optional triangles the min angle is taken over (the free-site ghosts'
    triangles are left out); every triangle counts in the other two. Padding triangles
    (`pad_mesh`) count in none.

    **Returns:** `(min_angle_deg, n_inverted, max_relative_displacement)`.
    """
    # float64 for float32 points, as `count_inverted` (`_dtype.py`)
    xs, ys = corner_xy(for_predicates(points), triangles)
    displacement = for_predicates(displacement)
    ex = [xs[(k + 1) % 3] - xs[k] for k in range(3)]
    ey = [ys[(k + 1) % 3] - ys[k] for k in range(3)]
    sq = [ex[k] * ex[k] + ey[k] * ey[k] for k in range(3)]
    best = None
    for k in range(3):
        # corner k: edges to k+1 (ex[k]) and to k-1 (-ex[k-1]); the angle
        # atan2(|cross|, dot) decreases with cos = dot / hypot(dot, cross), and so with
        # cos |cos| = dot |dot| / (dot^2 + cross^2): no square root per corner
        dot = -(ex[k] * ex[k - 1] + ey[k] * ey[k - 1])
        cross = ex[k] * ey[k - 1] - ey[k] * ex[k - 1]
        c = dot * jnp.abs(dot) / (dot * dot + cross * cross)
        best = c if best is None else jnp.maximum(best, c)
    pad = is_padding(triangles)
    mask = ~pad if mask is None else mask & ~pad
    best = jnp.where(mask, best, -1.0)
    top = jnp.max(best)
    cos = jnp.sign(top) * jnp.sqrt(jnp.abs(top))
    min_angle = jnp.degrees(jnp.arccos(jnp.clip(cos, -1.0, 1.0)))
    # orient2d relative to corner 2, as `count_inverted`
    acx, acy = xs[0] - xs[2], ys[0] - ys[2]
    bcx, bcy = xs[1] - xs[2], ys[1] - ys[2]
    p1, p2 = acx * bcy, acy * bcx
    n_inverted = jnp.sum((p1 - p2 <= rtol * (jnp.abs(p1) + jnp.abs(p2))) & ~pad, dtype=jnp.int32)
    d2 = (displacement * displacement)[triangles.T]  # (3, T)
    rel2 = jnp.maximum(
        jnp.maximum(d2[0] / jnp.minimum(sq[0], sq[2]), d2[1] / jnp.minimum(sq[0], sq[1])),
        d2[2] / jnp.minimum(sq[1], sq[2]),
    )
    return min_angle, n_inverted, jnp.sqrt(jnp.max(jnp.where(pad, 0.0, rel2)))


def compact_indices(mask: Bool[Array, " n"], size: int, block: int = 32, offset=0):
    """Indices of the first `size` true entries of `mask` after the first `offset` ones,
    in order, by a cumulative sum over blocks of `block` entries and a short one inside
    each selected block.

    `jnp.cumsum` over the whole mask is the obvious way and was the cost: XLA lowers it
    to a scan of $\\log_2 n$ full passes (4 ms for $n = 6 \\cdot 10^5$ on the development
    machine; `jnp.nonzero(size=...)` is slower still). The block search costs
    $O(n / \\text{block} \\cdot \\text{size})$, so large counts are taken in chunks of
    `size` by `offset` (which may be traced).

    **Returns:** `(indices, valid, count)`: `(size,)` indices (`n` where `valid` is false)
    and the total number of true entries.
    """
    n = mask.shape[0]
    nb = -(-n // block)
    m = jnp.pad(mask, (0, nb * block - n)).reshape(nb, block)
    csum = jnp.cumsum(jnp.sum(m, axis=1, dtype=jnp.int32))
    count = csum[-1]
    k = jnp.arange(1, size + 1, dtype=jnp.int32) + jnp.asarray(offset, jnp.int32)
    b = jnp.minimum(jnp.searchsorted(csum, k, side="left", method="scan"), nb - 1)
    before = jnp.where(b > 0, csum[jnp.maximum(b - 1, 0)], 0)
    within = jnp.cumsum(m[b].astype(jnp.int32), axis=1)  # (size, block)
    j = jnp.argmax(within >= (k - before)[:, None], axis=1).astype(jnp.int32)
    valid = k <= count
    return jnp.where(valid, b * block + j, n), valid, count
