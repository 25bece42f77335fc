"""Every optimisation method with every energy it accepts, on one small mesh: monotone
energy, valid at every iteration, exactly Delaunay at the end (tests/helpers.py's exact
oracle), boundary vertices where their tags say, and stationarity where the run reports
success. Also the sliding boundary, and nonlinear CG against gradient descent.

The runs are cached per configuration, so the tests that judge one run from several
sides share it (its time is reported under the first test that asks for it).
"""

import functools

import numpy as np
import pytest
from helpers import assert_exact_delaunay, internal

import diffmesh as dm
from diffmesh import VertexKind as K


# the size of the other loop tests' starts (test_optimize, test_checkpoint, test_fast):
# one shape, so their loops that share a configuration share one compiled program
N = 300
MAX_STEPS = 150
DOMAIN = dm.unit_square()
FLIP_RTOL = internal.DEFAULT_RTOL


@functools.cache
def start_mesh() -> dm.Mesh:
    return dm.initial_mesh(DOMAIN, N, kind="random", seed=3)


@functools.cache
def _solve(energy, method, items):
    # each method's own loop from the start: no ODT warm start (tested in test_quality)
    kw = {"warm_start": 0, **dict(items)}
    return dm.optimize(start_mesh(), energy, method, domain=DOMAIN, max_steps=MAX_STEPS, **kw)


def solve(energy, method, **options):
    return _solve(energy, method, tuple(sorted(options.items())))


# Which energy each method takes: the fixed-point methods only their own
RUNS = [
    ("odt", "odt-fixed-point"),
    ("cvt", "cvt-lloyd"),
    ("odt", "fixed-point"),  # the generic fixed point: the ODT update for the ODT energy
    *(
        (e, m)
        for m in ("lbfgs", "bfgs", "nonlinear-cg", "gradient-descent")
        for e in ("odt", "cvt")
    ),
]
# compile time dominates (~3-6 s per ODT run, ~10-20 s per CVT run on 2 busy cores): of
# the CVT runs only the default method's (L-BFGS) runs in CI
SLOW = {
    ("cvt", "cvt-lloyd"),
    ("cvt", "bfgs"),
    ("cvt", "nonlinear-cg"),
    ("cvt", "gradient-descent"),
    ("odt", "fixed-point"),
}
PARAMS = [
    pytest.param(e, m, id=f"{e}-{m}", marks=[pytest.mark.slow] if (e, m) in SLOW else [])
    for e, m in RUNS
]
# Configurations that must converge (rtol = 1e-10) within MAX_STEPS at N = 300: the
# quasi-Newton methods on ODT took 61 (L-BFGS) and 63 (BFGS) steps when measured
# (49-106 at N = 200, before the start was shared with tests/test_optimize.py's size).
# The robust (default) nonlinear CG does not: measured 150 steps at both sizes
# (optimistix's own, robust=False, converged in under 150 at N = 200).
MUST_CONVERGE = {("odt", "lbfgs"), ("odt", "bfgs")}


def test_every_method_is_covered():
    assert {m for _, m in RUNS} == set(dm.METHODS)


def test_the_default_methods_are_the_robust_ones():
    """`method=None` runs the ODT fixed point for ODT and the safeguarded L-BFGS for CVT
    (Lloyd stays `"cvt-lloyd"`): the default run is the named run, iterate for iterate,
    and a different one from Lloyd's."""
    assert dm.default_method("odt") == dm.default_method(dm.ODTEnergy()) == "odt-fixed-point"
    assert dm.default_method("cvt") == dm.default_method(dm.CVTEnergy()) == "lbfgs"
    default, lbfgs, lloyd = solve("cvt", None), solve("cvt", "lbfgs"), solve("cvt", "cvt-lloyd")
    assert np.array_equal(np.asarray(default.mesh.points), np.asarray(lbfgs.mesh.points))
    assert np.array_equal(default.history["energy"], lbfgs.history["energy"])
    assert not np.array_equal(
        default.history["energy"], lloyd.history["energy"][: default.n_steps + 1]
    )


@pytest.mark.parametrize("energy, method", PARAMS)
def test_energy_never_increases_and_no_iteration_inverts(energy, method):
    sol = solve(energy, method)
    h = sol.history
    e = h["energy"]
    assert np.isfinite(e).all() and e.size == sol.n_steps + 1
    assert (e[1:] <= e[:-1] + 1e-12 * np.abs(e[:-1])).all(), np.max(np.diff(e) / e[:-1])
    assert e[-1] < e[0]
    assert (h["n_inverted"] == 0).all()


@pytest.mark.parametrize("energy, method", PARAMS)
def test_final_mesh_is_valid_and_exactly_delaunay(energy, method):
    sol = solve(energy, method)
    mesh = sol.mesh
    assert dm.check_mesh(mesh) == []
    assert int(dm.count_inverted(mesh)) == 0
    # the lift is u = |x|^2 for both (ODT's default u; the CVT dual): no point strictly
    # inside a circumcircle, beyond the flips' own tie tolerance
    assert_exact_delaunay(np.asarray(mesh.points), mesh.triangles, rtol=2 * FLIP_RTOL)


@pytest.mark.parametrize("energy, method", PARAMS)
def test_boundary_vertices_stay_where_their_tags_allow(energy, method):
    sol = solve(energy, method)
    start = start_mesh()
    kind = np.asarray(start.vertex_kind)
    p0, p1 = np.asarray(start.points), np.asarray(sol.mesh.points)
    assert np.array_equal(np.asarray(sol.mesh.vertex_kind), kind)
    if energy == "odt":  # ODT fixes the whole boundary by default
        assert np.array_equal(p1[kind != K.INTERIOR], p0[kind != K.INTERIOR])
    else:
        assert_on_segments(start, p1)
        assert np.array_equal(p1[kind == K.CORNER], p0[kind == K.CORNER])
    # every vertex stays in the (closed) domain
    assert (p1 >= 0).all() and (p1 <= 1).all()


@pytest.mark.parametrize("energy, method", PARAMS)
def test_result_and_stationarity(energy, method):
    """A successful run must be (nearly) stationary: with rtol = 1e-10 on the relative
    energy change, a step of size ~ g / H that changes E by ~ g^2 / H stops when
    (g / g0)^2 ~ 1e-10 (E0 H / g0^2 = O(1) for these energies), i.e. g / g0 ~ 1e-5; 1e-3
    leaves a factor 100. A run that reached `max_steps` must still have reduced the
    projected gradient (by 10x here; measured 40x and more)."""
    sol = solve(energy, method)
    g = sol.history["grad_norm"]
    assert sol.result in (dm.Result.SUCCESSFUL, dm.Result.MAX_STEPS_REACHED), sol.result_name
    if (energy, method) in MUST_CONVERGE:
        assert sol.result == dm.Result.SUCCESSFUL, sol.result_name
    if sol.result == dm.Result.SUCCESSFUL:
        assert sol.n_steps < MAX_STEPS
        assert g[-1] <= 1e-3 * g[0]
    else:
        assert sol.n_steps == MAX_STEPS
        assert g[-1] <= 0.1 * g[0]


# --------------------------------------------------------------------------------------
# The boundary: sliding and fixed
# --------------------------------------------------------------------------------------


def segment_distance(p, seg):
    """Distance of each point `p[i]` to the closed segment `seg[i]` (start, end)."""
    a, b = seg[:, 0], seg[:, 1]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
    return np.linalg.norm(a + t[:, None] * ab - p, axis=-1)


def assert_on_segments(start, points):
    """Every SLIDING vertex on its own segment (to 1e-12), corners bit-identical."""
    kind = np.asarray(start.vertex_kind)
    sl = np.flatnonzero(kind == K.SLIDING)
    seg = np.asarray(start.segments)[np.asarray(start.vertex_segment)[sl]]
    assert sl.size > 0
    assert segment_distance(points[sl], seg).max() <= 1e-12
    corner = kind == K.CORNER
    assert corner.sum() == 4
    assert np.array_equal(points[corner], np.asarray(start.points)[corner])


SLIDING = [
    pytest.param("odt", "odt-fixed-point", {"fix_boundary": False}, id="odt-fixed-point-free"),
    pytest.param(
        "odt", "lbfgs", {"fix_boundary": False}, id="odt-lbfgs-free", marks=pytest.mark.slow
    ),
    pytest.param("cvt", "cvt-lloyd", {"boundary": "slide"}, id="cvt-lloyd-slide"),
    pytest.param(
        "cvt", "lbfgs", {"boundary": "slide"}, id="cvt-lbfgs-slide", marks=pytest.mark.slow
    ),
]


@pytest.mark.parametrize("energy, method, options", SLIDING)
def test_sliding_vertices_move_along_their_segments(energy, method, options):
    sol = solve(energy, method, **options)
    start = start_mesh()
    p0, p1 = np.asarray(start.points), np.asarray(sol.mesh.points)
    assert_on_segments(start, p1)
    sl = np.asarray(start.vertex_kind) == K.SLIDING
    h = 1.0 / np.sqrt(N)  # the mean spacing
    moved = np.linalg.norm(p1[sl] - p0[sl], axis=-1)
    assert moved.max() > 0.05 * h, moved.max()  # the boundary really slides
    assert (sol.history["n_inverted"] == 0).all() and dm.check_mesh(sol.mesh) == []
    e = sol.history["energy"]
    assert (e[1:] <= e[:-1] + 1e-12 * np.abs(e[:-1])).all()


@pytest.mark.parametrize(
    "energy, method",
    [
        ("cvt", "cvt-lloyd"),  # the one CI run of CVT with its boundary fixed
        pytest.param("cvt", "lbfgs", marks=pytest.mark.slow),
        ("odt", "odt-fixed-point"),  # fix_boundary=True is ODT's default: the same run
        ("odt", "lbfgs"),
    ],
)
def test_fixed_boundary_is_bit_identical(energy, method):
    sol = solve(energy, method, fix_boundary=True)
    start = start_mesh()
    b = np.asarray(start.vertex_kind) != K.INTERIOR
    p0, p1 = np.asarray(start.points), np.asarray(sol.mesh.points)
    assert np.array_equal(p1[b], p0[b])
    assert np.abs(p1[~b] - p0[~b]).max() > 0.05 / np.sqrt(N)  # the interior did move


# --------------------------------------------------------------------------------------
# Nonlinear CG is not gradient descent
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("flip", ["every", pytest.param("never", marks=pytest.mark.slow)])
def test_nonlinear_cg_and_gradient_descent_are_different_algorithms(flip):
    """Polak-Ribiere+ CG takes beta = max(0, g.(g - g_prev) / |g_prev|^2), so it follows
    steepest descent exactly (same Armijo search) at every step where beta clips to 0
    (what made the two `flip="never"` histories of experiments/results/full/
    convergence.json bit-identical at N = 2000). Here (N = 300) beta > 0 at some
    accepted step, so the iterates must differ; a silent fallback of one method onto the
    other would make them equal."""
    options = {} if flip == "every" else {"flip": "never"}
    ncg = solve("odt", "nonlinear-cg", **options)
    gd = solve("odt", "gradient-descent", **options)
    a, b = ncg.history["energy"], gd.history["energy"]
    n = min(a.size, b.size)
    assert a[0] == b[0]
    assert not np.array_equal(a[:n], b[:n])
    assert not np.array_equal(np.asarray(ncg.mesh.points), np.asarray(gd.mesh.points))
