"""Coarse-to-fine generation: the 1:4 split is a valid refinement, and `generate_mesh`
hits the vertex count and the quality it claims, on starts and domains it was not tuned
on.

Oracles: exact integer orientations (tests/helpers.py), Euler's counts for the split,
the domain's own area and boundary, and the independent hexagonal bounds on the energies
(5/(18 sqrt 3) for N E_CVT, 1/sqrt 3 for N_T Q_ODT), which no mesh can beat.
"""

import numpy as np
import pytest
from helpers import (
    GENERATE_CI,
    check_generated,
    exact_orientations,
    mesh_angles,
)

import diffmesh as dm


@pytest.mark.parametrize(
    "domain", [dm.unit_square(), dm.l_shape(), dm.square_with_hole()], ids=["square", "L", "hole"]
)
def test_split_uniform_is_a_valid_nested_refinement(domain):
    mesh = dm.initial_mesh(domain, 300, seed=11)
    fine = dm.split_uniform(mesh, domain)
    n, t, b = mesh.n_points, mesh.n_triangles, len(mesh.boundary_edges())
    e = (3 * t + b) // 2
    assert (fine.n_points, fine.n_triangles) == (n + e, 4 * t)
    assert len(fine.boundary_edges()) == 2 * b
    assert (exact_orientations(np.asarray(fine.points), fine.triangles) > 0).all()
    area = lambda m: float(np.sum(np.asarray(dm.triangle_areas(m))))  # noqa: E731
    assert area(fine) == pytest.approx(domain.area, rel=1e-12)
    # old vertices keep their place and number; children are similar to the parent
    assert np.array_equal(np.asarray(fine.points)[:n], np.asarray(mesh.points))
    parent = np.sort(mesh_angles(mesh), axis=1)
    child = np.sort(mesh_angles(fine)[:t], axis=1)  # first children: (a, m_ab, m_ca)
    assert np.allclose(child, parent, atol=1e-9)
    assert dm.check_mesh(fine) == []


def test_a_target_no_mesh_can_meet_is_reported_not_chased():
    """A domain corner of 16.7 degrees: every mesh has an angle <= 16.7 there (the
    corner's triangles split it), so the 30-degree target cannot be met; the result says
    which corner, after the iterations it was given (no loop that chases it)."""
    tri = dm.Polygon([[0.0, 0.0], [1.0, 0.0], [0.0, 0.3]])
    assert np.degrees(np.arctan2(0.3, 1.0)) == pytest.approx(tri.corner_angles().min())
    sol = dm.generate_mesh(tri, 200, coarse_steps=20, level_steps=5)
    q = sol.quality
    assert not q["met"] and "[1.0, 0.0]" in q["reason"] and "16.7 degrees" in q["reason"]
    assert q["min_angle_deg"] <= tri.corner_angles().min() + 1e-9
    assert sum(lv["n_steps"] for lv in sol.levels) <= 20


@pytest.mark.slow  # CI: tests/test_cli.py::test_multilevel_run_is_generate_mesh (the same run)
def test_generate_mesh_count_validity_and_quality():
    sq = dm.unit_square()
    kw = dict(GENERATE_CI)
    n = kw.pop("n")
    check_generated(dm.generate_mesh(sq, n, **kw), n, sq)


def test_generate_mesh_bad_input():
    sq = dm.unit_square()
    with pytest.raises(ValueError, match="`n`"):
        dm.generate_mesh(sq, 2)
    with pytest.raises(ValueError, match="`n`"):
        dm.generate_mesh(sq, 100.5)
    with pytest.raises(ValueError, match="`domain`"):
        dm.generate_mesh(np.eye(2), 100)
    with pytest.raises(ValueError, match="`energy`"):
        dm.generate_mesh(sq, 100, "laplace")
    with pytest.raises(ValueError, match="`rho`.*negative"):
        dm.generate_mesh(sq, 100, rho=lambda x: x[0] - 0.5)
    with pytest.raises(ValueError, match="`rho`.*not finite"):
        dm.generate_mesh(sq, 100, rho=lambda x: 1.0 / x[0])
    for bad in (0, -2):  # (a float or bool fails the type check of the annotation first)
        with pytest.raises(ValueError, match="`max_splits`"):
            dm.generate_mesh(sq, 100, max_splits=bad)


def test_unoptimised_levels_still_split_the_last_mesh():
    """`level_steps=0` with two groups of splits: the second group splits the first
    group's mesh (not the coarse one again), so the count is the predicted one."""
    from diffmesh._generate import _coarse_start, _counts_after, _levels

    sq = dm.unit_square()
    n, coarse = 2500, 150
    splits = _levels(n, coarse)
    assert splits == 2
    start, predicted = _coarse_start(sq, n, splits, 0)
    sol = dm.generate_mesh(sq, n, coarse=coarse, coarse_steps=1, level_steps=0, max_splits=1)
    assert len(sol.levels) == 1  # the coarse level only
    assert sol.mesh.n_points == predicted
    b = len(start.boundary_edges())
    assert predicted == _counts_after(start.n_points, start.n_triangles, b, 2)
    assert dm.check_mesh(sol.mesh) == []


def test_splits_are_grouped_into_few_optimised_levels():
    """`max_splits` bounds the 1:4 splits between two optimised levels; the groups cover
    every split, the larger first."""
    from diffmesh._generate import _levels, _split_groups

    assert _split_groups(0, 3) == []
    assert _split_groups(3, 3) == [3]
    assert _split_groups(4, 3) == [2, 2]
    assert _split_groups(5, 3) == [3, 2]
    assert _split_groups(7, 3) == [3, 2, 2]
    assert _split_groups(4, 1) == [1, 1, 1, 1]
    for s in range(12):
        for m in range(1, 5):
            g = _split_groups(s, m)
            assert sum(g) == s and all(1 <= k <= m for k in g) and g == sorted(g)[::-1]
            assert len(g) == -(-s // m)
    # from the default coarse size: one split to 1e4, three to 1e5 (one optimised level
    # after the coarse one), four to 1e6 (two)
    assert [_levels(n, 1500) for n in (10_000, 100_000, 10**6)] == [1, 3, 4]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 3])
def test_generate_mesh_with_a_density_grades_as_rho_to_the_half(seed):
    """With $\\rho = 1 + 15x$ the CVT vertex density is $\\propto \\rho^{1/2}$ (Gersho):
    the vertices left of x = 0.5 over those right of it are
    $\\int_0^{.5} \\rho^{1/2} / \\int_{.5}^1 \\rho^{1/2} = 0.606$ (boundary included), and in
    strips away from the boundary the counts follow the integral; the angles stay in
    [30, 120] degrees. Measured (seeds 1, 2; n = 1e4): 0.622, 0.635, strips within 5 %,
    min angle 37.8 and 37.6 degrees; from a uniform start the ratio was 0.928."""
    sq = dm.unit_square()
    sol = dm.generate_mesh(sq, 4000, rho=lambda x: 1.0 + 15.0 * x[0], coarse=250, seed=seed)
    m = sol.mesh
    p = np.asarray(m.points)
    assert abs(m.n_points - 4000) <= 0.02 * 4000
    assert (exact_orientations(p, m.triangles) > 0).all()
    assert int(dm.count_illegal(m)) == 0
    F = lambda x: (1 + 15 * x) ** 1.5  # noqa: E731  (2/45 of the antiderivative)
    ratio = (p[:, 0] < 0.5).sum() / (p[:, 0] >= 0.5).sum()
    assert ratio == pytest.approx((F(0.5) - F(0)) / (F(1) - F(0.5)), rel=0.08)
    edges = np.linspace(0.1, 0.9, 5)
    inner = (p[:, 1] > 0.1) & (p[:, 1] < 0.9)
    counts = np.histogram(p[inner, 0], edges)[0]
    want = np.diff(F(edges))
    assert np.allclose(counts / counts.sum(), want / want.sum(), rtol=0.08)
    ang = mesh_angles(m)
    assert ang.min() >= 30.0 and ang.max() <= 120.0


OTHER = [(d, s) for d in ("l_shape", "disk", "square_with_hole") for s in (1, 2)]


@pytest.mark.slow
@pytest.mark.parametrize("domain,seed", OTHER)
def test_generate_mesh_other_domains(domain, seed):
    dom = getattr(dm, domain)()
    sol = dm.generate_mesh(dom, 6000, coarse=1000, seed=seed)
    m = sol.mesh
    assert abs(m.n_points - 6000) <= 0.02 * 6000
    assert (exact_orientations(np.asarray(m.points), m.triangles) > 0).all()
    assert mesh_angles(m).min() >= 25.0
