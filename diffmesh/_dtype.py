"""The dtype policy: float64 by default, float32 points where the user asks for them.

The package enables x64 (`diffmesh/__init__.py`), so a mesh's dtype is the user's choice.
Energies, gradients and the loop work in the points' dtype; the geometric decisions (the
flip predicates, the inversion count) are evaluated in float64 whatever the points'
dtype. A float32 coordinate is exactly representable in float64, so these decisions are
those of the stored mesh, made with float64's rounding: a float32 run keeps a valid,
Delaunay mesh as reliably as a float64 run.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def predicate_dtype():
    """The dtype the predicates are evaluated in: float64 (float32 if x64 is off)."""
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def for_predicates(x):
    """`x` cast to `predicate_dtype()` when it is a floating JAX or NumPy array."""
    if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating):
        return x.astype(predicate_dtype())
    return x


def cast_floating(tree, dtype):
    """Every floating-point array leaf of `tree` (an energy, a density, a lift) cast to
    `dtype`; other leaves unchanged. Under `jit` a cast to the same dtype is free."""

    def cast(x):
        if isinstance(x, jax.Array | np.ndarray) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype) if x.dtype != dtype else x
        return x

    return jax.tree.map(cast, tree)


def rounding_floor(dtype, factor: float = 4.0) -> float:
    """`factor` machine epsilons of `dtype`: below this a relative change is rounding."""
    return factor * float(jnp.finfo(dtype).eps)


def traced_float(x) -> np.ndarray:
    """A floating-point option (a tolerance, a step factor, a mesh's scale) as a 0-d
    float64 NumPy array, cast to the computation's dtype where it is used (`like`).

    Why: `eqx.filter_jit` traces array leaves and keys its cache (and the compiled
    program's constants) on every other leaf, so a Python float is compiled into the
    program: each new value compiled the loop again, a new `rtol` as much as a mesh
    whose area rounded differently (`initial_mesh(unit_square(), 2000, seed=2)`: scale
    0.0009999999999999998 against 0.001 for seeds 0, 1, 3, 4)."""
    return np.asarray(x, dtype=np.float64)


def like(x, y):
    """`x` (a `traced_float` or a Python number) in `y`'s dtype: as a Python float would
    be, weakly typed, in an operation with `y`."""
    return jnp.asarray(x, dtype=jnp.result_type(y))
