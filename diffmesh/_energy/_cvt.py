"""The CVT energy $E(P) = \\sum_i \\int_{V_i \\cap \\Omega} \\rho\\,\\|x - p_i\\|^2 dx$ and Lloyd's map.

``000_6d9cd82716772d5f.txt`` "Voronoi Diagram", CVT and Lloyd: the gradient is
$\\nabla_{p_i} E = 2 m_i (p_i - c_i)$ with $m_i = \\int_{V_i} \\rho$ and $c_i$ the
$\\rho$-centroid, so the fixed points of Lloyd's map $p_i \\leftarrow c_i$ are the critical
points of $E$.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Float

from .._density import Uniform
from .._mesh import Mesh
from .._voronoi import cell_moments, fan_moments, voronoi_cells


@eqx.filter_jit
def cvt_terms(points, mesh: Mesh, rho, edges, max_degree: int, quad_degree: int):
    """Per-site mass, centroid and energy term; sites that must be excluded get zeros.

    With `edges` (a convex domain) every site is free and its cell is clipped to
    $\\Omega$. Without, only interior vertices have cells (the mesh-smoothing variant).
    """
    # jit-compiled as a unit: op-by-op dispatch of the clipping is far slower than one
    # compiled call (and nested under an outer jit it is simply inlined)
    m = eqx.tree_at(lambda x: x.points, mesh, points)
    cells = voronoi_cells(m, edges, max_degree)
    mass, first, energy = cell_moments(cells, m.points, rho, quad_degree)
    centroid = first / jnp.where(mass > 0, mass, 1.0)[:, None]
    centroid = jnp.where((mass > 0)[:, None], centroid, m.points)
    return cells, mass, centroid, energy


def cvt_gradient(
    points: Float[Array, "n_points 2"], mass: Float[Array, " n_points"], centroid
) -> Float[Array, "n_points 2"]:
    """The analytic CVT gradient $\\nabla_{p_i}E = 2 m_i (p_i - c_i)$."""
    return 2.0 * mass[:, None] * (points - centroid)


def _fan(points, tri, nbr, rho, edges, quad_degree: int, capacity):
    """`(n_clipped, mass, first, energy)` per site from `fan_moments`, with $\\rho$ scaled
    in closed form when uniform and hull sites zeroed in the mesh-smoothing variant
    (`edges` None). With a `PolygonClip` every site keeps its cut cell: the cells then
    partition $\\Omega$, so the seed's gradient $2 m_i (p_i - c_i)$ holds for the sum."""
    if isinstance(rho, Uniform):
        mass, first, energy, n_clipped = fan_moments(
            points, tri, None, edges, quad_degree, capacity
        )
        mass, first, energy = rho.value * mass, rho.value * first, rho.value * energy
    else:
        mass, first, energy, n_clipped = fan_moments(points, tri, rho, edges, quad_degree, capacity)
    if edges is None:
        # hull vertices have no cell in the mesh-smoothing variant (their cells are
        # unbounded)
        k = jnp.arange(3)
        ends = jnp.stack([tri[:, (k + 1) % 3], tri[:, (k + 2) % 3]], axis=-1)  # (T, 3, 2)
        hit = jnp.where((nbr < 0)[..., None], ends, points.shape[0]).reshape(-1)
        keep = ~jnp.zeros(points.shape[0], dtype=bool).at[hit].set(True, mode="drop")
        mass = jnp.where(keep, mass, 0.0)
        first = jnp.where(keep[:, None], first, 0.0)
        energy = jnp.where(keep, energy, 0.0)
    return n_clipped, mass, first, energy


@eqx.filter_jit
def cvt_fan_terms(points, mesh: Mesh, rho, edges, quad_degree: int, capacity: int | None):
    """`cvt_terms` by the signed fan of each triangle (`fan_moments`): no cell polygons, no
    quad_degree limit, only triangles with a circumcenter outside $\\Omega$ clipped.

    **Returns:** `(n_clipped, mass, centroid, energy)`.
    """
    n_clipped, mass, first, energy = _fan(
        points, mesh.triangles, mesh.neighbors, rho, edges, quad_degree, capacity
    )
    safe = jnp.where(mass > 0, mass, 1.0)
    centroid = jnp.where((mass > 0)[:, None], points + first / safe[:, None], points)
    return n_clipped, mass, centroid, energy


def cvt_fan_energy(points, mesh: Mesh, rho, edges, quad_degree: int, capacity: int | None):
    """$E$ by the fan algorithm with the derivative in the points set to the seed's
    $\\nabla_{p_i} E = 2 m_i (p_i - c_i)$ (``000_6d9cd82716772d5f.txt``, CVT).

    Why a custom JVP: the fan pieces equal $V_i \\cap \\Omega$ only while the mesh covers
    $\\Omega$, so autodiff through them is exact for every motion that keeps boundary
    vertices on $\\partial\\Omega$ but not for a boundary vertex moving off it. The formula
    is exact in every direction. The cells do not depend on $\\rho$, so derivatives in
    the density's parameters are plain autodiff of the integrals. Second derivatives
    differentiate $2 m_i (p_i - c_i)$ through the fan: exact for motions that keep the
    mesh covering $\\Omega$ (use the polygon algorithm for others).

    **Returns:** `(energy, n_clipped)`.
    """
    dyn, static = eqx.partition(rho, eqx.is_inexact_array)
    return _fan_energy(
        points, dyn, mesh.triangles, mesh.neighbors, edges, static, quad_degree, capacity
    )


@functools.partial(jax.custom_jvp, nondiff_argnums=(5, 6, 7))
def _fan_energy(points, dyn, tri, nbr, edges, static, quad_degree, capacity):
    rho = eqx.combine(dyn, static)
    n_clipped, _, _, energy = _fan(points, tri, nbr, rho, edges, quad_degree, capacity)
    return jnp.sum(energy), n_clipped


@functools.partial(_fan_energy.defjvp, symbolic_zeros=True)
def _fan_energy_jvp(static, quad_degree, capacity, primals, tangents):
    points, dyn, tri, nbr, edges = primals
    dp, ddyn, _, _, dedges = tangents
    if any(not isinstance(t, SymbolicZero) for t in jax.tree.leaves(dedges)):
        raise NotImplementedError("CVTEnergy is not differentiable in the domain.")

    def f(d):
        rho = eqx.combine(d, static)
        n_clipped, _, first, energy = _fan(points, tri, nbr, rho, edges, quad_degree, capacity)
        return jnp.sum(energy), (first, n_clipped)

    is_zero = [isinstance(t, SymbolicZero) for t in jax.tree.leaves(ddyn)]
    if all(is_zero):
        (e, (first, n_clipped)), de = f(dyn), None
    else:
        ddyn = jax.tree.map(
            lambda t, x: jnp.zeros_like(x) if isinstance(t, SymbolicZero) else t, ddyn, dyn
        )
        (e, (first, n_clipped)), (de, _) = jax.jvp(f, (dyn,), (ddyn,))
    if not isinstance(dp, SymbolicZero):
        dpe = jnp.sum(-2.0 * first * dp)  # sum_i 2 m_i (p_i - c_i) . dp_i
        de = dpe if de is None else de + dpe
    de = jnp.zeros_like(e) if de is None else de
    return (e, n_clipped), (de, np.zeros((), dtype=jax.dtypes.float0))
