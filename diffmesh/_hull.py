"""Planar convex hulls: Qhull (the fast path) and the two trivial algorithms as oracles.

``000_6d9cd82716772d5f.txt`` "Trivial algorithms of Convex hull": Carathéodory's test
($O(n^4)$) and the separation test ($O(n^3)$). All three return the hull vertices (extreme
points only, never points in the relative interior of a hull edge) counter-clockwise,
starting from the lexicographically smallest point, so their outputs compare equal.
"""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt
import scipy.spatial

from ._validate import as_points, check_not_collinear, find_duplicates


def _orient(a, b, c):
    return (a[..., 0] - c[..., 0]) * (b[..., 1] - c[..., 1]) - (a[..., 1] - c[..., 1]) * (
        b[..., 0] - c[..., 0]
    )


def _ccw_from_lowest(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Sort extreme points counter-clockwise around their centroid, lowest (x, y) first."""
    p = points[idx]
    centre = p.mean(axis=0)
    ang = np.arctan2(p[:, 1] - centre[1], p[:, 0] - centre[0])
    idx = idx[np.argsort(ang, kind="stable")]
    start = int(np.lexsort((points[idx, 1], points[idx, 0]))[0])
    return np.roll(idx, -start)


def _prepare(points):
    pts = as_points(points, "points")
    first = find_duplicates(pts)
    if (first != np.arange(pts.shape[0])).any():
        raise ValueError("`points` contains duplicate points; convex hulls need distinct points.")
    check_not_collinear(pts)
    return pts


def convex_hull(points: npt.ArrayLike, method: str = "qhull") -> np.ndarray:
    """Indices of the convex-hull vertices of `points`, counter-clockwise.

    **Arguments:**

    - `points`: `(n_points, 2)` distinct points, not all collinear.
    - `method`: `"qhull"` (scipy's Qhull, $O(n \\log n)$), `"separation"` ($O(n^3)$) or
      `"caratheodory"` ($O(n^4)$), the last two from ``000_6d9cd82716772d5f.txt``.

    **Returns:** int64 indices, starting at the lexicographically smallest hull vertex.
    """
    pts = _prepare(points)
    if method == "qhull":
        idx = scipy.spatial.ConvexHull(pts).vertices.astype(np.int64)
    elif method == "separation":
        idx = _hull_separation(pts)
    elif method == "caratheodory":
        idx = _hull_caratheodory(pts)
    else:
        raise ValueError(
            f"`method` must be 'qhull', 'separation' or 'caratheodory', got {method!r}."
        )
    return _ccw_from_lowest(pts, idx)


def _hull_separation(pts: np.ndarray) -> np.ndarray:
    """$(p, q)$ is a hull edge iff every other point is strictly left of $\\vec{pq}$ or on
    the segment $\\overline{pq}$; the end points of hull edges are the hull vertices."""
    n = pts.shape[0]
    p = pts[:, None, None, :]
    q = pts[None, :, None, :]
    r = pts[None, None, :, :]
    o = _orient(p, q, r)  # (n, n, n): r relative to the directed line p -> q
    on_segment = (o == 0) & (
        ((r - p) * (r - q)).sum(-1) <= 0
    )  # between p and q (inclusive) when collinear
    good = (o > 0) | on_segment
    edge = good.all(axis=2) & ~np.eye(n, dtype=bool)
    return np.flatnonzero(edge.any(axis=1))


def _hull_caratheodory(pts: np.ndarray) -> np.ndarray:
    """$p$ is a hull vertex iff it lies in no closed triangle of three other points."""
    n = pts.shape[0]
    triples = np.array(list(itertools.combinations(range(n), 3)), dtype=np.int64)
    q, r, s = pts[triples[:, 0]], pts[triples[:, 1]], pts[triples[:, 2]]
    area = _orient(q, r, s)
    nondeg = area != 0
    triples, q, r, s, area = triples[nondeg], q[nondeg], r[nondeg], s[nondeg], area[nondeg]
    sign = np.sign(area)
    inside = np.zeros(n, dtype=bool)
    for i in range(n):  # the O(n) outer loop of the O(n^4) oracle; triples are vectorised
        x = pts[i]
        o1 = _orient(q, r, x) * sign
        o2 = _orient(r, s, x) * sign
        o3 = _orient(s, q, x) * sign
        uses_i = (triples == i).any(axis=1)
        inside[i] = np.any((o1 >= 0) & (o2 >= 0) & (o3 >= 0) & ~uses_i)
    return np.flatnonzero(~inside)
