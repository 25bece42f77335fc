"""Strict test configuration: x64, strict dtype and rank promotion, runtime shape checks.

Warnings are errors (pyproject.toml). The jaxtyping import hook checks the shape
annotations of every public function at call time with beartype (with PEP 484's numeric
tower, so an `int` is accepted where a `float` is annotated). Programs compile at LLVM
optimisation level 0 (`_compile_level`), with a persistent cache (`_test_cache_dir`).
"""

import os
from pathlib import Path

import jax
import pytest
from beartype import BeartypeConf, beartype
from jaxtyping import install_import_hook


def _test_cache_dir(environ) -> str | None:
    """The suite's persistent compilation cache: `DIFFMESH_TEST_JAX_CACHE` names the
    folder, `off` turns it off; by default a folder per JAX version under the user cache.

    Compilation is most of the suite's time (tests/test_methods.py: 157 s with an empty
    cache, 25 s with a warm one), and JAX keys every entry by the program, the compile
    options and the JAX/XLA versions, so a warm entry is the same executable a cold run
    would build: the tests check the same code either way.
    """
    value = environ.get("DIFFMESH_TEST_JAX_CACHE", "")
    if value.lower() in ("off", "0", "false", "no"):
        return None
    if value:
        return value
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "diffmesh", f"jax-tests-{jax.__version__}")


_CACHE = _test_cache_dir(os.environ)
_CACHE_LIMIT_BYTES = 2 * 1024**3


def _cache_size(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.iterdir() if f.is_file())


if _CACHE is not None:
    _folder = Path(_CACHE)
    # JAX's own LRU bound (`jax_compilation_cache_max_size`) races between the xdist
    # workers (an entry's access-time file vanishes under the other worker); instead the
    # controller process empties an oversized folder before any worker starts
    if "PYTEST_XDIST_WORKER" not in os.environ and _folder.is_dir():
        if _cache_size(_folder) > _CACHE_LIMIT_BYTES:
            for f in _folder.iterdir():
                if f.is_file():
                    f.unlink(missing_ok=True)
    _folder.mkdir(parents=True, exist_ok=True)
    # every compilation, even a short one: the suite compiles thousands of small programs
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE  # the tests' subprocesses too
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


LEVEL_VARIABLE = "DIFFMESH_TEST_XLA_OPT_LEVEL"
LEVEL_FLAG = "xla_backend_optimization_level"


def _compile_level(environ) -> str | None:
    """The LLVM optimisation level the suite compiles at (XLA's `LEVEL_FLAG`): 0 unless
    `DIFFMESH_TEST_XLA_OPT_LEVEL` names another (0-3); `None` for `default`, what users
    get (XLA's own level, 2: no flag), and where `XLA_FLAGS` already names a level (the
    user's, or the controller's for an xdist worker).

    The level is LLVM's, for the machine code of each compiled program: the programs
    themselves (what JAX traces and XLA's HLO passes make of it) are the ones users
    run. Compilation is most of a cold run, and LLVM's optimisation most of that: the
    suite took 435 s with an empty cache at level 0 against 695 s at level 2, in one
    run of benchmarks/bench_test_suite.py on 2 cores (benchmarks/README.md, "The test
    suite's wall time"); a warm run took 298 s against 277 s, its code being slower.
    tests/test_compiler.py checks that XLA makes the same optimised HLO at this level
    and that the loops give users' results at it.
    """
    if LEVEL_FLAG in environ.get("XLA_FLAGS", ""):
        return None
    value = environ.get(LEVEL_VARIABLE, "0").strip().lower()
    if value == "default":
        return None
    if value not in ("0", "1", "2", "3"):
        raise pytest.UsageError(f"{LEVEL_VARIABLE} must be 0, 1, 2, 3 or default, got {value!r}")
    return value


def xla_flags_at_level(flags: str, level: str | None) -> str:
    """`flags` (an `XLA_FLAGS` value) with its LLVM optimisation level set to `level`, or
    with none (`None`: XLA's own, users' level); its other flags kept. For the tests that
    start a Python process at another level than the suite's."""
    kept = [f for f in flags.split() if not f.startswith(f"--{LEVEL_FLAG}=")]
    return " ".join(kept + ([] if level is None else [f"--{LEVEL_FLAG}={level}"]))


# before any backend exists: XLA reads its flags once, at the first; the tests'
# subprocesses inherit them (and JAX keys cache entries by XLA_FLAGS, so the levels'
# entries stay apart)
_level = _compile_level(os.environ)
if _level is not None:
    os.environ["XLA_FLAGS"] = xla_flags_at_level(os.environ.get("XLA_FLAGS", ""), _level)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

typechecker = beartype(conf=BeartypeConf(is_pep484_tower=True))

with install_import_hook("diffmesh", "conftest.typechecker"):
    import diffmesh  # noqa: F401


import gc  # noqa: E402


_RSS_BUDGET_BYTES = 3 * 1024**3


def _resident_bytes() -> int:
    """This process's resident set size (Linux; 0 where /proc is missing)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _drop_compiled_programs() -> None:
    """Drop JAX's compiled programs (and its tracing caches) and free them now."""
    jax.clear_caches()
    gc.collect()


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after a test module that leaves the process over
    3 GiB resident.

    The suite compiles several thousand programs; keeping them all alive grows each
    worker without bound. Dropping them after every module instead (until 2026-12-23)
    made later modules trace, lower and read from the persistent cache again what
    earlier ones had compiled: 8 loop-heavy modules (test_methods, test_robust,
    test_optimize, ...) took 363 s cold that way and 325 s keeping the programs, with a
    peak resident set of 1.7 GB against 2.3 GB per worker.
    """
    yield
    if _resident_bytes() > _RSS_BUDGET_BYTES:
        _drop_compiled_programs()


_MAPS = "/proc/self/maps"
_MAP_BUDGET = 30_000  # Linux's default vm.max_map_count is 65,530


@pytest.fixture(autouse=True)
def _free_compiled_programs_when_maps_run_high():
    """Also drop them after any test that leaves the process with many memory maps.

    Every compiled program maps its own code pages; a module that compiles many
    programs (tests/test_energy.py: about 26,000 maps by its end) could exhaust the
    kernel's per-process map limit, and XLA then aborts the whole process in the middle
    of a compilation (seen in CI). Counting the maps costs about a millisecond.
    """
    yield
    if not os.path.exists(_MAPS):
        return
    with open(_MAPS, "rb") as f:
        n = sum(1 for _ in f)
    if n > _MAP_BUDGET:
        _drop_compiled_programs()
