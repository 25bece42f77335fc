"""`SolverOptions.relaxation`: the fixed-point methods' over-relaxed first trial.

Oracles: the energy's own fixed-point map (`update`, checked against Monte Carlo
centroids in test_energy.py) for the step, the energy after every step for the
acceptance, and the unrelaxed run for the fallback.
"""

import numpy as np
import pytest

import diffmesh as dm
from diffmesh._options import OptionError


SQ = dm.unit_square()
PLAIN = dict(domain=SQ, improve_angles=0, rebalance_boundary=False)


def test_the_first_step_is_the_over_relaxed_centroid_map():
    mesh = dm.initial_mesh(SQ, 300, kind="jittered", seed=11)
    energy = dm.CVTEnergy(domain=SQ)
    target = np.array(energy.update(mesh))
    p0 = np.asarray(mesh.points)
    inner = np.asarray(mesh.vertex_kind) == dm.VertexKind.INTERIOR
    # the boundary is held: its vertices stay, the interior ones take the relaxed map
    target[~inner] = p0[~inner]
    for omega in (1.0, 1.5):
        sol = dm.optimize(
            mesh, energy, "cvt-lloyd", max_steps=1, boundary="fixed", relaxation=omega, **PLAIN
        )
        assert sol.history["step_size"][-1] == pytest.approx(omega)
        np.testing.assert_allclose(
            np.asarray(sol.mesh.points), p0 + omega * (target - p0), rtol=0, atol=1e-13
        )


@pytest.mark.parametrize("method", ["cvt-lloyd", "odt-fixed-point"])
def test_relaxed_runs_never_raise_the_energy(method):
    """From a random start a long over-relaxed step is often rejected: the energy still
    never rises, every mesh stays valid, and the run ends lower than the unrelaxed one
    after the same number of steps (measured at N = 1e4, issue 12's start, 300 steps:
    Lloyd N E 0.16529 at 1.5 and 0.16519 at 1.8 against 0.16564 at 1)."""
    energy = "cvt" if method == "cvt-lloyd" else "odt"
    start = dm.initial_mesh(SQ, 400, kind="random", seed=12)
    run = (
        dict(max_steps=40, warm_start=0, **PLAIN)
        if energy == "odt"
        else dict(max_steps=40, **PLAIN)
    )
    plain = dm.optimize(start, energy, method, relaxation=1.0, **run)
    fast = dm.optimize(start, energy, method, relaxation=1.8, **run)
    e = np.asarray(fast.history["energy"])
    assert np.all(np.diff(e) <= 1e-14 * np.abs(e[:-1]))
    assert (fast.history["n_inverted"] == 0).all()
    assert dm.check_mesh(fast.mesh) == []
    steps = np.asarray(fast.history["step_size"])[1:]
    assert steps.max() > 1.0  # some over-relaxed steps were accepted
    assert e[-1] < plain.history["energy"][-1]


def test_relaxation_is_checked():
    for bad in (0.5, 2.0, float("nan")):
        with pytest.raises(OptionError, match="relaxation"):
            dm.SolverOptions(relaxation=bad)
    with pytest.raises(TypeError, match="relaxation"):
        dm.SolverOptions(relaxation="fast")


def test_defaults_relax_lloyd_and_cvt_cg_only():
    """`relaxation=None`: 1.8 for Lloyd and CVT nonlinear-CG (whose steps are mostly
    Lloyd's), 1 for L-BFGS and the ODT fixed point."""
    start = dm.initial_mesh(SQ, 300, kind="random", seed=13)
    run = dict(max_steps=12, **PLAIN)
    lloyd = dm.optimize(start, "cvt", "cvt-lloyd", **run)
    cg = dm.optimize(start, "cvt", "nonlinear-cg", **run)
    assert np.asarray(lloyd.history["step_size"]).max() == pytest.approx(1.8)
    assert np.asarray(cg.history["step_size"]).max() == pytest.approx(1.8)
    for energy, method in (("cvt", "lbfgs"), ("odt", "odt-fixed-point")):
        sol = (
            dm.optimize(start, energy, method, warm_start=0, **run)
            if energy == "odt"
            else (dm.optimize(start, energy, method, **run))
        )
        assert np.asarray(sol.history["step_size"]).max() <= 1.0
