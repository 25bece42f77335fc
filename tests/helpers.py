"""Test helpers: scrambling flips, triangulation enumeration, exact predicates.

The predicates here are oracles, independent of the library's floating-point ones: every
float64 coordinate is a dyadic rational, so it is taken exactly (`fractions.Fraction`,
or Python integers after scaling every coordinate of a point set by one common power of
two, which changes neither the sign of a homogeneous determinant nor its ratio to its
permanent) and the determinants are evaluated without rounding.
"""

from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np
import pytest

import diffmesh as dm


# kernels and reference oracles (diffmesh >= 0.2 keeps them in `diffmesh.internal`)
internal = getattr(dm, "internal", dm)

# --------------------------------------------------------------------------------------
# Exact predicates
# --------------------------------------------------------------------------------------


def _fr(p):
    return Fraction(float(p[0])), Fraction(float(p[1]))


def orient2d_exact(a, b, c) -> tuple[Fraction, Fraction]:
    """Exact `(det, permanent)` of $(a - c) \\times (b - c)$: twice the signed area of
    $(a, b, c)$, positive when counter-clockwise (the float inputs taken as rationals)."""
    ax, ay = _fr(a)
    bx, by = _fr(b)
    cx, cy = _fr(c)
    p1 = (ax - cx) * (by - cy)
    p2 = (ay - cy) * (bx - cx)
    return p1 - p2, abs(p1) + abs(p2)


def incircle_exact(a, b, c, d) -> tuple[Fraction, Fraction]:
    """Exact `(det, permanent)` of the in-circle determinant

    $\\det\\begin{pmatrix} a-d & |a-d|^2 \\\\ b-d & |b-d|^2 \\\\ c-d & |c-d|^2\\end{pmatrix}$,

    positive exactly when $d$ lies strictly inside the circumcircle of the
    counter-clockwise triangle $(a, b, c)$ (zero: on it). The permanent is the same
    expansion with every product replaced by its absolute value."""
    dx, dy = _fr(d)
    rows = []
    for p in (a, b, c):
        x, y = _fr(p)
        x, y = x - dx, y - dy
        rows.append((x, y, x * x + y * y))
    return _det3(*rows)


def _det3(r0, r1, r2):
    """`(det, permanent)` of a 3x3 matrix given by rows, expanded along the first column
    pairs exactly as `dm.lifted_orient` writes it (works on Fractions and Python ints)."""
    (ax, ay, ha), (bx, by, hb), (cx, cy, hc) = r0, r1, r2
    m1, m2, m3, m4, m5, m6 = by * hc, hb * cy, bx * hc, hb * cx, bx * cy, by * cx
    det = ax * (m1 - m2) - ay * (m3 - m4) + ha * (m5 - m6)
    perm = abs(ax) * (abs(m1) + abs(m2)) + abs(ay) * (abs(m3) + abs(m4))
    perm = perm + abs(ha) * (abs(m5) + abs(m6))
    return det, perm


def exact_ints(values) -> np.ndarray:
    """The float array `values` as an object array of Python integers, every entry
    multiplied by the same power of two (exact: floats are dyadic rationals)."""
    flat = np.asarray(values, dtype=np.float64).ravel()
    ratios = [float(v).as_integer_ratio() for v in flat]
    den = max((d for _, d in ratios), default=1)
    out = np.empty(flat.shape, dtype=object)
    out[:] = [n * (den // d) for n, d in ratios]
    return out.reshape(np.shape(values))


def _sub(u, v):
    return u[..., 0] - v[..., 0], u[..., 1] - v[..., 1]


def orient2d_exact_vec(a, b, c):
    """`orient2d_exact` on integer (object) arrays of shape `(..., 2)` from `exact_ints`:
    `(det, permanent)` object arrays of Python integers."""
    acx, acy = _sub(a, c)
    bcx, bcy = _sub(b, c)
    p1, p2 = acx * bcy, acy * bcx
    return p1 - p2, abs(p1) + abs(p2)


def incircle_exact_vec(a, b, c, d):
    """`incircle_exact` on integer (object) arrays from `exact_ints` (broadcasting)."""
    rows = []
    for p in (a, b, c):
        x, y = _sub(p, d)
        rows.append((x, y, x * x + y * y))
    return _det3(*rows)


def exceeds(det, perm, rtol) -> np.ndarray:
    """Exactly `det > rtol * perm` elementwise (`rtol` a float, taken as a rational)."""
    num, den = Fraction(float(rtol)).as_integer_ratio()
    return np.asarray(det * den > perm * num, dtype=bool)


def exact_orientations(points, triangles) -> np.ndarray:
    """Exact sign (-1, 0, 1) of the orientation of every triangle."""
    P = exact_ints(points)
    tri = np.asarray(triangles)
    det, _ = orient2d_exact_vec(P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]])
    return np.sign(det).astype(np.int64)


def empty_circle_violations(points, triangles, rtol=1e-9) -> int:
    """Brute force, in exact arithmetic: the number of (triangle, point) pairs with the
    point strictly inside the circumcircle by more than `rtol` times the permanent of
    the in-circle determinant (`rtol=0`: any strict violation; exact ties, i.e.
    cocircular points, are never violations).

    Every triangle must be exactly counter-clockwise (raises otherwise): the sign of the
    in-circle determinant means nothing for a degenerate one.
    """
    P = exact_ints(points)
    tri = np.asarray(triangles)
    a, b, c = P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]]
    orient, _ = orient2d_exact_vec(a, b, c)
    if not np.all(np.asarray(orient > 0, dtype=bool)):
        raise ValueError("empty_circle_violations: a triangle is not strictly counter-clockwise")
    count = 0
    step = max(1, 60000 // max(1, tri.shape[0]))
    for s in range(0, P.shape[0], step):
        d = P[None, s : s + step, :]
        det, perm = incircle_exact_vec(a[:, None], b[:, None], c[:, None], d)
        count += int(np.sum(exceeds(det, perm, rtol)))
    return count


def is_delaunay_exact(points, triangles, rtol=0.0) -> bool:
    """Every triangle exactly counter-clockwise and no exact empty-circle violation."""
    return bool((exact_orientations(points, triangles) > 0).all()) and (
        empty_circle_violations(points, triangles, rtol) == 0
    )


def tri_set(triangles) -> frozenset:
    """A triangulation as a set of sorted vertex triples (orientation-free comparison)."""
    return frozenset(tuple(sorted(int(v) for v in t)) for t in np.asarray(triangles))


def _exact_hull_area2(points) -> int:
    """Twice the convex hull area in the integer units of `exact_ints(points)` (monotone
    chain with exact orientation)."""
    P = sorted({tuple(p) for p in exact_ints(points).tolist()})

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in P:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(P):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    hull = lower[:-1] + upper[:-1]
    return sum(
        hull[i][0] * hull[(i + 1) % len(hull)][1] - hull[(i + 1) % len(hull)][0] * hull[i][1]
        for i in range(len(hull))
    )


def assert_exact_delaunay(points, triangles, rtol=0.0, hull=True):
    """Exactly CCW, covering the convex hull (`hull`: the exact areas add up to the
    exact hull area), and no point strictly inside any circumcircle beyond `rtol` times
    the permanent (`rtol = 0`: no strict violation at all; exact ties are allowed)."""
    points = np.asarray(points, dtype=np.float64)
    assert (exact_orientations(points, triangles) > 0).all()
    if hull:
        P = exact_ints(points)
        tri = np.asarray(triangles)
        det, _ = orient2d_exact_vec(P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]])
        assert int(np.sum(det)) == _exact_hull_area2(points)  # covers the hull, no overlap
    assert empty_circle_violations(points, triangles, rtol=rtol) == 0


def _int_points(points) -> list[tuple[int, int]]:
    return [tuple(p) for p in exact_ints(np.asarray(points, dtype=np.float64)).tolist()]


_MARGIN = Fraction(1e-11)


def _convex_enough(a, b, c, margin=_MARGIN):
    """Exact: orient(a, b, c) > margin * permanent, on integer coordinates."""
    p1 = (a[0] - c[0]) * (b[1] - c[1])
    p2 = (a[1] - c[1]) * (b[0] - c[0])
    return (p1 - p2) * margin.denominator > margin.numerator * (abs(p1) + abs(p2))


def flippable_edges(points, tris, exact_points=None):
    """Interior edges (b, c) whose quadrilateral is strictly convex, with their triangles
    (exact orientation tests; `exact_points`: `_int_points(points)`, if already made)."""
    P = _int_points(points) if exact_points is None else exact_points
    owner = {}
    for ti, (p, q, r) in enumerate(tris):
        for e in ((p, q), (q, r), (r, p)):
            owner[e] = ti
    out = []
    for (b, c), t in owner.items():
        if b < c and (c, b) in owner:
            s = owner[(c, b)]
            a = next(v for v in tris[t] if v not in (b, c))
            d = next(v for v in tris[s] if v not in (b, c))
            # strictly convex with a margin, so no flip makes a (nearly) degenerate triangle
            if _convex_enough(P[a], P[b], P[d]) and _convex_enough(P[a], P[d], P[c]):
                out.append((t, s, a, b, c, d))
    return out


def ccw(points, tri):
    a, b, c = tri
    return tri if orient2d_exact(points[a], points[b], points[c])[0] > 0 else (a, c, b)


def scramble(mesh: dm.Mesh, n_flips: int, seed: int = 0) -> np.ndarray:
    """Triangles after `n_flips` random flips of convex quads (ignores Delaunay-ness)."""
    rng = np.random.default_rng(seed)
    pts = np.asarray(mesh.points)
    tris = [tuple(int(v) for v in t) for t in np.asarray(mesh.triangles)]
    exact = _int_points(pts)
    for _ in range(n_flips):
        cand = flippable_edges(pts, tris, exact)
        if not cand:
            break
        t, s, a, b, c, d = cand[rng.integers(len(cand))]
        tris[t] = (a, b, d)
        tris[s] = (d, c, a)
    return np.asarray(tris)


def all_triangulations(points, start) -> list[np.ndarray]:
    """Every triangulation of the point set, by breadth-first search of the flip graph.

    The flip graph of a planar point set is connected (every triangulation reaches the
    DT by Lawson flips), so this enumerates all triangulations using all the points.
    """
    pts = np.asarray(points)
    start = [ccw(pts, tuple(int(v) for v in t)) for t in np.asarray(start)]
    seen = {tri_set(start): start}
    frontier = [start]
    exact = _int_points(pts)
    while frontier:
        nxt = []
        for tris in frontier:
            for t, s, a, b, c, d in flippable_edges(pts, tris, exact):
                new = list(tris)
                new[t] = (a, b, d)
                new[s] = (d, c, a)
                key = tri_set(new)
                if key not in seen:
                    seen[key] = new
                    nxt.append(new)
        frontier = nxt
    return [np.asarray(t) for t in seen.values()]


def triangles_of(mesh):
    return np.asarray(mesh.triangles)


def permutations3():
    return list(itertools.permutations(range(3)))


def clipped_voronoi_moments(sites, vertices):
    """Mass, centroid and $\\int |x - p_i|^2$ of each cell $V_i \\cap \\Omega$ for sites in
    the convex polygon `vertices` (CCW), by scipy's Voronoi of the sites and their
    mirror images across every edge line, independent of diffmesh.

    For $q \\in \\Omega$ a mirror image $p'$ of a site $p$ is never nearer than $p$
    ($q$ and $p$ are on the same side of the mirror line), and for $q \\notin \\Omega$,
    across an edge line, the mirror of its nearest site across that line is nearer: so
    a site's cell in the augmented diagram is exactly $V_i \\cap \\Omega$.
    """
    import scipy.spatial

    p = np.asarray(sites, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    a, b = v, np.roll(v, -1, axis=0)
    mirrors = []
    for s, e in zip(a, b, strict=True):
        t = (e - s) / np.linalg.norm(e - s)
        w = p - s
        mirrors.append(s + 2.0 * (w @ t)[:, None] * t - w)
    vor = scipy.spatial.Voronoi(np.vstack([p, *mirrors]))
    n = p.shape[0]
    mass, centroid, second = np.zeros(n), np.zeros((n, 2)), np.zeros(n)
    for i in range(n):
        reg = vor.regions[vor.point_region[i]]
        assert -1 not in reg, "a site's augmented cell is unbounded"
        q = vor.vertices[reg] - p[i]  # relative to the site
        ang = np.arctan2(q[:, 1], q[:, 0])
        q = q[np.argsort(ang)]
        x0, y0 = q[:, 0], q[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        c = x0 * y1 - x1 * y0
        area = 0.5 * c.sum()
        mx = (c * (x0 + x1)).sum() / 6.0
        my = (c * (y0 + y1)).sum() / 6.0
        ixx = (c * (x0 * x0 + x0 * x1 + x1 * x1)).sum() / 12.0
        iyy = (c * (y0 * y0 + y0 * y1 + y1 * y1)).sum() / 12.0
        mass[i] = area
        centroid[i] = p[i] + np.array([mx, my]) / area
        second[i] = ixx + iyy
    return mass, centroid, second


# --------------------------------------------------------------------------------------
# Generated meshes (tests/test_generate.py, tests/test_cli.py)
# --------------------------------------------------------------------------------------

HEX_CVT = 5 / (18 * np.sqrt(3))  # 0.16038


def mesh_angles(mesh):
    """`(T, 3)` interior angles in degrees, corner by corner (NumPy, by `arctan2`)."""
    p = np.asarray(mesh.points)
    t = np.asarray(mesh.triangles)
    out = []
    for k in range(3):
        a, b, c = p[t[:, k]], p[t[:, (k + 1) % 3]], p[t[:, (k + 2) % 3]]
        u, v = b - a, c - a
        out.append(
            np.degrees(
                np.arctan2(np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]), np.sum(u * v, axis=1))
            )
        )
    return np.stack(out, axis=1)


GENERATE_CI = dict(n=2500, coarse=500, coarse_steps=150, level_steps=20, seed=4)
"""The `generate_mesh` call of CI: tests/test_cli.py::test_multilevel_run_is_generate_mesh
runs it through `diffmesh run mesh=multilevel` and `check_generated` on it (one
computation for both; it compiles a loop per level, about 30 s)."""


def check_generated(sol, n, domain):
    """The count, validity and quality `generate_mesh` claims, on the unit square."""
    m = sol.mesh
    assert abs(m.n_points - n) <= 0.02 * n
    assert [lv["n_points"] for lv in sol.levels][-1] == m.n_points
    assert len(sol.levels) == 2
    assert (exact_orientations(np.asarray(m.points), m.triangles) > 0).all()
    assert int(dm.count_illegal(m)) == 0
    ang = mesh_angles(m)
    assert ang.min() >= 30.0 and ang.max() <= 120.0
    ne = m.n_points * float(dm.CVTEnergy(domain=domain)(m.points, m))
    # measured 0.1692 here (seed 4); the boundary layer keeps small meshes above the hexagonal
    # bound, which no mesh beats
    assert HEX_CVT < ne < 0.172
    corners = np.asarray(domain.vertices)
    for c in corners:
        assert np.min(np.linalg.norm(np.asarray(m.points) - c, axis=1)) == 0.0
    assert sol.quality["met"] and sol.quality["reason"] is None
    assert sol.quality["min_angle_deg"] == pytest.approx(ang.min(), abs=1e-9)
