"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=4: the CVT energy and its
gradient on the padded, sharded mesh of tests/scripts/shard_check.py (made Delaunay) equal
the single-device values. Prints one JSON line (read by tests/test_shard.py). Apart from
shard_check.py: it compiles the CVT gradient twice (about 25 s), and CI keeps
`test_cvt_kernels_ignore_padding_triangles` (padding, one device)."""

import json

import jax
import numpy as np
from shard_common import odd_meshes

import diffmesh as dm


jax.config.update("jax_enable_x64", True)
assert len(jax.devices()) == 4, jax.devices()

_, moved = odd_meshes()
mesh, _ = dm.flip_to_delaunay(moved)
sharded = dm.shard_mesh(mesh)
cvt = dm.CVTEnergy(domain=dm.unit_square())
work = jax.jit(lambda m: jax.value_and_grad(cvt)(m.points, m))
(e1, g1), (e4, g4) = work(mesh), work(sharded)
assert len(g4.sharding.device_set) == 4
g1, g4 = np.asarray(g1), np.asarray(g4)
print(
    json.dumps(
        {
            "rel_e": float(abs(float(e4) - float(e1)) / abs(float(e1))),
            "rel_g": float(np.abs(g4 - g1).max() / np.abs(g1).max()),
            "padded": int(sharded.n_triangles - mesh.n_triangles),
        }
    )
)
