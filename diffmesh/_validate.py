"""Host-side argument checks shared by the constructors (NumPy, before any jit)."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np


_MAX_COORDINATE = 1e75
"""Largest accepted coordinate magnitude: the lifted in-circle determinant multiplies
fourth powers of coordinate differences, which overflow float64 near 1e77."""


def as_points(points, name: str = "points", *, dtype=None) -> np.ndarray:
    """Validate a `(N, 2)` coordinate array: numeric, finite, at least three points."""
    try:
        arr = np.asarray(points)
    except Exception as e:  # pragma: no cover - numpy raises many kinds
        raise ValueError(f"`{name}` could not be converted to an array: {e}") from e
    if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"`{name}` must be a numeric array, got dtype {arr.dtype}.")
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"`{name}` must have shape (n_points, 2), got {arr.shape}.")
    if dtype is None:
        dtype = arr.dtype if np.issubdtype(arr.dtype, np.floating) else np.float64
    arr = arr.astype(dtype)
    bad = ~np.all(np.isfinite(arr), axis=1)
    # compared as a Python float: 1e75 overflows a float32 array's dtype
    if not bad.any() and arr.size and float(np.abs(arr).max()) > _MAX_COORDINATE:
        raise ValueError(
            f"`{name}` has coordinates up to {float(np.abs(arr).max()):.3g}: above {_MAX_COORDINATE:g} "
            "the in-circle determinants (fourth powers of coordinates) overflow float64; "
            "rescale the input."
        )
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(
            f"`{name}` contains NaN or infinite coordinates at rows {idx[:10].tolist()}"
            + (" ..." if idx.size > 10 else "")
            + "."
        )
    if arr.shape[0] < 3:
        raise ValueError(f"`{name}` needs at least 3 points, got {arr.shape[0]}.")
    return arr


def check_not_collinear(points: np.ndarray, name: str = "points") -> None:
    """Raise if every point lies on one line (relative to the extent of the set)."""
    centred = points - points.mean(axis=0)
    scale = np.abs(centred).max()
    if scale == 0.0:
        raise ValueError(f"all of `{name}` coincide; a triangulation needs an area.")
    sv = np.linalg.svd(centred / scale, compute_uv=False)
    if sv[1] <= 1e-12 * sv[0] * np.sqrt(points.shape[0]):
        raise ValueError(f"all of `{name}` are collinear; a triangulation needs an area.")


def find_duplicates(points: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Map each point to the first point it coincides with (within `tol` per coordinate).

    Exact duplicates are found by sorting; a positive `tol` snaps to a grid of that size
    first, which merges points closer than `tol` (and occasionally a pair up to $2\\,$tol
    apart that straddles a grid line).
    """
    key = points if tol == 0.0 else np.round(points / tol)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return first[inverse.reshape(-1)]


def _deprecated(old: str, new: str) -> None:
    warnings.warn(
        f"{old} is deprecated; use {new} (the old name goes in the next release).",
        DeprecationWarning,
        stacklevel=3,
    )


def _quad_degree(quad_degree, degree, default: int) -> int:
    """The quadrature degree from `quad_degree` or the deprecated `degree` keyword."""
    if degree is not None:
        _deprecated("the `degree` keyword", "`quad_degree`")
        if quad_degree is not None:
            raise ValueError("pass `quad_degree` only (`degree` is its deprecated alias).")
        quad_degree = degree
    quad_degree = default if quad_degree is None else quad_degree
    if not isinstance(quad_degree, int) or isinstance(quad_degree, bool) or quad_degree < 1:
        raise ValueError(f"`quad_degree` must be a positive integer, got {quad_degree!r}.")
    return quad_degree


def check_point_callable(fn, name: str) -> None:
    """Trace a user callable `fn(x) -> scalar` on one abstract point `x: (2,)` (no FLOPs)
    and turn the usual mistakes into a `ValueError` naming the argument: NumPy inside
    (it cannot see traced values), Python `if` on the input, a non-scalar result."""
    x = jax.ShapeDtypeStruct((2,), jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    try:
        out = jax.eval_shape(fn, x)
    except jax.errors.TracerArrayConversionError:
        raise ValueError(
            f"`{name}` must be written with jax.numpy (`import jax.numpy as jnp`; jnp.exp, "
            "jnp.sum, ...), not NumPy: diffmesh traces it to compile and differentiate it, "
            "and NumPy cannot take a traced array."
        ) from None
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerBoolConversionError):
        raise ValueError(
            f"`{name}` uses Python control flow (`if`, `while`, `bool`) on its input; use "
            "jnp.where or jax.lax.cond so that it can be traced."
        ) from None
    except Exception as e:
        raise ValueError(
            f"`{name}` failed on one point x of shape (2,): {type(e).__name__}: {e}"
        ) from None
    shape = getattr(out, "shape", None)
    if shape != ():
        raise ValueError(
            f"`{name}` must return a scalar for one point x of shape (2,), got "
            f"{'shape ' + str(shape) if shape is not None else type(out).__name__}."
        )


def nodal_values(values, n_points: int, *, max_ndim: int | None = None, name: str = "values"):
    """Validate per-vertex values `(n_points, ...)` (at most `max_ndim` dimensions):
    numeric and real, and finite when concrete (a traced array is only shape-checked).

    **Returns:** the values as a JAX array.
    """
    if isinstance(values, jax.core.Tracer):
        arr = values
    else:
        try:
            host = np.asarray(values)
        except Exception as e:  # pragma: no cover - numpy raises many kinds
            raise ValueError(f"`{name}` could not be converted to an array: {e}") from e
        if host.dtype == object or not np.issubdtype(host.dtype, np.number):
            raise ValueError(f"`{name}` must be a numeric array, got dtype {host.dtype}.")
        if np.issubdtype(host.dtype, np.complexfloating):
            raise ValueError(f"`{name}` must be real, got a complex array.")
        arr = jnp.asarray(values)
    if arr.ndim < 1 or arr.shape[0] != n_points or (max_ndim is not None and arr.ndim > max_ndim):
        allowed = f"({n_points},) or ({n_points}, k)" if max_ndim == 2 else f"({n_points}, ...)"
        raise ValueError(
            f"`{name}` must have shape {allowed}, one value per vertex, got shape "
            f"{tuple(arr.shape)}."
        )
    if not isinstance(arr, jax.core.Tracer):
        bad = ~np.isfinite(np.asarray(arr)).reshape(n_points, -1).all(axis=1)
        if bad.any():
            idx = np.flatnonzero(bad)
            raise ValueError(
                f"`{name}` contains NaN or infinite entries at vertices {idx[:10].tolist()}"
                + (" ..." if idx.size > 10 else "")
                + "."
            )
    return arr
