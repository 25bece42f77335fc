"""Implicit differentiation of the optimised points (`dm.optimized_points`): against
central finite differences of re-solving (ODT: a parameter of `u` and of the density;
CVT: the density), against the dense implicit-function-theorem formula on a tiny mesh
(`jax.hessian`), across an edge flip, and its failures (an error naming `linear_max_steps`
when the derivative's linear solve does not converge, the forward solve's result code,
bad arguments).

The connectivity is frozen in `optimized_points`; the re-runs use `flip="never"` (ODT) or
check that the connectivity did not change (CVT), so both differentiate the same map.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import tri_set

import diffmesh as dm
import diffmesh._implicit as implicit
from diffmesh import VertexKind as K


TIGHT = dict(max_steps=400, rtol=1e-16, gtol=1e-14, fix_boundary=True)
RESOLVE = dict(rtol=1e-13, atol=1e-15)  # re-solves for finite differences


def _compare(jac, fd, *, rel, n_largest=8):
    """Every entry to `rel` of the largest, and the `n_largest` entries each to `rel`."""
    jac, fd = np.asarray(jac).ravel(), np.asarray(fd).ravel()
    scale = np.abs(jac).max()
    assert np.abs(jac - fd).max() <= rel * scale
    top = np.argsort(-np.abs(jac))[:n_largest]
    assert np.abs(jac[top]).min() > 0.5 * scale  # several genuinely large entries
    np.testing.assert_allclose(jac[top], fd[top], rtol=rel)


def _bump(a):
    return dm.GaussianBumps([[0.4, 0.6]], [0.25], [a])


def _resolve_fd(mesh, energy, theta, h):
    """Central differences of re-solving at the connectivity of `mesh`."""
    plus = dm.optimized_points(mesh, energy(theta + h), **RESOLVE)
    minus = dm.optimized_points(mesh, energy(theta - h), **RESOLVE)
    return (np.asarray(plus) - np.asarray(minus)) / (2 * h)


@pytest.fixture(scope="module")
def small_mesh():
    return dm.initial_mesh(dm.unit_square(), 40, kind="jittered", seed=0)


@pytest.mark.slow  # 20 s; CI checks the density derivative against re-solves below
def test_jacobian_in_a_u_parameter_matches_rerun_differences():
    """u(x) = exp(|x|^2 / s): its Hessian varies over the square, so the optimal points
    depend on s. Finite differences of the whole `optimize` loop (L-BFGS in diffmesh's
    loop, not the Newton-CG + implicit adjoint of `optimized_points`)."""
    mesh = dm.initial_mesh(dm.unit_square(), 60, kind="jittered", seed=0)
    s0, h = 0.7, 1e-3

    def energy(s):
        return dm.ODTEnergy(u=dm.ExpSquaredNorm(s))

    p0, jac = jax.jvp(lambda s: dm.optimized_points(mesh, energy(s)), (s0,), (1.0,))
    jac = np.asarray(jac)
    free = np.asarray(mesh.vertex_kind) == K.INTERIOR
    assert jac.shape == (mesh.n_points, 2)
    assert np.array_equal(jac[~free], np.zeros_like(jac[~free]))  # boundary held fixed
    assert np.abs(jac).max() > 1e-2

    def rerun(s):
        sol = dm.optimize(mesh, energy(s), "lbfgs", flip="never", **TIGHT)
        assert tri_set(sol.mesh.triangles) == tri_set(mesh.triangles)
        return np.asarray(sol.mesh.points)

    plus, minus = rerun(s0 + h), rerun(s0 - h)
    # the re-runs bracket the implicit solve's own minimiser (O(h^2) apart)
    assert np.abs(0.5 * (plus + minus) - np.asarray(p0)).max() < 1e-5
    # measured: max |jac - fd| = 1.3e-4 of the largest entry
    _compare(jac, (plus - minus) / (2 * h), rel=2e-3)


def test_odt_density_derivative_matches_resolve_differences(small_mesh):
    a0, h = 3.0, 1e-4

    def energy(a):
        return dm.ODTEnergy(rho=_bump(a))

    final = small_mesh.with_points(dm.optimized_points(small_mesh, energy(a0), **RESOLVE))
    _, jac = jax.jvp(lambda a: dm.optimized_points(final, energy(a)), (a0,), (1.0,))
    assert np.abs(jac).max() > 1e-3
    _compare(jac, _resolve_fd(final, energy, a0, h), rel=1e-4)


def test_trace_boundary_moves_with_the_density_and_its_derivative_says_so(small_mesh):
    """`boundary="trace"`: the sliding vertices go to `trace_targets(mesh, rho)` before
    the interior is minimised. On a mesh `optimize` optimised (default boundary, the
    trace) they are already there, so the forward points are `"hold"`'s; the derivative
    adds the boundary's response to rho, checked against central differences of
    re-solving, and it differs from `"hold"`'s by far more than that check's error."""
    a0, h = 3.0, 1e-4

    def energy(a):
        return dm.ODTEnergy(rho=dm.GaussianBumps([[0.15, 0.6]], [0.2], [a]))

    final = dm.optimize(small_mesh, energy(a0), max_steps=300).mesh
    sliding = np.asarray(final.vertex_kind) == K.SLIDING
    assert sliding.sum() >= 8
    held = dm.optimized_points(final, energy(a0), **RESOLVE)
    traced = dm.optimized_points(final, energy(a0), boundary="trace", **RESOLVE)
    np.testing.assert_allclose(np.asarray(traced), np.asarray(held), rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        np.asarray(traced)[sliding], np.asarray(final.points)[sliding], rtol=0, atol=1e-12
    )

    final = final.with_points(traced)

    def solve(a, boundary):
        return dm.optimized_points(final, energy(a), boundary=boundary)

    _, jac = jax.jvp(lambda a: solve(a, "trace"), (a0,), (1.0,))
    _, jac_hold = jax.jvp(lambda a: solve(a, "hold"), (a0,), (1.0,))
    plus = dm.optimized_points(final, energy(a0 + h), boundary="trace", **RESOLVE)
    minus = dm.optimized_points(final, energy(a0 - h), boundary="trace", **RESOLVE)
    fd = (np.asarray(plus) - np.asarray(minus)) / (2 * h)
    _compare(jac, fd, rel=1e-4)
    jac, jac_hold = np.asarray(jac), np.asarray(jac_hold)
    assert np.abs(jac[sliding]).max() > 0.1 * np.abs(jac).max()  # the boundary moves
    assert np.all(jac_hold[sliding] == 0)
    assert np.abs(jac - jac_hold).max() > 1e3 * np.abs(jac - fd).max()


@pytest.mark.slow
def test_cvt_density_derivative_matches_resolve_differences(small_mesh):
    """Slow: compiling the CVT energy's Hessian-vector product takes minutes on one
    core. From `optimize`'s mesh: from the jittered start the CVT fan energy at frozen
    (non-Delaunay) connectivity is no good model, and Newton may fail there."""
    domain = dm.unit_square()
    a0, h = 3.0, 1e-4

    def energy(a):
        return dm.CVTEnergy(rho=_bump(a), domain=domain)

    final = dm.optimize(small_mesh, energy(a0), "lbfgs", domain=domain, **TIGHT).mesh
    _, jac = jax.jvp(lambda a: dm.optimized_points(final, energy(a)), (a0,), (1.0,))
    assert np.abs(jac).max() > 1e-3
    _compare(jac, _resolve_fd(final, energy, a0, h), rel=1e-4)


def test_matches_the_dense_implicit_formula_on_a_tiny_mesh():
    """The oracle: $-(\\nabla^2_y E)^{-1}\\,\\partial_\\theta \\nabla_y E$ with the Hessian
    formed by `jax.hessian` and solved densely, at the returned points; both the
    forward (`jvp`) and the reverse (`grad` of a scalar) derivative."""
    mesh = dm.initial_mesh(dm.unit_square(), 24, kind="jittered", seed=3)
    free = np.flatnonzero(np.asarray(mesh.vertex_kind) == K.INTERIOR)
    a0 = 2.0

    def energy(a):
        return dm.ODTEnergy(rho=_bump(a))

    pts, jac = jax.jvp(lambda a: dm.optimized_points(mesh, energy(a)), (a0,), (1.0,))

    def f(y, a):
        return energy(a)(pts.at[free].set(y.reshape(-1, 2)), mesh)

    y = pts[free].reshape(-1)
    hess = np.asarray(jax.hessian(f)(y, a0))
    mixed = np.asarray(jax.jacfwd(jax.grad(f), argnums=1)(y, a0))
    dense = -np.linalg.solve(hess, mixed).reshape(-1, 2)
    jac = np.asarray(jac)
    scale = np.abs(dense).max()
    assert scale > 1e-3
    assert np.abs(jac[free] - dense).max() <= 1e-5 * scale

    w = jnp.asarray(np.random.default_rng(0).standard_normal(pts.shape))
    g = jax.grad(lambda a: jnp.sum(w * dm.optimized_points(mesh, energy(a))))(a0)
    assert float(g) == pytest.approx(float(np.sum(np.asarray(w)[free] * dense)), rel=1e-5)


@pytest.mark.slow
def test_derivative_across_a_flip_is_each_sides():
    """ODT with $u = x^2 + t y^2$ on a 30-vertex mesh: `optimize` (with flips) from the
    same start ends at different connectivities for t = 1.40 and t = 1.45 (an edge
    flips between them). On each side the implicit derivative is that side's
    connectivity's (central differences of re-solving with it, and `optimize` keeps
    that connectivity for t +- h), and the two sides' derivatives differ by far more
    than one side's derivative changes over the same interval: the jump at the flip."""
    mesh0 = dm.initial_mesh(dm.unit_square(), 30, kind="jittered", seed=0)
    h = 1e-4

    def energy(t):
        return dm.ODTEnergy(u=dm.QuadraticForm([[1.0, 0.0], [0.0, t]]))

    def jvp(mesh, t):
        return np.asarray(jax.jvp(lambda t: dm.optimized_points(mesh, energy(t)), (t,), (1.0,))[1])

    sides, derivs = {}, {}
    for t in (1.40, 1.45):
        mesh = dm.optimize(mesh0, energy(t), "lbfgs", **TIGHT).mesh
        tris = tri_set(mesh.triangles)
        for dt in (-h, h):  # the connectivity holds on both sides of t
            assert (
                tri_set(dm.optimize(mesh, energy(t + dt), "lbfgs", **TIGHT).mesh.triangles) == tris
            )
        derivs[t] = jvp(mesh, t)
        _compare(derivs[t], _resolve_fd(mesh, energy, t, h), rel=1e-4, n_largest=3)
        sides[t] = mesh
    assert tri_set(sides[1.40].triangles) != tri_set(sides[1.45].triangles)
    # the 1.40 side's branch, continued (frozen) to 1.45: its derivative changes little
    continued = sides[1.40].with_points(dm.optimized_points(sides[1.40], energy(1.45)))
    smooth = np.abs(jvp(continued, 1.45) - derivs[1.40]).max()
    jump = np.abs(derivs[1.45] - derivs[1.40]).max()
    # measured: jump 1.2e-2 (the largest derivative is 1.0e-2), smooth change 2.9e-4
    assert jump > 10 * smooth


def test_linear_solve_that_does_not_converge_raises_naming_the_option(small_mesh):
    """Never a wrong number: the derivative's CG stopped by `linear_max_steps` raises
    with a message naming that option (NaN is refused by lineax inside
    `ImplicitAdjoint`), while the points themselves come back."""
    energy = dm.ODTEnergy(rho=_bump(3.0))
    final = small_mesh.with_points(dm.optimized_points(small_mesh, energy))

    def jac(a, **kw):
        return jax.jvp(
            lambda a: dm.optimized_points(final, dm.ODTEnergy(rho=_bump(a)), **kw), (a,), (1.0,)
        )

    with pytest.raises(Exception, match="linear_max_steps"):
        jax.block_until_ready(jac(3.0, linear_max_steps=2))
    pts = dm.optimized_points(final, energy, linear_max_steps=2)
    assert np.all(np.isfinite(np.asarray(pts)))


_NAN_MODE = """
import jax, numpy as np, diffmesh as dm
mesh = dm.initial_mesh(dm.unit_square(), 40, kind="jittered", seed=0)
bump = lambda a: dm.GaussianBumps([[0.4, 0.6]], [0.25], [a])
final = mesh.with_points(dm.optimized_points(mesh, dm.ODTEnergy(rho=bump(3.0))))
f = lambda a, k: dm.optimized_points(final, dm.ODTEnergy(rho=bump(a)), linear_max_steps=k)
i = int(np.flatnonzero(np.asarray(final.vertex_kind) == dm.VertexKind.INTERIOR)[0])
out = {}
for k in (2, 10_000):
    out[f"jvp{k}"] = np.asarray(jax.jvp(lambda a: f(a, k), (3.0,), (1.0,))[1])
    out[f"grad{k}"] = np.asarray(jax.grad(lambda a: f(a, k)[i, 0])(3.0))
    out[f"points{k}"] = np.asarray(f(3.0, k))
np.savez(OUT, **out)
"""


def test_equinox_nan_mode_gives_nan_derivatives(tmp_path):
    """With `EQX_ON_ERROR=nan` (equinox's switch for every check inside `jit`) the
    derivative whose CG stopped short is NaN in forward and reverse mode, never a
    number; with enough iterations the same program gives finite derivatives; the
    points are finite either way. (By default the same solve raises, naming
    `linear_max_steps`: the test above.)"""
    import os
    import subprocess
    import sys

    out = tmp_path / "nan.npz"
    env = dict(os.environ, EQX_ON_ERROR="nan", JAX_ENABLE_X64="1")
    subprocess.run(
        [sys.executable, "-c", _NAN_MODE.replace("OUT", repr(str(out)))], check=True, env=env
    )
    r = np.load(out)
    interior = (
        np.asarray(dm.initial_mesh(dm.unit_square(), 40, kind="jittered", seed=0).vertex_kind)
        == K.INTERIOR
    )
    assert np.isnan(r["jvp2"][interior]).all() and np.isnan(r["grad2"])
    assert np.isfinite(r["jvp10000"]).all() and np.isfinite(r["grad10000"])
    assert np.abs(r["jvp10000"]).max() > 0
    assert np.isfinite(r["points2"]).all()
    # the forward Newton steps' CG is truncated there too; both converge (rtol 1e-8)
    np.testing.assert_allclose(r["points2"], r["points10000"], atol=1e-8)


def test_forward_failure_raises_or_returns_its_result(small_mesh):
    energy = dm.ODTEnergy(rho=_bump(3.0))
    with pytest.raises(Exception, match="max_steps"):
        jax.block_until_ready(dm.optimized_points(small_mesh, energy, max_steps=1))
    sol = dm.optimized_points(small_mesh, energy, max_steps=1, full_output=True)
    assert isinstance(sol, implicit.ImplicitSolution)
    assert sol.result == optx.RESULTS.nonlinear_max_steps_reached
    assert "max_steps" in sol.message
    assert int(sol.n_steps) == 1 and int(sol.n_hvp) > 0
    ok = dm.optimized_points(small_mesh, energy, full_output=True)
    assert ok.result == optx.RESULTS.successful and ok.message == ""
    assert 1 < int(ok.n_steps) < 20


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"rtol": -1.0}, "rtol"),
        ({"rtol": 0.0, "atol": 0.0}, "atol"),
        ({"max_steps": 0}, "max_steps"),
        ({"max_steps": 2.5}, "max_steps"),
        ({"linear_rtol": 1.0}, "linear_rtol"),
        ({"linear_rtol": float("nan")}, "linear_rtol"),
        ({"linear_atol": -1e-3}, "linear_atol"),
        ({"linear_max_steps": 0}, "linear_max_steps"),
        ({"linear_max_steps": True}, "linear_max_steps"),
        ({"forcing": 0.0}, "forcing"),
        ({"forcing": 1.0}, "forcing"),
        ({"full_output": 1}, "full_output"),
        ({"boundary": "slide"}, "boundary"),
    ],
)
def test_bad_arguments(small_mesh, kwargs, match):
    # a ValueError naming the argument (the tests' runtime type checks raise a TypeError
    # naming it first for the wrong types)
    with pytest.raises((ValueError, TypeError), match=match):
        dm.optimized_points(small_mesh, dm.ODTEnergy(), **kwargs)


def test_new_parameters_do_not_retrace(small_mesh, monkeypatch):
    counted = eqx.debug.assert_max_traces(implicit._solve_impl, max_traces=1)
    monkeypatch.setattr(implicit, "_solve", eqx.filter_jit(counted))
    for a in (3.0, 3.1, 2.9):
        dm.optimized_points(small_mesh, dm.ODTEnergy(rho=_bump(a)))
    assert eqx.debug.get_num_traces(counted) == 1


def test_new_meshes_of_one_size_do_not_retrace(monkeypatch):
    """A loop that re-optimises and differentiates sees a new connectivity each time: its
    colourings and aggregates differ (checked), and neither the solve nor its derivative
    recompiles. With aggregates of 8 vertices the coarse level (padded) is in use, and
    the derivative still matches re-solves."""
    monkeypatch.setattr(implicit, "AGGREGATE_SIZE", 8)
    counted = eqx.debug.assert_max_traces(implicit._solve_impl, max_traces=1)
    monkeypatch.setattr(implicit, "_solve", eqx.filter_jit(counted))
    a0, h = 3.0, 1e-4

    def energy(a):
        return dm.ODTEnergy(rho=_bump(a))

    # two jittered starts from which Newton converges (from seed 3 it does not)
    meshes = [dm.initial_mesh(dm.unit_square(), 100, kind="jittered", seed=s) for s in (1, 2)]
    assert len({(m.n_points, m.n_triangles) for m in meshes}) == 1
    found = set()
    for mesh in meshes:
        free = np.flatnonzero(np.asarray(mesh.vertex_kind) == K.INTERIOR)
        pr = implicit.probes(mesh, free)
        assert pr.owner is not None  # the coarse level
        k = int(np.asarray(pr.aggregate).max()) + 1
        found.add((int(pr.n_colours), int(pr.n_aggregate_colours), k))
        final = mesh.with_points(dm.optimized_points(mesh, energy(a0), **RESOLVE))
        # the options of the re-solves: other options are another (static) program
        _, jac = jax.jvp(
            lambda a, m=final: dm.optimized_points(m, energy(a), **RESOLVE), (a0,), (1.0,)
        )
        _compare(jac, _resolve_fd(final, energy, a0, h), rel=1e-4)
    assert len(found) > 1, found  # the static fields of before would have retraced
    assert eqx.debug.get_num_traces(counted) == 1


@pytest.mark.parametrize("rho", [None, "bumps"])
def test_assembled_hessian_equals_hessian_vector_products(small_mesh, rho):
    """`ElementHessian` (the triangles' 6x6 blocks, what `optimized_points` uses for a
    sum-of-triangles energy) against autodiff's Hessian-vector product of the whole
    energy over the free vertices, and its diagonal blocks against `block_jacobi`'s probes
    of that product. CVT is not a sum of per-triangle terms and keeps the products."""
    energy = dm.ODTEnergy(rho=None if rho is None else _bump(3.0))
    assert energy.sum_of_triangles and not dm.CVTEnergy().sum_of_triangles
    free = implicit._free_index(small_mesh)
    y = small_mesh.points[free]

    def objective(y):
        return energy(small_mesh.points.at[free].set(y), small_mesh)

    op = implicit.element_hessian(energy, small_mesh.points, small_mesh, jnp.asarray(free))
    rng = np.random.default_rng(1)
    for _ in range(3):
        v = jnp.asarray(rng.normal(size=y.shape))
        hv = jax.jvp(jax.grad(objective), (y,), (v,))[1]
        np.testing.assert_allclose(np.asarray(op.mv(v)), np.asarray(hv), rtol=1e-10, atol=1e-12)
    colour, n_colours = implicit.vertex_colouring(small_mesh, free)
    _, hvp = jax.linearize(jax.grad(objective), y)
    probed = implicit.block_jacobi(hvp, jnp.asarray(colour), n_colours, y)
    np.testing.assert_allclose(
        np.asarray(implicit._invert_blocks(op.diagonal_blocks())), np.asarray(probed), rtol=1e-9
    )


def test_vertex_colouring_separates_neighbours(small_mesh):
    free = np.flatnonzero(np.asarray(small_mesh.vertex_kind) == K.INTERIOR)
    colour, n = implicit.vertex_colouring(small_mesh, free)
    pos = np.full(small_mesh.n_points, -1)
    pos[free] = np.arange(free.size)
    tri = np.asarray(small_mesh.triangles)
    for a, b in [(0, 1), (1, 2), (2, 0)]:
        i, j = pos[tri[:, a]], pos[tri[:, b]]
        both = (i >= 0) & (j >= 0)
        assert np.all(colour[i[both]] != colour[j[both]])
    assert set(colour.tolist()) == set(range(n)) and n <= 8


@pytest.mark.slow
def test_jacobian_for_the_cvt_density_matches_rerun_differences():
    """CVT with a Gaussian bump of amplitude a, against finite differences of the whole
    `optimize` loop (L-BFGS)."""
    domain = dm.unit_square()
    mesh0 = dm.initial_mesh(domain, 60, kind="jittered", seed=0)
    a0, h = 3.0, 1e-2

    def energy(a):
        return dm.CVTEnergy(rho=_bump(a), domain=domain)

    final = dm.optimize(mesh0, energy(a0), "lbfgs", domain=domain, **TIGHT).mesh
    _, jac = jax.jvp(lambda a: dm.optimized_points(final, energy(a)), (a0,), (1.0,))
    assert np.abs(jac).max() > 1e-3

    def rerun(a):
        sol = dm.optimize(final, energy(a), "lbfgs", domain=domain, **TIGHT)
        assert tri_set(sol.mesh.triangles) == tri_set(final.triangles)
        return np.asarray(sol.mesh.points)

    _compare(jac, (rerun(a0 + h) - rerun(a0 - h)) / (2 * h), rel=5e-3)
