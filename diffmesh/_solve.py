"""The optimisation loop: flips interleaved with vertex updates, all inside one jit.

``000_6d9cd82716772d5f.txt`` "Basic algorithm" and ``002_37b963742fc69a97.txt`` §2–3:
alternate "fix the points, optimise the connectivity" (Lawson flips for the lift of the
energy's own $u$, so the connectivity is $DT_u$) with "fix the connectivity, optimise the
points" (a closed-form fixed-point update, or a step of an optimistix minimiser driven
through its `init`/`step` API so that flips can run between steps).

Every iteration is one body of a `lax.while_loop` with static shapes; progress reaches
the host once per chunk of iterations. No step ever leaves an inverted triangle:
fixed-point updates are limited by `max_feasible_step` (times a safety factor) and then
backtracked until the energy does not increase; solver steps see an energy of $+\\infty$
on inverted meshes, so their Armijo line search rejects such trials.

Quasi-Newton memory after a flip. The solver's objective is the energy at the Delaunay
($DT_u$) connectivity of the trial points themselves: each evaluation first flips (on
stop-gradient points), so it is one function of the points alone, continuous across
flips (for CVT it is exactly the Voronoi energy, which does not depend on a
triangulation; for ODT it is $E(P, DT_u(P))$, continuous because the lower hull of the
lifted points is unique as a function). The curvature pairs therefore stay valid when
the carried mesh flips, and the default `memory="keep"` keeps them. `memory="reset"`
re-initialises the solver after every pass that flipped, as a baseline; the history
records each reset (`reset`). Measured at N = 1e4 (benchmarks/README.md): on CVT,
L-BFGS with reset restarted as steepest descent at 197 of 400 iterations and ended at
N E = 0.16578, with keep at 0.16469 (converged at rtol 1e-10 after 791 iterations).
An earlier design evaluated trials at the carried (possibly non-Delaunay) connectivity;
there, kept memory stalled the line search, because the fan value of a non-Delaunay
mesh can lie below the Voronoi energy the next step is measured against.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._boundary import (
    constrain_displacement,
    feasible_steps,
    max_feasible_step,
    project_points,
)
from ._domain import Polygon
from ._energy._base import AbstractEnergy, CVTEnergy, ODTEnergy
from ._energy._cvt import cvt_gradient
from ._energy._odt import _uses_closed_form
from ._fast import loop_metrics, odt_closed_form_fused
from ._flip import DEFAULT_RTOL, _count_illegal, _flip_loop, default_capacity
from ._functions import AbstractConvexFunction, SquaredNorm
from ._geometry import signed_areas
from ._mesh import Mesh, restore_order, spatial_order
from ._metrics import count_inverted


class Result(enum.IntEnum):
    """Result codes of `optimize` (`Solution.result`)."""

    SUCCESSFUL = 0
    """A stopping tolerance was met."""
    MAX_STEPS_REACHED = 1
    """`max_steps` iterations without meeting a tolerance."""
    STALLED = 2
    """No admissible step made progress; the last valid mesh is returned."""
    NONFINITE = 3
    """The energy became non-finite; the last finite mesh is returned."""


FIXED_POINT_METHODS = ("odt-fixed-point", "cvt-lloyd")
SOLVER_METHODS = ("lbfgs", "bfgs", "nonlinear-cg", "gradient-descent")
METHODS = FIXED_POINT_METHODS + SOLVER_METHODS
FLIP_SCHEDULES = ("every", "interval", "violation", "never")
HISTORY_KEYS = (
    "energy",
    "grad_norm",
    "max_displacement",
    "flips",
    "min_angle_deg",
    "n_inverted",
    "step_size",
    "reset",
)


class _ArmijoGradientDescent(optx.AbstractGradientDescent):
    """Steepest descent with a backtracking Armijo line search (optimistix's
    `GradientDescent` uses a fixed learning rate, which could accept an inverted mesh)."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: optx.SteepestDescent = optx.SteepestDescent()
    search: optx.BacktrackingArmijo = optx.BacktrackingArmijo()


def _make_solver(method: str):
    tol = dict(rtol=1e-14, atol=1e-300)
    if method == "lbfgs":
        return optx.LBFGS(**tol)
    if method == "bfgs":
        return optx.BFGS(**tol)
    if method == "nonlinear-cg":
        return optx.NonlinearCG(**tol)
    return _ArmijoGradientDescent(**tol)


class Solution(eqx.Module):
    """What `optimize` returns.

    **Fields:** `mesh` (the final mesh, always valid), `result` (a `Result` code),
    `n_steps`, `history` (dict of per-iteration NumPy arrays, keys `HISTORY_KEYS`; entry
    `k` describes the mesh after iteration `k + 1`, with entry 0 of `energy` etc. being
    the initial mesh), `wall_time_s`, `compile_time_s`.
    """

    mesh: Mesh
    result: int
    n_steps: int
    history: dict
    wall_time_s: float
    compile_time_s: float

    @property
    def result_name(self) -> str:
        return Result(self.result).name.lower()


class Optimizer(eqx.Module):
    """A configured optimisation problem: pure JAX `init` / `run` / `solve`.

    Build it with `make_optimizer` (or let `optimize` do it). `solve(mesh)` is a pure
    function of the mesh, so it can be `jax.vmap`-ed over a batch of same-shape meshes.
    """

    energy: AbstractEnergy
    lift: AbstractConvexFunction
    solver: optx.AbstractMinimiser | None
    method: str = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    flip: str = eqx.field(static=True)
    flip_every: int = eqx.field(static=True)
    fix_boundary: bool = eqx.field(static=True)
    memory: str = eqx.field(static=True)
    capacity: int = eqx.field(static=True)
    fast: bool = eqx.field(static=True)
    safety: float
    scale: float
    rtol: float
    gtol: float
    xtol: float
    flip_rtol: float

    # -- pieces ------------------------------------------------------------------------

    def _objective(self, y, mesh):
        p = project_points(mesh, y, mesh.points, fix_boundary=self.fix_boundary)
        bad = count_inverted(_with_points(mesh, p)) > 0
        if self.flip != "never":
            # the energy at the Delaunay (DT_u) connectivity of the trial points: one
            # function of the points alone, continuous across flips, so the solver's
            # curvature pairs and Armijo reference stay valid from step to step. Flips
            # are discrete: they see the points through stop_gradient.
            # (an inverted trial is rejected anyway: no flipping there)
            trial = _with_points(mesh, jax.lax.stop_gradient(p))
            flipped = jax.lax.cond(bad, lambda m: m, lambda m: self._flip_all(m)[0], trial)
            mesh = _with_points(flipped, p)
        # divided by the typical diagonal of the Hessian, 2 |Omega| / N for both energies
        # (CVT: 2 m_i; ODT: 2 sum |tau| / 3), so that the solver's identity start (and
        # every restart after a flip) takes a Lloyd-sized step instead of a gradient-sized
        # one, which is 1 / (2 m_i) ~ N times smaller
        e = self.energy(p, mesh) / self.scale
        return jnp.where(bad | ~jnp.isfinite(e), jnp.inf, e), None

    def _evaluate(self, mesh, update: bool):
        """`(energy, projected gradient, fixed-point direction)` at the mesh's points; the
        direction (the constrained step to the energy's closed-form update) only when
        `update`, else `None`.

        Fast paths, tested equal to the reference to 1e-12 (tests/test_fast.py): the
        closed-form ODT energy with fixed boundary vertices (`odt_closed_form_fused`: one
        pass, one scatter), and the clipped CVT energy by the fan algorithm (one fan for
        the energy, $2 m_i (p_i - c_i)$ and Lloyd's map). Otherwise: `jax.value_and_grad`
        of the energy and its `update`.
        """
        energy, p = self.energy, mesh.points
        u = None
        if self._fast_odt:
            bnd = jnp.any(mesh.neighbors < 0, axis=1)
            e, g, u = odt_closed_form_fused(p, mesh.triangles, bnd)
            e, g = energy.rho.value * e, energy.rho.value * g
        elif self._fast_cvt:
            _, mass, centroid, terms = energy.terms(p, mesh)
            e, g, u = jnp.sum(terms), cvt_gradient(p, mass, centroid), centroid
        else:
            e, g = jax.value_and_grad(energy)(p, mesh)
            if update:
                u = energy.update(mesh)
        g = constrain_displacement(mesh, g, fix_boundary=self.fix_boundary)
        if not update:
            return e, g, None
        return e, g, constrain_displacement(mesh, u - p, fix_boundary=self.fix_boundary)

    @property
    def _fast_odt(self) -> bool:
        # the fused kernel's gradient is exact at interior vertices only
        return (
            self.fast
            and isinstance(self.energy, ODTEnergy)
            and _uses_closed_form(self.energy.u, self.energy.rho)
            and self.fix_boundary
        )

    @property
    def _fast_cvt(self) -> bool:
        # 2 m (p - c) is the gradient at every site when all are free (clipped cells)
        return (
            self.fast
            and isinstance(self.energy, CVTEnergy)
            and self.energy.algorithm == "fan"
            and self.energy.edges is not None
        )

    def _flip_all(self, mesh):
        rtol = jnp.asarray(self.flip_rtol, dtype=mesh.points.dtype)
        return _flip_loop(
            mesh, self.lift, rtol, jnp.asarray(3 * mesh.n_triangles + 100), self.capacity
        )

    def _flip(self, mesh, k):
        if self.flip == "never":
            return mesh, jnp.int32(0)
        if self.flip == "every":
            return self._flip_all(mesh)
        if self.flip == "interval":
            due = (k + 1) % self.flip_every == 0
        else:  # "violation"
            rtol = jnp.asarray(self.flip_rtol, dtype=mesh.points.dtype)
            due = _count_illegal(mesh, self.lift, rtol) > 0
        return jax.lax.cond(due, self._flip_all, lambda m: (m, jnp.int32(0)), mesh)

    def _fixed_point_step(self, c):
        """One fixed-point iteration from the carry: step along the carried direction,
        else along the diagonally preconditioned gradient.

        Both tries are one `lax.while_loop` around a single `_step`, so the flip loop
        and the energy evaluation appear once in the compiled program (compile time).
        """
        mesh, e0, k = c["mesh"], c["energy"], c["k"]
        keep = (c["gradient"], c["direction"])

        def preconditioned_gradient():
            # The closed-form update is not always a descent direction (boundary
            # treatment, simultaneous moves); the diagonally preconditioned gradient
            # -g_i / (2 sum|tau| / 3) (the per-vertex Newton step of the ODT energy) is.
            p = mesh.points
            area = jnp.abs(signed_areas(p, mesh.triangles))
            w = (
                jnp.zeros(p.shape[0], p.dtype)
                .at[mesh.triangles.reshape(-1)]
                .add(jnp.repeat(area, 3))
            )
            dg = -c["gradient"] / (2.0 * jnp.maximum(w, 1e-300) / 3.0)[:, None]
            # interior vertices only: on the boundary the ODT gradient favours
            # collapsing boundary triangles (their area leaves the energy)
            return constrain_displacement(mesh, dg, fix_boundary=True)

        def body(state):
            tries, _ = state
            d = jax.lax.cond(tries == 0, lambda: c["direction"], preconditioned_gradient)
            return tries + 1, self._step(mesh, d, e0, k, keep)

        rejected = (mesh, jnp.int32(0), e0) + keep + (jnp.zeros_like(e0), jnp.asarray(False))
        _, res = jax.lax.while_loop(
            lambda s: (s[0] < 2) & ~s[1][-1], body, (jnp.int32(0), rejected)
        )
        return res

    def _step(self, mesh, d, e0, k, keep):
        """Step along `d`, cut to keep every triangle valid, flipped to $DT_u$, and
        backtracked until the energy of the flipped mesh does not increase.

        The acceptance test is on the energy after the flips, the same function of the
        points (the energy at the $DT_u$ connectivity) that the solver methods minimise;
        flipping to $DT_u$ only lowers it (``002_37b963742fc69a97.txt`` §2), so a step that
        lowers the energy at the old connectivity is accepted too.

        **Returns:** `(mesh, n_flips, energy, gradient, direction, alpha, accepted)`, with
        the input mesh, `e0` and `keep = (gradient, direction)` when no step is accepted.
        """
        p, tri = mesh.points, mesh.triangles
        # One vertex heading into a degenerate triangle must not stall all the others:
        # vertices of triangles that would block a step of 1/2 wait this iteration.
        roots = feasible_steps(p, tri, d)
        blocking = self.safety * roots < 0.5

        def wait(_):
            hit = jnp.where(blocking[:, None], tri, p.shape[0]).reshape(-1)
            held = jnp.zeros(p.shape[0], dtype=bool).at[hit].set(True, mode="drop")
            dw = jnp.where(held[:, None], 0.0, d)
            return dw, max_feasible_step(p, tri, dw)

        d, amax = jax.lax.cond(jnp.any(blocking), wait, lambda _: (d, jnp.min(roots)), None)
        alpha = jnp.minimum(1.0, self.safety * amax)
        slack = 1e-14 * jnp.abs(e0)  # rounding: equal energies are not an increase

        def attempt(a):
            m = _with_points(
                mesh, project_points(mesh, p + a * d, p, fix_boundary=self.fix_boundary)
            )
            m, n_flips = self._flip(m, k)
            e, g, dn = self._evaluate(m, update=True)
            return m, n_flips, e, g, dn

        def cond(c):
            a, it, (_, _, e1, _, _) = c
            return ((e1 > e0 + slack) | ~jnp.isfinite(e1)) & (it < 41)

        def body(c):
            a, it, _ = c
            # the first pass tries alpha itself, then halves: one `attempt` in the
            # program, not two
            a = jnp.where(it == 0, a, 0.5 * a)
            return a, it + 1, attempt(a)

        never = (mesh, jnp.int32(0), jnp.asarray(jnp.inf, e0.dtype)) + tuple(keep)
        alpha, _, out = jax.lax.while_loop(cond, body, (alpha, 0, never))
        m, n_flips, e1, g1, d1 = out
        ok = (e1 <= e0 + slack) & jnp.isfinite(e1) & (alpha >= 1e-6)
        keep = (mesh, jnp.int32(0), e0) + tuple(keep)
        m, n_flips, e1, g1, d1 = jax.tree.map(
            lambda new, old: jnp.where(ok, new, old), (m, n_flips, e1, g1, d1), keep
        )
        return m, n_flips, e1, g1, d1, jnp.where(ok, alpha, 0.0), ok

    # -- the loop ----------------------------------------------------------------------

    def init(self, mesh: Mesh):
        """The loop carry for a mesh (energy, history buffers, solver state)."""
        dtype = mesh.points.dtype
        fixed_point = self.solver is None
        e, g, d = self._evaluate(mesh, update=fixed_point)
        ang, n_inv, _ = loop_metrics(mesh.points, mesh.triangles, jnp.zeros(mesh.n_points, dtype))
        hist = {k: jnp.zeros(self.max_steps + 1, dtype=dtype) for k in HISTORY_KEYS}
        hist["energy"] = hist["energy"].at[0].set(e)
        hist["grad_norm"] = hist["grad_norm"].at[0].set(jnp.max(jnp.abs(g)))
        hist["min_angle_deg"] = hist["min_angle_deg"].at[0].set(ang)
        hist["n_inverted"] = hist["n_inverted"].at[0].set(n_inv.astype(dtype))
        state = self._solver_init(mesh.points, mesh)
        return dict(
            mesh=mesh,
            y=mesh.points,
            state=state,
            k=jnp.int32(0),
            done=jnp.asarray(False),
            result=jnp.int32(Result.MAX_STEPS_REACHED),
            energy=e,
            # fixed-point methods carry the gradient and the next direction, computed in
            # the same pass as the energy at the end of the previous iteration
            gradient=g if fixed_point else None,
            direction=d,
            stuck=jnp.int32(0),
            hist=hist,
        )

    def _solver_init(self, y, mesh):
        """Only the array part of the solver state travels in the loop carry; its static
        part (e.g. the jaxpr of a linear operator) is rebuilt by tracing `init` and must
        not change between steps, as in optimistix's own loop."""
        if self.solver is None:
            return None
        return eqx.filter(self._full_solver_init(y, mesh), eqx.is_array)

    def _full_solver_init(self, y, mesh):
        f_struct = jax.ShapeDtypeStruct((), y.dtype)
        return self.solver.init(self._objective, y, mesh, {}, f_struct, None, frozenset())

    def _body(self, c):
        mesh, k = c["mesh"], c["k"]
        old = mesh.points
        reset = jnp.asarray(False)
        if self.solver is None:
            mesh, n_flips, e, g, direction, alpha, _ = self._fixed_point_step(c)
            y, state = mesh.points, None
        else:
            static = eqx.partition(self._full_solver_init(c["y"], mesh), eqx.is_array)[1]
            full = eqx.combine(c["state"], static)
            y, full, _ = self.solver.step(self._objective, c["y"], mesh, {}, full, frozenset())
            state = eqx.filter(full, eqx.is_array)
            mesh = _with_points(mesh, project_points(mesh, y, old, fix_boundary=self.fix_boundary))
            alpha = jnp.asarray(1.0, old.dtype)
            mesh, n_flips = self._flip(mesh, k)
            if self.memory == "reset":
                reset = n_flips > 0
                state = jax.lax.cond(reset, lambda: self._solver_init(y, mesh), lambda: state)
            e, g, direction = self._evaluate(mesh, update=False)
        moved = jnp.max(jnp.abs(mesh.points - old)) > 0
        gn = jnp.max(jnp.abs(g))
        disp = jnp.linalg.norm(mesh.points - old, axis=-1)
        ang, n_inv, max_disp = loop_metrics(mesh.points, mesh.triangles, disp)
        finite = jnp.isfinite(e)
        rel = jnp.abs(c["energy"] - e) / jnp.maximum(jnp.abs(e), 1e-300)
        converged = moved & ((rel <= self.rtol) | (max_disp <= self.xtol)) | (gn <= self.gtol)
        stuck = jnp.where(moved | (n_flips > 0), 0, c["stuck"] + 1)
        # a fixed-point step cut below 1e-6 by the validity limit makes no real progress
        tiny = (self.solver is None) & (alpha < 1e-6) & (n_flips == 0)
        stuck = jnp.where(tiny, c["stuck"] + 1, stuck)
        converged = converged & ~tiny
        # a small energy change from a step that backtracking cut short is no sign of
        # convergence: the relative-change test counts for (nearly) full steps only
        converged = converged & ((alpha >= 0.5) | (gn <= self.gtol))
        stalled = stuck >= (1 if self.solver is None else 20)
        k1 = k + 1
        hist = c["hist"]
        vals = dict(
            energy=e,
            grad_norm=gn,
            max_displacement=max_disp,
            flips=n_flips.astype(e.dtype),
            min_angle_deg=ang,
            n_inverted=n_inv.astype(e.dtype),
            step_size=alpha,
            reset=reset.astype(e.dtype),
        )
        hist = {key: hist[key].at[k1].set(vals[key]) for key in HISTORY_KEYS}
        result = jnp.where(
            ~finite,
            Result.NONFINITE,
            jnp.where(
                converged,
                Result.SUCCESSFUL,
                jnp.where(stalled, Result.STALLED, Result.MAX_STEPS_REACHED),
            ),
        ).astype(jnp.int32)
        done = ~finite | converged | stalled | (k1 >= self.max_steps)
        # keep the last finite mesh
        mesh = jax.tree.map(lambda a, b: jnp.where(finite, a, b), mesh, c["mesh"])
        return dict(
            mesh=mesh,
            y=jnp.where(finite, y, c["y"]),
            state=state,
            k=k1,
            done=done,
            result=result,
            energy=jnp.where(finite, e, c["energy"]),
            gradient=g if self.solver is None else None,
            direction=direction,
            stuck=stuck,
            hist=hist,
        )

    def run(self, carry, stop_at):
        """Iterate until done or `k == stop_at` (a traced int: one compilation serves all
        chunks)."""
        return jax.lax.while_loop(
            lambda c: ~c["done"] & (c["k"] < stop_at), lambda c: self._body(c), carry
        )

    def solve(self, mesh: Mesh):
        """`init` then `run` to the end: `(mesh, result, n_steps, history arrays)`."""
        c = self.run(self.init(mesh), self.max_steps)
        return c["mesh"], c["result"], c["k"], c["hist"]


def _with_points(mesh, p):
    return eqx.tree_at(lambda m: m.points, mesh, p)


@eqx.filter_jit
def _jit_init(opt, mesh):
    return opt.init(mesh)


@eqx.filter_jit
def _jit_run(opt, carry, stop_at):
    return opt.run(carry, stop_at)


def default_method(energy) -> str:
    """The energy's own fixed-point method: `"odt-fixed-point"` for ODT (given as `"odt"`
    or an `ODTEnergy`), `"cvt-lloyd"` otherwise."""
    odt = energy == "odt" if isinstance(energy, str) else isinstance(energy, ODTEnergy)
    return "odt-fixed-point" if odt else "cvt-lloyd"


def make_optimizer(
    mesh: Mesh,
    energy="odt",
    method: str | None = None,
    *,
    max_steps: int = 200,
    rho=None,
    u=None,
    domain: Polygon | None = None,
    flip: str = "every",
    flip_every: int = 1,
    fix_boundary: bool | None = None,
    memory: str = "keep",
    safety: float = 0.9,
    rtol: float = 1e-10,
    gtol: float = 0.0,
    xtol: float = 0.0,
    max_degree: int = 16,
    degree: int = 6,
    capacity: int | None = None,
    fast: bool = True,
) -> Optimizer:
    """Validate the arguments of `optimize` and build the `Optimizer` (see `optimize`)."""
    if isinstance(energy, str):
        if energy == "odt":
            energy = ODTEnergy(u=u, rho=rho, degree=degree)
        elif energy == "cvt":
            convex = domain is not None and domain.is_convex
            energy = CVTEnergy(
                rho=rho,
                domain=domain if convex else None,
                max_degree=max_degree,
                degree=min(degree, 4) if rho is None else degree,
            )
            if u is not None:
                raise ValueError("`u` is an ODT parameter; the CVT energy takes no `u`.")
        else:
            raise ValueError(f"`energy` must be 'odt', 'cvt' or an AbstractEnergy, got {energy!r}.")
    elif not isinstance(energy, AbstractEnergy):
        raise ValueError(
            f"`energy` must be 'odt', 'cvt' or an AbstractEnergy, got {type(energy).__name__}."
        )
    if method is None:
        method = default_method(energy)
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS}, got {method!r}.")
    if method == "odt-fixed-point" and not isinstance(energy, ODTEnergy):
        raise ValueError("`method` 'odt-fixed-point' needs the ODT energy.")
    if method == "cvt-lloyd" and not isinstance(energy, CVTEnergy):
        raise ValueError("`method` 'cvt-lloyd' needs the CVT energy.")
    if flip not in FLIP_SCHEDULES:
        raise ValueError(f"`flip` must be one of {FLIP_SCHEDULES}, got {flip!r}.")
    if flip == "never" and isinstance(energy, CVTEnergy):
        # measured: Lloyd without flips drove the fan "energy" of the non-Delaunay mesh
        # negative (experiments/convergence, N = 2000)
        raise ValueError(
            "`flip` 'never' cannot be used with the CVT energy: its cells are the dual of "
            "the Delaunay triangulation, so the mesh must be flipped to Delaunay."
        )
    if fix_boundary is None:
        # ODT: boundary vertices stay put by default. The ODT energy with sliding boundary
        # vertices is lowered by flattening boundary triangles (their interpolation error
        # vanishes): measured at N = 1e4, L-BFGS ends with a min angle of 2e-5 degrees and
        # the fixed point with 9.5 degrees, against 22 and 24 degrees with the boundary
        # fixed (benchmarks/README.md). iFEM's ODT smoother fixes boundary nodes too.
        fix_boundary = isinstance(energy, ODTEnergy)
    if memory not in ("reset", "keep"):
        raise ValueError(f"`memory` must be 'reset' or 'keep', got {memory!r}.")
    for name, val in (("rtol", rtol), ("gtol", gtol), ("xtol", xtol)):
        if not isinstance(val, int | float) or val < 0 or not np.isfinite(val):
            raise ValueError(f"`{name}` must be a finite number >= 0, got {val!r}.")
    if rtol <= 0 and gtol <= 0 and xtol <= 0:
        raise ValueError("at least one of `rtol`, `gtol`, `xtol` must be > 0.")
    if not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"`max_steps` must be a positive integer, got {max_steps!r}.")
    if not isinstance(flip_every, int) or flip_every < 1:
        raise ValueError(f"`flip_every` must be a positive integer, got {flip_every!r}.")
    if not 0 < safety < 1:
        raise ValueError(f"`safety` must be in (0, 1), got {safety!r}.")
    if domain is not None:
        # re-tag against the domain: raises when the mesh does not match it
        Mesh.from_arrays(np.asarray(mesh.points), np.asarray(mesh.triangles), domain=domain)
    energy.validate(mesh)
    lift = energy.u if isinstance(energy, ODTEnergy) else SquaredNorm()
    solver = None if method in FIXED_POINT_METHODS else _make_solver(method)
    return Optimizer(
        energy=energy,
        lift=lift,
        solver=solver,
        method=method,
        max_steps=max_steps,
        flip=flip,
        flip_every=flip_every,
        fix_boundary=fix_boundary,
        memory=memory,
        capacity=default_capacity(mesh.n_triangles) if capacity is None else capacity,
        fast=bool(fast),
        safety=safety,
        scale=float(
            2.0 * jnp.sum(jnp.abs(signed_areas(mesh.points, mesh.triangles))) / mesh.n_points
        ),
        rtol=rtol,
        gtol=gtol,
        xtol=xtol,
        flip_rtol=DEFAULT_RTOL,
    )


def optimize(
    mesh: Mesh,
    energy="odt",
    method: str | None = None,
    *,
    max_steps: int = 200,
    rho=None,
    u=None,
    domain: Polygon | None = None,
    chunk: int | None = None,
    progress: Callable[[int, float], None] | None = None,
    reorder: bool | None = None,
    **options,
) -> Solution:
    """Optimise the vertex positions and the connectivity of `mesh` for an energy.

    **Arguments:**

    - `mesh`: the starting `Mesh` (valid, boundary tagged).
    - `energy`: `"odt"`, `"cvt"` or an `AbstractEnergy`. `"cvt"` clips cells to `domain`
      when it is convex and uses the interior-cells variant otherwise.
    - `method`: `"odt-fixed-point"` (default for ODT), `"cvt-lloyd"` (default for CVT),
      `"lbfgs"`, `"bfgs"`, `"nonlinear-cg"` or `"gradient-descent"` (optimistix
      minimisers stepped through `init`/`step`).
    - `max_steps`: iteration cap.
    - `rho`, `u`: density and convex function of the energy when it is given by name.
    - `domain`: the `Polygon`; the mesh's boundary must lie on it.
    - `chunk`: iterations per compiled call (progress granularity; default all).
    - `progress`: optional callback `progress(n_steps, energy)` after each chunk.
    - `reorder`: renumber the vertices along a Hilbert curve for the run
      (`spatial_order`; memory-local gathers and scatters, measured 5-15 % faster per
      iteration at N = 1e5) and number them back in the returned mesh. Default (`None`):
      on for `ODTEnergy` and `CVTEnergy`, whose values do not depend on the numbering;
      off for other energies, which may hold per-vertex data.
    - `options`: `flip` (`"every"`, `"interval"`, `"violation"`, `"never"`),
      `flip_every`, `fix_boundary` (default: `True` for ODT, `False` for CVT; see
      `make_optimizer`), `memory` (`"keep"`, default, or `"reset"`), `safety` (fraction of
      the largest non-inverting step), `rtol` (relative energy change), `gtol`
      (max-norm of the projected gradient), `xtol` (max displacement / local edge
      length), `max_degree`, `degree`, `capacity`, `fast` (default `True`: the fused
      single-pass kernels where they apply, see `Optimizer._evaluate`; `False`: autodiff
      and the energy's own `update` everywhere, the reference they are tested against).

    **Returns:** a `Solution`.
    """
    opt = make_optimizer(
        mesh, energy, method, max_steps=max_steps, rho=rho, u=u, domain=domain, **options
    )
    if reorder is None:
        reorder = isinstance(opt.energy, ODTEnergy | CVTEnergy)
    order = None
    if reorder:
        mesh, order = spatial_order(mesh)
    if chunk is None:
        chunk = max_steps
    if not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"`chunk` must be a positive integer, got {chunk!r}.")
    t0 = time.perf_counter()
    carry = jax.block_until_ready(_jit_init(opt, mesh))
    carry = jax.block_until_ready(_jit_run(opt, carry, jnp.int32(min(chunk, max_steps))))
    compile_and_first = time.perf_counter() - t0
    t1 = time.perf_counter()
    if progress is not None:
        progress(int(carry["k"]), float(carry["energy"]))
    while not bool(carry["done"]):
        stop = int(carry["k"]) + chunk
        carry = jax.block_until_ready(_jit_run(opt, carry, jnp.int32(stop)))
        if progress is not None:
            progress(int(carry["k"]), float(carry["energy"]))
    wall = compile_and_first + (time.perf_counter() - t1)
    n = int(carry["k"])
    hist = {k: np.asarray(v[: n + 1]) for k, v in carry["hist"].items()}
    final = carry["mesh"] if order is None else restore_order(carry["mesh"], order)
    return Solution(
        mesh=final,
        result=int(carry["result"]),
        n_steps=n,
        history=hist,
        wall_time_s=wall,
        compile_time_s=compile_and_first,
    )
