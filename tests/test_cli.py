"""The `diffmesh` command and configs: smoke runs of every config, bad configs, what a
run writes (checked against the files themselves), sweeps, atomic writes."""

import csv
import json
import os
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

import diffmesh as dm
from diffmesh._cli import main
from diffmesh._config import ConfigError, expand_sweep, load_config
from diffmesh._run import write_text_atomic


CONFIGS = sorted((Path(__file__).parent.parent / "configs").glob("*.yaml"))
SMALL = ["mesh.n=80", "solver.max_steps=15", "solver.chunk=5"]
RUN_FILES = {
    "config.yaml",
    "metrics.json",
    "history.csv",
    "initial.vtu",
    "mesh.vtu",
    "initial.png",
    "mesh.png",
}


def test_configs_exist():
    assert len(CONFIGS) >= 6


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_config_runs_small(path, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", str(path), *SMALL, "output.figures=false", f"output_dir={out}"])
    assert code == 0, capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["n_inverted_any_iteration"] == 0
    assert f"results written to {out}" in capsys.readouterr().out


def test_run_writes_every_file_and_metrics_agree_with_the_mesh(tmp_path, capsys):
    out = tmp_path / "default"
    assert main(["run", *SMALL, f"output_dir={out}"]) == 0
    assert RUN_FILES <= {p.name for p in out.iterdir()}
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files
    metrics = json.loads((out / "metrics.json").read_text())
    for key in dm._run.METRIC_KEYS:
        assert key in metrics, key
    mesh = dm.read_mesh(out / "mesh.vtu")
    q = dm.mesh_quality(mesh)
    assert metrics["n_vertices"] == mesh.n_points
    assert metrics["n_triangles"] == mesh.n_triangles
    for key in ("min_angle_deg", "max_angle_deg", "mean_radius_ratio", "min_radius_ratio"):
        assert metrics[key] == pytest.approx(q[key], rel=1e-9), key
    assert metrics["n_inverted"] == q["n_inverted"] == 0
    assert metrics["final_energy"] == pytest.approx(float(dm.ODTEnergy().value(mesh)), rel=1e-9)
    with open(out / "history.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == metrics["iterations"] + 1
    assert float(rows[-1]["energy"]) == pytest.approx(metrics["final_energy"], rel=1e-12)
    assert sum(float(r["flips"]) for r in rows) == metrics["n_flips_total"]
    for name in ("initial.png", "mesh.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = matplotlib.image.imread(out / name)
        assert img.ndim == 3 and min(img.shape[:2]) > 100
    cfg = load_config(out / "config.yaml")  # the resolved config loads back
    assert cfg.mesh.n == 80


@pytest.mark.parametrize(
    "override, key",
    [
        ("mesh.nn=5", "mesh.nn"),
        ("solver.metod=lbfgs", "solver.metod"),
        ("mesh.n=abc", "mesh.n"),
        ("solver.method=newton", "solver.method"),
        ("mesh.n=-10", "mesh.n"),
        ("solver.rtol=-1", "solver.rtol"),
        ("domain.name=circle", "domain.name"),
        ("solver.flip=sometimes", "solver.flip"),
        ("rho.kind=gauss", "rho.kind"),
        ("nonsense", "key=value"),
    ],
)
def test_bad_config_exits_2_naming_the_key(override, key, tmp_path, capsys):
    code = main(["run", override, f"output_dir={tmp_path / 'x'}"])
    err = capsys.readouterr().err
    assert code == 2
    assert key in err
    assert not (tmp_path / "x").exists()  # nothing started


def test_bad_config_lists_allowed_values(capsys):
    assert main(["run", "solver.method=newton"]) == 2
    err = capsys.readouterr().err
    for m in dm._solve.METHODS:
        assert m in err
    assert main(["run", "mesh.nn=5"]) == 2
    assert "mesh.n" in capsys.readouterr().err  # the close match


def test_bad_config_file(tmp_path, capsys):
    p = tmp_path / "bad.yaml"
    p.write_text("solver: {energy: odt, max_steps: many}\n")
    assert main(["run", str(p)]) == 2
    assert "solver.max_steps" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "missing.yaml")]) == 2
    assert "does not exist" in capsys.readouterr().err
    p.write_text("[1, 2]\n")
    assert main(["run", str(p)]) == 2


def test_inconsistent_method_and_energy_exit_2(capsys):
    assert main(["run", "solver.energy=cvt", "solver.method=odt-fixed-point"]) == 2
    assert "solver.method" in capsys.readouterr().err


def test_sweep_writes_one_folder_per_combination_and_a_summary(tmp_path, capsys):
    root = tmp_path / "sweep"
    code = main(
        [
            "run",
            "-m",
            "-q",
            *SMALL,
            "mesh.n=60,80",
            "solver.method=odt-fixed-point,lbfgs",
            "output.figures=false",
            f"output_dir={root}",
        ]
    )
    assert code == 0, capsys.readouterr().err
    runs = sorted(p for p in root.iterdir() if p.is_dir())
    assert len(runs) == 4
    for r in runs:
        assert (r / "metrics.json").is_file() and (r / "mesh.vtu").is_file()
    with open(root / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    combos = {(r["mesh.n"], r["solver.method"]) for r in rows}
    assert combos == {
        ("60", "odt-fixed-point"),
        ("60", "lbfgs"),
        ("80", "odt-fixed-point"),
        ("80", "lbfgs"),
    }
    assert {r["method"] for r in rows} == {"odt-fixed-point", "lbfgs"}
    assert capsys.readouterr().out == ""  # quiet


def test_expand_sweep_keeps_lists_whole():
    combos = expand_sweep(["a=1,2", "b=[1,2],[3,4]", "c=x"])
    assert combos == [
        ["a=1", "b=[1,2]", "c=x"],
        ["a=1", "b=[3,4]", "c=x"],
        ["a=2", "b=[1,2]", "c=x"],
        ["a=2", "b=[3,4]", "c=x"],
    ]


def test_failed_run_exits_1(tmp_path, capsys, monkeypatch):
    import diffmesh._run as run_mod

    def boom(*a, **k):
        raise RuntimeError("XLA ran out of memory")

    monkeypatch.setattr(run_mod, "optimize", boom)
    assert main(["run", *SMALL, f"output_dir={tmp_path / 'r'}"]) == 1
    assert "XLA ran out of memory" in capsys.readouterr().err
    assert not (tmp_path / "r" / "metrics.json").exists()  # no finished-run marker


def test_config_command_prints_the_resolved_config(capsys):
    from omegaconf import OmegaConf

    assert main(["config", "mesh.n=123"]) == 0
    assert OmegaConf.create(capsys.readouterr().out).mesh.n == 123


def test_write_text_atomic_never_leaves_a_half_file(tmp_path, monkeypatch):
    target = tmp_path / "metrics.json"
    write_text_atomic(target, "old\n")

    def crash(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        write_text_atomic(target, "new\n")
    monkeypatch.undo()
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]
    assert (os.stat(target).st_mode & 0o777) == 0o666 & ~_current_umask()


def _current_umask():
    m = os.umask(0)
    os.umask(m)
    return m


def test_load_config_errors_are_config_errors():
    with pytest.raises(ConfigError, match="output_dirr"):
        load_config(None, ["output_dirr=x"])
    cfg = load_config(None, ["rho.kind=gaussian_bumps", "rho.centers=[[0.2,0.3],[0.7,0.7]]"])
    assert np.asarray(cfg.rho.centers).shape == (2, 2)
