"""`Problem`: what every method of the loop sees: the energy, its lift, the boundary rule
and the flip schedule.

``000_6d9cd82716772d5f.txt`` "Basic algorithm"; ``002_37b963742fc69a97.txt`` §2–3: the
connectivity is the Delaunay triangulation $DT_u$ for the lift of the energy's own $u$,
kept by Lawson flips between the point updates.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._boundary import constrain_displacement, project_points
from ._dtype import like, traced_float
from ._energy._base import AbstractEnergy, autodiff_value_grad_update
from ._flip import _count_illegal, _flip_loop
from ._free import confine, restricted_triangles
from ._functions import AbstractConvexFunction
from ._mesh import Mesh, VertexKind
from ._metrics import count_inverted


class Problem(eqx.Module):
    """An energy with the rules the loop keeps: which vertices move (`fix_boundary`),
    when the mesh is flipped to $DT_u$ (`flip`, `flip_every`), and the objective scale.

    `trace`: the sliding vertices are placed by the 1-D model of the boundary trace
    (`trace_targets`, between the method's steps) and held there by the method
    (`fix_boundary` is then true).

    `confine`: for free sites (`free_site_mesh`), the convex domain's edges
    `(n_edges, 2, 2)`: every trial point of an interior vertex is moved into the closed
    domain (`confine`), so no site leaves it; `None` otherwise."""

    energy: AbstractEnergy
    lift: AbstractConvexFunction
    # traced, not static (`traced_float`): meshes whose areas round differently, or a
    # new flip tolerance, reuse the compiled loop
    scale: float = eqx.field(converter=traced_float)
    flip_rtol: float = eqx.field(converter=traced_float)
    fix_boundary: bool = eqx.field(static=True)
    flip: str = eqx.field(static=True)
    flip_every: int = eqx.field(static=True)
    capacity: int = eqx.field(static=True)
    fast: bool = eqx.field(static=True)
    trace: bool = eqx.field(static=True, default=False)
    confine: Float[Array, "n_edges 2 2"] | None = None

    def evaluate(self, mesh: Mesh, with_update: bool, raw=None):
        """`(energy, projected gradient, fixed-point direction or None)` at the mesh's
        points: the energy's own `value_grad_update` (its fused kernel, when it has one)
        or, with `fast=False`, autodiff and `update`. The direction is the constrained
        step to the energy's closed-form update. `raw`: that `value_grad_update` result
        already computed (on the host, `_solve._host_evaluation`)."""
        if raw is not None:
            e, g, u = raw
        elif self.fast:
            e, g, u = self.energy.value_grad_update(
                mesh, fixed_boundary=self.fix_boundary, with_update=with_update
            )
        else:
            e, g, u = autodiff_value_grad_update(self.energy, mesh, with_update=with_update)
        # a user density or u may compute in float64 for float32 points: the loop's
        # carry keeps the points' dtype
        dtype = mesh.points.dtype
        e, g = e.astype(dtype), g.astype(dtype)
        g = self.constrain(mesh, g)
        if not with_update:
            return e, g, None
        return e, g, self.constrain(mesh, u - mesh.points)

    def constrain(self, mesh: Mesh, d):
        return constrain_displacement(mesh, d, fix_boundary=self.fix_boundary)

    def project(self, mesh: Mesh, y, p0):
        p = project_points(mesh, y, p0, fix_boundary=self.fix_boundary)
        if self.confine is None:
            return p
        site = (mesh.vertex_kind == VertexKind.INTERIOR)[:, None]
        return jnp.where(site, confine(p, self.confine.astype(p.dtype)), p)

    def quality_mask(self, mesh: Mesh) -> Bool[Array, " n_triangles"] | None:
        """The triangles the quality metrics count: all (`None`), or for free sites the
        restricted Delaunay triangles (`restricted_triangles`)."""
        if self.confine is None:
            return None
        return restricted_triangles(mesh, self.confine.astype(mesh.points.dtype))

    def objective(self, y, mesh: Mesh):
        """The scaled energy at the $DT_u$ connectivity of the trial points `y`, for the
        optimistix minimisers: $+\\infty$ on an inverted trial, so line searches reject
        it.

        Each evaluation first flips (on stop-gradient points), so the objective is one
        function of the points alone, continuous across flips (for CVT it is exactly the
        Voronoi energy; for ODT $E(P, DT_u(P))$, continuous because the lower hull of the
        lifted points is unique as a function): quasi-Newton curvature pairs and the
        Armijo reference stay valid from step to step.
        """
        # the solver's iterate may be kept in float64 for float32 points (`Minimiser`)
        p = self.project(mesh, y.astype(mesh.points.dtype), mesh.points)
        bad = count_inverted(mesh.with_points(p)) > 0
        if self.flip != "never":
            trial = mesh.with_points(jax.lax.stop_gradient(p))
            flipped = jax.lax.cond(bad, lambda m: m, lambda m: self.flip_all(m)[0], trial)
            mesh = flipped.with_points(p)
        # divided by the typical diagonal of the Hessian, 2 |Omega| / N for both energies
        # (CVT: 2 m_i; ODT: 2 sum |tau| / 3), so that the solver's identity start (and
        # every restart after a flip) takes a Lloyd-sized step instead of a gradient-sized
        # one, which is 1 / (2 m_i) ~ N times smaller
        e = self.energy(p, mesh)
        e = (e / like(self.scale, e)).astype(y.dtype)
        return jnp.where(bad | ~jnp.isfinite(e), jnp.inf, e), None

    def flip_all(self, mesh: Mesh):
        """Flip to $DT_u$: `(mesh, n_flips)`."""
        rtol = jnp.asarray(self.flip_rtol, dtype=mesh.points.dtype)
        return _flip_loop(
            mesh, self.lift, rtol, jnp.asarray(3 * mesh.n_triangles + 100), self.capacity
        )

    def flip_if_due(self, mesh: Mesh, k):
        """Flip by the schedule at iteration `k`: `(mesh, n_flips)`."""
        if self.flip == "never":
            return mesh, jnp.int32(0)
        if self.flip == "every":
            return self.flip_all(mesh)
        if self.flip == "interval":
            due = (k + 1) % self.flip_every == 0
        else:  # "violation"
            rtol = jnp.asarray(self.flip_rtol, dtype=mesh.points.dtype)
            due = _count_illegal(mesh, self.lift, rtol) > 0
        return jax.lax.cond(due, self.flip_all, lambda m: (m, jnp.int32(0)), mesh)
