"""The ODT energy $E(P) = \\sum_\\tau \\int_\\tau (u_I - u)\\,\\rho\\,dx$ and its vertex update.

``000_6d9cd82716772d5f.txt`` "Optimal Delaunay triangulation (ODT)" and "Generalization";
``002_37b963742fc69a97.txt`` §3, Lemma 3.4 (the energy is the $L^1$ interpolation error of
the convex $u$, so $u_I - u \\ge 0$).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from .._density import AbstractDensity, Uniform
from .._functions import AbstractConvexFunction, QuadraticForm, SquaredNorm
from .._geometry import circumcenters, signed_areas
from .._metrics import corner_angles
from .._quadrature import triangle_quadrature


def _uses_closed_form(u, rho) -> bool:
    return isinstance(u, SquaredNorm) and isinstance(rho, Uniform)


def odt_energy_closed_form(
    points: Float[ArrayLike, "n_points 2"], triangles: Int[ArrayLike, "n_triangles 3"]
) -> Float[Array, ""]:
    """$E = \\sum_\\tau \\frac{|\\tau|}{12}\\sum_{e \\subset \\tau} \\ell_e^2$ for
    $u = \\|x\\|^2$, $\\rho = 1$.

    Exact: on $\\tau$, $u_I - u$ is Rajan's power function, whose integral is
    $|\\tau|/((d+1)(d+2)) \\sum_{i<j} |p_i - p_j|^2$ (``001_29beb783ef663dcb.txt`` Lemma 5).
    Uses only edge vectors, so it is translation invariant to rounding.
    """
    p = jnp.asarray(points)[jnp.asarray(triangles)]
    e = jnp.roll(p, -1, axis=1) - p
    area = 0.5 * (e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0])
    return jnp.sum(area * jnp.sum(e * e, axis=(1, 2))) / 12.0


def odt_energy_quadrature(
    points: Float[ArrayLike, "n_points 2"],
    triangles: Int[ArrayLike, "n_triangles 3"],
    u: AbstractConvexFunction,
    rho: AbstractDensity,
    quad_degree: int = 6,
) -> Float[Array, ""]:
    """$E = \\sum_\\tau |\\tau| \\sum_q w_q \\,(u_I - u)(x_q)\\, \\rho(x_q)$ by
    `triangle_quadrature(quad_degree)`.

    $u_I - u$ does not change when an affine function is added to $u$, so it is evaluated
    with the Bregman divergence $D_u(\\cdot, p_0)$ at the triangle's first vertex: the
    values stay local (small) and the energy translation invariant to rounding.
    """
    points = jnp.asarray(points)
    bary, w = triangle_quadrature(quad_degree, points.dtype)
    p = points[jnp.asarray(triangles)]  # (T, 3, 2)
    area = signed_areas(points, triangles)
    x = jnp.einsum("qk,tkd->tqd", bary, p)
    p0 = p[:, :1, :]
    dv = u.bregman(p, p0)  # (T, 3), zero at vertex 0
    dx = u.bregman(x, p0)  # (T, Q)
    gap = jnp.einsum("qk,tk->tq", bary, dv) - dx
    return jnp.sum(area[:, None] * w[None, :] * gap * rho(x))


def odt_energy_of_triangles(
    points: Float[ArrayLike, "n_points 2"],
    triangles: Int[ArrayLike, "n_triangles 3"],
    u: AbstractConvexFunction | None = None,
    rho: AbstractDensity | None = None,
    quad_degree: int = 6,
) -> Float[Array, ""]:
    """The ODT energy of a triangle array (the kernel of `ODTEnergy` and `odt_energy`).

    The closed form for $u = \\|x\\|^2$ with uniform $\\rho$ (scaled by its value),
    quadrature of `quad_degree` otherwise (``002_37b963742fc69a97.txt`` Lemma 3.4).
    """
    u = SquaredNorm() if u is None else u
    rho = Uniform(1.0) if rho is None else rho
    if _uses_closed_form(u, rho):
        return rho.value * odt_energy_closed_form(points, triangles)
    return odt_energy_quadrature(points, triangles, u, rho, quad_degree)


def _area_gradients(p):
    """$\\nabla_{p_k}|\\tau| = \\tfrac12 r(p_{k+2} - p_{k+1})$, $r$ the +90° rotation
    (``000_6d9cd82716772d5f.txt`` "Property of $\\nabla_{p_i}|T_{ijk}|$")."""
    d = jnp.roll(p, -2, axis=1) - jnp.roll(p, -1, axis=1)  # p_{k+2} - p_{k+1}
    return 0.5 * jnp.stack([-d[..., 1], d[..., 0]], axis=-1)


def odt_gradient(
    points: Float[ArrayLike, "n_points 2"],
    triangles: Int[ArrayLike, "n_triangles 3"],
    u: AbstractConvexFunction | None = None,
) -> Float[Array, "n_points 2"]:
    """The seed's analytic gradient of $\\sum_\\tau \\int_\\tau u_I\\,dx$ ($\\rho = 1$).

    $\\nabla_{p_i} E = \\sum_{\\tau \\ni p_i} \\frac{\\nabla_{p_i}|\\tau|}{3}(u_i + u_j + u_k) +
    \\frac{|\\tau|}{3}\\nabla u(p_i)$ (``000_6d9cd82716772d5f.txt`` "Fix all other points
    except $p_i$"; ``002_37b963742fc69a97.txt`` (3.1)). At interior vertices this is the
    gradient of the ODT energy; at boundary vertices the energy also has the flux of
    $\\int_\\Omega u$ through the moving boundary, which this formula leaves out.
    """
    u = SquaredNorm() if u is None else u
    pts = jnp.asarray(points)
    tri = jnp.asarray(triangles)
    p = pts[tri]
    area = signed_areas(pts, tri)
    uv = u(p)  # (T, 3)
    grad_area = _area_gradients(p)
    grad_u = jax.vmap(jax.vmap(jax.grad(lambda x: u(x))))(p)
    g = grad_area * jnp.sum(uv, axis=1)[:, None, None] / 3.0 + area[:, None, None] / 3.0 * grad_u
    return jnp.zeros_like(pts).at[tri.reshape(-1)].add(g.reshape(-1, 2))


def odt_update(
    points: Float[ArrayLike, "n_points 2"],
    triangles: Int[ArrayLike, "n_triangles 3"],
    u: AbstractConvexFunction | None = None,
    rho: AbstractDensity | None = None,
    *,
    newton_steps: int = 8,
    boundary_triangles=None,
) -> Float[Array, "n_points 2"]:
    """The closed-form ODT vertex update $p_i^*$ for fixed connectivity, for every vertex.

    For $u = \\|x\\|^2$ and uniform $\\rho$ it is the area-weighted average of the
    circumcenters of the triangles around $p_i$,
    $p_i^* = \\sum_{\\tau \\ni p_i} |\\tau|\\,c_\\tau / \\sum_{\\tau \\ni p_i} |\\tau|$, the
    barycentric form of ``000_6d9cd82716772d5f.txt`` ("We prove $p_i^*$ is ..."). With a
    density, each triangle is weighted by $\\rho$ at its centroid (the standard
    density-weighted ODT update; exact for piecewise-constant $\\rho$ up to a term of
    second order in the step). For a general convex $u$ it solves
    $\\nabla u(p_i^*) - \\nabla u(p_i) = -\\sum \\bar\\rho_\\tau \\nabla_{p_i}|\\tau|\\,
    (\\tilde u_j + \\tilde u_k) / \\sum \\bar\\rho_\\tau|\\tau|$ with
    $\\tilde u = D_u(\\cdot, p_i)$ (``002_37b963742fc69a97.txt`` (1.3)), exactly for a
    quadratic form and by `newton_steps` Newton steps otherwise.

    `boundary_triangles` (optional `(n_triangles,)` bool, e.g. the triangles with a
    boundary edge): for these, a circumcenter outside the triangle is replaced by the
    centroid. Without it, the circumcenter of an obtuse boundary triangle lies outside
    $\\Omega$ and pulls the interior vertex onto the boundary, where the triangle
    degenerates (the usual boundary treatment of ODT smoothing, cf. Alliez et al. 2005).

    **Returns:** the updated positions of *all* vertices (callers keep the ones that must
    not move); a vertex in no triangle keeps its position.
    """
    u = SquaredNorm() if u is None else u
    pts = jnp.asarray(points)
    tri = jnp.asarray(triangles)
    p = pts[tri]
    area = signed_areas(pts, tri)
    rho_bar = jnp.ones_like(area) if rho is None else rho(jnp.mean(p, axis=1))
    weight = area * rho_bar
    n = pts.shape[0]
    flat = tri.reshape(-1)
    denom = jnp.zeros(n, pts.dtype).at[flat].add(jnp.repeat(weight, 3))
    safe = jnp.where(denom > 0, denom, 1.0)
    if isinstance(u, SquaredNorm):
        # a zero-area triangle (a padding row, `pad_mesh`) has weight 0; its 0/0
        # circumcenter would still make the sum NaN
        cc = jnp.where((area == 0)[:, None], p[:, 0], circumcenters(pts, tri))
        if boundary_triangles is not None:
            outside = jnp.any(jnp.cos(corner_angles(p)) < 0, axis=1)  # obtuse
            cc = jnp.where((boundary_triangles & outside)[:, None], jnp.mean(p, axis=1), cc)
        num = jnp.zeros_like(pts).at[flat].add(jnp.repeat(weight[:, None] * cc, 3, axis=0))
        return jnp.where((denom > 0)[:, None], num / safe[:, None], pts)
    # general u: right-hand side with the divergence at the moving vertex (local values)
    grad_area = _area_gradients(p)  # (T, 3, 2): gradient w.r.t. corner k
    pk = p[:, :, None, :]  # corner k (the moving vertex)
    others = p[:, None, :, :]  # all corners, row k
    dv = u.bregman(others, pk)  # (T, 3, 3): D_u(p_m, p_k); zero on the diagonal
    rhs = -rho_bar[:, None, None] * grad_area * jnp.sum(dv, axis=2)[:, :, None]
    g = jnp.zeros_like(pts).at[flat].add(rhs.reshape(-1, 2)) / safe[:, None]
    if isinstance(u, QuadraticForm):
        delta = 0.5 * jnp.linalg.solve(u.H, g.T).T
        return jnp.where((denom > 0)[:, None], pts + delta, pts)
    grad_u = jax.grad(lambda x: u(x))
    hess_u = jax.hessian(lambda x: u(x))

    def newton(x0, target):
        g0 = grad_u(x0)

        def step(x, _):
            r = grad_u(x) - g0 - target
            return x - jnp.linalg.solve(hess_u(x), r), None

        x, _ = jax.lax.scan(step, x0, None, length=newton_steps)
        return x

    new = jax.vmap(newton)(pts, g)
    return jnp.where((denom > 0)[:, None], new, pts)


def odt_energy_simplices(
    points: Float[ArrayLike, "n_points d"], simplices: Int[ArrayLike, "n_simplices d+1"]
) -> Float[Array, ""]:
    """The ODT energy of a simplicial mesh in $\\mathbb{R}^d$ for $u = \\|x\\|^2$, $\\rho = 1$.

    $E = \\sum_\\tau \\int_\\tau (u_I - u) = \\sum_\\tau \\frac{|\\tau|}{(d+1)(d+2)}
    \\sum_{i<j}\\|p_i - p_j\\|^2$ (``001_29beb783ef663dcb.txt`` Lemma 5;
    ``002_37b963742fc69a97.txt`` Lemma 3.4), with $|\\tau| = |\\det(p_k - p_0)|/d!$.
    """
    p = jnp.asarray(points)[jnp.asarray(simplices)]  # (T, d+1, d)
    d = p.shape[-1]
    vol = jnp.abs(jnp.linalg.det(p[:, 1:] - p[:, :1])) / _factorial(d)
    diff = p[:, :, None, :] - p[:, None, :, :]
    edges = 0.5 * jnp.sum(diff * diff, axis=(1, 2, 3))  # each pair counted once
    return jnp.sum(vol * edges) / ((d + 1) * (d + 2))


def _factorial(d: int) -> float:
    out = 1.0
    for k in range(2, d + 1):
        out *= k
    return out
