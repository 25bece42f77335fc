"""Mesh metrics, vectorised and jit-compatible.

Shape quality (angles, radius ratio), validity (inverted / degenerate triangles), Rajan's
power-function quantities (``001_29beb783ef663dcb.txt`` §2 and Theorems 2, 4, 5) and the
interpolation error $Q(\\mathcal{T}, f, p)$ of ``002_37b963742fc69a97.txt`` Definition 2.2.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._dtype import for_predicates
from ._figures import host_angles
from ._functions import QuadraticForm, SquaredNorm
from ._geometry import circumcenters, cross2, orient2d, signed_areas, triangle_corners
from ._mesh import Mesh, is_padding
from ._quadrature import quadrature_points
from ._validate import _quad_degree


@eqx.filter_jit
def triangle_areas(mesh: Mesh) -> Float[Array, " n_triangles"]:
    """Signed area of every triangle (positive when counter-clockwise)."""
    return signed_areas(mesh.points, mesh.triangles)


@eqx.filter_jit
def edge_lengths(mesh: Mesh) -> Float[Array, "n_triangles 3"]:
    """Length of the edge opposite each corner, $\\ell_{tk} = |p_{k+1} - p_{k+2}|$."""
    p0, p1, p2 = triangle_corners(mesh.points, mesh.triangles)
    return jnp.stack(
        [
            jnp.linalg.norm(p2 - p1, axis=-1),
            jnp.linalg.norm(p0 - p2, axis=-1),
            jnp.linalg.norm(p1 - p0, axis=-1),
        ],
        axis=-1,
    )


@eqx.filter_jit
def angles(mesh: Mesh, *, degrees: bool = False) -> Float[Array, "n_triangles 3"]:
    """Interior angle at each corner, by $\\operatorname{atan2}(|u\\times v|, u\\cdot v)$."""
    ang = corner_angles(mesh.points[mesh.triangles])
    return jnp.degrees(ang) if degrees else ang


def corner_angles(p: Float[Array, "n_triangles 3 2"]) -> Float[Array, "n_triangles 3"]:
    """Interior angles (radians) of triangles given by their corner coordinates."""
    u = jnp.roll(p, -1, axis=1) - p
    v = jnp.roll(p, 1, axis=1) - p
    cross = cross2(u, v)
    return jnp.arctan2(jnp.abs(cross), jnp.sum(u * v, axis=-1))


@eqx.filter_jit
def min_angle(mesh: Mesh, *, degrees: bool = False) -> Float[Array, ""]:
    """Smallest interior angle of the mesh (padding triangles, `pad_mesh`, left out)."""
    ang = angles(mesh, degrees=degrees)
    return jnp.min(jnp.where(is_padding(mesh.triangles)[:, None], jnp.inf, ang))


@eqx.filter_jit
def max_angle(mesh: Mesh, *, degrees: bool = False) -> Float[Array, ""]:
    """Largest interior angle of the mesh (padding triangles left out)."""
    ang = angles(mesh, degrees=degrees)
    return jnp.max(jnp.where(is_padding(mesh.triangles)[:, None], -jnp.inf, ang))


@eqx.filter_jit
def radius_ratio(mesh: Mesh) -> Float[Array, " n_triangles"]:
    """$2r/R$ per triangle (1 for equilateral, 0 for degenerate).

    $r = 2|\\tau|/(a+b+c)$, $R = abc/(4|\\tau|)$, so $2r/R = 16|\\tau|^2 / ((a+b+c)\\,abc)$.
    """
    ell = edge_lengths(mesh)
    area = triangle_areas(mesh)
    return 16.0 * area * area / (jnp.sum(ell, axis=-1) * jnp.prod(ell, axis=-1))


@eqx.filter_jit
def count_inverted(mesh: Mesh, *, rtol: float = 1e-12) -> Int[Array, ""]:
    """Number of triangles that are inverted (clockwise) or degenerate.

    A triangle counts when its orientation determinant is at most `rtol` times its
    permanent, a scale-free threshold. Padding triangles (`pad_mesh`) do not count.
    """
    # in float64 for float32 points (`_dtype.py`): the decision is about the stored mesh
    p0, p1, p2 = triangle_corners(for_predicates(mesh.points), mesh.triangles)
    det, perm = orient2d(p0, p1, p2)
    return jnp.sum((det <= rtol * perm) & ~is_padding(mesh.triangles), dtype=jnp.int32)


@eqx.filter_jit
def circumradii(mesh: Mesh) -> Float[Array, " n_triangles"]:
    """Circumradius $R = abc / (4|\\tau|)$ of every triangle."""
    ell = edge_lengths(mesh)
    return jnp.prod(ell, axis=-1) / (4.0 * jnp.abs(triangle_areas(mesh)))


def power_function(mesh: Mesh, x: Float[ArrayLike, "*batch 2"]) -> Float[Array, "*batch"]:
    """Rajan's power function of each triangle, $F_\\tau(X) = R^2 - \\|X - X_c\\|^2$.

    ``001_29beb783ef663dcb.txt`` §2, Lemma 1: minus the power of $X$ with respect to the
    circumcircle; by Lemma 2, the height of the lifted triangle's plane above the
    paraboloid at $X$. Positive inside the circumcircle.

    **Arguments:** `x`: points of shape `(n_triangles, ..., 2)`, evaluated against the
    triangle of the same leading index.
    """
    x = jnp.asarray(x)
    xc = circumcenters(mesh.points, mesh.triangles)
    r2 = jnp.sum((mesh.points[mesh.triangles[:, 0]] - xc) ** 2, axis=-1)
    extra = x.ndim - 2
    xc = xc.reshape(xc.shape[:1] + (1,) * extra + (2,))
    r2 = r2.reshape(r2.shape + (1,) * extra)
    return r2 - jnp.sum((x - xc) ** 2, axis=-1)


@eqx.filter_jit
def is_self_centered(mesh: Mesh, *, atol: float = 1e-12) -> Bool[Array, " n_triangles"]:
    """Whether each triangle contains its circumcenter (in 2D: no obtuse angle).

    ``001_29beb783ef663dcb.txt`` §1; Theorem 5: a triangulation of only self-centered
    triangles is the Delaunay triangulation.
    """
    return jnp.all(angles(mesh) <= jnp.pi / 2 + atol, axis=-1)


@eqx.filter_jit
def min_containment_radius(mesh: Mesh) -> Float[Array, " n_triangles"]:
    """Radius of the smallest disk containing each triangle.

    The circumradius for a self-centered triangle, half the longest edge otherwise
    (``001_29beb783ef663dcb.txt`` §2, Lemma 3 and Fig. 1).
    """
    longest = jnp.max(edge_lengths(mesh), axis=-1)
    return jnp.where(is_self_centered(mesh, atol=0.0), circumradii(mesh), 0.5 * longest)


@eqx.filter_jit
def max_min_containment_radius(mesh: Mesh) -> Float[Array, ""]:
    """$\\max_\\tau$ of the min-containment radius; the DT minimises it (Rajan, Theorem 2)."""
    return jnp.max(min_containment_radius(mesh))


@eqx.filter_jit
def weighted_edge_sum(mesh: Mesh) -> Float[Array, ""]:
    """$\\sum_e \\ell_e^2 \\sum_{\\tau \\ni e} |\\tau| = \\sum_\\tau |\\tau| \\sum_{e\\subset\\tau}\\ell_e^2$.

    ``001_29beb783ef663dcb.txt`` Theorem 4: the Delaunay triangulation minimises this sum
    (it is $(d+1)(d+2)\\int F$ by Lemma 5).
    """
    ell = edge_lengths(mesh)
    return jnp.sum(jnp.abs(triangle_areas(mesh)) * jnp.sum(ell * ell, axis=-1))


def interpolation_error(
    mesh: Mesh, f, p: float | int = 1, *, quad_degree: int = 6, degree=None
) -> Float[Array, ""]:
    """$Q(\\mathcal{T}, f, p) = \\|f - f_{I,\\mathcal{T}}\\|_{L^p}$ for $1 \\le p \\le \\infty$.

    ``002_37b963742fc69a97.txt`` Definition 2.2. The $L^1$ and $L^2$ norms use
    `triangle_quadrature(quad_degree)` (exact for polynomial $f$ when `quad_degree` is at least the
    degree of $|f - f_I|^p$ and $f_I - f$ keeps one sign, as for convex $f$). The
    $L^\\infty$ norm is exact for $\\|x\\|^2$ and $x^T H x$: there $f_I - f$ on $\\tau$ is the
    power function, whose maximum over $\\tau$ is the squared min-containment radius
    (``001_29beb783ef663dcb.txt`` Lemmas 2–3; in the metric of $H$ for $x^T H x$). For
    other $f$ it is the maximum over the quadrature points and the barycentric lattice of
    order `quad_degree`.

    **Arguments:**

    - `mesh`: a `Mesh`.
    - `f`: a function of points `(..., 2) -> (...)` (e.g. a `SquaredNorm()`).
    - `p`: a real number in $[1, \\infty]$ (`jnp.inf` for the maximum); other values,
      and a non-number, raise `ValueError`. A finite $p$ integrates $|f - f_I|^p$ with
      the same quadrature (exact when that is a polynomial of degree at most
      `quad_degree`, e.g. an even $p$ for polynomial $f$).
    - `quad_degree`: quadrature degree / lattice order (`degree` is its deprecated alias).
    """
    quad_degree = _quad_degree(None if degree is not None else quad_degree, degree, 6)
    p = _exponent(p)
    if p == float("inf"):
        if isinstance(f, SquaredNorm):
            return max_min_containment_radius(mesh) ** 2
        if isinstance(f, QuadraticForm):
            # y = L^T x with H = L L^T turns x^T H x into |y|^2.
            L = jnp.linalg.cholesky(f.H)
            return max_min_containment_radius(mesh.with_points(mesh.points @ L)) ** 2
        return _sup_error_sampled(mesh, f, quad_degree)
    x, wa = quadrature_points(mesh.points, mesh.triangles, quad_degree)
    bary = _barycentric_of(mesh, x)
    fv = f(mesh.points)
    f_i = jnp.einsum("tqk,tk->tq", bary, fv[mesh.triangles])
    err = jnp.abs(f_i - f(x))
    if p == 1:
        return jnp.sum(jnp.abs(wa) * err)
    if p == 2:
        return jnp.sqrt(jnp.sum(jnp.abs(wa) * err * err))
    return jnp.sum(jnp.abs(wa) * err**p) ** (1.0 / p)


def _exponent(p) -> float:
    """The `p` of an $L^p$ norm: a real number in $[1, \\infty]$ (a Python or NumPy
    scalar, not a traced value: it selects the code path)."""
    if isinstance(p, bool) or not isinstance(p, int | float | np.integer | np.floating):
        raise ValueError(f"`p` must be a real number in [1, inf], got {p!r}.")
    p = float(p)
    if not (p >= 1.0):  # also catches NaN
        raise ValueError(f"`p` must be in [1, inf], got {p!r}.")
    return p


def _barycentric_of(mesh, x):
    p0, p1, p2 = triangle_corners(mesh.points, mesh.triangles)
    d1 = (p1 - p0)[:, None, :]
    d2 = (p2 - p0)[:, None, :]
    r = x - p0[:, None, :]
    det = cross2(d1, d2)
    l1 = cross2(r, d2) / det
    l2 = cross2(d1, r) / det
    return jnp.stack([1 - l1 - l2, l1, l2], axis=-1)


def _sup_error_sampled(mesh, f, order):
    i, j = np.meshgrid(np.arange(order + 1), np.arange(order + 1), indexing="ij")
    keep = i + j <= order
    lam = np.stack([i[keep], j[keep]], axis=1) / order
    bary = jnp.asarray(np.column_stack([1 - lam.sum(1), lam]))
    p = mesh.points[mesh.triangles]
    x = jnp.einsum("qk,tkd->tqd", bary, p)
    f_i = jnp.einsum("qk,tk->tq", bary, f(mesh.points)[mesh.triangles])
    return jnp.max(jnp.abs(f_i - f(x)))


def mesh_quality(mesh: Mesh) -> dict[str, float]:
    """A summary dict: angle extremes (degrees), radius ratios, inverted count (padding
    triangles left out)."""
    q = jax.device_get(_quality(mesh))  # one program and one transfer
    return {k: int(v) if k == "n_inverted" else float(v) for k, v in q.items()}


@eqx.filter_jit
def _quality(mesh):
    real = ~is_padding(mesh.triangles)
    rr = radius_ratio(mesh)
    return {
        "min_angle_deg": min_angle(mesh, degrees=True),
        "max_angle_deg": max_angle(mesh, degrees=True),
        "mean_radius_ratio": jnp.mean(rr, where=real),
        "min_radius_ratio": jnp.min(rr, where=real, initial=jnp.inf),
        "n_inverted": count_inverted(mesh),
    }


def host_mesh_quality(points, triangles, *, rtol: float = 1e-12) -> dict[str, float]:
    """`mesh_quality` on the host in NumPy, from the mesh's arrays: the same formulas
    (angles by $\\operatorname{atan2}(|u\\times v|, u\\cdot v)$, $2r/R = 16|\\tau|^2 /
    ((a+b+c)\\,abc)$, the inverted count of `count_inverted`), equal to it to rounding.

    Why: a report after a run (`diffmesh run`'s `metrics.json`) needs one evaluation,
    where `mesh_quality` compiles a program (0.3 s at 2,000 vertices, cold)."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(triangles)
    t = t[~is_padding(t)]
    ang = host_angles(p, t)
    c = p[t]  # (T, 3, 2)
    ell = np.linalg.norm(np.roll(c, -2, axis=1) - np.roll(c, -1, axis=1), axis=-1)
    det, perm = _host_orient(c)
    area = 0.5 * det
    rr = 16.0 * area * area / (ell.sum(axis=1) * ell.prod(axis=1))
    empty = t.shape[0] == 0
    return {
        "min_angle_deg": float("inf") if empty else float(ang.min()),
        "max_angle_deg": float("-inf") if empty else float(ang.max()),
        "mean_radius_ratio": float("nan") if empty else float(rr.mean()),
        "min_radius_ratio": float("inf") if empty else float(rr.min()),
        "n_inverted": int(np.sum(det <= rtol * perm)),
    }


def _host_orient(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`orient2d` of triangles given by their corners `(T, 3, 2)`, in NumPy."""
    acx, acy = c[:, 0, 0] - c[:, 2, 0], c[:, 0, 1] - c[:, 2, 1]
    bcx, bcy = c[:, 1, 0] - c[:, 2, 0], c[:, 1, 1] - c[:, 2, 1]
    p1, p2 = acx * bcy, acy * bcx
    return p1 - p2, np.abs(p1) + np.abs(p2)


def host_count_inverted(points, triangles, *, rtol: float = 1e-12) -> int:
    """`count_inverted` on the host in NumPy (float64, padding rows left out): for the
    host checks of a concrete mesh, which would otherwise compile a program."""
    t = np.asarray(triangles)
    t = t[~is_padding(t)]
    det, perm = _host_orient(np.asarray(points, dtype=np.float64)[t])
    return int(np.sum(det <= rtol * perm))


def host_min_angle(points: np.ndarray, tri: np.ndarray) -> float:
    """The smallest angle of the triangles `tri` in degrees, on the host: the angle
    opposite each triangle's shortest edge $a$, $\\theta = \\arctan2(4|A|, b^2 + c^2 -
    a^2)$ ($\\tan\\theta = \\sin\\theta / \\cos\\theta$ with $\\sin\\theta = 2|A|/(bc)$,
    $\\cos\\theta = (b^2 + c^2 - a^2)/(2bc)$): one `arctan2` per triangle where
    `host_angles` takes three (the per-iteration record of `host_lloyd`)."""
    p = np.asarray(points, dtype=np.float64)[tri]
    e = np.roll(p, -1, axis=1) - p  # edge k from corner k to corner k + 1
    sq = (e * e).sum(axis=2)
    area2 = np.abs(e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0])  # 2|A|
    a2 = sq.min(axis=1)
    theta = np.arctan2(2.0 * area2, sq.sum(axis=1) - 2.0 * a2)
    return float(np.degrees(theta.min())) if theta.size else float("nan")
