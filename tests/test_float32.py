"""float32 meshes end to end: every method and both energies run in the points' dtype,
keep a valid (exactly CCW) mesh, and reach the float64 run's energy to float32 accuracy.

Oracles: exact integer orientation and in-circle determinants of the returned float32
coordinates (tests/helpers.py), and the float64 run of the same method from the same
start. The flip predicates and the inversion count are evaluated in float64
(`diffmesh/_dtype.py`); the energies and the loop in float32.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_exact_delaunay, exact_orientations

import diffmesh as dm


SQ = dm.unit_square()
STEPS = 20

# CI: the fixed points of both energies and ODT's L-BFGS (the CVT L-BFGS run, 44 s, is
# slow: the safeguarded L-BFGS's float32 path is the same code for both energies)
FAST = [("odt", "odt-fixed-point"), ("odt", "lbfgs"), ("cvt", "cvt-lloyd")]
SLOW = [
    ("cvt", "lbfgs"),
    ("odt", "fixed-point"),
    ("odt", "bfgs"),
    ("odt", "nonlinear-cg"),
    ("odt", "gradient-descent"),
    ("cvt", "fixed-point"),
    ("cvt", "bfgs"),
    ("cvt", "nonlinear-cg"),
    ("cvt", "gradient-descent"),
]
CASES = FAST + [pytest.param(*c, marks=pytest.mark.slow) for c in SLOW]


def _start(seed=3, n=150, dtype=np.float32):
    m = dm.initial_mesh(SQ, n, seed=seed)
    return dm.Mesh.from_arrays(np.asarray(m.points, dtype), np.asarray(m.triangles))


def _energy64(name, mesh):
    """The float64 energy of a mesh's (float32) coordinates."""
    m = dm.Mesh.from_arrays(np.asarray(mesh.points, np.float64), np.asarray(mesh.triangles))
    e = dm.ODTEnergy() if name == "odt" else dm.CVTEnergy(domain=SQ)
    return float(e(m.points, m))


def _run(name, method, mesh, **kw):
    return dm.optimize(
        mesh, name, method, max_steps=STEPS, domain=SQ if name == "cvt" else None, **kw
    )


@pytest.mark.parametrize("name,method", CASES)
def test_float32_run_stays_float32_valid_and_descends(name, method):
    start = _start()
    sol = _run(name, method, start)
    assert sol.mesh.points.dtype == jnp.float32
    assert sol.history["energy"].dtype == np.float32
    assert sol.result != dm.Result.NONFINITE, sol.message
    assert sol.n_steps >= 5  # it did not stop at once on a rounding-level "convergence"
    assert (exact_orientations(np.asarray(sol.mesh.points), sol.mesh.triangles) > 0).all()
    e0, e1 = _energy64(name, start), _energy64(name, sol.mesh)
    assert e1 < 0.8 * e0  # 20 steps from a random start lower either energy by > 20%
    if name == "cvt":  # the CVT loop flips to Delaunay after every step
        assert_exact_delaunay(np.asarray(sol.mesh.points), sol.mesh.triangles, rtol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("name,method", FAST + SLOW)
def test_float32_run_matches_the_float64_run(name, method):
    # measured: the two runs' final energies agree to 1.1e-7 relative (float32's epsilon)
    # for every method at N = 200, two seeds; 1e-5 leaves room for one different
    # backtracking decision
    a = _run(name, method, _start(dtype=np.float64))
    b = _run(name, method, _start())
    ea, eb = _energy64(name, a.mesh), _energy64(name, b.mesh)
    assert abs(eb - ea) <= 1e-5 * ea
    assert abs(b.history["min_angle_deg"][-1] - a.history["min_angle_deg"][-1]) < 0.5


# 33 s (CI time): float32 CVT runs in CI in test_float32_run_stays_float32_valid_and_descends
@pytest.mark.slow
def test_float32_reference_path_and_interior_cvt():
    # the autodiff path (fast=False) and the interior-cells CVT (no domain) in float32
    start = _start(seed=5)
    a = dm.optimize(start, "odt", max_steps=10, fast=False)
    b = dm.optimize(start, "cvt", max_steps=10)
    for sol in (a, b):
        assert sol.mesh.points.dtype == jnp.float32
        assert sol.result != dm.Result.NONFINITE
        assert (exact_orientations(np.asarray(sol.mesh.points), sol.mesh.triangles) > 0).all()
        assert sol.history["energy"][-1] < sol.history["energy"][0]


def test_float32_energies_and_gradients_keep_the_dtype():
    m = _start(seed=7)
    rho = lambda x: 1.0 + x[..., 0] ** 2
    for e in (
        dm.ODTEnergy(),
        dm.ODTEnergy(u=jnp.array([[2.0, 0.5], [0.5, 1.0]]), rho=rho),
        dm.CVTEnergy(domain=SQ),
        dm.CVTEnergy(domain=SQ, algorithm="polygon"),
    ):
        value, grad, update = e.value_grad_update(m)
        assert value.dtype == grad.dtype == update.dtype == jnp.float32
        ref = dm.Mesh.from_arrays(np.asarray(m.points, np.float64), np.asarray(m.triangles))
        value64 = e(ref.points, ref)
        assert abs(float(value) - float(value64)) <= 1e-5 * abs(float(value64))
