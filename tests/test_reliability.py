"""Issue 13's small bugs: NumPy or non-traceable callables, non-strictly-convex u."""

import jax.numpy as jnp
import numpy as np
import pytest

import diffmesh as dm


def test_numpy_density_gets_a_clear_message():
    with pytest.raises(ValueError, match="`rho` must be written with jax.numpy"):
        dm.ODTEnergy(rho=lambda x: 1.0 + np.exp(-np.sum(np.asarray(x) ** 2)))
    with pytest.raises(ValueError, match="`rho` must be written with jax.numpy"):
        dm.CVTEnergy(rho=lambda x: 1.0 + np.exp(np.asarray(x)[0]))
    with pytest.raises(ValueError, match="`u` must be written with jax.numpy"):
        dm.ODTEnergy(u=lambda x: float(np.asarray(x) @ np.asarray(x)))
    with pytest.raises(ValueError, match="`rho` uses Python control flow"):
        dm.ODTEnergy(rho=lambda x: 1.0 if x[0] > 0 else 2.0)
    with pytest.raises(ValueError, match="`rho` must return a scalar"):
        dm.ODTEnergy(rho=lambda x: x)
    dm.ODTEnergy(rho=lambda x: 1.0 + jnp.exp(-jnp.sum(x**2)))  # jax.numpy: fine


def test_linear_u_is_refused_but_isolated_flat_points_are_not():
    mesh = dm.initial_mesh(dm.unit_square(), 200, seed=2)
    with pytest.raises(ValueError, match="not strictly convex"):
        dm.ODTEnergy(u=lambda x: x[0] + 2.0 * x[1]).validate(mesh)
    with pytest.raises(ValueError, match="not strictly convex"):
        dm.optimize(mesh, dm.ODTEnergy(u=lambda x: x[0] ** 2), max_steps=2)
    # x^4 + y^4 is strictly convex with a singular Hessian only at the origin (a corner)
    dm.ODTEnergy(u=lambda x: x[0] ** 4 + x[1] ** 4).validate(mesh)


def _square_with_hole_mesh():
    return dm.initial_mesh(dm.square_with_hole(), 300, seed=3)


def test_overlapping_triangles_that_share_no_vertex_are_refused():
    two = np.array([[0, 0], [1, 0], [0, 1], [0.2, 0.2], [1.2, 0.2], [0.2, 1.2]], float)
    with pytest.raises(ValueError, match="overlap: boundary edges .* cross"):
        dm.Mesh.from_arrays(two, [[0, 1, 2], [3, 4, 5]])
    hexagon = np.stack([np.cos(np.arange(6) * np.pi / 3), np.sin(np.arange(6) * np.pi / 3)], 1)
    with pytest.raises(ValueError, match="overlap"):  # the star of David: no vertex inside
        dm.Mesh.from_arrays(hexagon, [[0, 2, 4], [1, 3, 5]])
    nested = np.array([[0, 0], [4, 0], [0, 4], [0.5, 0.5], [1, 0.5], [0.5, 1]], float)
    with pytest.raises(ValueError, match="inside another component"):
        dm.Mesh.from_arrays(nested, [[0, 1, 2], [3, 4, 5]])
    # check_mesh sees the same on a Mesh built around the constructor's checks
    good = dm.Mesh.from_arrays(nested[:3], [[0, 1, 2]])
    bad = dm.Mesh.from_arrays(nested[3:], [[0, 1, 2]])
    # (the plain constructor does no validation)
    merged = good.replace(
        points=jnp.concatenate([good.points, bad.points]),
        triangles=jnp.concatenate([good.triangles, bad.triangles + 3]),
        neighbors=jnp.concatenate(
            [good.neighbors, jnp.where(bad.neighbors >= 0, bad.neighbors + 1, -1)]
        ),
        constrained=jnp.concatenate([good.constrained, bad.constrained]),
        vertex_kind=jnp.concatenate([good.vertex_kind, bad.vertex_kind]),
        vertex_segment=jnp.concatenate([good.vertex_segment, -jnp.ones(3, jnp.int32)]),
    )
    assert any("inside another component" in m for m in dm.check_mesh(merged))


def test_separate_components_and_a_component_in_a_hole_are_accepted():
    far = np.array([[0, 0], [1, 0], [0, 1], [3, 3], [4, 3], [3, 4]], float)
    assert dm.Mesh.from_arrays(far, [[0, 1, 2], [3, 4, 5]]).n_triangles == 2
    m = _square_with_hole_mesh()
    island = np.array([[0.45, 0.45], [0.55, 0.45], [0.5, 0.55]])  # inside the hole
    pts = np.concatenate([np.asarray(m.points), island])
    tris = np.concatenate([np.asarray(m.triangles), [[m.n_points, m.n_points + 1, m.n_points + 2]]])
    both = dm.Mesh.from_arrays(pts, tris)
    assert dm.check_mesh(both) == []


def test_host_checks_skip_cleanly_under_jit_and_vmap():
    import equinox as eqx
    import jax

    mesh = dm.initial_mesh(dm.unit_square(), 120, seed=6)
    for energy in (dm.ODTEnergy(), dm.CVTEnergy(domain=dm.unit_square())):

        def checked_value(m, energy=energy):
            energy.validate(m)  # skipped on tracers: no TracerArrayConversionError
            return energy.for_mesh(m).value(m)

        expected = float(energy.for_mesh(mesh).value(mesh))
        assert float(eqx.filter_jit(checked_value)(mesh)) == pytest.approx(expected, rel=1e-12)
        batch = jax.tree.map(lambda x: jnp.stack([x, x]), mesh)
        vals = eqx.filter_vmap(checked_value)(batch)
        assert np.allclose(np.asarray(vals), expected, rtol=1e-12)
    # on concrete input the checks still run
    flat = dm.Mesh.from_arrays(np.asarray(mesh.points), np.asarray(mesh.triangles))
    with pytest.raises(ValueError, match="not strictly convex"):
        dm.ODTEnergy(u=lambda x: x[0]).validate(flat)
