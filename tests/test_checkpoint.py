"""Checkpoints and resume: a run stopped at a checkpoint and resumed ends with the mesh,
history and result of a run never interrupted (bit for bit), after a warm start too;
a checkpoint of another run is refused; bad arguments are named; writes are atomic."""

import csv
import json
import os
import signal

import equinox as eqx
import numpy as np
import pytest

import diffmesh as dm
from diffmesh import _checkpoint, _cli as cli
from diffmesh._cli import main


STEPS = 20
EVERY = 4


@pytest.fixture(scope="module")
def mesh():
    return dm.initial_mesh(dm.unit_square(), 300, seed=0)


def stop_after(n_chunks):
    """A `stop` that ends the run after `n_chunks` chunks."""
    asked = []

    def stop():
        asked.append(None)
        return len(asked) >= n_chunks

    return stop


def assert_same_run(sol, ref):
    assert sol.n_steps == ref.n_steps and sol.result == ref.result
    assert np.array_equal(np.asarray(sol.mesh.points), np.asarray(ref.mesh.points))
    assert np.array_equal(np.asarray(sol.mesh.triangles), np.asarray(ref.mesh.triangles))
    assert np.array_equal(np.asarray(sol.mesh.vertex_kind), np.asarray(ref.mesh.vertex_kind))
    assert set(sol.history) == set(ref.history)
    for key in ref.history:
        assert np.array_equal(sol.history[key], ref.history[key]), key


def saved_k(path, mesh, *args, **kwargs):
    """The iteration count stored in the checkpoint at `path`."""
    opt = dm.make_optimizer(mesh, *args, max_steps=STEPS, **kwargs)
    carry = _checkpoint.restore(_checkpoint.load(path), eqx.filter_eval_shape(opt.init, mesh))
    return int(carry.k)


# the CVT L-BFGS resume (24 s) is slow; CI resumes the fixed point (the same carry code)
@pytest.mark.parametrize(
    "energy, method",
    [("odt", "odt-fixed-point"), pytest.param("cvt", "lbfgs", marks=pytest.mark.slow)],
)
def test_resumed_run_equals_the_uninterrupted_one(mesh, tmp_path, energy, method):
    ref = dm.optimize(mesh, energy, method, max_steps=STEPS)
    assert ref.n_steps == STEPS  # the stops below come before the end
    run = dict(max_steps=STEPS, checkpoint_every=EVERY, checkpoint_dir=tmp_path)
    first = dm.optimize(mesh, energy, method, stop=stop_after(2), **run)
    assert first.n_steps == 2 * EVERY
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.npz"]  # no temporary file
    assert saved_k(tmp_path / "checkpoint.npz", mesh, energy, method) == 2 * EVERY
    # the wall time a checkpoint records is the run's up to the save (not the save itself,
    # nor what came after), and a resumed run adds its own time to it
    w1 = _checkpoint.load(tmp_path / "checkpoint.npz").wall_time_s
    assert 0 < w1 <= first.wall_time_s
    # resumed, stopped again one chunk later, resumed again from the folder as a path
    second = dm.optimize(mesh, energy, method, stop=stop_after(1), resume=True, **run)
    assert second.n_steps == 3 * EVERY
    assert second.history["energy"].shape == (3 * EVERY + 1,)
    w2 = _checkpoint.load(tmp_path / "checkpoint.npz").wall_time_s
    assert w1 < w2 <= second.wall_time_s
    last = dm.optimize(mesh, energy, method, max_steps=STEPS, resume=tmp_path, chunk=7)
    assert_same_run(last, ref)
    assert last.wall_time_s > w2


def test_resume_after_a_warm_start_reads_it_from_the_checkpoint(mesh, tmp_path):
    # the warm start is the CVT L-BFGS run of the test above (compiled once)
    warm = dict(max_steps=STEPS, warm_start=STEPS)
    ref = dm.optimize(mesh, "odt", **warm)
    run = dict(warm, checkpoint_every=EVERY, checkpoint_dir=tmp_path)
    first = dm.optimize(mesh, "odt", stop=stop_after(1), **run)
    assert first.n_steps == EVERY
    resumed = dm.optimize(mesh, "odt", resume=True, **run)
    assert_same_run(resumed, ref)
    names = [s["stage"] for s in ref.stages]
    assert [s["stage"] for s in resumed.stages] == names
    assert names == ["lbfgs (cvt) warm start", "odt-fixed-point"]
    assert ref.stages[0]["n_steps"] <= STEPS and ref.n_steps <= STEPS
    assert resumed.stages[0] == first.stages[0]  # not run again: its record, times included
    for steps in (0, STEPS // 2):  # another warm start, or none
        with pytest.raises(ValueError, match="`resume`.*what differs: the warm start"):
            dm.optimize(mesh, "odt", max_steps=STEPS, warm_start=steps, resume=tmp_path)
    other = dm.initial_mesh(dm.unit_square(), 300, seed=1)
    with pytest.raises(ValueError, match="`resume`.*starting mesh"):
        dm.optimize(other, "odt", **warm, resume=tmp_path)


@pytest.fixture(scope="module")
def checkpoint(mesh, tmp_path_factory):
    """The folder of an ODT run's checkpoint after its first chunk."""
    folder = tmp_path_factory.mktemp("odt")
    dm.optimize(
        mesh,
        "odt",
        max_steps=STEPS,
        checkpoint_every=EVERY,
        checkpoint_dir=folder,
        stop=lambda: True,
    )
    return folder


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(max_steps=STEPS + 5), r"`max_steps` \(20 in the checkpoint, 25 here\)"),
        (dict(method="lbfgs"), "the method"),
        (dict(energy="cvt"), "the method"),
        (dict(rtol=1e-6), "the energy or the solver options"),
        (dict(flip="interval", flip_every=2), "the energy or the solver options"),
        (dict(reorder=False), "`reorder`"),
        (dict(mesh_seed=1), "the starting mesh"),
    ],
)
def test_a_checkpoint_of_another_run_is_refused(mesh, checkpoint, change, match):
    kwargs = {"energy": "odt", "max_steps": STEPS, **change}
    if kwargs.pop("mesh_seed", None):
        mesh = dm.initial_mesh(dm.unit_square(), 300, seed=1)
    with pytest.raises(
        ValueError, match="`resume`: the checkpoint .* different run; what differs: .*" + match
    ):
        dm.optimize(mesh, resume=checkpoint, **kwargs)


def test_bad_arguments_are_named(mesh, tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    afile = tmp_path / "afile"
    afile.write_text("")
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        (dict(checkpoint_every=0, checkpoint_dir=empty), "`checkpoint_every` must be"),
        (dict(checkpoint_every=True, checkpoint_dir=empty), "`checkpoint_every` must be"),
        (dict(checkpoint_every=4), "`checkpoint_every` needs `checkpoint_dir`"),
        (dict(checkpoint_dir=empty), "`checkpoint_dir` is given but `checkpoint_every`"),
        (dict(checkpoint_every=4, checkpoint_dir=afile), "`checkpoint_dir` .* not a folder"),
        (dict(checkpoint_every=4, checkpoint_dir=empty, chunk=3), "multiple of `chunk`"),
        (dict(resume=True), "`resume=True` reads `checkpoint_dir`"),
        (dict(resume=True, checkpoint_dir=empty), "`resume`: there is no checkpoint"),
        (dict(resume=empty / "none.npz"), "`resume`: there is no checkpoint"),
        (dict(resume=junk), "`resume`: .* is not a diffmesh checkpoint"),
    ]
    for kwargs, match in cases:
        with pytest.raises(ValueError, match=match):
            dm.optimize(mesh, "odt", max_steps=STEPS, **kwargs)
    # wrong types: the tests' runtime type checks refuse them first (TypeError)
    for kwargs, match in (
        (dict(checkpoint_every=2.5), "checkpoint_every"),
        (dict(resume=1), "resume"),
    ):
        with pytest.raises((ValueError, TypeError), match=match):
            dm.optimize(mesh, "odt", max_steps=STEPS, checkpoint_dir=empty, **kwargs)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "empty", "junk.npz"]
    assert not any(empty.iterdir())


def test_a_failed_write_leaves_the_last_checkpoint_whole(mesh, tmp_path, monkeypatch):
    run = dict(max_steps=STEPS, checkpoint_every=EVERY, checkpoint_dir=tmp_path)
    dm.optimize(mesh, "odt", stop=stop_after(1), **run)
    path = tmp_path / "checkpoint.npz"
    before = path.read_bytes()

    def crash(file, **arrays):
        with open(file, "wb") as f:
            f.write(b"PK\x03\x04 half a file")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", crash)
    with pytest.raises(OSError, match="disk full"):
        dm.optimize(mesh, "odt", resume=True, **run)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.npz"]
    assert saved_k(path, mesh, "odt") == EVERY


SMALL = ["mesh.n=300", f"solver.max_steps={STEPS}", "solver.chunk=2", "output.figures=false"]


def test_cli_checkpoints_and_resumes(tmp_path, capsys, monkeypatch):
    call = cli._Progress.__call__

    def interrupt(self, event):
        if event.phase == "running" and event.iteration == 2 * EVERY:
            signal.raise_signal(signal.SIGINT)
        call(self, event)

    monkeypatch.setattr(cli._Progress, "__call__", interrupt)
    out, ref = tmp_path / "run", tmp_path / "ref"
    args = ["run", "-q", *SMALL, f"output.checkpoint_every={EVERY}", f"output_dir={out}"]
    assert main(args) == 130
    err = capsys.readouterr().err
    assert f"output_dir={out} output.resume=true" in err
    assert json.loads((out / "metrics.json").read_text())["iterations"] == 2 * EVERY
    monkeypatch.undo()
    assert main([*args, "output.resume=true"]) == 0
    assert main(["run", "-q", *SMALL, f"output_dir={ref}"]) == 0
    metrics = [json.loads((d / "metrics.json").read_text()) for d in (out, ref)]
    for m in metrics:
        m.pop("wall_time_s"), m.pop("compile_time_s")
    assert metrics[0] == metrics[1] and metrics[0]["iterations"] == STEPS
    assert (out / "history.csv").read_text() == (ref / "history.csv").read_text()
    a, b = (dm.read_mesh(d / "mesh.vtu") for d in (out, ref))
    assert np.array_equal(np.asarray(a.points), np.asarray(b.points))
    # a folder without a checkpoint, a bad checkpoint_every: exit 2 naming them
    assert main(["run", "-q", *SMALL, f"output_dir={ref}", "output.resume=true"]) == 2
    assert "output.resume=true" in capsys.readouterr().err
    assert main(["run", "-q", *SMALL, "output.checkpoint_every=3"]) == 2
    assert "output.checkpoint_every" in capsys.readouterr().err
    with open(out / "history.csv") as f:
        assert len(list(csv.DictReader(f))) == STEPS + 1
    assert os.path.isfile(out / "checkpoint.npz")
