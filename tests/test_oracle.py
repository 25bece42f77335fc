"""The library's floating-point predicates and Delaunay constructions against exact
rational arithmetic (tests/helpers.py), on random, near-degenerate, cocircular and
lattice inputs.

The error bounds used below are the classical forward bounds of the plain expressions
(Shewchuk, "Adaptive precision floating-point arithmetic and fast robust geometric
predicates", 1997: $(3u + 16u^2)$ times the permanent for orient2d, $(10u + 96u^2)$ for
incircle, $u = 2^{-53}$), with a margin for the library's grouping of the incircle
expansion and for heights computed from rounded differences.
"""

from fractions import Fraction

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    assert_exact_delaunay,
    empty_circle_violations,
    exact_ints,
    exact_orientations,
    incircle_exact,
    incircle_exact_vec,
    internal,
    orient2d_exact,
    orient2d_exact_vec,
    scramble,
    tri_set,
)
from hypothesis import HealthCheck, assume, given, settings, strategies as st

import diffmesh as dm


U = Fraction(1, 2**53)  # unit roundoff of float64
ORIENT_BOUND = 4 * U  # >= 3u + 16u^2
INCIRCLE_BOUND = 32 * U  # >= 10u + 96u^2, with room for the heights' own rounding
RTOL = internal.DEFAULT_RTOL  # the flips' default relative tolerance

SETTINGS = dict(
    deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow], database=None
)


# --------------------------------------------------------------------------------------
# Input strategies: 4 points (rows a, b, c, d)
# --------------------------------------------------------------------------------------


def _no_underflow(x: float) -> float:
    # products of coordinates below ~1e-150 underflow, where no relative error bound
    # holds (for any floating-point predicate); real meshes stay far from that
    return 0.0 if abs(x) < 1e-30 else x


_coord = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False).map(_no_underflow)
_unit = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False).map(_no_underflow)
_eps = st.sampled_from([0.0, 1e-17, 1e-15, 1e-13, 1e-10, 1e-6, 1e-2])


@st.composite
def _random(draw):
    return np.array([[draw(_coord), draw(_coord)] for _ in range(4)])


@st.composite
def _nearly_collinear(draw):
    """c and d (nearly) on the line ab."""
    a = np.array([draw(_coord), draw(_coord)])
    b = np.array([draw(_coord), draw(_coord)])
    rows = [a, b]
    for _ in range(2):
        t, e = draw(st.floats(-2, 2)), draw(_eps)
        rows.append(a + t * (b - a) + e * np.array([draw(_unit), draw(_unit)]) * (1 + abs(a)))
    return np.array(rows)


@st.composite
def _nearly_cocircular(draw):
    """Four points rounded from a circle, then perturbed by a chosen relative amount."""
    centre = np.array([draw(_coord), draw(_coord)])
    r = draw(st.floats(1e-3, 1e3))
    th = np.sort([draw(st.floats(0, 2 * np.pi)) for _ in range(4)])
    p = centre + r * np.stack([np.cos(th), np.sin(th)], -1)
    e = draw(_eps)
    return p + e * r * np.array([[draw(_unit), draw(_unit)] for _ in range(4)])


@st.composite
def _small_integers(draw, lo=-4, hi=4):
    """Tiny integer boxes: collinear, cocircular and coincident points are common."""
    return np.array(
        [[draw(st.integers(lo, hi)), draw(st.integers(lo, hi))] for _ in range(4)], float
    )


@st.composite
def _dyadic_lattice(draw):
    """Integer lattice points scaled by 2^-k and shifted far from the origin: exactly
    representable, exactly cocircular / collinear when the integers are."""
    p = draw(_small_integers(-6, 6))
    k = draw(st.integers(0, 30))
    shift = np.array(
        [draw(st.sampled_from([0.0, 1e3, -(2.0**20)])), draw(st.sampled_from([0.0, 7.0]))]
    )
    return p * 2.0**-k + shift


def _clean(q: np.ndarray) -> np.ndarray:
    return np.where(np.abs(q) < 1e-30, 0.0, q)


QUADS = st.one_of(
    _random(), _nearly_collinear(), _nearly_cocircular(), _small_integers(), _dyadic_lattice()
).map(_clean)


def _f(x) -> Fraction:
    return Fraction(float(x))


def _heights(a, b, c, d):
    """The heights `is_illegal` feeds `lifted_orient` for u = |x|^2 (float, rounded)."""
    u = dm.SquaredNorm()
    return tuple(np.asarray(u.bregman(x, d)) for x in (a, b, c))


# --------------------------------------------------------------------------------------
# The oracle itself
# --------------------------------------------------------------------------------------


def test_exact_predicates_on_hand_computed_cases():
    # orient: twice the signed area
    assert orient2d_exact([0, 0], [1, 0], [0, 1])[0] == 1
    assert orient2d_exact([0, 0], [0, 1], [1, 0])[0] == -1
    # on y = x + 0.1 in decimal, not in binary: the rounded points are not collinear
    assert orient2d_exact([0.1, 0.2], [0.3, 0.4], [0.5, 0.6])[0] != 0
    assert orient2d_exact([0.5, 0.5], [0.25, 0.25], [0.75, 0.75])[0] == 0
    # incircle: unit square corners are cocircular; the centre is inside, (2, 2) outside
    a, b, c = [0, 0], [1, 0], [1, 1]
    assert incircle_exact(a, b, c, [0, 1])[0] == 0
    assert incircle_exact(a, b, c, [0.5, 0.5])[0] > 0
    assert incircle_exact(a, b, c, [2, 2])[0] < 0
    # a point one ulp off the circle is not a tie
    assert incircle_exact(a, b, c, [np.nextafter(0.0, 1.0), 1.0])[0] != 0


@settings(max_examples=150, **SETTINGS)
@given(q=QUADS)
def test_vectorised_exact_predicates_equal_the_fraction_ones(q):
    a, b, c, d = q
    P = exact_ints(q)
    det_o, perm_o = orient2d_exact_vec(P[0], P[1], P[2])
    det_i, perm_i = incircle_exact_vec(P[0], P[1], P[2], P[3])
    fo, fpo = orient2d_exact(a, b, c)
    fi, fpi = incircle_exact(a, b, c, d)
    assert np.sign(det_o) == np.sign(fo) and np.sign(det_i) == np.sign(fi)
    # same ratio det / permanent: the integers are the rationals times one power of two
    if fpo:
        assert Fraction(det_o, perm_o) == fo / fpo
    if fpi:
        assert Fraction(det_i, perm_i) == fi / fpi


# --------------------------------------------------------------------------------------
# dm.orient2d, dm.lifted_orient, dm.is_illegal against the exact predicates
# --------------------------------------------------------------------------------------

_jit_orient = jax.jit(dm.orient2d)
_jit_lifted = jax.jit(dm.lifted_orient)
_jit_illegal = eqx.filter_jit(dm.is_illegal)


@settings(max_examples=200, **SETTINGS)
@given(q=QUADS)
def test_orient2d_is_within_its_error_bound_of_the_exact_value(q):
    for i, j, k in ((0, 1, 2), (1, 0, 3), (2, 3, 0)):
        a, b, c = q[i], q[j], q[k]
        exact, _ = orient2d_exact(a, b, c)
        for fn, x in ((dm.orient2d, lambda v: v), (_jit_orient, jnp.asarray)):
            det, perm = (float(v) for v in fn(x(a), x(b), x(c)))
            bound = ORIENT_BOUND * _f(perm)
            assert abs(_f(det) - exact) <= bound
            if abs(_f(det)) > bound:  # outside the bound the sign is certain
                assert np.sign(det) == np.sign(exact)
            if exact == 0:
                assert abs(_f(det)) <= bound


@settings(max_examples=200, **SETTINGS)
@given(q=QUADS)
def test_lifted_orient_is_within_its_error_bound_of_the_exact_incircle(q):
    for i, j, k, m in ((0, 1, 2, 3), (1, 2, 3, 0), (3, 1, 0, 2)):
        a, b, c, d = q[i], q[j], q[k], q[m]
        exact, _ = incircle_exact(a, b, c, d)
        h = _heights(a, b, c, d)
        for fn, x in ((dm.lifted_orient, lambda v: v), (_jit_lifted, jnp.asarray)):
            det, perm = (float(v) for v in fn(*(x(v) for v in (a, b, c, d) + h)))
            bound = INCIRCLE_BOUND * _f(perm)
            assert abs(_f(det) - exact) <= bound
            if abs(_f(det)) > bound:
                assert np.sign(det) == np.sign(exact)


@settings(max_examples=100, **SETTINGS)
@given(
    q=st.lists(
        st.tuples(st.integers(-256, 256), st.integers(-256, 256)), min_size=4, max_size=4
    ).map(lambda v: np.array(v, dtype=float))
)
def test_predicates_are_exact_on_small_integer_coordinates(q):
    # |coordinates| <= 2^8: every intermediate is an integer below 2^53, so the float
    # evaluation must equal the exact value, zeros (collinear, cocircular) included
    a, b, c, d = q
    det, perm = dm.orient2d(a, b, c)
    assert (_f(det), _f(perm)) == orient2d_exact(a, b, c)
    det, perm = dm.lifted_orient(a, b, c, d, *_heights(a, b, c, d))
    assert (_f(det), _f(perm)) == incircle_exact(a, b, c, d)
    det, perm = _jit_lifted(*(jnp.asarray(v) for v in (a, b, c, d) + _heights(a, b, c, d)))
    assert _f(det) == incircle_exact(a, b, c, d)[0]


def _exact_illegal_margins(a, b, c, d):
    """Exact ratios det / permanent of the three tests of `is_illegal`."""

    def ratio(det, perm):
        return det / perm if perm else Fraction(0)

    return (
        ratio(*incircle_exact(a, b, c, d)),
        ratio(*orient2d_exact(a, b, d)),
        ratio(*orient2d_exact(a, d, c)),
    )


@settings(max_examples=200, **SETTINGS)
@given(q=QUADS)
def test_is_illegal_decides_as_the_exact_predicates(q):
    """`is_illegal` = (incircle > rtol perm) & both flipped triangles CCW beyond rtol. Its
    answer must be the exact one except where an exact ratio det / permanent is within
    rounding of the threshold `rtol`."""
    delta = INCIRCLE_BOUND * 2
    lift = dm.SquaredNorm()
    for i, j, k, m in ((0, 1, 2, 3), (0, 2, 1, 3), (1, 3, 2, 0)):
        a, b, c, d = q[i], q[j], q[k], q[m]
        got = bool(dm.is_illegal(a, b, c, d, lift, RTOL))
        got_jax = bool(_jit_illegal(*(jnp.asarray(v) for v in (a, b, c, d)), lift, RTOL))
        assert got == got_jax
        r = _exact_illegal_margins(a, b, c, d)
        thr = _f(RTOL)
        if all(x > thr + delta for x in r):
            assert got
        if any(x < thr - delta for x in r):
            assert not got
        if got:  # a flip is only ever decided on an exact strict violation
            assert all(x > 0 for x in r)


def _circle_points(radius: int) -> np.ndarray:
    """Every integer point on x^2 + y^2 = radius^2, counter-clockwise."""
    pts = [
        (x, y)
        for x in range(-radius, radius + 1)
        for y in range(-radius, radius + 1)
        if x * x + y * y == radius * radius
    ]
    pts.sort(key=lambda p: np.arctan2(p[1], p[0]))
    return np.array(pts, dtype=float)


def test_exactly_cocircular_quads_are_ties():
    # 36 integer points on the circle of radius 65: every in-circle determinant is 0, so no
    # edge between them is ever illegal, whatever the rounding of the library's formula
    p = _circle_points(65)
    rng = np.random.default_rng(0)
    lift = dm.SquaredNorm()
    for _ in range(300):
        a, b, c, d = p[np.sort(rng.choice(len(p), 4, replace=False))]
        assert incircle_exact(a, b, c, d)[0] == 0
        assert float(dm.lifted_orient(a, b, c, d, *_heights(a, b, c, d))[0]) == 0.0
        assert not bool(dm.is_illegal(a, b, d, c, lift, 0.0))
        assert not bool(dm.is_illegal(a, b, d, c, lift, RTOL))
    # and the centre is strictly inside every such circle: always illegal when convex
    o = np.zeros(2)
    for _ in range(50):
        a, b, c = p[np.sort(rng.choice(len(p), 3, replace=False))]
        assert incircle_exact(a, b, c, o)[0] > 0
        assert float(dm.lifted_orient(a, b, c, o, *_heights(a, b, c, o))[0]) > 0


# --------------------------------------------------------------------------------------
# dm.delaunay and dm.flip_to_delaunay: exact empty-circle property
# --------------------------------------------------------------------------------------


def _lattice(k: int, kind: str) -> np.ndarray:
    i, j = np.meshgrid(np.arange(k), np.arange(k))
    if kind == "square":
        p = np.stack([i, j], -1)
    else:  # a sheared (triangular) integer lattice
        p = np.stack([2 * i + (j % 2), j], -1)
    return p.reshape(-1, 2).astype(float)


def _dyadic(p: np.ndarray, k: int, shift: float) -> np.ndarray:
    """Scale by 2^-k and shift: still exact, still exactly cocircular where p was."""
    return p * 2.0**-k + shift


def test_the_empty_circle_oracle_sees_violations():
    # a scrambled (non-Delaunay) triangulation of points with a unique DT is caught, and
    # an exact tie is not a violation at rtol = 0 while an off-circle point is
    pts = np.vstack([_circle_points(25), [[0.0, 0.0]]])
    dt = dm.delaunay(pts)
    bad = scramble(dt, 50, 0)
    assert tri_set(bad) != tri_set(dt.triangles)
    assert empty_circle_violations(pts, bad, rtol=0.0) > 0
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert empty_circle_violations(square, [[0, 1, 2], [0, 2, 3]], rtol=0.0) == 0
    square[3, 0] = np.nextafter(0.0, 1.0) * 2**60  # vertex 3 moved ~1e-305 inwards
    assert empty_circle_violations(square, [[0, 1, 2], [0, 2, 3]], rtol=0.0) > 0
    assert empty_circle_violations(square, [[0, 1, 3], [1, 2, 3]], rtol=0.0) == 0
    with pytest.raises(ValueError, match="counter-clockwise"):
        empty_circle_violations(square, [[0, 2, 1]])


CASES = {
    "circle-5": _circle_points(5),
    "circle-65": _circle_points(65),
    "circle-65+centre": np.vstack([_circle_points(65), [[0.0, 0.0]]]),
    "circle-25+centre-dyadic": _dyadic(np.vstack([_circle_points(25), [[0.0, 0.0]]]), 9, 1e3),
    "square-7": _lattice(7, "square"),
    "square-9-dyadic": _dyadic(_lattice(9, "square"), 20, -(2.0**20)),
    "triangular-8": _lattice(8, "triangular"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_delaunay_of_cocircular_and_lattice_points_is_exactly_delaunay(name):
    pts = CASES[name]
    mesh = dm.delaunay(pts)
    assert dm.check_mesh(mesh) == []
    assert np.array_equal(np.asarray(mesh.points), pts)
    assert_exact_delaunay(pts, mesh.triangles)
    n = len(pts)
    if name.startswith("circle") and "centre" not in name:
        assert mesh.n_triangles == n - 2  # all points on the hull
    if "centre" in name:
        # the centre lies strictly inside the circumcircle of any three circle points:
        # the Delaunay triangulation is unique, the fan around the centre
        assert (np.asarray(mesh.triangles) == n - 1).any(axis=1).all()
        assert mesh.n_triangles == n - 1
    if name.startswith("square"):
        k = int(round(np.sqrt(n)))
        assert mesh.n_triangles == 2 * (k - 1) ** 2


FLIP_CASES = [
    "circle-65+centre",
    "square-9-dyadic",
    "triangular-8",
]
FLIP_CASES += [
    pytest.param(name, marks=pytest.mark.slow) for name in CASES if name not in FLIP_CASES
]


@pytest.mark.parametrize("name", FLIP_CASES)
@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_flips_reach_an_exact_delaunay_triangulation(name, seed):
    pts = CASES[name]
    dt = dm.delaunay(pts)
    start = dm.Mesh.from_arrays(pts, scramble(dt, 150, seed))
    out, n = dm.flip_to_delaunay(start)
    assert dm.check_mesh(out, reference=start) == []
    assert_exact_delaunay(pts, out.triangles)
    ref, _ = internal.flip_to_delaunay_reference(start)
    assert_exact_delaunay(pts, ref)
    if "centre" in name:  # unique DT: both must find the fan
        assert tri_set(out.triangles) == tri_set(dt.triangles) == tri_set(ref)


@st.composite
def _integer_point_sets(draw):
    n = draw(st.integers(5, 40))
    side = draw(st.sampled_from([3, 5, 8, 50]))
    pts = {(draw(st.integers(0, side)), draw(st.integers(0, side))) for _ in range(n)}
    p = np.array(sorted(pts), dtype=float)
    k = draw(st.sampled_from([0, 7, 40]))
    return _dyadic(p, k, draw(st.sampled_from([0.0, 3.0, -1e3])))


def _collinear(p) -> bool:
    return bool((exact_orientations(p, [[0, 1, i] for i in range(2, len(p))]) == 0).all())


@settings(max_examples=25, **SETTINGS)
@given(pts=_integer_point_sets())
def test_delaunay_of_integer_point_sets_is_exactly_delaunay(pts):
    assume(len(pts) >= 3 and not _collinear(pts))
    mesh = dm.delaunay(pts)
    assert dm.check_mesh(mesh) == []
    assert_exact_delaunay(pts, mesh.triangles)
    # the host reference flips leave it alone up to ties, and from a scrambled start
    # reach another exactly Delaunay triangulation
    start = dm.Mesh.from_arrays(pts, scramble(mesh, 60, 0))
    ref, _ = internal.flip_to_delaunay_reference(start)
    assert_exact_delaunay(pts, ref)


@pytest.mark.parametrize("seed", [0, 1, pytest.param(2, marks=pytest.mark.slow)])
def test_flips_on_nearly_cocircular_points_leave_only_ties(seed):
    """Points rounded from circles (and a rounded grid) are cocircular only up to
    rounding: the flips may keep a tie within their relative tolerance, never a
    violation beyond it."""
    rng = np.random.default_rng(seed)
    th = np.sort(rng.uniform(0, 2 * np.pi, 40))
    ring = np.concatenate([np.stack([np.cos(th), np.sin(th)], -1) * r for r in (1.0, 0.5)])
    g = np.stack(np.meshgrid(np.arange(6) / 9.0, np.arange(6) / 9.0), -1).reshape(-1, 2)
    pts = np.vstack([ring, g * 0.3 - 0.1])
    dt = dm.delaunay(pts)
    assert_exact_delaunay(pts, dt.triangles, rtol=1e-12)
    start = dm.Mesh.from_arrays(pts, scramble(dt, 200, seed))
    out, _ = dm.flip_to_delaunay(start)
    assert dm.check_mesh(out, reference=start) == []
    assert_exact_delaunay(pts, out.triangles, rtol=2 * RTOL)
