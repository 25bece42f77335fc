"""Test helpers: scrambling flips, triangulation enumeration, brute-force predicates."""

from __future__ import annotations

import itertools

import numpy as np

import diffmesh as dm


def tri_set(triangles) -> frozenset:
    """A triangulation as a set of sorted vertex triples (orientation-free comparison)."""
    return frozenset(tuple(sorted(int(v) for v in t)) for t in np.asarray(triangles))


def _orient(a, b, c):
    return (a[0] - c[0]) * (b[1] - c[1]) - (a[1] - c[1]) * (b[0] - c[0])


def _convex_enough(a, b, c, rtol=1e-11):
    det, perm = dm.orient2d(np.asarray(a), np.asarray(b), np.asarray(c))
    return det > rtol * perm


def flippable_edges(points, tris):
    """Interior edges (b, c) whose quadrilateral is strictly convex, with their triangles."""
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
            if _convex_enough(points[a], points[b], points[d]) and _convex_enough(
                points[a], points[d], points[c]
            ):
                out.append((t, s, a, b, c, d))
    return out


def ccw(points, tri):
    a, b, c = tri
    return tri if _orient(points[a], points[b], points[c]) > 0 else (a, c, b)


def scramble(mesh: dm.Mesh, n_flips: int, seed: int = 0) -> np.ndarray:
    """Triangles after `n_flips` random flips of convex quads (ignores Delaunay-ness)."""
    rng = np.random.default_rng(seed)
    pts = np.asarray(mesh.points)
    tris = [tuple(int(v) for v in t) for t in np.asarray(mesh.triangles)]
    for _ in range(n_flips):
        cand = flippable_edges(pts, tris)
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
    while frontier:
        nxt = []
        for tris in frontier:
            for t, s, a, b, c, d in flippable_edges(pts, tris):
                new = list(tris)
                new[t] = (a, b, d)
                new[s] = (d, c, a)
                key = tri_set(new)
                if key not in seen:
                    seen[key] = new
                    nxt.append(new)
        frontier = nxt
    return [np.asarray(t) for t in seen.values()]


def empty_circle_violations(points, triangles, rtol=1e-9) -> int:
    """Brute force: number of (triangle, point) pairs with the point strictly inside the
    circumcircle (relative tolerance on the in-circle determinant)."""
    pts = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles)
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    count = 0
    for s in range(0, pts.shape[0], 256):
        d = pts[None, s : s + 256, :]
        det, perm = dm.lifted_orient(
            a[:, None],
            b[:, None],
            c[:, None],
            d,
            ((a[:, None] - d) ** 2).sum(-1),
            ((b[:, None] - d) ** 2).sum(-1),
            ((c[:, None] - d) ** 2).sum(-1),
        )
        count += int(np.sum(np.asarray(det) > rtol * np.asarray(perm)))
    return count


def triangles_of(mesh):
    return np.asarray(mesh.triangles)


def permutations3():
    return list(itertools.permutations(range(3)))
