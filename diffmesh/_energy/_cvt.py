"""The CVT energy $E(P) = \\sum_i \\int_{V_i \\cap \\Omega} \\rho\\,\\|x - p_i\\|^2 dx$ and Lloyd's map.

``000_6d9cd82716772d5f.txt`` "Voronoi Diagram", CVT and Lloyd: the gradient is
$\\nabla_{p_i} E = 2 m_i (p_i - c_i)$ with $m_i = \\int_{V_i} \\rho$ and $c_i$ the
$\\rho$-centroid, so the fixed points of Lloyd's map $p_i \\leftarrow c_i$ are the critical
points of $E$.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._mesh import Mesh
from .._voronoi import cell_moments, voronoi_cells


@eqx.filter_jit
def cvt_terms(points, mesh: Mesh, rho, edges, max_degree: int, degree: int):
    """Per-site mass, centroid and energy term; sites that must be excluded get zeros.

    With `edges` (a convex domain) every site is free and its cell is clipped to
    $\\Omega$. Without, only interior vertices have cells (the mesh-smoothing variant).
    """
    # jit-compiled as a unit: op-by-op dispatch of the clipping is far slower than one
    # compiled call (and nested under an outer jit it is simply inlined)
    m = eqx.tree_at(lambda x: x.points, mesh, points)
    cells = voronoi_cells(m, edges, max_degree)
    mass, first, energy = cell_moments(cells, m.points, rho, degree)
    centroid = first / jnp.where(mass > 0, mass, 1.0)[:, None]
    centroid = jnp.where((mass > 0)[:, None], centroid, m.points)
    return cells, mass, centroid, energy


def cvt_gradient(
    points: Float[Array, "n_points 2"], mass: Float[Array, " n_points"], centroid
) -> Float[Array, "n_points 2"]:
    """The analytic CVT gradient $\\nabla_{p_i}E = 2 m_i (p_i - c_i)$."""
    return 2.0 * mass[:, None] * (points - centroid)
