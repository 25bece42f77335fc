"""A pytest plugin for `bench_test_compile.py`: JAX's compile events per test.

Loaded with `-p _compile_profile` (this folder on `PYTHONPATH`), in the controller and in
every xdist worker. It listens to `jax.monitoring`'s duration events (XLA's backend
compile, which includes a persistent-cache read; tracing; lowering to MLIR) and its
persistent-cache hits, adds them to the test that is running, and writes one JSON file
per process into `$COMPILE_PROFILE_OUT` at the end of the session: `tests`, the events
of each test, and `programs`, XLA's compile seconds and count per program name (`jit(_jit_run)`,
the optimisation loop; `jit(__call__)`, an energy; ...).
"""

from __future__ import annotations

import collections
import json
import os
import time

import pytest
from jax import monitoring


_current = {"test": "<outside tests>"}
_totals: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
_programs: collections.Counter = collections.Counter()
COMPILE = "/jax/core/compile/backend_compile_duration"


def _on_duration(event: str, seconds: float, fun_name: str = "?", **_) -> None:
    totals = _totals[_current["test"]]
    totals[event + ":s"] += seconds
    totals[event + ":n"] += 1
    if event == COMPILE:
        _programs[fun_name + ":s"] += seconds
        _programs[fun_name + ":n"] += 1


def _on_event(event: str, **_) -> None:
    _totals[_current["test"]][event + ":n"] += 1


monitoring.register_event_duration_secs_listener(_on_duration)
monitoring.register_event_listener(_on_event)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _current["test"] = item.nodeid
    t0 = time.perf_counter()
    yield
    _totals[item.nodeid]["wall:s"] += time.perf_counter() - t0
    _current["test"] = "<outside tests>"


def pytest_sessionfinish(session):
    from diffmesh.io import write_text_atomic

    folder = os.environ["COMPILE_PROFILE_OUT"]
    os.makedirs(folder, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "controller")
    doc = dict(tests={test: dict(c) for test, c in _totals.items()}, programs=dict(_programs))
    write_text_atomic(os.path.join(folder, f"{worker}.json"), json.dumps(doc))
