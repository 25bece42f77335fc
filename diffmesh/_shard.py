"""Placing a mesh on several devices: triangles split across devices, vertices replicated.

Nothing in diffmesh is written per device. Every kernel is a `jax.jit` program over whole
arrays, so a mesh whose triangle arrays are sharded along the triangle axis
(`jax.sharding.NamedSharding`) is computed on all devices at once: XLA's SPMD partitioner
splits the per-triangle work, turns the scatters to the vertices into per-device partial
sums plus an all-reduce, and fetches the neighbour rows a flip needs from the device
that holds them. The same call with the same mesh on one device gives the same result up
to the order of floating-point sums (tested with four host devices, tests/test_shard.py).

**Padding.** JAX splits an axis only evenly, so `shard_mesh` first appends padding
triangles up to a multiple of the device count (`pad_mesh`; at most `n_devices - 1`).
The `Mesh` type has no field for this; a padding triangle is a row that no real triangle
can be, `(v, v, v)` (a real triangle never repeats a vertex: `Mesh.from_arrays` refuses
one and a flip never makes one), with `v` a boundary vertex, neighbours `-1` and every
edge constrained. So the pytree, the checkpoints and the files are unchanged, and:

- its area is 0, so the ODT energy (closed form and quadrature) and its autodiff
  gradient get exact zeros from it; the kernels that divide by the area (the fused ODT
  kernel, `odt_update`) take its circumcenter at `v` instead of 0/0;
- no flip picks it or flips into it: its edges are constrained and have no neighbour,
  and no real triangle has it as a neighbour;
- the inversion counts (`count_inverted`, the loop's `loop_metrics`), the min angle,
  `max_angle`, `mesh_quality`, `local_spacing` and `check_mesh` recognise it
  (`internal.is_padding`) and leave it out; `Mesh.edges()`, `boundary_edges()` and
  `constrained_edges()` do not list its degenerate edges;
- `v` is a boundary vertex, so code that reads `neighbors < 0` as "on the hull" (the CVT
  mesh-smoothing variant, the ODT boundary rule) learns nothing new.

- the CVT kernels: `fan_moments` takes its circumcenter at `v` too (its pieces are the
  point `v`: zero moments, never clipped), and `vertex_rings` leaves its corners out of
  every ring, so the CVT energy, its gradient and the Lloyd update equal the unpadded
  ones (the convex and non-convex clips and the polygon algorithm alike).

Per-triangle outputs (`triangle_areas`, `angles`, `radius_ratio`) have rows for the
padding.
`strip_padding(mesh)` removes it again and brings every array back to this host (for
writing files; `write_mesh` strips it by itself).

**Several processes** (`jax.distributed`, one process per host or GPU): every process
calls `shard_mesh` with the same host mesh; the global arrays are built with
`jax.make_array_from_callback`, each process filling only its own devices' shards.
Host-side code (`optimize`'s checks and reordering, `strip_padding`, `check_mesh`,
`Mesh.edges()`) gathers sharded arrays from all processes
(`multihost_utils.process_allgather`, a collective: every process runs the same code, as
JAX's multi-process model requires). `initialize_distributed` starts a process with a
clear error when the coordinator cannot be reached (README, "Several GPUs or hosts").
"""

from __future__ import annotations

import dataclasses
import os
import socket
import time

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from ._mesh import Mesh, host_array, pad_mesh


TRIANGLE_AXIS = "triangles"
"""Name of the device-mesh axis the triangle arrays are split along."""

_PER_TRIANGLE = ("triangles", "neighbors", "constrained")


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

    - `mesh`: the mesh, any triangle count: padding triangles that take part in nothing
      are appended up to a multiple of the device count (`pad_mesh`; the module's
      docstring lists what recognises them). In a multi-process program every process
      passes the same mesh.
    - `devices`: a sequence of devices (default `jax.devices()`, every process's).

    **Returns:** the placed `Mesh`; pass it to any diffmesh function (energies, flips,
    `Optimizer.solve`, `optimize`), which then runs on all the devices. Its triangle
    count is `mesh.n_triangles` rounded up to a multiple of the device count;
    `strip_padding` gives back the unpadded mesh on this host.
    """
    dmesh = device_mesh(devices)
    mesh = pad_mesh(mesh, dmesh.devices.size)
    split = NamedSharding(dmesh, PartitionSpec(TRIANGLE_AXIS))
    whole = NamedSharding(dmesh, PartitionSpec())

    def place(x, sharding):
        host = host_array(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return mesh.replace(
        **{
            f.name: place(getattr(mesh, f.name), split if f.name in _PER_TRIANGLE else whole)
            for f in dataclasses.fields(mesh)
        }
    )


def sharded_devices(mesh: Mesh) -> list | None:
    """The devices `mesh`'s triangles are split across (`shard_mesh`), or `None` for a
    mesh on one device."""
    sharding = getattr(mesh.triangles, "sharding", None)
    if isinstance(sharding, NamedSharding) and len(sharding.device_set) > 1:
        return list(sharding.mesh.devices.flat)
    return None


def initialize_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    timeout_s: float = 300.0,
    **kwargs,
) -> None:
    """`jax.distributed.initialize`, failing with a clear error when the coordinator
    cannot be reached.

    Without it, a process whose coordinator (process 0) never answers waits
    `initialization_timeout` seconds and is then ended by JAX's runtime (SIGABRT, with
    "DEADLINE_EXCEEDED ... RegisterTask" and the hint that "another task died"). Here a
    process other than 0 first tries to open a TCP connection to `coordinator_address`
    until `timeout_s` has passed, and raises `TimeoutError` naming the address when it
    never opens; the rest of the wait is passed to JAX. Process 0 starts the coordinator
    itself and waits up to `timeout_s` for the others; if some never come, JAX ends it
    as above.

    **Arguments:** as `jax.distributed.initialize`: `coordinator_address` (`"host:port"`
    of process 0; default `JAX_COORDINATOR_ADDRESS`), `num_processes`, `process_id`;
    left `None`, JAX detects them from the cluster (SLURM: `SLURM_STEP_NODELIST`,
    `SLURM_NTASKS`, `SLURM_PROCID`; no connection test then); `timeout_s` (JAX's
    `initialization_timeout`); other keywords go to JAX.

    **Raises:** `TimeoutError` for an unreachable coordinator; JAX's errors otherwise.
    """
    if not timeout_s > 0:
        raise ValueError(f"`timeout_s` must be positive, got {timeout_s!r}.")
    address = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS")
    deadline = time.monotonic() + timeout_s
    if address is not None and process_id not in (None, 0):
        _wait_for_coordinator(address, deadline, process_id, num_processes, timeout_s)
    jax.distributed.initialize(
        coordinator_address,
        num_processes,
        process_id,
        initialization_timeout=max(1, int(np.ceil(deadline - time.monotonic()))),
        **kwargs,
    )


def _wait_for_coordinator(address: str, deadline: float, process_id, num_processes, timeout_s):
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"`coordinator_address` must be 'host:port', got {address!r}.")
    host = host.strip("[]")
    last = None
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        try:
            with socket.create_connection((host, int(port)), timeout=min(2.0, left)):
                return
        except OSError as e:
            last = e
            time.sleep(min(0.25, max(0.0, deadline - time.monotonic())))
    of = "" if num_processes is None else f" of {num_processes}"
    raise TimeoutError(
        f"process {process_id}{of} could not reach the JAX coordinator at {address!r} "
        f"within {timeout_s:g} s ({type(last).__name__}: {last}): start process 0 there "
        "(it runs the coordinator), and check the address, the port and the firewall."
    )
