"""Experiments for the seeds' claims and the method comparisons.

Each module has `NAME` and `run(params) -> dict`; its parameters are in
`configs/experiments/NAME.yaml` (`full` and `smoke` sections) and its results go to
`experiments/results/{full,smoke}/NAME.json`. Run one with
`python -m experiments NAME [--smoke]`, all with `python -m experiments all`.
"""

from __future__ import annotations

import time

from . import (
    anisotropic,
    boundary_count,
    convergence,
    delaunay_optimality,
    density_u,
    flip_counts,
    gradient_recovery,
    interpolation_rate,
    learn_density,
    quality,
    relaxation,
)
from ._common import load, params, save


EXPERIMENTS = {
    m.NAME: m
    for m in (
        flip_counts,
        delaunay_optimality,
        anisotropic,
        convergence,
        density_u,
        interpolation_rate,
        quality,
        gradient_recovery,
        learn_density,
        boundary_count,
        relaxation,
    )
}


def enable_compilation_cache(path=None) -> None:
    """Keep XLA executables on disk between runs (JAX's persistent cache), so that
    regenerating figures does not pay every compilation again. `DIFFMESH_JAX_CACHE`
    names the folder; `off` disables it."""
    import os

    import jax

    if os.environ.get("DIFFMESH_JAX_CACHE") == "off":
        return
    path = (
        path
        or os.environ.get("DIFFMESH_JAX_CACHE")
        or os.path.join(os.path.expanduser("~"), ".cache", "diffmesh", "jax")
    )
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def run_experiment(name: str, smoke: bool = False) -> dict:
    """Run one experiment with its config and save the result (atomically)."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; one of {sorted(EXPERIMENTS)}")
    t0 = time.perf_counter()
    result = EXPERIMENTS[name].run(params(name, smoke))
    result["elapsed_s"] = time.perf_counter() - t0
    result["smoke"] = smoke
    save(name, smoke, result)
    return load(name, smoke)


def get(name: str, smoke: bool = False, force: bool = False) -> dict:
    """Saved results, running the experiment when they are missing (or `force`)."""
    saved = None if force else load(name, smoke)
    return saved if saved is not None else run_experiment(name, smoke)
