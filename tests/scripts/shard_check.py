"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=4: the sharded mesh gives the
single-device results. Prints one JSON line (read by tests/test_shard.py). With a folder
as argument, also saves there the meshes (`meshes.npz`) and the four-device results of
`shard_common` (`four_devices.npz`), which tests/scripts/multiprocess_check.py must
reproduce with two processes.

The checks use a mesh whose triangle count is not a multiple of 4 (`shard_mesh` pads
it); the CVT energy on it is tests/scripts/shard_cvt_check.py (slow).
"""

import json
import sys
from pathlib import Path

import jax
import numpy as np
from shard_common import odd_meshes, odt_solve, odt_work, save_meshes, to_host

import diffmesh as dm
from diffmesh.internal import is_padding


jax.config.update("jax_enable_x64", True)
assert len(jax.devices()) == 4, jax.devices()


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


# -- ODT, flips, optimize: an odd triangle count, padded ------------------------------------
mesh, moved = odd_meshes()
T = mesh.n_triangles
sharded, sharded_moved = dm.shard_mesh(mesh), dm.shard_mesh(moved)
single = to_host(odt_work(mesh, moved) | odt_solve(moved))
multi_dev = odt_work(sharded, sharded_moved)
multi = to_host(multi_dev | odt_solve(sharded_moved))
if len(sys.argv) > 1:
    save_meshes(Path(sys.argv[1]) / "meshes.npz", mesh=mesh, moved=moved)
    np.savez(Path(sys.argv[1]) / "four_devices.npz", **multi)


@jax.jit
def more_work(m, mv):
    """One flip pass and the ODT update (not in the two-process check)."""
    one, n_one = dm.flip_pass(mv)
    return dict(tri_one=one.triangles, n_one=n_one, u_odt=dm.ODTEnergy().update(m))


single |= to_host(more_work(mesh, moved))
multi |= to_host(more_work(sharded, sharded_moved))

pad_rows = multi["tri_full"][T:]
out = {
    "n_triangles": [T, sharded.n_triangles],
    "input_split": str(sharded.triangles.sharding.spec),
    "devices_used": len(multi_dev["tri_full"].sharding.device_set),
    "padding_last": bool(
        is_padding(pad_rows).all() and not is_padding(multi["tri_full"][:T]).any()
    ),
    "padded_check": dm.check_mesh(sharded_moved),
    "stripped_equal": bool(
        np.array_equal(np.asarray(dm.strip_padding(sharded_moved).triangles), moved.triangles)
    ),
    "rel": {
        k: rel(multi[k], single[k])
        for k in ("e_odt", "g_odt", "e_f", "g_f", "u_f", "u_odt", "min_angle", "solve_energy")
    },
    "flip_one_equal": bool(np.array_equal(multi["tri_one"][:T], single["tri_one"])),
    "flip_full_equal": bool(
        np.array_equal(multi["tri_full"][:T], single["tri_full"])
        and np.array_equal(multi["nbr_full"][:T], single["nbr_full"])
    ),
    "flips": [int(single[k]) for k in ("n_one", "n_full")]
    + [int(multi[k]) for k in ("n_one", "n_full")],
    "n_inverted": [int(single["n_inverted"]), int(multi["n_inverted"])],
    "solve_points_rel": rel(multi["solve_points"], single["solve_points"]),
    "solve_triangles_equal": bool(
        np.array_equal(multi["solve_triangles"][:T], single["solve_triangles"])
        and is_padding(multi["solve_triangles"][T:]).all()
    ),
    "solve_steps": [int(single["solve_steps"]), int(multi["solve_steps"])],
}

print(json.dumps(out))
