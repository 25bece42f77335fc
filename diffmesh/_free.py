"""Free sites: CVT of a point set in a convex $\\Omega$, every site free, cells clipped.

``000_6d9cd82716772d5f.txt`` "Centroidal Voronoi tessellation": the classic input is a set
of sites in $\\Omega$, none of them on $\\partial\\Omega$, with the cells
$V_i \\cap \\Omega$. The convex hull of the sites changes as they move, and with it the
triangle count of their Delaunay triangulation, which flips cannot follow (the loop keeps
shapes static). So a few fixed **ghost** vertices far outside $\\Omega$ carry the hull:
every site is an interior vertex of the triangulation of sites and ghosts, whose triangle
count never changes.

The ghosts change no cell inside $\\Omega$. With at least one site in $\\Omega$, every
$q \\in \\Omega$ is within $\\operatorname{diam}\\Omega$ of a site, so a ghost farther than
$\\operatorname{diam}\\Omega$ from $\\Omega$ is never the nearest: its cell misses
$\\Omega$, and the cells of the sites clipped to $\\Omega$ are those of the sites alone.
The fan algorithm (`internal.fan_moments`) stays exact: a ghost's signed fan lies in the
convex hull of its cell's vertices and its hull-edge midpoints, all inside its cell when
each hull-edge midpoint is nearer its ghost than $\\Omega$ is (`check_free_sites`), so
it clips to nothing; and every triangle with a ghost has its circumcenter (a vertex of
the ghost's cell) outside $\\Omega$, so it is clipped.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import numpy.typing as npt
from jaxtyping import Array, Bool, Float

from ._delaunay import delaunay
from ._geometry import circumcenters
from ._mesh import Mesh, VertexKind, point_segment_distance
from ._voronoi import halfplanes


DEFAULT_GHOSTS = 8
"""Ghost vertices of `free_site_mesh`: a regular octagon of radius $4r$ around the disk
$(c, r)$ that holds $\\Omega$. Its vertices are $\\ge 3r \\ge$ diam away from $\\Omega$
and its edge midpoints $R\\cos(\\pi/8) - r = 2.70r$ from $\\Omega$, against the
$R\\sin(\\pi/8) = 1.53r$ to their ghosts that `check_free_sites` needs."""

_GHOST_RADIUS = 4.0


def _convex_edges(domain) -> np.ndarray:
    # `halfplanes` refuses a non-convex domain
    return np.asarray(halfplanes(domain))


def _sides(x, edges):
    """`(n_x, n_edges)` cross products $(b - a) \\times (x - a)$ of points `x` with the
    edges `(a, b)`: non-negative on the domain's side of every edge (NumPy or JAX
    arrays alike)."""
    a, b = edges[None, :, 0], edges[None, :, 1]
    d = b - a
    w = x[:, None, :] - a
    return d[..., 0] * w[..., 1] - d[..., 1] * w[..., 0]


def _outside(x: np.ndarray, edges: np.ndarray, tol: float) -> np.ndarray:
    """Points farther than `tol` outside the closed convex polygon of `edges`."""
    length = np.linalg.norm(edges[:, 1] - edges[:, 0], axis=-1)
    return (_sides(x, edges) / length < -tol).any(axis=1)


def _distance_to(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    d = point_segment_distance(x, edges).min(axis=1)
    return np.where(_outside(x, edges, 0.0), d, 0.0)


def _diameter(edges: np.ndarray) -> float:
    v = edges[:, 0]
    return float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1)))


def ghost_points(domain, n_ghosts: int = DEFAULT_GHOSTS) -> np.ndarray:
    """The `(n_ghosts, 2)` ghost vertices for `domain`: a regular polygon of radius
    $4r$ about the centre $c$ of the bounding box, $r = \\max_v \\|v - c\\|$ over the
    domain's vertices."""
    if isinstance(n_ghosts, bool) or not isinstance(n_ghosts, int) or n_ghosts < 6:
        raise ValueError(f"`n_ghosts` must be an integer >= 6, got {n_ghosts!r}.")
    v = np.asarray(domain.vertices, dtype=np.float64)
    c = 0.5 * (v.min(axis=0) + v.max(axis=0))
    r = float(np.max(np.linalg.norm(v - c, axis=1)))
    # half a step off the axes, so no ghost is collinear with an edge of a box domain
    t = 2.0 * np.pi * (np.arange(n_ghosts) + 0.5) / n_ghosts
    return c + _GHOST_RADIUS * r * np.stack([np.cos(t), np.sin(t)], axis=1)


def free_site_mesh(
    points: Float[npt.ArrayLike, "n_sites 2"],
    domain,
    *,
    n_ghosts: int = DEFAULT_GHOSTS,
    dtype=None,
) -> Mesh:
    """The triangulation of free sites in a convex `domain` for CVT: the Delaunay
    triangulation of the sites and `n_ghosts` far ghost vertices (`VertexKind.GHOST`),
    with every site an interior vertex.

    Rows `0 … n_sites-1` are the sites in input order, then the ghosts. `optimize(mesh,
    "cvt", domain=domain)` moves every site freely inside $\\Omega$ with its cell
    $V_i \\cap \\Omega$ (see this module's docstring for why the ghosts change nothing);
    `strip_ghosts` gives the triangulation of the sites alone.

    **Arguments:**

    - `points`: `(n_sites, 2)` sites inside the closed domain, distinct, at least one.
    - `domain`: a convex `Polygon`.
    - `n_ghosts`: number of ghost vertices (at least 6).
    - `dtype`: floating dtype of the mesh points.

    **Returns:** a `Mesh` with `n_sites + n_ghosts` points.

    **Raises:** `ValueError` when the domain is not convex or a site is outside it.
    """
    edges = _convex_edges(domain)
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1:
        raise ValueError(f"`points` must have shape (n_sites, 2), got {pts.shape}.")
    if not np.all(np.isfinite(pts)):
        raise ValueError("`points` must be finite.")
    scale = _diameter(edges)
    out = _outside(pts.astype(np.float64), edges, 1e-12 * scale)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise ValueError(
            f"`points`: {int(out.sum())} sites lie outside `domain` (first: row {i}, "
            f"{pts[i].tolist()}); free sites must start inside it."
        )
    ghosts = ghost_points(domain, n_ghosts)
    mesh = delaunay(np.vstack([pts.astype(np.float64), ghosts]), dtype=dtype or pts.dtype)
    n = pts.shape[0]
    if mesh.n_points != n + n_ghosts:
        raise ValueError("`points` has coincident sites; free sites must be distinct.")
    mesh = tag_ghosts(mesh, np.arange(mesh.n_points) >= n)
    check_free_sites(mesh, domain)
    return mesh


def tag_ghosts(mesh: Mesh, ghost: np.ndarray) -> Mesh:
    """`mesh` with the vertices of the boolean mask `ghost` tagged `VertexKind.GHOST`
    (on no segment) and no sliding segments left: a free-site mesh's hull is its
    ghosts (host-side; `free_site_mesh`, and `read_mesh` for a written one)."""
    kind = np.asarray(mesh.vertex_kind).copy()
    seg = np.asarray(mesh.vertex_segment).copy()
    kind[ghost], seg[ghost] = VertexKind.GHOST, -1
    return mesh.replace(
        vertex_kind=jnp.asarray(kind, dtype=jnp.int32),
        vertex_segment=jnp.asarray(seg, dtype=jnp.int32),
        segments=jnp.zeros((0, 2, 2), dtype=mesh.points.dtype),
    )


def has_ghosts(mesh: Mesh) -> bool:
    """Whether `mesh` has ghost vertices (host-side)."""
    return bool(np.any(np.asarray(mesh.vertex_kind) == VertexKind.GHOST))


def check_free_sites(mesh: Mesh, domain) -> None:
    """Refuse a free-site mesh whose ghosts could change a cell inside `domain`.

    Checks: every boundary vertex is a ghost and every other vertex an interior site
    inside the closed domain; every ghost is farther than $\\operatorname{diam}\\Omega$
    from $\\Omega$; every hull-edge midpoint is farther from $\\Omega$ than from its two
    ghosts (the conditions of the module docstring).

    **Raises:** `ValueError` naming the condition that fails.
    """
    edges = _convex_edges(domain)
    kind = np.asarray(mesh.vertex_kind)
    pts = np.asarray(mesh.points, dtype=np.float64)
    ghost = kind == VertexKind.GHOST
    if not ghost.any():
        raise ValueError("`mesh` has no ghost vertices; build it with free_site_mesh.")
    bnd = np.unique(mesh.boundary_edges())
    if not ghost[bnd].all():
        raise ValueError(
            "`mesh`: a boundary vertex is not a ghost; the ghosts must carry the hull."
        )
    sites = ~ghost
    if (kind[sites] != VertexKind.INTERIOR).any():
        raise ValueError("`mesh`: a site of a free-site mesh is fixed or on a segment.")
    diam = _diameter(edges)
    if _outside(pts[sites], edges, 1e-12 * diam).any():
        raise ValueError("`mesh`: a site lies outside `domain`.")
    if (_distance_to(pts[ghost], edges) <= diam).any():
        raise ValueError(
            "`mesh`: a ghost vertex is within diam(domain) of the domain, so its cell could "
            "reach inside it."
        )
    be = mesh.boundary_edges()
    mid = 0.5 * (pts[be[:, 0]] + pts[be[:, 1]])
    half = 0.5 * np.linalg.norm(pts[be[:, 0]] - pts[be[:, 1]], axis=1)
    if (_distance_to(mid, edges) <= half).any():
        raise ValueError(
            "`mesh`: a hull edge between ghosts passes too close to the domain (its midpoint "
            "is nearer the domain than its ghosts); use more ghosts."
        )


def is_free_site_start(mesh: Mesh, domain) -> bool:
    """Whether `mesh` is a triangulation of free sites in the convex `domain` (no
    ghosts yet): every point inside the closed domain and some boundary vertex off
    $\\partial\\Omega$ (so the mesh does not cover $\\Omega$)."""
    if domain is None or not domain.is_convex or has_ghosts(mesh):
        return False
    edges = _convex_edges(domain)
    pts = np.asarray(mesh.points, dtype=np.float64)
    tol = 1e-9 * _diameter(edges)
    if _outside(pts, edges, tol).any():
        return False
    bnd = np.unique(mesh.boundary_edges())
    return bool((point_segment_distance(pts[bnd], edges).min(axis=1) > tol).any())


def strip_ghosts(mesh: Mesh) -> Mesh:
    """The Delaunay triangulation of the sites of a free-site mesh, without the ghosts
    (the dual of their Voronoi diagram; rows in the same order). A mesh without ghosts
    is returned as it is."""
    kind = np.asarray(mesh.vertex_kind)
    ghost = kind == VertexKind.GHOST
    if not ghost.any():
        return mesh
    return delaunay(np.asarray(mesh.points)[~ghost], dtype=mesh.points.dtype)


def restricted_triangles(
    mesh: Mesh, edges: Float[Array, "n_edges 2 2"]
) -> Bool[Array, " n_triangles"]:
    """The restricted Delaunay triangles of free sites: those without a ghost vertex
    whose circumcenter (a vertex of the Voronoi diagram) lies in the closed domain of
    `edges`, i.e. the dual of the clipped cells $V_i \\cap \\Omega$. The quality metrics
    count these: the other site triangles join nearly collinear sites along the hull,
    slivers of any point set that no cell inside $\\Omega$ sees."""
    real = ~jnp.any(mesh.vertex_kind[mesh.triangles] == VertexKind.GHOST, axis=1)
    cc = circumcenters(mesh.points, mesh.triangles)
    return real & jnp.all(_sides(cc, edges) >= 0, axis=1)


def confine(
    points: Float[Array, "n_points 2"], edges: Float[Array, "n_edges 2 2"]
) -> Float[Array, "n_points 2"]:
    """Each point outside the closed convex polygon of `edges` (counter-clockwise, as
    `internal.halfplanes`) moved to the nearest point of its boundary; points inside
    unchanged (bit-identical)."""
    inside = jnp.all(_sides(points, edges) >= 0, axis=1)
    a, b = edges[None, :, 0], edges[None, :, 1]
    d = b - a
    w = points[:, None, :] - a
    t = jnp.clip(jnp.sum(w * d, -1) / jnp.sum(d * d, -1), 0.0, 1.0)
    q = a + t[..., None] * d
    k = jnp.argmin(jnp.sum((points[:, None, :] - q) ** 2, -1), axis=1)
    near = jnp.take_along_axis(q, k[:, None, None], axis=1)[:, 0]
    return jnp.where(inside[:, None], points, near.astype(points.dtype))
