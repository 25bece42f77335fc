"""Issue 12 (mesh quality): the Lloyd warm start takes the ODT methods out of the fixed
point's poor minima, on starts it was not tuned on.

Oracle: the same start and the same iteration budget without the warm start, and the
equilateral bound 1/sqrt(3) on N_T Q_ODT, which no mesh beats.
"""

import numpy as np
import pytest
from helpers import exact_orientations

import diffmesh as dm


EQUILATERAL_ODT = 1 / np.sqrt(3)


def _ntq(mesh):
    return mesh.n_triangles * float(dm.ODTEnergy()(mesh.points, mesh))


# 56 s (CI time): the warm start's plumbing and its default rule run in CI
# (tests/test_robust.py::test_default_warm_start_only_for_isotropic_odt)
@pytest.mark.slow
def test_lloyd_warm_start_beats_the_plain_odt_fixed_point():
    sq = dm.unit_square()
    start = dm.initial_mesh(sq, 1200, seed=23)
    plain = dm.optimize(start, "odt", max_steps=150, warm_start=0)
    warm = dm.optimize(
        start, "odt", max_steps=30, warm_start=120, warm_start_method="cvt-lloyd", domain=sq
    )
    assert [s["stage"] for s in warm.stages] == ["cvt-lloyd (cvt) warm start", "odt-fixed-point"]
    assert warm.stages[0]["n_steps"] == 120 or warm.stages[0]["result"] != "max_steps_reached"
    q_plain, q_warm = _ntq(plain.mesh), _ntq(warm.mesh)
    assert EQUILATERAL_ODT < q_warm < q_plain - 0.01
    # the boundary stays where it was (ODT's default rule, kept by the warm start)
    b = np.asarray(start.vertex_kind) > 0
    assert np.array_equal(np.asarray(warm.mesh.points)[b], np.asarray(start.points)[b])
    assert (exact_orientations(np.asarray(warm.mesh.points), warm.mesh.triangles) > 0).all()
    assert warm.history["min_angle_deg"][-1] >= 30.0


def test_warm_start_is_for_odt_only():
    mesh = dm.initial_mesh(dm.unit_square(), 100, seed=0)
    with pytest.raises(ValueError, match="`warm_start` applies to the ODT energy"):
        dm.optimize(mesh, "cvt", warm_start=5, domain=dm.unit_square())
    with pytest.raises(ValueError, match="`warm_start` must be an integer >= 0"):
        dm.optimize(mesh, "odt", warm_start=-1)


def test_small_odt_meshes_get_the_host_lloyd_warm_start():
    """Below `WARM_START_MIN_POINTS` the default warm start is Lloyd on the host: nothing
    compiled, the boundary held, and the ODT energy ends lower than without it (oracle:
    the same start and method budget, `warm_start=0`)."""
    sq = dm.unit_square()
    start = dm.initial_mesh(sq, 700, kind="random", seed=31)
    opts = dict(domain=sq, max_steps=60, improve_angles=0)
    plain = dm.optimize(start, "odt", warm_start=0, **opts)
    warm = dm.optimize(start, "odt", **opts)
    assert [s["stage"] for s in warm.stages] == ["host-lloyd (cvt) warm start", "odt-fixed-point"]
    first = warm.stages[0]
    assert first["compile_time_s"] == 0.0
    assert first["n_steps"] == 30 or first["result"] == "successful"
    assert EQUILATERAL_ODT < _ntq(warm.mesh) < _ntq(plain.mesh) - 0.005
    # the warm start holds the boundary (the method's trace targets then place it)
    from diffmesh._solve import _host_lloyd_warm_start

    lloyd, record = _host_lloyd_warm_start(start, "odt", None, sq, 30)
    b = np.asarray(start.vertex_kind) != dm.VertexKind.INTERIOR
    assert np.array_equal(np.asarray(lloyd.points)[b], np.asarray(start.points)[b])
    assert record["n_steps"] == first["n_steps"]
    cvt = dm.CVTEnergy(domain=sq)
    assert float(cvt(lloyd.points, lloyd)) < float(cvt(start.points, start))
    assert (exact_orientations(np.asarray(warm.mesh.points), warm.mesh.triangles) > 0).all()
    # where it does not apply it is refused by name, and the default falls back to none
    bump = dm.GaussianBumps([[0.5, 0.5]], [0.2], [3.0])
    with pytest.raises(ValueError, match="warm_start_method"):
        dm.optimize(start, "odt", rho=bump, warm_start=5, warm_start_method="host-lloyd", **opts)
    dense = dm.optimize(start, "odt", rho=bump, max_steps=3, domain=sq, improve_angles=0)
    # (the bump grades the boundary: `rebalance_boundary` runs, the warm start does not)
    assert [s["stage"] for s in dense.stages] == ["rebalance_boundary", "odt-fixed-point"]
