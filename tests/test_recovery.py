"""Gradient recovery, formula (3.1) of seed 002 (`dm.recover_gradient`).

Oracles, each independent of the implementation's scatter of area gradients:

- a regular hexagon worked by hand: there (3.1) reads
  $\\frac{1}{2|\\Omega|}\\sum_j n_j (f_j + f_{j+1})$, $n_j$ the outer unit normal of ring
  edge $j$ (length 1), because $\\nabla_{x_0}|\\tau_j| = -\\frac12 n_j$;
- the ODT energy's autodiff gradient, by the identity (Lemma 3.4 differentiated at an
  interior vertex) $\\text{recovered}_i = \\nabla f(x_i) - 3\\nabla_{x_i}E / |\\Omega_i|$
  for $E = $ `ODTEnergy(u=f)` $= \\int_\\Omega (f_I - f)$ with an exact quadrature;
- the divergence theorem on the star: (3.1) is $\\frac{1}{|\\Omega_i|}\\oint_{\\partial
  \\Omega_i} f_I\\, n\\, ds$, the area-weighted mean of the P1 gradients of the triangles
  around $x_i$ (computed here by solving each triangle's 2x2 system);
- exactness for affine $f$.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import diffmesh as dm


INTERIOR = int(dm.VertexKind.INTERIOR)

# --------------------------------------------------------------------------------------
# helpers (NumPy oracles)
# --------------------------------------------------------------------------------------


def _hexagon(centre=(0.0, 0.0)):
    """A regular hexagon of radius 1 (edge length 1) around one interior vertex 0."""
    t = np.arange(6) * np.pi / 3
    ring = np.stack([np.cos(t), np.sin(t)], axis=1)
    pts = np.vstack([np.asarray(centre, float)[None], ring])
    tri = np.array([[0, 1 + j, 1 + (j + 1) % 6] for j in range(6)])
    return dm.Mesh.from_arrays(pts, tri)


HEXAGON_AREA = 3.0 * np.sqrt(3.0) / 2.0


def _star_areas(mesh):
    area = np.zeros(mesh.n_points)
    np.add.at(
        area,
        np.asarray(mesh.triangles).ravel(),
        np.repeat(np.asarray(dm.triangle_areas(mesh)), 3),
    )
    return area


def _mean_p1_gradient(mesh, values):
    """Area-weighted mean over the star of each vertex of the P1 gradient of the
    interpolant (2x2 solve per triangle), at every vertex."""
    p = np.asarray(mesh.points)[np.asarray(mesh.triangles)]  # (T, 3, 2)
    fv = np.asarray(values)[np.asarray(mesh.triangles)]  # (T, 3)
    d = p[:, 1:] - p[:, :1]  # (T, 2, 2): rows p1 - p0, p2 - p0
    df = fv[:, 1:] - fv[:, :1]  # (T, 2)
    grad = np.linalg.solve(d, df[..., None])[..., 0]  # (T, 2)
    area = np.asarray(dm.triangle_areas(mesh))
    num = np.zeros((mesh.n_points, 2))
    np.add.at(num, np.asarray(mesh.triangles).ravel(), np.repeat(area[:, None] * grad, 3, 0))
    return num / _star_areas(mesh)[:, None]


def _random_mesh(n, seed):
    pts = np.random.default_rng(seed).random((n, 2))
    return dm.delaunay(pts)


def _random_square_mesh(n_inside, seed):
    """The Delaunay triangulation of the unit square's corners and `n_inside` random
    points inside: always `2 n_inside + 2` triangles (a hull of 4), so every seed has
    the same shapes and compiles nothing new."""
    inside = 0.01 + 0.98 * np.random.default_rng(seed).random((n_inside, 2))
    corners = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    return dm.delaunay(np.vstack([corners, inside]))


def _interior(mesh):
    return np.asarray(mesh.vertex_kind) == INTERIOR


# --------------------------------------------------------------------------------------
# the hexagon, by hand
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("centre", [(0.0, 0.0), (0.2, -0.1)])
def test_hexagon_by_hand(centre):
    """Ring values only enter: the recovered gradient at the centre does not depend on
    where the centre is. With $c_j = \\cos(j\\pi/3)$ and $n_j$ at angle
    $\\pi/6 + j\\pi/3$: $f = x^3$ gives $\\frac{1}{3\\sqrt3}\\sum_j n_j(c_j^3 + c_{j+1}^3)
    = \\frac{1}{3\\sqrt3}(4 \\cdot \\frac{\\sqrt3}{2}\\cdot\\frac98, 0) = (3/4, 0)$;
    $\\|x\\|^2$ (1 on the ring) gives 0; an affine $f$ its gradient."""
    mesh = _hexagon(centre)
    x = np.asarray(mesh.points)
    cubic = np.asarray(dm.recover_gradient(mesh, x[:, 0] ** 3))
    np.testing.assert_allclose(cubic[0], [0.75, 0.0], atol=1e-14)
    square = np.asarray(dm.recover_gradient(mesh, np.sum(x * x, axis=1)))
    np.testing.assert_allclose(square[0], [0.0, 0.0], atol=1e-14)
    affine = np.asarray(dm.recover_gradient(mesh, 0.7 * x[:, 0] - 1.3 * x[:, 1] + 2.0))
    np.testing.assert_allclose(affine[0], [0.7, -1.3], atol=1e-14)
    for r in (cubic, square, affine):
        assert np.isnan(r[1:]).all()  # the ring is the boundary


def test_hexagon_odt_gradient_by_hand():
    """For $u = \\|x\\|^2$ with the ring on the unit circle,
    $E(p) = \\frac13(|\\Omega|\\,\\|p\\|^2 + 2|\\Omega|) - \\int_\\Omega u$, so
    $\\nabla_p E = \\frac23|\\Omega| p$, and the identity gives
    $\\nabla u(p) - 3\\nabla_p E/|\\Omega| = 2p - 2p = 0$: what the recovery returns."""
    p = np.array([0.2, -0.1])
    mesh = _hexagon(p)
    g = np.asarray(jax.grad(dm.ODTEnergy())(mesh.points, mesh))[0]
    np.testing.assert_allclose(g, 2.0 / 3.0 * HEXAGON_AREA * p, rtol=1e-13)
    pred = 2.0 * p - 3.0 * g / HEXAGON_AREA
    r = np.asarray(dm.recover_gradient(mesh, np.sum(np.asarray(mesh.points) ** 2, axis=1)))
    np.testing.assert_allclose(r[0], pred, atol=1e-14)


# --------------------------------------------------------------------------------------
# against the ODT energy's gradient: the identity, on any triangulation
# --------------------------------------------------------------------------------------


def _quartic(x):
    return x[0] ** 4 + x[1] ** 4 + x[0] ** 2 * x[1] ** 2 + 0.5 * x[0] * x[1]


CONVEX = {
    "quadratic": dm.QuadraticForm(np.array([[2.0, 0.3], [0.3, 1.0]])),
    # degree 4 <= the quadrature's 6: the energy is exact, so is the identity
    "quartic": dm.ConvexFunction(_quartic),
}


@pytest.mark.parametrize("name", sorted(CONVEX))
@pytest.mark.parametrize("seed", [0, 1])
def test_identity_with_the_odt_gradient(name, seed):
    u = CONVEX[name]
    mesh = _random_mesh(40, seed)
    interior = _interior(mesh)
    assert interior.sum() > 10
    g = np.asarray(jax.grad(dm.ODTEnergy(u=u))(mesh.points, mesh))
    grad_u = np.asarray(jax.vmap(jax.grad(u))(mesh.points))
    pred = grad_u - 3.0 * g / _star_areas(mesh)[:, None]
    r = np.asarray(dm.recover_gradient(mesh, u(mesh.points)))
    scale = np.abs(grad_u).max()
    np.testing.assert_allclose(r[interior], pred[interior], rtol=0, atol=1e-12 * scale)
    # and the mesh is not optimal: the recovery is not the gradient there
    assert np.abs(r[interior] - grad_u[interior]).max() > 1e-3 * scale


def test_exact_at_an_odt_optimum():
    """Theorem 3.5: at the minimiser over the interior vertices (connectivity frozen),
    the recovered gradient is $\\nabla f$ to the solver's tolerance."""
    u = CONVEX["quadratic"]
    mesh = dm.initial_mesh(dm.unit_square(), 40, kind="jittered", seed=0)
    energy = dm.ODTEnergy(u=u)
    opt = mesh.with_points(dm.optimized_points(mesh, energy))
    interior = _interior(opt)
    grad_u = np.asarray(jax.vmap(jax.grad(u))(opt.points))
    r = np.asarray(dm.recover_gradient(opt, u(opt.points)))
    scale = np.abs(grad_u).max()
    assert np.abs(r[interior] - grad_u[interior]).max() < 1e-7 * scale
    before = np.asarray(dm.recover_gradient(mesh, u(mesh.points)))
    grad_before = np.asarray(jax.vmap(jax.grad(u))(mesh.points))
    assert np.abs(before[interior] - grad_before[interior]).max() > 1e-2 * scale


# --------------------------------------------------------------------------------------
# against the mean P1 gradient, and affine exactness
# --------------------------------------------------------------------------------------


def test_mean_p1_gradient_oracle():
    domain = dm.unit_square()
    mesh = dm.initial_mesh(domain, 120, kind="random", seed=2)
    values = np.random.default_rng(5).normal(size=mesh.n_points)
    r = np.asarray(dm.recover_gradient(mesh, values))
    interior = _interior(mesh)
    np.testing.assert_allclose(r[interior], _mean_p1_gradient(mesh, values)[interior], atol=1e-10)


@settings(
    max_examples=10,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)
@given(
    n=st.sampled_from([8, 20]),
    seed=st.integers(0, 2**31 - 1),
    a=st.tuples(*[st.floats(-10, 10, allow_nan=False)] * 2),
    c=st.floats(-100, 100, allow_nan=False),
)
def test_properties_on_random_point_sets(n, seed, a, c):
    """Random point sets (Delaunay): exact for affine values, the mean P1 gradient for
    random values, NaN exactly at the non-interior vertices."""
    mesh = _random_square_mesh(n, seed)
    assert mesh.n_triangles == 2 * n + 2
    interior = _interior(mesh)
    x = np.asarray(mesh.points)
    r = np.asarray(dm.recover_gradient(mesh, x @ np.asarray(a) + c))
    scale = 1.0 + np.abs(a).max() + abs(c)
    np.testing.assert_allclose(
        r[interior], np.broadcast_to(a, r[interior].shape), atol=1e-11 * scale
    )
    assert np.isfinite(r[interior]).all()
    assert np.isnan(r[~interior]).all()
    values = np.random.default_rng(seed).normal(size=mesh.n_points)
    r = np.asarray(dm.recover_gradient(mesh, values))
    oracle = _mean_p1_gradient(mesh, values)
    np.testing.assert_allclose(r[interior], oracle[interior], atol=1e-9)


# --------------------------------------------------------------------------------------
# shapes, tags, dtype
# --------------------------------------------------------------------------------------


def test_boundary_vertices_are_nan_interior_finite():
    domain = dm.l_shape()
    mesh = dm.initial_mesh(domain, 150, kind="random", seed=1)
    kind = np.asarray(mesh.vertex_kind)
    assert {int(dm.VertexKind.SLIDING), int(dm.VertexKind.CORNER)} <= set(kind.tolist())
    r = np.asarray(dm.recover_gradient(mesh, dm.ExpSquaredNorm(1.0)(mesh.points)))
    assert r.shape == (mesh.n_points, 2)
    assert np.isfinite(r[kind == INTERIOR]).all()
    assert np.isnan(r[kind != INTERIOR]).all()


def test_fixed_vertices_are_nan():
    pts = np.random.default_rng(0).random((30, 2))
    base = dm.delaunay(pts)
    i = int(np.flatnonzero(_interior(base))[0])
    mesh = dm.Mesh.from_arrays(base.points, base.triangles, fixed=[i])
    r = np.asarray(dm.recover_gradient(mesh, np.ones(30)))
    assert np.isnan(r[i]).all()
    assert np.isfinite(r[_interior(mesh)]).all()


def test_several_channels():
    mesh = _random_mesh(30, 4)
    v = np.random.default_rng(1).normal(size=(30, 3, 2))
    r = np.asarray(dm.recover_gradient(mesh, v))
    assert r.shape == (30, 3, 2, 2)
    for j in range(3):
        for k in range(2):
            np.testing.assert_array_equal(
                r[:, j, k], np.asarray(dm.recover_gradient(mesh, v[:, j, k]))
            )


def test_integer_values_and_float32():
    mesh = _random_mesh(20, 5)
    x = np.asarray(mesh.points)
    ints = np.arange(20)
    np.testing.assert_allclose(
        np.asarray(dm.recover_gradient(mesh, ints)),
        np.asarray(dm.recover_gradient(mesh, ints.astype(float))),
    )
    m32 = dm.Mesh.from_arrays(x.astype(np.float32), mesh.triangles, dtype=np.float32)
    r32 = dm.recover_gradient(m32, (2.0 * x[:, 0] + x[:, 1]).astype(np.float32))
    assert r32.dtype == jnp.float32
    interior = _interior(m32)
    np.testing.assert_allclose(np.asarray(r32)[interior], [[2.0, 1.0]] * interior.sum(), atol=1e-4)


@pytest.mark.parametrize(
    "values, match",
    [
        (np.zeros(19), "one value per vertex"),
        (np.zeros(21), "one value per vertex"),
        (np.zeros((19, 2)), "one value per vertex"),
        (np.r_[np.zeros(19), np.nan], "NaN or infinite"),
        (np.r_[np.inf, np.zeros(19)], "NaN or infinite"),
    ],
)
def test_bad_values(values, match):
    mesh = _random_mesh(20, 6)
    with pytest.raises(ValueError, match=f"`values`.*{match}"):
        dm.recover_gradient(mesh, values)


def test_bad_values_under_jit():
    mesh = _random_mesh(20, 6)
    with pytest.raises(ValueError, match="`values`"):
        jax.jit(dm.recover_gradient)(mesh, jnp.zeros(21))


# --------------------------------------------------------------------------------------
# jit, no retracing, derivatives
# --------------------------------------------------------------------------------------


def test_jit_traces_once():
    base = _random_mesh(30, 7)
    rng = np.random.default_rng(0)

    @jax.jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def recover(mesh, values):
        return dm.recover_gradient(mesh, values)

    for _ in range(3):  # new points (same connectivity) and new values
        mesh = base.with_points(np.asarray(base.points) + 1e-3 * rng.normal(size=(30, 2)))
        values = rng.normal(size=30)
        np.testing.assert_allclose(
            np.asarray(recover(mesh, values)),
            np.asarray(dm.recover_gradient(mesh, values)),
            rtol=1e-12,
            atol=1e-12,
        )


def test_differentiable_in_points_and_values():
    mesh = _random_mesh(25, 8)
    interior = _interior(mesh)
    rng = np.random.default_rng(3)
    values = jnp.asarray(rng.normal(size=25))
    weights = jnp.asarray(np.where(interior[:, None], rng.normal(size=(25, 2)), 0.0))

    @jax.jit
    def scalar(points, values):
        r = dm.recover_gradient(mesh.with_points(points), values)
        return jnp.sum(jnp.where(interior[:, None], r, 0.0) * weights)

    gp, gv = jax.grad(scalar, argnums=(0, 1))(mesh.points, values)
    assert np.isfinite(gp).all() and np.isfinite(gv).all()
    dp = jnp.asarray(rng.normal(size=(25, 2)))
    dv = jnp.asarray(rng.normal(size=25))
    # linear in the values: the directional derivative is the recovery of the direction
    np.testing.assert_allclose(float(jnp.vdot(gv, dv)), float(scalar(mesh.points, dv)), rtol=1e-11)
    # in the points: against a central difference, step sqrt(eps) x scale
    h = 1e-6
    fd = (scalar(mesh.points + h * dp, values) - scalar(mesh.points - h * dp, values)) / (2 * h)
    np.testing.assert_allclose(float(jnp.vdot(gp, dp)), float(fd), rtol=1e-6)


# --------------------------------------------------------------------------------------
# the experiment
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_gradient_recovery_experiment_smoke(tmp_path, monkeypatch):
    """About 25 s (compilation of the loop, the energy and the polish)."""
    import experiments

    monkeypatch.setenv("DIFFMESH_RESULTS", str(tmp_path))
    monkeypatch.setenv("DIFFMESH_JAX_CACHE", "off")
    r = experiments.run_experiment("gradient_recovery", smoke=True)
    assert (tmp_path / "smoke" / "gradient_recovery.json").is_file()
    assert r["start"]["max_error"] > 1e-2
    assert r["polished"]["max_error"] < 1e-7
    for row in r["iterates"]:
        assert row["identity_gap"] < 1e-3 * max(row["max_error"], 1e-9)
    assert abs(r["slope_max_error_vs_grad_norm"] - 1.0) < 0.1
