"""Implicit differentiation of the optimised points (`dm.optimized_points`) against
finite differences of independent re-runs, entry by entry: a parameter of the convex
function `u` of the ODT energy, and the density of the CVT energy.

The connectivity is frozen in `optimized_points`; the re-runs use `flip="never"` (ODT) or
check that the connectivity did not change (CVT), so both differentiate the same map.
"""

import jax
import numpy as np
import pytest
from helpers import tri_set

import diffmesh as dm
from diffmesh import VertexKind as K


TIGHT = dict(max_steps=400, rtol=1e-16, gtol=1e-14, fix_boundary=True)


def _compare(jac, fd, *, rel, n_largest=8):
    """Every entry to `rel` of the largest, and the `n_largest` entries each to `rel`."""
    jac, fd = np.asarray(jac).ravel(), np.asarray(fd).ravel()
    scale = np.abs(jac).max()
    assert np.abs(jac - fd).max() <= rel * scale
    top = np.argsort(-np.abs(jac))[:n_largest]
    assert np.abs(jac[top]).min() > 0.5 * scale  # several genuinely large entries
    np.testing.assert_allclose(jac[top], fd[top], rtol=rel)


def test_jacobian_in_a_u_parameter_matches_rerun_differences():
    """u(x) = exp(|x|^2 / s): its Hessian varies over the square, so the optimal points
    depend on s. Finite differences of the whole `optimize` loop (L-BFGS in diffmesh's
    loop, not the BFGS + implicit adjoint of `optimized_points`)."""
    mesh = dm.initial_mesh(dm.unit_square(), 60, kind="jittered", seed=0)
    s0, h = 0.7, 1e-3

    def energy(s):
        return dm.ODTEnergy(u=dm.ExpSquaredNorm(s))

    p0 = dm.optimized_points(mesh, energy(s0))
    jac = np.asarray(jax.jacrev(lambda s: dm.optimized_points(mesh, energy(s)))(s0))
    free = np.asarray(mesh.vertex_kind) == K.INTERIOR
    assert jac.shape == (mesh.n_points, 2)
    assert np.array_equal(jac[~free], np.zeros_like(jac[~free]))  # boundary held fixed
    assert np.abs(jac).max() > 1e-2

    def rerun(s):
        sol = dm.optimize(mesh, energy(s), "lbfgs", flip="never", **TIGHT)
        assert tri_set(sol.mesh.triangles) == tri_set(mesh.triangles)
        return np.asarray(sol.mesh.points)

    plus, minus = rerun(s0 + h), rerun(s0 - h)
    # the re-runs bracket the implicit solve's own minimiser (O(h^2) apart)
    assert np.abs(0.5 * (plus + minus) - np.asarray(p0)).max() < 1e-5
    # measured: max |jac - fd| = 1.3e-4 of the largest entry
    _compare(jac, (plus - minus) / (2 * h), rel=2e-3)


@pytest.mark.slow
def test_jacobian_for_the_cvt_density_matches_rerun_differences():
    """CVT with a Gaussian bump of amplitude a. The step h = 1e-2 is deliberately large:
    `optimized_points`' forward solve stops ~1e-7 short of the optimum, so smaller steps
    are dominated by that error (measured: 6e-4 at h = 1e-2, 1.4e-2 at h = 1e-3)."""
    domain = dm.unit_square()
    mesh0 = dm.initial_mesh(domain, 60, kind="jittered", seed=0)
    a0, h = 3.0, 1e-2

    def energy(a):
        return dm.CVTEnergy(rho=dm.GaussianBumps([[0.4, 0.6]], [0.25], [a]), domain=domain)

    final = dm.optimize(mesh0, energy(a0), "lbfgs", domain=domain, **TIGHT).mesh
    jac = np.asarray(jax.jacrev(lambda a: dm.optimized_points(final, energy(a)))(a0))
    assert np.abs(jac).max() > 1e-3

    def rerun(a):
        sol = dm.optimize(final, energy(a), "lbfgs", domain=domain, **TIGHT)
        assert tri_set(sol.mesh.triangles) == tri_set(final.triangles)
        return np.asarray(sol.mesh.points)

    _compare(jac, (rerun(a0 + h) - rerun(a0 - h)) / (2 * h), rel=5e-3)
