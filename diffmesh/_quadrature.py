"""Triangle quadrature of any degree: the Stroud conical (collapsed Gauss–Jacobi) product."""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
import scipy.special
from jaxtyping import Array, Float

from ._geometry import signed_areas
from ._validate import _quad_degree


@functools.lru_cache(maxsize=64)
def _rule(degree: int) -> tuple[np.ndarray, np.ndarray]:
    n = (degree + 2) // 2  # 2n - 1 >= degree
    # s carries the Jacobian weight (1 - s) of the collapse y = t (1 - s).
    xs, ws = scipy.special.roots_jacobi(n, 1.0, 0.0)
    xt, wt = scipy.special.roots_legendre(n)
    s = (xs + 1) / 2
    t = (xt + 1) / 2
    S, Tt = np.meshgrid(s, t, indexing="ij")
    W = np.outer(ws / 4, wt / 2)
    x = S.ravel()
    y = (Tt * (1 - S)).ravel()
    w = W.ravel()
    bary = np.stack([1 - x - y, x, y], axis=1)
    return bary, w / w.sum()


def triangle_quadrature(
    degree: int, dtype=None
) -> tuple[Float[Array, "n_q 3"], Float[Array, " n_q"]]:
    """A quadrature rule on the reference triangle, exact for polynomials of `degree`.

    $\\int_\\tau g\\,dx \\approx |\\tau| \\sum_q w_q\\, g(\\textstyle\\sum_k \\lambda_{qk} p_k)$: the
    conical product of an $n$-point Gauss–Jacobi rule ($\\alpha=1$) and an $n$-point
    Gauss–Legendre rule, $n = \\lceil (\\text{degree}+1)/2 \\rceil$, so $n^2$ points, all
    inside the triangle, all weights positive.

    **Arguments:** `degree`: polynomial degree to integrate exactly, `>= 0`; `dtype`: of
    the returned arrays (default float64; pass the points' dtype).

    **Returns:** `(barycentric, weights)` of shapes `(n_q, 3)` and `(n_q,)`, weights
    summing to one.
    """
    if not isinstance(degree, int | np.integer) or degree < 0:
        raise ValueError(f"`degree` must be a non-negative integer, got {degree!r}.")
    bary, w = _rule(int(degree))
    return jnp.asarray(bary, dtype=dtype), jnp.asarray(w, dtype=dtype)


def quadrature_points(points, triangles, degree: int):
    """Physical quadrature points `(n_triangles, n_q, 2)` and weights times area
    `(n_triangles, n_q)` (signed areas, so an inverted triangle integrates negatively)."""
    points = jnp.asarray(points)
    bary, w = triangle_quadrature(degree, points.dtype)
    p = points[jnp.asarray(triangles)]  # (T, 3, 2)
    x = jnp.einsum("qk,tkd->tqd", bary, p)
    area = signed_areas(points, triangles)
    return x, area[:, None] * w[None, :]


def integrate(mesh, fn, quad_degree: int = 4, *, degree=None) -> Float[Array, ""]:
    """$\\sum_\\tau \\int_\\tau g\\,dx$ by `triangle_quadrature(quad_degree)` on every
    triangle.

    **Arguments:** `mesh`: a `Mesh`; `fn`: a function of points `(..., 2) -> (...)`;
    `quad_degree`: exactness degree (`degree` is its deprecated alias).
    """
    quad_degree = _quad_degree(None if degree is not None else quad_degree, degree, 4)
    x, wa = quadrature_points(mesh.points, mesh.triangles, quad_degree)
    return jnp.sum(wa * fn(x))
