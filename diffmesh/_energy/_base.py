"""`AbstractEnergy` and the two final energies, `ODTEnergy` and `CVTEnergy`.

Abstract-or-final: the abstract class declares the fields and methods, the two concrete
classes implement them and are not subclassed further.
"""

from __future__ import annotations

import abc
import copy
import functools
import weakref
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._density import AbstractDensity, Uniform, as_density, check_density
from .._dtype import cast_floating, for_predicates, rounding_floor
from .._fast import odt_closed_form_fused
from .._functions import (
    AbstractConvexFunction,
    QuadraticForm,
    SquaredNorm,
    as_convex_function,
)
from .._geometry import signed_areas
from .._mesh import Mesh, VertexKind, host_array, is_padding
from .._metrics import host_count_inverted
from .._quadrature import quadrature_points
from .._validate import _deprecated, _quad_degree
from .._voronoi import (
    PolygonClip,
    VoronoiCells,
    default_clip_capacity,
    halfplanes,
    polygon_clip,
)
from ._cvt import cvt_fan_energy, cvt_fan_terms, cvt_gradient, cvt_terms
from ._odt import _uses_closed_form, odt_energy_of_triangles, odt_update


def energy_entry_point(method):
    """An energy's evaluation entry point: compiled (`eqx.filter_jit`; inside a caller's
    `jit` it is inlined), with the energy's floating-point parameters (density, $u$,
    domain) cast to the dtype of its first argument, points or a `Mesh`, so float32
    points give float32 energies and gradients (`_dtype.py`).

    Compiled because evaluated eagerly a CVT energy dispatches thousands of small
    operations: `jax.grad` of the fan energy at N = 1000 took 9.4 s per call eagerly,
    every call; compiled, only the first call pays (about as much), later calls take
    milliseconds."""

    @functools.wraps(method)
    def wrapper(self, x, *args, **kwargs):
        dtype = (x.points if isinstance(x, Mesh) else jnp.asarray(x)).dtype
        return method(cast_floating(self, dtype), x, *args, **kwargs)

    compiled = eqx.filter_jit(wrapper)

    @functools.wraps(method)
    def entry(self, x, *args, **kwargs):
        # host checks of the connectivity first, outside the compiled program
        # (`AbstractEnergy._host_checked`)
        mesh = x if isinstance(x, Mesh) else (args[0] if args else kwargs.get("mesh"))
        return compiled(self._host_checked(mesh), x, *args, **kwargs)

    return entry


@functools.partial(jax.jit, static_argnums=1)
def _max_vertex_degree(triangles, n_points: int):
    """The largest number of (non-padding) triangles at one vertex."""
    v = jnp.where(is_padding(triangles)[:, None], n_points, triangles).reshape(-1)
    return jnp.max(jnp.zeros(n_points, jnp.int32).at[v].add(1, mode="drop"))


_DEGREES: dict[int, tuple] = {}
"""`_max_degree_of`'s results by the id of the triangles array, with a weak reference."""


def _max_degree_of(triangles, n_points: int) -> int:
    """`_max_vertex_degree` on the host, once per triangles array (arrays are immutable):
    at 1e6 triangles the check and its transfer took 8-28 ms, against 240 ms for the
    energy, on every eager call."""
    key = id(triangles)
    hit = _DEGREES.get(key)
    if hit is not None and hit[0]() is triangles:
        return hit[1]
    with jax.ensure_compile_time_eval():  # concrete under a caller's trace too
        top = int(_max_vertex_degree(triangles, n_points))
    try:
        ref = weakref.ref(triangles, lambda _, key=key: _DEGREES.pop(key, None))
    except TypeError:  # not weakly referable: not cached
        return top
    _DEGREES[key] = (ref, top)
    return top


def _traced(mesh) -> bool:
    """Whether the mesh's points are traced (inside `jit`, `vmap`, `grad`)."""
    return isinstance(mesh.points, jax.core.Tracer)


@eqx.filter_jit
def _check_points(points, triangles, degree: int):
    # one compiled program: op by op, the quadrature points were a dozen dispatches
    return quadrature_points(points, triangles, degree)[0]


class AbstractEnergy(eqx.Module):
    """A mesh energy $E(P)$ at fixed connectivity, differentiable in the points and in the
    parameters of its density (and convex function).

    Every energy takes `(points, mesh)`: `energy(points, mesh)` is the value at `points`
    with the connectivity of `mesh`, `energy.value(mesh)` the value at the mesh's own
    points, `energy.gradient(mesh)` its gradient in the points, `energy.update(mesh)` the
    closed-form fixed-point map (ODT update / Lloyd), `energy.value_grad_update(mesh)`
    all three in one evaluation (what the optimisation loop calls), and
    `energy.validate(mesh)` the host-side input checks.

    **To add an energy:** subclass, declare the fields `rho` and `quad_degree`, implement
    `__call__` and `update`. `value_grad_update` defaults to `jax.value_and_grad` plus
    `update`; override it with a fused kernel to give the energy a fast path (the loop
    needs no change). Override `check` for extra input checks.
    """

    rho: eqx.AbstractVar[AbstractDensity]
    quad_degree: eqx.AbstractVar[int]

    fixed_point_method: ClassVar[str | None] = None
    """The name of the method that steps to `update` (`None`: no such method)."""
    preferred_method: ClassVar[str | None] = None
    """The method `optimize` runs when none is given (`None`: `fixed_point_method`, or
    `"lbfgs"` without one; `default_method`)."""
    needs_delaunay: ClassVar[bool] = False
    """Whether the energy is only defined on the Delaunay mesh (then `flip="never"` is
    refused)."""
    order_invariant: ClassVar[bool] = False
    """Whether the value is independent of the vertex numbering (then `optimize` may
    renumber the vertices for memory locality)."""
    sum_of_triangles: ClassVar[bool] = False
    """Whether the value is $\\sum_\\tau e(\\text{corners of } \\tau)$ with
    `element_energy` $e$ (then `optimized_points` assembles the Hessian from the
    triangles' $6\\times 6$ blocks instead of Hessian-vector products)."""

    def element_energy(self, corners: Float[Array, "3 2"]) -> Float[Array, ""]:
        """The energy of one triangle with these corners, for an energy that is a sum of
        such terms (`sum_of_triangles`)."""
        raise NotImplementedError(f"{type(self).__name__} is not a sum over triangles.")

    @property
    def lift(self) -> AbstractConvexFunction:
        """The convex $u$ whose lifted Delaunay triangulation $DT_u$ the loop keeps
        (``002_37b963742fc69a97.txt`` §2); $\\|x\\|^2$ (the ordinary Delaunay) by default."""
        return SquaredNorm()

    def for_mesh(self, mesh: Mesh) -> AbstractEnergy:
        """This energy specialised on the host to a start mesh (default: itself). The
        loop compiles the specialised energy."""
        return self

    @abc.abstractmethod
    def __call__(self, points: Float[ArrayLike, "n_points 2"], mesh: Mesh) -> Float[Array, ""]:
        """$E$ at `points` with the connectivity of `mesh`."""

    @abc.abstractmethod
    def update(self, mesh: Mesh) -> Float[Array, "n_points 2"]:
        """The closed-form fixed-point map applied to every vertex (fixed connectivity)."""

    def value_grad_update(
        self, mesh: Mesh, *, fixed_boundary: bool = False, with_update: bool = True
    ) -> tuple[Float[Array, ""], Float[Array, "n_points 2"], Float[Array, "n_points 2"] | None]:
        """`(E, ∇E, update)` at the mesh's points, in one evaluation where the energy has a
        fused kernel.

        **Arguments:** `mesh`; `fixed_boundary`: the caller keeps every boundary vertex
        where it is, so the gradient rows of boundary vertices may be left inexact (a
        fused kernel may then skip the open stars there); `with_update`: also return
        `update(mesh)` (else `None`).

        The default is `autodiff_value_grad_update`: `jax.value_and_grad` of `__call__`
        and `update`. It is also the reference the fused overrides are tested against.
        """
        return autodiff_value_grad_update(self, mesh, with_update=with_update)

    def value(self, mesh: Mesh) -> Float[Array, ""]:
        """$E$ at the mesh's own points."""
        return self(mesh.points, mesh)

    def gradient(self, mesh: Mesh) -> Float[Array, "n_points 2"]:
        """$\\nabla_P E$ at the mesh's own points (every row exact)."""
        return self.value_grad_update(mesh, with_update=False)[1]

    def validate(self, mesh: Mesh) -> None:
        """Raise `ValueError` for inputs the energy is not defined on.

        Checks: no inverted or degenerate triangle; $\\rho$ finite and non-negative at the
        vertices and quadrature points of every triangle; then the energy's own `check`
        (for the ODT energy: $u$ convex at the vertices and triangle centroids).

        Host checks need concrete values: under `jit` or `vmap` (traced points) this
        returns without checking; validate the concrete mesh before tracing.
        """
        if _traced(mesh):
            return
        # on the host: each compiled check was a program of its own to compile
        points = host_array(mesh.points)
        n_bad = host_count_inverted(points, host_array(mesh.triangles))
        if n_bad:
            raise ValueError(f"`mesh` has {n_bad} inverted or degenerate triangles.")
        if isinstance(self.rho, Uniform):
            pts = points  # one value everywhere: the quadrature points add nothing
        else:
            x = _check_points(mesh.points, mesh.triangles, max(self.quad_degree, 1))
            pts = np.concatenate([points, host_array(x).reshape(-1, 2)])
        check_density(self.rho, pts, "rho")
        self.check(mesh)

    def check(self, mesh: Mesh) -> None:
        """Energy-specific host-side checks, run last by `validate` (default: none)."""

    def _host_checked(self, mesh) -> AbstractEnergy:
        """This energy, or a copy that knows what a check of `mesh`'s concrete
        connectivity proved, before an evaluation entry point compiles (default: itself).

        Why: a check inside the program (`eqx.error_if`) is a host callback, and JAX's
        persistent compilation cache keeps no program with one, so every process compiled
        such an energy again (measured: 218 s of compilation per run of the test suite)."""
        return self

    @property
    def degree(self) -> int:
        """Deprecated alias of `quad_degree`."""
        _deprecated("`degree`", "`quad_degree`")
        return self.quad_degree


def autodiff_value_grad_update(energy: AbstractEnergy, mesh: Mesh, *, with_update: bool = True):
    """`(E, ∇E, update or None)` by `jax.value_and_grad` of `energy(points, mesh)` and
    `energy.update(mesh)`: the default of `AbstractEnergy.value_grad_update` and the
    reference for its fused overrides (`optimize(..., fast=False)`)."""
    e, g = jax.value_and_grad(energy)(mesh.points, mesh)
    return e, g, energy.update(mesh) if with_update else None


class ODTEnergy(AbstractEnergy):
    """$E(P; \\mathcal{T}, u, \\rho) = \\sum_\\tau \\int_\\tau (u_I - u)\\,\\rho\\,dx$.

    ``000_6d9cd82716772d5f.txt`` "Optimal Delaunay triangulation" and "Generalization";
    ``002_37b963742fc69a97.txt`` Lemma 3.4. Closed form for $u=\\|x\\|^2$ and uniform
    $\\rho$, quadrature of `quad_degree` otherwise.

    **Arguments:** `u`: convex function (`None`: $\\|x\\|^2$; a matrix $H$; a callable);
    `rho`: density (`None`: 1; a number; an `AbstractDensity`; a callable); `quad_degree`:
    quadrature degree (`degree` is its deprecated alias).
    """

    u: AbstractConvexFunction
    rho: AbstractDensity
    quad_degree: int = eqx.field(static=True)

    fixed_point_method: ClassVar[str | None] = "odt-fixed-point"
    order_invariant: ClassVar[bool] = True
    sum_of_triangles: ClassVar[bool] = True

    def __init__(self, u=None, rho=None, *, quad_degree: int | None = None, degree=None):
        self.u = as_convex_function(u, "u")
        self.rho = as_density(rho)
        self.quad_degree = _quad_degree(quad_degree, degree, 6)

    @property
    def lift(self) -> AbstractConvexFunction:
        """$u$ itself: the connectivity is the function-dependent $DT_u$."""
        return self.u

    @energy_entry_point
    def __call__(self, points, mesh):
        return odt_energy_of_triangles(points, mesh.triangles, self.u, self.rho, self.quad_degree)

    def element_energy(self, corners):
        """$\\int_\\tau (u_I - u)\\,\\rho$ over the triangle with these `(3, 2)` corners."""
        one = jnp.asarray([[0, 1, 2]])
        return odt_energy_of_triangles(corners, one, self.u, self.rho, self.quad_degree)

    @energy_entry_point
    def update(self, mesh):
        rho = None if isinstance(self.rho, Uniform) else self.rho
        at_boundary = jnp.any(mesh.neighbors < 0, axis=1)
        return odt_update(mesh.points, mesh.triangles, self.u, rho, boundary_triangles=at_boundary)

    @energy_entry_point
    def value_grad_update(self, mesh, *, fixed_boundary=False, with_update=True):
        """The fused closed-form kernel (`internal.odt_closed_form_fused`: one pass, one
        scatter) for $u = \\|x\\|^2$ and uniform $\\rho$ when the boundary is fixed (its
        gradient is exact at interior vertices only); autodiff otherwise."""
        if fixed_boundary and _uses_closed_form(self.u, self.rho):
            bnd = jnp.any(mesh.neighbors < 0, axis=1)
            e, g, u = odt_closed_form_fused(mesh.points, mesh.triangles, bnd)
            return self.rho.value * e, self.rho.value * g, u if with_update else None
        return autodiff_value_grad_update(self, mesh, with_update=with_update)

    def check(self, mesh):
        """$u$ convex (non-negative Hessian eigenvalues) at the vertices and centroids."""
        if isinstance(self.u, SquaredNorm | QuadraticForm):
            return  # convex by construction (QuadraticForm checks H > 0)
        p = host_array(mesh.points)
        tri = host_array(mesh.triangles)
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
        # strictly convex where it matters: a u that is flat in some direction over most
        # of the mesh (a linear u; u = x^2 alone) gives an interpolation error that
        # ignores that direction, and its minimisers flatten triangles (measured: min
        # angle 0.05 degrees for a linear u). A singular Hessian at isolated points
        # (x^4 + y^4 at 0) is fine.
        flat = eig.min(axis=1) <= 1e-10 * scale
        if flat.mean() > 0.5:
            i = int(np.argmax(flat))
            raise ValueError(
                f"`u` is not strictly convex: its Hessian is singular at {flat.mean():.0%} "
                f"of the vertices and centroids (e.g. at {x[i].tolist()}, smallest "
                f"eigenvalue {eig[i].min():.3g}); the ODT energy needs a strictly convex u."
            )


class CVTEnergy(AbstractEnergy):
    """$E(P) = \\sum_i \\int_{V_i \\cap \\Omega} \\rho\\,\\|x - p_i\\|^2 dx$.

    ``000_6d9cd82716772d5f.txt`` "Voronoi Diagram" and "Centroidal Voronoi tessellation".
    With a convex `domain`, every site is free and its Voronoi cell is clipped exactly to
    $\\Omega$. With a non-convex `domain` (holes allowed), every vertex contributes its
    dual cell cut by $\\partial\\Omega$, $V_i \\cap \\Omega$; the boundary vertices move by
    the boundary rule of the loop. The cut cells partition $\\Omega$ and meet on
    bisectors, so the seed's gradient $2 m_i (p_i - c_i)$ is exact and Lloyd's step is a
    descent direction. (Until 2026-12 only interior vertices counted there. That sum's
    gradient is not $2 m_i (p_i - c_i)$ beside the boundary: the cells of interior
    vertices grow into the uncounted boundary cells. Its minimiser is not Lloyd's fixed
    point, and near that point Lloyd's step raised it: on the square with a hole the
    line search then halved to its floor at every step.) With `domain=None`, the
    mesh-smoothing variant: interior vertices with their unclipped dual cells (hull
    cells are unbounded). The mesh must be Delaunay (flip first).

    Why cut the cells of a non-convex domain: an interior vertex beside a boundary edge
    whose triangle is obtuse at it has its circumcenter beyond the edge, so its unclipped
    centroid lies outside $\\Omega$ and Lloyd's map pushes it onto the edge (measured on
    the L-shape: min angle 5.3°). The cut cell's centroid is inside.

    Two exact algorithms give the same values (tested to 1e-12):

    - `"fan"`: each triangle's signed share of its three cells, summed per vertex; only
      triangles whose circumcenter leaves $\\Omega$ are clipped (`internal.fan_moments`).
      Exact when the mesh covers $\\Omega$ (its boundary on $\\partial\\Omega$) and at
      most `clip_capacity` triangles are clipped (default
      `internal.default_clip_capacity(T)`); NaN otherwise. No degree limit.
    - `"polygon"`: the cell polygons (`voronoi_cells`) clipped one by one; also when the
      sites do not reach $\\partial\\Omega$. Vertex degree is limited by `max_degree`.
    - `"auto"` (default): the fan where it is exact, else the polygons (under `jit` both
      are compiled and a `lax.cond` picks one; `optimize` picks one on the host from the
      start mesh, so its loop compiles only that one).

    **Arguments:** `rho`: density; `domain`: a `Polygon` or `None`; `quad_degree`:
    quadrature degree (unused for uniform $\\rho$ by the fan, which is closed form;
    `degree` is its deprecated alias); `algorithm`: `"auto"`, `"fan"` or `"polygon"`;
    `max_degree`: the largest vertex degree the polygon algorithm holds; `clip_capacity`:
    static bound of the fan algorithm.
    """

    rho: AbstractDensity
    edges: Float[Array, "n_edges 2 2"] | None
    clip: PolygonClip | None
    domain_area: float | None = eqx.field(static=True)
    algorithm: str = eqx.field(static=True)
    max_degree: int = eqx.field(static=True)
    quad_degree: int = eqx.field(static=True)
    clip_capacity: int | None = eqx.field(static=True)
    _degrees_fit: bool = eqx.field(static=True)

    fixed_point_method: ClassVar[str | None] = "cvt-lloyd"
    # from random starts lower and better shaped than Lloyd (`default_method`)
    preferred_method: ClassVar[str | None] = "lbfgs"
    needs_delaunay: ClassVar[bool] = True
    order_invariant: ClassVar[bool] = True

    def __init__(
        self,
        rho=None,
        domain=None,
        *,
        quad_degree: int | None = None,
        algorithm: str = "auto",
        max_degree: int = 16,
        clip_capacity: int | None = None,
        degree=None,
    ):
        self.rho = as_density(rho)
        convex = domain is not None and domain.is_convex
        self.edges = halfplanes(domain) if convex else None
        self.clip = polygon_clip(domain) if domain is not None and not convex else None
        self.domain_area = None if domain is None else float(domain.area)
        if algorithm not in CVT_ALGORITHMS:
            raise ValueError(f"`algorithm` must be one of {CVT_ALGORITHMS}, got {algorithm!r}.")
        if self.clip is not None and algorithm == "polygon":
            raise ValueError(
                "`algorithm='polygon'` clips cells to a convex `domain` only; a non-convex "
                "`domain` uses the fan algorithm ('auto' or 'fan')."
            )
        if not isinstance(max_degree, int) or max_degree < 3:
            raise ValueError(f"`max_degree` must be an integer >= 3, got {max_degree!r}.")
        if clip_capacity is not None and (not isinstance(clip_capacity, int) or clip_capacity < 1):
            raise ValueError(
                f"`clip_capacity` must be a positive integer or None, got {clip_capacity!r}."
            )
        self.algorithm = algorithm
        self.max_degree = max_degree
        self.quad_degree = _quad_degree(quad_degree, degree, 4)
        self.clip_capacity = clip_capacity
        self._degrees_fit = False

    # -- which algorithm ---------------------------------------------------------------

    @property
    def _region(self):
        # what the fan clips to: the convex half-planes, a polygon's parts, or nothing
        return self.edges if self.edges is not None else self.clip

    @property
    def _fan_only(self) -> bool:
        # without a domain the fan needs no coverage, and a non-convex domain has no
        # polygon algorithm: "auto" is the fan for both
        return self.algorithm == "fan" or (self.algorithm == "auto" and self.edges is None)

    def for_mesh(self, mesh: Mesh) -> CVTEnergy:
        """This energy with `algorithm="auto"` resolved on the host for `mesh`: `"fan"`
        where its moments are exact for the mesh, else `"polygon"`."""
        if self.algorithm != "auto" or _traced(mesh):
            return self  # traced: "auto" stays a lax.cond between the two algorithms
        if self._fan_only:
            fan = True
        else:
            _, n_clipped, covers = jax.device_get(self._fan_facts(mesh))
            fan = bool(covers) and int(n_clipped) <= self._capacity(mesh)
        # a static field, so not reachable by `eqx.tree_at`: set it on a copy
        out = copy.copy(self)
        object.__setattr__(out, "algorithm", "fan" if fan else "polygon")
        return out

    def _host_checked(self, mesh):
        """The polygon algorithm's degree bound on a concrete connectivity: a copy that
        skips the in-program check when every vertex degree fits `max_degree`; a
        `ValueError` when it does not and the polygon algorithm is the one asked for.
        Under `jit` or `vmap` (traced triangles), and for `"auto"` with a vertex over the
        bound (only a runtime test knows whether the fan serves), the check stays in the
        program (`eqx.error_if`)."""
        if self._degrees_fit or self.clip is not None or mesh is None:
            return self
        if isinstance(mesh.triangles, jax.core.Tracer):
            return self
        top = _max_degree_of(mesh.triangles, mesh.n_points)
        if top > self.max_degree:
            if self.algorithm == "polygon":
                raise ValueError(
                    f"a vertex of `mesh` has {top} incident triangles, more than "
                    f"CVTEnergy.max_degree={self.max_degree} of the polygon algorithm; "
                    "pass a larger `max_degree`."
                )
            return self
        out = copy.copy(self)
        object.__setattr__(out, "_degrees_fit", True)
        return out

    def _no_overflow(self, x, cells, message):
        if self._degrees_fit:  # `_host_checked` proved it: no host callback in the program
            return x
        return eqx.error_if(x, jnp.any(cells.overflow), message)

    def _polygon_terms(self, points, mesh):
        cells, mass, centroid, energy = cvt_terms(
            points, mesh, self.rho, self.edges, self.max_degree, self.quad_degree
        )
        energy = self._no_overflow(
            energy, cells, "a vertex has more incident triangles than CVTEnergy.max_degree"
        )
        return cells, mass, centroid, energy

    # -- values --------------------------------------------------------------------------

    @energy_entry_point
    def terms(self, points, mesh: Mesh):
        """`(cells, mass, centroid, energy)` per site (see `cvt_terms`; `cells` is `None`
        unless the polygon algorithm is used)."""
        if self.algorithm == "polygon":
            return self._polygon_terms(points, mesh)
        n_clipped, mass, centroid, energy = cvt_fan_terms(
            points, mesh, self.rho, self._region, self.quad_degree, self.clip_capacity
        )
        if self._region is None:
            return None, mass, centroid, energy
        ok = self._fan_ok(points, mesh, n_clipped)
        if self._fan_only:
            nan = lambda x: jnp.where(ok, x, jnp.nan)
            return None, nan(mass), nan(centroid), nan(energy)
        mass, centroid, energy = jax.lax.cond(
            ok,
            lambda: (mass, centroid, energy),
            lambda: self._polygon_terms(points, mesh)[1:],
        )
        return None, mass, centroid, energy

    @energy_entry_point
    def __call__(self, points, mesh):
        points = jnp.asarray(points)
        if self.algorithm != "polygon" and self._region is not None:
            energy, n_clipped = cvt_fan_energy(
                points, mesh, self.rho, self._region, self.quad_degree, self.clip_capacity
            )
            ok = self._fan_ok(points, mesh, n_clipped)
            if self._fan_only:
                return jnp.where(ok, energy, jnp.nan)
            return jax.lax.cond(
                ok, lambda: energy, lambda: jnp.sum(self._polygon_terms(points, mesh)[3])
            )
        _, _, _, energy = self.terms(points, mesh)
        return jnp.sum(energy)

    @energy_entry_point
    def value_grad_update(self, mesh, *, fixed_boundary=False, with_update=True):
        """One fan (or polygon) evaluation gives the energy, the seed's gradient
        $2 m_i (p_i - c_i)$ and Lloyd's map $c_i$ together, when every site has a cell
        (a `domain`); autodiff otherwise."""
        if self._region is None:
            return autodiff_value_grad_update(self, mesh, with_update=with_update)
        _, mass, centroid, terms = self.terms(mesh.points, mesh)
        g = cvt_gradient(mesh.points, mass, centroid)
        return jnp.sum(terms), g, centroid if with_update else None

    @energy_entry_point
    def cells(self, mesh: Mesh) -> VoronoiCells:
        """The (clipped) Voronoi cells of the mesh vertices, as polygons (for plotting and
        inspection; always by the polygon algorithm)."""
        cells = cvt_terms(
            mesh.points, mesh, self.rho, self.edges, self.max_degree, self.quad_degree
        )[0]
        return self._no_overflow(
            cells, cells, "a vertex has more incident triangles than max_degree"
        )

    def gradient(self, mesh: Mesh) -> Float[Array, "n_points 2"]:
        """The seed's analytic gradient $2 m_i (p_i - c_i)$ (zero rows for the hull sites
        the mesh-smoothing variant, `domain=None`, excludes)."""
        _, mass, centroid, _ = self.terms(mesh.points, mesh)
        return cvt_gradient(mesh.points, mass, centroid)

    def update(self, mesh):
        """Lloyd's map $p_i \\leftarrow c_i$; the hull sites of the mesh-smoothing variant
        (`domain=None`) stay put."""
        _, mass, centroid, _ = self.terms(mesh.points, mesh)
        if self._region is None:
            free = mesh.vertex_kind == VertexKind.INTERIOR
            return jnp.where(free[:, None], centroid, mesh.points)
        return centroid

    # -- checks ----------------------------------------------------------------------------

    def check(self, mesh):
        """For the fan algorithm in a domain: the mesh covers $\\Omega$ and fits
        `clip_capacity`. For `"auto"` where the fan is not exact: the vertex degrees fit
        `max_degree` (the polygon algorithm's bound)."""
        if self.clip is not None:
            n_clipped = int(self.clipped_count(mesh))
            if n_clipped > self._capacity(mesh):
                raise ValueError(
                    f"{n_clipped} triangles of `mesh` have fan pieces that leave the "
                    f"non-convex domain, more than clip_capacity={self._capacity(mesh)}; "
                    "pass a larger `clip_capacity`."
                )
            return
        if self.edges is None or self.algorithm == "polygon":
            return
        covered, n_clipped, covers = jax.device_get(self._fan_facts(mesh))
        covered, n_clipped, covers = float(covered), int(n_clipped), bool(covers)
        cap = self._capacity(mesh)
        if self.algorithm == "auto":
            if covers and n_clipped <= cap:
                return
            tri = host_array(mesh.triangles)
            top = int(np.bincount(tri[~is_padding(tri)].reshape(-1)).max())
            if top > self.max_degree:
                raise ValueError(
                    f"a vertex of `mesh` has {top} incident triangles, more than "
                    f"max_degree={self.max_degree} of the polygon algorithm (used because the "
                    "mesh does not cover the domain); pass a larger `max_degree`."
                )
            return
        if not covers:
            raise ValueError(
                f"`mesh` covers an area of {covered:.12g}, not the domain's "
                f"{self.domain_area:.12g}: CVTEnergy(algorithm='fan') needs the mesh boundary "
                "on the domain boundary; use algorithm='auto' or 'polygon' for free sites."
            )
        if n_clipped > cap:
            raise ValueError(
                f"{n_clipped} triangles of `mesh` have their circumcenter outside the domain, "
                f"more than clip_capacity={cap}; pass a larger `clip_capacity`."
            )

    @energy_entry_point
    def clipped_count(self, mesh: Mesh):
        """Number of triangles whose circumcenter lies outside $\\Omega$ (those the fan
        algorithm clips; compare with `clip_capacity`). For a non-convex domain: those
        whose fan pieces may leave $\\Omega$ (`internal.fan_moments`)."""
        if self._region is None:
            return jnp.int32(0)
        return cvt_fan_terms(mesh.points, mesh, self.rho, self._region, self.quad_degree, None)[0]

    @energy_entry_point
    def _fan_facts(self, mesh: Mesh):
        """`(covered area, clipped count, covers)` for the host checks, in one compiled
        program (evaluated op by op they were some 40 dispatches and small compilations
        per mesh size)."""
        covered = self._covered_area(mesh.points, mesh)
        n_clipped = self.clipped_count(mesh)  # inlined into this program
        return covered, n_clipped, self._covers(covered, mesh.points.dtype, mesh)

    def _capacity(self, mesh: Mesh) -> int:
        if self.clip_capacity is None:
            return default_clip_capacity(mesh.n_triangles)
        return self.clip_capacity

    def _covered_area(self, points, mesh: Mesh):
        # signed areas sum to the area inside the mesh boundary, inverted triangles or not
        # in float64 for float32 points: the coverage test is 1e-9 relative
        pts = for_predicates(jax.lax.stop_gradient(points))
        return jnp.sum(signed_areas(pts, mesh.triangles))

    def _covers(self, covered, dtype, mesh: Mesh):
        # float32 boundary coordinates are off the domain by their rounding
        tol = max(1e-9, rounding_floor(dtype, 64.0))
        on_boundary = jnp.abs(covered - self.domain_area) <= tol * self.domain_area
        # a free-site mesh: its fixed ghosts hold the domain by construction
        # (`_free.check_free_sites`), and their cells miss it
        return on_boundary | jnp.any(mesh.vertex_kind == VertexKind.GHOST)

    def _fan_ok(self, points, mesh, n_clipped):
        """Whether the fan algorithm's moments are exact: at most `clip_capacity` clipped
        triangles, and, in a convex domain, the mesh covers $\\Omega$ (its boundary on
        $\\partial\\Omega$, or ghost vertices around it: `free_site_mesh`). A non-convex
        domain has no other algorithm to fall back on, and its mesh is not tested for
        coverage (as in `check`)."""
        if self.clip is not None:
            return n_clipped <= self._capacity(mesh)
        covered = self._covered_area(points, mesh)
        return (n_clipped <= self._capacity(mesh)) & self._covers(covered, points.dtype, mesh)


CVT_ALGORITHMS = ("auto", "fan", "polygon")


def odt_energy(
    points: Float[ArrayLike, "n_points 2"],
    mesh: Mesh | Int[ArrayLike, "n_triangles 3"],
    u=None,
    rho=None,
    quad_degree: int = 6,
    *,
    degree=None,
) -> Float[Array, ""]:
    """The ODT energy $E(P; \\mathcal{T}, u, \\rho) = \\sum_\\tau \\int_\\tau (u_I - u)\\rho\\,dx$
    at `points` with the connectivity of `mesh`: the functional twin of `ODTEnergy`.

    Closed form for $u = \\|x\\|^2$ with uniform $\\rho$, quadrature of `quad_degree`
    otherwise (``002_37b963742fc69a97.txt`` Lemma 3.4). Differentiable in `points` and in
    the parameters of `u` and `rho`.

    **Arguments:** `points` `(N, 2)`; `mesh` (a `Mesh`; a `(T, 3)` triangle array is
    accepted, deprecated); `u`, `rho` as `ODTEnergy`; `quad_degree`.
    """
    if not isinstance(mesh, Mesh):
        _deprecated("odt_energy(points, triangles, ...)", "odt_energy(points, mesh, ...)")
        q = _quad_degree(None, degree, quad_degree)
        return odt_energy_of_triangles(points, mesh, as_convex_function(u), as_density(rho), q)
    energy = ODTEnergy(
        u, rho, quad_degree=None if degree is not None else quad_degree, degree=degree
    )
    return energy(points, mesh)


def cvt_energy(
    points: Float[ArrayLike, "n_points 2"],
    mesh: Mesh,
    rho=None,
    domain=None,
    quad_degree: int = 4,
) -> Float[Array, ""]:
    """The CVT energy $E(P) = \\sum_i \\int_{V_i \\cap \\Omega} \\rho\\,\\|x - p_i\\|^2 dx$ at
    `points` with the (Delaunay) connectivity of `mesh`: the functional twin of
    `CVTEnergy` (``000_6d9cd82716772d5f.txt`` "Centroidal Voronoi tessellation").

    **Arguments:** `points` `(N, 2)`; `mesh`; `rho`, `domain` as `CVTEnergy` (`None`: the
    mesh-smoothing variant, interior cells only); `quad_degree`.
    """
    return CVTEnergy(rho, domain, quad_degree=quad_degree)(points, mesh)
