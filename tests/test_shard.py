"""The sharded path equals the single-device path: triangles split over 4 host devices in
one process, and over 2 processes of 2 devices each (`jax.distributed` on 127.0.0.1).

XLA's device count is fixed when JAX starts, so the checks run in subprocesses with
`XLA_FLAGS=--xla_force_host_platform_device_count=...` (tests/scripts/shard_check.py,
tests/scripts/multiprocess_check.py; the computations they share are in
tests/scripts/shard_common.py). The meshes have a triangle count that is not a multiple
of 4, so `shard_mesh` pads them.
"""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import diffmesh as dm


pytestmark = pytest.mark.xdist_group("shard")  # one worker runs the subprocesses

SCRIPTS = Path(__file__).parent / "scripts"
ROOT = Path(__file__).resolve().parents[1]


def _env(n_devices: int) -> dict:
    # the suite's own XLA flags (its compile level, tests/conftest.py) stay in force
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n_devices}"
    env = dict(os.environ, XLA_FLAGS=flags.strip())
    # the scripts import this checkout's diffmesh, installed or not
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("shard")


@pytest.fixture(scope="module")
def report(folder):
    run = subprocess.run(
        [sys.executable, str(SCRIPTS / "shard_check.py"), str(folder)],
        env=_env(4),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def two_processes(report, folder):
    """The results of the two processes (`multiprocess_check.py`), each gathered to
    its host; both are ended if they outlive the deadline."""
    port = _free_port()
    outs = [folder / f"process_{i}.npz" for i in range(2)]
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                str(SCRIPTS / "multiprocess_check.py"),
                str(i),
                str(port),
                str(folder / "meshes.npz"),
                str(outs[i]),
            ],
            env=_env(2),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    deadline = time.monotonic() + 240
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=max(1.0, deadline - time.monotonic()))[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-3000:]
    return [dict(np.load(out)) for out in outs]


def test_mesh_is_split_over_four_devices(report):
    assert report["input_split"] == "P('triangles',)"
    assert report["devices_used"] == 4


def test_odd_triangle_count_is_padded_to_the_device_count(report):
    real, padded = report["n_triangles"]
    assert real % 4 and padded % 4 == 0 and 0 < padded - real < 4
    # the padding rows stay last, through the flips too; the padded mesh checks clean
    # and strips back to the input
    assert report["padding_last"]
    assert report["padded_check"] == []
    assert report["stripped_equal"]


def test_sharded_energy_and_gradient_equal_single_device(report):
    for key, err in report["rel"].items():
        assert err <= 1e-12, (key, err)


def test_sharded_flips_equal_single_device(report):
    assert report["flip_one_equal"] and report["flip_full_equal"]
    one_single, full_single, one_multi, full_multi = report["flips"]
    assert one_single == one_multi > 0
    assert full_single == full_multi >= one_single
    assert report["n_inverted"] == [0, 0]  # the padding counts as no inverted triangle


def test_sharded_optimize_equals_single_device(report):
    assert report["solve_triangles_equal"]
    assert report["solve_points_rel"] <= 1e-12
    assert report["solve_steps"] == [5, 5]


@pytest.mark.slow  # 25 s more in a subprocess; CI keeps the padding kernels check below
def test_cvt_energy_on_a_padded_sharded_mesh_equals_single_device():
    run = subprocess.run(
        [sys.executable, str(SCRIPTS / "shard_cvt_check.py")],
        env=_env(4),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["padded"] > 0
    assert out["rel_e"] <= 1e-12 and out["rel_g"] <= 1e-12, out


@pytest.mark.slow  # 50 s more in the subprocess; the kernels are checked below in CI
def test_cvt_lloyd_on_a_padded_mesh_equals_the_unpadded_run():
    mesh, _ = dm.flip_to_delaunay(dm.initial_mesh(dm.unit_square(), 200, kind="random", seed=2))
    padded = dm.pad_mesh(mesh, mesh.n_triangles + 3)
    # `improve_angles` runs on unpadded meshes only: the loops are compared
    opts = dict(domain=dm.unit_square(), max_steps=5, rtol=1e-15, improve_angles=0)
    s0 = dm.optimize(mesh, "cvt", "cvt-lloyd", **opts)
    s1 = dm.optimize(padded, "cvt", "cvt-lloyd", **opts)
    assert s0.n_steps == s1.n_steps == 5
    np.testing.assert_allclose(np.asarray(s1.mesh.points), np.asarray(s0.mesh.points), atol=1e-14)
    stripped = dm.strip_padding(s1.mesh)
    assert np.array_equal(np.asarray(stripped.triangles), np.asarray(s0.mesh.triangles))


@pytest.mark.parametrize(
    "domain_fn, algorithm",
    [
        (dm.unit_square, "fan"),
        pytest.param(dm.unit_square, "polygon", marks=pytest.mark.slow),
        pytest.param(dm.l_shape, "fan", marks=pytest.mark.slow),  # the polygon clip
    ],
    ids=["square-fan", "square-polygon", "L-fan"],
)
def test_cvt_kernels_ignore_padding_triangles(domain_fn, algorithm):
    """In this process (one device): `pad_mesh` rows change no CVT energy, gradient or
    Lloyd update, in the fan (convex and non-convex clip) and the polygon algorithm
    (`vertex_rings`). CI runs the fan on the square (about 35 s: the cases compile for
    two triangle counts each); the others are slow."""
    domain = domain_fn()
    mesh, _ = dm.flip_to_delaunay(dm.initial_mesh(domain, 90, kind="random", seed=5))
    padded = dm.pad_mesh(mesh, mesh.n_triangles + 3)
    assert padded.n_triangles == mesh.n_triangles + 3
    cvt = dm.CVTEnergy(domain=domain, algorithm=algorithm)
    e0, g0 = jax.value_and_grad(cvt)(mesh.points, mesh)
    e1, g1 = jax.value_and_grad(cvt)(padded.points, padded)
    assert np.isfinite(float(e1)) and np.all(np.isfinite(np.asarray(g1)))
    np.testing.assert_allclose(float(e1), float(e0), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g0), rtol=1e-11, atol=1e-15)
    np.testing.assert_allclose(
        np.asarray(cvt.update(padded)), np.asarray(cvt.update(mesh)), atol=1e-13
    )


def test_two_processes_equal_one_process_with_four_devices(two_processes, folder):
    ref = np.load(folder / "four_devices.npz")
    for i, got in enumerate(two_processes):
        for key in ref.files:
            a, b = got[key], ref[key]
            if a.dtype.kind == "f":
                err = np.abs(a - b).max() / max(np.abs(b).max(), 1e-300)
                assert err <= 1e-12, (i, key, err)
            else:
                assert np.array_equal(a, b), (i, key)


def test_two_processes_gather_the_whole_mesh(two_processes, folder):
    moved = np.load(folder / "meshes.npz")["moved.triangles"]
    for got in two_processes:
        assert got["check_mesh"].size == 0
        assert np.array_equal(got["stripped_triangles"], moved)


def test_unreachable_coordinator_is_a_clear_error_within_the_timeout():
    port = _free_port()  # nothing listens there
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match=f"coordinator at '127.0.0.1:{port}' within 1 s"):
        dm.initialize_distributed(f"127.0.0.1:{port}", 2, 1, timeout_s=1.0)
    assert time.monotonic() - t0 < 5.0
