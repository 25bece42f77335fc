"""The energy-gradient verification suite: ODT and CVT, with and without density,
for |x|^2 and for a general convex u."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.spatial
from jax.test_util import check_grads

import diffmesh as dm


SIZES = [10, 100, 1000, 10_000]


def square_mesh(n, seed, kind="random"):
    if n < 30:  # the four corners plus random interior points
        rng = np.random.default_rng(seed)
        corners = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        pts = np.vstack([corners, rng.uniform(0.05, 0.95, (n - 4, 2))])
        return dm.delaunay(pts, domain=dm.unit_square())
    return dm.initial_mesh(dm.unit_square(), n, kind=kind, seed=seed)


def big_square_mesh(n, seed):
    return dm.initial_mesh(dm.rectangle(-5, -5, 5, 5), n, kind="jittered", seed=seed)


def interior(mesh):
    return np.asarray(mesh.vertex_kind) == dm.VertexKind.INTERIOR


def deep_interior(mesh):
    """Interior vertices whose neighbours are all interior.

    In the interior-cells CVT, a cell edge shared with a boundary vertex (which has no
    cell) moves without a compensating term, so $2 m_i (p_i - c_i)$ is the gradient only
    away from the boundary.
    """
    free = interior(mesh)
    tri = np.asarray(mesh.triangles)
    bad = np.zeros(len(free), dtype=bool)
    touches = (~free[tri]).any(axis=1)
    bad[tri[touches].reshape(-1)] = True
    return free & ~bad


def rel_err(a, b, mask=None):
    a, b = np.asarray(a), np.asarray(b)
    if mask is not None:
        a, b = a[mask], b[mask]
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-300)


BUMP = dm.GaussianBumps([[0.3, 0.6], [0.8, 0.2]], [0.15, 0.1], [4.0, 2.0], base=1.0)


# --------------------------------------------------------------------------------------
# ODT
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", [0, 1])
def test_odt_autodiff_equals_seed_gradient(n, seed):
    mesh = square_mesh(n, seed)
    g_ad = jax.grad(dm.odt_energy)(mesh.points, mesh)
    g_an = dm.internal.odt_gradient(mesh.points, mesh.triangles)
    assert rel_err(g_ad, g_an, interior(mesh)) <= 1e-10


@pytest.mark.parametrize("n", [100, 1000])
@pytest.mark.parametrize(
    "u", [dm.ExpSquaredNorm(10.0), dm.QuadraticForm([[2.0, 0.5], [0.5, 0.3]])], ids=["exp", "H"]
)
def test_odt_general_u_autodiff_equals_seed_gradient(n, u):
    mesh = big_square_mesh(n, 0)
    g_ad = jax.grad(dm.odt_energy)(mesh.points, mesh, u, None, 14)
    g_an = dm.internal.odt_gradient(mesh.points, mesh.triangles, u)
    assert rel_err(g_ad, g_an, interior(mesh)) <= 1e-10


def test_closed_form_equals_quadrature_and_quadrature_converges():
    mesh = square_mesh(200, 3)
    closed = float(dm.internal.odt_energy_closed_form(mesh.points, mesh.triangles))
    quad = float(
        dm.internal.odt_energy_quadrature(
            mesh.points, mesh.triangles, dm.SquaredNorm(), dm.Uniform(), 2
        )
    )
    assert quad == pytest.approx(closed, rel=1e-13)
    assert float(dm.odt_energy(mesh.points, mesh, None, dm.Uniform(2.5))) == pytest.approx(
        2.5 * closed, rel=1e-13
    )
    # a non-polynomial u: the error falls as the degree rises
    big = big_square_mesh(300, 0)
    u = dm.ExpSquaredNorm(10.0)
    wide = dm.GaussianBumps([[1.0, -2.0]], [2.0], [3.0])  # resolved by the mesh
    ref = float(dm.internal.odt_energy_quadrature(big.points, big.triangles, u, wide, 30))
    errs = [
        abs(float(dm.internal.odt_energy_quadrature(big.points, big.triangles, u, wide, d)) - ref)
        for d in (1, 3, 6, 10)
    ]
    assert errs[0] > errs[1] > errs[2] > errs[3] and errs[3] < 1e-8 * abs(ref)


@pytest.mark.parametrize(
    "u, rho",
    [(None, BUMP), (dm.ExpSquaredNorm(10.0), None), (dm.ExpSquaredNorm(10.0), BUMP)],
    ids=["rho", "u", "u+rho"],
)
def test_odt_check_grads_orders_1_and_2(u, rho):
    mesh = square_mesh(25, 0)

    def f(p):
        return dm.odt_energy(p, mesh, u, rho, 8)

    check_grads(f, (mesh.points,), order=2, modes=("fwd", "rev"), eps=1e-5, rtol=1e-5)


def test_odt_hessian_vector_product_matches_finite_differences():
    mesh = square_mesh(60, 2)
    f = lambda p: dm.odt_energy(p, mesh, dm.ExpSquaredNorm(3.0), BUMP, 8)
    g = jax.grad(f)
    v = jax.random.normal(jax.random.PRNGKey(0), mesh.points.shape)
    hvp = jax.jvp(g, (mesh.points,), (v,))[1]
    eps = 1e-5
    fd = (g(mesh.points + eps * v) - g(mesh.points - eps * v)) / (2 * eps)
    assert rel_err(hvp, fd) < 1e-6


def test_odt_update_zeroes_the_vertex_gradient_and_equals_barycentric_form():
    mesh = square_mesh(300, 4)
    pts, tri = mesh.points, mesh.triangles
    new = dm.odt_update(pts, tri)
    # seed 000: p_i* = -sum grad|T| (u_j + u_k) / (6 |Omega_i|), |Omega_i| = sum |T| / 3
    p = np.asarray(pts)[np.asarray(tri)]
    area = np.asarray(dm.signed_areas(pts, tri))
    d = np.roll(p, -2, axis=1) - np.roll(p, -1, axis=1)
    grad_area = 0.5 * np.stack([-d[..., 1], d[..., 0]], axis=-1)
    uv = (p**2).sum(-1)
    others = uv.sum(1, keepdims=True) - uv
    num = np.zeros_like(np.asarray(pts))
    np.add.at(num, np.asarray(tri).reshape(-1), (grad_area * others[..., None]).reshape(-1, 2))
    den = np.zeros(len(pts))
    np.add.at(den, np.asarray(tri).reshape(-1), np.repeat(area, 3))
    seed_form = -num / (2 * den[:, None])
    free = interior(mesh)
    assert rel_err(new, seed_form, free) < 1e-12
    grad = jax.grad(dm.odt_energy)
    for i in np.flatnonzero(free)[:12]:
        moved = pts.at[i].set(new[i])
        gi = np.asarray(grad(moved, mesh)[i])
        g0 = np.asarray(grad(pts, mesh)[i])
        assert np.linalg.norm(gi) <= 1e-10 * max(np.linalg.norm(g0), 1e-12) + 1e-15


@pytest.mark.parametrize(
    "u",
    [
        dm.ExpSquaredNorm(10.0),
        dm.QuadraticForm([[2.0, 0.5], [0.5, 0.3]]),
        dm.ConvexFunction(lambda x: jnp.sum(x**4) + jnp.sum(x * x)),
    ],
    ids=["exp", "H", "callable"],
)
def test_general_u_update_zeroes_the_vertex_gradient(u):
    mesh = big_square_mesh(200, 1)
    pts, tri = mesh.points, mesh.triangles
    new = dm.odt_update(pts, tri, u)
    for i in np.flatnonzero(interior(mesh))[:8]:
        moved = pts.at[i].set(new[i])
        gi = np.asarray(dm.internal.odt_gradient(moved, tri, u)[i])
        g0 = np.asarray(dm.internal.odt_gradient(pts, tri, u)[i])
        assert np.linalg.norm(gi) <= 1e-9 * np.linalg.norm(g0)


def test_odt_decreases_along_negative_gradient_and_invariances():
    mesh = square_mesh(200, 5)
    pts, _tri = mesh.points, mesh.triangles
    e = lambda p: dm.odt_energy(p, mesh)
    g = jax.grad(e)(pts)
    g = jnp.where(jnp.asarray(interior(mesh))[:, None], g, 0.0)
    assert float(e(pts - 1e-3 * g / jnp.abs(g).max() * 1e-2)) < float(e(pts))
    th = 0.7
    R = jnp.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    base = float(e(pts))
    assert float(e(pts + jnp.array([[3.0, -7.0]]))) == pytest.approx(base, rel=1e-12)
    assert float(e(pts @ R.T)) == pytest.approx(base, rel=1e-12)
    assert float(e(2.5 * pts)) == pytest.approx(2.5**4 * base, rel=1e-12)


def test_odt_gradients_in_density_and_u_parameters():
    mesh = big_square_mesh(150, 2)
    pts, _tri = mesh.points, mesh.triangles
    rho = dm.GaussianBumps([[1.0, -2.0]], [1.5], [3.0])

    def energy(rho, u):
        return dm.odt_energy(pts, mesh, u, rho, 10)

    u = dm.ExpSquaredNorm(10.0)
    g_rho, g_u = jax.grad(energy, argnums=(0, 1))(rho, u)
    h = 1e-6
    for name, getter in [("amplitudes", lambda r: r.amplitudes), ("widths", lambda r: r.widths)]:
        plus = eqx.tree_at(getter, rho, getter(rho) + h)
        minus = eqx.tree_at(getter, rho, getter(rho) - h)
        fd = (energy(plus, u) - energy(minus, u)) / (2 * h)
        assert float(getter(g_rho)[0]) == pytest.approx(float(fd), rel=1e-6), name
    fd_u = (energy(rho, dm.ExpSquaredNorm(10.0 + h)) - energy(rho, dm.ExpSquaredNorm(10.0 - h))) / (
        2 * h
    )
    assert float(g_u.scale) == pytest.approx(float(fd_u), rel=1e-6)


def test_odt_energy_in_3d_on_tetrahedra():
    rng = np.random.default_rng(0)
    pts = rng.random((60, 3))
    tets = scipy.spatial.Delaunay(pts).simplices
    e = dm.odt_energy_simplices(pts, tets)
    # lifted form: sum |tau|/(d+1) sum u_k - int_tau u, exact for the quadratic u
    p = pts[tets]
    vol = np.abs(np.linalg.det(p[:, 1:] - p[:, :1])) / 6
    s = (p**2).sum(-1).sum(1)
    int_u = vol / 20 * (s + (p.sum(1) ** 2).sum(-1))
    lifted = np.sum(vol / 4 * s - int_u)
    assert float(e) == pytest.approx(lifted, rel=1e-11)
    hull = np.unique(scipy.spatial.ConvexHull(pts).simplices)
    free = np.setdiff1d(np.arange(len(pts)), hull)
    g = np.asarray(jax.grad(dm.odt_energy_simplices)(jnp.asarray(pts), tets))

    # seed 002 (3.1) in 3D: grad = sum grad|tau| sum u_k / 4 + |tau|/4 grad u(p_i)
    def vol_signed(q):
        return jnp.linalg.det(q[:, 1:] - q[:, :1]) / 6

    pj = jnp.asarray(p)
    sign = jnp.sign(vol_signed(pj))
    gvol = jax.grad(lambda q: jnp.sum(sign * vol_signed(q)))(pj)  # (T, 4, 3)
    per = gvol * jnp.asarray(s)[:, None, None] / 4 + jnp.asarray(vol)[:, None, None] / 4 * 2 * pj
    an = np.zeros_like(pts)
    np.add.at(an, tets.reshape(-1), np.asarray(per).reshape(-1, 3))
    assert rel_err(g[free], an[free]) < 1e-10
    check_grads(lambda q: dm.odt_energy_simplices(q, tets), (jnp.asarray(pts),), order=2, eps=1e-5)


# --------------------------------------------------------------------------------------
# CVT
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "n, mode, algorithm",
    [
        pytest.param(n, "clipped", "polygon", marks=pytest.mark.slow) for n in SIZES
    ]  # slow (21-37 s each: the clipped polygon gradient compiles); CI compares the clipped
    # polygon algorithm with the fan in test_cvt_fan_equals_polygon[clipped-linear-100]
    + [(n, "interior", a) for n in SIZES[1:] for a in ("polygon", "fan")],
)  # a 10-vertex mesh has no vertex away from the boundary for the interior variant;
# the clipped fan algorithm uses the formula as its derivative, so it is checked against
# finite differences and the polygon algorithm instead (test_cvt_fan_*)
def test_cvt_autodiff_equals_2m_p_minus_c(n, mode, algorithm):
    mesh = square_mesh(n, n)
    energy = dm.CVTEnergy(
        domain=dm.unit_square() if mode == "clipped" else None, algorithm=algorithm
    )
    g_ad = jax.grad(energy)(mesh.points, mesh)
    g_an = energy.gradient(mesh)
    mask = None if mode == "clipped" else deep_interior(mesh)
    assert mask is None or mask.sum() >= 10
    assert rel_err(g_ad, g_an, mask) <= 1e-10


@pytest.mark.parametrize("mode", ["clipped", "interior"])
def test_cvt_with_density_gradient(mode):
    mesh = square_mesh(300, 1, kind="jittered")
    energy = dm.CVTEnergy(
        rho=BUMP,
        domain=dm.unit_square() if mode == "clipped" else None,
        quad_degree=12,
        algorithm="polygon" if mode == "clipped" else "fan",
    )
    g_ad = jax.grad(energy)(mesh.points, mesh)
    g_an = energy.gradient(mesh)
    mask = None if mode == "clipped" else deep_interior(mesh)
    # exact only for exact integrals: the gap is the derivative of the quadrature error
    assert rel_err(g_ad, g_an, mask) <= 1e-10


@pytest.mark.slow
def test_cvt_with_interior_sites_only_in_convex_domain():
    # all sites free: sites need not sit on the boundary of the clipping domain. Under
    # -m slow (43 s): free sites now run on ghost vertices and the fan
    # (tests/test_free_sites.py, against an independent oracle); this checks the polygon
    # algorithm's own free-site gradient
    pts = np.random.default_rng(0).uniform(0.2, 0.8, (80, 2))
    mesh = dm.delaunay(pts)
    energy = dm.CVTEnergy(domain=dm.unit_square(), algorithm="polygon")
    _, mass, _, _ = energy.terms(mesh.points, mesh)
    assert float(jnp.sum(mass)) == pytest.approx(1.0, rel=1e-12)
    assert rel_err(jax.grad(energy)(mesh.points, mesh), energy.gradient(mesh)) <= 1e-10
    # the fan algorithm needs the mesh to cover the domain: NaN under jit, an error first
    fan = dm.CVTEnergy(domain=dm.unit_square(), algorithm="fan")
    assert np.isnan(float(eqx.filter_jit(fan.value)(mesh)))
    with pytest.raises(ValueError, match="does not cover|covers an area"):
        fan.validate(mesh)
    # the default picks the polygons under jit too, gradient included
    auto = dm.CVTEnergy(domain=dm.unit_square())
    e_auto, g_auto = eqx.filter_jit(lambda p, m: jax.value_and_grad(auto)(p, m))(mesh.points, mesh)
    assert float(e_auto) == pytest.approx(float(energy.value(mesh)), rel=1e-12)
    assert rel_err(g_auto, energy.gradient(mesh)) <= 1e-10


@pytest.mark.parametrize("order", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_cvt_check_grads(order):
    # CI: first derivatives (forward and reverse); the second order takes a minute
    mesh = square_mesh(40, 3, kind="jittered")
    energy = dm.CVTEnergy(rho=BUMP, domain=dm.unit_square(), quad_degree=6, algorithm="polygon")
    check_grads(
        lambda p: energy(p, mesh),
        (mesh.points,),
        order=order,
        modes=("fwd", "rev"),
        eps=1e-6,
        rtol=1e-4,
    )


_FUSED_ELSEWHERE = """
import jax, numpy as np, diffmesh as dm
mesh = dm.initial_mesh(dm.unit_square(), 40, kind="jittered", seed=3)
energy = dm.CVTEnergy(domain=dm.unit_square(), algorithm="polygon")
g = np.asarray(jax.jit(jax.grad(energy))(mesh.points, mesh))
ref = np.asarray(energy.gradient(mesh))
print(int(np.isnan(g).any(axis=1).sum()), float(np.abs(g - ref).max() / np.abs(ref).max()))
t = np.linspace(0, 2 * np.pi, 7)[:-1]
hexagon = dm.Polygon(np.stack([np.cos(t), np.sin(t)], 1))
mesh = dm.initial_mesh(hexagon, 600, seed=3)
_, mass, _, _ = dm.CVTEnergy(domain=hexagon, algorithm="fan").terms(mesh.points, mesh)
print(abs(float(mass.sum()) - 1.5 * 3**0.5) / (1.5 * 3**0.5))
"""


@pytest.mark.parametrize("level", ["0", "2"])
def test_polygon_cvt_gradient_stays_finite_when_xla_fuses_it_differently(level):
    """The polygon algorithm's gradient, compiled by XLA CPU at optimisation level 0
    (other fusions, as another backend's compiler might choose) and at users' level 2
    (the suite compiles at 0, tests/conftest.py), is finite and is the seed's
    $2 m_i (p_i - c_i)$. It was NaN at level 0 in the rows of a whole side of hull
    sites: the derivative of the rays' length went through a max whose ties the
    recompiled comparison no longer found. And the fan's cells on a hexagon partition it
    (their masses sum to its area $3\\sqrt3/2$); a boundary vertex's cell lost 8.6e-5
    of mass when its side test, computed twice, came out with two signs."""
    import os
    import subprocess
    import sys

    from conftest import xla_flags_at_level

    env = dict(os.environ, XLA_FLAGS=xla_flags_at_level(os.environ.get("XLA_FLAGS", ""), level))
    out = subprocess.run(
        [sys.executable, "-c", _FUSED_ELSEWHERE], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    nan_rows, err, mass_err = out.stdout.split()
    assert int(nan_rows) == 0
    assert float(err) <= 1e-10
    assert float(mass_err) <= 1e-12


LINEAR = dm.DensityFunction(lambda x: 1.0 + x[0] + 2.0 * x[1])  # rho |x - p|^2 is cubic


def _fan_polygon_cases():
    """CI: n = 100, except the clipped uniform case (60 s; the clipped linear one runs the
    same clip with quadrature); 10, 1000 and 1e4 (the polygon reference for minutes) are
    slow."""
    for mode in ("clipped", "interior"):
        for rho, rho_id in ((None, "uniform"), (LINEAR, "linear")):
            for n in SIZES:
                slow = n != 100 or (mode, rho_id) == ("clipped", "uniform")
                marks = (pytest.mark.slow,) if slow else ()
                yield pytest.param(n, rho, mode, marks=marks, id=f"{mode}-{rho_id}-{n}")


@pytest.mark.parametrize("n, rho, mode", list(_fan_polygon_cases()))
def test_cvt_fan_equals_polygon(n, rho, mode):
    """The fast path against the reference: same masses, centroids, energy terms and
    gradients (both exact: closed form or quadrature of degree 4 on a cubic).

    The fan algorithm by name: `"auto"` would compile the polygon fallback into every
    program (its `lax.cond`), the reference this test compares it with; `"auto"` is
    tested by the default-energy tests below and in the loops."""
    mesh = square_mesh(n, 100 + n)
    domain = dm.unit_square() if mode == "clipped" else None
    fan = dm.CVTEnergy(rho=rho, domain=domain, algorithm="fan")
    ref = dm.CVTEnergy(rho=rho, domain=domain, algorithm="polygon")
    _, m1, c1, e1 = fan.terms(mesh.points, mesh)
    _, m2, c2, e2 = ref.terms(mesh.points, mesh)
    assert rel_err(m1, m2) <= 1e-12
    assert rel_err(e1, e2) <= 1e-12
    assert np.abs(np.asarray(c1) - np.asarray(c2)).max() <= 1e-12
    assert float(fan.value(mesh)) == pytest.approx(float(ref.value(mesh)), rel=1e-12)
    g1 = jax.grad(fan)(mesh.points, mesh)
    g2 = jax.grad(ref)(mesh.points, mesh)
    assert rel_err(g1, g2) <= 1e-10


def _tangent_direction(mesh, seed):
    d = np.random.default_rng(seed).normal(size=np.shape(mesh.points))
    return dm.constrain_displacement(mesh, jnp.asarray(d))


@pytest.mark.slow  # 110 s on 2 cores; CI keeps test_cvt_check_grads (FD, orders 1 and 2)
def test_cvt_fan_derivatives_against_finite_differences():
    """Value, gradient and Hessian-vector product of the fan energy along motions that
    keep boundary vertices on the boundary (corners fixed), by central differences."""
    mesh = square_mesh(200, 5, kind="jittered")
    energy = dm.CVTEnergy(rho=BUMP, domain=dm.unit_square(), quad_degree=8)
    d = _tangent_direction(mesh, 0)
    h = 1e-6
    f = lambda s: float(energy(mesh.points + s * d, mesh))  # noqa: E731
    fd = (f(h) - f(-h)) / (2 * h)
    g = jax.grad(energy)(mesh.points, mesh)
    assert float(jnp.vdot(g, d)) == pytest.approx(fd, rel=1e-6)
    # the gradient in every direction, boundary-normal included, is the true gradient of
    # the clipped Voronoi energy: autodiff through the polygon algorithm, which clips
    # V_i to Omega for any site positions (independent code: no fan, no custom JVP)
    # With the density, the two differ by the quadrature error of degree 8 (autodiff of a
    # quadrature is not the quadrature of the derivative); with uniform rho both are
    # closed form and agree to rounding.
    poly = dm.CVTEnergy(rho=BUMP, domain=dm.unit_square(), quad_degree=8, algorithm="polygon")
    g_poly = jax.grad(poly)(mesh.points, mesh)
    assert rel_err(g, g_poly) <= 1e-6
    sq = dm.unit_square()
    g_fan = jax.grad(dm.CVTEnergy(domain=sq, algorithm="fan"))(mesh.points, mesh)
    g_ref = jax.grad(dm.CVTEnergy(domain=sq, algorithm="polygon"))(mesh.points, mesh)
    assert rel_err(g_fan, g_ref) <= 1e-10
    boundary = ~interior(mesh)
    assert np.abs(np.asarray(g_ref)[boundary]).max() > 1e-2 * np.abs(np.asarray(g_ref)).max()
    grad = jax.grad(energy)
    hvp = jax.jvp(lambda p: grad(p, mesh), (mesh.points,), (d,))[1]
    fd_g = (grad(mesh.points + h * d, mesh) - grad(mesh.points - h * d, mesh)) / (2 * h)
    free = interior(mesh)  # interior rows: boundary rows hold the normal reaction
    assert rel_err(hvp, fd_g, free) <= 1e-5


def test_cvt_fan_clip_capacity():
    mesh = square_mesh(300, 2)
    n_clipped = int(dm.CVTEnergy(domain=dm.unit_square()).clipped_count(mesh))
    assert n_clipped >= 2
    small = dm.CVTEnergy(domain=dm.unit_square(), clip_capacity=n_clipped - 1, algorithm="fan")
    assert np.isnan(float(small.value(mesh)))
    with pytest.raises(ValueError, match="clip_capacity"):
        small.validate(mesh)
    exact = dm.CVTEnergy(domain=dm.unit_square(), clip_capacity=n_clipped, algorithm="fan")
    ref = dm.CVTEnergy(domain=dm.unit_square(), algorithm="polygon")
    assert float(exact.value(mesh)) == pytest.approx(float(ref.value(mesh)), rel=1e-12)
    # the default ("auto") falls back to the polygons where the fan would not be exact
    auto = dm.CVTEnergy(domain=dm.unit_square(), clip_capacity=n_clipped - 1)
    auto.validate(mesh)
    assert float(auto.value(mesh)) == pytest.approx(float(ref.value(mesh)), rel=1e-12)
    assert auto.for_mesh(mesh).algorithm == "polygon"
    assert exact.for_mesh(mesh).algorithm == "fan"
    assert dm.CVTEnergy(domain=dm.unit_square()).for_mesh(mesh).algorithm == "fan"


def test_cvt_fan_clips_in_chunks_when_many_circumcenters_leave_the_domain():
    """Above SMALL_MESH triangles the fan clips in chunks of about sqrt(T); a start with
    a row of vertices just inside every side has several chunks' worth of triangles
    whose circumcenter is outside. Value and gradient equal the polygon algorithm's."""
    from diffmesh._voronoi import SMALL_MESH

    rng = np.random.default_rng(3)
    k = 160  # boundary points per side
    t = np.arange(k) / k
    side = [np.c_[t, 0 * t], np.c_[1 + 0 * t, t], np.c_[1 - t, 1 + 0 * t], np.c_[0 * t, 1 - t]]
    # a near row 0.2 spacings in, at positions the boundary does not share (flat triangles)
    s = (np.arange(k - 1) + rng.uniform(0.3, 0.7, k - 1)) / k
    d = 0.2 / k
    near = [
        np.c_[s, d + 0 * s],
        np.c_[1 - d + 0 * s, s],
        np.c_[s, 1 - d + 0 * s],
        np.c_[d + 0 * s, s],
    ]
    inner = rng.uniform(2 * d, 1 - 2 * d, (4000, 2))
    mesh = dm.delaunay(np.vstack(side + near + [inner]), domain=dm.unit_square())
    T = mesh.n_triangles
    fan = dm.CVTEnergy(domain=dm.unit_square(), algorithm="fan")
    n_clipped = int(fan.clipped_count(mesh))
    chunk = max(64, int(np.ceil(np.sqrt(T))))
    assert T > SMALL_MESH and n_clipped > 2 * chunk
    ref = dm.CVTEnergy(domain=dm.unit_square(), algorithm="polygon")
    assert float(fan.value(mesh)) == pytest.approx(float(ref.value(mesh)), rel=1e-12)
    g_fan = jax.grad(fan)(mesh.points, mesh)
    g_ref = jax.grad(ref)(mesh.points, mesh)
    assert rel_err(g_fan, g_ref) <= 1e-10
    _, g, c = fan.value_grad_update(mesh)
    _, mass, centroid, _ = ref.terms(mesh.points, mesh)
    assert rel_err(c, centroid) <= 1e-10


def test_cvt_default_just_works_for_free_sites_inside_the_domain():
    """Sites that do not reach the boundary (the classic CVT input): the default energy
    is finite and equals the polygon algorithm, where the fan alone gives NaN."""
    rng = np.random.default_rng(0)
    mesh = dm.delaunay(0.05 + 0.9 * rng.random((120, 2)))
    sq = dm.unit_square()
    auto, fan = dm.CVTEnergy(domain=sq), dm.CVTEnergy(domain=sq, algorithm="fan")
    poly = dm.CVTEnergy(domain=sq, algorithm="polygon")
    assert np.isnan(float(fan.value(mesh)))
    with pytest.raises(ValueError, match="covers an area"):
        fan.validate(mesh)
    auto.validate(mesh)
    assert float(auto.value(mesh)) == pytest.approx(float(poly.value(mesh)), rel=1e-12)
    assert float(dm.cvt_energy(mesh.points, mesh, domain=sq)) == pytest.approx(
        float(poly.value(mesh)), rel=1e-12
    )
    # Monte Carlo: the clipped cells tile the whole square
    x = rng.random((200_000, 2))
    dist, _ = scipy.spatial.cKDTree(np.asarray(mesh.points)).query(x)
    samples = dist**2
    assert abs(float(auto.value(mesh)) - samples.mean()) < 4 * samples.std() / np.sqrt(len(x))


def test_cvt_masses_and_monte_carlo():
    domain = dm.unit_square()
    mesh = square_mesh(150, 7)
    uni = dm.CVTEnergy(domain=domain)
    _, mass, _, e_terms = uni.terms(mesh.points, mesh)
    assert float(jnp.sum(mass)) == pytest.approx(1.0, rel=1e-12)
    assert bool(jnp.all(mass > 0))
    dens = dm.CVTEnergy(rho=BUMP, domain=domain, quad_degree=12)
    _, mass_r, _, e_r = dens.terms(mesh.points, mesh)
    fine = dm.initial_mesh(domain, 3000, kind="jittered", seed=0)
    total = float(dm.integrate(fine, BUMP, quad_degree=14))
    assert float(jnp.sum(mass_r)) == pytest.approx(total, rel=1e-9)
    # Monte Carlo with nearest-site sampling, within 3 standard errors
    rng = np.random.default_rng(1)
    x = rng.random((400_000, 2))
    dist, _ = scipy.spatial.cKDTree(np.asarray(mesh.points)).query(x)
    for e, w in [(e_terms, np.ones(len(x))), (e_r, np.asarray(BUMP(jnp.asarray(x))))]:
        samples = w * dist**2
        se = samples.std() / np.sqrt(len(x))
        assert abs(float(jnp.sum(e)) - samples.mean()) < 3 * se


def test_lloyd_map_is_the_centroid_and_decreases_energy():
    mesh = square_mesh(200, 8, kind="jittered")
    # every site moves, boundary ones off the boundary: the polygon algorithm
    energy = dm.CVTEnergy(domain=dm.unit_square(), algorithm="polygon")
    new = energy.update(mesh)
    e0 = float(energy.value(mesh))
    mesh2, _ = dm.flip_to_delaunay(mesh.with_points(new))
    assert float(energy.value(mesh2)) < e0
    # Lloyd's map is the cell centroid: against Monte Carlo centroids of the
    # nearest-site regions (independent of the cell code), within 5 standard errors
    rng = np.random.default_rng(3)
    x = rng.random((400_000, 2))
    _, owner = scipy.spatial.cKDTree(np.asarray(mesh.points)).query(x)
    count = np.bincount(owner, minlength=mesh.n_points)
    mean = np.stack([np.bincount(owner, x[:, k], mesh.n_points) for k in range(2)], 1)
    mean /= count[:, None]
    sq = np.stack([np.bincount(owner, x[:, k] ** 2, mesh.n_points) for k in range(2)], 1)
    se = np.sqrt(np.maximum(sq / count[:, None] - mean**2, 0) / count[:, None])
    assert np.all(np.abs(np.asarray(new) - mean) <= 5 * se + 1e-12)
    assert np.abs(np.asarray(new) - np.asarray(mesh.points)).max() > 10 * se.max()
    interior_only = dm.CVTEnergy()
    kept = np.asarray(interior_only.update(mesh))[~interior(mesh)]
    assert np.array_equal(kept, np.asarray(mesh.points)[~interior(mesh)])


def test_cvt_invariances():
    mesh = square_mesh(150, 9, kind="jittered")
    energy = dm.CVTEnergy()  # interior cells: no domain to move along
    base = float(energy.value(mesh))
    th = 1.1
    R = jnp.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    for new, factor in [
        (mesh.points + jnp.array([[5.0, 2.0]]), 1.0),
        (mesh.points @ R.T, 1.0),
        (3.0 * mesh.points, 81.0),
    ]:
        assert float(energy(new, mesh)) == pytest.approx(factor * base, rel=1e-11)


def test_cvt_density_parameter_gradient():
    mesh = square_mesh(150, 10, kind="jittered")
    rho = dm.TanhFront(normal=(1.0, 0.3), offset=0.5, width=0.1, low=1.0, high=5.0)

    def f(r):
        return dm.CVTEnergy(rho=r, domain=dm.unit_square(), quad_degree=8)(mesh.points, mesh)

    g = jax.grad(f)(rho)
    h = 1e-6
    for getter in (lambda r: r.high, lambda r: r.offset, lambda r: r.width):
        fd = (
            f(eqx.tree_at(getter, rho, getter(rho) + h))
            - f(eqx.tree_at(getter, rho, getter(rho) - h))
        ) / (2 * h)
        assert float(getter(g)) == pytest.approx(float(fd), rel=1e-6, abs=1e-12)


def test_grid_density_is_bilinear_and_differentiable_in_its_values():
    """`GridDensity` against a direct evaluation: it reproduces a bilinear function
    exactly (values sampled at the nodes, any point, rectangular bounds), clamps outside
    the grid, and its derivative in `values` is the bilinear hat weights (which sum to
    one)."""
    bounds = (-1.0, 2.0, 3.0, 4.0)
    xs, ys = np.linspace(-1.0, 3.0, 5), np.linspace(2.0, 4.0, 4)
    bilinear = lambda x, y: 1.5 + 0.3 * x - 0.7 * y + 0.2 * x * y  # noqa: E731
    values = bilinear(*np.meshgrid(xs, ys))  # row = y
    rho = dm.GridDensity(values, bounds)
    q = np.random.default_rng(0).uniform([-1.0, 2.0], [3.0, 4.0], (200, 2))
    np.testing.assert_allclose(np.asarray(rho(q)), bilinear(q[:, 0], q[:, 1]), rtol=1e-13)
    # outside: the nearest edge value
    out = np.array([[-5.0, 3.0], [10.0, 10.0]])
    clamped = np.array([[-1.0, 3.0], [3.0, 4.0]])
    np.testing.assert_allclose(np.asarray(rho(out)), bilinear(*clamped.T), rtol=1e-13)
    weights = jax.grad(lambda v: dm.GridDensity(v, bounds)(jnp.asarray(q[0])))(jnp.asarray(values))
    w = np.asarray(weights)
    assert np.count_nonzero(w) == 4 and w.min() >= 0 and w.sum() == pytest.approx(1.0)


def test_log_gaussian_bumps_against_a_direct_sum():
    """`LogGaussianBumps` against NumPy's $\\exp(b + \\sum_k a_k e^{-|x-m_k|^2/2s_k^2})$:
    positive for negative coefficients, batched over any leading shape, its coefficient
    derivative is $\\rho\\,\\phi_k$, and $b \\to b + \\log c$ scales it by $c$."""
    rng = np.random.default_rng(3)
    m, s, a = rng.uniform(0, 1, (4, 2)), rng.uniform(0.1, 0.4, 4), rng.normal(0, 3, 4)
    a[0] = -8.0
    x = rng.uniform(-0.5, 1.5, (6, 5, 2))
    phi = np.exp(-np.sum((x[..., None, :] - m) ** 2, -1) / (2 * s**2))
    expected = np.exp(0.3 + phi @ a)
    rho = dm.LogGaussianBumps(m, s, a, base=0.3)
    np.testing.assert_allclose(np.asarray(rho(x)), expected, rtol=1e-13)
    assert np.all(np.asarray(rho(x)) > 0)
    coef = jax.grad(lambda c: dm.LogGaussianBumps(m, s, c, 0.3)(jnp.asarray(x[2, 1])))(
        jnp.asarray(a)
    )
    np.testing.assert_allclose(np.asarray(coef), expected[2, 1] * phi[2, 1], rtol=1e-12)
    scaled = dm.LogGaussianBumps(m, s, a, base=0.3 + np.log(7.0))
    np.testing.assert_allclose(np.asarray(scaled(x)), 7.0 * expected, rtol=1e-13)


# --------------------------------------------------------------------------------------
# Bad input, jit, vmap
# --------------------------------------------------------------------------------------


def test_bad_density_and_u():
    mesh = square_mesh(100, 0)
    with pytest.raises(ValueError, match="rho.*negative"):
        dm.ODTEnergy(rho=lambda x: x[0] - 0.5).validate(mesh)
    with pytest.raises(ValueError, match="rho.*not finite"):
        dm.CVTEnergy(rho=lambda x: 1.0 / x[0]).validate(mesh)
    with pytest.raises(ValueError, match="u.*not convex"):
        dm.ODTEnergy(u=lambda x: -jnp.sum(x * x)).validate(mesh)
    # a non-convex domain cuts the interior cells by the fan algorithm only
    with pytest.raises(ValueError, match="algorithm='polygon'.*convex"):
        dm.CVTEnergy(domain=dm.l_shape(), algorithm="polygon")
    with pytest.raises(ValueError, match="positive definite"):
        dm.ODTEnergy(u=np.array([[1.0, 0.0], [0.0, -1.0]]))
    p = np.asarray(mesh.points).copy()
    t = np.asarray(mesh.triangles)[0]
    p[t[0]] = p[t[1]] + 2.0 * (p[t[2]] - p[t[1]])
    with pytest.raises(ValueError, match="inverted"):
        dm.ODTEnergy().validate(mesh.with_points(p))


def test_degree_overflow_is_an_error_under_jit():
    # a fan: vertex 0 has degree 10 > max_degree 8
    t = np.linspace(0, 2 * np.pi, 11)[:-1]
    pts = np.vstack([[0.0, 0.0], np.stack([np.cos(t), np.sin(t)], 1)])
    tris = [[0, 1 + i, 1 + (i + 1) % 10] for i in range(10)]
    mesh = dm.Mesh.from_arrays(pts, tris)
    energy = dm.CVTEnergy(max_degree=8, algorithm="polygon")
    cells = dm.voronoi_cells(mesh, None, max_degree=8)
    assert bool(cells.overflow[0]) and not bool(cells.overflow[1:].any())
    with pytest.raises(Exception, match="max_degree"):
        jax.block_until_ready(eqx.filter_jit(energy.value)(mesh))
    wide = float(dm.CVTEnergy(max_degree=10, algorithm="polygon").value(mesh))
    assert wide > 0
    # the fan algorithm has no degree limit
    assert float(dm.CVTEnergy().value(mesh)) == pytest.approx(wide, rel=1e-12)


def _primitives(jaxpr):
    """Every primitive name in a jaxpr, sub-jaxprs (jit, cond, while) included."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)  # a ClosedJaxpr's own
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            names |= _primitives(sub)
    return names


def test_degree_bound_is_checked_on_the_host_for_a_concrete_mesh():
    # the compiled energy of a concrete connectivity holds no host callback, so JAX's
    # persistent compilation cache keeps it; the bound is still enforced
    t = np.linspace(0, 2 * np.pi, 11)[:-1]
    ring = np.stack([np.cos(t), np.sin(t)], 1)
    pts = np.vstack([[0.0, 0.0], ring])
    tris = [[0, 1 + i, 1 + (i + 1) % 10] for i in range(10)]
    mesh = dm.Mesh.from_arrays(pts, tris)  # vertex 0 has degree 10
    with pytest.raises(ValueError, match="10 incident triangles.*max_degree=8"):
        dm.CVTEnergy(max_degree=8, algorithm="polygon").value(mesh)
    energy = dm.CVTEnergy(max_degree=10, algorithm="polygon")
    with_check = _primitives(jax.make_jaxpr(lambda p: energy(p, mesh))(mesh.points))
    assert not {n for n in with_check if "callback" in n}, with_check
    # traced connectivity: the check stays in the program (test_degree_overflow_is_...)
    traced = _primitives(jax.make_jaxpr(lambda m: energy.value(m))(mesh))
    assert {n for n in traced if "callback" in n}
    # the check runs once per triangles array, not at every call
    from diffmesh._energy import _base

    calls = []
    real = _base._max_vertex_degree
    _base._max_vertex_degree = lambda *a: calls.append(1) or real(*a)
    try:
        other = dm.Mesh.from_arrays(pts, tris)
        for _ in range(3):
            energy.value(other)
    finally:
        _base._max_vertex_degree = real
    assert len(calls) == 1
    # "auto" on a covered convex domain: the fan serves, whatever the degree
    decagon = dm.Polygon(ring)
    auto = dm.CVTEnergy(domain=decagon, max_degree=8)
    exact = dm.CVTEnergy(domain=decagon, algorithm="polygon", max_degree=10)
    assert float(auto.value(mesh)) == pytest.approx(float(exact.value(mesh)), rel=1e-12)


def test_energies_compile_once_and_vmap():
    meshes = [square_mesh(100, s, kind="jittered") for s in range(3)]
    shapes = {(m.n_points, m.n_triangles) for m in meshes}
    assert len(shapes) == 1  # jittered meshes of one domain and n share their shape
    for energy in (dm.ODTEnergy(), dm.CVTEnergy(domain=dm.unit_square())):

        @eqx.filter_jit
        @eqx.debug.assert_max_traces(max_traces=1)
        def value_and_grad(m, energy=energy):
            return jax.value_and_grad(energy)(m.points, m)

        outs = [value_and_grad(m) for m in meshes]
        batch = jax.tree.map(lambda *x: jnp.stack(x), *meshes)
        vals, grads = jax.vmap(lambda m, energy=energy: jax.value_and_grad(energy)(m.points, m))(
            batch
        )
        for i, (v, g) in enumerate(outs):
            assert float(vals[i]) == pytest.approx(float(v), rel=1e-13)
            assert np.allclose(np.asarray(grads[i]), np.asarray(g), rtol=1e-12, atol=1e-15)
