"""Point location, nearest vertex and P1 interpolation (`_locate.py`) against scipy.

`locate` is checked against `scipy.spatial.Delaunay.find_simplex` on meshes that are
scipy's own triangulation of their points (so the triangle sets agree), and against the
domain on constrained meshes of non-convex domains; `nearest_vertex` against
`scipy.spatial.cKDTree` by distance (ties may pick different vertices). Every test on one
mesh uses the same number of queries, and the meshes have 2,000 or 1,936 vertices and
3,698 to 3,830 triangles: the searches pad them to the same sizes, so one compilation of
each serves every mesh here but the two-triangle one.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.spatial
from hypothesis import HealthCheck, given, settings, strategies as st

import diffmesh as dm
from diffmesh._mesh import point_segment_distance


N_QUERIES = 3000
EDGE_TOL = 1e-12
LATTICE = 44


def scipy_delaunay(points):
    """`scipy.spatial.Delaunay(points)` with its barycentric transforms filled in.

    scipy computes them on first use with LAPACK calls per triangle; with XLA's threads
    in the same process, OpenBLAS's threads made that take over a second for a hundred
    triangles on a 2-core machine. The closed-form inverse of the 2 x 2 matrices gives
    the same `transform` (to 2e-16 relative), so `find_simplex` is unchanged.
    """
    d = scipy.spatial.Delaunay(np.asarray(points, dtype=float))
    v = d.points[d.simplices]
    r = v[:, 2]
    a, b = v[:, 0] - r, v[:, 1] - r  # the columns of T, with T c = x - r
    det = a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]
    inv = np.stack([np.stack([b[:, 1], -b[:, 0]], 1), np.stack([-a[:, 1], a[:, 0]], 1)], 1)
    d._transform = np.concatenate([inv / det[:, None, None], r[:, None, :]], axis=1)
    return d


def scipy_mesh(points):
    """A `Mesh` whose triangles are scipy's Delaunay triangles of `points`."""
    points = np.asarray(points, dtype=float)
    return dm.Mesh.from_arrays(points, scipy_delaunay(points).simplices)


@functools.cache
def square_mesh(seed):
    return scipy_mesh(np.asarray(dm.initial_mesh(dm.unit_square(), 2000, seed=seed).points))


@functools.cache
def domain_mesh(name):
    domain = {"l_shape": dm.l_shape(), "square_with_hole": dm.square_with_hole()}[name]
    return domain, dm.initial_mesh(domain, 2000, seed=3)


def special_queries(mesh, rng, n):
    """`n` queries: uniform over a box around the mesh, its vertices, its edge midpoints
    and points at a third of its edges, far points, and NaN/inf rows."""
    pts = np.asarray(mesh.points)
    tri = np.asarray(mesh.triangles)
    e = mesh.edges()
    special = [
        pts[rng.choice(len(pts), 200, replace=False)],
        0.5 * (pts[e[:200, 0]] + pts[e[:200, 1]]),
        (pts[e[-200:, 0]] + 2 * pts[e[-200:, 1]]) / 3,
        pts[tri[:100]].mean(axis=1),
        np.array([[1e6, 1e6], [-1e9, 0.5], [0.5, -1e300], [np.nan, 0.5], [0.5, np.inf]]),
    ]
    special = np.concatenate(special)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.1 * (hi - lo)
    uniform = rng.uniform(lo - pad, hi + pad, (n - len(special), 2))
    return np.concatenate([uniform, special])


def numpy_barycentric(pts, tri, t, q):
    p = pts[tri[t]]
    a, b, c = p[:, 0], p[:, 1], p[:, 2]

    def cross(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    det = cross(b - a, c - a)
    return (
        np.stack([cross(b - q, c - q), cross(c - q, a - q), cross(a - q, b - q)], 1) / det[:, None]
    )


def boundary_distance(segments, q):
    """Distance from each query to the nearest segment (inf for a non-finite query)."""
    finite = np.isfinite(q).all(axis=1)
    out = np.full(len(q), np.inf)
    out[finite] = point_segment_distance(np.clip(q[finite], -1e6, 1e6), segments).min(axis=1)
    return out


def scipy_inside(points, q):
    """`find_simplex(q) >= 0`, by scipy's brute force (its walk takes up to a second on
    some queries, far ones especially); far queries, outside anyway, are left out."""
    near = np.isfinite(q).all(axis=1) & (np.abs(np.where(np.isfinite(q), q, 0)).max(axis=1) < 1e3)
    out = np.zeros(len(q), dtype=bool)
    out[near] = scipy_delaunay(points).find_simplex(q[near], bruteforce=True) >= 0
    return out


def mesh_boundary(mesh):
    b = mesh.boundary_edges()
    pts = np.asarray(mesh.points)
    return np.stack([pts[b[:, 0]], pts[b[:, 1]]], axis=1)


def check_locate(mesh, q, t, lam):
    """Every located query lies in its triangle with the returned coordinates; every
    other one is outside (NaN coordinates)."""
    pts = np.asarray(mesh.points)
    tri = np.asarray(mesh.triangles)
    t, lam = np.asarray(t), np.asarray(lam)
    assert t.shape == (len(q),) and lam.shape == (len(q), 3)
    found = t >= 0
    ref = numpy_barycentric(pts, tri, t[found], q[found])
    assert np.abs(lam[found] - ref).max() <= 1e-12
    assert lam[found].min() >= -1e-13
    assert np.abs(lam[found].sum(axis=1) - 1).max() <= 1e-13
    assert np.isnan(lam[~found]).all()
    return found


def check_nearest(mesh, q, nearest):
    pts = np.asarray(mesh.points)
    nearest = np.asarray(nearest)
    finite = np.isfinite(q).all(axis=1)
    assert (nearest[~finite] == -1).all() and (nearest[finite] >= 0).all()
    # beyond 1e100 every distance is rounding: compare the others
    usual = finite & (np.abs(np.where(finite[:, None], q, 0)).max(axis=1) < 1e100)
    d_ref, _ = scipy.spatial.cKDTree(pts).query(q[usual])
    d = np.linalg.norm(pts[nearest[usual]] - q[usual], axis=1)
    assert np.abs(d - d_ref).max() <= 1e-12 * max(1.0, np.abs(q[usual]).max())


def lattice_points(k):
    g = np.arange(k, dtype=float)
    return np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)


@pytest.mark.parametrize("seed", [0, 1])
def test_locate_and_nearest_match_scipy_on_a_delaunay_mesh(seed):
    mesh = square_mesh(seed)
    rng = np.random.default_rng(seed)
    q = special_queries(mesh, rng, N_QUERIES)
    t, lam = dm.locate(mesh, q)
    found = check_locate(mesh, q, t, lam)
    ref = scipy_inside(np.asarray(mesh.points), q)
    clear = boundary_distance(mesh_boundary(mesh), q) > EDGE_TOL
    assert np.array_equal(found[clear], ref[clear])
    # vertices, midpoints and thirds of edges, centroids are all inside the mesh
    n_special = 200 + 200 + 200 + 100
    assert found[-n_special - 5 : -5].all()
    assert not found[-5:].any()
    check_nearest(mesh, q, dm.nearest_vertex(mesh, q))


@pytest.mark.parametrize("name", ["l_shape", "square_with_hole"])
def test_non_convex_domains(name):
    domain, mesh = domain_mesh(name)
    rng = np.random.default_rng(5)
    q = special_queries(mesh, rng, N_QUERIES)
    t, lam = dm.locate(mesh, q)
    found = check_locate(mesh, q, t, lam)
    clear = np.isfinite(q).all(axis=1) & (boundary_distance(domain.segments(), q) > EDGE_TOL)
    assert np.array_equal(found[clear], domain.contains(q[clear]))
    if name == "square_with_hole":
        hole = rng.uniform(0.26, 0.74, (N_QUERIES, 2))  # inside the hole [0.25, 0.75]^2
        t_hole, lam_hole = dm.locate(mesh, hole)
        assert (np.asarray(t_hole) == -1).all() and np.isnan(np.asarray(lam_hole)).all()
        check_nearest(mesh, hole, dm.nearest_vertex(mesh, hole))
        check_nearest(mesh, q, dm.nearest_vertex(mesh, q))
    else:
        notch = rng.uniform(0.51, 0.99, (N_QUERIES, 2))  # the missing quadrant
        assert (np.asarray(dm.locate(mesh, notch)[0]) == -1).all()


def test_lattice_with_cocircular_points_and_queries_on_edges_and_vertices():
    # a 44 x 44 lattice: every square's four corners are cocircular, every cell centre
    # lies on a diagonal edge; the queries include every vertex, edge midpoint and cell
    # centre of a 16 x 16 corner of it
    pts = lattice_points(LATTICE)
    mesh = scipy_mesh(pts)
    half = np.arange(31, dtype=float) / 2
    on_lattice = np.stack(np.meshgrid(half, half), axis=-1).reshape(-1, 2)
    rng = np.random.default_rng(2)
    box = rng.uniform(-2, LATTICE + 1, (N_QUERIES - len(on_lattice), 2))
    q = np.concatenate([on_lattice, box])
    t, lam = dm.locate(mesh, q)
    found = check_locate(mesh, q, t, lam)
    assert found[: len(on_lattice)].all()
    clear = boundary_distance(mesh_boundary(mesh), q) > EDGE_TOL
    assert np.array_equal(found[clear], scipy_inside(pts, q)[clear])
    check_nearest(mesh, q, dm.nearest_vertex(mesh, q))


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), clustered=st.booleans())
def test_random_point_sets_match_scipy(seed, clustered):
    # the boundary of the lattice above and points strictly inside: every triangulation
    # has the lattice's triangle count
    k = LATTICE
    rng = np.random.default_rng(seed)
    lattice = lattice_points(k)
    rim = lattice[(lattice == 0).any(axis=1) | (lattice == k - 1).any(axis=1)]
    m = k * k - len(rim)
    if clustered:  # very unequal triangles: a dense blob and a sparse rest
        blob = 7 + 0.05 * rng.standard_normal((m - 40, 2))
        inner = np.concatenate([blob, rng.uniform(0.5, k - 1.5, (40, 2))])
    else:
        inner = rng.uniform(0.5, k - 1.5, (m, 2))
    pts = np.concatenate([rim, inner])
    mesh = scipy_mesh(pts)
    q = rng.uniform(-2, k + 1, (N_QUERIES, 2))
    q[:100] = pts[rng.choice(len(pts), 100, replace=False)]
    t, lam = dm.locate(mesh, q)
    found = check_locate(mesh, q, t, lam)
    assert found[:100].all()
    clear = boundary_distance(mesh_boundary(mesh), q) > EDGE_TOL
    assert np.array_equal(found[clear], scipy_inside(pts, q)[clear])
    check_nearest(mesh, q, dm.nearest_vertex(mesh, q))


# --------------------------------------------------------------------------------------
# Interpolation
# --------------------------------------------------------------------------------------

TWO = dm.Mesh.from_arrays(
    np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float), [[0, 1, 2], [0, 2, 3]]
)
TWO_VALUES = jnp.array([1.0, 2.0, 4.0, 8.0])
TWO_QUERIES = jnp.array([[0.75, 0.25], [0.25, 0.5], [2.0, 0.5], [0.5, 0.5]])


def test_interpolation_by_hand_and_its_gradient_is_the_barycentric_weights():
    out = np.asarray(dm.interpolate(TWO, TWO_VALUES, TWO_QUERIES))
    # (0.75, 0.25) = 0.25 p0 + 0.5 p1 + 0.25 p2; (0.25, 0.5) = 0.5 p0 + 0.25 p2 + 0.25 p3;
    # (0.5, 0.5) is on the shared diagonal: the mean of f(p0) and f(p2) either way
    assert out[0] == pytest.approx(0.25 * 1 + 0.5 * 2 + 0.25 * 4, abs=1e-15)
    assert out[1] == pytest.approx(0.5 * 1 + 0.25 * 4 + 0.25 * 8, abs=1e-15)
    assert np.isnan(out[2])
    assert out[3] == pytest.approx(2.5, abs=1e-15)
    t, lam = dm.locate(TWO, TWO_QUERIES)
    grads = jax.jacrev(lambda v: dm.interpolate(TWO, v, TWO_QUERIES))(TWO_VALUES)
    expected = np.zeros((4, 4))
    for i in (0, 1, 3):
        expected[i, np.asarray(TWO.triangles)[int(t[i])]] = np.asarray(lam[i])
    assert np.abs(np.asarray(grads) - expected).max() <= 1e-15


def test_interpolation_reproduces_affine_functions():
    mesh = square_mesh(0)
    pts = np.asarray(mesh.points)
    q = special_queries(mesh, np.random.default_rng(7), N_QUERIES)
    values = np.stack([2 + 3 * pts[:, 0] - 5 * pts[:, 1], -pts[:, 0] + 0.5 * pts[:, 1]], 1)
    out = np.asarray(dm.interpolate(mesh, values, q))
    scalar = np.asarray(dm.interpolate(mesh, values[:, 0], q))
    t = np.asarray(dm.locate(mesh, q)[0])
    inside = t >= 0
    exact = np.stack([2 + 3 * q[:, 0] - 5 * q[:, 1], -q[:, 0] + 0.5 * q[:, 1]], 1)
    assert out.shape == (N_QUERIES, 2) and scalar.shape == (N_QUERIES,)
    assert np.abs(out[inside] - exact[inside]).max() <= 1e-13
    assert np.allclose(scalar, out[:, 0], rtol=0, atol=1e-14, equal_nan=True)
    assert np.isnan(out[~inside]).all()


def test_interpolation_is_differentiable_in_the_points():
    # away from the shared edge the located triangles stay fixed for a small move, and
    # central differences agree (the query outside gives NaN, left out of the sum)
    q = TWO_QUERIES.at[3].set(jnp.array([0.6, 0.3]))

    def f(pts):
        return jnp.nansum(dm.interpolate(TWO.with_points(pts), TWO_VALUES, q) ** 2)

    pts = TWO.points
    g = np.asarray(jax.grad(f)(pts))
    h = 1e-6
    fd = np.zeros_like(g)
    for i in range(4):
        for d in range(2):
            e = jnp.zeros_like(pts).at[i, d].set(h)
            fd[i, d] = (f(pts + e) - f(pts - e)) / (2 * h)
    assert np.abs(g - fd).max() <= 1e-7
    assert np.abs(g).max() > 0.1


# --------------------------------------------------------------------------------------
# Bad input, compilation and batching
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(5,), (5, 3), (2, 5, 2), ()])
def test_queries_of_the_wrong_shape_are_refused(shape):
    bad = np.zeros(shape)
    for call in (
        lambda: dm.locate(TWO, bad),
        lambda: dm.nearest_vertex(TWO, bad),
        lambda: dm.interpolate(TWO, TWO_VALUES, bad),
    ):
        with pytest.raises(ValueError, match="`queries`"):
            call()


@pytest.mark.parametrize(
    "values", [np.zeros(3), np.zeros(5), np.zeros((4, 2, 2)), np.array([1.0, np.nan, 0, 0])]
)
def test_values_of_the_wrong_length_or_not_finite_are_refused(values):
    with pytest.raises(ValueError, match="`values`"):
        dm.interpolate(TWO, values, TWO_QUERIES)


def test_one_compilation_serves_new_points_and_queries_and_vmap_equals_a_loop():
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def batched(mesh, values, queries):
        t, lam = jax.vmap(lambda q: dm.locate(mesh, q))(queries)
        return t, lam, jax.vmap(lambda q: dm.interpolate(mesh, values, q))(queries)

    rng = np.random.default_rng(3)
    for step in range(3):  # new points (same connectivity), values and queries
        pts = np.asarray(TWO.points) + 0.05 * step * np.array([[0, 0], [0, 0], [1, 1], [0, 0]])
        mesh = TWO.with_points(pts)
        values = jnp.asarray(rng.random(4))
        queries = jnp.asarray(rng.uniform(-0.1, 1.1, (3, 4, 2)))
        t, lam, f = batched(mesh, values, queries)
        for b in range(3):
            t1, lam1 = dm.locate(mesh, queries[b])
            assert np.array_equal(np.asarray(t[b]), np.asarray(t1))
            assert np.allclose(np.asarray(lam[b]), np.asarray(lam1), equal_nan=True)
            ref = np.asarray(dm.interpolate(mesh, values, queries[b]))
            assert np.allclose(np.asarray(f[b]), ref, equal_nan=True)
