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
