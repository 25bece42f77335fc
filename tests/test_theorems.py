"""The seeds' optimality theorems, checked over *every* triangulation of small point sets.

All triangulations of <= 8 points are enumerated by breadth-first search of the flip
graph (helpers.all_triangulations). They all have the same number of triangles
(2n - h - 2), so they stack into one batched Mesh and every metric is evaluated in one
`jax.vmap` call.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import all_triangulations, tri_set

import diffmesh as dm


def _batch(points, triangulations):
    meshes = [dm.Mesh.from_arrays(points, t) for t in triangulations]
    return jax.tree.map(lambda *x: jnp.stack(x), *meshes)


def _point_sets():
    out = []
    for n in (5, 6, 7, 8):
        for seed in range(3):
            out.append(pytest.param(n, seed, id=f"n{n}-s{seed}"))
    return out


def _interp_at(points, tris, fvals, x):
    """The piecewise-linear interpolant at sample points x (brute-force point location)."""
    p = points[tris]  # (T, 3, 2)
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    det = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    r = x[:, None, :] - a[None]
    l1 = (r[..., 0] * (c - a)[None, :, 1] - r[..., 1] * (c - a)[None, :, 0]) / det
    l2 = ((b - a)[None, :, 0] * r[..., 1] - (b - a)[None, :, 1] * r[..., 0]) / det
    l0 = 1 - l1 - l2
    lam = np.stack([l0, l1, l2], -1)  # (X, T, 3)
    inside = (lam >= -1e-12).all(-1)
    t = np.argmax(inside, axis=1)
    assert inside.any(axis=1).all()
    lam_t = lam[np.arange(len(x)), t]
    return (lam_t * fvals[tris[t]]).sum(-1)


def _samples_in_hull(points, dt, k, seed):
    rng = np.random.default_rng(seed)
    tri = np.asarray(dt.triangles)
    t = rng.integers(len(tri), size=k)
    w = rng.dirichlet(np.ones(3), size=k)
    return np.einsum("kj,kjd->kd", w, points[tri[t]])


@pytest.mark.parametrize("n, seed", _point_sets())
def test_delaunay_optimality_theorems(n, seed):
    pts = np.random.default_rng(100 * n + seed).random((n, 2))
    dt = dm.delaunay(pts)
    all_t = all_triangulations(pts, dt.triangles)
    assert len(all_t) >= 1
    assert any(tri_set(t) == tri_set(dt.triangles) for t in all_t)
    batch = _batch(pts, all_t)
    u = dm.SquaredNorm()
    tol = 1e-12

    def measures(m):
        return {
            "min_angle": -dm.min_angle(m),  # maximised by the DT: minimise its negative
            "Q1": dm.interpolation_error(m, u, 1, quad_degree=2),
            "Q2": dm.interpolation_error(m, u, 2, quad_degree=4),
            "Qinf": dm.interpolation_error(m, u, jnp.inf),
            "max_min_containment": dm.max_min_containment_radius(m),
            "weighted_edges": dm.weighted_edge_sum(m),
        }

    vals = jax.jit(jax.vmap(measures))(batch)
    ref = jax.jit(measures)(dt)
    for name, v in vals.items():
        # seed 000 (max-min angle), seed 002 Thm 2.3 (Q for p = 1, 2, inf),
        # seed 001 Thm 2 (max min-containment radius) and Thm 4 (weighted edge sum)
        assert float(ref[name]) <= float(jnp.min(v)) + tol * (1 + abs(float(ref[name]))), name

    # Lemma 2.7 / Theorem 2.3 point-wise: the DT interpolant of |x|^2 lies below every other.
    x = _samples_in_hull(pts, dt, 400, seed)
    fv = (pts**2).sum(1)
    base = _interp_at(pts, np.asarray(dt.triangles), fv, x)
    for t in all_t:
        assert (base <= _interp_at(pts, t, fv, x) + 1e-12).all()


@pytest.mark.parametrize("n, seed", _point_sets()[::2])
def test_function_dependent_delaunay_is_optimal(n, seed):
    # seed 002 Theorem 2.6 and Lemma 2.7 for u = exp(|x|^2 / 10) on [-5, 5]^2
    pts = np.random.default_rng(7 * n + seed).uniform(-5, 5, (n, 2))
    f = dm.ExpSquaredNorm(10.0)
    dtf = dm.delaunay(pts, lift=f)
    all_t = all_triangulations(pts, dtf.triangles)
    batch = _batch(pts, all_t)
    q1, q2 = jax.jit(
        jax.vmap(
            lambda m: (
                dm.interpolation_error(m, f, 1, quad_degree=16),
                dm.interpolation_error(m, f, 2, quad_degree=16),
            )
        )
    )(batch)
    r1 = float(dm.interpolation_error(dtf, f, 1, quad_degree=16))
    r2 = float(dm.interpolation_error(dtf, f, 2, quad_degree=16))
    assert r1 <= float(jnp.min(q1)) * (1 + 1e-9)
    assert r2 <= float(jnp.min(q2)) * (1 + 1e-9)
    x = _samples_in_hull(pts, dtf, 400, seed)
    fv = np.asarray(f(pts))
    base = _interp_at(pts, np.asarray(dtf.triangles), fv, x)
    worst = 0.0
    for t in all_t:
        other = _interp_at(pts, t, fv, x)
        assert (base <= other + 1e-9 * np.abs(other).max()).all()
        worst = max(worst, float(np.max(other - base)))
    if len(all_t) > 1:
        assert worst > 0  # the comparison is not vacuous: other triangulations are worse
    # the sampled sup-norm error of DT_f is no larger than any other's at common samples
    err_dt = np.max(base - np.asarray(f(x)))
    assert all(err_dt <= np.max(_interp_at(pts, t, fv, x) - np.asarray(f(x))) + 1e-9 for t in all_t)


@pytest.mark.parametrize("seed", range(6))
def test_all_self_centered_triangulation_is_the_dt(seed):
    # Rajan Theorem 5. Jittered hexagonal patches have all-acute triangulations, so the
    # premise holds for at least the DT and the check is not vacuous.
    rng = np.random.default_rng(seed)
    ang = np.arange(6) * np.pi / 3
    pts = np.vstack([[0.0, 0.0], np.stack([np.cos(ang), np.sin(ang)], 1)])
    pts = pts + 0.05 * rng.standard_normal((7, 2))
    dt = dm.delaunay(pts)
    all_t = all_triangulations(pts, dt.triangles)
    batch = _batch(pts, all_t)
    all_sc = np.asarray(
        jax.jit(jax.vmap(lambda m: jnp.all(dm.is_self_centered(m, atol=0.0))))(batch)
    )
    assert all_sc.any()
    for t, sc in zip(all_t, all_sc, strict=True):
        if sc:
            assert tri_set(t) == tri_set(dt.triangles)
