"""Issue 12's robustness claims at small N: every method from adversarial starts ends
valid, Delaunay and well shaped; the boundary trace (the default boundary rule) puts the
sliding vertices where an independent computation of the 1-D model says; the defaults
(warm start, robust methods) resolve as documented.

The starts were not used to tune anything: a disk of radius 0.02 holding every interior
point, a strongly graded start (x = u^4), a jittered lattice, and random points on the
sides instead of evenly spaced ones.
"""

import numpy as np
import pytest
import scipy.integrate
import scipy.optimize
import scipy.spatial
from helpers import assert_exact_delaunay

import diffmesh as dm
from diffmesh import VertexKind as K


SQ = dm.unit_square()


def _sides(k, rng=None):
    """Points on the four sides of the unit square, corners included: `k` per side,
    evenly spaced, or (with `rng`) at random positions at least 0.02 from the corners."""
    if rng is None:
        t = [np.linspace(0, 1, k, endpoint=False) for _ in range(4)]
    else:
        t = [np.concatenate([[0.0], np.sort(rng.uniform(0.02, 0.98, k - 1))]) for _ in range(4)]
    z = [0 * s for s in t]
    return np.concatenate(
        [
            np.stack([t[0], z[0]], 1),
            np.stack([1 + z[1], t[1]], 1),
            np.stack([1 - t[2], 1 + z[2]], 1),
            np.stack([z[3], 1 - t[3]], 1),
        ]
    )


def adversarial_start(kind: str, n: int = 300, seed: int = 0) -> dm.Mesh:
    rng = np.random.default_rng(seed)
    k = max(2, int(round(np.sqrt(n))))
    b = _sides(k, rng if kind == "uneven-boundary" else None)
    m = n - len(b)
    if kind == "disk":
        r, a = 0.02 * np.sqrt(rng.random(m)), 2 * np.pi * rng.random(m)
        inner = 0.5 + np.stack([r * np.cos(a), r * np.sin(a)], 1)
    elif kind == "graded":
        u = rng.random((m, 2))
        inner = np.stack([u[:, 0] ** 4, u[:, 1]], 1)
        inner = inner[(inner[:, 0] > 1e-9) & (inner[:, 0] < 1 - 1e-9)]
    elif kind == "lattice":
        g = (np.arange(int(np.sqrt(m)) + 1) + 0.5) / (int(np.sqrt(m)) + 1)
        xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)[:m]
        inner = np.clip(xy + 0.4 * (g[1] - g[0]) * (rng.random(xy.shape) - 0.5), 1e-3, 1 - 1e-3)
    elif kind == "uneven-boundary":
        inner = rng.random((m, 2))
    else:
        raise ValueError(kind)
    pts = np.unique(np.concatenate([b, inner]), axis=0)
    return dm.Mesh.from_arrays(pts, scipy.spatial.Delaunay(pts).simplices, domain=SQ)


def _check_run(start, sol, min_angle=30.0, max_angle=120.0):
    assert (sol.history["n_inverted"] == 0).all()
    mesh = sol.mesh
    assert dm.check_mesh(mesh) == []
    assert_exact_delaunay(np.asarray(mesh.points), np.asarray(mesh.triangles), hull=False)
    ang = np.asarray(dm.angles(mesh, degrees=True))
    assert ang.min() >= min_angle, ang.min()
    assert ang.max() <= max_angle, ang.max()
    kind = np.asarray(start.vertex_kind)
    p0, p1 = np.asarray(start.points), np.asarray(mesh.points)
    assert np.array_equal(p1[kind == K.CORNER], p0[kind == K.CORNER])
    # `rebalance_boundary` may move vertices between the boundary and the interior:
    # the tags are then the result's, checked against its geometry
    stages = [s["stage"] for s in sol.stages or ()]
    if "rebalance_boundary" in stages:
        again = dm.Mesh.from_arrays(p1, np.asarray(mesh.triangles), domain=SQ)
        kind = np.asarray(mesh.vertex_kind)
        assert np.array_equal(np.asarray(again.vertex_kind), kind)
    else:
        assert np.array_equal(np.asarray(mesh.vertex_kind), kind)
    sl = kind == K.SLIDING
    on_side = np.minimum.reduce([p1[:, 0], p1[:, 1], 1 - p1[:, 0], 1 - p1[:, 1]])
    assert np.abs(on_side[sl]).max() <= 1e-12


# CI: one ODT and one CVT case; the other 30 under -m slow. ODT runs with
# the warm start (`warm_start=100`, the default from 5000 vertices up): without it, at
# N = 300, ODT ends in poor minima (measured: L-BFGS 26.5 degrees from the disk start,
# 2.7 from the uneven boundary; gradient descent 3.9; no inversion). Measured at N = 300
# with it: 38-41 degrees for all 4 ODT methods from all 4 starts, max 91-94; CVT
# 35.5-41.6, max 92-108.
CASES = [  # CI time: two cases in CI
    ("disk", "odt", "odt-fixed-point"),
    ("uneven-boundary", "cvt", "lbfgs"),
]
PAIRS = [
    ("odt", "odt-fixed-point"),
    ("odt", "lbfgs"),
    ("odt", "nonlinear-cg"),
    ("odt", "gradient-descent"),
    ("cvt", "cvt-lloyd"),
    ("cvt", "lbfgs"),
    ("cvt", "nonlinear-cg"),
    ("cvt", "gradient-descent"),
]
PARAMS = [
    pytest.param(s, e, m, id=f"{s}-{e}-{m}", marks=[] if (s, e, m) in CASES else [pytest.mark.slow])
    for s in ("disk", "graded", "lattice", "uneven-boundary")
    for e, m in PAIRS
]


@pytest.mark.parametrize("start_kind, energy, method", PARAMS)
def test_every_method_from_adversarial_starts(start_kind, energy, method):
    start = adversarial_start(start_kind)
    assert np.asarray(dm.angles(start, degrees=True)).min() < 20.0  # the start is poor
    if energy == "odt":
        sol = dm.optimize(start, energy, method, domain=SQ, max_steps=200, warm_start=100)
    else:
        sol = dm.optimize(start, energy, method, domain=SQ, max_steps=300)
    _check_run(start, sol)


def wedged_start(n: int = 1000, seed: int = 0) -> dm.Mesh:
    """Issue 12's start (4 sqrt(n) boundary points, uniform interior) with two interior
    vertices 0.01 and 0.1 spacings below the top side, whose steps into the mesh cross
    each other: the configuration that uniform random points produced at N = 1e6, where
    CVT Lloyd and L-BFGS held both at every iteration and ended at 0.64 degrees."""
    k = int(round(4 * np.sqrt(n))) // 4
    b = _sides(k)
    inner = np.random.default_rng(seed).random((n - len(b), 2)) * 0.96 + 0.02
    s, x0 = 1.0 / k, b[k // 4, 0]  # a vertex of the bottom side; its x is on the top too
    inner[0] = [x0 + 0.905 * s, 1 - 0.0101 * s]
    inner[1] = [x0 + 0.729 * s, 1 - 0.101 * s]
    pts = np.concatenate([b, inner])
    return dm.Mesh.from_arrays(pts, scipy.spatial.Delaunay(pts).simplices, domain=SQ)


@pytest.mark.parametrize(
    "method", ["cvt-lloyd", pytest.param("lbfgs", marks=pytest.mark.slow)]
)  # one search (FeasibleBacktracking) serves both: CI runs Lloyd
def test_vertices_wedged_under_a_side_are_slowed_not_held_forever(method):
    start = wedged_start()
    assert np.asarray(dm.angles(start, degrees=True)).min() < 1.0
    sol = dm.optimize(start, "cvt", method, domain=SQ, max_steps=100)
    # measured before hold_blocking slowed blocked vertices: 0.64 / 173.3 degrees
    _check_run(start, sol)


def test_trace_targets_against_independent_quadrature():
    """The 1-D model's targets against scipy: on each side, the k sliding vertices split
    the integral of rho^(1/4) along it into k + 1 equal parts (quad + brentq)."""
    rho = dm.GaussianBumps([[0.3, 0.1]], [0.2], [15.0])
    start = adversarial_start("uneven-boundary", 200, seed=5)
    t = np.asarray(dm.trace_targets(start, rho))
    kind = np.asarray(start.vertex_kind)
    seg_of = np.asarray(start.vertex_segment)
    segs = np.asarray(start.segments)
    p0 = np.asarray(start.points)
    for j, (a, b) in enumerate(segs):
        on = np.flatnonzero((kind == K.SLIDING) & (seg_of == j))
        order = on[np.argsort((p0[on] - a) @ (b - a))]

        def w(s, a=a, b=b):
            return float(rho(np.asarray(a + s * (b - a)))) ** 0.25

        total = scipy.integrate.quad(w, 0, 1, limit=200)[0]
        for r, v in enumerate(order):
            goal = (r + 1) / (len(order) + 1) * total
            s = scipy.optimize.brentq(
                lambda x, g=goal: scipy.integrate.quad(w, 0, x, limit=200)[0] - g, 0, 1, xtol=1e-13
            )
            want = a + s * (b - a)
            # the model's integral is a 257-point trapezoid rule: ~1e-5 of the side
            assert np.abs(t[v] - want).max() <= 2e-5, (j, r)
    assert np.array_equal(t[kind != K.SLIDING], p0[kind != K.SLIDING])
    # uniform rho: equal spacing to rounding
    u = np.asarray(dm.trace_targets(start, dm.Uniform()))
    bottom = np.sort(u[(kind != K.INTERIOR) & (np.abs(u[:, 1]) < 1e-14), 0])
    assert np.abs(np.diff(np.diff(bottom))).max() <= 1e-12


@pytest.mark.parametrize("energy", ["cvt", pytest.param("odt", marks=pytest.mark.slow)])
def test_trace_boundary_slides_to_the_model_and_stays_on_the_segments(energy):
    start = adversarial_start("uneven-boundary", 300, seed=7)
    warm = {"warm_start": 100} if energy == "odt" else {}
    sol = dm.optimize(start, energy, domain=SQ, max_steps=150, **warm)
    kind = np.asarray(start.vertex_kind)
    p0, p1 = np.asarray(start.points), np.asarray(sol.mesh.points)
    sl = kind == K.SLIDING
    moved = np.linalg.norm(p1[sl] - p0[sl], axis=-1)
    assert moved.max() > 0.5 / np.sqrt(300)  # the boundary really moved
    # at the end every sliding vertex is at its target: the sides evenly spaced
    want = np.asarray(dm.trace_targets(sol.mesh, dm.Uniform()))
    assert np.abs(p1[sl] - want[sl]).max() <= 1e-12
    _check_run(start, sol, min_angle=30.0, max_angle=120.0)


def _primitive_count(jaxpr, name: str) -> int:
    """How many equations of primitive `name` a jaxpr holds, its sub-jaxprs included."""
    from jax.extend import core as jcore

    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name == name
        for param in eqn.params.values():
            for sub in param if isinstance(param, (list, tuple)) else [param]:
                if isinstance(sub, jcore.ClosedJaxpr):
                    n += _primitive_count(sub.jaxpr, name)
                elif isinstance(sub, jcore.Jaxpr):
                    n += _primitive_count(sub, name)
    return n


@pytest.mark.parametrize(("energy", "method"), [("odt", "odt-fixed-point"), ("cvt", "lbfgs")])
def test_the_placement_shares_the_steps_search(energy, method):
    """The boundary placement runs in the method's own search (`Placement`): one
    iteration's program has as many loops (the flips, the feasibility rounds, the trials)
    and scatters (the energy's and the feasibility's accumulations) with the placement as
    without it (`boundary="fixed"`). Before, the placement held its own copy of each:
    6 loops and 7 scatter-adds against 4 and 4 (ODT fixed point)."""
    import jax

    from diffmesh._solve import make_optimizer

    start = dm.initial_mesh(SQ, 200, seed=3)
    counts = {}
    for boundary in ("trace", "fixed"):
        opt = make_optimizer(
            start, energy, method, domain=SQ, options=dm.SolverOptions(boundary=boundary)
        )
        assert opt.problem.trace == (boundary == "trace")
        jaxpr = jax.make_jaxpr(opt.step)(opt.init(start)).jaxpr
        counts[boundary] = [_primitive_count(jaxpr, p) for p in ("while", "scatter-add")]
    assert counts["trace"] == counts["fixed"], counts
    assert counts["fixed"][0] >= 3  # the count sees inside the loops


def test_boundary_options_resolve_and_refuse_contradictions():
    assert dm.SolverOptions().boundary_rule == "trace"
    assert dm.SolverOptions(fix_boundary=True).boundary_rule == "fixed"
    assert dm.SolverOptions(fix_boundary=False).boundary_rule == "slide"
    assert dm.SolverOptions(boundary="slide", fix_boundary=False).boundary_rule == "slide"
    with pytest.raises(ValueError, match="contradicts"):
        dm.SolverOptions(boundary="trace", fix_boundary=True)
    with pytest.raises(ValueError, match="`boundary` must be one of"):
        dm.SolverOptions(boundary="free")
    # (under the test suite's jaxtyping hook the annotation refuses it first)
    with pytest.raises((ValueError, TypeError), match="robust"):
        dm.SolverOptions(robust="yes")
    with pytest.raises(ValueError, match="`warm_start_method` must be one of"):
        dm.SolverOptions(warm_start_method="bfgs")


def test_default_warm_start_only_for_isotropic_odt():
    from diffmesh._solve import _resolve_warm_start

    def warm(energy, u=None, n=5000, host=False, **kw):
        return _resolve_warm_start(dm.SolverOptions(**kw), energy, u, n, host).warm_start

    assert warm("odt") == 100 and warm("odt", max_steps=20) == 10
    assert warm("odt", n=4999) == 0  # small meshes: the CVT compilation outweighs the run
    # ... unless the host Lloyd serves them (nothing compiled)
    small = _resolve_warm_start(dm.SolverOptions(), "odt", None, 4999, True)
    assert (small.warm_start, small.warm_start_method) == (100, "host-lloyd")
    big = _resolve_warm_start(dm.SolverOptions(), "odt", None, 5000, True)
    assert (big.warm_start, big.warm_start_method) == (100, "lbfgs")
    assert warm("cvt", n=10, host=True) == 0
    assert warm(dm.ODTEnergy(rho=dm.GaussianBumps([[0.5, 0.5]], [0.2], [3.0]))) == 100
    assert warm("cvt") == 0 and warm(dm.CVTEnergy()) == 0
    assert warm("odt", u=dm.QuadraticForm([[4.0, 0.0], [0.0, 1.0]])) == 0
    assert warm("odt", flip="never") == 0 and warm("odt", warm_start=7, n=10) == 7
    # the warm start's run through `optimize` (its stages, their step counts): CI's
    # tests/test_checkpoint.py::test_resume_after_a_warm_start_reads_it_from_the_checkpoint
    # (an optimize here compiled the CVT L-BFGS loop once more, 40 s of CI)


def _first_below(p, d, floor, smax=2.0, k=200_001):
    """Brute force: the first s on a fine grid where the doubled area of `p + s d`
    falls below `floor` (or, when it starts below, below its start)."""
    s = np.linspace(0.0, smax, k)
    q = p[None] + s[:, None, None] * d[None]
    a = (q[:, 1, 0] - q[:, 0, 0]) * (q[:, 2, 1] - q[:, 0, 1]) - (q[:, 1, 1] - q[:, 0, 1]) * (
        q[:, 2, 0] - q[:, 0, 0]
    )
    bound = min(floor, a[0])
    bad = np.flatnonzero(a < bound - 1e-12)
    return s[bad[0]] if bad.size else np.inf


@pytest.mark.parametrize("h", [0.3, 0.2, 0.02])
@pytest.mark.parametrize(
    "d",
    [
        [[0, 0], [0, 0], [0, -1]],  # the vertex straight at its boundary edge
        [[-0.3, 0], [0.4, 0], [0.2, -0.5]],  # the edge's ends slide apart as it comes
        [[0, 0], [0, 0], [0.7, 0]],  # parallel to the edge: the area is unchanged
        [[0, 0], [0, 0], [0, 1]],  # away from it
    ],
)
def test_feasible_steps_keep_a_boundary_triangle_above_its_collapse_floor(h, d):
    """`feasible_steps(floor=...)` against a brute-force scan of the area along the step:
    the largest step keeping the doubled area >= floor, or for a triangle already
    thinner, not thinner than it is."""
    from diffmesh._boundary import COLLAPSE_FLOOR, feasible_steps

    p = np.array([[0.0, 0.0], [1.0, 0.0], [0.4, h]])
    d = np.array(d, float)
    floor = COLLAPSE_FLOOR * 1.0  # eta |e|^2 with |e| = 1
    got = float(feasible_steps(p, np.array([[0, 1, 2]]), d, np.array([floor]))[0])
    want = _first_below(p, d, floor)
    if np.isinf(want):
        assert got > 2.0  # nothing below the floor on the scanned range
    else:
        assert abs(got - want) <= 2e-5, (got, want)
    # without a floor: the old test, the area's first zero
    plain = float(feasible_steps(p, np.array([[0, 1, 2]]), d)[0])
    assert plain >= got


def test_collapse_floor_is_eta_times_the_longest_boundary_edge_squared():
    """Hand-drawn: the unit square split by its diagonal (every triangle has two boundary
    edges of length 1) and a fan of four around the centre (one boundary edge each)."""
    from diffmesh._boundary import COLLAPSE_FLOOR, collapse_floor

    two = dm.Mesh.from_arrays(
        np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float), np.array([[0, 1, 2], [0, 2, 3]])
    )
    np.testing.assert_allclose(np.asarray(collapse_floor(two)), [COLLAPSE_FLOOR] * 2)
    fan = dm.Mesh.from_arrays(
        np.array([[0, 0], [2, 0], [2, 1], [0, 1], [1, 0.5]], float),
        np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]),
    )
    np.testing.assert_allclose(
        np.asarray(collapse_floor(fan)), COLLAPSE_FLOOR * np.array([4.0, 1.0, 4.0, 1.0])
    )


def test_odt_lbfgs_on_a_sliding_boundary_never_collapses_a_triangle_onto_a_side():
    """Issue 12's random start (N = 1e4, seed 0; `bench_quality.issue_start`), ODT
    L-BFGS with `boundary="slide"`: before `collapse_floor` an interior vertex 4.4e-4
    below the top side moved onto it (the energy fell all the way), its triangle's area
    rounded to zero at iteration 20, and the flips after it left duplicate triangles."""
    k = int(round(4 * np.sqrt(10_000))) // 4
    b = _sides(k)
    pts = np.concatenate([b, np.random.default_rng(0).random((10_000 - len(b), 2))])
    start = dm.Mesh.from_arrays(pts, scipy.spatial.Delaunay(pts).simplices, domain=SQ)
    sol = dm.optimize(
        start, "odt", "lbfgs", domain=SQ, boundary="slide", warm_start=0, max_steps=30
    )
    assert (sol.history["n_inverted"] == 0).all()
    assert dm.check_mesh(sol.mesh) == []
    # the vertex that collapsed stays clear of the side: its triangle keeps the floor
    p = np.asarray(sol.mesh.points)
    near = np.flatnonzero(
        (np.asarray(sol.mesh.vertex_kind) == K.INTERIOR) & (np.abs(p[:, 0] - 0.4462) < 2e-3)
    )
    assert (1.0 - p[near, 1]).min() > 1e-5
