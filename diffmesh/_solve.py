"""The optimisation loop: flips interleaved with vertex updates, all inside one jit.

``000_6d9cd82716772d5f.txt`` "Basic algorithm" and ``002_37b963742fc69a97.txt`` §2–3:
alternate "fix the points, optimise the connectivity" (Lawson flips for the lift of the
energy's own $u$, so the connectivity is $DT_u$) with "fix the connectivity, optimise the
points" (a method's step: a closed-form fixed point, or an optimistix minimiser driven
through its `init`/`step` API so that flips can run between steps).

The pieces: `Problem` (the energy, its lift, the boundary rule and the flip schedule;
`_problem.py`), an `AbstractMethod` (`_methods.py`: `FixedPoint` with its descent
(`_descent.py`) and search (`_search.py`), or `Minimiser`), and this loop, which owns
termination, the history and the last-valid-mesh rule. Every iteration is one body of a
`lax.while_loop` with static shapes; progress reaches the host once per chunk of
iterations. No step ever leaves an inverted triangle: fixed-point steps are limited by
`max_feasible_step` and backtracked, solver steps see $+\\infty$ on inverted meshes.

Measured effect of the quasi-Newton memory policy and the objective's design:
benchmarks/README.md.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _checkpoint
from ._angles import improve_angles
from ._boundary import (
    TRACE_EXPONENT,
    host_trace_targets,
    local_spacing,
    trace_targets,
)
from ._checkpoint import checkpoints
from ._density import Uniform
from ._domain import Polygon
from ._dtype import like, rounding_floor, traced_float
from ._energy._base import AbstractEnergy, CVTEnergy, ODTEnergy
from ._energy._odt import _uses_closed_form
from ._fast import loop_metrics
from ._flip import DEFAULT_RTOL, default_capacity
from ._free import check_free_sites, free_site_mesh, has_ghosts, is_free_site_start
from ._functions import SquaredNorm
from ._host_lloyd import host_cvt_evaluation, host_lloyd, host_odt_evaluation, retriangulated
from ._mesh import (
    Mesh,
    VertexKind,
    device_array,
    host_array,
    is_padding,
    restore_order,
    spatial_order,
    strip_padding,
)
from ._methods import AbstractMethod, FixedPoint, Minimiser, make_minimiser
from ._options import (
    FIXED_POINT_METHODS,
    FLIP_SCHEDULES,
    METHODS,
    SOLVER_METHODS,
    OptionError,
    SolverOptions,
)
from ._problem import Problem
from ._rebalance import rebalance_boundary, vertex_weight
from ._safeguarded import RULES as SAFEGUARDED_RULES, Safeguarded
from ._search import PLACE_REACH, FeasibleBacktracking, Placement
from ._shard import shard_mesh, sharded_devices
from ._solution import HISTORY_KEYS, Result, Solution
from ._trace_cache import persistent_jit
from ._voronoi import halfplanes


__all__ = [
    "FIXED_POINT_METHODS",
    "FLIP_SCHEDULES",
    "HISTORY_KEYS",
    "METHODS",
    "SOLVER_METHODS",
    "LoopState",
    "Optimizer",
    "Result",
    "Solution",
    "default_method",
    "make_optimizer",
    "optimize",
]


class LoopState(eqx.Module):
    """The carry of the loop."""

    mesh: Mesh
    method_state: object
    k: jax.Array
    done: jax.Array
    result: jax.Array
    energy: jax.Array
    stuck: jax.Array
    history: dict
    targets: jax.Array | None = None


HISTORY_MIN = 1024
"""The smallest history buffer (`history_size`)."""


def history_size(max_steps: int) -> int:
    """The length of the loop's history buffers for `max_steps` iterations: the next
    power of two above `max_steps`, at least `HISTORY_MIN`.

    Why not `max_steps + 1`: the buffers' shape is compiled into the loop, and every run
    with a new `max_steps` compiled it again. By their signatures, about 22 of the 84
    distinct loop programs the test suite compiled differed only in `max_steps`, a
    tolerance or the mesh's scale (all traced now). 1024 entries of each of the eight
    keys are 64 KiB."""
    return max(HISTORY_MIN, 1 << int(max_steps).bit_length())


def _record(history: dict, k, values: dict) -> dict:
    """Write iteration `k`'s values (missing keys: 0) into the history buffers."""
    out = {}
    for key in HISTORY_KEYS:
        buf = history[key]
        out[key] = buf.at[k].set(values.get(key, jnp.zeros((), buf.dtype)).astype(buf.dtype))
    return out


class Optimizer(eqx.Module):
    """A configured optimisation: a `Problem`, an `AbstractMethod` and the stopping rule;
    pure JAX `init` / `run` / `solve`.

    Build it with `make_optimizer` (or let `optimize` do it). `solve(mesh)` is a pure
    function of the mesh, so it can be `jax.vmap`-ed over a batch of same-shape meshes.
    """

    problem: Problem
    method: AbstractMethod
    method_name: str = eqx.field(static=True)
    # traced, not static: a new `max_steps` (up to `history_size - 1`) or tolerance
    # reuses the compiled loop; on the host `int(opt.max_steps)`
    max_steps: int = eqx.field(converter=lambda n: np.asarray(n, dtype=np.int32))
    rtol: float = eqx.field(converter=traced_float)
    gtol: float = eqx.field(converter=traced_float)
    xtol: float = eqx.field(converter=traced_float)
    history_size: int = eqx.field(static=True)

    def __check_init__(self):
        if self.history_size <= int(self.max_steps):
            raise ValueError(
                f"`history_size` must exceed `max_steps` ({int(self.max_steps)}), got "
                f"{self.history_size!r}: pass `history_size(max_steps)` (as `make_optimizer` "
                "does)."
            )

    @property
    def energy(self) -> AbstractEnergy:
        return self.problem.energy

    def init(self, mesh: Mesh, raw=None, targets=None) -> LoopState:
        """The loop carry for a mesh (energy, method state, history buffers); `raw`: the
        energy's `value_grad_update` at the mesh when already known (`Problem.evaluate`),
        `targets`: the trace targets when already known (`trace_targets`)."""
        dtype = mesh.points.dtype
        evaluation = self.problem.evaluate(mesh, with_update=self.method.needs_update, raw=raw)
        e, g, _ = evaluation
        ang, n_inv, _ = loop_metrics(
            mesh.points,
            mesh.triangles,
            jnp.zeros(mesh.n_points, dtype),
            mask=self.problem.quality_mask(mesh),
        )
        hist = {key: jnp.zeros(self.history_size, dtype=dtype) for key in HISTORY_KEYS}
        hist = _record(
            hist,
            0,
            dict(energy=e, grad_norm=jnp.max(jnp.abs(g)), min_angle_deg=ang, n_inverted=n_inv),
        )
        if not self.problem.trace:
            targets = None
        elif targets is None:
            targets = trace_targets(mesh, self.problem.energy.rho)
        else:
            targets = targets.astype(dtype)
        return LoopState(
            mesh=mesh,
            method_state=self.method.init(self.problem, mesh, evaluation),
            k=jnp.int32(0),
            done=jnp.asarray(False),
            result=jnp.int32(Result.MAX_STEPS_REACHED),
            energy=e,
            stuck=jnp.int32(0),
            history=hist,
            targets=targets,
        )

    def _placement(self, c: LoopState) -> Placement:
        """This iteration's boundary placement (`Placement`): the sliding vertices towards
        their trace targets (`trace_targets`), as far as every triangle stays valid (the
        search's limit), then flipped; the method restarts there. Sliding vertices of a
        triangle that would invert before the target are slowed or wait (the method
        moves the interior vertex in the way); nothing happens (and the method's memory
        is kept) when no vertex can move."""
        mesh = c.mesh
        p = mesh.points
        sliding = (mesh.vertex_kind == VertexKind.SLIDING)[:, None]
        d = jnp.where(sliding, c.targets - p, 0.0)
        # at most a third of the longest incident edge per iteration (the shortest would
        # freeze a tight cluster of boundary vertices), with flips in between: a
        # far target is reached through many small, valid moves (the connectivity along
        # the way changes), not blocked by the first triangle it would invert
        dn = jnp.linalg.norm(d, axis=-1)
        limit = PLACE_REACH * local_spacing(mesh, longest=True)
        d = d * jnp.minimum(1.0, limit / jnp.where(dn > 0, dn, 1.0))[:, None]
        tol = 1e-10 * jnp.sqrt(jnp.asarray(self.problem.scale, p.dtype))
        return Placement(move=d, targets=c.targets, reach=dn <= limit, tol=tol)

    def step(self, c: LoopState) -> LoopState:
        """One iteration: the boundary placement (`Problem.trace`), the method's step,
        then the metrics, termination and history."""
        old = c.mesh.points
        args = (self.problem, c.mesh, c.method_state, c.energy, c.k)
        if self.problem.trace:
            s = self.method.placed_step(*args, self._placement(c))
        else:
            s = self.method.step(*args)
        mesh, e, n_flips, alpha = s.mesh, s.energy, s.n_flips, s.alpha
        gn = jnp.max(jnp.abs(s.gradient))
        disp = jnp.linalg.norm(mesh.points - old, axis=-1)
        ang, n_inv, max_disp = loop_metrics(
            mesh.points, mesh.triangles, disp, mask=self.problem.quality_mask(mesh)
        )
        # moves at the rounding level are not progress (float32 projections)
        moved = max_disp > rounding_floor(mesh.points.dtype, 16.0)
        finite = jnp.isfinite(e)
        rel = jnp.abs(c.energy - e) / jnp.maximum(jnp.abs(e), jnp.finfo(e.dtype).tiny)
        # a relative change below a few ulps is rounding (float32: 4.8e-7 > rtol's 1e-10)
        rtol = jnp.maximum(like(self.rtol, e), rounding_floor(e.dtype))
        gtol = like(self.gtol, gn)
        converged = moved & ((rel <= rtol) | (max_disp <= like(self.xtol, max_disp))) | (gn <= gtol)
        stuck = jnp.where(moved | (n_flips > 0), 0, c.stuck + 1)
        # a step cut below 1e-6 by the validity limit makes no real progress
        tiny = (alpha < 1e-6) & (n_flips == 0)
        stuck = jnp.where(tiny, c.stuck + 1, stuck)
        converged = converged & ~tiny
        # a small energy change from a step that backtracking cut short is no sign of
        # convergence: the relative-change test counts for (nearly) full steps only
        converged = converged & ((alpha >= 0.5) | (gn <= gtol))
        stalled = stuck >= self.method.stall_patience
        k1 = c.k + 1
        hist = _record(
            c.history,
            k1,
            dict(
                energy=e,
                grad_norm=gn,
                max_displacement=max_disp,
                flips=n_flips,
                min_angle_deg=ang,
                n_inverted=n_inv,
                step_size=alpha,
                reset=s.reset,
            ),
        )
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
        # keep the last finite mesh. The method's carry is not reverted: a non-finite
        # energy ends the loop, so it is never used again, and a select over it (the
        # L-BFGS history is 2 x memory x N x 2) costs a full copy per iteration.
        return LoopState(
            mesh=jax.tree.map(lambda a, b: jnp.where(finite, a, b), mesh, c.mesh),
            method_state=s.state,
            k=k1,
            done=done,
            result=result,
            energy=jnp.where(finite, e, c.energy),
            stuck=stuck,
            history=hist,
            targets=c.targets,
        )

    def run(self, state: LoopState, stop_at) -> LoopState:
        """Iterate until done or `k == stop_at` (a traced int: one compilation serves all
        chunks)."""
        # a lambda, not the bound method: jax hashes the body, and `self` holds tracers
        return jax.lax.while_loop(
            lambda c: ~c.done & (c.k < stop_at), lambda c: self.step(c), state
        )

    def solve(self, mesh: Mesh) -> Solution:
        """`init` then `run` to the end, as a `Solution` (history buffers of length
        `history_size`, zero after `n_steps`; no timings). Pure: usable under `jit` and
        `vmap`."""
        c = self.run(self.init(mesh), self.max_steps)
        return Solution(mesh=c.mesh, result=c.result, n_steps=c.k, history=c.history)


@persistent_jit
def _jit_init(opt, mesh, raw=None, targets=None):
    return opt.init(mesh, raw, targets)


def _host_evaluation(opt: Optimizer, mesh: Mesh):
    """The start's evaluation for `Optimizer.init`, computed on the host, else `None`
    (`init` evaluates in its program): for the CVT fan with uniform $\\rho$ on a convex
    domain (`host_cvt_evaluation`) and for the closed-form ODT energy with a fixed
    boundary (`host_odt_evaluation`: $u = \\|x\\|^2$, uniform $\\rho$, the fused kernel the
    loop evaluates); float64, one device.

    Why: the evaluation was most of `init`'s compilation, a second compiled copy of what
    the loop compiles anyway (measured: CVT at 1e4, 2.4-3.2 s of compile with it, 0.7-0.8 s
    without; ODT at 2,000 vertices, the default job, 1.7 s without the host evaluation);
    on the host it costs one NumPy pass."""
    energy, problem = opt.energy, opt.problem
    common = (
        problem.fast
        and problem.confine is None
        and mesh.points.dtype == jnp.float64
        and sharded_devices(mesh) is None  # one device: the carry keeps its placement
    )
    cvt = (
        isinstance(energy, CVTEnergy)
        and energy.algorithm == "fan"
        and energy.edges is not None
        and isinstance(energy.rho, Uniform)
    )
    odt = (
        isinstance(energy, ODTEnergy)
        and problem.fix_boundary
        and _uses_closed_form(energy.u, energy.rho)
    )
    if not (common and (cvt or odt)):
        return None
    tri = host_array(mesh.triangles)
    if is_padding(tri).any():
        return None
    p, nbr = host_array(mesh.points), host_array(mesh.neighbors)
    if cvt:
        e, g, c = host_cvt_evaluation(p, tri, nbr, host_array(energy.edges))
    else:
        e, g, c = host_odt_evaluation(p, tri, nbr)
    v = float(energy.rho.value)
    return device_array(np.asarray(v * e)), device_array(v * g), device_array(c)


def _host_targets(opt: Optimizer, mesh: Mesh):
    """The trace targets for `Optimizer.init`, computed on the host for a uniform
    $\\rho$ (`host_trace_targets`, float64, one device), else `None` (`init` computes them
    in its program)."""
    rho = opt.energy.rho
    if not (
        opt.problem.trace
        and isinstance(rho, Uniform)
        and mesh.points.dtype == jnp.float64
        and sharded_devices(mesh) is None
    ):
        return None
    weight = max(float(rho.value), 0.0) ** TRACE_EXPONENT
    return device_array(
        host_trace_targets(
            host_array(mesh.points),
            host_array(mesh.segments),
            host_array(mesh.vertex_kind),
            host_array(mesh.vertex_segment),
            weight,
        )
    )


@persistent_jit
def _jit_run(opt, carry, stop_at):
    return opt.run(carry, stop_at)


def default_method(energy) -> str:
    """The method `optimize` runs when none is given: the ODT fixed point for ODT (given
    as `"odt"` or an `ODTEnergy`; with its CVT warm start, `SolverOptions.warm_start`),
    the safeguarded L-BFGS (`"lbfgs"`) for CVT: an energy's `preferred_method`, else its
    own `fixed_point_method`, else `"lbfgs"`.

    Why L-BFGS for CVT, not Lloyd (the CVT default until 2026-12-21, still
    `method="cvt-lloyd"`): from random starts on the unit square it ends lower and better
    shaped and meets the quality target in fewer iterations (`bench_quality.py`, 300
    steps, seeds 0 and 1: N E 0.16510 / 0.16501 against Lloyd's 0.16582 / 0.16577 at
    N = 1e4, 0.16269 against 0.16338 / 0.16336 at 1e5, 0.16196 against 0.16261 at 1e6;
    `bench_time_to_quality.py`: N E <= 0.165 with min angle >= 30 in 15 iterations
    against 63-65 at 1e5)."""
    if isinstance(energy, str):
        return "odt-fixed-point" if energy == "odt" else "lbfgs"
    return energy.preferred_method or energy.fixed_point_method or "lbfgs"


def _own_fixed_point(energy) -> str | None:
    """The energy's own fixed-point method (`"odt-fixed-point"`, `"cvt-lloyd"`), or None."""
    if isinstance(energy, str):
        return {"odt": "odt-fixed-point", "cvt": "cvt-lloyd"}.get(energy)
    return energy.fixed_point_method if isinstance(energy, AbstractEnergy) else None


def _energy_by_name(energy, rho, u, domain, options: SolverOptions):
    if energy == "odt":
        return ODTEnergy(u=u, rho=rho, quad_degree=options.quad_degree)
    if energy == "cvt":
        if u is not None:
            raise ValueError("`u` is an ODT parameter; the CVT energy takes no `u`.")
        return CVTEnergy(
            rho=rho,
            domain=domain,
            max_degree=options.max_degree,
            # uniform rho: the fan is closed form; 4 serves the polygon algorithm
            quad_degree=min(options.quad_degree, 4) if rho is None else options.quad_degree,
        )
    raise ValueError(f"`energy` must be 'odt', 'cvt' or an AbstractEnergy, got {energy!r}.")


def _free_site_domain(energy, domain):
    """The convex domain of a free-site run (a mesh with ghosts): `domain`, or the one
    of a `CVTEnergy` given with it."""
    if not isinstance(energy, CVTEnergy) or energy.edges is None:
        raise ValueError(
            "`mesh` has ghost vertices (free sites, `free_site_mesh`): it needs the CVT "
            "energy with a convex `domain`."
        )
    if domain is None:
        raise ValueError("`domain`: a free-site mesh (with ghost vertices) needs its domain.")
    return domain


def _free_site_start(mesh: Mesh, energy, domain) -> Mesh:
    """`mesh` with ghosts added (`free_site_mesh`) when it is a triangulation of free
    sites in the convex `domain` and the energy is CVT; `mesh` itself otherwise."""
    named = isinstance(energy, str) and energy == "cvt"
    cvt = named or (isinstance(energy, CVTEnergy) and energy.edges is not None)
    if not (cvt and is_free_site_start(mesh, domain)):
        return mesh
    return free_site_mesh(np.asarray(mesh.points), domain, dtype=mesh.points.dtype)


LLOYD_RELAXATION = 1.8
"""`SolverOptions.relaxation`'s default for Lloyd ($\\omega$; 1 for the ODT fixed point).
Over-relaxing a fixed-point map speeds its slow, smooth modes by up to $\\omega$ and
turns its fast ones into oscillations of factor $\\omega - 1$, so the gain stops short of
2; each over-relaxed step is accepted only if the energy does not rise. Measured
(experiments/relaxation.py, N = 1e4, issue 12's start after `rebalance_boundary`, seeds
0-2): Lloyd N E after 300 steps 0.16547-0.16562 at 1, 0.16521-0.16532 at 1.5,
0.16511-0.16525 at 1.8 (600 steps: 0.16513-0.16525 at 1, 0.16486-0.16501 at 1.8). CVT
`nonlinear-cg` (robust), whose steps are Lloyd's, the same. Not L-BFGS, whose unit step
is its model's: 0.16465-0.16469 at 1, 0.16470-0.16471 at 1.8."""


def make_optimizer(
    mesh: Mesh,
    energy="odt",
    method: str | None = None,
    *,
    rho=None,
    u=None,
    domain: Polygon | None = None,
    options: SolverOptions | None = None,
    **kwargs,
) -> Optimizer:
    """Validate the arguments of `optimize` and build the `Optimizer` (see `optimize`).

    The options come as a `SolverOptions` (`options=`) or as its fields by keyword (not
    both)."""
    if options is None:
        options = SolverOptions.from_kwargs(**kwargs)
    elif kwargs:
        raise TypeError(f"pass either `options` or keyword options, not both ({sorted(kwargs)}).")
    elif not isinstance(options, SolverOptions):
        raise TypeError(f"`options` must be a SolverOptions, got {type(options).__name__}.")
    if isinstance(energy, str):
        energy = _energy_by_name(energy, rho, u, domain, options)
    elif not isinstance(energy, AbstractEnergy):
        raise ValueError(
            f"`energy` must be 'odt', 'cvt' or an AbstractEnergy, got {type(energy).__name__}."
        )
    if method is None:
        method = default_method(energy)
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS}, got {method!r}.")
    named = {"odt-fixed-point": "ODT", "cvt-lloyd": "CVT"}
    if method in named and energy.fixed_point_method != method:
        raise ValueError(f"`method` {method!r} needs the {named[method]} energy.")
    if options.flip == "never" and energy.needs_delaunay:
        # measured: Lloyd without flips drove the fan "energy" of the non-Delaunay mesh
        # negative (experiments/convergence, N = 2000)
        raise ValueError(
            "`flip` 'never' cannot be used with the CVT energy: its cells are the dual of "
            "the Delaunay triangulation, so the mesh must be flipped to Delaunay."
        )
    rule = options.boundary_rule
    # the host checks see the mesh without padding, on this host (`_shard.py`)
    checked = _host_view(mesh)
    free = has_ghosts(checked)
    if free:
        domain = _free_site_domain(energy, domain)
        check_free_sites(checked, domain)
        # no vertex slides: the sites are interior, the ghosts fixed
        rule = "fixed"
        n_sites = int(np.sum(np.asarray(checked.vertex_kind) != VertexKind.GHOST))
        scale = 2.0 * domain.area / n_sites
    else:
        if domain is not None:
            # re-tag against the domain: raises when the mesh does not match it
            Mesh.from_arrays(
                np.asarray(checked.points), np.asarray(checked.triangles), domain=domain
            )
        # on the host: the mesh is concrete here, and op by op this was six dispatches
        p = np.asarray(checked.points, dtype=np.float64)[np.asarray(checked.triangles)]
        e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
        area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
        scale = float(2.0 * area / mesh.n_points)
    energy.validate(checked)
    energy = energy.for_mesh(checked)
    problem = Problem(
        energy=energy,
        lift=energy.lift,
        scale=scale,
        flip_rtol=DEFAULT_RTOL,
        fix_boundary=rule != "slide",
        trace=rule == "trace",
        confine=jnp.asarray(halfplanes(domain)) if free else None,
        flip=options.flip,
        flip_every=options.flip_every,
        capacity=(
            default_capacity(mesh.n_triangles) if options.capacity is None else options.capacity
        ),
        fast=options.fast,
    )
    relax = options.relaxation
    if relax is None:
        # nonlinear CG on CVT takes Lloyd's steps (`Safeguarded`), and gains as Lloyd does
        lloyd = energy.fixed_point_method == "cvt-lloyd" and method in (
            "cvt-lloyd",
            "fixed-point",
            "nonlinear-cg",
        )
        relax = LLOYD_RELAXATION if lloyd else 1.0
    if method in FIXED_POINT_METHODS:
        algorithm = FixedPoint(FeasibleBacktracking(safety=options.safety, relaxation=relax))
    elif options.robust and method in SAFEGUARDED_RULES:
        algorithm = Safeguarded(
            FeasibleBacktracking(safety=options.safety, relaxation=relax),
            rule=method,
            reset_on_flip=options.memory == "reset",
        )
    else:
        algorithm = Minimiser(make_minimiser(method), memory=options.memory)
    return Optimizer(
        problem=problem,
        method=algorithm,
        method_name=method,
        max_steps=options.max_steps,
        rtol=options.rtol,
        gtol=options.gtol,
        xtol=options.xtol,
        history_size=history_size(options.max_steps),
    )


def _host_view(mesh: Mesh) -> Mesh:
    """`mesh` itself, or for a mesh with padding triangles or sharded across processes,
    `strip_padding(mesh)` (unpadded, on this host)."""
    tri = mesh.triangles
    if getattr(tri, "is_fully_addressable", True) and not is_padding(np.asarray(tri)).any():
        return mesh
    return strip_padding(mesh)


def _placed_like(mesh: Mesh, devices) -> Mesh:
    """`mesh` sharded over `devices` again (`shard_mesh`), or as it is for `None`."""
    return mesh if devices is None else shard_mesh(mesh, devices)


def optimize(
    mesh: Mesh,
    energy="odt",
    method: str | None = None,
    *,
    rho=None,
    u=None,
    domain: Polygon | None = None,
    chunk: int | None = None,
    progress: Callable[[int, float], None] | None = None,
    stop: Callable[[], bool] | None = None,
    reorder: bool | None = None,
    checkpoint_every: int | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    resume: bool | str | os.PathLike = False,
    options: SolverOptions | None = None,
    **kwargs,
) -> Solution:
    """Optimise the vertex positions and the connectivity of `mesh` for an energy.

    **Arguments:**

    - `mesh`: the starting `Mesh` (valid, boundary tagged).
    - `energy`: `"odt"`, `"cvt"` or an `AbstractEnergy`. `"cvt"` clips cells to `domain`
      when it is convex and cuts them by its boundary otherwise.
    - `method`: `"odt-fixed-point"` (default for ODT), `"cvt-lloyd"` (Lloyd; the CVT
      default before 2026-12-21), `"lbfgs"` (default for CVT; `default_method` says why),
      `"fixed-point"` (the same iteration for any energy: a step to `energy.update`),
      `"lbfgs"`, `"bfgs"`, `"nonlinear-cg"` or `"gradient-descent"` (optimistix
      minimisers stepped through `init`/`step`).
    - `rho`, `u`: density and convex function of the energy when it is given by name.
    - `domain`: the `Polygon`; the mesh's boundary must lie on it. Exception, **free
      sites**: for `"cvt"` in a convex domain, a mesh whose points are all inside the
      domain and whose boundary is not on it (`delaunay(points)` of a point set) is a
      set of sites that all move freely, with cells clipped to the domain: ghost
      vertices are added (`free_site_mesh`), and `Solution.mesh` keeps them after the
      sites (`strip_ghosts` drops them).
    - `chunk`: iterations per compiled call (progress granularity; default all).
    - `progress`: optional callback `progress(n_steps, energy)` after each chunk.
    - `stop`: optional callable asked before each chunk after the first; when it returns
      true the run ends there (the CLI's Ctrl-C), with the last valid mesh.
    - `reorder`: renumber the vertices along a Hilbert curve for the run
      (`spatial_order`; memory-local gathers and scatters, faster per iteration at large
      N) and number them back in the returned mesh. Default (`None`): on for energies
      whose values do not depend on the numbering (`energy.order_invariant`: ODT, CVT);
      off for others, which may hold per-vertex data.
    - `checkpoint_every`: write the whole loop state to `checkpoint_dir/checkpoint.npz`
      every this many iterations, and when `stop` ends the run (a temporary file
      renamed into place, never half-written). Chunks end at its multiples: `chunk`
      defaults to it, and a `chunk` that does not divide it is refused.
    - `checkpoint_dir`: the folder of the checkpoint (made if missing; with `resume` a
      path and `checkpoint_every`, it defaults to the resumed checkpoint's folder).
    - `resume`: `True` (`checkpoint_dir/checkpoint.npz`) or the path of a checkpoint
      (or of its folder): go on from it, to the same mesh, history and result as a run
      never interrupted (the times add up). It must be this run's (same mesh, energy,
      method and options; `ValueError` naming what differs). A warm start belongs to
      the checkpoint: it is not run again, its mesh and record come from the file.
    - `options` (a `SolverOptions`), or its fields as keywords: `max_steps`, `flip`,
      `flip_every`, `boundary`, `fix_boundary`, `memory`, `safety`, `rtol`, `gtol`,
      `xtol`, `quad_degree`, `max_degree`, `capacity`, `fast`, `warm_start`,
      `warm_start_method`, `robust`, `improve_angles`, `angle_target` (see
      `SolverOptions`). The defaults are the robust ones: safeguarded solver methods, the
      boundary trace, for isotropic ODT a CVT warm start (host Lloyd below 5000
      vertices), and `improve_angles` after the method where the flips are Delaunay
      (each recorded in `Solution.stages` when it ran).

    **Returns:** a `Solution`.
    """
    if options is None:
        options = SolverOptions.from_kwargs(**kwargs)
        kwargs = {}
    resumed = checkpoints(checkpoint_every, checkpoint_dir, resume, chunk).resume
    mesh = _free_site_start(mesh, energy, domain)
    origin, stages = mesh, None
    if isinstance(options, SolverOptions):
        mesh, options, stages = warm_start(
            mesh, energy, rho, u, domain, options, reorder, resume=resumed
        )
    opt = make_optimizer(
        mesh, energy, method, rho=rho, u=u, domain=domain, options=options, **kwargs
    )
    sol = drive(
        opt,
        mesh,
        reorder=reorder,
        chunk=chunk,
        stop=stop,
        on_chunk=None if progress is None else lambda c: progress(int(c.k), float(c.energy)),
        checkpoint_every=checkpoint_every,
        checkpoint_dir=checkpoint_dir,
        resume=resume,
        origin=origin,
        stages=stages,
    )[0]
    return with_improved_angles(with_stages(sol, stages, opt.method_name), opt, options, domain)


IMPROVE_ANGLES_SWEEPS = 20
"""`SolverOptions.improve_angles`'s default where it applies. At N = 1e4 and 1e5 one or
two sweeps met the target after the warm-started ODT methods; a poorly converged
mesh (2,000 vertices, no warm start) took 13."""


def _delaunay_energy(energy, u=None) -> bool:
    """Whether the energy's flips are Delaunay: CVT, or ODT with $u = \\|x\\|^2$ (by
    name, `u` its convex function)."""
    if isinstance(energy, str):
        return energy == "cvt" or (energy == "odt" and (u is None or isinstance(u, SquaredNorm)))
    return isinstance(energy, CVTEnergy) or (
        isinstance(energy, ODTEnergy) and isinstance(energy.u, SquaredNorm)
    )


def _host_mesh_unfit(domain, mesh: Mesh) -> str | None:
    """Why a host stage that re-triangulates with Triangle (`improve_angles`,
    `rebalance_boundary`, the `"host-lloyd"` warm start) cannot take this mesh and
    domain, or `None`: it needs the `domain` and an unsharded, unpadded mesh without
    free sites."""
    if not isinstance(domain, Polygon):
        return "it needs the `domain` (a Polygon) to re-triangulate"
    tri = getattr(mesh.triangles, "is_fully_addressable", True) and np.asarray(mesh.triangles)
    if tri is False or sharded_devices(mesh) is not None or is_padding(tri).any():
        return "it needs an unsharded mesh without padding"
    if (np.asarray(mesh.vertex_kind) == VertexKind.GHOST).any():
        return "it does not serve free sites (ghost vertices)"
    return None


def _checked_against(domain: Polygon, mesh: Mesh) -> None:
    """The checks `make_optimizer` makes of the mesh against the domain, run by a host
    stage before any work (re-tagging raises when the mesh does not match it)."""
    Mesh.from_arrays(np.asarray(mesh.points), np.asarray(mesh.triangles), domain=domain)


def _rho_of(energy, rho):
    """The density of the run: the energy's own when it is an energy object."""
    return rho if isinstance(energy, str) else getattr(energy, "rho", rho)


def _retriangulation_unfit(delaunay: bool, options: SolverOptions, domain, mesh) -> str | None:
    """Why the host stages that re-triangulate to constrained Delaunay (`improve_angles`,
    `rebalance_boundary`) cannot serve this run, or `None` when they can."""
    if not (delaunay and options.flip != "never"):
        return "it re-triangulates to Delaunay: the CVT energy or ODT with u = |x|^2, with flips"
    why = _host_mesh_unfit(domain, mesh)
    if why is not None:
        return why
    if int(np.asarray(mesh.constrained).sum()) != int((np.asarray(mesh.neighbors) < 0).sum()):
        return "it keeps only the boundary segments, and this mesh has constrained interior edges"
    return None


def _improve_angles_sweeps(opt: Optimizer, options: SolverOptions, domain, mesh: Mesh) -> int:
    """`options.improve_angles` resolved: the sweeps to run after the method (0: none).
    `OptionError` naming `improve_angles` when sweeps are asked for a case it does not
    serve."""
    why = _retriangulation_unfit(_delaunay_energy(opt.energy), options, domain, mesh)
    if options.improve_angles is None:
        return 0 if why else IMPROVE_ANGLES_SWEEPS
    if options.improve_angles and why:
        raise OptionError("improve_angles", f"`improve_angles` does not apply here: {why}.")
    return options.improve_angles


def _rebalanced(mesh: Mesh, energy, rho, u, domain, options: SolverOptions):
    """`options.rebalance_boundary` applied before the warm start: `(mesh, stage record
    or None)`; `OptionError` naming `rebalance_boundary` when it is asked for where it
    does not apply."""
    if options.rebalance_boundary is False:
        return mesh, None
    why = _retriangulation_unfit(_delaunay_energy(energy, u), options, domain, mesh)
    if why is None and options.boundary_rule == "fixed":
        why = "the boundary is fixed (`boundary='fixed'`)"
    if why is not None:
        if options.rebalance_boundary:
            raise OptionError(
                "rebalance_boundary", f"`rebalance_boundary` does not apply here: {why}."
            )
        return mesh, None
    _checked_against(domain, mesh)
    t = time.perf_counter()
    out, record = rebalance_boundary(mesh, domain, vertex_weight(_rho_of(energy, rho)))
    if out is mesh:
        return mesh, None
    record = dict(
        stage="rebalance_boundary",
        n_steps=0,
        result="successful",
        **record,
        wall_time_s=time.perf_counter() - t,
        compile_time_s=0.0,
    )
    return out, record


def _host_energy(opt: Optimizer, mesh: Mesh) -> float | None:
    """The energy of `mesh` computed on the host where that needs no compilation (ODT
    with $u = \\|x\\|^2$ and uniform $\\rho$: `odt_energy_closed_form`'s sum; the CVT
    cases of `_host_evaluation`), else `None`."""
    energy = opt.energy
    if isinstance(energy, ODTEnergy):
        if not (isinstance(energy.u, SquaredNorm) and isinstance(energy.rho, Uniform)):
            return None
        p = host_array(mesh.points).astype(np.float64)[host_array(mesh.triangles)]
        e = np.roll(p, -1, axis=1) - p
        area = 0.5 * (e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0])
        value = float(np.asarray(energy.rho.value))
        return value * float(np.sum(area * np.sum(e * e, axis=(1, 2)))) / 12.0
    raw = _host_evaluation(opt, mesh)
    return None if raw is None else float(raw[0])


def _energy_of(opt: Optimizer, mesh: Mesh) -> float:
    """The energy of `mesh`: on the host where that compiles nothing (`_host_energy`),
    else by the energy's compiled value."""
    e = _host_energy(opt, mesh)
    return float(opt.energy.value(mesh)) if e is None else e


def with_improved_angles(sol: Solution, opt: Optimizer, options, domain) -> Solution:
    """`sol` after `improve_angles` (`SolverOptions.improve_angles` sweeps, towards
    `angle_target`) with its record last in `Solution.stages`; `sol` itself when no
    sweep runs (none is asked, or no triangle is below the target). The history stays
    the method's; the record holds the energy before and after."""
    if not isinstance(options, SolverOptions):
        return sol
    sweeps = _improve_angles_sweeps(opt, options, domain, sol.mesh)
    if sweeps == 0:
        return sol
    t = time.perf_counter()
    # only `boundary="slide"` lets the energy place the boundary vertices; "trace" holds
    # them at the trace targets (which `optimized_points(boundary="trace")` relies on)
    held = options.boundary_rule != "slide"
    mesh, record = improve_angles(
        sol.mesh, domain, target=options.angle_target, sweeps=sweeps, hold_sliding=held
    )
    dt = time.perf_counter() - t
    if record["sweeps"] == 0:
        return sol  # no triangle below the target: nothing ran
    stages = sol.stages or (
        dict(
            stage=opt.method_name,
            n_steps=sol.n_steps,
            result=sol.result_name,
            wall_time_s=sol.wall_time_s,
        ),
    )
    before = float(np.asarray(sol.history["energy"])[int(sol.n_steps)])
    record = dict(
        stage="improve_angles",
        **record,
        energy_before=before,
        energy_after=_energy_of(opt, mesh),
        wall_time_s=dt,
    )
    return dataclasses.replace(
        sol,
        mesh=mesh,
        wall_time_s=None if sol.wall_time_s is None else sol.wall_time_s + dt,
        stages=stages + (record,),
    )


def with_stages(sol: Solution, stages, method_name: str) -> Solution:
    """`sol` with the records of the stages before the method in front
    (`Solution.stages`: `rebalance_boundary`, the warm start) and their times added;
    `sol` itself when there were none."""
    if stages is None:
        return sol
    main = dict(stage=method_name, n_steps=sol.n_steps, result=sol.result_name)
    return Solution(
        mesh=sol.mesh,
        result=sol.result,
        n_steps=sol.n_steps,
        history=sol.history,
        wall_time_s=sol.wall_time_s + sum(s["wall_time_s"] for s in stages),
        compile_time_s=sol.compile_time_s + sum(s["compile_time_s"] for s in stages),
        stages=stages + (dict(main, wall_time_s=sol.wall_time_s),),
    )


def warm_start(mesh, energy, rho, u, domain, options: SolverOptions, reorder=None, resume=None):
    """Run the stages before the method that `options` asks for
    (`SolverOptions.rebalance_boundary`, then `SolverOptions.warm_start`): `(mesh after
    them, options for the method with warm_start resolved, stage records or None)`.
    With `resume` (a checkpoint file) the warm start is not run again: its mesh and
    record are the checkpoint's (`ValueError` naming `resume` when the checkpoint's run
    started from another mesh or had another warm start); `rebalance_boundary`, which
    is cheap and deterministic, is."""
    origin = mesh
    mesh, balance = _rebalanced(mesh, energy, rho, u, domain, options)
    before = () if balance is None else (balance,)
    options = _resolve_warm_start(
        options, energy, u, mesh.n_points, host=_host_lloyd_unfit(mesh, energy, rho, domain) is None
    )
    if options.warm_start == 0:
        return mesh, options, before or None
    mesh, record = _lloyd_warm_start(
        mesh, energy, rho, domain, options, reorder, resume, origin=origin
    )
    return mesh, options, before + (record,)


WARM_START_MIN_POINTS = 5000
"""The automatic ODT warm start compiles a CVT loop from this many vertices on (10-17 s
of compilation on the 2-core machine, more than a whole ODT run of a few thousand
vertices takes); below, it is the host Lloyd (`"host-lloyd"`, nothing compiled) where
that applies. The poor ODT minima it escapes were measured at N = 1e4 and 1e5, and at
2000 (the CLI's default job)."""


def _host_lloyd_unfit(mesh: Mesh, energy, rho, domain) -> str | None:
    """Why the `"host-lloyd"` warm start cannot serve this run, or `None` when it can:
    it needs a uniform density, the `domain`, and an unsharded, unpadded mesh without
    free sites."""
    rho = _rho_of(energy, rho)
    if not (rho is None or isinstance(rho, Uniform)):
        return "it has no density (uniform rho only)"
    return _host_mesh_unfit(domain, mesh)


def _resolve_warm_start(
    options: SolverOptions, energy, u, n_points: int, host: bool = False
) -> SolverOptions:
    """`options` with `warm_start` an integer: `None` is `min(100, max_steps // 2)` for
    the isotropic ODT energy (before the method's `max_steps`), by `warm_start_method`
    on meshes of at least `WARM_START_MIN_POINTS` vertices and by `"host-lloyd"` on
    smaller ones when `host` (it applies), else 0."""
    if options.warm_start is not None:
        return options
    if isinstance(energy, str):
        isotropic = energy == "odt" and (u is None or isinstance(u, SquaredNorm))
    else:
        isotropic = isinstance(energy, ODTEnergy) and isinstance(energy.u, SquaredNorm)
    # flip="never" keeps the ODT mesh's connectivity; CVT needs the Delaunay one
    auto = isotropic and options.flip != "never"
    warm = min(100, options.max_steps // 2) if auto else 0
    if n_points >= WARM_START_MIN_POINTS:
        return dataclasses.replace(options, warm_start=warm)
    if host and warm:
        return dataclasses.replace(options, warm_start=warm, warm_start_method="host-lloyd")
    return dataclasses.replace(options, warm_start=0)


def _lloyd_warm_start(mesh, energy, rho, domain, options, reorder, resume=None, origin=None):
    """`options.warm_start` Lloyd iterations for an ODT run, with its density and
    boundary rule (`"host-lloyd"`: boundary held): `(mesh, stage record)`; read from
    the checkpoint `resume` when given (`origin`, default `mesh`: the run's mesh before
    any host stage, which the checkpoint names)."""
    own = _own_fixed_point(energy)
    if own != "odt-fixed-point":
        raise OptionError("warm_start", "`warm_start` applies to the ODT energy only.")
    how = options.warm_start_method
    if resume is not None:
        start = mesh if origin is None else origin
        return _resumed_warm_start(resume, start, options, f"{how} (cvt) warm start")
    if how == "host-lloyd":
        return _host_lloyd_warm_start(mesh, energy, rho, domain, options.warm_start)
    rho = _rho_of(energy, rho)
    # the warm start's mesh goes on to the method: no angle step in between, and no
    # second rebalance (`warm_start` ran it on this mesh, with the same options)
    lloyd = dataclasses.replace(
        options,
        max_steps=options.warm_start,
        warm_start=0,
        improve_angles=0,
        rebalance_boundary=False,
    )
    cvt = _energy_by_name("cvt", rho, None, domain, lloyd)
    sol = optimize(mesh, cvt, how, domain=domain, reorder=reorder, options=lloyd)
    record = dict(
        stage=f"{how} (cvt) warm start",
        n_steps=sol.n_steps,
        result=sol.result_name,
        wall_time_s=sol.wall_time_s,
        compile_time_s=sol.compile_time_s,
    )
    return sol.mesh, record


def _host_lloyd_warm_start(mesh: Mesh, energy, rho, domain, steps: int):
    """`steps` iterations of `host_lloyd` (boundary held), as `_lloyd_warm_start`'s
    `(mesh, stage record)`; `OptionError` naming `warm_start_method` where it does not
    apply (`_host_lloyd_unfit`)."""
    why = _host_lloyd_unfit(mesh, energy, rho, domain)
    if why is not None:
        raise OptionError(
            "warm_start_method", f"`warm_start_method='host-lloyd'` does not apply here: {why}."
        )
    _checked_against(domain, mesh)
    t = time.perf_counter()
    held = np.asarray(mesh.vertex_kind) != VertexKind.INTERIOR
    p, tri, nbr, converged, history = host_lloyd(
        domain, np.asarray(mesh.points), held, mesh.boundary_edges(), steps=steps
    )
    out = retriangulated(mesh, p.astype(np.asarray(mesh.points).dtype), tri, nbr)
    result = Result.SUCCESSFUL if converged else Result.MAX_STEPS_REACHED
    record = dict(
        stage="host-lloyd (cvt) warm start",
        n_steps=len(history["energy"]) - 1,
        result=result.name.lower(),
        wall_time_s=time.perf_counter() - t,
        compile_time_s=0.0,
    )
    return out, record


def _resumed_warm_start(path, mesh, options, stage: str):
    """The warm start that the checkpoint at `path` recorded, in place of running it
    again: `(mesh after it, stage record)`. It must be this run's: from the same `mesh`,
    with the same method (`stage`), and `options.warm_start` steps or fewer that met a
    tolerance."""
    saved = _checkpoint.load(path)
    if saved.fingerprint.get("mesh") != _checkpoint.mesh_digest(mesh):
        raise ValueError(
            f"`resume`: the checkpoint {str(path)!r} belongs to a different run; what "
            "differs: the starting mesh."
        )
    record = saved.stages[-1] if saved.stages else None
    w = options.warm_start
    same = record is not None and record["stage"] == stage
    if same:
        n, early = record["n_steps"], record["result"] != Result.MAX_STEPS_REACHED.name.lower()
        same = n == w or (n < w and early)
    if not same:
        had = "none" if record is None else "{stage!r}: {n_steps} steps, {result}".format(**record)
        raise ValueError(
            f"`resume`: the checkpoint {str(path)!r} belongs to a different run; what "
            f"differs: the warm start ({had} in the checkpoint, {w} steps of {stage!r} here)."
        )
    return _checkpoint.start_mesh(saved, mesh), record


def drive(
    opt: Optimizer,
    mesh: Mesh,
    *,
    reorder: bool | None = None,
    chunk: int | None = None,
    stop: Callable[[], bool] | None = None,
    on_compile: Callable[[], None] | None = None,
    on_chunk: Callable[[LoopState], None] | None = None,
    checkpoint_every: int | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    resume: bool | str | os.PathLike = False,
    origin: Mesh | None = None,
    stages: tuple | None = None,
) -> tuple[Solution, bool]:
    """Run an `Optimizer` on the host chunk by chunk (the loop of `optimize`).

    `on_compile()` is called before the first compiled call, `on_chunk(carry)` after
    every chunk, and `stop()` before every chunk but the first: when it returns true the
    run ends there with the last valid mesh and the history so far.

    `checkpoint_every`, `checkpoint_dir` and `resume` are `optimize`'s (`_checkpoint.py`:
    chunks end at multiples of `chunk`, which defaults to `checkpoint_every`). `origin`
    (default `mesh`) is the mesh the run started from before a warm start, and `stages`
    the warm start's records: both go into the checkpoint's fingerprint, and `stages`
    into the file, for `warm_start(..., resume=...)` to hand back.

    **Returns:** `(solution, stopped)`; a stopped solution's `result` is the loop's
    provisional code (`MAX_STEPS_REACHED`). A resumed solution's times include the
    checkpointed run's.
    """
    ck = checkpoints(checkpoint_every, checkpoint_dir, resume, chunk)
    local = getattr(mesh.triangles, "is_fully_addressable", True)
    if (ck.path is not None or ck.resume is not None) and not local:
        raise ValueError(
            "checkpoints (`checkpoint_every`, `resume`) are not supported for a mesh sharded "
            "across processes: every process would write the same file."
        )
    if chunk is None and ck.every is not None:
        chunk = ck.every
    if reorder is None:
        reorder = opt.energy.order_invariant
    max_steps = int(opt.max_steps)
    # without a chunk the first call is one iteration, so that `compile_time_s` is the
    # compilation plus one iteration rather than the whole run
    first = 1
    if chunk is None:
        chunk = max_steps
    elif isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"`chunk` must be a positive integer, got {chunk!r}.")
    else:
        first = min(chunk, max_steps)
    start, order, carry, fp = mesh, None, None, None
    past_wall = past_compile = 0.0
    if ck.path is not None or ck.resume is not None:
        fp = _checkpoint.fingerprint(
            opt, mesh if origin is None else origin, reorder=reorder, stages=stages
        )
    if ck.resume is not None:
        saved = _checkpoint.load(ck.resume)
        template = eqx.filter_eval_shape(opt.init, mesh)
        fp = dict(fp, state=_checkpoint.state_digest(template))
        _checkpoint.check_fingerprint(ck.resume, saved.fingerprint, fp)
        carry, order = _checkpoint.restore(saved, template), saved.order
        past_wall, past_compile = saved.wall_time_s, saved.compile_time_s
    elif reorder:
        # on the host, then placed again on the devices the mesh was sharded across
        devices = sharded_devices(mesh)
        mesh, order = spatial_order(mesh)
        mesh = _placed_like(mesh, devices)
    if on_compile is not None:
        on_compile()
    t0 = time.perf_counter()
    if carry is None:
        computed = _host_evaluation(opt, mesh), _host_targets(opt, mesh)
        carry = jax.block_until_ready(_jit_init(opt, mesh, *computed))
    else:
        # a resumed carry: chunks end at multiples of `chunk` again
        first = min((int(carry.k) // chunk + 1) * chunk, max_steps)
    carry = jax.block_until_ready(_jit_run(opt, carry, np.int32(first)))
    compile_and_first = time.perf_counter() - t0
    t1 = time.perf_counter()
    saved_at = None

    def checkpoint(carry, now=False):
        # at multiples of `checkpoint_every` (or `now`, when stopped), never when done
        nonlocal fp, saved_at
        k = int(carry.k)
        if ck.path is None or bool(carry.done) or k == saved_at or (k % ck.every and not now):
            return
        if "state" not in fp:
            fp = dict(fp, state=_checkpoint.state_digest(carry))
        _checkpoint.save(
            ck.path,
            carry,
            start=start,
            order=order,
            fingerprint=fp,
            wall_time_s=past_wall + compile_and_first + (time.perf_counter() - t1),
            compile_time_s=past_compile + compile_and_first,
            stages=stages,
        )
        saved_at = k

    stopped = False
    checkpoint(carry)
    if on_chunk is not None:
        on_chunk(carry)
    while not bool(carry.done):
        if stop is not None and stop():
            stopped = True
            checkpoint(carry, now=True)
            break
        target = (int(carry.k) // chunk + 1) * chunk
        carry = jax.block_until_ready(_jit_run(opt, carry, np.int32(target)))
        checkpoint(carry)
        if on_chunk is not None:
            on_chunk(carry)
    wall = past_wall + compile_and_first + (time.perf_counter() - t1)
    n = int(carry.k)
    hist = {k: host_array(v)[: n + 1] for k, v in carry.history.items()}
    final = carry.mesh
    if order is not None:
        final = _placed_like(restore_order(final, order), sharded_devices(final))
    sol = Solution(
        mesh=final,
        result=int(carry.result),
        n_steps=n,
        history=hist,
        wall_time_s=wall,
        compile_time_s=past_compile + compile_and_first,
    )
    return sol, stopped
