"""Strict test configuration: x64, strict dtype and rank promotion, runtime shape checks.

Warnings are errors (pyproject.toml). The jaxtyping import hook checks the shape
annotations of every public function at call time with beartype (with PEP 484's numeric
tower, so an `int` is accepted where a `float` is annotated).
"""

import jax
from beartype import BeartypeConf, beartype
from jaxtyping import install_import_hook


jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

typechecker = beartype(conf=BeartypeConf(is_pep484_tower=True))

with install_import_hook("diffmesh", "conftest.typechecker"):
    import diffmesh  # noqa: F401


import gc  # noqa: E402
import os  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after each test module.

    The whole suite compiles several thousand programs in one process; keeping them all
    alive grew the process until XLA's compiler crashed late in the run.
    """
    yield
    jax.clear_caches()
    gc.collect()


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
        jax.clear_caches()
        gc.collect()
