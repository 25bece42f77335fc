"""The README tables of the benchmarks are the saved results, rendered: regenerating a
table from its results file gives exactly the text between its markers in
benchmarks/README.md (a table edited by hand, or results re-measured without the table,
fails here). Every other table of that README must say that no results file backs it."""

import importlib.util
import json
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1] / "benchmarks"


def _module(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _load(name):
    return json.loads((ROOT / "results" / name).read_text())


def _shown(tag):
    text = (ROOT / "README.md").read_text()
    begin, end = f"<!-- {tag}:begin -->", f"<!-- {tag}:end -->"
    assert text.count(begin) == 1 and text.count(end) == 1, tag
    return text.split(begin, 1)[1].split(end, 1)[0].strip("\n")


# every marked section of benchmarks/README.md: how its script renders it from its results
RENDERED = {
    "scale": lambda: _module("bench_scale").section(_load("scale.json")),
    "converge_1e4": lambda: _module("bench_scale").section(_load("converge_1e4.json")),
    "converge_1e5": lambda: _module("bench_scale").section(_load("converge_1e5.json")),
    "loop_redesign": lambda: _module("bench_scale").compare_table(
        _load("loop_redesign_before.json"), _load("loop_redesign_after.json")
    ),
    "optimize": lambda: _module("bench_optimize").table(_load("optimize.json")),
    "flips": lambda: _module("bench_flips").table(_load("flips.json")),
    "energy": lambda: _module("bench_energy").table(_load("energy.json")),
    "energy_fan": lambda: _module("bench_energy").table(
        _load("energy_fan.json"), _load("energy.json")
    ),
    "first_iterations": lambda: _module("bench_first_iterations").table(
        _load("first_iterations.json")
    ),
    "million": lambda: _module("bench_million").table(_load("million_odt-fixed-point.json")),
    "generate": lambda: _module("bench_generate").table(_load("generate.json")),
    "quality": lambda: _module("bench_quality").table(_load("quality.json")),
    "time_to_quality_peers": lambda: _module("bench_time_to_quality").table(
        _load("time_to_quality.json")
    ),
    "locate": lambda: _module("bench_locate").table(_load("locate.json")),
    "implicit": lambda: _module("bench_implicit").table(_load("implicit.json")),
    "test-suite": lambda: _module("bench_test_suite").table(_load("test_suite.json")),
    "default_job": lambda: _module("bench_default_job").table(_load("default_job.json")),
    "loop_compile": lambda: _module("bench_loop_compile").table(_load("loop_compile.json")),
    "iteration_ab": lambda: _module("bench_iteration_ab").table(_load("iteration_ab.json")),
    "iteration_ab_cvt": lambda: _module("bench_iteration_ab").table(_load("iteration_ab_cvt.json")),
    "iteration_xla": lambda: _module("bench_iteration_ab").table(_load("iteration_xla.json")),
    "test_compile": lambda: _module("bench_test_compile").table(_load("test_compile.json")),
}
NOT_BACKED = "Not backed by a results file"


@pytest.mark.parametrize("tag", sorted(RENDERED))
def test_marked_section_is_its_saved_results_rendered(tag):
    assert _shown(tag) == RENDERED[tag]()


def test_vmap_table_is_its_results_or_says_it_has_none():
    # bench_vmap.py writes results/vmap.json since issue 16; the table in the README was
    # measured before that, and says so until a re-run replaces it
    path = ROOT / "results" / "vmap.json"
    if path.exists():
        assert _shown("vmap") == _module("bench_vmap").table(json.loads(path.read_text()))
    else:
        assert _shown("vmap").startswith(f"**{NOT_BACKED}**")


def test_every_table_is_rendered_from_results_or_labelled_not_backed():
    # a Markdown table outside the marked sections must sit in a section (from its
    # heading) that says, before the table, that no results file backs it
    lines = (ROOT / "README.md").read_text().splitlines()
    tags = set(RENDERED) | {"vmap"}
    inside, heading, unbacked, fence = None, 0, [], False
    for i, line in enumerate(lines):
        if line.startswith("```"):
            fence = not fence
        elif fence:
            continue
        elif line.startswith("<!-- ") and line.endswith(":begin -->"):
            inside = line[5:-10]
            assert inside in tags, f"marked section {inside!r} is not checked here"
        elif line.startswith("<!-- ") and line.endswith(":end -->"):
            inside = None
        elif line.startswith("#"):
            heading = i
        elif inside is None and line.startswith("|---"):
            if NOT_BACKED not in "\n".join(lines[heading:i]):
                unbacked.append(lines[i - 1][:60])
    assert unbacked == []
    text = "\n".join(lines)
    assert {t for t in tags if f"<!-- {t}:begin -->" not in text} == set()


def test_numpy_peer_is_the_odt_energy_and_its_gradient():
    # the README's claim for bench_energy's peer (numpy-odt): the same value and gradient
    # as dm.ODTEnergy with autodiff, to rounding
    import jax
    import numpy as np

    import diffmesh as dm

    mesh = dm.initial_mesh(dm.unit_square(), 1000, kind="random", seed=0)
    tri = np.asarray(mesh.triangles).astype(np.int64)
    value, grad = _module("bench_energy").numpy_odt_value_and_grad(np.asarray(mesh.points), tri)
    ref_value, ref_grad = jax.value_and_grad(dm.ODTEnergy())(mesh.points, mesh)
    assert value == pytest.approx(float(ref_value), rel=1e-13)
    ref_grad = np.asarray(ref_grad)
    assert np.abs(grad - ref_grad).max() <= 1e-12 * np.abs(ref_grad).max()
