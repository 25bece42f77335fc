"""Lawson flips: hand-drawn cases, bad starts, invariance, ties, retracing, vmap."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.spatial
from helpers import scramble, tri_set

import diffmesh as dm


def flip(mesh, **kw):
    out, n = dm.flip_to_delaunay(mesh, **kw)
    assert dm.check_mesh(out, reference=mesh) == []
    return out, int(n)


# --------------------------------------------------------------------------------------
# Hand-drawn cases
# --------------------------------------------------------------------------------------

#            2 (1.5, 0.5)                          2
#          /   \                                 / | \
#  0 (0,0) ----- 1 (3, 0)       --flip-->      0   |   1
#          \   /                                 \ | /
#            3 (1.5, -0.5)                         3
#
# Point 3 lies inside the circumcircle of (0, 1, 2) (centre (1.5, -2), radius 2.5).
KITE = np.array([[0.0, 0.0], [3.0, 0.0], [1.5, 0.5], [1.5, -0.5]])
KITE_TRIS = np.array([[0, 1, 2], [0, 3, 1]])


def test_kite_flips_once():
    mesh = dm.Mesh.from_arrays(KITE, KITE_TRIS)
    assert int(dm.count_illegal(mesh)) == 1
    out, n = flip(mesh)
    assert n == 1
    assert tri_set(out.triangles) == {(0, 2, 3), (1, 2, 3)}
    assert int(dm.count_illegal(out)) == 0
    assert dm.check_mesh(out) == []


def test_kite_flip_result_is_the_reference_result():
    mesh = dm.Mesh.from_arrays(KITE, KITE_TRIS)
    tris, n = dm.internal.flip_to_delaunay_reference(mesh)
    assert n == 1
    assert tri_set(tris) == tri_set(flip(mesh)[0].triangles)


def test_kite_constrained_diagonal_is_kept():
    mesh = dm.Mesh.from_arrays(KITE, KITE_TRIS, constrained_edges=[[0, 1]])
    out, n = flip(mesh)
    assert n == 0
    assert tri_set(out.triangles) == tri_set(KITE_TRIS)
    assert int(dm.count_illegal(out)) == 0  # constrained edges are not counted


#  3 ------- 2
#  |       / |     four cocircular points: either diagonal is Delaunay, a tie is
#  |    /    |     never flipped, whichever diagonal we start from
#  | /       |
#  0 ------- 1
SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


@pytest.mark.parametrize("tris", [[[0, 1, 2], [0, 2, 3]], [[0, 1, 3], [1, 2, 3]]])
def test_cocircular_square_is_a_tie(tris):
    mesh = dm.Mesh.from_arrays(SQUARE, tris)
    out, n = flip(mesh)
    assert n == 0
    assert tri_set(out.triangles) == tri_set(tris)


#  Two kites side by side share no triangle: one pass flips both at once.
#
#        2           6
#      /   \       /   \
#    0 ----- 1 - 4 ----- 5        (1 and 4 joined by the strip triangles 1-4-2, 4-6-2 ...)
#      \   /       \   /
#        3           7
def test_two_independent_flips_in_one_pass():
    pts = np.concatenate([KITE, KITE + [4.0, 0.0]])
    tris = np.array(
        [[0, 1, 2], [0, 3, 1], [4, 5, 6], [4, 7, 5], [1, 4, 6], [1, 6, 2], [1, 3, 7], [1, 7, 4]]
    )
    mesh = dm.Mesh.from_arrays(pts, tris)
    out, n1 = dm.flip_pass(mesh)
    assert dm.check_mesh(out, reference=mesh) == []
    assert int(n1) >= 2
    final, _ = flip(mesh)
    assert tri_set(final.triangles) == tri_set(scipy.spatial.Delaunay(pts).simplices)


# --------------------------------------------------------------------------------------
# Bad starts: fan, strip, scrambled DT
# --------------------------------------------------------------------------------------


def _convex_position(n, seed):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = 1.0 + 0.0 * t
    return np.stack([1.3 * r * np.cos(t), r * np.sin(t)], axis=1)


@pytest.mark.parametrize("n", [6, 12, 30])
def test_fan_reaches_delaunay_within_bound(n):
    pts = _convex_position(n, n)
    fan = np.array([[0, i, i + 1] for i in range(1, n - 1)])
    mesh = dm.Mesh.from_arrays(pts, fan)
    out, flips = flip(mesh)
    assert tri_set(out.triangles) == tri_set(scipy.spatial.Delaunay(pts).simplices)
    assert flips <= n * (n - 1) // 2
    ref, ref_flips = dm.internal.flip_to_delaunay_reference(mesh)
    assert tri_set(ref) == tri_set(out.triangles)
    assert ref_flips <= n * (n - 1) // 2


def _strip(n, seed):
    rng = np.random.default_rng(seed)
    bottom = np.stack([np.sort(rng.uniform(0, 10, n)), np.zeros(n)], axis=1)
    top = np.stack([np.sort(rng.uniform(0, 10, n)), np.ones(n)], axis=1)
    bottom[0, 0], top[0, 0], bottom[-1, 0], top[-1, 0] = 0.0, 0.0, 10.0, 10.0
    pts = np.concatenate([bottom, top])
    i, j, tris = 0, 0, []
    while i < n - 1 or j < n - 1:  # zig-zag between the two rows, randomly
        if j == n - 1 or (i < n - 1 and rng.random() < 0.5):
            tris.append([i, i + 1, n + j])
            i += 1
        else:
            tris.append([i, n + j + 1, n + j])
            j += 1
    return pts, np.array(tris)


@pytest.mark.parametrize("seed", [0, 1])
def test_strip_reaches_delaunay(seed):
    pts, tris = _strip(15, seed)
    mesh = dm.Mesh.from_arrays(pts, tris)
    out, flips = flip(mesh)
    n = pts.shape[0]
    assert flips <= n * (n - 1) // 2
    assert int(dm.count_illegal(out)) == 0
    dt = dm.delaunay(pts)
    assert tri_set(out.triangles) == tri_set(dt.triangles)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scrambled_delaunay_is_restored(seed):
    rng = np.random.default_rng(seed)
    pts = rng.random((120, 2))
    dt = dm.delaunay(pts)
    bad = dm.Mesh.from_arrays(pts, scramble(dt, 600, seed))
    assert int(dm.count_illegal(bad)) > 0
    out, flips = flip(bad)
    assert tri_set(out.triangles) == tri_set(dt.triangles)
    assert flips <= 120 * 119 // 2
    ref, _ = dm.internal.flip_to_delaunay_reference(bad)
    assert tri_set(ref) == tri_set(dt.triangles)


# --------------------------------------------------------------------------------------
# Invariance, ties, constraints
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "transform",
    [lambda p: p * 1e-6, lambda p: p * 1e6, lambda p: p + 1e3, lambda p: (p - 0.5) * 1e6 + 1e3],
    ids=["scale-1e-6", "scale-1e6", "shift-1e3", "both"],
)
@pytest.mark.parametrize("kind", ["random", "grid"])
def test_result_invariant_under_scaling_and_shift(transform, kind):
    if kind == "random":
        pts = np.random.default_rng(3).random((80, 2))
    else:  # exactly cocircular quadruples everywhere
        g = np.arange(6) / 5.0
        pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    start = scramble(dm.delaunay(pts), 300, 7)
    base, n0 = flip(dm.Mesh.from_arrays(pts, start))
    moved, n1 = flip(dm.Mesh.from_arrays(transform(pts), start))
    assert n0 == n1
    assert np.array_equal(np.asarray(base.triangles), np.asarray(moved.triangles))


def test_grid_terminates_without_violations():
    g = np.arange(9) / 8.0
    pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    mesh = dm.Mesh.from_arrays(pts, scramble(dm.delaunay(pts), 2000, 1))
    out, flips = flip(mesh)
    assert int(dm.count_illegal(out)) == 0
    assert flips <= 81 * 80 // 2


def test_constrained_edges_are_never_flipped():
    rng = np.random.default_rng(5)
    pts = rng.random((60, 2))
    bad = dm.Mesh.from_arrays(pts, scramble(dm.delaunay(pts), 300, 5))
    # constrain a handful of interior edges of the scrambled mesh
    interior = np.asarray(bad.edges())
    bset = {tuple(sorted(e)) for e in bad.boundary_edges().tolist()}
    interior = np.array([e for e in interior.tolist() if tuple(e) not in bset])
    chosen = interior[rng.choice(len(interior), 8, replace=False)]
    mesh = dm.Mesh.from_arrays(pts, np.asarray(bad.triangles), constrained_edges=chosen)
    out, _ = flip(mesh)  # check_mesh(reference=...) asserts the constrained set is unchanged
    edges = {tuple(e) for e in out.edges().tolist()}
    assert all(tuple(sorted(e)) in edges for e in chosen.tolist())
    assert int(dm.count_illegal(out)) == 0


# --------------------------------------------------------------------------------------
# Function-dependent and anisotropic Delaunay
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "lift",
    [
        dm.ExpSquaredNorm(10.0),
        dm.ConvexFunction(lambda x: jnp.exp(jnp.sum(x * x) / 10.0)),
        dm.QuadraticForm([[1.0, 0.0], [0.0, 0.02]]),
        np.array([[2.0, 0.9], [0.9, 0.5]]),
    ],
    ids=["exp", "callable", "H-diag", "H-full"],
)
def test_flips_reach_function_dependent_delaunay(lift):
    pts = np.random.default_rng(11).uniform(-5, 5, (100, 2))
    target = dm.delaunay(pts, lift=lift)  # Qhull lower hull of the lifted points
    start = dm.Mesh.from_arrays(pts, scramble(dm.delaunay(pts), 300, 2))
    out, _ = flip(start, lift=lift)
    assert tri_set(out.triangles) == tri_set(target.triangles)
    assert int(dm.count_illegal(out, lift)) == 0
    # the paraboloid DT differs from a genuinely anisotropic DT_H
    if isinstance(lift, np.ndarray):
        assert tri_set(out.triangles) != tri_set(dm.delaunay(pts).triangles)


# --------------------------------------------------------------------------------------
# Compilation and batching
# --------------------------------------------------------------------------------------


def test_repeated_flip_passes_compile_once():
    pts = np.random.default_rng(0).random((50, 2))
    dt = dm.delaunay(pts)

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def one_pass(mesh, k):
        return dm.flip_pass(mesh, pass_index=k)

    mesh = dm.Mesh.from_arrays(pts, scramble(dt, 200, 0))
    for k in range(6):  # connectivity changes every call; the trace must not
        mesh, _ = one_pass(mesh, jnp.asarray(k))
        assert dm.check_mesh(mesh) == []

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def full(mesh):
        return dm.flip_to_delaunay(mesh)

    for seed in range(3):
        out, _ = full(dm.Mesh.from_arrays(pts, scramble(dt, 200, seed)))
        assert tri_set(out.triangles) == tri_set(dt.triangles)


def test_vmap_over_meshes_equals_loop():
    pts = np.random.default_rng(4).random((40, 2))
    dt = dm.delaunay(pts)
    meshes = [dm.Mesh.from_arrays(pts, scramble(dt, 150, s)) for s in range(3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *meshes)
    out, flips = jax.vmap(dm.flip_to_delaunay)(batch)
    for i, m in enumerate(meshes):
        single, n = dm.flip_to_delaunay(m)
        assert int(flips[i]) == int(n)
        assert np.array_equal(np.asarray(out.triangles[i]), np.asarray(single.triangles))
        assert tri_set(single.triangles) == tri_set(dt.triangles)


def test_flip_rejects_bad_rtol():
    mesh = dm.delaunay(np.random.default_rng(0).random((10, 2)))
    with pytest.raises(ValueError, match="rtol"):
        dm.flip_to_delaunay(mesh, rtol=-1.0)


@pytest.mark.parametrize("capacity", [1, 4, 10_000])
def test_small_capacity_still_reaches_delaunay(capacity):
    pts = np.random.default_rng(8).random((60, 2))
    dt = dm.delaunay(pts)
    bad = dm.Mesh.from_arrays(pts, scramble(dt, 300, 8))
    out, flips = flip(bad, capacity=capacity)
    assert tri_set(out.triangles) == tri_set(dt.triangles)
    one, n1 = dm.flip_pass(bad, capacity=capacity)
    assert int(n1) <= capacity
    with pytest.raises(ValueError, match="capacity"):
        dm.flip_pass(bad, capacity=0)
