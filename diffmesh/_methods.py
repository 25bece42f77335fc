"""The methods of the loop: one interface, `init` and `step`, for the fixed points and the
optimistix minimisers.

The loop (`_solve.py`) owns termination, history and the last-valid-mesh rule; a method
owns only how one iteration moves the points. Between the point updates a method flips
the mesh by the problem's schedule (`Problem.flip_if_due`).
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from ._descent import diagonal_newton_direction
from ._dtype import for_predicates
from ._problem import Problem
from ._search import PLACE_SAFETY, FeasibleBacktracking, Placement


class Step(eqx.Module):
    """What one iteration of a method reports to the loop."""

    mesh: object
    n_flips: jax.Array
    energy: jax.Array
    gradient: jax.Array
    alpha: jax.Array
    reset: jax.Array
    state: object


class AbstractMethod(eqx.Module):
    """How one iteration moves the points.

    `init(problem, mesh, evaluation)` gives the method's carry from the start mesh and
    `problem.evaluate(mesh, with_update=self.needs_update)`; `step(problem, mesh, state,
    energy, k)` does iteration `k` and returns a `Step`. `stall_patience` is the number of
    iterations without progress after which the loop reports `Result.STALLED`.
    """

    stall_patience: eqx.AbstractClassVar[int]
    needs_update: eqx.AbstractClassVar[bool]

    @abc.abstractmethod
    def init(self, problem: Problem, mesh, evaluation):
        """The method's carry."""

    @abc.abstractmethod
    def step(self, problem: Problem, mesh, state, energy, k) -> Step:
        """One iteration."""

    def placed_step(self, problem: Problem, mesh, state, energy, k, placement: Placement) -> Step:
        """One iteration after the boundary placement (`Placement`), which restarts the
        method at the placed mesh (`init`); the step's flips count the placement's."""
        search = FeasibleBacktracking(safety=PLACE_SAFETY)
        zero = jnp.zeros_like(mesh.points)
        keep = search.rejected(mesh, energy, zero, zero)
        res = search.search(
            problem, mesh, placement.move, energy, k, keep, placement, True, self.needs_update
        )
        state = jax.lax.cond(
            res.accepted,
            lambda: self.init(problem, res.mesh, (res.energy, res.gradient, res.direction)),
            lambda: state,
        )
        s = self.step(problem, res.mesh, state, res.energy, k)
        return eqx.tree_at(lambda s: s.n_flips, s, s.n_flips + res.n_flips)


class FixedPoint(AbstractMethod):
    """The energy's closed-form fixed-point map as a descent, with `FeasibleBacktracking`
    (``000_6d9cd82716772d5f.txt``: the ODT iteration $p_i \\leftarrow p_i^*$ and Lloyd's
    $p_i \\leftarrow c_i$, each step cut to validity and accepted only if the energy does
    not increase; when rejected, the diagonally preconditioned gradient is tried).

    The carry is `(gradient, direction)`, computed in the same evaluation as the energy
    at the end of the previous iteration.
    """

    search: FeasibleBacktracking
    stall_patience: ClassVar[int] = 1
    needs_update: ClassVar[bool] = True

    def init(self, problem, mesh, evaluation):
        _, g, d = evaluation
        return g, d

    def step(self, problem, mesh, state, energy, k):
        return self._tries(problem, mesh, state, energy, k, None)

    def placed_step(self, problem, mesh, state, energy, k, placement):
        return self._tries(problem, mesh, state, energy, k, placement)

    def _tries(self, problem, mesh, state, energy, k, placement):
        gradient, direction = state
        keep = self.search.rejected(mesh, energy, gradient, direction)

        # The tries are one `lax.while_loop` around a single search, so the flip loop
        # and the energy evaluation appear once in the compiled program (compile time):
        # the boundary placement first (try -1, kept or not without an energy test; the
        # method restarts from its mesh, whose evaluation is the carry `init` takes),
        # then the step to `update`, then the diagonally preconditioned gradient.
        def body(c):
            tries, res, placed = c
            branches = [
                lambda: res.direction,
                lambda: diagonal_newton_direction(res.mesh, res.gradient),
            ]
            if placement is not None:
                branches.insert(0, lambda: placement.move)
            d = jax.lax.switch(tries - first, branches)
            out = self.search.search(problem, res.mesh, d, res.energy, k, res, placement, tries < 0)
            if placement is not None:
                placed = jnp.where(tries < 0, out.n_flips, placed)
                out = out.as_start(tries < 0)
            return tries + 1, out, placed

        first = 0 if placement is None else -1
        _, res, placed = jax.lax.while_loop(
            lambda c: (c[0] < 2) & ~c[1].accepted, body, (jnp.int32(first), keep, jnp.int32(0))
        )
        return Step(
            res.mesh,
            res.n_flips + placed,
            res.energy,
            res.gradient,
            res.alpha,
            jnp.asarray(False),
            (res.gradient, res.direction),
        )


def make_minimiser(method: str) -> eqx.Module:
    """The optimistix minimiser of a method name (`_minimisers.py`, imported here: the
    fixed-point methods never load optimistix)."""
    from ._minimisers import make_minimiser

    return make_minimiser(method)


class Minimiser(AbstractMethod):
    """An optimistix minimiser of `Problem.objective`, driven through its `init` / `step`
    API so that the mesh is flipped between steps.

    Quasi-Newton memory after a flip: the objective is continuous across flips (see
    `Problem.objective`), so `memory="keep"` keeps the curvature pairs; `"reset"`
    re-initialises the solver after every pass that flipped (a baseline; the history
    records each reset). Only the array part of the solver state travels in the carry;
    its static part is rebuilt by tracing `init` and must not change between steps, as in
    optimistix's own loop.

    The iterate and the solver state are float64 even for float32 points (optimistix's
    L-BFGS keeps its inner products in the default float dtype, float64 under x64);
    the energies and gradients it sees are evaluated at the float32 points.
    """

    solver: eqx.Module  # an `optimistix.AbstractMinimiser`
    memory: str = eqx.field(static=True, default="keep")
    stall_patience: ClassVar[int] = 20
    needs_update: ClassVar[bool] = False

    def _full_init(self, problem, y, mesh):
        f_struct = jax.ShapeDtypeStruct((), y.dtype)
        return self.solver.init(problem.objective, y, mesh, {}, f_struct, None, frozenset())

    def _array_init(self, problem, y, mesh):
        return eqx.filter(self._full_init(problem, y, mesh), eqx.is_array)

    def init(self, problem, mesh, evaluation):
        y = for_predicates(mesh.points)
        return y, self._array_init(problem, y, mesh)

    def step(self, problem, mesh, state, energy, k):
        y, arrays = state
        old = mesh.points
        static = eqx.partition(self._full_init(problem, y, mesh), eqx.is_array)[1]
        full = eqx.combine(arrays, static)
        y, full, _ = self.solver.step(problem.objective, y, mesh, {}, full, frozenset())
        arrays = eqx.filter(full, eqx.is_array)
        mesh = mesh.with_points(problem.project(mesh, y.astype(old.dtype), old))
        mesh, n_flips = problem.flip_if_due(mesh, k)
        reset = jnp.asarray(False)
        if self.memory == "reset":
            reset = n_flips > 0
            arrays = jax.lax.cond(reset, lambda: self._array_init(problem, y, mesh), lambda: arrays)
        e, g, _ = problem.evaluate(mesh, with_update=False)
        return Step(mesh, n_flips, e, g, jnp.asarray(1.0, old.dtype), reset, (y, arrays))
