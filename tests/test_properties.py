"""Hypothesis property tests on random point sets: DT by lifting, then scrambled + flips."""

import numpy as np
from helpers import empty_circle_violations, scramble, tri_set
from hypothesis import HealthCheck, given, settings, strategies as st

import diffmesh as dm


def _points(kind, n, seed):
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        return rng.random((n, 2))
    if kind == "normal":
        return rng.normal(size=(n, 2)) * [1.0, 0.1]
    if kind == "clustered":
        c = rng.random((3, 2))
        return c[rng.integers(3, size=n)] + 0.02 * rng.normal(size=(n, 2))
    k = int(np.ceil(np.sqrt(n)))  # exactly cocircular grid points, then a few extra
    g = np.stack(np.meshgrid(np.arange(k), np.arange(k)), -1).reshape(-1, 2) / k
    return np.vstack([g, rng.random((max(0, n - k * k), 2))])[: max(n, 4)]


def _hull_area(points):
    h = points[dm.convex_hull(points)]
    x, y = h[:, 0], h[:, 1]
    return 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)


@settings(
    max_examples=10,  # each example compiles for its own triangle count (about 2 s)
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)
@given(
    kind=st.sampled_from(["uniform", "normal", "clustered", "grid"]),
    n=st.sampled_from([8, 16, 32]),
    seed=st.integers(0, 2**31 - 1),
    n_scramble=st.integers(0, 200),
)
def test_flipped_triangulation_properties(kind, n, seed, n_scramble):
    pts = _points(kind, n, seed)
    dt = dm.delaunay(pts, merge_duplicates=True)
    pts = np.asarray(dt.points)
    start = dm.Mesh.from_arrays(pts, scramble(dt, n_scramble, seed))
    out, flips = dm.flip_to_delaunay(start)
    assert dm.check_mesh(out, reference=start) == []
    tri = np.asarray(out.triangles)
    V, T = pts.shape[0], tri.shape[0]
    E = out.edges().shape[0]
    assert V - E + T == 1  # Euler, for a triangulated disk
    area = np.asarray(dm.triangle_areas(out))
    assert (area > 0).all()  # all CCW
    assert np.sum(area) == np.float64(_hull_area(pts)) or np.isclose(
        np.sum(area), _hull_area(pts), rtol=1e-12
    )
    assert empty_circle_violations(pts, tri) == 0
    assert int(flips) <= V * (V - 1) // 2
    if kind != "grid":  # in general position the DT is unique
        assert tri_set(tri) == tri_set(dt.triangles)
