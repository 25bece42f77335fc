"""Boundary handling for moving vertices: sliding along segments, fixed corners, and the
largest step that keeps every triangle positively oriented."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._fast import corner_xy
from ._mesh import Mesh, VertexKind, is_padding


def tangents(mesh: Mesh) -> tuple[Float[Array, "n_points 2"], Float[Array, "n_points 2"]]:
    """For every vertex: a point on its segment and the unit tangent (zero if not sliding)."""
    seg = mesh.segments
    if seg.shape[0] == 0:
        z = jnp.zeros_like(mesh.points)
        return mesh.points, z
    s = jnp.maximum(mesh.vertex_segment, 0)
    a = seg[s, 0]
    d = seg[s, 1] - a
    t = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    sliding = (mesh.vertex_kind == VertexKind.SLIDING)[:, None]
    return jnp.where(sliding, a, mesh.points), jnp.where(sliding, t, 0.0)


def constrain_displacement(mesh: Mesh, d, *, fix_boundary: bool = False):
    """Keep interior moves, project sliding moves on their tangent, zero fixed ones."""
    kind = mesh.vertex_kind
    _, t = tangents(mesh)
    tang = jnp.sum(d * t, axis=-1, keepdims=True) * t
    interior = (kind == VertexKind.INTERIOR)[:, None]
    sliding = (kind == VertexKind.SLIDING)[:, None] & (not fix_boundary)
    return jnp.where(interior, d, jnp.where(sliding, tang, 0.0))


def project_points(mesh: Mesh, y, p0, *, fix_boundary: bool = False):
    """Map free coordinates `y` to admissible points: fixed vertices at `p0`, sliding
    vertices on their segment line, interior vertices at `y`.

    Used as the parameterisation of the solver methods, so the gradient they see is the
    tangential (projected) gradient and zero on fixed vertices.
    """
    kind = mesh.vertex_kind
    a, t = tangents(mesh)
    # remove the normal component (rather than rebuild a + s t): a point already on
    # the line stays bit-identical, so an unmoved sliding vertex does not drift by an
    # ulp per iteration (which in float32 looked like progress to the loop)
    n = jnp.stack([-t[..., 1], t[..., 0]], axis=-1)
    on_line = y - jnp.sum((y - a) * n, axis=-1, keepdims=True) * n
    interior = (kind == VertexKind.INTERIOR)[:, None]
    sliding = (kind == VertexKind.SLIDING)[:, None] & (not fix_boundary)
    return jnp.where(interior, y, jnp.where(sliding, on_line, p0))


def max_feasible_step(points, triangles, d, floor=None) -> Float[Array, ""]:
    """Largest $\\alpha$ keeping every triangle positively oriented, and above `floor`
    (see `feasible_steps`)."""
    return jnp.min(feasible_steps(points, triangles, d, floor))


COLLAPSE_FLOOR = 0.05
"""The thinnest a triangle on the boundary may become: the height of the vertex opposite a
boundary edge over that edge's length (`collapse_floor`; 0.05 is an angle of about 5.7
degrees at the edge when the vertex is above its midpoint)."""


def collapse_floor(mesh: Mesh) -> Float[Array, " n_triangles"]:
    """Per triangle, the doubled area that a step may not take it below: $\\eta\\,|e|^2$
    for a triangle with a boundary edge $e$ (the largest over its boundary edges;
    $\\eta$ = `COLLAPSE_FLOOR`), 0 for the others.

    Why: an interior vertex that approaches an interior edge enters the circumcircle
    across it and the next flip removes the thin triangle; across a boundary edge there is
    no flip. Measured (issue-12 start, N = 1e4, seed 0, ODT L-BFGS with
    `boundary="slide"`): the energy fell as a vertex 4.4e-4 below the top side moved onto
    it (ODT's flat triangle contributes nothing), each step a fixed fraction of the way
    the validity limit allowed, until at iteration 20 its triangle's area rounded to
    zero and the flips after it left duplicate triangles. A triangle already thinner than
    the floor (a random start's) may not get thinner (`feasible_steps`).
    """
    p = mesh.points[mesh.triangles]  # (T, 3, 2); edge opposite corner k: (k+1, k+2)
    e = jnp.roll(p, -2, axis=1) - jnp.roll(p, -1, axis=1)
    ell2 = jnp.sum(e * e, axis=-1)
    on_boundary = mesh.neighbors < 0
    return COLLAPSE_FLOOR * jnp.max(jnp.where(on_boundary, ell2, 0.0), axis=-1)


def feasible_steps(points, triangles, d, floor=None) -> Float[Array, " n_triangles"]:
    """Per triangle, the largest $\\alpha$ such that $P + s\\,d$ keeps it positively
    oriented for all $s \\in [0, \\alpha)$ (may be `inf`); with `floor` (a doubled area
    per triangle, `collapse_floor`), such that its doubled area stays at or above `floor`,
    or, for a triangle already below it, does not decrease.

    Per triangle the doubled area along the step is the quadratic
    $A(s) = A_0 + b\\,s + c\\,s^2$ with $A_0 = e_1\\times e_2$,
    $b = e_1\\times f_2 + f_1\\times e_2$, $c = f_1\\times f_2$ ($e_k$ the edge vectors, $f_k$
    their changes); its smallest positive root bounds the step (of $A(s) - $ `floor`
    with a floor; below it, $b < 0$ gives 0 and otherwise the root $-b / c$ of
    $A(s) = A_0$).
    """
    # one (T,) array per corner coordinate (see `_fast`)
    (x0, x1, x2), (y0, y1, y2) = corner_xy(points, triangles)
    (u0, u1, u2), (v0, v1, v2) = corner_xy(d, triangles)
    e1x, e1y, e2x, e2y = x1 - x0, y1 - y0, x2 - x0, y2 - y0
    f1x, f1y, f2x, f2y = u1 - u0, v1 - v0, u2 - u0, v2 - v0
    a0 = e1x * e2y - e1y * e2x
    b = (e1x * f2y - e1y * f2x) + (f1x * e2y - f1y * e2x)
    c = f1x * f2y - f1y * f2x
    inf = jnp.asarray(jnp.inf, dtype=points.dtype)
    below = None
    if floor is not None:
        below = (a0 <= floor) & (floor > 0)
        # the roots of A(s) - floor; a floor of 0 leaves the test as it was, bit for bit
        a0 = jnp.where(below, a0, a0 - floor)
    disc = b * b - 4.0 * c * a0
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    qq = -0.5 * (b + jnp.where(b >= 0, sq, -sq))
    safe_q = jnp.where(qq == 0, 1.0, qq)
    safe_c = jnp.where(c == 0, 1.0, c)
    r1 = jnp.where((c != 0) & (disc >= 0), qq / safe_c, inf)
    r2 = jnp.where((qq != 0) & (disc >= 0), a0 / safe_q, inf)
    lin = jnp.where((c == 0) & (b < 0), -a0 / jnp.where(b == 0, 1.0, b), inf)
    roots = jnp.stack([r1, r2, lin], axis=-1)
    roots = jnp.where(roots > 0, roots, inf)
    out = jnp.min(roots, axis=-1)
    if below is not None:
        thinner = jnp.where(c < 0, -b / jnp.where(c < 0, c, -1.0), inf)
        grows = jnp.where(b > 0, thinner, jnp.where((b == 0) & (c >= 0), inf, 0.0))
        out = jnp.where(below, grows, out)
    return out


def local_spacing(mesh: Mesh, *, longest: bool = False) -> Float[Array, " n_points"]:
    """Shortest (or, with `longest`, longest) incident edge length of every vertex
    (padding triangles, `pad_mesh`, have no edges)."""
    p = mesh.points[mesh.triangles]
    ell = jnp.linalg.norm(jnp.roll(p, -1, axis=1) - p, axis=-1)  # edge (k, k+1)
    if not longest:  # a padding triangle's zero lengths would be its vertex's shortest
        ell = jnp.where(is_padding(mesh.triangles)[:, None], jnp.inf, ell)
    ends = jnp.stack([mesh.triangles, jnp.roll(mesh.triangles, -1, axis=1)], axis=-1)
    n = mesh.points.shape[0]
    if longest:
        out = (
            jnp.zeros(n, dtype=mesh.points.dtype).at[ends[..., 0].reshape(-1)].max(ell.reshape(-1))
        )
        return out.at[ends[..., 1].reshape(-1)].max(ell.reshape(-1))
    big = jnp.full(n, jnp.inf, dtype=mesh.points.dtype)
    out = big.at[ends[..., 0].reshape(-1)].min(ell.reshape(-1))
    return out.at[ends[..., 1].reshape(-1)].min(ell.reshape(-1))


TRACE_SAMPLES = 257
"""Samples per segment of the trace density's cumulative integral (`trace_targets`)."""


TRACE_EXPONENT = 0.25
"""$\\beta$ of `trace_targets`: the trace's linear vertex density $\\propto \\rho^{\\beta}$."""


def trace_targets(
    mesh: Mesh, rho=None, *, exponent: float = TRACE_EXPONENT
) -> Float[Array, "n_points 2"]:
    """Where the 1-D model of the boundary trace puts each sliding vertex: on every
    segment, its $k$ sliding vertices (in their order along it) at the points that split
    $\\int_0^1 \\rho(a + \\tau (b - a))^{\\beta} d\\tau$ into $k + 1$ equal parts; other
    vertices where they are.

    Why this model: in 2-D both energies' optimal vertex density is $\\propto
    \\rho^{1/2}$ (CVT: Gersho's conjecture, ``000_6d9cd82716772d5f.txt`` "Centroidal
    Voronoi tessellation"; ODT: ``002_37b963742fc69a97.txt`` §4, the mesh quasi-uniform
    in the metric $\\rho^{1/2} I$ for $u = \\|x\\|^2$), so the spacing is $h \\propto
    \\rho^{-1/4}$, and boundary vertices spaced like the interior have linear density
    $\\propto \\rho^{\\beta}$, $\\beta = 1/4$. (The 1-D CVT of the trace with density
    $\\rho^{3/4}$ has this point density asymptotically.) The model does not see the
    interior, so it cannot be pulled into the gaps that an interior vertex opens next to
    a sliding boundary (measured: Lloyd with sliding vertices, N = 1e4, min angle 14 degrees
    in such a gap; benchmarks/README.md).

    **Arguments:** `mesh`; `rho` a density (`None`: uniform; as for the energies);
    `exponent` $\\beta$.

    **Returns:** `(n_points, 2)` target positions (exactly on the segment line).
    """
    from ._density import as_density  # noqa: PLC0415 (the densities import the mesh)

    rho = as_density(rho)
    p = mesh.points
    seg = mesh.segments.astype(p.dtype)
    n_seg = seg.shape[0]
    if n_seg == 0:
        return p
    a, b = seg[:, 0], seg[:, 1]
    tau = jnp.linspace(0.0, 1.0, TRACE_SAMPLES, dtype=p.dtype)
    x = a[:, None, :] + tau[None, :, None] * (b - a)[:, None, :]
    w = jnp.maximum(jnp.asarray(rho(x), p.dtype), 0.0) ** exponent
    cum = jnp.cumsum(0.5 * (w[:, 1:] + w[:, :-1]), axis=1)
    cdf = jnp.concatenate([jnp.zeros((n_seg, 1), p.dtype), cum], axis=1)
    cdf = cdf / jnp.maximum(cdf[:, -1:], jnp.finfo(p.dtype).tiny)
    sliding = mesh.vertex_kind == VertexKind.SLIDING
    s = jnp.where(sliding, mesh.vertex_segment, 0)
    ab = b[s] - a[s]
    arc = jnp.sum((p - a[s]) * ab, axis=-1) / jnp.sum(ab * ab, axis=-1)
    # order along each segment; non-sliding vertices sort last
    key = jnp.where(sliding, 2.0 * s.astype(p.dtype) + jnp.clip(arc, 0.0, 1.0), 2.0 * n_seg + 1.0)
    order = jnp.argsort(key)
    position = (
        jnp.zeros(p.shape[0], jnp.int32).at[order].set(jnp.arange(p.shape[0], dtype=jnp.int32))
    )
    count = jnp.zeros(n_seg, jnp.int32).at[s].add(sliding.astype(jnp.int32))
    first = jnp.cumsum(count) - count
    rank = position - first[s]
    frac = (rank + 1).astype(p.dtype) / (count[s] + 1).astype(p.dtype)
    # invert each segment's CDF: one monotone table, segment j's values shifted by j
    table = (cdf + jnp.arange(n_seg, dtype=p.dtype)[:, None]).reshape(-1)
    q = s.astype(p.dtype) + frac
    hi = jnp.clip(jnp.searchsorted(table, q, side="left"), 1, table.shape[0] - 1)
    lo = hi - 1
    t_lo, t_hi = table[lo], table[hi]
    gap = jnp.where(t_hi > t_lo, t_hi - t_lo, 1.0)
    z = jnp.clip((q - t_lo) / gap, 0.0, 1.0)
    grid = jnp.tile(tau, n_seg)
    t = grid[lo] + z * (grid[hi] - grid[lo])
    target = a[s] + t[:, None] * ab
    return jnp.where(sliding[:, None], target, p)


def host_trace_targets(
    points: np.ndarray,
    segments: np.ndarray,
    vertex_kind: np.ndarray,
    vertex_segment: np.ndarray,
    weight: float = 1.0,
) -> np.ndarray:
    """`trace_targets` for a uniform density on the host, in NumPy, step for step
    (the trace weight $\\rho^{\\beta}$ is the constant `weight`): equal to it to rounding.

    Why: `Optimizer.init` computes the targets once, and compiling `trace_targets` (a
    sort and a search) was 0.43 s of `init`'s 0.63 s of compile at 2,000 vertices."""
    p = np.asarray(points, dtype=np.float64)
    seg = np.asarray(segments, dtype=np.float64)
    n_seg = seg.shape[0]
    if n_seg == 0:
        return p
    a, b = seg[:, 0], seg[:, 1]
    tau = np.linspace(0.0, 1.0, TRACE_SAMPLES)
    w = np.full((n_seg, TRACE_SAMPLES), float(weight))
    cum = np.cumsum(0.5 * (w[:, 1:] + w[:, :-1]), axis=1)
    cdf = np.concatenate([np.zeros((n_seg, 1)), cum], axis=1)
    cdf = cdf / np.maximum(cdf[:, -1:], np.finfo(np.float64).tiny)
    sliding = np.asarray(vertex_kind) == VertexKind.SLIDING
    s = np.where(sliding, np.asarray(vertex_segment), 0)
    ab = b[s] - a[s]
    arc = np.sum((p - a[s]) * ab, axis=-1) / np.sum(ab * ab, axis=-1)
    # order along each segment; non-sliding vertices sort last
    key = np.where(sliding, 2.0 * s + np.clip(arc, 0.0, 1.0), 2.0 * n_seg + 1.0)
    order = np.argsort(key, kind="stable")
    position = np.empty(p.shape[0], np.int64)
    position[order] = np.arange(p.shape[0])
    count = np.bincount(s[sliding], minlength=n_seg)
    first = np.cumsum(count) - count
    rank = position - first[s]
    frac = (rank + 1) / (count[s] + 1)
    # invert each segment's CDF: one monotone table, segment j's values shifted by j
    table = (cdf + np.arange(n_seg)[:, None]).reshape(-1)
    q = s + frac
    hi = np.clip(np.searchsorted(table, q, side="left"), 1, table.shape[0] - 1)
    lo = hi - 1
    t_lo, t_hi = table[lo], table[hi]
    gap = np.where(t_hi > t_lo, t_hi - t_lo, 1.0)
    z = np.clip((q - t_lo) / gap, 0.0, 1.0)
    grid = np.tile(tau, n_seg)
    t = grid[lo] + z * (grid[hi] - grid[lo])
    target = a[s] + t[:, None] * ab
    return np.where(sliding[:, None], target, p)
