"""Placing a mesh on several devices: triangles split across devices, vertices replicated.

Nothing in diffmesh is written per device. Every kernel is a `jax.jit` program over whole
arrays, so a mesh whose triangle arrays are sharded along the triangle axis
(`jax.sharding.NamedSharding`) is computed on all devices at once: XLA's SPMD partitioner
splits the per-triangle work, turns the scatters to the vertices into per-device partial
sums plus an all-reduce, and fetches the neighbour rows a flip needs from the device
that holds them. The same call with the same mesh on one device gives the same result up
to the order of floating-point sums (tested with four host devices, tests/test_shard.py).

On one machine with several GPUs, `shard_mesh(mesh)` uses them all. Across hosts, call
`jax.distributed.initialize()` on every host first; `jax.devices()` then lists all of
them and the same code runs (benchmarks/README.md, "Devices").
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from ._mesh import Mesh


TRIANGLE_AXIS = "triangles"
"""Name of the device-mesh axis the triangle arrays are split along."""


def device_mesh(devices=None) -> jax.sharding.Mesh:
    """A one-dimensional device mesh (axis `TRIANGLE_AXIS`) over `devices` (default: all)."""
    devices = jax.devices() if devices is None else list(devices)
    if len(devices) == 0:
        raise ValueError("`devices` is empty.")
    return jax.sharding.Mesh(np.array(devices), (TRIANGLE_AXIS,))


def shard_mesh(mesh: Mesh, devices=None) -> Mesh:
    """The same `Mesh` with `triangles`, `neighbors` and `constrained` split across
    `devices` along the triangle axis and every per-vertex array replicated.

    **Arguments:**

    - `mesh`: the mesh; its triangle count must be a multiple of the number of devices
      (JAX shards evenly).
    - `devices`: a sequence of devices (default `jax.devices()`).

    **Returns:** the placed `Mesh`; pass it to any diffmesh function (energies, flips,
    `Optimizer.solve`), which then runs on all the devices.

    **Raises:** `ValueError` when the triangle count does not divide evenly.
    """
    dmesh = device_mesh(devices)
    n_dev = dmesh.devices.size
    if mesh.n_triangles % n_dev:
        raise ValueError(
            f"`mesh` has {mesh.n_triangles} triangles, not a multiple of the {n_dev} devices "
            "it is to be split across; pass `devices=` with a number of devices that "
            "divides it."
        )
    split = NamedSharding(dmesh, PartitionSpec(TRIANGLE_AXIS))
    whole = NamedSharding(dmesh, PartitionSpec())
    per_triangle = ("triangles", "neighbors", "constrained")
    return mesh.replace(
        **{
            f.name: jax.device_put(
                getattr(mesh, f.name), split if f.name in per_triangle else whole
            )
            for f in dataclasses.fields(mesh)
        }
    )
