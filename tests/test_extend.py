"""Extending diffmesh: a user energy with its own fused kernel runs through the loop
without any change to the solver (`_solve.py`), and the loop's pieces are typed."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffmesh as dm


TRACED = {"fused": 0}


class SpringEnergy(dm.AbstractEnergy):
    """$E = \\sum_{edges} \\|p_i - p_j\\|^2$ (each interior edge twice, boundary edges once);
    its fixed-point map is Laplacian smoothing (the mean of the neighbours, weighted by
    the edge counts)."""

    rho: dm.AbstractDensity
    quad_degree: int = eqx.field(static=True)
    fixed_point_method = "fixed-point"

    def __init__(self):
        self.rho = dm.Uniform(1.0)
        self.quad_degree = 1

    def _edges(self, mesh):
        t = mesh.triangles
        return jnp.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])

    def __call__(self, points, mesh):
        e = self._edges(mesh)
        d = points[e[:, 0]] - points[e[:, 1]]
        return jnp.sum(d * d)

    def update(self, mesh):
        e = self._edges(mesh)
        n = mesh.n_points
        p = mesh.points
        both = jnp.concatenate([e, e[:, ::-1]])
        s = jnp.zeros_like(p).at[both[:, 0]].add(p[both[:, 1]])
        c = jnp.zeros(n, p.dtype).at[both[:, 0]].add(1.0)
        return s / c[:, None]

    def value_grad_update(self, mesh, *, fixed_boundary=False, with_update=True):
        # the fused kernel: one pass over the edges gives all three
        TRACED["fused"] += 1
        e = self._edges(mesh)
        p = mesh.points
        d = p[e[:, 0]] - p[e[:, 1]]
        both = jnp.concatenate([e, e[:, ::-1]])
        s = jnp.zeros_like(p).at[both[:, 0]].add(p[both[:, 1]])
        c = jnp.zeros(p.shape[0], p.dtype).at[both[:, 0]].add(1.0)
        g = 2.0 * (c[:, None] * p - s)
        return jnp.sum(d * d), g, (s / c[:, None]) if with_update else None


@pytest.fixture(scope="module")
def mesh():
    return dm.initial_mesh(dm.unit_square(), 150, kind="jittered", seed=11)


def test_user_energy_with_a_fused_path_runs_through_the_loop(mesh):
    energy = SpringEnergy()
    # the fused kernel agrees with autodiff and the reference update
    e, g, u = energy.value_grad_update(mesh)
    er, gr, ur = dm.internal.autodiff_value_grad_update(energy, mesh)
    assert float(e) == pytest.approx(float(er), rel=1e-13)
    assert np.allclose(np.asarray(g), np.asarray(gr), rtol=0, atol=1e-12)
    assert np.allclose(np.asarray(u), np.asarray(ur), rtol=0, atol=1e-14)
    kw = dict(max_steps=15, fix_boundary=True, flip="never", reorder=False)
    TRACED["fused"] = 0
    fast = dm.optimize(mesh, energy, **kw)  # default method: the energy's fixed point
    assert TRACED["fused"] > 0  # the loop called the energy's own kernel
    TRACED["fused"] = 0
    ref = dm.optimize(mesh, energy, "fixed-point", fast=False, **kw)
    assert TRACED["fused"] == 0  # fast=False: autodiff and update only
    assert fast.n_steps == ref.n_steps
    assert np.allclose(np.asarray(fast.mesh.points), np.asarray(ref.mesh.points), atol=1e-12)
    h = fast.history["energy"]
    assert h[-1] < 0.9 * h[0] and np.all(np.diff(h) <= 1e-12 * h[0])
    assert int(dm.count_inverted(fast.mesh)) == 0
    # the quasi-Newton path takes the same kernel
    TRACED["fused"] = 0
    lb = dm.optimize(mesh, energy, "lbfgs", **kw)
    assert TRACED["fused"] > 0 and lb.history["energy"][-1] < h[0]


def test_named_fixed_points_need_their_energy(mesh):
    with pytest.raises(ValueError, match="odt-fixed-point"):
        dm.make_optimizer(mesh, SpringEnergy(), "odt-fixed-point")
    assert dm.default_method(SpringEnergy()) == "fixed-point"


def test_loop_state_is_typed_and_solve_returns_a_solution(mesh):
    opt = dm.make_optimizer(mesh, "odt", max_steps=4)
    state = eqx.filter_jit(opt.init)(mesh)
    assert isinstance(state, dm.internal.LoopState)
    assert isinstance(opt.method, dm.internal.FixedPoint)
    # the robust L-BFGS by default; optimistix's own with robust=False
    assert isinstance(dm.make_optimizer(mesh, "odt", "lbfgs").method, dm.internal.Safeguarded)
    plain = dm.make_optimizer(mesh, "odt", "lbfgs", robust=False)
    assert isinstance(plain.method, dm.internal.Minimiser)
    sol = eqx.filter_jit(opt.solve)(mesh)
    assert isinstance(sol, dm.Solution) and int(sol.n_steps) == 4
    # buffers of `history_size` (one compiled loop for every max_steps below it), filled
    # through iteration n_steps and zero after
    energy = np.asarray(sol.history["energy"])
    assert energy.shape == (opt.history_size,) and opt.history_size >= 5
    assert np.all(energy[:5] > 0) and np.all(energy[5:] == 0)
    assert dm.Result(int(sol.result)).message


def test_options_object_serves_optimize_and_refuses_bad_values(mesh):
    opts = dm.SolverOptions(max_steps=5, rtol=0.0, gtol=1e-300, warm_start=0)
    a = dm.optimize(mesh, "odt", options=opts, reorder=False)
    b = dm.optimize(mesh, "odt", max_steps=5, rtol=0.0, gtol=1e-300, reorder=False, warm_start=0)
    assert a.n_steps == b.n_steps == 5
    assert np.array_equal(np.asarray(a.mesh.points), np.asarray(b.mesh.points))
    with pytest.raises(ValueError, match="safety"):
        dm.SolverOptions(safety=2.0)
    with pytest.raises(TypeError, match="unknown option"):
        dm.optimize(mesh, "odt", max_stpes=3)
    with pytest.raises(TypeError, match="not both"):
        dm.optimize(mesh, "odt", options=opts, max_steps=3)


def test_deprecated_names_warn_and_still_work(mesh):
    with pytest.warns(DeprecationWarning, match="internal"):
        f = dm.odt_closed_form_fused
    assert f is dm.internal.odt_closed_form_fused
    with pytest.warns(DeprecationWarning, match="quad_degree"):
        e = dm.ODTEnergy(degree=3)
    assert e.quad_degree == 3
    with pytest.warns(DeprecationWarning, match="mesh"):
        old = dm.odt_energy(mesh.points, mesh.triangles)
    assert float(old) == float(dm.odt_energy(mesh.points, mesh))
    with pytest.warns(DeprecationWarning, match="quad_degree"):
        dm.optimize(mesh, "odt", max_steps=1, degree=4)
    with pytest.warns(DeprecationWarning, match="quad_degree"):
        q_old = dm.interpolation_error(mesh, dm.SquaredNorm(), 2, degree=4)
    assert float(q_old) == float(dm.interpolation_error(mesh, dm.SquaredNorm(), 2, quad_degree=4))
    with pytest.warns(DeprecationWarning, match="quad_degree"):
        i_old = dm.integrate(mesh, lambda x: x[..., 0] ** 2, degree=3)
    assert float(i_old) == float(dm.integrate(mesh, lambda x: x[..., 0] ** 2, 3))
    with pytest.raises(AttributeError):
        dm.no_such_name  # noqa: B018


def test_public_namespace_has_no_kernels():
    for name in (
        "odt_closed_form_fused",
        "loop_metrics",
        "flip_to_delaunay_reference",
        "jaxopt_minimize",
        "vertex_rings",
        "halfplanes",
        "cell_moments",
        "default_clip_capacity",
        "fan_moments",
    ):
        assert name not in dir(dm) or name in dm._MOVED
        assert hasattr(dm.internal, name)
    assert jax.config.jax_enable_x64


def test_no_docstring_holds_a_control_character():
    """A `\\r`, `\\a`, `\\b`, `\\f` or `\\v` in a docstring is a TeX command written with one
    backslash in a non-raw string ($\\rho$ became a carriage return in two docstrings);
    every module, class, function and method of the package is read."""
    import importlib
    import inspect
    import pkgutil

    bad = []
    for info in pkgutil.walk_packages(dm.__path__, "diffmesh."):
        mod = importlib.import_module(info.name)
        objects = [(info.name, mod)]
        for name, obj in vars(mod).items():
            objects.append((f"{info.name}.{name}", obj))
            if inspect.isclass(obj):
                objects += [(f"{info.name}.{name}.{k}", v) for k, v in vars(obj).items()]
        for where, obj in objects:
            doc = getattr(obj, "__doc__", None)
            if isinstance(doc, str) and any(c in doc for c in "\r\a\b\f\v"):
                bad.append(where)
    assert bad == []
