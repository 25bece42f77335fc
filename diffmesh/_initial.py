"""Initial meshes of a domain: random or jittered points + Delaunay, or Shewchuk's Triangle."""

from __future__ import annotations

import numpy as np
import triangle as triangle_lib

from ._delaunay import delaunay
from ._domain import Polygon
from ._mesh import Mesh


_KINDS = ("random", "jittered", "triangle")


def _spacing(domain: Polygon, n: int) -> float:
    # n vertices of an equilateral mesh cover about n * (sqrt(3)/2) h^2.
    return float(np.sqrt(2.0 * domain.area / (np.sqrt(3.0) * n)))


def boundary_points(domain: Polygon, h: float, spacing=None) -> tuple[np.ndarray, np.ndarray]:
    """Points along every boundary loop at spacing about `h`, with the PSLG segments.

    **Arguments:** `domain`; `h`: the spacing; `spacing`: instead, a host callable
    `(k, 2) -> (k,)` of the local spacing (each edge gets the nearest integer to
    $\\int ds / h(s)$ points, placed where that integral passes each integer).

    **Returns:** `(points, segments)`: `(m, 2)` coordinates (the domain vertices included)
    and `(m, 2)` index pairs joining consecutive points of each loop.
    """
    pts, segs = [], []
    offset = 0
    for loop in domain.loops:
        a = loop
        b = np.roll(loop, -1, axis=0)
        length = np.linalg.norm(b - a, axis=1)
        if spacing is None:
            k = np.maximum(1, np.round(length / h).astype(np.int64))
            # vectorised: parameter t = i / k_e for i in [0, k_e) on each edge e
            edge = np.repeat(np.arange(loop.shape[0]), k)
            start = np.cumsum(np.r_[0, k[:-1]])
            t = (np.arange(k.sum()) - start[edge]) / k[edge]
        else:
            # (E, S) samples of 1 / h along each edge, their running integral (in
            # points), and its inverse at 0, 1, ..., k_e - 1 (a loop over the domain's
            # few edges)
            s = np.linspace(0.0, 1.0, 129)
            x = a[:, None, :] + s[None, :, None] * (b - a)[:, None, :]
            inv = 1.0 / np.asarray(spacing(x.reshape(-1, 2)), dtype=np.float64)
            g = inv.reshape(x.shape[:2]) * length[:, None]
            step = 0.5 * (g[:, 1:] + g[:, :-1]) / (s.size - 1)
            cum = np.concatenate([np.zeros((g.shape[0], 1)), np.cumsum(step, axis=1)], axis=1)
            k = np.maximum(1, np.round(cum[:, -1]).astype(np.int64))
            edge = np.repeat(np.arange(loop.shape[0]), k)
            t = np.concatenate(
                [np.interp(cum[e, -1] * np.arange(k[e]) / k[e], cum[e], s) for e in range(k.size)]
            )
        p = a[edge] + t[:, None] * (b - a)[edge]
        m = p.shape[0]
        idx = offset + np.arange(m)
        pts.append(p)
        segs.append(np.stack([idx, offset + (np.arange(m) + 1) % m], axis=1))
        offset += m
    return np.concatenate(pts), np.concatenate(segs)


def _hole_markers(domain: Polygon) -> np.ndarray:
    """A point strictly inside each hole (for Triangle's hole removal)."""
    marks = []
    for h in domain.holes:
        # Try the centroid, then points between the first vertex and the others.
        cand = [h.mean(axis=0)] + [0.5 * (h[0] + h[i]) for i in range(2, len(h))]
        inner = Polygon(h)
        for c in cand:
            if inner.contains(c[None])[0]:
                marks.append(c)
                break
        else:  # pragma: no cover - a simple polygon always has such a diagonal midpoint
            raise ValueError("could not find a point inside a hole of `domain`.")
    return np.asarray(marks, dtype=np.float64).reshape(-1, 2)


def triangle_output(domain: Polygon, vertices, segments, opts: str) -> dict:
    """Triangle's output dict for `vertices` and boundary `segments` in `domain` (its
    holes marked), with switches `opts`."""
    data = {"vertices": np.array(vertices, np.float64), "segments": np.array(segments)}
    if domain.holes:
        data["holes"] = _hole_markers(domain)
    return triangle_lib.triangulate(data, opts)


def _triangulate(domain: Polygon, vertices, segments, opts: str):
    out = triangle_output(domain, vertices, segments, opts)
    return np.asarray(out["vertices"], dtype=np.float64), np.asarray(out["triangles"])


def _weighted_spacing(domain: Polygon, n: int, weight, rng):
    """The local spacing of `n` vertices with density $c\\,w$
    ($\\int_\\Omega c\\,w = n$, the integral by 16,384 uniform samples), as a host
    callable: $n$ vertices of an equilateral mesh cover $n (\\sqrt3/2) h^2$."""
    lo = domain.vertices.min(axis=0)
    hi = domain.vertices.max(axis=0)
    x = lo + (hi - lo) * rng.random((16384, 2))
    inside = domain.contains(x)
    w = np.asarray(weight(x[inside]), dtype=np.float64)
    c = n / (domain.area * w.mean())

    def spacing(y):
        wy = np.maximum(np.asarray(weight(y), dtype=np.float64), 1e-300)
        return np.sqrt(2.0 / (np.sqrt(3.0) * c * wy))

    return spacing


def _interior_samples(domain, m, h, rng, kind, weight=None):
    margin = 0.3 * h
    lo = domain.vertices.min(axis=0)
    hi = domain.vertices.max(axis=0)
    box = float(np.prod(hi - lo))
    if kind == "random":
        out = np.zeros((0, 2))
        while out.shape[0] < m:  # rejection rounds, each vectorised
            want = int(1.3 * (m - out.shape[0]) * box / domain.area) + 16
            if weight is not None:
                want *= 4
            x = lo + (hi - lo) * rng.random((want, 2))
            x = x[domain.contains(x, margin=margin)]
            if weight is not None and x.shape[0]:
                # thinning: keep each with probability w / (the round's largest w)
                w = np.asarray(weight(x), dtype=np.float64).reshape(-1)
                x = x[rng.random(x.shape[0]) * w.max() < w]
            out = np.concatenate([out, x])
        return out[:m]
    # jittered: a hexagonal lattice a little finer than h, jittered, then m of them kept.
    hh = h * 0.9
    while True:
        nx = int(np.ceil((hi[0] - lo[0]) / hh)) + 2
        ny = int(np.ceil((hi[1] - lo[1]) / (hh * np.sqrt(3) / 2))) + 2
        i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
        x = lo[0] - hh + hh * (i + 0.5 * (j % 2))
        y = lo[1] - hh + hh * np.sqrt(3) / 2 * j
        grid = np.stack([x.ravel(), y.ravel()], axis=1)
        grid = grid + 0.25 * hh * (rng.random(grid.shape) - 0.5) * 2
        grid = grid[domain.contains(grid, margin=margin)]
        if grid.shape[0] >= m:
            return grid[rng.choice(grid.shape[0], size=m, replace=False)]
        hh *= 0.9


def initial_mesh(
    domain: Polygon,
    n: int = 1000,
    kind: str = "random",
    seed: int = 0,
    *,
    min_angle: float = 30.0,
    weight=None,
) -> Mesh:
    """An initial triangulation of `domain` with about `n` vertices, boundary tagged.

    **Arguments:**

    - `domain`: a `Polygon`.
    - `n`: target vertex count. `"random"` and `"jittered"` hit it exactly; `"triangle"`
      within about 10%.
    - `kind`:
      - `"random"`: boundary points at the mean spacing $h$, the rest uniformly random in
        $\\Omega$ (kept $0.3h$ from the boundary), then Delaunay (a constrained Delaunay
        triangulation by `triangle` when $\\Omega$ is not convex).
      - `"jittered"`: the same with a jittered hexagonal lattice inside.
      - `"triangle"`: a quality mesh from Shewchuk's Triangle (minimum angle
        `min_angle`, maximum area tuned to reach `n`).
    - `seed`: random seed.
    - `weight`: for `"random"`, a host callable `(k, 2) -> (k,)`, non-negative and
      positive somewhere: the interior points are drawn with density proportional to it
      (thinning of uniform samples by the largest weight of each round, so a weight
      peaked more sharply than the samples resolve is followed approximately).

    **Returns:** a `Mesh` tagged against `domain`: corners fixed, other boundary vertices
    sliding along their domain segment.
    """
    if not isinstance(domain, Polygon):
        raise ValueError(f"`domain` must be a diffmesh.Polygon, got {type(domain).__name__}.")
    if kind not in _KINDS:
        raise ValueError(f"`kind` must be one of {_KINDS}, got {kind!r}.")
    if not isinstance(n, int | np.integer) or n < 3:
        raise ValueError(f"`n` must be an integer >= 3, got {n!r}.")
    if weight is not None and kind != "random":
        raise ValueError(f"`weight` is for kind='random', got kind={kind!r}.")
    rng = np.random.default_rng(seed)
    h = _spacing(domain, n)
    if kind == "triangle":
        if not 0 < min_angle <= 34:
            raise ValueError(f"`min_angle` must be in (0, 34] degrees, got {min_angle}.")
        bp, bs = boundary_points(domain, h)
        max_area = 0.75 * np.sqrt(3) / 4 * h * h * 2.0
        for _ in range(12):  # a few secant steps on log(area) to hit the vertex count
            pts, tri = _triangulate(domain, bp, bs, f"pq{min_angle}a{max_area:.17g}Q")
            ratio = pts.shape[0] / n
            if abs(ratio - 1) < 0.05:
                break
            max_area *= ratio**1.1
        return Mesh.from_arrays(pts, tri, domain=domain)
    spacing = None if weight is None else _weighted_spacing(domain, n, weight, rng)
    bp, bs = boundary_points(domain, h, spacing=spacing)
    m = n - bp.shape[0]
    if m < 1:
        raise ValueError(
            f"`n` = {n} is too small for this domain: its boundary alone takes "
            f"{bp.shape[0]} vertices at the matching spacing."
        )
    inner = _interior_samples(domain, m, h, rng, kind, weight)
    pts = np.concatenate([bp, inner])
    if domain.is_convex:
        return delaunay(pts, domain=domain)
    # Non-convex or holed: the constrained Delaunay triangulation of the same points.
    out_pts, tri = _triangulate(domain, pts, bs, "pQ")
    if out_pts.shape[0] != pts.shape[0]:  # pragma: no cover - 'p' alone adds no points
        raise ValueError("Triangle inserted extra points into the constrained triangulation.")
    return Mesh.from_arrays(out_pts, tri, domain=domain)
