"""Geometric predicates and per-triangle quantities.

The predicates are written with plain arithmetic and ``abs`` only, so that the same
expression evaluates on NumPy arrays (the sequential reference implementation, the host
constructors) and on JAX arrays (the jit-compiled flips). Keeping one formula for both is
what makes the reference a meaningful oracle.

Decisions are relative: a determinant is compared against ``rtol`` times its *permanent*
(the same expansion with every product replaced by its absolute value). Both scale the
same way under a change of coordinates, so a decision does not change when the points are
scaled or shifted, and an (almost) exact tie is never treated as a violation.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def cross2(u, v):
    """The 2-D cross product $u \\times v = u_x v_y - u_y v_x$ of `(..., 2)` arrays (JAX or
    NumPy)."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def orient2d(a, b, c):
    """Twice the signed area of the triangle $(a, b, c)$; positive when counter-clockwise.

    $\\operatorname{orient}(a,b,c) = (a-c)\\times(b-c)$, evaluated relative to $c$ so the
    result is translation invariant.

    **Arguments:** `a`, `b`, `c`: arrays of shape `(..., 2)`.

    **Returns:** a pair `(det, permanent)` of arrays of shape `(...)`.
    """
    acx = a[..., 0] - c[..., 0]
    acy = a[..., 1] - c[..., 1]
    bcx = b[..., 0] - c[..., 0]
    bcy = b[..., 1] - c[..., 1]
    p1 = acx * bcy
    p2 = acy * bcx
    return p1 - p2, abs(p1) + abs(p2)


def lifted_orient(a, b, c, d, ha, hb, hc):
    """Signed volume of the lifted tetrahedron, relative to the lifted point $d$.

    With $h_x = D_f(x, d)$ the Bregman divergence of the convex lift $f$ (for
    $f=\\|x\\|^2$, $h_x = \\|x-d\\|^2$), the determinant

    $\\det\\begin{pmatrix} a-d & h_a\\\\ b-d & h_b\\\\ c-d & h_c\\end{pmatrix}$

    is positive, for counter-clockwise $(a,b,c)$, exactly when the lifted point $d'$ lies
    strictly below the plane through $a', b', c'$; for the paraboloid this is the
    in-circle test (``000_6d9cd82716772d5f.txt`` "The Lifting Map";
    ``002_37b963742fc69a97.txt`` §2, Theorem 2.6). Subtracting $f(d)+\\nabla f(d)\\cdot(x-d)$
    from every height adds a multiple of the first two columns to the third, so the sign
    is that of the plain lifted test while the magnitudes stay local.

    **Returns:** a pair `(det, permanent)`.
    """
    adx = a[..., 0] - d[..., 0]
    ady = a[..., 1] - d[..., 1]
    bdx = b[..., 0] - d[..., 0]
    bdy = b[..., 1] - d[..., 1]
    cdx = c[..., 0] - d[..., 0]
    cdy = c[..., 1] - d[..., 1]
    return lifted_orient_rel(adx, ady, bdx, bdy, cdx, cdy, ha, hb, hc)


def lifted_orient_rel(adx, ady, bdx, bdy, cdx, cdy, ha, hb, hc):
    """`lifted_orient` from the coordinates relative to $d$ (`adx = a_x - d_x`, ...) and
    the heights: `(det, permanent)`."""
    m1 = bdy * hc
    m2 = hb * cdy
    m3 = bdx * hc
    m4 = hb * cdx
    m5 = bdx * cdy
    m6 = bdy * cdx
    det = adx * (m1 - m2) - ady * (m3 - m4) + ha * (m5 - m6)
    perm = (
        abs(adx) * (abs(m1) + abs(m2))
        + abs(ady) * (abs(m3) + abs(m4))
        + abs(ha) * (abs(m5) + abs(m6))
    )
    return det, perm


def triangle_corners(
    points: Float[ArrayLike, "n_points 2"], triangles
) -> tuple[Array, Array, Array]:
    """The three corner coordinates of every triangle, each of shape `(n_triangles, 2)`."""
    points = jnp.asarray(points)
    triangles = jnp.asarray(triangles)
    return points[triangles[:, 0]], points[triangles[:, 1]], points[triangles[:, 2]]


def signed_areas(points, triangles) -> Float[Array, " n_triangles"]:
    """Signed area $|\\tau| = \\tfrac12 (p_1-p_0)\\times(p_2-p_0)$ of every triangle."""
    p0, p1, p2 = triangle_corners(points, triangles)
    det, _ = orient2d(p0, p1, p2)
    return 0.5 * det


def is_padding(triangles):
    """Which rows of a `(n_triangles, 3)` array (NumPy or JAX) are padding triangles
    `(v, v, v)` (`pad_mesh`)."""
    return (triangles[:, 0] == triangles[:, 1]) & (triangles[:, 1] == triangles[:, 2])


def circumcenters(points, triangles) -> Float[Array, "n_triangles 2"]:
    """Circumcenter of every triangle, computed relative to its first vertex.

    $x_c = p_0 + \\frac{|e_1|^2 r(e_2) - |e_2|^2 r(e_1)}{2\\, e_1\\times e_2}$ with
    $e_k = p_k - p_0$ and $r$ the rotation by $-90°$ written out below. A padding row
    `(v, v, v)` (`pad_mesh`) gets $p_v$ (not 0/0, whose NaN would reach gradients
    through any `where` that masks it).
    """
    p0, p1, p2 = triangle_corners(points, triangles)
    e1 = p1 - p0
    e2 = p2 - p0
    l1 = jnp.sum(e1 * e1, axis=-1)
    l2 = jnp.sum(e2 * e2, axis=-1)
    cross = cross2(e1, e2)
    cross = jnp.where(is_padding(jnp.asarray(triangles)), 1.0, cross)
    ux = (e2[:, 1] * l1 - e1[:, 1] * l2) / (2.0 * cross)
    uy = (e1[:, 0] * l2 - e2[:, 0] * l1) / (2.0 * cross)
    return p0 + jnp.stack([ux, uy], axis=-1)
