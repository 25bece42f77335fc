"""Descent directions of the fixed-point methods (ODT update, Lloyd).

A direction is a displacement of every vertex, already constrained to the boundary rule
(`Problem.constrain`). The fixed-point step tries them in order: first
$d = \\Phi(P) - P$, the step to the energy's closed-form map $\\Phi$
(``000_6d9cd82716772d5f.txt``: the ODT update $p_i^*$, Lloyd's $p_i \\leftarrow c_i$),
which `Problem.evaluate` computes in the same pass as the energy and the loop carries;
then, when that is rejected, the diagonally preconditioned gradient below.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._boundary import constrain_displacement
from ._geometry import signed_areas


def patch_areas(mesh, rho=None):
    """$\\sum_{\\tau \\ni p_i} |\\tau|$ per vertex, or with `rho` the weighted
    $\\sum_{\\tau \\ni p_i} \\rho(c_\\tau) |\\tau|$ ($c_\\tau$ the centroid)."""
    p, tri = mesh.points, mesh.triangles
    area = jnp.abs(signed_areas(p, tri))
    if rho is not None:
        area = area * jnp.asarray(rho(jnp.mean(p[tri], axis=1)), p.dtype)
    return jnp.zeros(p.shape[0], p.dtype).at[tri.reshape(-1)].add(jnp.repeat(area, 3))


def diagonal_newton_direction(mesh, gradient):
    """$d_i = -\\nabla_{p_i} E \\,/\\, (\\tfrac23 \\sum_{\\tau \\ni p_i} |\\tau|)$ at interior
    vertices, zero elsewhere: the per-vertex Newton step of the ODT energy
    (``000_6d9cd82716772d5f.txt``, ODT: the vertex Hessian of $\\int u_I$ is
    $\\tfrac23 \\sum |\\tau|\\, I$), a descent direction for every energy.

    The closed-form update is not always a descent direction (boundary treatment,
    simultaneous moves); this one is. Interior vertices only: on the boundary the ODT
    gradient favours collapsing boundary triangles (their area leaves the energy).
    """
    w = patch_areas(mesh)
    d = -gradient / (2.0 * jnp.maximum(w, 1e-300) / 3.0)[:, None]
    return constrain_displacement(mesh, d, fix_boundary=True)
