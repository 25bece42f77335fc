"""`SolverOptions`: the options of the optimisation loop, validated once, in one place.

The same object serves `make_optimizer` / `optimize` (keyword arguments) and the config
schema (`diffmesh run`'s `solver.*` keys are its fields), so a default or a check exists
exactly once.
"""

from __future__ import annotations

import dataclasses
import math


FIXED_POINT_METHODS = ("odt-fixed-point", "cvt-lloyd", "fixed-point")
SOLVER_METHODS = ("lbfgs", "bfgs", "nonlinear-cg", "gradient-descent")
METHODS = FIXED_POINT_METHODS + SOLVER_METHODS
FLIP_SCHEDULES = ("every", "interval", "violation", "never")
MEMORY = ("keep", "reset")
WARM_START_METHODS = ("cvt-lloyd", "lbfgs", "host-lloyd")
BOUNDARY_RULES = ("trace", "slide", "fixed")


class OptionError(ValueError):
    """A bad solver option; `name` is the option (the field of `SolverOptions`)."""

    def __init__(self, name: str, message: str):
        super().__init__(message)
        self.name = name


def _positive_int(name, value, minimum=1):
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        word = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise OptionError(name, f"`{name}` must be {word}, got {value!r}.")


def _choice(name, value, allowed):
    if value not in allowed:
        raise OptionError(name, f"`{name}` must be one of {allowed}, got {value!r}.")


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """How the loop runs; every field is checked when the object is made.

    **Fields:**

    - `max_steps`: iteration cap.
    - `flip`: when to flip to the Delaunay ($DT_u$) connectivity: `"every"` iteration,
      every `flip_every`-th (`"interval"`), when an edge is illegal (`"violation"`), or
      `"never"` (not for CVT, whose cells are the Delaunay dual).
    - `flip_every`: the interval of `flip="interval"`.
    - `boundary`: how boundary vertices move (corners never do):
      `"trace"` (the default): along their segments to where the 1-D model of the
      boundary trace puts them (`trace_targets`: spacing $\\propto \\rho^{-1/4}$, like
      the interior's), then held there while the energy is minimised; `"slide"`: along
      their segments by the energy's own (tangential) gradient; `"fixed"`: not at all.
      Measured at N = 1e4 (benchmarks/README.md): with `"slide"` CVT's boundary triangles
      end at 14-15 degrees, in gaps that an interior vertex opens next to the boundary,
      with no gain in energy over holding them; ODT's energy with sliding vertices is
      lowered by flattening boundary triangles.
    - `fix_boundary`: the former switch, still accepted: `True` is `boundary="fixed"`,
      `False` is `"slide"` (`None`: not given). Giving both with different meanings
      is an error.
    - `memory`: quasi-Newton curvature pairs after a flip: `"keep"` (valid, the objective
      is continuous across flips) or `"reset"` (re-initialise after every flipping pass).
    - `safety`: the fraction of the largest non-inverting step a fixed-point step takes.
    - `rtol`, `gtol`, `xtol`: stop when the relative energy change, the max-norm of the
      projected gradient, or the largest displacement relative to the local edge length
      is at most this (0 disables; at least one must be > 0).
    - `quad_degree`: quadrature degree of an energy given by name (CVT with uniform
      $\\rho$ uses `min(quad_degree, 4)`; its fan is closed form there).
    - `max_degree`: vertex-degree bound of the CVT polygon algorithm.
    - `capacity`: static candidate-buffer size of the flip loop (`None`: by the mesh size).
    - `fast`: use the energy's `value_grad_update` (fused kernels where it has them);
      `False` uses autodiff and `update` everywhere (the reference they are tested
      against).
    - `warm_start`: for the ODT energy, this many CVT iterations first (by
      `warm_start_method`), with the same density and boundary rule, then the method for
      `max_steps` (0: none). `None` (the default): for the isotropic ODT energy
      ($u = \\|x\\|^2$), `min(100, max_steps // 2)` iterations (so the default 200
      steps run 300 in all): by `warm_start_method` on meshes of at least 5000 vertices;
      below, where a compiled CVT loop (10-17 s of compilation) would outweigh a small
      ODT run, by `"host-lloyd"` when it applies (uniform $\\rho$, a `domain`), else
      none. From random starts the ODT fixed point stalls in poor local minima: N_T Q
      0.620-0.622 after 300 iterations at N = 1e4 and 1e5 (two seeds each); after 100
      iterations of CVT L-BFGS it reaches 0.586 in 50 more
      (benchmarks/results/quality.json); at N = 2000 (seeds 0-3), 100 host Lloyd
      iterations (0.5-1 s) before the 200 of the fixed point give 0.591-0.593 against
      0.621-0.625. CVT and isotropic ODT share the optimal (equilateral) structure; an
      anisotropic $u$ does not, so it gets no warm start by default.
    - `warm_start_method`: `"lbfgs"` (robust CVT L-BFGS, the default), `"cvt-lloyd"`,
      or `"host-lloyd"`: Lloyd's iteration in NumPy with Triangle's re-triangulation
      (`host_lloyd`; nothing compiled; the boundary held whatever `boundary` says;
      uniform $\\rho$ and a `domain` only; a few milliseconds an iteration at 2,000
      vertices, slower than the compiled loop from about 1e4).
    - `robust`: `"lbfgs"`, `"nonlinear-cg"` and `"gradient-descent"` run as
      `Safeguarded` methods (`_safeguarded.py`): preconditioned by the energy's diagonal
      (the first step is the fixed point's), with the fixed points' validity-keeping
      local line search. `False`: optimistix's minimisers as they are (global Armijo or
      Wolfe search, $H_0 = \\gamma I$), which from random starts leave 0-degree
      triangles. `"bfgs"` is always optimistix's (dense, for small meshes).
    - `improve_angles`: sweeps of `improve_angles` after the method: the vertices of the
      triangles with an angle below `angle_target` move to where the smallest angle of
      their patch is largest, then the mesh is re-triangulated to Delaunay (host NumPy
      and Triangle, nothing compiled; recorded in `Solution.stages`). `None` (the
      default): 20 where it applies (the CVT energy, or ODT with $u = \\|x\\|^2$,
      whose flips are Delaunay; a mesh with a `domain`, no free sites, no constrained
      interior edges, unsharded, unpadded), 0 otherwise; 0: off, the mesh is the
      method's (an energy minimiser to the tolerances). Why: ODT's minima put a
      31-34 degree triangle at a domain corner on some starts (N = 1e4 and 1e5); moving
      one vertex lifts it above 35 degrees for a change of N_T Q of about 5e-6
      (benchmarks/README.md).
    - `angle_target`: the angle (degrees) below which `improve_angles` moves a
      triangle's vertices.
    - `relaxation`: the first trial length $\\omega \\in [1, 2)$ of the searches of the
      fixed-point and robust methods: $p + \\omega (T(p) - p)$ for a fixed-point map
      $T$, $p + \\omega d$ for a direction; a trial that raises the energy falls back to
      the plain step and then halves (`FeasibleBacktracking`). `None` (the default): 1.8
      for Lloyd and CVT `nonlinear-cg`, whose steps are Lloyd's (`LLOYD_RELAXATION`: at
      N = 1e4 300 steps reach the energy that the plain map reaches in about 600), 1
      for the rest (measured: no gain for the ODT fixed point, whose relaxed steps were
      rejected, nor for L-BFGS). `relaxation=1` is the unrelaxed Lloyd of earlier
      releases; `optimistix`'s own minimisers (`robust=False`, `bfgs`) ignore it.
    - `rebalance_boundary`: before the warm start and the method, give each boundary
      segment the number of vertices the hexagonal spacing of the mesh's vertex count
      puts there (vertex density $\\propto \\rho^{1/2}$), moving surplus boundary
      vertices into the interior and the nearest interior vertices onto a segment short
      of them, then re-triangulating (`rebalance_boundary`; host NumPy and Triangle; the
      vertex count is kept, the triangle count follows the boundary's; recorded in
      `Solution.stages` when a segment changed). `None` (the default): where it applies
      (as `improve_angles`, and a boundary that moves: `"trace"` or `"slide"`), for a
      segment off its count by more than 2 % and more than one vertex; `False`: off;
      `True`: asked for (an error where it does not apply). Why: no method moves a
      vertex between the boundary and the interior, and a start with 7 % too many on each
      side (issue 12's benchmark start at N = 1e4) held CVT L-BFGS at N E 0.1650-0.1651
      against 0.1646-0.1647 with the hexagonal count (experiments/boundary_count.py).
    """

    max_steps: int = 200
    flip: str = "every"
    flip_every: int = 1
    fix_boundary: bool | None = None
    boundary: str | None = None
    memory: str = "keep"
    safety: float = 0.9
    rtol: float = 1e-10
    gtol: float = 0.0
    xtol: float = 0.0
    quad_degree: int = 6
    max_degree: int = 16
    capacity: int | None = None
    fast: bool = True
    warm_start: int | None = None
    warm_start_method: str = "lbfgs"
    robust: bool = True
    improve_angles: int | None = None
    angle_target: float = 35.0
    rebalance_boundary: bool | None = None
    relaxation: float | None = None

    def __post_init__(self):
        _positive_int("max_steps", self.max_steps)
        _choice("flip", self.flip, FLIP_SCHEDULES)
        _positive_int("flip_every", self.flip_every)
        if self.fix_boundary is not None and not isinstance(self.fix_boundary, bool):
            raise OptionError(
                "fix_boundary",
                f"`fix_boundary` must be True, False or None, got {self.fix_boundary!r}.",
            )
        if self.boundary is not None:
            _choice("boundary", self.boundary, BOUNDARY_RULES)
        if (
            self.boundary is not None
            and self.fix_boundary is not None
            and self.boundary != ("fixed" if self.fix_boundary else "slide")
        ):
            raise OptionError(
                "boundary",
                f"`boundary={self.boundary!r}` contradicts `fix_boundary={self.fix_boundary}`; "
                "give one of them.",
            )
        _choice("memory", self.memory, MEMORY)
        if not isinstance(self.safety, int | float) or not 0 < self.safety < 1:
            raise OptionError("safety", f"`safety` must be in (0, 1), got {self.safety!r}.")
        for name in ("rtol", "gtol", "xtol"):
            val = getattr(self, name)
            if (
                not isinstance(val, int | float)
                or isinstance(val, bool)
                or not math.isfinite(val)
                or val < 0
            ):
                raise OptionError(name, f"`{name}` must be a finite number >= 0, got {val!r}.")
        if self.rtol <= 0 and self.gtol <= 0 and self.xtol <= 0:
            raise OptionError("rtol", "at least one of `rtol`, `gtol`, `xtol` must be > 0.")
        _positive_int("quad_degree", self.quad_degree)
        _positive_int("max_degree", self.max_degree, 3)
        if self.capacity is not None:
            _positive_int("capacity", self.capacity)
        if not isinstance(self.fast, bool):
            raise OptionError("fast", f"`fast` must be True or False, got {self.fast!r}.")
        if self.warm_start is not None:
            _positive_int("warm_start", self.warm_start, 0)
        _choice("warm_start_method", self.warm_start_method, WARM_START_METHODS)
        if not isinstance(self.robust, bool):
            raise OptionError("robust", f"`robust` must be True or False, got {self.robust!r}.")
        if self.improve_angles is not None:
            _positive_int("improve_angles", self.improve_angles, 0)
        if self.relaxation is not None and (
            not isinstance(self.relaxation, int | float)
            or isinstance(self.relaxation, bool)
            or not 1 <= self.relaxation < 2
        ):
            raise OptionError(
                "relaxation", f"`relaxation` must be in [1, 2) or None, got {self.relaxation!r}."
            )
        if not (self.rebalance_boundary is None or isinstance(self.rebalance_boundary, bool)):
            raise OptionError(
                "rebalance_boundary",
                "`rebalance_boundary` must be True, False or None, got "
                f"{self.rebalance_boundary!r}.",
            )
        t = self.angle_target
        if isinstance(t, bool) or not isinstance(t, int | float) or not 0 < t < 60:
            raise OptionError(
                "angle_target",
                f"`angle_target` must be a number of degrees in (0, 60), got {t!r}.",
            )

    @property
    def boundary_rule(self) -> str:
        """The boundary rule in effect: `boundary`, else the one `fix_boundary` names,
        else `"trace"`."""
        if self.boundary is not None:
            return self.boundary
        if self.fix_boundary is not None:
            return "fixed" if self.fix_boundary else "slide"
        return "trace"

    @classmethod
    def from_kwargs(cls, **kwargs) -> SolverOptions:
        """`SolverOptions(**kwargs)`, with an unknown name reported as such (and the
        deprecated `degree` taken as `quad_degree`)."""
        if "degree" in kwargs:
            import warnings

            warnings.warn(
                "the `degree` option is deprecated; use `quad_degree`.",
                DeprecationWarning,
                stacklevel=3,
            )
            kwargs["quad_degree"] = kwargs.pop("degree")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(kwargs) - names)
        if unknown:
            raise TypeError(f"unknown option(s) {unknown}; the options are {sorted(names)}.")
        return cls(**kwargs)
