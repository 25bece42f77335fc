"""`AbstractEnergy` and the two final energies, `ODTEnergy` and `CVTEnergy`.

Abstract-or-final: the abstract class declares the fields and methods, the two concrete
classes implement them and are not subclassed further.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._density import AbstractDensity, Uniform, as_density, check_density
from .._functions import (
    AbstractConvexFunction,
    QuadraticForm,
    SquaredNorm,
    as_convex_function,
)
from .._geometry import signed_areas
from .._mesh import Mesh, VertexKind
from .._metrics import count_inverted
from .._quadrature import quadrature_points
from .._voronoi import VoronoiCells, default_clip_capacity, halfplanes
from ._cvt import cvt_fan_energy, cvt_fan_terms, cvt_gradient, cvt_terms
from ._odt import odt_energy, odt_update


class AbstractEnergy(eqx.Module):
    """A mesh energy $E(P)$ at fixed connectivity, differentiable in the points and in the
    parameters of its density (and convex function).

    Call `energy(points, mesh)` for the value at `points` with the connectivity of `mesh`,
    `energy.value(mesh)` at the mesh's own points, `energy.update(mesh)` for the method's
    closed-form fixed-point map (ODT update / Lloyd), and `energy.validate(mesh)` for the
    host-side input checks.
    """

    rho: eqx.AbstractVar[AbstractDensity]
    degree: eqx.AbstractVar[int]

    @abc.abstractmethod
    def __call__(self, points: Float[ArrayLike, "n_points 2"], mesh: Mesh) -> Float[Array, ""]:
        """$E$ at `points` with the connectivity of `mesh`."""

    @abc.abstractmethod
    def update(self, mesh: Mesh) -> Float[Array, "n_points 2"]:
        """The closed-form fixed-point map applied to every vertex (fixed connectivity)."""

    def value(self, mesh: Mesh) -> Float[Array, ""]:
        """$E$ at the mesh's own points."""
        return self(mesh.points, mesh)

    def validate(self, mesh: Mesh) -> None:
        """Raise `ValueError` for inputs the energy is not defined on.

        Checks: no inverted or degenerate triangle; $\\rho$ finite and non-negative at the
        vertices and quadrature points of every triangle; for the ODT energy, $u$ convex
        (non-negative Hessian eigenvalues) at the vertices and triangle centroids.
        """
        n_bad = int(count_inverted(mesh))
        if n_bad:
            raise ValueError(f"`mesh` has {n_bad} inverted or degenerate triangles.")
        x, _ = quadrature_points(mesh.points, mesh.triangles, max(self.degree, 1))
        pts = np.concatenate([np.asarray(mesh.points), np.asarray(x).reshape(-1, 2)])
        check_density(self.rho, pts, "rho")


class ODTEnergy(AbstractEnergy):
    """$E(P; \\mathcal{T}, u, \\rho) = \\sum_\\tau \\int_\\tau (u_I - u)\\,\\rho\\,dx$.

    ``000_6d9cd82716772d5f.txt`` "Optimal Delaunay triangulation" and "Generalization";
    ``002_37b963742fc69a97.txt`` Lemma 3.4. Closed form for $u=\\|x\\|^2$ and uniform
    $\\rho$, quadrature of `degree` otherwise.

    **Arguments:** `u`: convex function (`None`: $\\|x\\|^2$; a matrix $H$; a callable);
    `rho`: density (`None`: 1; a number; an `AbstractDensity`; a callable); `degree`:
    quadrature degree.
    """

    u: AbstractConvexFunction
    rho: AbstractDensity
    degree: int = eqx.field(static=True)

    def __init__(self, u=None, rho=None, degree: int = 6):
        self.u = as_convex_function(u)
        self.rho = as_density(rho)
        if not isinstance(degree, int) or degree < 1:
            raise ValueError(f"`degree` must be a positive integer, got {degree!r}.")
        self.degree = degree

    def __call__(self, points, mesh):
        return odt_energy(points, mesh.triangles, self.u, self.rho, self.degree)

    def update(self, mesh):
        rho = None if isinstance(self.rho, Uniform) else self.rho
        at_boundary = jnp.any(mesh.neighbors < 0, axis=1)
        return odt_update(mesh.points, mesh.triangles, self.u, rho, boundary_triangles=at_boundary)

    def validate(self, mesh):
        super().validate(mesh)
        if isinstance(self.u, SquaredNorm | QuadraticForm):
            return  # convex by construction (QuadraticForm checks H > 0)
        p = np.asarray(mesh.points)
        tri = np.asarray(mesh.triangles)
        x = np.concatenate([p, p[tri].mean(axis=1)])
        hess = jax.vmap(jax.hessian(lambda y: self.u(y)))(jnp.asarray(x))
        eig = np.asarray(jnp.linalg.eigvalsh(hess))
        scale = max(1.0, float(np.abs(eig).max()))
        bad = eig.min(axis=1) < -1e-10 * scale
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(
                f"`u` is not convex at {x[i].tolist()} (Hessian eigenvalue {eig[i].min():.3g} < 0)."
            )


class CVTEnergy(AbstractEnergy):
    """$E(P) = \\sum_i \\int_{V_i \\cap \\Omega} \\rho\\,\\|x - p_i\\|^2 dx$.

    ``000_6d9cd82716772d5f.txt`` "Voronoi Diagram" and "Centroidal Voronoi tessellation".
    With a convex `domain`, every site is free and its Voronoi cell is clipped exactly to
    $\\Omega$. With `domain=None`, only interior vertices contribute, with their unclipped
    dual cells (the mesh-smoothing variant, for non-convex domains and domains with holes;
    boundary vertices stay where they are). The mesh must be Delaunay (flip first).

    Two exact algorithms give the same values (tested to 1e-12):

    - `"fan"` (default): each triangle's signed share of its three cells, summed per
      vertex; only triangles whose circumcenter leaves $\\Omega$ are clipped
      (`fan_moments`). Needs the mesh to cover $\\Omega$ (its boundary on $\\partial\\Omega$,
      checked under jit), at most `clip_capacity` clipped triangles (default
      `default_clip_capacity(T)`, checked under jit), and has no degree limit.
    - `"polygon"`: the cell polygons (`voronoi_cells`) clipped one by one; also when the
      sites do not reach $\\partial\\Omega$. Vertex degree is limited by `max_degree`.

    **Arguments:** `rho`: density; `domain`: a convex `Polygon` or `None`; `algorithm`:
    `"fan"` or `"polygon"`; `max_degree`: ring capacity of the polygon algorithm;
    `degree`: quadrature degree (unused for uniform $\\rho$ by the fan, which is closed
    form); `clip_capacity`: static bound of the fan algorithm.
    """

    rho: AbstractDensity
    edges: Float[Array, "n_edges 2 2"] | None
    domain_area: float | None = eqx.field(static=True)
    algorithm: str = eqx.field(static=True)
    max_degree: int = eqx.field(static=True)
    degree: int = eqx.field(static=True)
    clip_capacity: int | None = eqx.field(static=True)

    def __init__(
        self,
        rho=None,
        domain=None,
        max_degree: int = 16,
        degree: int = 4,
        *,
        algorithm: str = "fan",
        clip_capacity: int | None = None,
    ):
        self.rho = as_density(rho)
        self.edges = None if domain is None else halfplanes(domain)
        self.domain_area = None if domain is None else float(domain.area)
        if algorithm not in ("fan", "polygon"):
            raise ValueError(f"`algorithm` must be 'fan' or 'polygon', got {algorithm!r}.")
        if not isinstance(max_degree, int) or max_degree < 3:
            raise ValueError(f"`max_degree` must be an integer >= 3, got {max_degree!r}.")
        if not isinstance(degree, int) or degree < 1:
            raise ValueError(f"`degree` must be a positive integer, got {degree!r}.")
        if clip_capacity is not None and (not isinstance(clip_capacity, int) or clip_capacity < 1):
            raise ValueError(
                f"`clip_capacity` must be a positive integer or None, got {clip_capacity!r}."
            )
        self.algorithm = algorithm
        self.max_degree = max_degree
        self.degree = degree
        self.clip_capacity = clip_capacity

    def terms(self, points, mesh: Mesh):
        """`(cells, mass, centroid, energy)` per site (see `cvt_terms`; `cells` is `None`
        for the fan algorithm)."""
        if self.algorithm == "fan":
            n_clipped, mass, centroid, energy = cvt_fan_terms(
                points, mesh, self.rho, self.edges, self.degree, self.clip_capacity
            )
            if self.edges is not None:
                ok = self._fan_ok(points, mesh, n_clipped)
                mass = jnp.where(ok, mass, jnp.nan)
                energy = jnp.where(ok, energy, jnp.nan)
                centroid = jnp.where(ok, centroid, jnp.nan)
            return None, mass, centroid, energy
        cells, mass, centroid, energy = cvt_terms(
            points, mesh, self.rho, self.edges, self.max_degree, self.degree
        )
        energy = eqx.error_if(
            energy,
            jnp.any(cells.overflow),
            "a vertex has more incident triangles than CVTEnergy.max_degree",
        )
        return cells, mass, centroid, energy

    def validate(self, mesh):
        """Also: for the fan algorithm in a domain, the mesh must cover $\\Omega$ and fit
        `clip_capacity`."""
        super().validate(mesh)
        if self.algorithm != "fan" or self.edges is None:
            return
        covered = float(self._covered_area(mesh.points, mesh))
        if not self._covers(covered):
            raise ValueError(
                f"`mesh` covers an area of {covered:.12g}, not the domain's "
                f"{self.domain_area:.12g}: CVTEnergy(algorithm='fan') needs the mesh boundary "
                "on the domain boundary; use algorithm='polygon' for free sites."
            )
        n_clipped = int(self.clipped_count(mesh))
        cap = self._capacity(mesh)
        if n_clipped > cap:
            raise ValueError(
                f"{n_clipped} triangles of `mesh` have their circumcenter outside the domain, "
                f"more than clip_capacity={cap}; pass a larger `clip_capacity`."
            )

    def clipped_count(self, mesh: Mesh):
        """Number of triangles whose circumcenter lies outside $\\Omega$ (those the fan
        algorithm clips; compare with `clip_capacity`)."""
        if self.edges is None:
            return jnp.int32(0)
        return cvt_fan_terms(mesh.points, mesh, self.rho, self.edges, self.degree, None)[0]

    def _capacity(self, mesh: Mesh) -> int:
        if self.clip_capacity is None:
            return default_clip_capacity(mesh.n_triangles)
        return self.clip_capacity

    def _covered_area(self, points, mesh: Mesh):
        # signed areas sum to the area inside the mesh boundary, inverted triangles or not
        return jnp.sum(signed_areas(jax.lax.stop_gradient(points), mesh.triangles))

    def _covers(self, covered):
        return jnp.abs(covered - self.domain_area) <= 1e-9 * self.domain_area

    def _fan_ok(self, points, mesh, n_clipped):
        """Whether the fan algorithm's moments are exact: at most `clip_capacity` clipped
        triangles, and the mesh covers $\\Omega$. Where not, the energy is NaN (an
        optimisation then stops with `Result.NONFINITE`; `validate` explains)."""
        return (n_clipped <= self._capacity(mesh)) & self._covers(self._covered_area(points, mesh))

    def __call__(self, points, mesh):
        points = jnp.asarray(points)
        if self.algorithm == "fan" and self.edges is not None:
            energy, n_clipped = cvt_fan_energy(
                points, mesh, self.rho, self.edges, self.degree, self.clip_capacity
            )
            return jnp.where(self._fan_ok(points, mesh, n_clipped), energy, jnp.nan)
        _, _, _, energy = self.terms(points, mesh)
        return jnp.sum(energy)

    def cells(self, mesh: Mesh) -> VoronoiCells:
        """The (clipped) Voronoi cells of the mesh vertices, as polygons (for plotting and
        inspection; always by the polygon algorithm)."""
        cells = cvt_terms(mesh.points, mesh, self.rho, self.edges, self.max_degree, self.degree)[0]
        return eqx.error_if(
            cells, jnp.any(cells.overflow), "a vertex has more incident triangles than max_degree"
        )

    def gradient(self, mesh: Mesh) -> Float[Array, "n_points 2"]:
        """The analytic gradient $2 m_i (p_i - c_i)$ (zero rows for excluded sites)."""
        _, mass, centroid, _ = self.terms(mesh.points, mesh)
        return cvt_gradient(mesh.points, mass, centroid)

    def update(self, mesh):
        """Lloyd's map $p_i \\leftarrow c_i$; excluded sites (interior mode) stay put."""
        _, mass, centroid, _ = self.terms(mesh.points, mesh)
        if self.edges is None:
            free = mesh.vertex_kind == VertexKind.INTERIOR
            return jnp.where(free[:, None], centroid, mesh.points)
        return centroid
