"""Convex hull: Qhull agrees with the two trivial algorithms of seed 000."""

import numpy as np
import pytest

import diffmesh as dm


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("n", [3, 8, 25])
def test_all_methods_agree_on_random_points(n, seed):
    pts = np.random.default_rng(seed).normal(size=(n, 2))
    q = dm.convex_hull(pts)
    assert np.array_equal(q, dm.convex_hull(pts, "separation"))
    assert np.array_equal(q, dm.convex_hull(pts, "caratheodory"))


def test_collinear_points_on_hull_edges_are_not_vertices():
    g = np.arange(5.0)
    pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)  # exact integer grid
    for method in ("qhull", "separation", "caratheodory"):
        hull = dm.convex_hull(pts, method)
        assert sorted(map(tuple, pts[hull].tolist())) == [(0, 0), (0, 4), (4, 0), (4, 4)]


def test_hull_is_ccw_and_starts_lowest():
    pts = np.random.default_rng(9).random((40, 2))
    h = dm.convex_hull(pts)
    p = pts[h]
    e = np.roll(p, -1, 0) - p
    cross = e[:, 0] * np.roll(e, -1, 0)[:, 1] - e[:, 1] * np.roll(e, -1, 0)[:, 0]
    assert (cross > 0).all()
    assert h[0] == np.lexsort((pts[:, 1], pts[:, 0]))[0]


def test_hull_vertices_equal_mesh_boundary():
    pts = np.random.default_rng(1).random((100, 2))
    mesh = dm.delaunay(pts)
    assert set(dm.convex_hull(pts).tolist()) == set(mesh.boundary_edges()[:, 0].tolist())


def test_hull_bad_input():
    with pytest.raises(ValueError, match="method"):
        dm.convex_hull(np.random.default_rng(0).random((5, 2)), "gift-wrap")
    with pytest.raises(ValueError, match="duplicate"):
        dm.convex_hull(np.array([[0.0, 0], [1, 0], [0, 1], [0, 1]]))
    with pytest.raises(ValueError, match="collinear"):
        dm.convex_hull(np.array([[0.0, 0], [1, 1], [2, 2]]))
