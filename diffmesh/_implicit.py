"""Differentiating through the optimised mesh: implicit differentiation at the final
connectivity, matrix-free, and a jaxopt cross-check of the minimiser.

At a minimiser $P^*(\\theta)$ of $E(P; \\theta)$ with the connectivity frozen,
$\\nabla_P E(P^*, \\theta) = 0$ (the optimality condition of an interior vertex,
``002_37b963742fc69a97.txt`` Theorem 3.5 and Remark 3.6 for local minimisers), so
$dP^*/d\\theta = -(\\nabla_P^2 E)^{-1}\\,\\partial_\\theta\\nabla_P E$ (implicit function
theorem). optimistix's `ImplicitAdjoint` applies exactly this, so any scalar of the
optimised points differentiates with respect to the parameters of the energy (density,
convex function) and to the boundary points, without differentiating the iterations.
Only interior vertices are unknowns (the boundary is held), which keeps the Hessian
non-singular.

Nothing here forms the dense Hessian ($4 N^2$ numbers: 12 GB at $N = 2\\cdot 10^4$).
For an energy that is a sum of per-triangle terms (`AbstractEnergy.sum_of_triangles`:
ODT) both solves use the Hessian assembled from the triangles' $6\\times 6$ blocks
(`element_hessian`: `jax.hessian` of `element_energy`, vmapped, at each linearisation;
$36 N_T$ numbers), whose products are a gather, a contraction and a scatter. Measured at
N = 1e5 with a 10-parameter density (benchmarks/README.md): forward + reverse 26.6 s
against 115 s with autodiff's products, which cost 0.28 s each there (12 quadrature
points per triangle, forward over reverse). Other energies (the fan CVT, whose terms
reach the neighbours' circumcentres) use Hessian-vector products (`jax.linearize` of the
gradient). Either way one preconditioner, `preconditioner`, is rebuilt at each
linearisation:

- `block_jacobi`: the exact $2\\times 2$ diagonal blocks $\\nabla^2_{p_i p_i} E$ (summed
  from the element blocks when assembled), otherwise read from $2C$ products with the
  probes $\\sum_{c(i) = c} e_{i,k}$ of a colouring $c$ of the vertices in which no two
  neighbours share a colour (`vertex_colouring`; the ODT and fan-CVT energies are sums
  over triangles, so $\\nabla^2_{p_i p_j} E = 0$ unless $p_i, p_j$ share one, and a
  probe's product holds each of its vertices' block column untouched; for an energy with
  wider coupling the blocks are approximate, which only slows CG). About 7 colours: 14
  products. The blocks vary with the local mesh size and density by orders of magnitude.
- a coarse level (`coarse_matrix`, when there are at least 4 aggregates of
  `AGGREGATE_SIZE` vertices): $R A R^T$ for $R$ the sums over the cells of a uniform
  grid (aggregation), read from $2C'$ more products with the probes of a distance-2
  colouring of the aggregates, Cholesky-factored, added to the block-Jacobi part
  (additive two-level). The Hessian is a Laplacian-like operator (its smallest
  eigenvalues, the smooth modes, scale like $h^2$ against the diagonal), so one-level
  CG's iteration count grows like $\\sqrt N$; the coarse level is there for those modes.
- the forward solve, `NewtonCG`: inexact Newton (truncated CG on $\\nabla^2 E\\,\\delta =
  -\\nabla E$ to the relative residual `forcing`, Armijo backtracking on the energy,
  $+\\infty$ on an inverted triangle), from the given mesh. Converged after a step that
  moves no coordinate by more than `atol + rtol |y|`. With a density whose gradient jumps
  (`GridDensity`'s bilinear cells) the energy's gradient jumps too, Newton stalls at that
  level and the halved steps end it.
- the adjoint solve, `BlockJacobiCG`: CG on the implicit system inside
  `optimistix.ImplicitAdjoint` (tags symmetric, positive semidefinite). A custom
  `lineax` solver and not `lineax.CG`: a preconditioner cannot reach `lineax.CG` there
  (the adjoint passes no options), and `lineax.CG` stops on $|r_i| \\le \\mathrm{atol} +
  \\mathrm{rtol}\\,|b_i|$ entry by entry, which a sparse right-hand side (the cotangent
  of one vertex) only meets at `atol`. This one stops on the preconditioned residual,
  $\\|r\\|_{M^{-1}} \\le \\mathrm{rtol}\\,\\|b\\|_{M^{-1}} + \\mathrm{atol}$, and a solve that
  does not get there never returns a number: it raises, naming `linear_max_steps`
  (optimistix and lineax solve the adjoint with `throw=True`, refusing a non-finite
  solution), or gives NaN derivatives under equinox's `EQX_ON_ERROR=nan`
  (tests/test_implicit.py checks both).

Measured: benchmarks/README.md ("Implicit differentiation").
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from ._boundary import trace_targets
from ._energy._base import AbstractEnergy
from ._geometry import signed_areas
from ._mesh import Mesh, VertexKind, is_padding


PSD = frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag})
_ARMIJO = 1e-4
_HALVINGS = 30


def _free_index(mesh: Mesh) -> np.ndarray:
    return np.flatnonzero(np.asarray(mesh.vertex_kind) == VertexKind.INTERIOR)


def _edges(mesh: Mesh, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both directions of every edge between two `free` vertices, in free numbering, as
    CSR `(start, neighbour)` (host NumPy)."""
    n = int(free.size)
    pos = np.full(mesh.n_points, -1, np.int64)
    pos[free] = np.arange(n)
    tri = np.asarray(mesh.triangles)
    tri = tri[~is_padding(tri)]
    e = pos[tri[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)]
    e = e[(e >= 0).all(axis=1) & (e[:, 0] != e[:, 1])]
    e = np.unique(np.concatenate([e, e[:, ::-1]]), axis=0)
    return np.searchsorted(e[:, 0], np.arange(n + 1)), e[:, 1]


def _greedy_colouring(start, nb) -> np.ndarray:
    start, nb = start.tolist(), nb.tolist()
    colour = [-1] * (len(start) - 1)
    for i in range(len(colour)):
        used = {colour[j] for j in nb[start[i] : start[i + 1]]}
        c = 0
        while c in used:
            c += 1
        colour[i] = c
    return np.asarray(colour, np.int32)


def vertex_colouring(mesh: Mesh, free: np.ndarray) -> tuple[np.ndarray, int]:
    """A greedy colouring of the vertices `free` (host NumPy): two of them that share a
    triangle never share a colour. **Returns:** `(colour per free vertex, n_colours)`."""
    colour = _greedy_colouring(*_edges(mesh, free))
    return colour, int(colour.max()) + 1 if colour.size else 0


class Probes(eqx.Module):
    """What the preconditioner's probes need, built once on the host (`probes`): the
    vertex colouring and, for the coarse level, the aggregates (cells of a uniform grid),
    a colouring of the aggregates at distance 2 and `owner[b, c]`, the aggregate of
    colour `c` next to or equal to aggregate `b` (-1: none).

    The counts are arrays and the aggregate tables are padded (`_padded_shape`; padding
    rows have no member, padding columns hold -1): they change with the connectivity and
    the positions, and as static fields every new mesh of the same size recompiled the
    solve (a loop that re-optimises and differentiates, as
    `experiments/learn_density.py`, compiled at every step)."""

    colour: Int[Array, " n"]
    n_colours: Int[Array, ""]
    aggregate: Int[Array, " n"] | None
    owner: Int[Array, "k c"] | None
    n_aggregate_colours: Int[Array, ""] | None
    aggregate_colour: Int[Array, " k"] | None


def _round_up(x: int, multiple: int) -> int:
    return -(-x // multiple) * multiple


def _padded_shape(k: int, k_target: int, n_colours: int) -> tuple[int, int]:
    """Static `(rows, columns)` of the aggregate tables: rows for the most cells a grid of
    `k_target` square cells over a square box can have, $(\\sqrt{k_t} + 1)^2$, and columns
    for 32 colours (7-9 measured on uniform meshes), each rounded up to a multiple of 64
    and 32: a function of the mesh size alone unless a long box or a graded mesh needs
    more (then the next multiple, a new compilation)."""
    bound = k_target + 2 * int(np.ceil(np.sqrt(k_target))) + 1
    return _round_up(max(k, bound), 64), _round_up(max(n_colours, 32), 32)


AGGREGATE_SIZE = 64  # free vertices per coarse aggregate (about)
MAX_AGGREGATES = 1024  # the coarse matrix is dense: (2K)^2 numbers


def probes(mesh: Mesh, free: np.ndarray, aggregate_size: int | None = None) -> Probes:
    """`Probes` of the free vertices of `mesh`; a coarse level when there are at least
    four aggregates of `aggregate_size` (default `AGGREGATE_SIZE`) vertices."""
    start, nb = _edges(mesh, free)
    colour = _greedy_colouring(start, nb)
    n_colours = int(colour.max()) + 1 if colour.size else 0
    size = AGGREGATE_SIZE if aggregate_size is None else aggregate_size
    n = int(free.size)
    k_target = min(n // size, MAX_AGGREGATES)
    if k_target < 4:
        return Probes(jnp.asarray(colour), jnp.int32(n_colours), None, None, None, None)
    p = np.asarray(mesh.points)[free]
    lo, hi = p.min(axis=0), p.max(axis=0)
    cell = float(np.sqrt(np.prod(np.maximum(hi - lo, 1e-300)) / k_target))
    ij = np.floor((p - lo) / cell).astype(np.int64)
    _, agg = np.unique(ij[:, 0] * (ij[:, 1].max() + 1) + ij[:, 1], return_inverse=True)
    agg = agg.reshape(-1)
    k = int(agg.max()) + 1
    src = np.repeat(np.arange(n), np.diff(start))
    pairs = np.unique(np.stack([agg[src], agg[nb]], axis=1), axis=0)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    near = [set() for _ in range(k)]
    for a, b in pairs.tolist():
        near[a].add(b)
    # distance-2 colouring: aggregates with a common neighbour (or adjacent) differ
    acol = [-1] * k
    for a in range(k):
        used = set()
        for b in near[a]:
            used.add(acol[b])
            used.update(acol[c] for c in near[b])
        c = 0
        while c in used:
            c += 1
        acol[a] = c
    n_acol = max(acol) + 1
    rows, cols = _padded_shape(k, k_target, n_acol)
    owner = np.full((rows, cols), -1, np.int32)
    for b in range(k):
        for a in near[b] | {b}:
            owner[b, acol[a]] = a
    # a padded aggregate has no member and colour -1: no probe touches it
    acol_padded = np.full(rows, -1, np.int32)
    acol_padded[:k] = acol
    return Probes(
        jnp.asarray(colour),
        jnp.int32(n_colours),
        jnp.asarray(agg, jnp.int32),
        jnp.asarray(owner),
        jnp.int32(n_acol),
        jnp.asarray(acol_padded),
    )


def block_jacobi(mv: Callable, colour, n_colours, like) -> Array:
    """The inverse $2\\times 2$ diagonal blocks of the symmetric operator `mv` on arrays
    shaped `like` `(n, 2)`, from $2C$ products with colour probes (module docstring).

    Each block is symmetrised and its eigenvalues replaced by their absolute values,
    floored at $10^{-12}$ of the largest, so the result is positive definite even where
    the operator is not."""
    n = like.shape[0]

    def column(j, acc):
        c, k = j // 2, j % 2
        mask = colour == c
        probe = jnp.zeros_like(like).at[:, k].set(mask.astype(like.dtype))
        out = mv(probe)
        return acc.at[:, :, k].add(jnp.where(mask[:, None], out, 0.0))

    blocks = jax.lax.fori_loop(0, 2 * n_colours, column, jnp.zeros((n, 2, 2), like.dtype))
    return _invert_blocks(blocks)


def coarse_matrix(mv: Callable, pr: Probes, like) -> Array:
    """$R A R^T$ `(2K, 2K)` for $R$ the sums over the aggregates, from $2C$ products
    with the aggregate-colour probes (each aggregate of the probe's colour is the only
    one of that colour next to the aggregates it touches)."""
    k = pr.owner.shape[0]
    member = pr.aggregate_colour[pr.aggregate]
    rows = jnp.arange(k)

    def column(j, acc):
        c, d = j // 2, j % 2
        probe = jnp.zeros_like(like).at[:, d].set((member == c).astype(like.dtype))
        out = jax.ops.segment_sum(mv(probe), pr.aggregate, k)
        a = pr.owner[:, c]
        ok = a >= 0
        return acc.at[rows, :, jnp.where(ok, a, 0), d].add(jnp.where(ok[:, None], out, 0.0))

    a = jax.lax.fori_loop(
        0, 2 * pr.n_aggregate_colours, column, jnp.zeros((k, 2, k, 2), like.dtype)
    )
    a = a.reshape(2 * k, 2 * k)
    # the padding aggregates (no member) get an identity block: their residual is zero,
    # so the correction there is zero, and the matrix stays positive definite
    empty = jax.ops.segment_sum(jnp.ones_like(pr.aggregate), pr.aggregate, k) == 0
    return 0.5 * (a + a.T) + jnp.diag(jnp.repeat(empty, 2).astype(like.dtype))


class Preconditioner(eqx.Module):
    """$M^{-1} r = D^{-1} r + R^T (R A R^T)^{-1} R r$: the block-Jacobi part and, when
    `Probes` has aggregates, the additive coarse correction (dropped if the coarse matrix
    is not positive definite)."""

    inv_blocks: Array
    aggregate: Array | None
    chol: Array | None

    def __call__(self, r):
        z = jnp.einsum("nij,nj->ni", self.inv_blocks, r)
        if self.chol is None:
            return z
        k = self.chol.shape[0] // 2
        rc = jax.ops.segment_sum(r, self.aggregate, k).reshape(-1)
        xc = jax.scipy.linalg.cho_solve((self.chol, True), rc).reshape(k, 2)
        ok = jnp.all(jnp.isfinite(self.chol))
        return z + jnp.where(ok, xc, 0.0)[self.aggregate]


def preconditioner(mv: Callable, pr: Probes, like, inv_blocks=None) -> Preconditioner:
    """The `Preconditioner` of the symmetric operator `mv` (2C products, and 2C' more
    for the coarse level); `inv_blocks`, when given, are its inverse diagonal blocks and
    take the 2C products' place."""
    inv = block_jacobi(mv, pr.colour, pr.n_colours, like) if inv_blocks is None else inv_blocks
    if pr.aggregate is None:
        return Preconditioner(inv, None, None)
    chol = jnp.linalg.cholesky(coarse_matrix(mv, pr, like))
    return Preconditioner(inv, pr.aggregate, chol)


class ElementHessian(eqx.Module):
    """The Hessian of a sum-of-triangles energy (`AbstractEnergy.sum_of_triangles`) over
    the free vertices, assembled: each triangle's $6\\times 6$ block, `jax.hessian` of
    `element_energy` at its corners (about as much work as six Hessian-vector products
    of the whole energy), so that a product is a gather, a small contraction and a
    scatter. Padding triangles and held vertices take no part."""

    blocks: Float[Array, "t 3 2 3 2"]
    triangles: Int[Array, "t 3"]
    free: Int[Array, " k"]
    n_points: int = eqx.field(static=True)

    def mv(self, v):
        full = jnp.zeros((self.n_points, 2), v.dtype).at[self.free].set(v)
        out = jnp.einsum("tiajb,tjb->tia", self.blocks, full[self.triangles])
        return jnp.zeros_like(full).at[self.triangles].add(out)[self.free]

    def diagonal_blocks(self):
        """The $2\\times 2$ blocks $\\nabla^2_{p_i p_i} E$ of the free vertices `(k, 2, 2)`."""
        d = jnp.einsum("tiaib->tiab", self.blocks)
        full = jnp.zeros((self.n_points, 2, 2), d.dtype).at[self.triangles].add(d)
        return full[self.free]


def element_hessian(energy: AbstractEnergy, points, mesh: Mesh, free) -> ElementHessian:
    """`ElementHessian` of `energy` at `points` with the triangles of `mesh`."""
    tri = mesh.triangles
    h = jax.vmap(jax.hessian(energy.element_energy))(points[tri])
    h = jnp.where(is_padding(tri)[:, None, None, None, None], 0.0, h)
    return ElementHessian(h, tri, free, mesh.n_points)


def _invert_blocks(blocks):
    """Symmetrised inverse 2x2 blocks, eigenvalues replaced by their absolute values and
    floored at $10^{-12}$ of the largest (positive definite even where `blocks` are not)."""
    blocks = 0.5 * (blocks + jnp.swapaxes(blocks, 1, 2))
    lam, vec = jnp.linalg.eigh(blocks)
    lam = jnp.abs(lam)
    floor = jnp.maximum(1e-12 * jnp.max(lam), jnp.finfo(blocks.dtype).tiny)
    inv = 1.0 / jnp.maximum(lam, floor)
    return jnp.einsum("nik,nk,njk->nij", vec, inv, vec)


def assembled(energy: AbstractEnergy, mesh: Mesh, free, y, pr: Probes):
    """`(ElementHessian, Preconditioner)` at the free coordinates `y`: the diagonal blocks
    summed from the element blocks (no probes), the coarse level from $2C'$ of its
    (cheap) products."""
    op = element_hessian(energy, mesh.points.at[free].set(y), mesh, free)
    return op, preconditioner(op.mv, pr, y, _invert_blocks(op.diagonal_blocks()))


def _n_probes(pr: Probes):
    return 2 * pr.n_colours + _n_coarse_probes(pr)


def _n_coarse_probes(pr: Probes):
    return 0 if pr.owner is None else 2 * pr.n_aggregate_colours


def _pcg(mv, b, precond, *, rtol, atol, max_steps):
    """Preconditioned CG from 0 on `mv(x) = b` until $\\sqrt{r\\cdot M^{-1} r} \\le$
    `rtol` $\\sqrt{b\\cdot M^{-1} b}$ + `atol`. Stops early at a direction of
    non-positive curvature (keeping the iterate before it).
    **Returns:** `(x, steps, converged, negative_curvature)`."""
    z = precond(b)
    rz = jnp.sum(b * z)
    tol = atol + rtol * jnp.sqrt(jnp.maximum(rz, 0.0))

    def cond(s):
        _, _, _, rz, k, neg = s
        return (k < max_steps) & (jnp.sqrt(jnp.maximum(rz, 0.0)) > tol) & ~neg

    def body(s):
        x, r, p, rz, k, _ = s
        ap = mv(p)
        pap = jnp.sum(p * ap)
        neg = ~(pap > 0)
        alpha = rz / jnp.where(neg, 1.0, pap)
        x = jnp.where(neg, x, x + alpha * p)
        r = jnp.where(neg, r, r - alpha * ap)
        z = precond(r)
        rz_new = jnp.sum(r * z)
        p = z + (rz_new / rz) * p
        return x, r, p, jnp.where(neg, rz, rz_new), k + 1, neg

    init = (jnp.zeros_like(b), b, z, rz, jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    x, _, _, rz, k, neg = jax.lax.while_loop(cond, body, init)
    converged = jnp.sqrt(jnp.maximum(rz, 0.0)) <= tol
    return x, k, converged & ~neg, neg


_LINEAR_MESSAGES = [
    "",
    "optimized_points: the implicit derivative's linear solve (CG) did not converge in "
    "`linear_max_steps` iterations; raise `linear_max_steps` (or loosen `linear_rtol`).",
    "optimized_points: the Hessian at the optimised points is not positive definite (CG "
    "met non-positive curvature), so the implicit derivative does not exist there. Start "
    "from a mesh nearer the minimum.",
]


class BlockJacobiCG(lx.AbstractLinearSolver):
    """Block-Jacobi preconditioned CG for the implicit system (module docstring).

    `init` linearises the operator once (a `JacobianLinearOperator` of the gradient
    would recompute the gradient in every product) and reads its diagonal blocks with
    `preconditioner`. A solve that does not converge in `max_steps`, or meets
    non-positive curvature, raises (`eqx.branched_error_if`) with a message naming
    `linear_max_steps`; never a wrong number. Not NaN by default: `ImplicitAdjoint`
    solves with lineax's `throw=True`, which refuses a non-finite solution; with
    equinox's `EQX_ON_ERROR=nan` both checks return NaN instead of raising."""

    probes: Probes
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    element: tuple | None = None

    def init(self, operator, options):
        del options
        like = jnp.zeros(operator.in_structure().shape, operator.in_structure().dtype)
        if self.element is not None:
            # the operator is the Hessian at its linearisation point: assemble it there
            energy, mesh, free = self.element
            return assembled(energy, mesh, free, operator.x, self.probes)
        operator = lx.linearise(operator)
        return operator, preconditioner(operator.mv, self.probes, like)

    def compute(self, state, vector, options):
        del options
        operator, inv = state
        x, k, ok, neg = _pcg(
            operator.mv, vector, inv, rtol=self.rtol, atol=self.atol, max_steps=self.max_steps
        )
        code = jnp.where(neg, 2, jnp.where(ok, 0, 1))
        x = eqx.branched_error_if(x, code > 0, code, _LINEAR_MESSAGES)
        return x, lx.RESULTS.successful, {"num_steps": k, "max_steps": self.max_steps}

    def transpose(self, state, options):
        operator, inv = state
        if isinstance(operator, ElementHessian):
            return state, options  # symmetric
        return (operator.transpose(), inv), options

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True


class _NewtonState(eqx.Module):
    converged: Array
    failed: Array
    n_hvp: Array


class NewtonCG(optx.AbstractMinimiser):
    """Inexact Newton with block-Jacobi preconditioned CG on Hessian-vector products,
    for `optimized_points` (module docstring).

    A step $\\delta$ solves $\\nabla^2 E\\,\\delta = -\\nabla E$ to the relative residual
    `forcing` (at most `linear_max_steps` CG iterations; a truncated step is still a
    descent direction), then halves until Armijo holds (to rounding of $E$). Converged
    after an accepted step with $|\\delta_j| \\le$ `atol` + `rtol` $|y_j|$ in every
    coordinate; failed (`RESULTS.nonlinear_divergence`) when 30 halvings find no
    decrease or a value is not finite."""

    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    probes: Probes
    forcing: float = eqx.field(static=True, default=1e-2)
    linear_max_steps: int = eqx.field(static=True, default=10_000)
    norm: Callable = optx.max_norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        false = jnp.zeros((), bool)
        return _NewtonState(false, false, jnp.zeros((), jnp.int32))

    def step(self, fn, y, args, options, state, tags):
        def value(y):
            return fn(y, args)[0]

        def grad_value(y):
            v, g = jax.value_and_grad(value)(y)
            return g, v

        energy, mesh, free = args
        if energy.sum_of_triangles:
            f, g = jax.value_and_grad(value)(y)
            op, precond = assembled(energy, mesh, free, y, self.probes)
            hvp = op.mv
            probe_products = _n_coarse_probes(self.probes)
        else:
            g, hvp, f = jax.linearize(grad_value, y, has_aux=True)
            precond = preconditioner(hvp, self.probes, y)
            probe_products = _n_probes(self.probes)
        dx, k, _, neg = _pcg(
            hvp, -g, precond, rtol=self.forcing, atol=0.0, max_steps=self.linear_max_steps
        )
        # non-positive curvature at the first iteration leaves dx = 0: step along -M^{-1} g
        dx = jnp.where(neg & (k == 1), -precond(g), dx)
        slope = jnp.sum(g * dx)
        slack = 16 * jnp.finfo(f.dtype).eps * jnp.abs(f)

        def ok(alpha, fa):
            return jnp.isfinite(fa) & (fa <= f + _ARMIJO * alpha * slope + slack)

        def cond(s):
            alpha, fa, j = s
            return (j < _HALVINGS) & ~ok(alpha, fa)

        def body(s):
            alpha, _, j = s
            return 0.5 * alpha, value(y + 0.5 * alpha * dx), j + 1

        one = jnp.ones((), y.dtype)
        alpha, fa, _ = jax.lax.while_loop(cond, body, (one, value(y + dx), 0))
        accepted = ok(alpha, fa) & jnp.all(jnp.isfinite(dx))
        move = jnp.where(accepted, alpha * dx, 0.0)
        small = jnp.all(jnp.abs(move) <= self.atol + self.rtol * jnp.abs(y))
        new = _NewtonState(
            accepted & small, ~accepted | ~jnp.isfinite(f), state.n_hvp + k + probe_products
        )
        aux = fn(y, args)[1]
        return y + move, new, aux

    def terminate(self, fn, y, args, options, state, tags):
        result = optx.RESULTS.where(
            state.failed, optx.RESULTS.nonlinear_divergence, optx.RESULTS.successful
        )
        return state.converged | state.failed, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {"n_hvp": state.n_hvp}


class ImplicitSolution(eqx.Module):
    """`optimized_points(..., full_output=True)`: `points` `(n_points, 2)` (boundary
    unchanged; differentiable as with `full_output=False`), `result` (an
    `optimistix.RESULTS`: `successful`, `nonlinear_max_steps_reached` or
    `nonlinear_divergence`), `n_steps` (Newton steps) and `n_hvp` (Hessian-vector
    products of the forward solve, the preconditioner's included). When `result` is not
    `successful` the points are the last Newton iterate, not a minimiser, and their
    derivative is not that of the optimum."""

    points: Float[Array, "n_points 2"]
    result: optx.RESULTS
    n_steps: Int[Array, ""]
    n_hvp: Int[Array, ""]

    @property
    def message(self) -> str:
        """The result's message (`""` when successful)."""
        return optx.RESULTS[self.result]


def _objective(y, args):
    """The energy with the interior vertices at `y`; $+\\infty$ when a triangle is not
    positively oriented, so the line search stays on valid meshes."""
    energy, mesh, free = args
    points = mesh.points.at[free].set(y)
    tri = mesh.triangles
    area = signed_areas(points, tri)
    valid = jnp.all((area > 0) | is_padding(tri))
    return jnp.where(valid, energy(points, mesh), jnp.inf)


def _solve_impl(mesh, energy, free, pr: Probes, opts: dict[str, Any]):
    solver = NewtonCG(
        opts["rtol"],
        opts["atol"],
        pr,
        forcing=opts["forcing"],
        linear_max_steps=opts["linear_max_steps"],
    )
    element = None
    if energy.sum_of_triangles:
        # the operator at fixed parameters: no tangent may reach the linear solver
        frozen = jax.tree.map(
            lambda a: jax.lax.stop_gradient(a) if eqx.is_array(a) else a, (energy, mesh)
        )
        element = (*frozen, free)
    linear = BlockJacobiCG(
        pr, opts["linear_rtol"], opts["linear_atol"], opts["linear_max_steps"], element
    )
    sol = optx.minimise(
        _objective,
        solver,
        mesh.points[free],
        args=(energy, mesh, free),
        adjoint=optx.ImplicitAdjoint(linear_solver=linear),
        max_steps=opts["max_steps"],
        throw=False,
        tags=PSD,
    )
    points = mesh.points.at[free].set(sol.value)
    return ImplicitSolution(points, sol.result, sol.stats["num_steps"], sol.stats["n_hvp"])


_solve = eqx.filter_jit(_solve_impl)


def _check(name, value, *, integer=False, low=0.0, high=None, open_low=False):
    kind = (int,) if integer else (int, float)
    bad = isinstance(value, bool) or not isinstance(value, kind)
    if not bad:
        bad = not np.isfinite(value) or value < low or (open_low and value == low)
        bad = bad or (high is not None and value >= high)
    if bad:
        what = "an integer" if integer else "a finite number"
        rng = f"> {low}" if open_low else f">= {low}"
        rng = rng + (f" and < {high}" if high is not None else "")
        raise ValueError(f"`{name}` must be {what} {rng}, got {value!r}.")


_MESSAGES = [
    "",
    "optimized_points: the forward solve (Newton-CG) did not converge in `max_steps` "
    "Newton steps; raise `max_steps` or loosen `rtol`/`atol` (or pass full_output=True "
    "for the result instead of this error).",
    "optimized_points: the forward solve (Newton-CG) failed: no step decreased the energy "
    "or a value was not finite. Start from a valid, optimised mesh (e.g. "
    "`optimize(...).mesh`) (or pass full_output=True for the result instead of this "
    "error).",
]


def optimized_points(
    mesh: Mesh,
    energy: AbstractEnergy,
    *,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    max_steps: int = 50,
    linear_rtol: float = 1e-6,
    linear_atol: float = 0.0,
    linear_max_steps: int = 10_000,
    forcing: float = 1e-2,
    boundary: str = "hold",
    full_output: bool = False,
):
    """Minimise `energy` over the interior vertices at the connectivity of `mesh`,
    differentiably.

    Differentiable with respect to `energy` (its density and convex-function parameters)
    and `mesh.points` (the held boundary) by the implicit function theorem
    (`optimistix.ImplicitAdjoint`): $dP^*/d\\theta = -(\\nabla_P^2 E)^{-1}
    \\partial_\\theta \\nabla_P E$ at the returned points (module docstring;
    ``002_37b963742fc69a97.txt`` Theorem 3.5). Matrix-free: Newton–CG forward, CG on the
    implicit system backward, both block-Jacobi preconditioned; memory is linear in the
    number of vertices.

    **What the derivative is.** The derivative at the final mesh's connectivity, held
    fixed: the derivative of the branch $\\theta \\mapsto P^*_T(\\theta)$ of minimisers
    with triangles $T$. `optimize` with flips follows a branch until a flip changes the
    connectivity at some $\\theta_f$; there the optimum moves to another branch, whose
    value and derivative differ (a jump: the energy is the minimum over connectivities,
    which has a kink where two meet). Flips are measure-zero events in $\\theta$: away
    from them this is the derivative of the optimised mesh, and across one it sees only
    its side (tests/test_implicit.py, `test_derivative_across_a_flip_is_each_sides`).
    Start from an optimised mesh (e.g. `optimize(...).mesh`); then the forward solve
    takes two or three Newton steps.

    **Arguments:**

    - `rtol`, `atol`: converged after a Newton step of at most `atol + rtol * |y|` in
      every coordinate.
    - `max_steps`: Newton steps at most.
    - `linear_rtol`, `linear_atol`: the derivative's CG stops when the preconditioned
      residual is at most `linear_rtol` times the right-hand side's, plus `linear_atol`.
    - `linear_max_steps`: CG iterations at most (forward steps are truncated there; a
      derivative solve that needs more raises with a message naming this option, or
      gives NaN with `EQX_ON_ERROR=nan`).
    - `forcing`: the forward Newton steps' CG relative residual (in (0, 1)).
    - `boundary`: where the boundary vertices are while the interior is minimised.
      `"hold"` (the default): where `mesh` has them, so the derivative sees the
      boundary only through `mesh.points`. `"trace"`: the sliding vertices first go to
      `trace_targets(mesh, energy.rho)`, where `optimize`'s default
      `boundary="trace"` puts them, and the derivative includes their response to the
      density's parameters (the targets are a differentiable function of $\\rho$; the
      vertices' order along each segment is held, as the loop holds it). On a mesh
      `optimize` optimised with its default boundary the forward points are the same
      as with `"hold"` (the sliding vertices are already at their targets); the
      derivative with respect to $\\rho$ then is that of the loop's fixed point, whose
      boundary moves with $\\rho$.
    - `full_output`: return an `ImplicitSolution` (points, `result`, `n_steps`, `n_hvp`)
      instead of raising when the forward solve fails.

    **Returns:** `(n_points, 2)` optimised positions (boundary vertices unchanged, or at
    their trace targets with `boundary="trace"`), or
    the `ImplicitSolution` with `full_output=True`. A forward solve that fails raises
    (`max_steps` reached, or no decrease) unless `full_output=True`.
    """
    _check("rtol", rtol)
    _check("atol", atol)
    if rtol == 0 and atol == 0:
        raise ValueError("`rtol` and `atol` cannot both be 0.")
    _check("max_steps", max_steps, integer=True, low=1)
    _check("linear_rtol", linear_rtol, high=1.0)
    _check("linear_atol", linear_atol)
    if linear_rtol == 0 and linear_atol == 0:
        raise ValueError("`linear_rtol` and `linear_atol` cannot both be 0.")
    _check("linear_max_steps", linear_max_steps, integer=True, low=1)
    _check("forcing", forcing, low=0.0, high=1.0, open_low=True)
    if not isinstance(full_output, bool):
        raise ValueError(f"`full_output` must be a bool, got {full_output!r}.")
    if boundary not in ("hold", "trace"):
        raise ValueError(f"`boundary` must be 'hold' or 'trace', got {boundary!r}.")
    free = _free_index(mesh)
    # the probes read positions on the host: from the given mesh, whose points are
    # concrete (the traced targets are not, under a derivative with respect to rho)
    pr = probes(mesh, free) if free.size else None
    if boundary == "trace":
        mesh = mesh.with_points(trace_targets(mesh, energy.rho))
    if free.size == 0:
        zero = jnp.zeros((), jnp.int32)
        sol = ImplicitSolution(mesh.points, optx.RESULTS.successful, zero, zero)
        return sol if full_output else sol.points
    opts = dict(
        rtol=float(rtol),
        atol=float(atol),
        max_steps=int(max_steps),
        linear_rtol=float(linear_rtol),
        linear_atol=float(linear_atol),
        linear_max_steps=int(linear_max_steps),
        forcing=float(forcing),
    )
    sol = _solve(mesh, energy, jnp.asarray(free), pr, opts)
    if full_output:
        return sol
    code = jnp.where(
        sol.result == optx.RESULTS.successful,
        0,
        jnp.where(sol.result == optx.RESULTS.nonlinear_max_steps_reached, 1, 2),
    )
    return eqx.branched_error_if(sol.points, code > 0, code, _MESSAGES)


def jaxopt_minimize(mesh: Mesh, energy: AbstractEnergy, *, tol: float = 1e-12, maxiter: int = 2000):
    """Cross-check: `jaxopt.LBFGS` on the same energy, interior vertices free, connectivity
    frozen. **Returns:** `(points, energy value)`."""
    with warnings.catch_warnings():
        # jaxopt announces on import that it is unmaintained; it is only a cross-check here
        warnings.simplefilter("ignore", DeprecationWarning)
        import jaxopt

    idx = jnp.asarray(_free_index(mesh))
    base = mesh.points

    def fn(y):
        return energy(base.at[idx].set(y), mesh)

    res = jaxopt.LBFGS(fun=fn, tol=tol, maxiter=maxiter).run(base[idx])
    pts = base.at[idx].set(res.params)
    return pts, fn(res.params)
