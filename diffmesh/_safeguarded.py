"""The robust solver methods: preconditioned quasi-Newton directions with the fixed
points' local, validity-keeping line search.

Why not optimistix's minimisers as they are (measured, issue 12; benchmarks/README.md):
from a random start at N = 1e4 ODT L-BFGS ended with N_T Q 0.707 and a 0-degree triangle
(the fixed point: 0.622). Its line search is global: one interior vertex pressed against
a boundary edge (the energy keeps decreasing through the inversion, the objective is
$+\\infty$ beyond it) cuts the step of every vertex to nothing, and the unpreconditioned
start $H_0 = \\gamma I$ moves the small cells of a random start $\\sim N$ times too
little (the energy's Hessian diagonal is $2 m_i$ for CVT, $\\tfrac23 |\\omega_i|$ for
ODT, ``000_6d9cd82716772d5f.txt`` ODT / CVT).

`Safeguarded` keeps the quasi-Newton idea (Liu et al. 2009, L-BFGS for CVT) and changes
the two things that failed:

- the start of the inverse-Hessian model is the energy's own diagonal, read from the
  fixed-point map: $H_0 = \\mathrm{diag}(h_i)$ with $h_i = -d_i\\cdot g_i / |g_i|^2$ for
  the fixed-point step $d_i = \\Phi(P)_i - p_i$ (for CVT exactly $1 / 2m_i$: Lloyd's step
  is $-g_i / 2m_i$); for ODT the vertex Hessian's inverse. So the first step, and every
  step after a memory reset, is (nearly) the fixed point's;
- the line search is the fixed points' `FeasibleBacktracking`: a step is cut to keep
  every triangle valid, vertices whose triangles would block half a step are slowed or
  wait (a local cut, not a global one), and the step is halved until the energy of the
  flipped mesh does not increase. When the quasi-Newton direction is rejected the fixed-point
  direction is tried in the same iteration and the memory is cleared.

Curvature pairs $(s, y)$ are the constrained moves and gradient changes actually made;
a pair with $s\\cdot y \\le 10^{-10} |s||y|$ (across a flip the ODT energy has a kink) is
skipped, so the model stays positive definite.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from ._descent import diagonal_newton_direction, patch_areas
from ._energy._base import ODTEnergy
from ._methods import AbstractMethod, Step
from ._search import FeasibleBacktracking


RULES = ("lbfgs", "nonlinear-cg", "gradient-descent")


class SafeguardedState(eqx.Module):
    gradient: jax.Array
    fixed_point: jax.Array  # the constrained step to the closed-form map
    s: jax.Array  # (memory, n, 2), newest first
    y: jax.Array
    valid: jax.Array  # (memory,) bool
    direction: jax.Array  # the previous direction (nonlinear CG)
    zg: jax.Array  # z . g of the previous iteration (nonlinear CG)


def _dot(a, b):
    return jnp.sum(a * b)


def diagonal_inverse(mesh, gradient, fixed_point, rho, *, odt: bool):
    """Per-vertex $h_i$, the inverse of the energy's Hessian diagonal.

    ODT: $h_i = 3 / (2 \\sum_{\\tau \\ni p_i} \\rho(c_\\tau) |\\tau|)$, the vertex
    Hessian of $\\int u_I \\rho$ (``000_6d9cd82716772d5f.txt``, ODT). Not read from the ODT
    map: with a non-uniform $\\rho$ that map is not a scaled gradient step, and near the
    minimum its step does not vanish with the gradient (measured: the ratio grew without
    bound and L-BFGS halved every step).

    Other energies: $h_i = -d_i \\cdot g_i / |g_i|^2$ from the fixed-point step $d_i$
    (CVT: exactly $1 / 2 m_i$, Lloyd's step is $-g_i / 2 m_i$), and where that is not
    positive, its mean over the vertices where it is."""
    if odt:
        w = patch_areas(mesh, rho)
        return 1.5 / jnp.maximum(w, jnp.finfo(w.dtype).tiny)
    gg = jnp.sum(gradient * gradient, axis=-1)
    dg = -jnp.sum(fixed_point * gradient, axis=-1)
    ok = (gg > 0) & (dg > 0)
    h = jnp.where(ok, dg / jnp.where(ok, gg, 1.0), 0.0)
    mean = jnp.sum(h) / jnp.maximum(jnp.sum(ok), 1).astype(h.dtype)
    return jnp.where(ok, h, jnp.where(mean > 0, mean, 1.0))


class Safeguarded(AbstractMethod):
    """A preconditioned quasi-Newton (or nonlinear-CG, or steepest-descent) direction
    with `FeasibleBacktracking` and the fixed-point fallback (module docstring).

    `rule`: `"lbfgs"` (two-loop recursion, `memory` pairs, $H_0 = \\gamma\\,
    \\mathrm{diag}(h)$ with $\\gamma = s\\cdot y / (y\\cdot \\mathrm{diag}(h)\\, y)$ of the
    newest pair, clipped to $[0.1, 10]$), `"nonlinear-cg"` (preconditioned Polak–Ribière+,
    restarted when not a descent direction; for CVT its $\\beta$ is 0 at every step, so it
    takes Lloyd's steps: benchmarks/README.md, "Quality from random starts") or
    `"gradient-descent"` ($-\\mathrm{diag}(h)\\, g$).
    """

    search: FeasibleBacktracking
    rule: str = eqx.field(static=True, default="lbfgs")
    memory: int = eqx.field(static=True, default=8)
    reset_on_flip: bool = eqx.field(static=True, default=False)
    stall_patience: ClassVar[int] = 2
    needs_update: ClassVar[bool] = True

    def __check_init__(self):
        if self.rule not in RULES:
            raise ValueError(f"`rule` must be one of {RULES}, got {self.rule!r}.")

    def init(self, problem, mesh, evaluation):
        _, g, d = evaluation
        m = self.memory if self.rule == "lbfgs" else 1
        z = jnp.zeros((m,) + g.shape, g.dtype)
        return SafeguardedState(
            g, d, z, z, jnp.zeros(m, bool), jnp.zeros_like(g), jnp.zeros((), g.dtype)
        )

    def _direction(self, problem, mesh, st: SafeguardedState):
        g = st.gradient
        odt = isinstance(problem.energy, ODTEnergy)
        h = diagonal_inverse(mesh, g, st.fixed_point, problem.energy.rho, odt=odt)[:, None]
        if self.rule == "gradient-descent":
            return -h * g, st.zg
        if self.rule == "nonlinear-cg":
            z = h * g
            zg = _dot(z, g)
            # Polak-Ribiere+ with the preconditioned gradient; s holds the previous g
            beta = jnp.where(
                st.valid[0] & (st.zg > 0), jnp.maximum(0.0, _dot(z, g - st.s[0]) / st.zg), 0.0
            )
            d = -z + beta * st.direction
            # the step along d that minimises the model with Hessian diag(1 / h) (1 for
            # d = -h g): CG needs its step length, the search only shortens a step
            scale = -_dot(g, d) / jnp.maximum(_dot(d, d / h), jnp.finfo(g.dtype).tiny)
            return jnp.clip(scale, 0.0, 4.0) * d, zg

        def first(q, pair):
            s, y, ok = pair
            sy = _dot(s, y)
            a = jnp.where(ok, _dot(s, q) / jnp.where(ok, sy, 1.0), 0.0)
            return q - a * y, a

        q, alphas = jax.lax.scan(first, g, (st.s, st.y, st.valid))
        s0, y0 = st.s[0], st.y[0]
        gamma = jnp.where(
            st.valid[0],
            jnp.clip(
                _dot(s0, y0) / jnp.maximum(_dot(y0, h * y0), jnp.finfo(g.dtype).tiny), 0.1, 10.0
            ),
            1.0,
        )
        r = gamma * h * q

        def second(r, pair):
            s, y, ok, a = pair
            sy = _dot(s, y)
            b = jnp.where(ok, _dot(y, r) / jnp.where(ok, sy, 1.0), 0.0)
            return r + jnp.where(ok, a - b, 0.0) * s, None

        r, _ = jax.lax.scan(second, r, (st.s, st.y, st.valid, alphas), reverse=True)
        return -r, st.zg

    def step(self, problem, mesh, state, energy, k):
        return self._tries(problem, mesh, state, energy, k, None)

    def placed_step(self, problem, mesh, state, energy, k, placement):
        return self._tries(problem, mesh, state, energy, k, placement)

    def _tries(self, problem, mesh, state, energy, k, placement):
        keep = self.search.rejected(mesh, energy, state.gradient, state.fixed_point)

        def restarted(st, moved, g, fp):
            # `init` at the placed mesh, without copying the memory buffers: its pairs
            # are marked invalid instead of zeroed, and every use of a pair is masked by
            # `valid` (the directions below, and the pushes after the loop)
            if placement is None:
                return st

            def pick(new, old):
                return jnp.where(moved, new, old)

            return eqx.tree_at(
                lambda s: (s.gradient, s.fixed_point, s.valid, s.direction, s.zg),
                st,
                (
                    pick(g, st.gradient),
                    pick(fp, st.fixed_point),
                    st.valid & ~moved,
                    pick(jnp.zeros_like(st.direction), st.direction),
                    pick(jnp.zeros_like(st.zg), st.zg),
                ),
            )

        def quasi_newton(m, st):
            qn, zg = self._direction(problem, m, st)
            qn = problem.constrain(m, qn)
            # not a descent direction (a stale model): the fixed point's step instead
            return jnp.where(_dot(qn, st.gradient) < 0, qn, st.fixed_point), zg

        # One `lax.while_loop` around a single search (as `FixedPoint`): the boundary
        # placement first (try -1; a moved mesh restarts the method, `init`, from the
        # placed mesh's evaluation), then the quasi-Newton direction, the fixed point's
        # step and the diagonally preconditioned gradient. `res` carries the current
        # mesh's gradient and fixed-point step (`rejected`).
        def body(c):
            tries, res, zg, base = c
            moved = base[0]
            branches = [
                lambda: quasi_newton(
                    res.mesh, restarted(state, moved, res.gradient, res.direction)
                ),
                lambda: (res.direction, zg),
                lambda: (diagonal_newton_direction(res.mesh, res.gradient), zg),
            ]
            if placement is not None:
                branches.insert(0, lambda: (placement.move, zg))
            d, zg = jax.lax.switch(jnp.minimum(tries - first, len(branches) - 1), branches)
            out = self.search.search(problem, res.mesh, d, res.energy, k, res, placement, tries < 0)
            if placement is not None:
                placing = tries < 0
                base = jax.tree.map(
                    lambda a, b: jnp.where(placing, a, b),
                    (out.accepted, out.mesh.points, out.gradient, out.direction, out.n_flips),
                    base,
                )
                out = out.as_start(placing)
            return tries + 1, out, zg, base

        first = 0 if placement is None else -1
        base = (jnp.asarray(False), mesh.points, state.gradient, state.fixed_point, jnp.int32(0))
        init = (jnp.int32(first), keep, state.zg, base)
        tries, res, zg, (moved, base, g, fp, placed) = jax.lax.while_loop(
            lambda c: (c[0] < 3) & ~c[1].accepted, body, init
        )
        st = restarted(state, moved, g, fp)
        # the quasi-Newton direction failed: forget the model. `reset` (the history's
        # record) is the memory policy's: a flipping pass under memory="reset"
        reset = jnp.asarray(False)
        if self.reset_on_flip:
            reset = res.n_flips > 0
        forget = (res.accepted & (tries > 1)) | reset
        s_new = res.mesh.points - base
        y_new = res.gradient - g
        sy = _dot(s_new, y_new)
        ok = res.accepted & (sy > 1e-10 * jnp.sqrt(_dot(s_new, s_new) * _dot(y_new, y_new)))
        ok = ok & jnp.isfinite(sy)
        if self.rule == "lbfgs":
            valid = jnp.where(forget, jnp.zeros_like(st.valid), st.valid)
            push = lambda buf, new: jnp.concatenate([new[None], buf[:-1]])  # noqa: E731
            s = jnp.where(ok, push(st.s, s_new), st.s)
            y = jnp.where(ok, push(st.y, y_new), st.y)
            valid = jnp.where(ok, push(valid, jnp.asarray(True)), valid)
            new = SafeguardedState(res.gradient, res.direction, s, y, valid, st.direction, zg)
        else:
            used = res.mesh.points - base
            alpha = jnp.where(res.alpha > 0, res.alpha, 1.0)
            d_used = jnp.where(res.accepted & ~forget, used / alpha, jnp.zeros_like(used))
            new = SafeguardedState(
                res.gradient,
                res.direction,
                g[None],  # the previous gradient, for Polak-Ribiere
                st.y,
                jnp.asarray([True]) & res.accepted & ~forget,
                d_used,
                zg,
            )
        new = jax.tree.map(lambda a, b: jnp.where(res.accepted, a, b), new, st)
        return Step(res.mesh, res.n_flips + placed, res.energy, res.gradient, res.alpha, reset, new)
