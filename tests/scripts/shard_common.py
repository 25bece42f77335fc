"""The mesh and the computations that tests/scripts/shard_check.py (one process, four
devices) and tests/scripts/multiprocess_check.py (two processes, two devices each) both
run, so that tests/test_shard.py can compare their results."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import diffmesh as dm
from diffmesh.internal import host_array, odt_closed_form_fused


def odd_meshes():
    """A Delaunay mesh whose triangle count is not a multiple of 4 (`shard_mesh` pads it
    over 4 devices) and the anisotropic Delaunay mesh (DT_H) of the same points, far from
    Euclidean Delaunay."""
    for n in range(300, 400):
        mesh = dm.initial_mesh(dm.unit_square(), n, kind="random", seed=3)
        if mesh.n_triangles % 4:
            break
    mesh, _ = dm.flip_to_delaunay(mesh)
    moved, _ = dm.flip_to_delaunay(mesh, np.diag([1.0, 25.0]))
    assert int(dm.count_inverted(moved)) == 0 and int(dm.count_illegal(moved)) > 0
    return mesh, moved


def save_meshes(path, **meshes):
    """Write meshes to one `.npz` (`load_meshes` reads them back)."""
    arrays = {
        f"{name}.{f.name}": np.asarray(getattr(m, f.name))
        for name, m in meshes.items()
        for f in dataclasses.fields(m)
    }
    np.savez(path, **arrays)


def load_meshes(path, *names):
    """The meshes `names` from a `save_meshes` file, in that order."""
    data = np.load(path)
    fields = [f.name for f in dataclasses.fields(dm.Mesh)]
    return [dm.Mesh(**{f: jnp.asarray(data[f"{name}.{f}"]) for f in fields}) for name in names]


ODT = dm.ODTEnergy()


@jax.jit
def odt_work(m, mv):
    """ODT energy and gradient (autodiff and the loop's fused kernel), flips to Delaunay
    and the metrics."""
    e_odt, g_odt = jax.value_and_grad(ODT)(m.points, m)
    bnd = jnp.any(m.neighbors < 0, axis=1)
    e_f, g_f, u_f = odt_closed_form_fused(m.points, m.triangles, bnd)
    full, n_full = dm.flip_to_delaunay(mv)
    return dict(
        e_odt=e_odt,
        g_odt=g_odt,
        e_f=e_f,
        g_f=g_f,
        u_f=u_f,
        tri_full=full.triangles,
        nbr_full=full.neighbors,
        n_full=n_full,
        min_angle=dm.min_angle(mv),
        n_inverted=dm.count_inverted(mv),
    )


def odt_solve(m):
    """Five ODT fixed-point steps by `dm.optimize` (its host loop, reordering, checks).
    Without the host warm start and `improve_angles`, which serve unsharded meshes only:
    the loop is compared."""
    sol = dm.optimize(
        m, "odt", max_steps=5, domain=dm.unit_square(), rtol=1e-14, improve_angles=0, warm_start=0
    )
    return dict(
        solve_points=sol.mesh.points,
        solve_triangles=sol.mesh.triangles,
        solve_energy=sol.history["energy"],
        solve_min_angle=sol.history["min_angle_deg"],
        solve_steps=np.int32(sol.n_steps),
        solve_result=np.int32(sol.result),
    )


def to_host(out):
    """Every value as a NumPy array (gathered from all processes where sharded)."""
    return {k: host_array(v) for k, v in out.items()}
