"""The optimisation loop: validity at every iteration, convergence, boundary handling,
function-dependent flips, result codes, compilation and batching."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffmesh as dm
from diffmesh import VertexKind as K


def on_boundary_ok(sol, start, domain):
    kind = np.asarray(start.vertex_kind)
    p0, p1 = np.asarray(start.points), np.asarray(sol.mesh.points)
    fixed = (kind == K.CORNER) | (kind == K.FIXED)
    assert np.array_equal(p0[fixed], p1[fixed])  # corners unmoved, bit for bit
    segs = np.asarray(domain.segments())
    from diffmesh._mesh import point_segment_distance

    sl = kind == K.SLIDING
    assert point_segment_distance(p1[sl], segs).min(axis=1).max() < 1e-12
    centroids = p1[np.asarray(sol.mesh.triangles)].mean(axis=1)
    assert domain.contains(centroids).all()
    assert float(np.sum(np.asarray(dm.triangle_areas(sol.mesh)))) == pytest.approx(
        domain.area, rel=1e-12
    )


def valid_history(sol):
    h = sol.history
    assert (h["n_inverted"] == 0).all()  # zero inverted triangles at every iteration
    assert int(dm.count_inverted(sol.mesh)) == 0
    assert dm.check_mesh(sol.mesh) == []
    assert np.isfinite(h["energy"]).all()


@pytest.fixture(scope="module")
def square_mesh():
    return dm.initial_mesh(dm.unit_square(), 300, kind="random", seed=0)


@pytest.mark.parametrize(
    "energy, method, rtol",
    [
        ("odt", "odt-fixed-point", 1e-6),
        ("odt", "lbfgs", 1e-9),
        ("cvt", "cvt-lloyd", 2e-5),
        ("cvt", "lbfgs", 1e-9),
    ],
)
def test_unit_square_converges_valid_and_delaunay(square_mesh, energy, method, rtol):
    domain = dm.unit_square()
    # the method's own loop from the start (the ODT warm start is tested in test_quality)
    sol = dm.optimize(
        square_mesh, energy, method, max_steps=600, domain=domain, rtol=rtol, warm_start=0
    )
    assert sol.result == dm.Result.SUCCESSFUL, sol.result_name
    valid_history(sol)
    on_boundary_ok(sol, square_mesh, domain)
    assert int(dm.count_illegal(sol.mesh)) == 0  # final mesh Delaunay
    h = sol.history
    assert h["energy"][-1] < 0.7 * h["energy"][0]
    assert h["min_angle_deg"][-1] > 20 > h["min_angle_deg"][0]
    if method in ("odt-fixed-point", "cvt-lloyd"):
        # monotone non-increasing for the fixed-point methods (flips included)
        assert (np.diff(h["energy"]) <= 1e-13 * h["energy"][0]).all()


@pytest.mark.slow  # 54 s on 2 cores; test_methods checks every method's descent and validity in CI
def test_lbfgs_reaches_lloyd_energy_in_fewer_iterations(square_mesh):
    domain = dm.unit_square()
    lloyd = dm.optimize(square_mesh, "cvt", "cvt-lloyd", max_steps=400, domain=domain, rtol=1e-7)
    lbfgs = dm.optimize(square_mesh, "cvt", "lbfgs", max_steps=600, domain=domain, rtol=1e-10)
    # the two may end in different local minima (measured: robust L-BFGS 6.0957e-4 after
    # 115 iterations, Lloyd 6.0898e-4 after 400), so the claim is about speed: L-BFGS
    # reaches Lloyd's 100-iteration energy in under half as many iterations
    target = lloyd.history["energy"][100]
    reach = np.flatnonzero(lbfgs.history["energy"] <= target)
    assert reach.size > 0
    assert reach[0] < 50


@pytest.mark.parametrize(
    "energy, domain_fn",
    [
        ("odt", dm.l_shape),
        ("odt", dm.square_with_hole),
        ("cvt", dm.l_shape),
        # 96 s (its 8-part clip compiles); CI checks the hole's cut cells against shapely
        # (test_polygon_clip.py) and runs the same clip machinery on the L-shape here
        pytest.param("cvt", dm.square_with_hole, marks=pytest.mark.slow),
    ],
    ids=["odt-L", "odt-hole", "cvt-L", "cvt-hole"],
)
def test_nonconvex_domains(domain_fn, energy):
    domain = domain_fn()
    mesh = dm.initial_mesh(domain, 300, kind="random", seed=1)
    sol = dm.optimize(mesh, energy, max_steps=150, domain=domain, rtol=1e-6)
    assert sol.result in (dm.Result.SUCCESSFUL, dm.Result.MAX_STEPS_REACHED)
    valid_history(sol)
    on_boundary_ok(sol, mesh, domain)
    assert int(dm.count_illegal(sol.mesh)) == 0  # constrained Delaunay
    # against the input mesh: for ODT the history starts after the warm start
    start = float(np.asarray(dm.angles(mesh, degrees=True)).min())
    assert sol.history["min_angle_deg"][-1] > 3 * start


def test_density_concentrates_vertices_like_rho_to_the_half():
    # rho = 1 on the left half, 16 on the right: CVT point density ~ rho^{1/2} (ratio 4)
    rho = dm.TanhFront(normal=(1.0, 0.0), offset=0.5, width=0.02, low=1.0, high=16.0)
    domain = dm.unit_square()
    mesh = dm.initial_mesh(domain, 400, kind="jittered", seed=2)
    sol = dm.optimize(mesh, "cvt", max_steps=200, domain=domain, rho=rho, rtol=1e-7, quad_degree=6)
    valid_history(sol)
    x = np.asarray(sol.mesh.points)[:, 0]
    inner = np.asarray(sol.mesh.vertex_kind) == K.INTERIOR
    left = np.sum(inner & (x > 0.05) & (x < 0.4))
    right = np.sum(inner & (x > 0.6) & (x < 0.95))
    ratio = right / left
    # asymptotically rho^{1/2} = 4; a 400-vertex mesh after 200 Lloyd steps is far from
    # that limit (measured 2.2): Lloyd moves mass across the front slowly, and at this N
    # the 0.05 bands are one left-hand cell wide. This checks the direction only (the
    # uniform start gives 1); the value is checked by the larger case below (-m slow)
    assert 1.8 < ratio < 4.5, ratio


@pytest.mark.slow
def test_density_ratio_near_rho_to_the_half_at_larger_n():
    # the case above at N = 3000, run to convergence by L-BFGS (measured: successful after
    # 406 iterations, 40 s on 2 cores), counted away from the front and the sides (bands
    # of 0.1: 3.4 left-hand / 6.9 right-hand cell spacings). Theory: CVT density
    # ~ rho^{d/(d+2)} = rho^{1/2}, a ratio of 4 in the limit. Finite N: ~70 cells cross
    # each window's edge, so the counts (282 / 1091 measured) carry +-2 % each, and the
    # front's and the sides' boundary layers lower the ratio (measured 3.80 / 3.87 / 3.90
    # with bands of 0.05 / 0.1 / 0.15, rising towards 4). Window: 4 - 10 % to 4 + 5 %
    rho = dm.TanhFront(normal=(1.0, 0.0), offset=0.5, width=0.02, low=1.0, high=16.0)
    domain = dm.unit_square()
    mesh = dm.initial_mesh(domain, 3000, kind="jittered", seed=2)
    sol = dm.optimize(
        mesh, "cvt", "lbfgs", max_steps=1500, domain=domain, rho=rho, rtol=1e-10, quad_degree=6
    )
    assert sol.result == dm.Result.SUCCESSFUL, sol.result_name
    valid_history(sol)
    x, y = np.asarray(sol.mesh.points).T
    inner = (np.asarray(sol.mesh.vertex_kind) == K.INTERIOR) & (y > 0.1) & (y < 0.9)
    left = np.sum(inner & (x > 0.1) & (x < 0.4))
    right = np.sum(inner & (x > 0.6) & (x < 0.9))
    ratio = right / left
    assert 3.6 < ratio < 4.2, ratio


def test_general_u_connectivity_is_dt_f():
    u = dm.ExpSquaredNorm(10.0)
    domain = dm.rectangle(-5.0, -5.0, 5.0, 5.0)
    mesh = dm.initial_mesh(domain, 300, kind="random", seed=3)
    sol = dm.optimize(mesh, "odt", u=u, max_steps=300, domain=domain, rtol=1e-6)
    assert sol.result == dm.Result.SUCCESSFUL, sol.result_name
    valid_history(sol)
    assert int(dm.count_illegal(sol.mesh, u)) == 0
    # flips for u never raise the ODT energy (seed 002 Theorem 2.6)
    e = dm.ODTEnergy(u=u)
    moved = sol.mesh.with_points(np.asarray(mesh.points))
    before = float(e.value(moved))
    after = float(e.value(dm.flip_to_delaunay(moved, u)[0]))
    assert after <= before * (1 + 1e-12)


def test_flips_never_raise_odt_energy():
    rng = np.random.default_rng(5)
    pts = rng.random((150, 2))
    dt = dm.delaunay(pts)
    from helpers import scramble

    for seed in range(3):
        bad = dm.Mesh.from_arrays(pts, scramble(dt, 200, seed))
        out, n = dm.flip_to_delaunay(bad)
        assert int(n) > 0
        assert float(dm.ODTEnergy().value(out)) < float(dm.ODTEnergy().value(bad))


def test_fix_boundary_keeps_every_boundary_vertex(square_mesh):
    sol = dm.optimize(
        square_mesh, "odt", "lbfgs", max_steps=30, domain=dm.unit_square(), fix_boundary=True
    )
    b = np.asarray(square_mesh.vertex_kind) != K.INTERIOR
    assert np.array_equal(np.asarray(sol.mesh.points)[b], np.asarray(square_mesh.points)[b])


def test_memory_policy_is_recorded(square_mesh):
    reset = dm.optimize(
        square_mesh, "odt", "lbfgs", max_steps=40, domain=dm.unit_square(), memory="reset"
    )
    keep = dm.optimize(square_mesh, "odt", "lbfgs", max_steps=40, domain=dm.unit_square())
    assert reset.history["reset"].sum() > 0
    assert keep.history["reset"].sum() == 0
    assert np.array_equal(reset.history["reset"] > 0, reset.history["flips"] > 0)
    valid_history(keep)


def test_max_steps_result_and_history_shape(square_mesh):
    sol = dm.optimize(square_mesh, "odt", max_steps=3, rtol=1e-15, warm_start=0)
    assert sol.result == dm.Result.MAX_STEPS_REACHED and sol.n_steps == 3
    assert all(len(v) == 4 for v in sol.history.values())
    assert set(sol.history) == set(dm.HISTORY_KEYS)


def test_chunks_compile_once_and_match_one_call(square_mesh):
    opt = dm.make_optimizer(square_mesh, "odt", max_steps=12)

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(opt, carry, stop):
        return opt.run(carry, stop)

    carry = opt.init(square_mesh)
    for stop in (3, 6, 9, 12):  # connectivity changes between chunks; no retrace
        carry = run(opt, carry, jnp.int32(stop))
    # the raw loop does not renumber the vertices; optimize(reorder=False) neither
    # make_optimizer runs the method alone; optimize's warm start is a stage before it
    whole = dm.optimize(square_mesh, "odt", max_steps=12, reorder=False, warm_start=0)
    assert np.array_equal(np.asarray(carry.mesh.triangles), np.asarray(whole.mesh.triangles))
    assert np.allclose(
        np.asarray(carry.mesh.points), np.asarray(whole.mesh.points), rtol=0, atol=1e-15
    )
    seen = []
    dm.optimize(
        square_mesh,
        "odt",
        max_steps=12,
        chunk=4,
        progress=lambda k, e: seen.append(k),
        warm_start=0,
    )
    assert seen == [4, 8, 12]


def test_step_counts_tolerances_and_rounded_areas_reuse_the_compiled_loop(square_mesh):
    # seed 3's area rounds to another scale (2|Omega|/N) than seed 0's: with the scale a
    # Python float (static) this was a second compilation of the same loop
    other = dm.initial_mesh(dm.unit_square(), 300, kind="random", seed=3)
    runs = [
        (square_mesh, dict(max_steps=12)),
        (square_mesh, dict(max_steps=7, rtol=1e-9, gtol=1e-12, xtol=1e-14, safety=0.8)),
        (other, dict(max_steps=300, relaxation=1.5)),
    ]
    opts = [dm.make_optimizer(m, "odt", domain=dm.unit_square(), **kw) for m, kw in runs]
    assert len({float(o.problem.scale) for o in opts}) == 2
    assert len({o.history_size for o in opts}) == 1

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(opt, carry, stop):
        return opt.run(carry, stop)

    for (mesh, kw), opt in zip(runs, opts, strict=True):
        carry = run(opt, opt.init(mesh), jnp.int32(10_000))
        # the traced max_steps ends the loop where the static one did
        assert bool(carry.done)
        assert int(carry.k) == kw["max_steps"] or int(carry.result) != dm.Result.MAX_STEPS_REACHED
        assert int(carry.k) <= kw["max_steps"]
    # the traced relaxation is the one used: the second step (the first is cut by the
    # validity limit) is over-relaxed by 1.5, or not at all
    plain = eqx.tree_at(lambda o: o.method.search.relaxation, opts[2], np.float64(1.0))
    a = run(opts[2], opts[2].init(other), jnp.int32(3))
    b = run(plain, plain.init(other), jnp.int32(3))
    assert float(a.history["step_size"][2]) == 1.5
    assert float(b.history["step_size"][2]) == 1.0


def test_vmap_over_meshes_equals_loop():
    meshes = [dm.initial_mesh(dm.unit_square(), 120, kind="jittered", seed=s) for s in range(3)]
    opt = dm.make_optimizer(meshes[0], "odt", max_steps=15)
    batch = jax.tree.map(lambda *x: jnp.stack(x), *meshes)
    solve = eqx.filter_jit(lambda m: opt.solve(m))
    batched = eqx.filter_jit(lambda b: jax.vmap(lambda m: opt.solve(m))(b))(batch)
    bm, bres, bk = batched.mesh, batched.result, batched.n_steps
    for i, m in enumerate(meshes):
        one = solve(m)
        assert isinstance(one, dm.Solution)
        om, ores, ok = one.mesh, one.result, one.n_steps
        assert int(bres[i]) == int(ores) and int(bk[i]) == int(ok)
        assert np.array_equal(np.asarray(bm.triangles[i]), np.asarray(om.triangles))
        assert np.allclose(np.asarray(bm.points[i]), np.asarray(om.points), rtol=0, atol=1e-14)
        # the same Solution as optimize (which trims the history to n_steps + 1)
        ref = dm.optimize(m, "odt", max_steps=15, reorder=False, warm_start=0)
        assert ref.n_steps == int(ok) and ref.result == int(ores)
        n = ref.n_steps + 1
        for key in dm.HISTORY_KEYS:
            assert np.allclose(np.asarray(one.history[key][:n]), ref.history[key], atol=1e-14)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"method": "newton-raphson"}, "method"),
        ({"energy": "dirichlet"}, "energy"),
        ({"energy": "odt", "method": "cvt-lloyd"}, "cvt-lloyd"),
        ({"energy": "cvt", "method": "odt-fixed-point"}, "odt-fixed-point"),
        ({"rtol": 0.0}, "at least one"),
        ({"rtol": -1.0}, "rtol"),
        ({"gtol": float("nan")}, "gtol"),
        ({"max_steps": 0}, "max_steps"),
        ({"flip": "sometimes"}, "flip"),
        ({"memory": "forget"}, "memory"),
        ({"energy": "cvt", "flip": "never"}, "never"),
        ({"safety": 1.5}, "safety"),
        ({"domain": dm.rectangle(0.0, 0.0, 2.0, 1.0)}, "domain"),
    ],
)
def test_bad_arguments(square_mesh, kwargs, match):
    kwargs = {"energy": "odt", **kwargs}
    with pytest.raises((ValueError, TypeError), match=match):
        dm.optimize(square_mesh, **kwargs)


@pytest.mark.slow  # 34-45 s; tests/test_implicit.py checks the derivative in CI
def test_implicit_gradient_of_optimized_points_matches_rerun_differences():
    mesh0 = dm.initial_mesh(dm.unit_square(), 60, kind="jittered", seed=0)

    def rho(a):
        return dm.GaussianBumps([[0.4, 0.6]], [0.25], [a])

    def rerun(a, start, flip):
        return dm.optimize(
            start,
            "odt",
            "lbfgs",
            rho=rho(a),
            max_steps=400,
            rtol=1e-16,
            gtol=1e-14,
            fix_boundary=True,
            flip=flip,
        ).mesh.points

    a0 = 3.0
    final = dm.optimize(
        mesh0,
        "odt",
        "lbfgs",
        rho=rho(a0),
        max_steps=400,
        rtol=1e-16,
        gtol=1e-14,
        fix_boundary=True,
    ).mesh
    jac = jax.jacrev(lambda a: dm.optimized_points(final, dm.ODTEnergy(rho=rho(a))))(a0)
    i, j = np.unravel_index(np.argmax(np.abs(np.asarray(jac))), jac.shape)
    d_implicit = float(jac[i, j])
    assert abs(d_implicit) > 1e-3
    h = 1e-2
    # finite differences of re-running the whole optimisation at the final connectivity
    d_rerun = float(rerun(a0 + h, final, "never")[i, j] - rerun(a0 - h, final, "never")[i, j]) / (
        2 * h
    )
    assert d_implicit == pytest.approx(d_rerun, rel=3e-2)
    # and of re-solving with the same minimiser (no implicit differentiation involved)
    solve = lambda a: float(dm.optimized_points(final, dm.ODTEnergy(rho=rho(a)))[i, j])
    assert d_implicit == pytest.approx((solve(a0 + h) - solve(a0 - h)) / (2 * h), rel=3e-2)


# 27 s (CI time): a cross-check against an outside implementation; our L-BFGS is checked
# in CI by test_methods.py and test_unit_square_converges_valid_and_delaunay
@pytest.mark.slow
def test_jaxopt_lbfgs_cross_check():
    mesh = dm.initial_mesh(dm.unit_square(), 80, kind="jittered", seed=4)
    rho = dm.GaussianBumps([[0.4, 0.6]], [0.25], [3.0])
    sol = dm.optimize(
        mesh,
        "odt",
        "lbfgs",
        rho=rho,
        max_steps=300,
        rtol=1e-16,
        gtol=1e-13,
        fix_boundary=True,
        flip="never",
    )
    pts, e = dm.internal.jaxopt_minimize(mesh, dm.ODTEnergy(rho=rho))
    assert float(e) == pytest.approx(float(sol.history["energy"][-1]), rel=1e-10)
    assert float(jnp.abs(pts - sol.mesh.points).max()) < 1e-6


class _NaNAfterMoving(dm.AbstractEnergy):
    """The ODT energy, except NaN once any vertex has moved more than `limit` from where
    the run started: a run that diverges numerically after a few good steps."""

    inner: dm.ODTEnergy
    start: jax.Array
    limit: float
    rho: dm.AbstractDensity
    quad_degree: int = eqx.field(static=True)

    def __init__(self, mesh, limit):
        self.inner = dm.ODTEnergy()
        self.start = mesh.points
        self.limit = limit
        self.rho = self.inner.rho
        self.quad_degree = self.inner.quad_degree

    def __call__(self, points, mesh):
        e = self.inner(points, mesh)
        moved = jnp.max(jnp.linalg.norm(points - self.start, axis=1))
        return jnp.where(moved > self.limit, jnp.nan, e)

    def update(self, mesh):
        return self.inner.update(mesh)


def test_nan_region_stalls_with_the_last_valid_mesh(square_mesh):
    # every trial beyond the NaN boundary is rejected (objective +inf): the run stops
    # with a result code and a mesh on the finite side, never NaN
    energy = _NaNAfterMoving(square_mesh, limit=0.02)
    sol = dm.optimize(square_mesh, energy, "lbfgs", max_steps=300, domain=dm.unit_square())
    assert sol.result in (dm.Result.STALLED, dm.Result.MAX_STEPS_REACHED), sol.result_name
    p = np.asarray(sol.mesh.points)
    assert np.isfinite(p).all()
    assert np.linalg.norm(p - np.asarray(square_mesh.points), axis=1).max() <= 0.02
    assert np.isfinite(sol.history["energy"]).all()
    assert float(energy.value(sol.mesh)) < float(energy.value(square_mesh))
    valid_history(sol)


def test_nonfinite_energy_returns_result_code_and_last_finite_mesh(square_mesh):
    energy = _NaNAfterMoving(square_mesh, limit=-1.0)  # NaN from the start
    sol = dm.optimize(square_mesh, energy, "lbfgs", max_steps=50, domain=dm.unit_square())
    assert sol.result == dm.Result.NONFINITE, sol.result_name
    assert sol.n_steps == 1
    assert np.array_equal(np.asarray(sol.mesh.points), np.asarray(square_mesh.points))
    assert np.array_equal(np.asarray(sol.mesh.triangles), np.asarray(square_mesh.triangles))
