"""Densities $\\rho$ on $\\Omega$ as pytrees with differentiable parameters.

Every density is an `AbstractDensity`: `rho(x)` evaluates at points of shape `(..., 2)`.
Parameters are array fields, so `jax.grad` with respect to a density (e.g. through
`eqx.filter_grad`) differentiates an energy in them.
"""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpy.typing as npt
from jaxtyping import Array, ArrayLike, Float

from ._validate import check_point_callable


class AbstractDensity(eqx.Module):
    """A density $\\rho: \\Omega \\to [0, \\infty)$, evaluated point-wise."""

    @abc.abstractmethod
    def __call__(self, x: Float[ArrayLike, "*batch 2"]) -> Float[Array, "*batch"]:
        """Value $\\rho(x)$ at every point of `x`."""


class Uniform(AbstractDensity):
    """$\\rho(x) = c$."""

    value: Float[Array, ""]

    def __init__(self, value: float | Float[ArrayLike, ""] = 1.0):
        self.value = jnp.asarray(value, dtype=float)

    def __call__(self, x):
        x = jnp.asarray(x)
        return jnp.broadcast_to(self.value, x.shape[:-1]).astype(x.dtype)


class GaussianBumps(AbstractDensity):
    """$\\rho(x) = b + \\sum_k a_k \\exp(-\\|x - m_k\\|^2 / (2 s_k^2))$."""

    centers: Float[Array, "k 2"]
    widths: Float[Array, " k"]
    amplitudes: Float[Array, " k"]
    base: Float[Array, ""]

    def __init__(self, centers, widths, amplitudes, base=1.0):
        self.centers = jnp.asarray(centers, dtype=float).reshape(-1, 2)
        k = self.centers.shape[0]
        self.widths = jnp.broadcast_to(jnp.asarray(widths, dtype=float), (k,))
        self.amplitudes = jnp.broadcast_to(jnp.asarray(amplitudes, dtype=float), (k,))
        self.base = jnp.asarray(base, dtype=float)

    def __call__(self, x):
        x = jnp.asarray(x)
        lead = (1,) * (x.ndim - 1)
        c = self.centers.reshape(lead + self.centers.shape)
        d2 = jnp.sum((x[..., None, :] - c) ** 2, axis=-1)
        a = self.amplitudes.reshape(lead + self.amplitudes.shape)
        s = self.widths.reshape(lead + self.widths.shape)
        return self.base + jnp.sum(a * jnp.exp(-d2 / (2 * s**2)), axis=-1)


class LogGaussianBumps(AbstractDensity):
    """$\\rho(x) = \\exp\\big(b + \\sum_k a_k \\exp(-\\|x - m_k\\|^2 / (2 s_k^2))\\big)$: a
    sum of Gaussians in $\\log\\rho$.

    Positive for any real coefficients $a_k$, and a change of $a_k$ scales $\\rho$ near
    $m_k$ by a factor, so a density that varies over orders of magnitude is reached with
    moderate coefficients: the parametrisation to learn a density with
    (`experiments/learn_density.py`). The energies are invariant under $\\rho \\to
    c\\rho$, which is $b \\to b + \\log c$.
    """

    log_rho: GaussianBumps
    """$\\log\\rho$ (its amplitudes are the coefficients $a_k$)."""

    def __init__(self, centers, widths, coefficients, base=0.0):
        self.log_rho = GaussianBumps(centers, widths, coefficients, base)

    def __call__(self, x):
        return jnp.exp(self.log_rho(x))


class TanhFront(AbstractDensity):
    """A smoothed step across the line $n\\cdot x = c$:
    $\\rho(x) = \\rho_0 + \\tfrac12(\\rho_1 - \\rho_0)(1 + \\tanh((n\\cdot x - c)/w))$."""

    normal: Float[Array, " 2"]
    offset: Float[Array, ""]
    width: Float[Array, ""]
    low: Float[Array, ""]
    high: Float[Array, ""]

    def __init__(self, normal=(1.0, 0.0), offset=0.5, width=0.05, low=1.0, high=10.0):
        n = jnp.asarray(normal, dtype=float)
        self.normal = n / jnp.linalg.norm(n)
        self.offset = jnp.asarray(offset, dtype=float)
        self.width = jnp.asarray(width, dtype=float)
        self.low = jnp.asarray(low, dtype=float)
        self.high = jnp.asarray(high, dtype=float)

    def __call__(self, x):
        s = (jnp.asarray(x) @ self.normal - self.offset) / self.width
        return self.low + 0.5 * (self.high - self.low) * (1.0 + jnp.tanh(s))


class GridDensity(AbstractDensity):
    """$\\rho$ sampled on a regular grid over `bounds`, bilinearly interpolated.

    `values[i, j]` is the value at $x = x_0 + j\\,\\Delta x$, $y = y_0 + i\\,\\Delta y$
    (row = y, like an image). Points outside the grid take the nearest edge value.
    """

    values: Float[Array, "ny nx"]
    bounds: Float[Array, " 4"]

    def __init__(self, values: npt.ArrayLike, bounds=(0.0, 0.0, 1.0, 1.0)):
        v = jnp.asarray(values, dtype=float)
        if v.ndim != 2 or min(v.shape) < 2:
            raise ValueError(f"`values` must be a 2D grid of at least 2x2, got {v.shape}.")
        self.values = v
        self.bounds = jnp.asarray(bounds, dtype=float)

    def __call__(self, x):
        x = jnp.asarray(x)
        x0, y0, x1, y1 = self.bounds
        ny, nx = self.values.shape
        u = jnp.clip((x[..., 0] - x0) / (x1 - x0) * (nx - 1), 0, nx - 1)
        v = jnp.clip((x[..., 1] - y0) / (y1 - y0) * (ny - 1), 0, ny - 1)
        j = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, nx - 2)
        i = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, ny - 2)
        fu = u - j.astype(u.dtype)  # explicit: int32 with a float is refused under strict promotion
        fv = v - i.astype(v.dtype)
        g = self.values
        return (
            (1 - fu) * (1 - fv) * g[i, j]
            + fu * (1 - fv) * g[i, j + 1]
            + (1 - fu) * fv * g[i + 1, j]
            + fu * fv * g[i + 1, j + 1]
        )


class DensityFunction(AbstractDensity):
    """Any user JAX callable `fn(x) -> scalar` on one point `x: (2,)`."""

    fn: Callable[[Array], Array]

    def __call__(self, x):
        x = jnp.asarray(x)
        return jax.vmap(self.fn)(x.reshape(-1, 2)).reshape(x.shape[:-1])


def as_density(rho, name: str = "rho") -> AbstractDensity:
    """Normalise a `rho` argument: `None` (uniform 1), a number, a density, or a callable
    (traced once on an abstract point, so a NumPy callable gets a clear error here)."""
    if rho is None:
        return Uniform(1.0)
    if isinstance(rho, AbstractDensity):
        return rho
    if isinstance(rho, int | float):
        return Uniform(float(rho))
    if callable(rho):
        check_point_callable(rho, name)
        return DensityFunction(rho)
    raise ValueError(
        f"`{name}` must be None, a number, an AbstractDensity or a callable, got {type(rho).__name__}."
    )


def check_density(rho: AbstractDensity, points: np.ndarray, name: str = "rho") -> None:
    """Host-side check: `rho` finite and non-negative at `points`, positive somewhere.

    **Raises:** `ValueError` naming `name` and the first offending point.
    """
    vals = np.asarray(rho(jnp.asarray(points)))
    bad = ~np.isfinite(vals)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"`{name}` is not finite at {np.asarray(points)[i].tolist()}.")
    if (vals < 0).any():
        i = int(np.argmin(vals))
        raise ValueError(
            f"`{name}` is negative ({vals[i]:.3g}) at {np.asarray(points)[i].tolist()}."
        )
    if not (vals > 0).any():
        raise ValueError(f"`{name}` is zero everywhere it was sampled.")
