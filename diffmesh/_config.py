"""Experiment configs: structured configs in Hydra's ConfigStore, validated before any work.

A run is described by one `RunConfig` with a node per concern (`domain`, `mesh`, `rho`,
`u`, `solver`, `output`). `register_configs` stores it in Hydra's `ConfigStore` as the
primary config `diffmesh`, with a Hydra config group for each node that has a selector
(`domain=disk` picks `domain.name`; `mesh`, `rho`, `u`, `solver` likewise, see `GROUPS`).
`load_config` composes it with Hydra (the schema, the group choices, an optional YAML file,
then `key=value` overrides in Hydra's override grammar); an unknown key, a wrong type or a
value outside the allowed set raises `ConfigError` naming the key and what is allowed.
Hydra itself is imported only when a config is composed.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import os
import pickle
import re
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
MESH_KINDS = ("random", "jittered", "triangle", "multilevel")
COARSE_SOLVERS = ("auto", "host", "loop")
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
    """The initial mesh: about `n` vertices, generator `kind`, random `seed`.

    `kind=multilevel` runs `dm.generate_mesh` instead of one optimisation: a random start
    of about `n / 4^S` vertices (at least `coarse`) optimised for `solver.max_steps`
    iterations, then S 1:4 splits in all, with `level_steps` iterations after every
    `max_splits` of them at most and at the end (`solver.method` and the solver options
    on every compiled level). `coarse_solver`: `generate_mesh`'s (`auto`: its default,
    the host Lloyd for a uniform density with the boundary held)."""

    n: int = 2000
    kind: str = "random"
    seed: int = 0
    coarse: int = 1500
    level_steps: int = 50
    max_splits: int = 3
    coarse_solver: str = "auto"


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
    cls.__module__ = __name__  # pickled by reference (Hydra's launchers pickle configs)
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
    "mesh.coarse_solver": COARSE_SOLVERS,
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


def _unknown_key(key: str) -> str:
    close = difflib.get_close_matches(key, ALLOWED_KEYS, n=3)
    section = key.rsplit(".", 1)[0] + "." if "." in key else ""
    siblings = [
        k for k in ALLOWED_KEYS if k.startswith(section) and k.count(".") == section.count(".")
    ]
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    return f"unknown config key {key!r}.{hint} Allowed here: {', '.join(siblings)}."


def _explain(e: OmegaConfBaseException) -> str:
    key = getattr(e, "full_key", None) or ""
    msg = str(e).splitlines()[0]
    if "Key" in type(e).__name__ or "not in struct" in msg:
        return _unknown_key(key)
    return f"bad value for config key {key!r}: {msg}"


# -- Hydra: the ConfigStore, the override grammar, composition --------------------------

CONFIG_NAME = "diffmesh"
"""The primary config in Hydra's ConfigStore: `RunConfig`, its groups, the YAML file."""

GROUPS = {
    "domain": ("name", DOMAINS),
    "mesh": ("kind", MESH_KINDS),
    "rho": ("kind", DENSITIES),
    "u": ("kind", CONVEX),
    "solver": ("energy", ENERGIES),
}
"""Hydra config groups: `domain=disk` chooses the option `disk` of group `domain`, the
node with `domain.name=disk` and the other fields at their defaults (a YAML file and the
`key=value` overrides then apply on top). Group: (the key it selects, its options)."""

_NODES = {
    "domain": DomainConfig,
    "mesh": MeshConfig,
    "rho": DensityConfig,
    "u": ConvexConfig,
    "solver": SolverConfig,
}
_SCHEMA, _FILE = "_diffmesh_schema", "_diffmesh_file"

_HYDRA_SETTINGS = {
    # the jobs of a multirun write into their own folders, never change the working
    # directory, and leave no `.hydra/` folder or log file there (run_experiment refuses
    # a non-empty folder); the job folder is `NNN-<its overrides>` under hydra.sweep.dir
    "output_subdir": None,
    "job": {
        "chdir": False,
        "config": {"override_dirname": {"exclude_keys": ["output.quiet"]}},
    },
    "sweep": {"subdir": "${diffmesh_job_dir:${hydra.job.num},${hydra.job.override_dirname}}"},
}


def job_dir_name(num, overrides: str) -> str:
    """A multirun job's folder: its number (3 digits) and its overrides, made safe."""
    slug = re.sub(r"[^A-Za-z0-9._=,+-]", "_", str(overrides))[:120] or "default"
    return f"{int(num):03d}-{slug}"


# registered on import: the launchers' worker processes import this module (through the
# task function they unpickle) before they resolve hydra.sweep.subdir
OmegaConf.register_new_resolver("diffmesh_job_dir", job_dir_name, replace=True)


def register_configs(file_node=None) -> None:
    """Store the schema, the groups' options and the primary config `diffmesh` in Hydra's
    ConfigStore, and `file_node` (a YAML file's content, merged after the group choices
    and before the overrides) as `_diffmesh_file`."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    if f"{CONFIG_NAME}.yaml" not in cs.repo:
        cs.store(name=_SCHEMA, node=RunConfig)
        for group, (key, options) in GROUPS.items():
            for option in options:
                cs.store(group=group, name=option, node=_NODES[group](**{key: option}))
        defaults = [
            _SCHEMA,
            *(
                {group: dataclasses.asdict(RunConfig())[group][key]}
                for group, (key, _) in GROUPS.items()
            ),
            _FILE,
            "_self_",
            {"override hydra/job_logging": "none"},
            {"override hydra/hydra_logging": "none"},
        ]
        cs.store(name=CONFIG_NAME, node={"defaults": defaults, "hydra": _HYDRA_SETTINGS})
    cs.store(name=_FILE, node=file_node if file_node is not None else {})


def parse_overrides(overrides) -> list:
    """Hydra's parse of each `key=value` (`ConfigError` naming a malformed one)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    parsed = []
    for item in overrides:
        try:
            parsed.extend(parser.parse_overrides([item]))
        except HydraException as e:
            raise ConfigError(f"malformed override {item!r}: {_one_line(e)}") from None
    return parsed


def _one_line(e) -> str:
    return " ".join(str(e).split())


def _values(o) -> list[str]:
    if o.is_sweep_override():
        if not o.is_discrete_sweep():
            return []  # interval(...): a sweeper plugin's business
        return list(o.sweep_string_iterator())
    return [o.get_value_element_as_str()]


def _load_file(path) -> DictConfig:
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
    return loaded


_SECTIONS = {
    f.name for f in dataclasses.fields(RunConfig) if dataclasses.is_dataclass(f.default_factory)
}


def _check_file_keys(node: DictConfig, prefix: str = "") -> None:
    """Unknown keys of a YAML file (Hydra composes the top level untyped, so it would keep
    them); `hydra` and `defaults` at the top are Hydra's own."""
    for key in node.keys():
        full = f"{prefix}{key}"
        if not prefix and key in ("hydra", "defaults"):
            continue
        if full not in ALLOWED_KEYS:
            raise ConfigError(_unknown_key(str(full)))
        value = node._get_node(key)
        if full in _SECTIONS and isinstance(value, DictConfig) and not value._is_none():
            _check_file_keys(value, full + ".")


def prepare(
    path: str | os.PathLike | None, overrides, *, multirun: bool = False
) -> tuple[list[str], str | None]:
    """Check the overrides (keys, group options) and register the configs (with the YAML
    file at `path`) for Hydra; returns the overrides to compose with and the file's
    content as YAML (after the group choices of the command line took its selectors).

    `hydra.*` and `hydra/...` overrides pass through to Hydra. A sweep (`a=1,2`,
    `range(...)`) is refused unless `multirun`.
    """
    out = []
    chosen = set()
    for item, o in zip(overrides, parse_overrides(overrides), strict=True):
        if o.is_hydra_override():
            out.append(item)
            continue
        key = o.key_or_group
        if o.package is not None or o.is_delete():
            raise ConfigError(
                f"override {item!r}: deleting keys (~key) and packages (@pkg) are not supported."
            )
        if o.is_sweep_override() and not multirun:
            raise ConfigError(
                f"override {item!r} is a sweep: run it with `diffmesh run -m` (a multirun)."
            )
        if key in GROUPS:
            options = GROUPS[key][1]
            try:
                values = _values(o)
            except Exception as e:  # glob(...) over a group: not supported here
                raise ConfigError(f"override {item!r}: {_one_line(e)}") from None
            for value in values:
                if value not in options:
                    raise ConfigError(
                        f"config group {key!r}: {value!r} is not one of {list(options)} "
                        f"(the option sets {key}.{GROUPS[key][0]})."
                    )
            chosen.add(key)
        elif key not in ALLOWED_KEYS:
            raise ConfigError(_unknown_key(key))
        # a key of the schema is there already: `+key=value` means `key=value`
        out.append(item.lstrip("+"))
    file_node = None
    if path is not None:
        file_node = _load_file(path)
        _check_file_keys(file_node)
        for group in chosen:  # a group chosen on the command line wins over the file
            node = file_node.get(group)
            if isinstance(node, DictConfig) and GROUPS[group][0] in node:
                del node[GROUPS[group][0]]
    try:
        register_configs(file_node)
        file_yaml = None if file_node is None else OmegaConf.to_yaml(file_node)
    except Exception as e:  # a YAML mapping that is no config (odd keys)
        raise ConfigError(f"config file {str(path)!r}: {hydra_message(e)}") from None
    return out, file_yaml


def hydra_message(e: BaseException) -> str:
    """A composition error from Hydra as one line, naming the key where OmegaConf does."""
    cause = e
    while cause is not None:
        if isinstance(cause, OmegaConfBaseException) and getattr(cause, "full_key", None):
            return _explain(cause)
        cause = cause.__cause__ or cause.__context__
    return _one_line(e)


def _compose(overrides: list[str]) -> DictConfig:
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():  # inside a multirun's job
        return compose(CONFIG_NAME, overrides)
    # every config is in the ConfigStore, so no search path is needed: Hydra's
    # `initialize` would find its caller's file through `inspect.stack()` (0.08 s)
    with initialize_config_module(config_module="diffmesh", job_name="diffmesh", version_base=None):
        return compose(CONFIG_NAME, overrides)


@functools.lru_cache(maxsize=16)
def _composed(file_yaml: str | None, choices: tuple[str, ...]) -> bytes:
    """Hydra's composition of the defaults list (the schema, the group `choices`, the
    file), before the value overrides, pickled: a Hydra composition takes a few tenths of
    a second, unpickling a copy of this one a millisecond (a deepcopy takes tens)."""
    register_configs(None if file_yaml is None else OmegaConf.create(file_yaml))
    return pickle.dumps(_compose(list(choices)))


def load_config(path: str | os.PathLike | None = None, overrides=()) -> DictConfig:
    """The validated config, composed by Hydra: the schema with its group choices, then
    the YAML file at `path`, then the `key=value` overrides (Hydra's override grammar;
    `domain=disk` chooses a group option, see `GROUPS`). The same composition as the jobs
    of `diffmesh run -m`: Hydra's defaults list, then Hydra's own application of the
    overrides (`ConfigLoaderImpl._apply_overrides_to_config`), in order.

    **Raises:** `ConfigError` for a missing or unreadable file, an unknown key or group
    option, a malformed override, a value of the wrong type or outside the allowed set.
    """
    from hydra._internal.config_loader_impl import ConfigLoaderImpl

    items, file_yaml = prepare(path, list(overrides))
    parsed = parse_overrides(items)
    for item, o in zip(items, parsed, strict=True):
        if o.is_hydra_override():
            raise ConfigError(
                f"override {item!r} is a Hydra setting: it applies to a multirun "
                "(`diffmesh run -m`)."
            )
    choices = tuple(i for i, o in zip(items, parsed, strict=True) if o.key_or_group in GROUPS)
    values = [o for o in parsed if o.key_or_group not in GROUPS]
    try:
        cfg = pickle.loads(_composed(file_yaml, choices))
        OmegaConf.set_struct(cfg, True)
        ConfigLoaderImpl._apply_overrides_to_config(values, cfg)
    except ConfigError:
        raise
    except Exception as e:  # Hydra's and OmegaConf's composition errors
        raise ConfigError(hydra_message(e)) from None
    validate_config(cfg)
    return cfg


def expand_sweep(overrides) -> list[list[str]]:
    """The jobs of a sweep as Hydra's basic sweeper runs them: the cartesian product of
    comma-separated values (and `range(...)`), in order; lists stay whole:
    `["mesh.n=1,2", "solver.method=a,b"]` gives four override lists."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.errors import HydraException

    try:
        return BasicSweeper.split_arguments(parse_overrides(list(overrides)), None)[0]
    except HydraException as e:
        raise ConfigError(f"sweep {' '.join(overrides)!r}: {_one_line(e)}") from None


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
    positive("mesh.coarse")
    positive("mesh.level_steps")
    positive("mesh.max_splits")
    if cfg.mesh.kind == "multilevel":
        for key in ("output.checkpoint_every", "output.resume"):
            if OmegaConf.select(cfg, key):
                raise ConfigError(
                    f"config key {key!r}: checkpoints are not supported with "
                    "mesh.kind=multilevel (each level is a new mesh); leave it unset."
                )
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
