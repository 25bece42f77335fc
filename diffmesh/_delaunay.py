"""Delaunay triangulations by the lifting map (Qhull lower convex hull), host-side.

``000_6d9cd82716772d5f.txt`` "The Lifting Map": lift $p \\mapsto (p, \\|p\\|^2)$, take the
lower convex hull, project. ``002_37b963742fc69a97.txt`` §2: lifting by any convex $u$
instead gives $DT_u$ (Theorem 2.6), by $x^T H x$ gives $DT_H$ (Theorem 2.4).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.spatial

from ._functions import QuadraticForm, SquaredNorm, as_convex_function
from ._geometry import cross2
from ._mesh import Mesh
from ._validate import as_points, check_not_collinear, find_duplicates


def lower_hull_triangles(points: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """Triangles of the lower convex hull of the lifted points $(p_i, h_i)$, projected.

    Qhull triangulates non-simplicial facets (option ``Qt``), so cocircular points give
    some triangulation of their facet. Facets whose outward normal does not point down
    (the vertical ones over collinear hull points, and the upper hull) are dropped.

    **Returns:** `(n_triangles, 3)` int64 vertex indices, counter-clockwise.
    """
    n = points.shape[0]
    # One extra point high above the centroid (Qhull's "Qz" idea): the hull is then
    # full-dimensional even when every lifted point is coplanar (cocircular input), and
    # the lower hull is unchanged because the extra point lies above it.
    span = float(np.ptp(heights)) + float(np.max(np.ptp(points, axis=0))) ** 2 + 1.0
    top = np.r_[points.mean(axis=0), heights.max() + span]
    lifted = np.vstack([np.column_stack([points, heights]), top])
    try:
        hull = scipy.spatial.ConvexHull(lifted, qhull_options="Qt")
    except scipy.spatial.QhullError as e:
        raise ValueError(f"Qhull could not build the lifted hull of `points`: {e}") from e
    lower = (hull.equations[:, 2] < -1e-12) & (hull.simplices < n).all(axis=1)
    tri = hull.simplices[lower].astype(np.int64)
    p = points[tri]
    e1 = p[:, 1] - p[:, 0]
    e2 = p[:, 2] - p[:, 0]
    cross = cross2(e1, e2)
    scale = np.max(np.ptp(points, axis=0)) ** 2
    keep = np.abs(cross) > 1e-14 * scale
    tri = tri[keep]
    cw = cross[keep] < 0
    tri[cw] = tri[cw][:, [0, 2, 1]]
    return tri


def delaunay(
    points: npt.ArrayLike,
    lift=None,
    *,
    merge_duplicates: bool = False,
    duplicate_tol: float = 0.0,
    domain=None,
    dtype=None,
) -> Mesh:
    """The Delaunay triangulation of `points` by the lifting map, as a `Mesh`.

    $DT(P)$ is the projection of the lower convex hull of $\\{(p, u(p))\\}$ with
    $u = \\|x\\|^2$ (``000_6d9cd82716772d5f.txt`` "The Lifting Map"); with a convex `lift`
    $u$ it is $DT_u$ (``002_37b963742fc69a97.txt`` Theorem 2.6), with a matrix $H$ it is
    $DT_H$ (Theorem 2.4).

    **Arguments:**

    - `points`: `(n_points, 2)` coordinates, finite, not all collinear.
    - `lift`: `None`, a `(2, 2)` SPD matrix, an `AbstractConvexFunction` or a callable.
    - `merge_duplicates`: merge coincident points (within `duplicate_tol` per coordinate)
      instead of raising. Only the first of each group is kept, so the mesh has fewer
      points than the input.
    - `domain`: optional `Polygon` to tag boundary vertices against (it must be the
      convex hull of the points).
    - `dtype`: floating dtype of the mesh points.

    **Returns:** a `Mesh` (boundary edges constrained, corners tagged).
    """
    pts = as_points(points, "points", dtype=dtype)
    first = find_duplicates(pts, duplicate_tol)
    if (first != np.arange(pts.shape[0])).any():
        if not merge_duplicates:
            i = int(np.flatnonzero(first != np.arange(pts.shape[0]))[0])
            raise ValueError(
                f"`points` rows {int(first[i])} and {i} coincide; pass "
                "merge_duplicates=True to merge duplicate points."
            )
        pts = pts[np.unique(first)]
        if pts.shape[0] < 3:
            raise ValueError("`points` has fewer than 3 distinct points.")
    check_not_collinear(pts)
    u = as_convex_function(lift)
    if isinstance(u, SquaredNorm | QuadraticForm):
        # Quadratic lifts: translating changes the heights by an affine function and
        # scaling multiplies them, neither changes the lower hull; centring and scaling
        # first keeps Qhull's arithmetic well conditioned.
        centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        scale = np.max(np.ptp(pts, axis=0))
        local = (pts - centre) / scale
        if isinstance(u, SquaredNorm):  # on the host: u(local) is device dispatches
            heights = np.einsum("ni,ni->n", local, local).astype(np.float64)
        else:
            heights = np.asarray(u(local), dtype=np.float64)
    else:
        local = pts.astype(np.float64)
        heights = np.asarray(u(pts), dtype=np.float64)
    if not np.all(np.isfinite(heights)):
        raise ValueError("`lift` is not finite at every point of `points`.")
    tri = lower_hull_triangles(np.asarray(local, dtype=np.float64), heights)
    return Mesh.from_arrays(pts, tri, domain=domain, dtype=pts.dtype)
