"""The sharded path (triangles split over 4 host devices) equals the single-device path.

XLA's device count is fixed when JAX starts, so the check runs in a subprocess with
`XLA_FLAGS=--xla_force_host_platform_device_count=4` (tests/scripts/shard_check.py).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest


pytestmark = pytest.mark.xdist_group("shard")  # one worker runs the 4-device subprocess


@pytest.fixture(scope="module")
def report():
    script = Path(__file__).parent / "scripts" / "shard_check.py"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    run = subprocess.run(
        [sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_mesh_is_split_over_four_devices(report):
    assert report["input_split"] == "P('triangles',)"
    assert report["devices_used"] == 4


def test_sharded_energy_and_gradient_equal_single_device(report):
    for key, err in report["rel"].items():
        assert err <= 1e-12, (key, err)


def test_sharded_flips_equal_single_device(report):
    assert report["flip_one_equal"] and report["flip_full_equal"]
    one_single, one_multi, full_single, full_multi = report["flips"]
    assert one_single == one_multi > 0
    assert full_single == full_multi >= one_single


def test_sharded_solve_equals_single_device(report):
    assert report["solve_triangles_equal"]
    assert report["solve_points_rel"] <= 1e-12
    assert report["solve_steps"][0] == report["solve_steps"][1]


def test_uneven_split_is_refused_with_the_counts(report):
    msg = report["uneven_error"]
    assert msg is not None and "not a multiple of the 4 devices" in msg
