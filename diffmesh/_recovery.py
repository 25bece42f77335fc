"""Gradient recovery from nodal values on an optimal triangulation.

``002_37b963742fc69a97.txt`` §3, Theorem 3.5, formula (3.1): on a triangulation that
minimises $Q(\\mathcal{T}, f, 1)$ for a convex $f$ (also a local minimiser, Remark 3.6),
the gradient of $f$ at an interior vertex is a combination of nodal values of $f$ on its
star $\\Omega_i$ alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Real

from ._energy._odt import _area_gradients
from ._geometry import signed_areas
from ._mesh import Mesh, VertexKind
from ._validate import nodal_values


def recover_gradient(
    mesh: Mesh, values: Real[ArrayLike, " n_points *channels"]
) -> Float[Array, "n_points *channels 2"]:
    """The recovered gradient of (3.1), $-\\frac{1}{|\\Omega_i|}\\sum_{\\tau \\ni x_i}
    \\nabla_{x_i}|\\tau| \\sum_{x_k \\in \\tau, k \\ne i} f(x_k)$, at every interior vertex.

    ``002_37b963742fc69a97.txt`` Theorem 3.5, formula (3.1) ($n = 2$). The right-hand side
    equals $\\nabla f(x_i)$ when $x_i$ is a critical point of the ODT energy
    $E = \\int_\\Omega (f_I - f)$ (`ODTEnergy(u=f)`) in $x_i$, connectivity fixed. On any
    other mesh it is off by exactly $3\\nabla_{x_i} E / |\\Omega_i|$: differentiating
    Lemma 3.4 at an interior vertex, where $\\sum_{\\tau \\ni x_i}\\nabla_{x_i}|\\tau| = 0$,
    gives $3\\nabla_{x_i} E = |\\Omega_i|\\nabla f(x_i) + \\sum_{\\tau \\ni x_i}
    \\nabla_{x_i}|\\tau|\\sum_{k \\ne i} f(x_k)$. It is exact for affine $f$ on any mesh
    (then $f_I = f$ and $E \\equiv 0$). Equivalently, since $\\nabla_{x_i}|\\tau| =
    -\\tfrac12 \\ell_e n_e$ for the edge $e$ of $\\tau$ opposite $x_i$ (outer normal
    $n_e$), it is $\\frac{1}{|\\Omega_i|}\\oint_{\\partial\\Omega_i} f_I\\, n\\, ds$: the
    area-weighted mean of the P1 gradients $\\nabla f_I|_\\tau$ over the star.

    One pass over the triangles and a scatter-add per vertex; jit-compatible and
    differentiable in the points and the values. Only the nodal values enter, not $f$.

    **Arguments:**

    - `mesh`: a `Mesh` (counter-clockwise triangles, as every `Mesh` has).
    - `values`: nodal values $f(x_i)$, shape `(n_points,)`, or `(n_points, *channels)`
      for several functions at once (each channel recovered separately). Checked to be
      finite when concrete (not under `jit`, where a non-finite value gives non-finite
      rows at the vertices it touches).

    **Returns:** `(n_points, *channels, 2)`: the recovered gradient at interior vertices
    (`mesh.vertex_kind == VertexKind.INTERIOR`), NaN at every other vertex (boundary,
    corner, fixed, ghost), where (3.1) does not hold: $\\Omega_i$ moves with $x_i$ there;
    NaN too at an interior vertex whose star has no positive area (an inverted mesh). In
    the dtype of the mesh points.
    """
    values = nodal_values(values, mesh.n_points)
    return _recover(mesh, values)


@jax.jit
def _recover(mesh: Mesh, values: Array) -> Array:
    """The kernel of `recover_gradient` (compiled: one program per shape, inlined under a
    caller's `jit`)."""
    n = mesh.n_points
    channels = values.shape[1:]
    pts = mesh.points
    v = values.astype(pts.dtype).reshape(n, -1)  # (N, C), in the points' dtype
    tri = mesh.triangles
    p = pts[tri]  # (T, 3, 2)
    grad_area = _area_gradients(p)  # (T, 3, 2): gradient of |tau| in corner k
    fv = v[tri]  # (T, 3, C)
    others = jnp.sum(fv, axis=1, keepdims=True) - fv  # (T, 3, C): sum over k != corner
    contrib = others[..., None] * grad_area[:, :, None, :]  # (T, 3, C, 2)
    flat = tri.reshape(-1)
    num = jax.ops.segment_sum(contrib.reshape(-1, v.shape[1], 2), flat, num_segments=n)
    area = jax.ops.segment_sum(jnp.repeat(signed_areas(pts, tri), 3), flat, num_segments=n)
    keep = (mesh.vertex_kind == VertexKind.INTERIOR) & (area > 0)
    safe = jnp.where(keep, area, 1.0)  # no 0/0 in the discarded rows (their gradients)
    grad = jnp.where(keep[:, None, None], -num / safe[:, None, None], jnp.nan)
    return grad.reshape((n, *channels, 2))
