"""Convex functions $u$ used as lifts: the paraboloid, quadratic forms, any convex callable.

A convex function plays two roles in diffmesh: it is the lift whose lower convex hull gives
the function-dependent Delaunay triangulation $DT_u$ (``002_37b963742fc69a97.txt`` §2,
Definition 2.5 and Theorem 2.6), and it is the $u$ of the ODT energy. Each is an immutable
pytree, so its parameters can be differentiated.

Every function supplies its Bregman divergence
$D_u(p, q) = u(p) - u(q) - \\nabla u(q)\\cdot(p-q)$, the height of $u$ above its tangent plane
at $q$. Flip predicates use $D_u(\\cdot, d)$ as lifted heights relative to the fourth point
$d$: mathematically the same sign as the plain lifted test, numerically local.
"""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy.typing as npt
from jaxtyping import Array, ArrayLike, Float

from ._validate import check_point_callable


class AbstractConvexFunction(eqx.Module):
    """A convex function $u: \\mathbb{R}^2 \\to \\mathbb{R}$, evaluated point-wise.

    Subclasses implement `__call__` (values at points of shape `(..., 2)`) and
    `bregman`.
    """

    @abc.abstractmethod
    def __call__(self, x: Float[ArrayLike, "*batch 2"]) -> Float[Array, "*batch"]:
        """Value $u(x)$ at every point of `x`."""

    @abc.abstractmethod
    def bregman(
        self, p: Float[ArrayLike, "*batch 2"], q: Float[ArrayLike, "*batch 2"]
    ) -> Float[Array, "*batch"]:
        """Bregman divergence $D_u(p, q) = u(p) - u(q) - \\nabla u(q)\\cdot (p - q)$."""


class SquaredNorm(AbstractConvexFunction):
    """The paraboloid $u(x) = \\|x\\|^2$: the classical Delaunay lift.

    ``000_6d9cd82716772d5f.txt`` "The Lifting Map": $l(p) = (x, y, x^2+y^2)$.
    """

    def __call__(self, x):
        x = jnp.asarray(x)
        return x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1]

    def bregman(self, p, q):
        # Written with operators only so the NumPy reference evaluates the same formula.
        dx = p[..., 0] - q[..., 0]
        dy = p[..., 1] - q[..., 1]
        return dx * dx + dy * dy


class QuadraticForm(AbstractConvexFunction):
    """The anisotropic lift $u(x) = x^T H x$ with $H$ symmetric positive definite.

    Its lower hull is the Delaunay triangulation $DT_H$ under the metric $H$
    (``002_37b963742fc69a97.txt`` §2, Theorem 2.4).
    """

    H: Float[Array, "2 2"]

    def __init__(self, H: npt.ArrayLike):
        H = jnp.asarray(H, dtype=float)
        if H.shape != (2, 2):
            raise ValueError(f"`H` must have shape (2, 2), got {H.shape}.")
        if not bool(jnp.allclose(H, H.T)):
            raise ValueError("`H` must be symmetric.")
        if not bool(jnp.all(jnp.linalg.eigvalsh(H) > 0)):
            raise ValueError("`H` must be positive definite (all eigenvalues > 0).")
        self.H = H

    def _form(self, dx, dy):
        h = self.H
        return h[0, 0] * dx * dx + 2.0 * h[0, 1] * dx * dy + h[1, 1] * dy * dy

    def __call__(self, x):
        x = jnp.asarray(x)
        return self._form(x[..., 0], x[..., 1])

    def bregman(self, p, q):
        return self._form(p[..., 0] - q[..., 0], p[..., 1] - q[..., 1])


class ExpSquaredNorm(AbstractConvexFunction):
    """$u(x) = \\exp(\\|x\\|^2 / s)$, the example of ``000_6d9cd82716772d5f.txt``
    "Generalization" (with $s = 10$ on $\\Omega = [-5, 5]^2$)."""

    scale: Float[Array, ""]

    def __init__(self, scale: float | Float[ArrayLike, ""] = 10.0):
        self.scale = jnp.asarray(scale, dtype=float)

    def __call__(self, x):
        x = jnp.asarray(x)
        return jnp.exp(jnp.sum(x * x, axis=-1) / self.scale)

    def bregman(self, p, q):
        p = jnp.asarray(p)
        q = jnp.asarray(q)
        uq = self(q)
        grad_q = (2.0 / self.scale) * uq[..., None] * q
        # u(p) - u(q) = u(q) (exp((|p|^2-|q|^2)/s) - 1): expm1 keeps the small difference.
        diff = uq * jnp.expm1(jnp.sum((p - q) * (p + q), axis=-1) / self.scale)
        return diff - jnp.sum(grad_q * (p - q), axis=-1)


class ConvexFunction(AbstractConvexFunction):
    """Any user-supplied convex JAX callable `fn(x) -> scalar` on a single point `x: (2,)`.

    The divergence uses forward-mode autodiff for $\\nabla u(q)\\cdot(p-q)$. Convexity is the
    caller's promise; it is not checked here.
    """

    fn: Callable[[Array], Array]

    def __call__(self, x):
        x = jnp.asarray(x)
        flat = x.reshape(-1, 2)
        return jax.vmap(self.fn)(flat).reshape(x.shape[:-1])

    def bregman(self, p, q):
        p = jnp.asarray(p)
        q = jnp.asarray(q)
        shape = jnp.broadcast_shapes(p.shape, q.shape)
        p = jnp.broadcast_to(p, shape).reshape(-1, 2)
        q = jnp.broadcast_to(q, shape).reshape(-1, 2)

        def one(pi, qi):
            uq, slope = jax.jvp(self.fn, (qi,), (pi - qi,))
            return self.fn(pi) - uq - slope

        return jax.vmap(one)(p, q).reshape(shape[:-1])


def as_convex_function(lift, name: str = "lift") -> AbstractConvexFunction:
    """Normalise the `lift` argument of public functions: `None`, a matrix `H`, a callable.

    **Arguments:** `lift`: `None` (the paraboloid $\\|x\\|^2$), an
    `AbstractConvexFunction`, a `(2, 2)` array (the quadratic form $x^T H x$) or a
    callable on one point.
    """
    if lift is None:
        return SquaredNorm()
    if isinstance(lift, AbstractConvexFunction):
        return lift
    if callable(lift):
        check_point_callable(lift, name)
        return ConvexFunction(lift)
    try:
        arr = jnp.asarray(lift)
    except TypeError as e:
        raise ValueError(
            f"`{name}` must be None, an AbstractConvexFunction, a (2, 2) matrix H or a "
            f"callable; got {type(lift).__name__}."
        ) from e
    return QuadraticForm(arr)
