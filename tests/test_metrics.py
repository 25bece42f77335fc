"""Metrics and quadrature on hand-computed cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffmesh as dm


def one(points):
    return dm.Mesh.from_arrays(np.asarray(points, dtype=float), [[0, 1, 2]])


EQUI = one([[0, 0], [1, 0], [0.5, np.sqrt(3) / 2]])
RIGHT = one([[0, 0], [2, 0], [0, 1]])
OBTUSE = one([[0, 0], [4, 0], [2, 0.5]])


def test_angles_and_ratios():
    assert np.allclose(np.asarray(dm.angles(EQUI, degrees=True)), 60.0)
    ang = np.sort(np.asarray(dm.angles(RIGHT, degrees=True))[0])
    assert np.allclose(ang, [np.degrees(np.arctan(0.5)), np.degrees(np.arctan(2.0)), 90.0])
    assert float(dm.radius_ratio(EQUI)[0]) == pytest.approx(1.0)
    assert float(dm.radius_ratio(OBTUSE)[0]) < 0.5
    assert float(dm.min_angle(RIGHT)) == pytest.approx(np.arctan(0.5))
    assert float(dm.max_angle(OBTUSE, degrees=True)) > 90


def test_host_angles_equal_the_compiled_angles():
    # the host copy serves reports and figures; the compiled `angles` is its oracle,
    # on hand-drawn triangles (right, obtuse, nearly flat) and a random mesh
    from diffmesh._metrics import host_angles

    flat = one([[0, 0], [1, 0], [0.5, 1e-9]])
    for m in (EQUI, RIGHT, OBTUSE, flat, dm.initial_mesh(dm.unit_square(), 300, seed=5)):
        got = host_angles(np.asarray(m.points), np.asarray(m.triangles))
        np.testing.assert_allclose(got, np.asarray(dm.angles(m, degrees=True)), atol=1e-9)


def test_host_min_angle_is_the_smallest_compiled_angle():
    # one arctan2 per triangle (the angle opposite the shortest edge), against the
    # compiled `min_angle` on the same cases, and clockwise triangles count the same
    from diffmesh._metrics import host_min_angle

    flat = one([[0, 0], [1, 0], [0.5, 1e-9]])
    for m in (EQUI, RIGHT, OBTUSE, flat, dm.initial_mesh(dm.unit_square(), 300, seed=6)):
        p, tri = np.asarray(m.points), np.asarray(m.triangles)
        want = float(dm.min_angle(m, degrees=True))
        assert host_min_angle(p, tri) == pytest.approx(want, rel=1e-12, abs=1e-12)
        assert host_min_angle(p, tri[:, ::-1]) == pytest.approx(want, rel=1e-12, abs=1e-12)
    assert host_min_angle(np.asarray(RIGHT.points), np.asarray(RIGHT.triangles)) == pytest.approx(
        np.degrees(np.arctan(0.5))
    )


def test_the_threaded_figure_is_plot_meshs_figure(tmp_path):
    # `mesh_png` (no pyplot, drawn on a worker thread by `diffmesh run`) must draw what
    # the public `plot_mesh` saves: the same pixels
    import io

    import matplotlib.image

    from diffmesh._plot import mesh_png

    m = dm.initial_mesh(dm.unit_square(), 200, seed=2)
    dm.plot_mesh(m, tmp_path / "a.png", title="t")
    ours = matplotlib.image.imread(io.BytesIO(mesh_png(m.points, m.triangles, "t")))
    theirs = matplotlib.image.imread(tmp_path / "a.png")
    assert ours.shape == theirs.shape and ours.shape[0] > 100
    np.testing.assert_array_equal(ours, theirs)


def test_areas_lengths_circumradius():
    assert float(dm.triangle_areas(RIGHT)[0]) == pytest.approx(1.0)
    assert np.allclose(np.sort(np.asarray(dm.edge_lengths(RIGHT))[0]), [1, 2, np.sqrt(5)])
    assert float(dm.circumradii(RIGHT)[0]) == pytest.approx(np.sqrt(5) / 2)
    assert float(dm.circumradii(EQUI)[0]) == pytest.approx(1 / np.sqrt(3))


def test_min_containment_radius():
    # self-centered: the circumradius; obtuse: half the longest edge (seed 001, Fig. 1)
    assert float(dm.min_containment_radius(EQUI)[0]) == pytest.approx(1 / np.sqrt(3))
    assert float(dm.min_containment_radius(OBTUSE)[0]) == pytest.approx(2.0)
    assert float(dm.circumradii(OBTUSE)[0]) > 2.0
    assert bool(dm.is_self_centered(EQUI)[0]) and not bool(dm.is_self_centered(OBTUSE)[0])


def test_power_function():
    # F(X) = R^2 - |X - Xc|^2: zero at the vertices, R^2 at the circumcenter (seed 001 Lemma 1)
    pts = np.asarray(RIGHT.points)
    f_vertices = dm.power_function(RIGHT, pts[None])
    assert np.allclose(np.asarray(f_vertices), 0, atol=1e-14)
    xc = np.asarray(dm.circumcenters(RIGHT.points, RIGHT.triangles))
    assert float(dm.power_function(RIGHT, xc)[0]) == pytest.approx(5 / 4)
    # Lemma 2: the interpolant of |x|^2 minus |x|^2 equals F
    x = np.array([[[0.3, 0.2], [1.0, 0.4]]])
    lam = _bary(pts, x[0])
    interp = lam @ (pts**2).sum(1)
    assert np.allclose(np.asarray(dm.power_function(RIGHT, x))[0], interp - (x[0] ** 2).sum(1))


def _bary(p, x):
    A = np.array([[p[0, 0], p[1, 0], p[2, 0]], [p[0, 1], p[1, 1], p[2, 1]], [1, 1, 1]])
    return np.linalg.solve(A, np.vstack([x.T, np.ones(len(x))])).T


def test_count_inverted():
    mesh = dm.delaunay(np.random.default_rng(0).random((30, 2)))
    assert int(dm.count_inverted(mesh)) == 0
    p = np.asarray(mesh.points).copy()
    t = np.asarray(mesh.triangles)[0]
    p[t[0]] = p[t[1]] + 2.0 * (p[t[2]] - p[t[1]])  # pushes vertex 0 across the opposite side
    assert int(dm.count_inverted(mesh.with_points(p))) >= 1
    deg = p.copy()
    deg[t[0]] = 0.5 * (p[t[1]] + p[t[2]])
    assert int(dm.count_inverted(mesh.with_points(deg))) >= 1


@pytest.mark.parametrize("degree", range(0, 13))
def test_quadrature_exact_on_monomials(degree):
    from math import factorial

    bary, w = dm.triangle_quadrature(degree)
    assert float(jnp.sum(w)) == pytest.approx(1.0)
    assert bool(jnp.all(w > 0)) and bool(jnp.all(bary >= 0))
    x, y = np.asarray(bary[:, 1]), np.asarray(bary[:, 2])
    for i in range(degree + 1):
        for j in range(degree + 1 - i):
            exact = factorial(i) * factorial(j) / factorial(i + j + 2)  # on the unit simplex
            approx = 0.5 * float(np.sum(np.asarray(w) * x**i * y**j))
            assert approx == pytest.approx(exact, rel=1e-12, abs=1e-15)


def test_quadrature_is_not_exact_beyond_its_degree():
    bary, w = dm.triangle_quadrature(2)
    x = np.asarray(bary[:, 1])
    assert 0.5 * float(np.sum(np.asarray(w) * x**8)) != pytest.approx(1 / 90, rel=1e-6)


def test_interpolation_error_closed_form_for_paraboloid():
    # Q(T, |x|^2, 1) = sum |tau|/12 sum_edges l^2  (Rajan Lemma 5 with d = 2)
    mesh = dm.delaunay(np.random.default_rng(1).random((60, 2)))
    ell = np.asarray(dm.edge_lengths(mesh))
    closed = float(np.sum(np.asarray(dm.triangle_areas(mesh)) / 12 * (ell**2).sum(1)))
    assert float(dm.interpolation_error(mesh, dm.SquaredNorm(), 1)) == pytest.approx(closed)
    assert float(dm.weighted_edge_sum(mesh)) == pytest.approx(12 * closed)


def test_interpolation_error_sup_norm_exact_vs_sampled():
    mesh = dm.delaunay(np.random.default_rng(2).random((40, 2)))
    exact = float(dm.interpolation_error(mesh, dm.SquaredNorm(), np.inf))
    sampled = float(
        dm.interpolation_error(mesh, lambda x: jnp.sum(x * x, -1), np.inf, quad_degree=40)
    )
    assert sampled <= exact * (1 + 1e-12)
    assert sampled == pytest.approx(exact, rel=2e-3)
    H = dm.QuadraticForm([[2.0, 0.5], [0.5, 1.0]])
    exact_h = float(dm.interpolation_error(mesh, H, np.inf))
    sampled_h = float(dm.interpolation_error(mesh, lambda x: H(x), np.inf, quad_degree=40))
    assert sampled_h <= exact_h * (1 + 1e-12) and sampled_h == pytest.approx(exact_h, rel=2e-3)


def test_interpolation_error_l2_converges_with_degree():
    mesh = dm.delaunay(np.random.default_rng(3).uniform(-5, 5, (50, 2)))
    f = dm.ExpSquaredNorm()
    vals = [float(dm.interpolation_error(mesh, f, 2, quad_degree=d)) for d in (2, 6, 12, 20)]
    errs = [abs(v - vals[-1]) for v in vals[:-1]]
    assert errs[0] > errs[1] > errs[2]
    for bad in (0.5, 0, -1, float("nan"), True):
        with pytest.raises(ValueError, match="`p`"):
            dm.interpolation_error(mesh, f, bad)


def test_interpolation_error_any_p_against_scipy_dblquad():
    """$L^p$ for $p = 3, 4$ and $1.5$ against an adaptive scipy quadrature of
    $|f - f_I|^p$ over each triangle (f_I from the barycentric coordinates in NumPy)."""
    from scipy.integrate import dblquad

    pts = np.array([[0.0, 0.0], [1.0, 0.1], [0.2, 0.9], [1.1, 1.0], [0.6, 0.4]])
    mesh = dm.delaunay(pts)
    f = lambda x: np.sum(np.asarray(x) ** 2, axis=-1)  # noqa: E731
    tris = np.asarray(mesh.triangles)
    for p in (3.0, 4, 1.5):
        total = 0.0
        for t in tris:
            a, b, c = pts[t]
            m = np.array([b - a, c - a]).T
            fv = f(pts[t])

            def integrand(s, r, a=a, m=m, fv=fv, p=p):  # (r, s): the reference triangle
                x = a + m @ np.array([r, s])
                fi = fv[0] * (1 - r - s) + fv[1] * r + fv[2] * s
                return abs(fi - f(x)) ** p

            val, _ = dblquad(integrand, 0, 1, 0, lambda r: 1 - r, epsabs=1e-14, epsrel=1e-12)
            total += val * abs(np.linalg.det(m))
        want = total ** (1 / p)
        got = float(dm.interpolation_error(mesh, dm.SquaredNorm(), p, quad_degree=12))
        assert got == pytest.approx(want, rel=1e-8 if p != 1.5 else 1e-4), p


def test_metrics_are_jittable():
    mesh = dm.delaunay(np.random.default_rng(4).random((30, 2)))

    def summary(m):
        return (
            dm.min_angle(m),
            dm.max_angle(m),
            jnp.mean(dm.radius_ratio(m)),
            dm.count_inverted(m),
            dm.max_min_containment_radius(m),
            dm.weighted_edge_sum(m),
            dm.interpolation_error(m, dm.SquaredNorm(), 2),
        )

    jitted = jax.jit(summary)(mesh)
    eager = summary(mesh)
    assert len(jitted) == len(eager) == 7
    for k, (j, e) in enumerate(zip(jitted, eager, strict=True)):
        assert j.shape == e.shape == () and j.dtype == e.dtype, k
        assert float(j) == pytest.approx(float(e), rel=1e-12, abs=1e-15), k
    assert int(jitted[3]) == int(eager[3]) == 0  # the inverted count, exactly
    q = dm.mesh_quality(mesh)
    assert q["n_inverted"] == 0 and 0 < q["min_angle_deg"] < 60 < q["max_angle_deg"]


def test_host_mesh_quality_is_mesh_quality():
    # the CLI's report on the host (`host_mesh_quality`) against the compiled one, on a
    # random mesh, a padded one (padding rows left out) and one with a triangle turned
    # over (counted by both)
    from diffmesh._mesh import pad_mesh
    from diffmesh._metrics import host_mesh_quality

    mesh = dm.initial_mesh(dm.l_shape(), 400, seed=3)
    padded = pad_mesh(mesh, 7)
    assert padded.n_triangles > mesh.n_triangles
    tri = np.asarray(mesh.triangles).copy()
    tri[5] = tri[5, ::-1]
    turned = mesh.replace(triangles=jnp.asarray(tri))
    for m in (mesh, padded, turned):
        host = host_mesh_quality(np.asarray(m.points), np.asarray(m.triangles))
        ref = dm.mesh_quality(m)
        assert host.keys() == ref.keys()
        assert host["n_inverted"] == ref["n_inverted"]
        for k in ("min_angle_deg", "max_angle_deg", "mean_radius_ratio", "min_radius_ratio"):
            assert host[k] == pytest.approx(ref[k], rel=1e-12, abs=1e-12), k
    assert host_mesh_quality(np.asarray(turned.points), tri)["n_inverted"] == 1


def test_the_figure_process_draws_what_mesh_png_draws():
    # `diffmesh run` draws its figures in a process of its own (`_figures.py` as a
    # program, `_run._FigureProcess`): the PNGs it answers are `mesh_png`'s bytes, in
    # the order asked; one it cannot give (here: the process killed before it answered)
    # is drawn in this process instead; and the program imports no JAX
    import subprocess
    import sys

    from diffmesh import _figures
    from diffmesh._run import _FigureProcess

    a = dm.initial_mesh(dm.unit_square(), 120, seed=1)
    b = dm.initial_mesh(dm.l_shape(), 90, seed=2)
    want = {
        "a.png": _figures.mesh_png(np.asarray(a.points), np.asarray(a.triangles), "first"),
        "b.png": _figures.mesh_png(np.asarray(b.points), np.asarray(b.triangles), "second"),
    }
    figures = _FigureProcess()
    try:
        figures.draw("a.png", a, "first")
        figures.draw("b.png", b, "second")
        got = figures.collect()
    finally:
        figures.close()
    assert list(got) == ["a.png", "b.png"] and got == want
    dead = _FigureProcess()
    try:
        dead.proc.kill()
        dead.proc.wait()
        dead.draw("a.png", a, "first")
        assert dead.collect() == {"a.png": want["a.png"]}
    finally:
        dead.close()
    check = "import runpy, sys; runpy.run_path(sys.argv[1]); print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'diffmesh')))"
    out = subprocess.run(
        [sys.executable, "-P", "-c", check, _figures.__file__],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "[]"
