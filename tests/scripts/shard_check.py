"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=4: the sharded mesh gives the
single-device results. Prints one JSON line (read by tests/test_shard.py)."""

import json

import jax
import jax.numpy as jnp
import numpy as np

import diffmesh as dm
from diffmesh import make_optimizer
from diffmesh._fast import odt_closed_form_fused


jax.config.update("jax_enable_x64", True)
assert len(jax.devices()) == 4, jax.devices()

# a mesh whose triangle count divides by 4
for n in range(300, 400):
    mesh = dm.initial_mesh(dm.unit_square(), n, kind="random", seed=3)
    if mesh.n_triangles % 4 == 0:
        break
mesh, _ = dm.flip_to_delaunay(mesh)
# the anisotropic Delaunay mesh (DT_H) of the same points: far from Euclidean Delaunay
moved, _ = dm.flip_to_delaunay(mesh, np.diag([1.0, 25.0]))
assert int(dm.count_inverted(moved)) == 0 and int(dm.count_illegal(moved)) > 0
sharded = dm.shard_mesh(mesh)
sharded_moved = dm.shard_mesh(moved)

odt = dm.ODTEnergy()
cvt = dm.CVTEnergy(domain=dm.unit_square())


@jax.jit
def work(m, mv):
    e_odt, g_odt = jax.value_and_grad(odt)(m.points, m)
    e_cvt, g_cvt = jax.value_and_grad(cvt)(m.points, m)
    bnd = jnp.any(m.neighbors < 0, axis=1)
    e_f, g_f, u_f = odt_closed_form_fused(m.points, m.triangles, bnd)
    one, n_one = dm.flip_pass(mv)
    full, n_full = dm.flip_to_delaunay(mv)
    return dict(
        e_odt=e_odt,
        g_odt=g_odt,
        e_cvt=e_cvt,
        g_cvt=g_cvt,
        e_f=e_f,
        g_f=g_f,
        u_f=u_f,
        tri_one=one.triangles,
        n_one=n_one,
        tri_full=full.triangles,
        n_full=n_full,
        areas=dm.triangle_areas(m),
    )


single = work(mesh, moved)
multi = work(sharded, sharded_moved)
opt = make_optimizer(moved, "odt", max_steps=5, domain=dm.unit_square(), rtol=1e-14)
solve = jax.jit(lambda m: (lambda s: (s.mesh, s.result, s.n_steps))(opt.solve(m)))
s_mesh, s_res, s_k = solve(moved)
m_mesh, m_res, m_k = solve(sharded_moved)


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


out = {
    "n_triangles": mesh.n_triangles,
    "input_split": str(sharded.triangles.sharding.spec),
    "devices_used": len(multi["areas"].sharding.device_set),
    "rel": {
        k: rel(multi[k], single[k])
        for k in ("e_odt", "g_odt", "e_cvt", "g_cvt", "e_f", "g_f", "u_f")
    },
    "flip_one_equal": bool(np.array_equal(multi["tri_one"], single["tri_one"])),
    "flip_full_equal": bool(np.array_equal(multi["tri_full"], single["tri_full"])),
    "flips": [
        int(single["n_one"]),
        int(multi["n_one"]),
        int(single["n_full"]),
        int(multi["n_full"]),
    ],
    "solve_points_rel": rel(m_mesh.points, s_mesh.points),
    "solve_triangles_equal": bool(np.array_equal(m_mesh.triangles, s_mesh.triangles)),
    "solve_steps": [int(s_k), int(m_k), int(s_res), int(m_res)],
}
odd = dm.initial_mesh(dm.unit_square(), 50, kind="random", seed=0)
while odd.n_triangles % 4 == 0:
    odd = dm.initial_mesh(dm.unit_square(), odd.n_points + 1, kind="random", seed=0)
try:
    dm.shard_mesh(odd)
    out["uneven_error"] = None
except ValueError as err:
    out["uneven_error"] = str(err)
print(json.dumps(out))
