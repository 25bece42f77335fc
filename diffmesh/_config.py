"""Experiment configs: OmegaConf structured configs, validated before any work.

A run is described by one `RunConfig` with a group per concern (`domain`, `mesh`, `rho`,
`u`, `solver`, `output`). YAML files and `key=value` overrides are merged onto the
defaults; an unknown key, a wrong type or a value outside the allowed set raises
`ConfigError` naming the key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import os
import typing
from dataclasses import dataclass, field

import numpy as np
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from ._domain import Polygon, disk, l_shape, rectangle, square_with_hole, unit_square
from ._options import METHODS, OptionError, SolverOptions


class ConfigError(ValueError):
    """A bad experiment config: the message names the key and the allowed values."""


DOMAINS = ("unit_square", "rectangle", "disk", "l_shape", "square_with_hole")
MESH_KINDS = ("random", "jittered", "triangle")
DENSITIES = ("uniform", "gaussian_bumps", "tanh_front")
CONVEX = ("squared_norm", "quadratic_form", "exp_squared_norm")
ENERGIES = ("odt", "cvt")


@dataclass
class DomainConfig:
    """`name`: one of `DOMAINS`; `bounds` (x0, y0, x1, y1) for `rectangle`; `radius`,
    `n_sides` for `disk`; `hole` (side of the square hole) for `square_with_hole`."""

    name: str = "unit_square"
    bounds: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0, 1.0])
    radius: float = 1.0
    n_sides: int = 64
    hole: float = 0.5


@dataclass
class MeshConfig:
    """The initial mesh: about `n` vertices, generator `kind`, random `seed`."""

    n: int = 2000
    kind: str = "random"
    seed: int = 0


@dataclass
class DensityConfig:
    """$\\rho$: `uniform` (`value`), `gaussian_bumps` (`centers`, `widths`, `amplitudes`,
    `base`) or `tanh_front` (`normal`, `offset`, `width`, `low`, `high`)."""

    kind: str = "uniform"
    value: float = 1.0
    centers: list[list[float]] = field(default_factory=lambda: [[0.5, 0.5]])
    widths: list[float] = field(default_factory=lambda: [0.15])
    amplitudes: list[float] = field(default_factory=lambda: [8.0])
    base: float = 1.0
    normal: list[float] = field(default_factory=lambda: [1.0, 0.0])
    offset: float = 0.5
    width: float = 0.05
    low: float = 1.0
    high: float = 16.0


@dataclass
class ConvexConfig:
    """$u$: `squared_norm`, `quadratic_form` (`H`) or `exp_squared_norm` (`scale`)."""

    kind: str = "squared_norm"
    H: list[list[float]] = field(default_factory=lambda: [[1.0, 0.0], [0.0, 1.0]])
    scale: float = 10.0


def _solver_config():
    """`SolverConfig`: `energy`, `method`, `chunk`, then every field of `SolverOptions`
    with its default and type, so a config and a direct `optimize` call agree and the
    checks live in `SolverOptions` alone."""
    own = [
        ("energy", str, field(default="odt")),
        ("method", str | None, field(default=None)),
        ("chunk", int, field(default=25)),
    ]
    hints = typing.get_type_hints(SolverOptions)
    opts = [
        (f.name, hints[f.name], field(default=f.default)) for f in dataclasses.fields(SolverOptions)
    ]
    cls = dataclasses.make_dataclass("SolverConfig", own + opts)
    cls.__doc__ = (
        "Energy, method, iterations per compiled `chunk`, and the fields of "
        "`diffmesh.SolverOptions` (same names, defaults and checks)."
    )
    return cls


SolverConfig = _solver_config()
SOLVER_OPTION_KEYS = tuple(f.name for f in dataclasses.fields(SolverOptions))


def solver_options(cfg: DictConfig) -> SolverOptions:
    """The `SolverOptions` of a config (`ConfigError` naming the key when one is bad)."""
    try:
        return SolverOptions(**{k: cfg.solver[k] for k in SOLVER_OPTION_KEYS})
    except OptionError as e:
        raise ConfigError(f"config key 'solver.{e.name}': {e}") from None


@dataclass
class OutputConfig:
    """`figures`: write PNGs; `quiet`: print nothing but errors; `progress`: a bar;
    `overwrite`: write into an `output_dir` that already holds files (else refused);
    `checkpoint_every`: write `checkpoint.npz` into the output folder every this many
    iterations (a multiple of `solver.chunk`) and on an interrupt; `resume`: continue the
    run in `output_dir` from its `checkpoint.npz` (the same config otherwise)."""

    figures: bool = True
    quiet: bool = False
    progress: bool = True
    overwrite: bool = False
    checkpoint_every: int | None = None
    resume: bool = False


@dataclass
class RunConfig:
    """One experiment run. `output_dir`: where results go (default: a timestamped folder
    under `outputs/`)."""

    name: str = "run"
    output_dir: str | None = None
    domain: DomainConfig = field(default_factory=DomainConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    rho: DensityConfig = field(default_factory=DensityConfig)
    u: ConvexConfig = field(default_factory=ConvexConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    output: OutputConfig = field(default_factory=OutputConfig)


_CHOICES = {
    "domain.name": DOMAINS,
    "mesh.kind": MESH_KINDS,
    "rho.kind": DENSITIES,
    "u.kind": CONVEX,
    "solver.energy": ENERGIES,
    "solver.method": (None,) + METHODS,
}


def _allowed_keys(node_cls, prefix: str) -> list[str]:
    out = []
    for f in dataclasses.fields(node_cls):
        key = f"{prefix}{f.name}"
        out.append(key)
        fac = f.default_factory
        if isinstance(fac, type) and dataclasses.is_dataclass(fac):
            out.extend(_allowed_keys(fac, key + "."))
    return out


ALLOWED_KEYS = tuple(_allowed_keys(RunConfig, ""))


def _explain(e: OmegaConfBaseException) -> str:
    key = getattr(e, "full_key", None) or ""
    msg = str(e).splitlines()[0]
    if "Key" in type(e).__name__ or "not in struct" in msg:
        close = difflib.get_close_matches(key, ALLOWED_KEYS, n=3)
        section = key.rsplit(".", 1)[0] + "." if "." in key else ""
        siblings = [
            k for k in ALLOWED_KEYS if k.startswith(section) and k.count(".") == section.count(".")
        ]
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        return f"unknown config key {key!r}.{hint} Allowed here: {', '.join(siblings)}."
    return f"bad value for config key {key!r}: {msg}"


def _split_override(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise ConfigError(f"override {item!r} is not of the form key=value.")
    key, value = item.split("=", 1)
    key = key.strip().lstrip("+")
    if not key:
        raise ConfigError(f"override {item!r} has an empty key.")
    return key, value


def load_config(path: str | os.PathLike | None = None, overrides=()) -> DictConfig:
    """The validated config: defaults, then the YAML file at `path`, then `key=value`
    overrides.

    **Raises:** `ConfigError` for a missing or unreadable file, an unknown key, a value
    of the wrong type or outside the allowed set.
    """
    cfg = OmegaConf.structured(RunConfig)
    OmegaConf.set_struct(cfg, True)
    try:
        if path is not None:
            if not os.path.isfile(path):
                raise ConfigError(
                    f"config file {str(path)!r} does not exist (the optional first argument "
                    "is a YAML file; the others are key=value overrides)."
                )
            try:
                loaded = OmegaConf.load(path)
            except Exception as e:  # yaml errors
                raise ConfigError(f"config file {str(path)!r} is not valid YAML: {e}") from e
            if not isinstance(loaded, DictConfig):
                raise ConfigError(f"config file {str(path)!r} must hold a mapping of keys.")
            cfg = OmegaConf.merge(cfg, loaded)
        dotlist = []
        for item in overrides:
            key, value = _split_override(item)
            dotlist.append(f"{key}={value}")
        if dotlist:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(dotlist))
    except OmegaConfBaseException as e:
        raise ConfigError(_explain(e)) from None
    validate_config(cfg)
    return cfg


def validate_config(cfg: DictConfig) -> None:
    """Check choices and ranges that types alone do not express."""
    for key, allowed in _CHOICES.items():
        value = OmegaConf.select(cfg, key)
        if value not in allowed:
            shown = [a for a in allowed if a is not None]
            extra = " (or null)" if None in allowed else ""
            raise ConfigError(f"config key {key!r}: {value!r} is not one of {shown}{extra}.")

    def positive(key, minimum=1):
        value = OmegaConf.select(cfg, key)
        if value < minimum:
            raise ConfigError(f"config key {key!r} must be >= {minimum}, got {value!r}.")

    positive("mesh.n", 3)  # as initial_mesh
    positive("mesh.seed", 0)
    positive("solver.chunk")
    positive("domain.n_sides", 3)
    s = cfg.solver
    every = cfg.output.checkpoint_every
    if every is not None:
        positive("output.checkpoint_every")
        if every % s.chunk:
            raise ConfigError(
                f"config key 'output.checkpoint_every' ({every}) must be a multiple of "
                f"'solver.chunk' ({s.chunk}): checkpoints are written at chunk boundaries."
            )
    solver_options(cfg)
    if s.method == "odt-fixed-point" and s.energy != "odt":
        raise ConfigError("config key 'solver.method': 'odt-fixed-point' needs solver.energy=odt.")
    if s.method == "cvt-lloyd" and s.energy != "cvt":
        raise ConfigError("config key 'solver.method': 'cvt-lloyd' needs solver.energy=cvt.")
    if len(cfg.domain.bounds) != 4 or not (
        cfg.domain.bounds[0] < cfg.domain.bounds[2] and cfg.domain.bounds[1] < cfg.domain.bounds[3]
    ):
        raise ConfigError(
            f"config key 'domain.bounds' must be [x0, y0, x1, y1] with x0 < x1 and y0 < y1, "
            f"got {list(cfg.domain.bounds)}."
        )
    for key in ("domain.radius", "domain.hole", "rho.width", "u.scale"):
        if OmegaConf.select(cfg, key) <= 0:
            raise ConfigError(
                f"config key {key!r} must be > 0, got {OmegaConf.select(cfg, key)!r}."
            )
    if not cfg.domain.hole < 1:
        raise ConfigError(f"config key 'domain.hole' must be < 1, got {cfg.domain.hole!r}.")
    if cfg.rho.kind == "gaussian_bumps":
        k = len(cfg.rho.centers)
        if (
            any(len(c) != 2 for c in cfg.rho.centers)
            or len(cfg.rho.widths) not in (1, k)
            or len(cfg.rho.amplitudes) not in (1, k)
        ):
            raise ConfigError(
                "config keys 'rho.centers', 'rho.widths', 'rho.amplitudes': centers must be "
                "[[x, y], ...] and widths/amplitudes one value or one per center."
            )


# -- building the objects ----------------------------------------------------------------


def build_domain(cfg: DictConfig) -> Polygon:
    d = cfg.domain
    if d.name == "unit_square":
        return unit_square()
    if d.name == "rectangle":
        return rectangle(*[float(b) for b in d.bounds])
    if d.name == "disk":
        return disk(n_sides=int(d.n_sides), radius=float(d.radius))
    if d.name == "l_shape":
        return l_shape()
    return square_with_hole(float(d.hole))


def build_density(cfg: DictConfig):
    from ._density import GaussianBumps, TanhFront, Uniform

    r = cfg.rho
    if r.kind == "uniform":
        return None if r.value == 1.0 else Uniform(float(r.value))
    if r.kind == "gaussian_bumps":
        return GaussianBumps(
            np.asarray(r.centers, dtype=float),
            np.asarray(r.widths, dtype=float),
            np.asarray(r.amplitudes, dtype=float),
            base=float(r.base),
        )
    return TanhFront(normal=tuple(r.normal), offset=r.offset, width=r.width, low=r.low, high=r.high)


def build_convex(cfg: DictConfig):
    from ._functions import ExpSquaredNorm, QuadraticForm

    u = cfg.u
    if u.kind == "squared_norm":
        return None
    if u.kind == "quadratic_form":
        try:
            return QuadraticForm(np.asarray(u.H, dtype=float))
        except ValueError as e:
            raise ConfigError(f"config key 'u.H': {e}") from None
    return ExpSquaredNorm(float(u.scale))


# -- sweeps -------------------------------------------------------------------------------


def _split_top_level(value: str) -> list[str]:
    """Split `a,b,[c,d]` on the commas outside brackets and quotes."""
    parts, depth, cur, quote = [], 0, [], None
    for ch in value:
        if quote:
            cur.append(ch)
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
            cur.append(ch)
        elif ch in "[{(":
            depth += 1
            cur.append(ch)
        elif ch in "]})":
            depth -= 1
            cur.append(ch)
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur))
    return parts


def expand_sweep(overrides) -> list[list[str]]:
    """The cartesian product of comma-separated override values, in order:
    `["mesh.n=1,2", "solver.method=a,b"]` gives four override lists."""
    axes = []
    for item in overrides:
        key, value = _split_override(item)
        axes.append([f"{key}={v}" for v in _split_top_level(value)])
    return [list(combo) for combo in itertools.product(*axes)] if axes else [[]]
