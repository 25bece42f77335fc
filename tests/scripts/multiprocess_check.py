"""One process of a two-process JAX program on 127.0.0.1 (tests/test_shard.py).

    XLA_FLAGS=--xla_force_host_platform_device_count=2 \\
        python multiprocess_check.py PROCESS_ID PORT MESHES.npz OUT.npz

Each of the two processes has two CPU devices; both shard the same meshes (written by
shard_check.py) over the four global devices (`shard_mesh` pads them: their triangle
count is not a multiple of 4), run the computations of `shard_common` and save the
results gathered to the host in OUT.npz, to be compared with the one-process,
four-device run of shard_check.py.
"""

import sys
import time

import jax
import numpy as np

import diffmesh as dm


process_id, port, meshes, path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
t0 = time.perf_counter()
# a short heartbeat: if the other process dies, JAX ends this one within 30 s
dm.initialize_distributed(
    f"127.0.0.1:{port}", 2, process_id, timeout_s=60, heartbeat_timeout_seconds=30
)
jax.config.update("jax_enable_x64", True)
assert jax.process_count() == 2 and jax.device_count() == 4, jax.devices()
assert jax.local_device_count() == 2, jax.local_devices()

from shard_common import load_meshes, odt_solve, odt_work, to_host  # noqa: E402


mesh, moved = load_meshes(meshes, "mesh", "moved")
sharded, sharded_moved = dm.shard_mesh(mesh), dm.shard_mesh(moved)
assert not sharded.triangles.is_fully_addressable
out = odt_work(sharded, sharded_moved)
out = to_host(out | odt_solve(sharded_moved))
out["stripped_triangles"] = np.asarray(dm.strip_padding(sharded_moved).triangles)
out["check_mesh"] = np.asarray(dm.check_mesh(sharded_moved), dtype=str)
out["wall_s"] = np.float64(time.perf_counter() - t0)
np.savez(path, **out)
jax.distributed.shutdown()
