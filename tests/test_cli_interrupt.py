"""Reliability of the `diffmesh` command: SIGINT and SIGTERM stop a run at a chunk
boundary with its partial results (exit 130, one line on stderr), sweeps mark interrupted
and failed jobs in `summary.csv`, and progress is printed as plain lines without a
terminal (with a `compiling…` phase).

The signal tests start `python -m diffmesh` as a program; they share one persistent JAX
compilation cache (the program's own, on by default, here in a temporary folder through
`DIFFMESH_JAX_CACHE`), so only the first pays the compilation.
"""

import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import diffmesh as dm
import diffmesh._cli as cli
from diffmesh._cli import main


# a run that does not end by itself for minutes. No tolerance alone keeps a run going (the
# relative-change test is floored at 4 ulps): 80 vertices converged after 137 iterations,
# 2.3 s with the compile, which ended the run before the first plain progress line (at
# most one per 5 s) whenever the compile took under 5 s. 3,000 vertices from the random
# start, no warm start, were still moving after 18,375 iterations and 120 s (measured)
LONG = [
    "mesh.n=3000",
    "solver.warm_start=0",
    "solver.max_steps=100000",
    "solver.rtol=1e-300",
    "solver.chunk=5",
    "output.figures=false",
]
SHORT = ["mesh.n=80", "solver.max_steps=15", "solver.rtol=1e-300", "solver.chunk=5"]
DEADLINE_S = 180.0
MESSAGE = re.compile(
    r"^interrupted by (SIGINT|SIGTERM) at iteration (\d+) of (\d+); partial results in (.+)$"
)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    e = dict(os.environ)
    e.pop("JAX_COMPILATION_CACHE_DIR", None)
    e["DIFFMESH_JAX_CACHE"] = str(tmp_path_factory.mktemp("jax-cache"))
    return e


class _Program:
    """`python -m diffmesh run ...` with stdout and stderr read by threads, line by line."""

    def __init__(self, args, cwd, env, new_session=False):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "diffmesh", "run", *args],
            cwd=cwd,
            env=env,
            start_new_session=new_session,  # a process group of its own (Ctrl-C's target)
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            encoding="utf-8",
        )
        self.out, self.err = [], []
        self.threads = [
            threading.Thread(target=self._read, args=(self.proc.stdout, self.out), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stderr, self.err), daemon=True),
        ]
        for t in self.threads:
            t.start()

    @staticmethod
    def _read(stream, lines):
        for line in stream:
            lines.append(line.rstrip("\n"))

    def wait_until(self, ready, what):
        t0 = time.monotonic()
        while not ready():
            if self.proc.poll() is not None:
                self.finish()
                pytest.fail(f"the run ended before {what}:\n" + "\n".join(self.err))
            if time.monotonic() - t0 > DEADLINE_S:
                self.proc.kill()
                self.finish()
                pytest.fail(f"no {what} after {DEADLINE_S} s:\n" + "\n".join(self.err))
            time.sleep(0.05)

    def finish(self) -> int:
        try:
            code = self.proc.wait(timeout=DEADLINE_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait()
        for t in self.threads:
            t.join(timeout=10)
        self.proc.stdout.close()
        self.proc.stderr.close()
        return code


def _check_partial_results(out, iterations, max_steps):
    """The folder of an interrupted run: whole files, consistent with each other."""
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no temporaries
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["result"] == "interrupted"
    assert metrics["iterations"] == iterations
    assert 0 < iterations < max_steps
    assert iterations % 5 == 0  # a chunk boundary
    with open(out / "history.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == iterations + 1
    assert int(rows[-1]["iteration"]) == iterations
    assert float(rows[-1]["energy"]) == pytest.approx(metrics["final_energy"], rel=1e-12)
    mesh = dm.read_mesh(out / "mesh.vtu")
    assert dm.check_mesh(mesh) == []
    assert int(dm.count_inverted(mesh)) == 0
    assert mesh.n_points == metrics["n_vertices"]
    assert metrics["final_energy"] == pytest.approx(float(dm.ODTEnergy().value(mesh)), rel=1e-9)
    assert metrics["min_angle_deg"] == pytest.approx(dm.mesh_quality(mesh)["min_angle_deg"])
    initial = dm.read_mesh(out / "initial.vtu")
    assert not np.allclose(np.asarray(initial.points), np.asarray(mesh.points))


def test_sigint_mid_run_writes_partial_results_and_exits_130(tmp_path, env):
    out = tmp_path / "run"
    p = _Program([*LONG, f"output_dir={out}"], tmp_path, env)
    # stderr is a pipe: plain progress lines, the first one a compiling line
    p.wait_until(lambda: any("iteration" in line for line in p.err), "progress line")
    p.proc.send_signal(signal.SIGINT)
    code = p.finish()
    err = "\n".join(p.err)
    assert code == 130, err
    assert "Traceback" not in err
    assert p.err[0].endswith("compiling…")
    progress = [line for line in p.err if "iteration" in line and "/100000" in line]
    assert progress and all(re.search(r"E \S+, min angle \S+°, \S+ s$", x) for x in progress)
    assert "(interrupted)" in progress[-1]
    said = [line for line in p.err if line.startswith("interrupted")]
    assert len(said) == 1 and said[0] == p.err[-1]
    m = MESSAGE.match(said[0])
    assert m and m.group(1) == "SIGINT" and m.group(3) == "100000"
    assert m.group(4) == str(out)
    _check_partial_results(out, int(m.group(2)), 100000)
    assert any("interrupted after" in line for line in p.out)  # the summary, on stdout
    # the program turned the persistent compilation cache on by itself
    assert any(Path(env["DIFFMESH_JAX_CACHE"]).iterdir())


def test_sigterm_early_in_the_run_writes_partial_results_quietly(tmp_path, env):
    out = tmp_path / "run"
    p = _Program(["-q", *LONG, f"output_dir={out}"], tmp_path, env)
    # initial.vtu is written just before the loop is compiled, with the handler installed
    p.wait_until(lambda: (out / "initial.vtu").exists(), "initial.vtu")
    p.proc.send_signal(signal.SIGTERM)
    code = p.finish()
    assert code == 130, "\n".join(p.err)
    assert p.out == []  # quiet
    assert len(p.err) == 1, p.err  # the one-line message, nothing else
    m = MESSAGE.match(p.err[0])
    assert m and m.group(1) == "SIGTERM"
    _check_partial_results(out, int(m.group(2)), 100000)


def test_plain_progress_lines_without_a_terminal(tmp_path, capsys, monkeypatch):
    run = ["run", *SHORT, "output.figures=false"]
    monkeypatch.setattr(cli, "_PLAIN_EVERY_S", 0.0)  # a line after every chunk
    assert main([*run, f"output_dir={tmp_path / 'a'}"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "odt default: compiling…"
    assert [re.search(r"iteration (\d+/\d+)", x).group(1) for x in err[1:]] == [
        "5/15",
        "10/15",
        "15/15",
    ]
    assert err[-1].startswith("odt default: iteration 15/15 (finished), E ")
    assert re.search(r", min angle \d+\.\d\d°, \d+\.\d s$", err[-1])

    monkeypatch.setattr(cli, "_PLAIN_EVERY_S", 1e9)  # only the compiling line and the last
    assert main([*run, f"output_dir={tmp_path / 'b'}"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and err[0].endswith("compiling…") and "(finished)" in err[1]

    monkeypatch.setattr(cli, "_PLAIN_EVERY_S", 0.0)
    assert main(["run", "-q", *run[1:], f"output_dir={tmp_path / 'c'}"]) == 0
    assert capsys.readouterr() == ("", "")  # quiet silences everything
    assert main([*run, "output.progress=false", f"output_dir={tmp_path / 'd'}"]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and "results written to" in captured.out


def test_sweep_marks_a_failed_job_and_runs_the_others(tmp_path, capsys):
    root = tmp_path / "sweep"
    code = main(
        [
            "run",
            "-m",
            "-q",
            *SHORT,
            "output.figures=false",
            # a negative density passes the config's type checks and fails at run time,
            # in the energy's input checks
            "rho.value=1,-1,2",
            f"output_dir={root}",
        ]
    )
    err = capsys.readouterr().err
    assert code == 1
    assert "Traceback" not in err
    with open(root / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["rho.value"] for r in rows] == ["1", "-1", "2"]
    assert [r["status"] for r in rows][::2] == ["ok", "ok"]
    failed = rows[1]["status"]
    assert failed.startswith("failed: ValueError: ") and "negative" in failed
    assert len(err.splitlines()) == 1  # one line for the failed job
    assert "failed: ValueError: " in err and "rho.value=-1" in err
    for r in (rows[0], rows[2]):
        assert r["result"] == "max_steps_reached" and r["iterations"] == "15"
        assert (root / r["run"] / "metrics.json").is_file()


def test_interrupt_stops_a_sweep_after_writing_its_summary(tmp_path, capsys, monkeypatch):
    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    call = cli._Progress.__call__
    raised = []

    def interrupt_in_second_job(self, event):
        # Ctrl-C while job 2 runs: after its first chunk
        if self.label.startswith("[2/") and event.phase == "running" and not raised:
            raised.append(event.iteration)
            signal.raise_signal(signal.SIGINT)
        call(self, event)

    monkeypatch.setattr(cli._Progress, "__call__", interrupt_in_second_job)
    root = tmp_path / "sweep"
    code = main(
        ["run", "-m", "-q", *SHORT, "output.figures=false", "mesh.seed=0,1,2", f"output_dir={root}"]
    )
    err = capsys.readouterr().err.splitlines()
    assert code == 130, err
    assert raised == [5]
    assert len(err) == 1 and "Traceback" not in err[0]
    assert err[0].startswith("interrupted by SIGINT at iteration 5 of 15 in run 2 of 3")
    assert str(root / "summary.csv") in err[0]
    with open(root / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["mesh.seed"], r["status"], r["result"]) for r in rows] == [
        ("0", "ok", "max_steps_reached"),
        ("1", "interrupted", "interrupted"),
    ]
    assert (
        rows[1]["iterations"] == "5"
    )  # the signal came in the report after iteration 5: it stops there
    assert sorted(p.name for p in root.iterdir() if p.is_dir()) == [r["run"] for r in rows]
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_second_signal_aborts_and_handlers_are_restored():
    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    with cli._Interrupts() as interrupts:
        assert not interrupts.stop()
        signal.raise_signal(signal.SIGTERM)
        assert interrupts.stop() and interrupts.requested == "SIGTERM"
        with pytest.raises(KeyboardInterrupt, match="SIGINT after SIGTERM"):
            signal.raise_signal(signal.SIGINT)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_keyboard_interrupt_outside_a_run_exits_130(capsys, monkeypatch):
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "load_config", interrupted)
    try:
        code = main(["run"])
    except KeyboardInterrupt:
        pytest.fail("KeyboardInterrupt escaped `main`")
    assert code == 130
    assert capsys.readouterr().err == "interrupted\n"


@pytest.mark.slow  # three processes compile the loop: about a minute on a busy 2-core machine
def test_ctrl_c_stops_a_joblib_multirun_and_starts_no_other_job(tmp_path, env):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    root = tmp_path / "sweep"
    args = [*LONG, "mesh.seed=0,1,2", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]
    p = _Program(["-m", *args, f"hydra.sweep.dir={root}"], tmp_path, env, new_session=True)

    def both_running():
        return all(any(f"[{k}/3]" in x and "iteration" in x for x in p.err) for k in (1, 2))

    p.wait_until(both_running, "progress of the two workers' jobs")
    os.killpg(p.proc.pid, signal.SIGINT)  # what Ctrl-C does: the command and its workers
    code = p.finish()
    assert code == 130, "\n".join(p.err)
    assert "Traceback" not in "\n".join(p.err)
    assert p.err[-1] == f"interrupted by SIGINT; summary of 3 runs in {root / 'summary.csv'}"
    with open(root / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["mesh.seed"], r["status"], r["result"]) for r in rows] == [
        ("0", "interrupted", "interrupted"),
        ("1", "interrupted", "interrupted"),
        ("2", "interrupted", "not started"),
    ]
    for r in rows[:2]:
        _check_partial_results(root / r["run"], int(r["iterations"]), 100000)
    assert sorted(x.name for x in root.iterdir()) == sorted(
        [rows[0]["run"], rows[1]["run"], "multirun.yaml", "summary.csv"]
    )  # no folder for the job that did not start, no stop marker left
