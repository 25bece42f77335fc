"""Delaunay by the lifting map: agreement with scipy, DT_f, DT_H, bad input."""

import numpy as np
import pytest
import scipy.spatial
from helpers import empty_circle_violations, tri_set

import diffmesh as dm


@pytest.mark.parametrize("n", [3, 10, 100, 2000])
@pytest.mark.parametrize("seed", [0, 1])
def test_matches_scipy_delaunay(n, seed):
    pts = np.random.default_rng(seed).normal(size=(n, 2)) * [3.0, 0.5] + [100.0, -7.0]
    mesh = dm.delaunay(pts)
    assert dm.check_mesh(mesh) == []
    assert tri_set(mesh.triangles) == tri_set(scipy.spatial.Delaunay(pts).simplices)
    assert int(dm.count_illegal(mesh)) == 0


def test_empty_circle_property():
    pts = np.random.default_rng(2).random((300, 2))
    mesh = dm.delaunay(pts)
    assert empty_circle_violations(pts, mesh.triangles) == 0


def test_cocircular_grid_gives_a_valid_delaunay_triangulation():
    g = np.linspace(0, 1, 7)
    pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    mesh = dm.delaunay(pts)
    assert dm.check_mesh(mesh) == []
    assert mesh.n_triangles == 2 * 36
    assert empty_circle_violations(pts, mesh.triangles) == 0


def test_dt_h_is_dt_of_the_mapped_points():
    # x^T H x = |L^T x|^2, so DT_H(P) = DT(P L) with H = L L^T  (seed 002, Theorem 2.4)
    H = np.array([[4.0, 1.0], [1.0, 0.5]])
    L = np.linalg.cholesky(H)
    pts = np.random.default_rng(3).random((200, 2))
    dth = dm.delaunay(pts, lift=H)
    assert tri_set(dth.triangles) == tri_set(scipy.spatial.Delaunay(pts @ L).simplices)


def test_stretched_metric_gives_long_thin_elements():
    pts = np.random.default_rng(4).random((400, 2))
    iso = dm.delaunay(pts)
    aniso = dm.delaunay(pts, lift=np.diag([1.0, 1e-3]))
    e_iso = _edge_directions(iso)
    e_an = _edge_directions(aniso)
    # in DT_H with a tiny y-eigenvalue the edges run mostly along y
    assert np.mean(np.abs(e_an[:, 1])) > np.mean(np.abs(e_iso[:, 1])) + 0.15
    assert float(dm.min_angle(aniso)) < float(dm.min_angle(iso))


def _edge_directions(mesh):
    e = mesh.edges()
    p = np.asarray(mesh.points)
    d = p[e[:, 1]] - p[e[:, 0]]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_dt_f_for_convex_callable_is_lower_hull():
    import jax.numpy as jnp

    pts = np.random.default_rng(5).uniform(-5, 5, (150, 2))
    f = dm.ExpSquaredNorm(10.0)
    mesh = dm.delaunay(pts, lift=f)
    g = dm.delaunay(pts, lift=lambda x: jnp.exp(jnp.sum(x * x) / 10.0))
    assert tri_set(mesh.triangles) == tri_set(g.triangles)
    assert int(dm.count_illegal(mesh, f)) == 0
    assert tri_set(mesh.triangles) != tri_set(dm.delaunay(pts).triangles)


@pytest.mark.parametrize(
    "points, match",
    [
        (np.array([[0.0, 0.0], [1.0, np.nan], [0.0, 1.0]]), "NaN"),
        (np.array([[0.0, 0.0], [1.0, 1.0]]), "at least 3"),
        (np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]), "collinear"),
        (np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0]]), "coincide.*merge"),
        (np.zeros((5, 3)), "shape"),
        (np.array([["a", "b"], ["c", "d"], ["e", "f"]]), "numeric"),
    ],
)
def test_bad_points(points, match):
    with pytest.raises(ValueError, match=match):
        dm.delaunay(points)


def test_merge_duplicates_when_asked():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
    mesh = dm.delaunay(pts, merge_duplicates=True)
    assert mesh.n_points == 4
    near = pts + np.array([[0, 0], [0, 0], [0, 0], [1e-12, 0], [0, 0]])
    assert dm.delaunay(near, merge_duplicates=True, duplicate_tol=1e-9).n_points == 4
