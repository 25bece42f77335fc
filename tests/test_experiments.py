"""Experiments and figure regeneration at smoke size: results saved and reloaded, the
seeds' claims hold in them, figures are valid PNGs."""

import json

import matplotlib.image
import pytest

import experiments
import paper_figures


@pytest.fixture
def results(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFMESH_RESULTS", str(tmp_path / "results"))
    monkeypatch.setenv("DIFFMESH_JAX_CACHE", "off")  # no global cache inside the test run
    return tmp_path


def test_flip_counts_within_the_bound(results):
    r = experiments.run_experiment("flip_counts", smoke=True)
    assert (results / "results" / "smoke" / "flip_counts.json").is_file()
    for row in r["rows"]:
        assert row["reached_delaunay"]
        assert 0 < row["flips"] <= row["bound"]


def test_delaunay_is_optimal_against_other_triangulations(results):
    r = experiments.run_experiment("delaunay_optimality", smoke=True)
    for key, m in r["measures"].items():
        assert m["fraction_dt_at_least_as_good"] == 1.0, key


def test_figures_regenerate_from_saved_results(results, capsys):
    out = results / "figures"
    code = paper_figures.main(
        [
            "--smoke",
            "--only",
            "flip_counts",
            "optimality",
            "lawson_flip",
            "lifting",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    pngs = sorted(out.glob("*.png"))
    assert [p.stem for p in pngs] == ["flip_counts", "lawson_flip", "lifting", "optimality"]
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert matplotlib.image.imread(p).ndim == 3
    # saved results are reused, not recomputed
    saved = json.loads((results / "results" / "smoke" / "flip_counts.json").read_text())
    again = experiments.get("flip_counts", smoke=True)
    assert again["elapsed_s"] == saved["elapsed_s"]


def test_unknown_experiment():
    with pytest.raises(ValueError, match="unknown experiment"):
        experiments.run_experiment("nope")
