"""Differentiating through the optimised mesh: implicit differentiation at the final
connectivity, and a jaxopt cross-check of the minimiser.

At a minimiser $P^*(\\theta)$ of $E(P; \\theta)$ with the connectivity frozen,
$\\nabla_P E(P^*, \\theta) = 0$, so $dP^*/d\\theta = -(\\nabla_P^2 E)^{-1}\\,\\partial_\\theta\\nabla_P E$
(implicit function theorem). optimistix's `ImplicitAdjoint` applies exactly this, so any
scalar of the optimised points can be differentiated with respect to the parameters of
the energy (density, convex function) without differentiating through the iterations.
Only interior vertices are unknowns here (the boundary is held fixed), which keeps the
Hessian non-singular.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._energy._base import AbstractEnergy
from ._mesh import Mesh, VertexKind


def _free_index(mesh: Mesh) -> np.ndarray:
    return np.flatnonzero(np.asarray(mesh.vertex_kind) == VertexKind.INTERIOR)


def optimized_points(
    mesh: Mesh,
    energy: AbstractEnergy,
    *,
    rtol: float = 1e-12,
    atol: float = 1e-14,
    max_steps: int = 1000,
):
    """Minimise `energy` over the interior vertices at the connectivity of `mesh`.

    Differentiable with respect to `energy` (its density and convex-function parameters)
    through `optimistix.ImplicitAdjoint`. Start from an already optimised mesh (e.g.
    `optimize(...).mesh`): the solve then takes a few steps and the derivative is that of
    the optimum at this connectivity.

    **Returns:** `(n_points, 2)` optimised positions (boundary vertices unchanged).
    """
    idx = jnp.asarray(_free_index(mesh))
    base = mesh.points

    def fn(y, energy):
        return energy(base.at[idx].set(y), mesh)

    sol = optx.minimise(
        fn,
        optx.BFGS(rtol=rtol, atol=atol),
        base[idx],
        args=energy,
        adjoint=optx.ImplicitAdjoint(),
        max_steps=max_steps,
    )
    return base.at[idx].set(sol.value)


def jaxopt_minimize(mesh: Mesh, energy: AbstractEnergy, *, tol: float = 1e-12, maxiter: int = 2000):
    """Cross-check: `jaxopt.LBFGS` on the same energy, interior vertices free, connectivity
    frozen. **Returns:** `(points, energy value)`."""
    import warnings

    with warnings.catch_warnings():
        # jaxopt announces on import that it is unmaintained; it is only a cross-check here
        warnings.simplefilter("ignore", DeprecationWarning)
        import jaxopt

    idx = jnp.asarray(_free_index(mesh))
    base = mesh.points

    def fn(y):
        return energy(base.at[idx].set(y), mesh)

    res = jaxopt.LBFGS(fun=fn, tol=tol, maxiter=maxiter).run(base[idx])
    pts = base.at[idx].set(res.params)
    return pts, fn(res.params)
