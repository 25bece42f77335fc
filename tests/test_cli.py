"""The `diffmesh` command and configs: smoke runs of every config, bad configs, what a
run writes (checked against the files themselves), sweeps, atomic writes."""

import csv
import json
import os
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from helpers import GENERATE_CI, check_generated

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


# Slow runs: cvt_hole (89 s: its 8-part clip compiles; tests/test_polygon_clip.py checks
# the hole's flags), cvt_density, cvt_lbfgs_square and odt_anisotropic (15-34 s each: the
# density, L-BFGS and metric paths run in CI through tests/test_optimize.py and
# tests/test_methods.py). Every config, these included, is loaded, validated and turned
# into its domain, density, convex function and options in CI by the test below.
# generate_square: tests/test_cli.py::test_multilevel_run_is_generate_mesh runs multilevel.
SLOW_CONFIGS = {"cvt_hole", "cvt_density", "cvt_lbfgs_square", "odt_anisotropic", "generate_square"}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_config_loads_validates_and_builds(path):
    from diffmesh._config import load_config
    from diffmesh._run import build_start

    cfg = load_config(path, SMALL)
    mesh, kwargs = build_start(cfg)  # what `diffmesh run` optimises, and with what
    dm.check_mesh(mesh)
    # the optimizer is built (every option checked against the energy), not compiled
    opt = dm.make_optimizer(mesh, cfg.solver.energy, cfg.solver.method, **kwargs)
    assert isinstance(opt, dm.Optimizer)


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, marks=pytest.mark.slow) if p.stem in SLOW_CONFIGS else p for p in CONFIGS],
    ids=lambda p: p.stem,
)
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
    # the history is the method's; `improve_angles` (when it moved vertices) comes after
    assert float(rows[-1]["energy"]) == pytest.approx(metrics["method_energy"], rel=1e-12)
    step = metrics.get("improve_angles")
    assert metrics["improved_vertices"] == (step["moved"] if step else 0)
    if step:
        assert step["min_angle_after"] == pytest.approx(metrics["min_angle_deg"], rel=1e-9)
        assert step["energy_before"] == pytest.approx(metrics["method_energy"], rel=1e-12)
    else:
        assert metrics["final_energy"] == metrics["method_energy"]
    assert sum(float(r["flips"]) for r in rows) == metrics["n_flips_total"]
    for name in ("initial.png", "mesh.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = matplotlib.image.imread(out / name)
        assert img.ndim == 3 and min(img.shape[:2]) > 100
    cfg = load_config(out / "config.yaml")  # the resolved config loads back
    assert cfg.mesh.n == 80


def test_multilevel_run_is_generate_mesh(tmp_path, capsys):
    """`mesh.kind=multilevel` runs `dm.generate_mesh` (helpers.GENERATE_CI, whose
    count, validity and quality are checked here for CI): the same mesh,
    its levels in metrics.json and the summary, the coarse start as initial.vtu; a stop
    between levels ends the run after the coarse one; checkpoints are refused."""
    from diffmesh._run import run_experiment

    out = tmp_path / "ml"
    g = GENERATE_CI
    args = ["mesh=multilevel", f"mesh.n={g['n']}", f"mesh.coarse={g['coarse']}"]
    args += [f"mesh.seed={g['seed']}", "solver=cvt", f"solver.max_steps={g['coarse_steps']}"]
    args += [f"mesh.level_steps={g['level_steps']}"]
    assert main(["run", *args, "output.figures=false", f"output_dir={out}"]) == 0
    said = capsys.readouterr().out
    sq = dm.unit_square()
    kw = {k: v for k, v in g.items() if k != "n"}
    ref = dm.generate_mesh(sq, g["n"], **kw)
    check_generated(ref, g["n"], sq)  # the count and quality generate_mesh claims
    mesh = dm.read_mesh(out / "mesh.vtu")
    assert np.array_equal(np.asarray(mesh.points), np.asarray(ref.mesh.points))
    assert np.array_equal(np.asarray(mesh.triangles), np.asarray(ref.mesh.triangles))
    start = dm.read_mesh(out / "initial.vtu")
    coarse = dm.coarse_start(sq, g["n"], seed=g["seed"], coarse=g["coarse"])
    assert np.array_equal(np.asarray(start.points), np.asarray(coarse.points))
    metrics = json.loads((out / "metrics.json").read_text())
    assert [lv["n_points"] for lv in metrics["levels"]] == [lv["n_points"] for lv in ref.levels]
    assert [lv["n_steps"] for lv in metrics["levels"]] == [g["coarse_steps"], g["level_steps"]]
    assert metrics["n_vertices"] == ref.mesh.n_points
    assert metrics["iterations"] == g["level_steps"]  # the finest level's history
    steps = f"{g['coarse_steps']}+{g['level_steps']}"
    assert f"2 levels ({start.n_points} -> {mesh.n_points} vertices, {steps} iterations)" in said
    # asked between the levels: ends after the coarse one, written as interrupted
    cfg = load_config(None, [*args, "output.figures=false"])
    metrics, _ = run_experiment(cfg, tmp_path / "stopped", stop=lambda: True)
    assert metrics["result"] == "interrupted"
    assert [lv["n_points"] for lv in metrics["levels"]] == [start.n_points]
    assert main(["run", *args, "output.checkpoint_every=10"]) == 2
    assert "output.checkpoint_every" in capsys.readouterr().err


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


@pytest.mark.slow  # 60 s: four real jobs; test_sweep_dir_holds_a_folder_per_job_and_the_summary covers the folders and summary in CI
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


# -- Hydra: groups, multirun, launchers, bad input --------------------------------------


def test_group_option_chooses_the_node_and_a_file_keeps_its_other_keys(tmp_path, capsys):
    assert load_config(None, ["domain=disk"]).domain.name == "disk"
    assert (
        load_config(None, ["rho=gaussian_bumps", "u=quadratic_form"]).rho.kind == "gaussian_bumps"
    )
    p = tmp_path / "c.yaml"
    p.write_text("domain: {name: unit_square, radius: 2.0}\nsolver: {energy: cvt}\n")
    cfg = load_config(p, ["domain=disk"])  # the command line wins over the file's choice
    assert (cfg.domain.name, cfg.domain.radius, cfg.solver.energy) == ("disk", 2.0, "cvt")
    assert load_config(p, ["domain.name=l_shape"]).domain.name == "l_shape"
    assert load_config(p).domain.name == "unit_square"
    from omegaconf import OmegaConf

    assert main(["config", "domain=disk", "mesh.n=99"]) == 0
    printed = OmegaConf.create(capsys.readouterr().out)
    assert (printed.domain.name, printed.mesh.n) == ("disk", 99) and "hydra" not in printed


@pytest.mark.parametrize(
    "args, named",
    [
        (["domain=circle"], ["domain", "circle", "l_shape"]),  # a group option
        (["-m", "mesh.n=range(1,"], ["mesh.n=range(1,"]),  # a malformed sweep
        (["-m", "mesh.n=1,,2"], ["mesh.n=1,,2"]),
        (["mesh.n=60,80"], ["mesh.n=60,80", "-m"]),  # a sweep without -m
        (["-m", "mesh.n=60,80", "hydra/launcher=nope"], ["launcher", "nope", "basic"]),
        (["-m", "mesh.n=60,80", "hydra/sweeper=nope"], ["sweeper", "nope", "basic"]),
        (["-m", "mesh.n=60,abc"], ["mesh.n"]),  # one bad job: none runs
        (["-m", "mesh.n=60,80", "hydra.sweep.nope=1"], ["hydra.sweep.nope"]),
        (["~mesh.n"], ["~mesh.n"]),
    ],
)
def test_bad_hydra_input_exits_2_naming_it(args, named, tmp_path, capsys):
    out = tmp_path / "x"
    code = main(["run", *args, f"output_dir={out}"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("config error:") and "Traceback" not in err
    for word in named:
        assert word in err, (word, err)
    assert not out.exists()


def test_sweep_dir_holds_a_folder_per_job_and_the_summary(tmp_path, capsys):
    root = tmp_path / "sweep"
    run = ["run", "-m", *SMALL, "output.figures=false", "mesh.seed=0,1"]
    assert main([*run, f"hydra.sweep.dir={root}"]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert f"2 runs (basic launcher); summary written to {root / 'summary.csv'}" in out
    jobs = sorted(p.name for p in root.iterdir() if p.is_dir())
    assert [j[:4] for j in jobs] == ["000-", "001-"] and "mesh.seed=1" in jobs[1]
    for j in jobs:  # today's files, and nothing of Hydra's in the job folders
        assert {p.name for p in (root / j).iterdir()} == RUN_FILES - {"initial.png", "mesh.png"}
        cfg = load_config(root / j / "config.yaml")
        assert cfg.output_dir == str(root / j)
    with open(root / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["run"], r["status"], r["mesh.seed"]) for r in rows] == [
        (jobs[0], "ok", "0"),
        (jobs[1], "ok", "1"),
    ]


def test_joblib_launcher_runs_jobs_in_two_workers(tmp_path, capsys):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    root = tmp_path / "sweep"
    code = main(
        [
            "run",
            "-m",
            "-q",
            *SMALL,
            "output.figures=false",
            "rho.value=1,-1",  # the second job fails in its worker: marked, the other goes on
            "hydra/launcher=joblib",
            "hydra.launcher.n_jobs=2",
            f"hydra.sweep.dir={root}",
        ]
    )
    err = capsys.readouterr().err
    assert code == 1, err
    with open(root / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["status"].split(":")[0] for r in rows] == ["ok", "failed"]
    assert "negative" in rows[1]["status"]
    assert rows[0]["iterations"] == "15" and (root / rows[0]["run"] / "mesh.vtu").is_file()


def test_compilation_cache_is_on_by_default_with_an_opt_out(tmp_path, monkeypatch):
    import jax

    from diffmesh._cli import compilation_cache_dir, enable_compilation_cache, trace_cache_path
    from diffmesh._trace_cache import enable_trace_cache, trace_cache_dir

    home = os.path.join(os.path.expanduser("~"), ".cache", "diffmesh", "jax")
    assert compilation_cache_dir({}) == home
    assert compilation_cache_dir({"JAX_COMPILATION_CACHE_DIR": "/j"}) == "/j"
    assert (
        compilation_cache_dir({"DIFFMESH_JAX_CACHE": "/d", "JAX_COMPILATION_CACHE_DIR": "/j"})
        == "/d"
    )
    for off in ("off", "0", "false"):
        assert compilation_cache_dir({"DIFFMESH_JAX_CACHE": off}) is None
    names = (
        "jax_compilation_cache_dir",
        "jax_enable_compilation_cache",
        "jax_persistent_cache_min_compile_time_secs",
    )
    before = {name: getattr(jax.config, name) for name in names}
    monkeypatch.setenv("DIFFMESH_JAX_CACHE", str(tmp_path))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "unused")
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.25")
    # the cache of traced programs sits in JAX's folder, with its own opt-out
    assert trace_cache_path("/j", {}) == os.path.join("/j", "diffmesh-traces")
    assert trace_cache_path("/j", {"DIFFMESH_TRACE_CACHE": "/t"}) == "/t"
    assert trace_cache_path("/j", {"DIFFMESH_TRACE_CACHE": "off"}) is None
    try:
        assert enable_compilation_cache() == str(tmp_path)
        assert jax.config.jax_compilation_cache_dir == str(tmp_path)
        assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path)  # for the workers
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.25
        assert trace_cache_dir() == tmp_path / "diffmesh-traces"
        monkeypatch.setenv("DIFFMESH_TRACE_CACHE", "off")
        enable_compilation_cache()
        assert trace_cache_dir() is None and jax.config.jax_compilation_cache_dir
        monkeypatch.setenv("DIFFMESH_TRACE_CACHE", str(tmp_path / "t"))
        monkeypatch.setenv("DIFFMESH_JAX_CACHE", "off")
        assert enable_compilation_cache() is None
        assert not jax.config.jax_enable_compilation_cache
        assert trace_cache_dir() is None  # off with JAX's
    finally:
        enable_trace_cache(None)
        for name, value in before.items():
            jax.config.update(name, value)
