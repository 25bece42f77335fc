"""Experiments and figure regeneration at smoke size: results saved and reloaded, the
seeds' claims hold in them, figures are valid PNGs."""

import json

import matplotlib.image
import pytest

import experiments
import paper_figures


# one worker, one results folder for the module: the figure test reuses the results the
# experiment tests saved (as `python -m paper_figures` reuses saved results) instead of
# running the experiments again in subprocesses
pytestmark = pytest.mark.xdist_group("experiments")


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    folder = tmp_path_factory.mktemp("experiments")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DIFFMESH_RESULTS", str(folder / "results"))
        mp.setenv("DIFFMESH_JAX_CACHE", "off")  # no global cache inside the test run
        yield folder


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


@pytest.mark.slow  # about 130 s at smoke size (each outer step compiles the implicit solve)
def test_learn_density_smoke_and_figure(results):
    """The learning loop runs end to end at smoke size, the comparison rows are valid
    meshes above the lower bound of seed 002 Theorem 4.2, and the figure renders."""
    r = experiments.run_experiment("learn_density", smoke=True)
    hist = r["learning"]["history"]
    assert len(hist) == 2 and all(h["skipped"] or h["grad_norm"] > 0 for h in hist)
    assert r["learning"]["best_Q"] <= hist[0]["Q"]
    for row in r["rows"]:
        for key in ("a_uniform", "b_metric", "c_learned", "d_odt_u_f", "e_trace"):
            assert row[key]["n_inverted"] == 0
            assert row[key]["Q"] > row["lower_bound_Q"]
        # the metric density concentrates the mesh where f curves: it beats uniform
        assert row["b_metric"]["Q"] < row["a_uniform"]["Q"]
    out = results / "figures_learn"
    assert paper_figures.main(["--smoke", "--only", "learn_density", "--out", str(out)]) == 0
    assert matplotlib.image.imread(out / "learn_density.png").ndim == 3


@pytest.mark.slow  # two CVT L-BFGS compilations (the starts differ in triangle count)
def test_boundary_count_compares_the_two_starts(results):
    r = experiments.run_experiment("boundary_count", smoke=True)
    rows = r["rows"]
    assert [row["start"] for row in rows] == ["issue", "hexagonal"]
    issue, hexagonal = rows
    # the issue's start is denser on the boundary than the hexagonal spacing
    assert issue["boundary_spacing"] < hexagonal["hexagonal_spacing"]
    assert (
        abs(hexagonal["boundary_spacing"] - hexagonal["hexagonal_spacing"])
        < 0.05 * (hexagonal["hexagonal_spacing"])
    )
    for row in rows:
        # above the hexagonal bound 5 / (18 sqrt 3), below a random start's (about 0.29)
        assert 5 / (18 * 3**0.5) < row["NE_cvt"] < 0.2
        assert row["min_angle_deg"] > 0


def test_relaxation_experiment_rows(results):
    r = experiments.run_experiment("relaxation", smoke=True)
    plain, relaxed = r["rows"]
    assert (plain["relaxation"], relaxed["relaxation"]) == (1.0, 1.8)
    assert plain["relaxed_steps"] == 0 and relaxed["relaxed_steps"] > 0
    assert relaxed["iterations"] <= relaxed["steps"]
    for row in (plain, relaxed):
        assert 5 / (18 * 3**0.5) < row["NE_cvt"] < 0.2
        assert row["min_angle_deg"] > 0


def test_unknown_experiment():
    with pytest.raises(ValueError, match="unknown experiment"):
        experiments.run_experiment("nope")
