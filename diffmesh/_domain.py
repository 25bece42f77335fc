"""Polygonal domains $\\Omega$ (with holes) and the standard test domains."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import numpy as np
import numpy.typing as npt

from ._geometry import cross2
from ._validate import as_points


def _signed_area(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _loop_segments(v: np.ndarray) -> np.ndarray:
    return np.stack([v, np.roll(v, -1, axis=0)], axis=1)


def _segments_cross(segs: np.ndarray, loop_id: np.ndarray, pos: np.ndarray, sizes):
    """First pair of segments that intersect other than at a shared end point, or None."""
    a, b = segs[:, 0], segs[:, 1]
    scale = np.max(np.ptp(segs.reshape(-1, 2), axis=0))

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
            r[..., 0] - p[..., 0]
        )

    tol = 1e-12 * scale * scale
    A, B = a[:, None], b[:, None]
    C, D = a[None, :], b[None, :]
    o1, o2 = orient(A, B, C), orient(A, B, D)
    o3, o4 = orient(C, D, A), orient(C, D, B)
    proper = (o1 * o2 < 0) & (o3 * o4 < 0)
    # touching: an end point of one segment on the other (collinear overlaps included)

    def on_seg(p, q, r, o):
        return (np.abs(o) <= tol) & (((r - p) * (r - q)).sum(-1) <= tol)

    touch = on_seg(A, B, C, o1) | on_seg(A, B, D, o2) | on_seg(C, D, A, o3) | on_seg(C, D, B, o4)
    n = segs.shape[0]
    same = loop_id[:, None] == loop_id[None, :]
    size = np.asarray(sizes)[loop_id]
    adjacent = same & (
        ((pos[:, None] - pos[None, :]) % size[:, None] == 1)
        | ((pos[None, :] - pos[:, None]) % size[:, None] == 1)
    )
    bad = (proper | (touch & ~adjacent)) & ~np.eye(n, dtype=bool)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        return int(i), int(j)
    return None


class Polygon(eqx.Module):
    """A polygonal domain: one outer boundary loop and zero or more hole loops.

    The outer loop is stored counter-clockwise and every hole clockwise, so the domain is
    always on the left of its boundary segments.

    **Arguments:**

    - `vertices`: `(n, 2)` outer boundary, either orientation, not closed (the last
      vertex is joined to the first).
    - `holes`: sequence of `(m, 2)` hole loops inside the outer one.

    **Raises:** `ValueError` for a self-intersecting or degenerate loop, a hole outside
    the polygon, or holes that overlap.
    """

    vertices: np.ndarray
    holes: tuple[np.ndarray, ...]

    def __init__(
        self,
        vertices: npt.ArrayLike,
        holes: Sequence[npt.ArrayLike] = (),
    ):
        outer = as_points(vertices, "vertices", dtype=np.float64)
        loops = [outer] + [
            as_points(h, f"holes[{i}]", dtype=np.float64) for i, h in enumerate(holes)
        ]
        names = ["vertices"] + [f"holes[{i}]" for i in range(len(holes))]
        for name, v in zip(names, loops, strict=True):
            if (np.linalg.norm(v - np.roll(v, -1, axis=0), axis=1) == 0).any():
                raise ValueError(f"`{name}` repeats a vertex consecutively.")
        segs = np.concatenate([_loop_segments(v) for v in loops])
        loop_id = np.concatenate([np.full(len(v), i) for i, v in enumerate(loops)])
        pos = np.concatenate([np.arange(len(v)) for v in loops])
        hit = _segments_cross(segs, loop_id, pos, [len(v) for v in loops])
        if hit is not None:
            i, j = hit
            li, lj = names[loop_id[i]], names[loop_id[j]]
            if li == lj:
                raise ValueError(f"`{li}` self-intersects: edges {pos[i]} and {pos[j]} cross.")
            raise ValueError(f"`{li}` edge {pos[i]} crosses `{lj}` edge {pos[j]}.")
        for name, v in zip(names, loops, strict=True):
            if abs(_signed_area(v)) <= 1e-14 * np.max(np.ptp(v, axis=0)) ** 2:
                raise ValueError(f"`{name}` encloses no area.")
        if _signed_area(outer) < 0:
            outer = outer[::-1].copy()
        fixed_holes = []
        for i, h in enumerate(loops[1:]):
            if not _point_in_loop(h[:1], outer)[0]:
                raise ValueError(f"`holes[{i}]` lies outside `vertices`.")
            for k, other in enumerate(fixed_holes):
                if _point_in_loop(h[:1], other)[0] or _point_in_loop(other[:1], h)[0]:
                    raise ValueError(f"`holes[{i}]` and `holes[{k}]` are nested.")
            fixed_holes.append(h[::-1].copy() if _signed_area(h) > 0 else h)
        self.vertices = outer
        self.holes = tuple(fixed_holes)

    @property
    def loops(self) -> tuple[np.ndarray, ...]:
        """Outer loop (CCW) followed by the holes (CW)."""
        return (self.vertices, *self.holes)

    def segments(self) -> np.ndarray:
        """All boundary segments `(n_segments, 2, 2)`, the domain on their left."""
        return np.concatenate([_loop_segments(v) for v in self.loops])

    def corner_angles(self) -> np.ndarray:
        """The domain's interior angle (degrees) at every loop vertex, in the order of
        `loops` (at a vertex where a hole is convex it measures more than 180). The
        triangles at a corner of angle $\theta$ split it, so one of them has an angle of
        at most $\theta$: no mesh of the domain has a min angle above its smallest."""
        out = []
        for v in self.loops:
            d_in = v - np.roll(v, 1, axis=0)
            d_out = np.roll(v, -1, axis=0) - v
            cross = d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0]
            turn = np.arctan2(cross, np.sum(d_in * d_out, axis=1))  # left turns positive
            out.append(180.0 - np.degrees(turn))
        return np.concatenate(out)

    @property
    def area(self) -> float:
        """$|\\Omega|$: outer area minus hole areas."""
        return float(sum(_signed_area(v) for v in self.loops))

    @property
    def diameter(self) -> float:
        """Length of the bounding-box diagonal."""
        return float(np.linalg.norm(np.ptp(self.vertices, axis=0)))

    @property
    def is_convex(self) -> bool:
        """Whether $\\Omega$ is convex (no holes and no reflex outer vertex)."""
        if self.holes:
            return False
        v = self.vertices
        e = np.roll(v, -1, axis=0) - v
        cross = cross2(e, np.roll(e, -1, axis=0))
        return bool((cross >= -1e-12 * self.diameter**2).all())

    def contains(self, points: npt.ArrayLike, margin: float = 0.0) -> np.ndarray:
        """Boolean mask of points strictly inside $\\Omega$ and farther than `margin` from
        its boundary."""
        x = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        inside = _point_in_loop(x, self.vertices)
        for h in self.holes:
            inside &= ~_point_in_loop(x, h)
        if margin > 0:
            from ._mesh import point_segment_distance

            segs = self.segments()
            chunk = max(1, 2_000_000 // segs.shape[0])
            for s in range(0, x.shape[0], chunk):
                d = point_segment_distance(x[s : s + chunk], segs).min(axis=1)
                inside[s : s + chunk] &= d > margin
        return inside


def _point_in_loop(x: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """Crossing-number test, vectorised over points and edges (chunked over points)."""
    a = loop
    b = np.roll(loop, -1, axis=0)
    out = np.empty(x.shape[0], dtype=bool)
    chunk = max(1, 4_000_000 // loop.shape[0])
    for s in range(0, x.shape[0], chunk):
        px = x[s : s + chunk, 0:1]
        py = x[s : s + chunk, 1:2]
        cond = (a[None, :, 1] > py) != (b[None, :, 1] > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
                b[None, :, 1] - a[None, :, 1]
            )
        out[s : s + chunk] = (np.sum(cond & (px < xint), axis=1) % 2) == 1
    return out


def rectangle(x0: float = 0.0, y0: float = 0.0, x1: float = 1.0, y1: float = 1.0) -> Polygon:
    """The rectangle $[x_0, x_1] \\times [y_0, y_1]$."""
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"rectangle needs x1 > x0 and y1 > y0, got ({x0}, {y0}, {x1}, {y1}).")
    return Polygon([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def unit_square() -> Polygon:
    """$[0, 1]^2$."""
    return rectangle(0.0, 0.0, 1.0, 1.0)


def disk(n_sides: int = 64, radius: float = 1.0, center=(0.0, 0.0)) -> Polygon:
    """A regular `n_sides`-gon inscribed in the circle of `radius` around `center`."""
    if n_sides < 3:
        raise ValueError(f"`n_sides` must be at least 3, got {n_sides}.")
    if radius <= 0:
        raise ValueError(f"`radius` must be positive, got {radius}.")
    t = 2 * np.pi * np.arange(n_sides) / n_sides
    c = np.asarray(center, dtype=np.float64)
    return Polygon(c + radius * np.stack([np.cos(t), np.sin(t)], axis=1))


def l_shape() -> Polygon:
    """The L-shaped (non-convex) domain $[0,1]^2 \\setminus (\\tfrac12, 1]^2$."""
    return Polygon([[0, 0], [1, 0], [1, 0.5], [0.5, 0.5], [0.5, 1], [0, 1]])


def square_with_hole(hole: float = 0.5) -> Polygon:
    """$[0,1]^2$ minus the centred open square of side `hole`."""
    if not 0 < hole < 1:
        raise ValueError(f"`hole` must be in (0, 1), got {hole}.")
    lo, hi = 0.5 - hole / 2, 0.5 + hole / 2
    return Polygon(
        [[0, 0], [1, 0], [1, 1], [0, 1]], holes=[[[lo, lo], [hi, lo], [hi, hi], [lo, hi]]]
    )
