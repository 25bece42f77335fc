"""The host Lloyd iteration of `generate_mesh`'s coarse level and polish
(`diffmesh/_host_lloyd.py`) and the host refinement (`diffmesh._generate.refine`).

Oracles: scipy's Voronoi diagram of the sites and their mirror images
(`helpers.clipped_voronoi_moments`, exact clipped cells of a convex domain), the JAX
`CVTEnergy` with cells clipped to the domain (a separate implementation) for Lloyd's
descent, and Lawson flips (`flip_to_delaunay`) for the triangulation after a split.
"""

import dataclasses

import numpy as np
import pytest
from helpers import clipped_voronoi_moments, exact_orientations, tri_set

import diffmesh as dm
from diffmesh import VertexKind as K
from diffmesh._generate import refine
from diffmesh._host_lloyd import cell_moments, host_delaunay, host_lloyd


def _start(domain, n, seed):
    m = dm.initial_mesh(domain, n, seed=seed)
    held = np.asarray(m.vertex_kind) != K.INTERIOR
    return m, np.asarray(m.points), held, m.boundary_edges()


def _n_cut(points, tri, nbr):
    """Triangles whose circumcentre lies beyond their own boundary edge (the cut)."""
    p = points[tri]
    n = 0
    for k in range(3):
        a, b, c = p[:, (k + 1) % 3], p[:, (k + 2) % 3], p[:, k]
        # the circumcentre is beyond edge ab exactly when the angle at c is obtuse
        obtuse = ((a - c) * (b - c)).sum(1) < 0
        n += int((obtuse & (nbr[:, k] < 0)).sum())
    return n


@pytest.mark.parametrize("name,seed", [("unit_square", 3), ("unit_square", 8), ("disk", 21)])
def test_cell_moments_are_the_clipped_voronoi_cells(name, seed):
    """Area and centroid of every interior vertex's cell equal the Voronoi cell clipped
    to the convex domain, on random starts (obtuse triangles, some cut at the boundary)
    and after 20 Lloyd iterations."""
    sq = getattr(dm, name)()
    m, p, held, seg = _start(sq, 400, seed)
    for q in (p, host_lloyd(sq, p, held, seg, steps=20)[0]):
        tri, nbr = host_delaunay(sq, q, seg)
        assert (exact_orientations(q, tri) > 0).all()
        area, moment, second = cell_moments(q, tri, nbr)
        mass, centroid, _ = clipped_voronoi_moments(q, sq.vertices)
        inner = ~held
        np.testing.assert_allclose(area[inner], mass[inner], rtol=0, atol=1e-15)
        np.testing.assert_allclose(moment[inner] / area[inner, None], centroid[inner], atol=1e-14)
        # every cell, the boundary ones too (the mirror oracle cannot take a site on the
        # boundary): they tile the domain, and their second moments sum to the clipped
        # CVT energy as JAX's `CVTEnergy` computes it (on the square: the disk's 64-gon
        # clip compiles for a minute; the descent test below checks the L-shape and the
        # square with a hole)
        assert area.sum() == pytest.approx(sq.area, rel=1e-13)
        if name == "unit_square":
            mesh = dm.Mesh.from_arrays(q, tri, domain=sq)
            e = float(dm.CVTEnergy(domain=sq)(mesh.points, mesh))
            assert second.sum() == pytest.approx(e, rel=1e-12)
    assert _n_cut(p, *host_delaunay(sq, p, seg)) > 0  # the random start exercises the cut


def test_the_cut_keeps_vertices_off_the_boundary():
    """A triangle with an obtuse angle at an interior vertex next to a boundary edge: its
    circumcentre is outside the square, and the vertex's cell ends at that edge, so its
    centroid stays inside (uncut, the fan piece reaches outside and pulls it out)."""
    sq = dm.unit_square()
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.08], [0.3, 0.6], [0.7, 0.6]], float)
    seg = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    tri, nbr = host_delaunay(sq, pts, seg)
    assert _n_cut(pts, tri, nbr) > 0
    area, moment, second = cell_moments(pts, tri, nbr)
    mass, centroid, _ = clipped_voronoi_moments(pts, sq.vertices)
    # (vertices 5 and 6 share a triangle whose circumcentre leaves through the top side,
    # not its own edge: there the fan is not the clipped cell, as documented)
    assert area[4] == pytest.approx(mass[4], abs=1e-15)
    np.testing.assert_allclose(moment[4] / area[4], centroid[4], atol=1e-15)
    assert 0 < (moment[4] / area[4])[1]


@pytest.mark.parametrize("name", ["unit_square", "l_shape", "square_with_hole"])
def test_host_lloyd_descends_and_holds_the_boundary(name):
    """Each iteration lowers the clipped CVT energy (as JAX's `CVTEnergy` measures it),
    keeps every triangle positive, and leaves the held vertices where they were; the
    returned triangles are Delaunay (no illegal edge)."""
    dom = getattr(dm, name)()
    m, p, held, seg = _start(dom, 300, seed=5)
    energy = dm.CVTEnergy(domain=dom)
    values, q = [], p
    for _ in range(8):
        q, tri, _, _, history = host_lloyd(dom, q, held, seg, steps=1)
        assert len(history["energy"]) == 2  # one iteration
        mesh = dm.Mesh.from_arrays(q, tri, domain=dom)
        assert (exact_orientations(q, tri) > 0).all()
        assert int(dm.count_illegal(mesh)) == 0
        values.append(float(energy(mesh.points, mesh)))
        assert history["energy"][-1] == pytest.approx(values[-1], rel=1e-12)
        assert history["n_inverted"][-1] == 0 and history["min_angle_deg"][-1] > 0
    assert np.array_equal(q[held], p[held])
    assert np.all(np.diff(values) < 0)


def test_host_lloyd_stops_at_its_tolerance():
    sq = dm.unit_square()
    _, p, held, seg = _start(sq, 200, seed=2)
    q, _, _, converged, history = host_lloyd(sq, p, held, seg, steps=10_000, tol=1e-3)
    assert converged and len(history["energy"]) - 1 < 10_000
    _, _, _, again, history = host_lloyd(sq, q, held, seg, steps=10, tol=1e-3)
    assert again and len(history["energy"]) - 1 == 1  # converged: one iteration to see it


@pytest.mark.parametrize("name", ["unit_square", "l_shape", "square_with_hole"])
def test_refine_is_the_split_flipped_to_delaunay(name):
    dom = getattr(dm, name)()
    m, p, held, seg = _start(dom, 300, seed=7)
    q, tri, _, _, _ = host_lloyd(dom, p, held, seg, steps=30)
    mesh = dm.Mesh.from_arrays(q, tri, domain=dom)
    fine = refine(mesh, dom, 2)
    flipped = mesh
    for _ in range(2):
        flipped, _ = dm.flip_to_delaunay(dm.split_uniform(flipped, dom))
    # the same points, numbered alike (old ones first, then one per edge)
    assert np.array_equal(np.asarray(fine.points), np.asarray(flipped.points)) or (
        np.allclose(np.sort(np.asarray(fine.points), 0), np.sort(np.asarray(flipped.points), 0))
    )
    assert fine.n_triangles == flipped.n_triangles
    assert dm.check_mesh(fine) == []
    assert int(dm.count_illegal(fine)) == 0
    kinds = np.asarray(fine.vertex_kind)
    assert (kinds == K.FIXED).sum() == (np.asarray(mesh.vertex_kind) == K.FIXED).sum()
    if np.array_equal(np.asarray(fine.points), np.asarray(flipped.points)):
        assert tri_set(fine.triangles) == tri_set(flipped.triangles)


def test_generate_mesh_solver_options_are_checked():
    sq = dm.unit_square()
    with pytest.raises(ValueError, match="`coarse_solver`"):
        dm.generate_mesh(sq, 100, coarse_solver="gpu")
    with pytest.raises(ValueError, match="`coarse_solver`"):
        dm.generate_mesh(sq, 100, coarse_solver="host", rho=lambda x: 1.0 + x[0])
    with pytest.raises(ValueError, match="`polish_steps`"):
        dm.generate_mesh(sq, 100, polish_steps=-1)
    with pytest.raises(ValueError, match="`polish_steps`"):
        dm.generate_mesh(sq, 100, polish_steps=2, coarse_solver="loop")


def test_polish_keeps_the_tags_from_arrays_would_give():
    """The polish's mesh (`_retriangulated`: new connectivity, the old tags) is the mesh
    `Mesh.from_arrays` builds from its points and triangles, field for field."""
    from diffmesh._generate import _host_level

    for dom in (dm.unit_square(), dm.square_with_hole()):
        m, p, held, seg = _start(dom, 400, seed=9)
        q, tri, _, _, _ = host_lloyd(dom, p, held, seg, steps=5)
        mesh = dm.Mesh.from_arrays(q, tri, domain=dom)
        polished = _host_level(mesh, dom, 3, delaunay=True).mesh
        ref = dm.Mesh.from_arrays(
            np.asarray(polished.points), np.asarray(polished.triangles), domain=dom
        )
        for field in (f.name for f in dataclasses.fields(polished)):
            a, b = np.asarray(getattr(polished, field)), np.asarray(getattr(ref, field))
            assert a.dtype == b.dtype and np.array_equal(a, b), field
        assert dm.check_mesh(polished) == []


def test_host_start_evaluation_is_the_fan_evaluation():
    # `optimize`'s start evaluation on the host (`_solve._host_evaluation`) must be the
    # JAX fan's value, gradient and centroids: on a refined mesh (no circumcentre leaves
    # the square), on a random start where one leaves past a vertex of its triangle (no
    # boundary edge: the general clip), and on a hexagon (the disk's 64-gon compiles for
    # a minute)
    import jax
    import jax.numpy as jnp

    from diffmesh import _solve
    from diffmesh._geometry import circumcenters

    sq = dm.unit_square()
    well = refine(dm.initial_mesh(sq, 400, seed=6), sq, 1)
    rough = dm.initial_mesh(sq, 2000, seed=4)
    cc = np.asarray(circumcenters(rough.points, rough.triangles))
    beyond_a_vertex = ((cc < 0) | (cc > 1)).any(1) & (np.asarray(rough.neighbors) >= 0).all(1)
    assert beyond_a_vertex.any()
    t = np.linspace(0, 2 * np.pi, 7)[:-1]
    hexagon = dm.Polygon(np.stack([np.cos(t), np.sin(t)], 1))
    hexa = dm.initial_mesh(hexagon, 600, seed=3)
    for mesh, domain in ((well, sq), (rough, sq), (hexa, hexagon)):
        opt = _solve.make_optimizer(mesh, "cvt", "lbfgs", domain=domain, max_steps=2)
        raw = _solve._host_evaluation(opt, mesh)
        e, g, c = opt.energy.value_grad_update(mesh)
        np.testing.assert_allclose(float(raw[0]), float(e), rtol=1e-13)
        np.testing.assert_allclose(raw[1], g, atol=1e-13 * float(jnp.max(jnp.abs(g))))
        np.testing.assert_allclose(raw[2], c, atol=1e-14)
    # the whole carry: host evaluation or compiled one, the same start
    a = _solve._jit_init(opt, hexa, raw)
    b = _solve._jit_init(opt, hexa)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-15)
    # other energies, densities and domains: the compiled init evaluates
    for energy, kw, mesh in (
        ("odt", dict(fix_boundary=False), well),
        ("odt", dict(rho=dm.TanhFront()), well),
        ("cvt", dict(rho=dm.TanhFront()), well),
        ("cvt", {}, dm.initial_mesh(dm.l_shape(), 300, seed=2)),
    ):
        dom = sq if mesh is well else dm.l_shape()
        o = _solve.make_optimizer(mesh, energy, None, domain=dom, max_steps=2, **kw)
        assert _solve._host_evaluation(o, mesh) is None


def test_host_start_evaluation_is_the_closed_form_odt_evaluation():
    # the ODT start on the host (`host_odt_evaluation`, the fixed-boundary closed form):
    # its energy is the ODT energy, its gradient at interior vertices the autodiff
    # gradient of that energy, and its update the loop's own (`odt_closed_form_fused`),
    # on a random start (obtuse boundary triangles take their centroid), an L-shape and a
    # refined mesh
    import jax
    import jax.numpy as jnp

    from diffmesh import _solve
    from diffmesh.internal import odt_closed_form_fused

    sq = dm.unit_square()
    meshes = (
        (dm.initial_mesh(sq, 1500, seed=8), sq),
        (dm.initial_mesh(dm.l_shape(), 700, kind="jittered", seed=5), dm.l_shape()),
        (refine(dm.initial_mesh(sq, 300, seed=9), sq, 1), sq),
    )
    for mesh, domain in meshes:
        opt = _solve.make_optimizer(mesh, "odt", None, domain=domain, max_steps=2)
        assert opt.problem.fix_boundary
        e, g, u = _solve._host_evaluation(opt, mesh)
        energy = float(opt.energy(mesh.points, mesh))
        np.testing.assert_allclose(float(e), energy, rtol=1e-13)
        interior = np.asarray((mesh.neighbors >= 0).all(1))
        inner = np.ones(mesh.n_points, bool)
        inner[np.asarray(mesh.triangles)[~interior].ravel()] = False
        auto = jax.grad(opt.energy)(mesh.points, mesh)
        scale = float(jnp.max(jnp.abs(auto)))
        np.testing.assert_allclose(
            np.asarray(g)[inner], np.asarray(auto)[inner], atol=1e-12 * scale
        )
        bnd = jnp.any(mesh.neighbors < 0, axis=1)
        _, g2, u2 = odt_closed_form_fused(mesh.points, mesh.triangles, bnd)
        np.testing.assert_allclose(np.asarray(g), np.asarray(g2), atol=1e-13 * scale)
        np.testing.assert_allclose(np.asarray(u), np.asarray(u2), atol=1e-14)
    a = _solve._jit_init(opt, mesh, (e, g, u))
    b = _solve._jit_init(opt, mesh)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-15)


def test_host_trace_targets_are_the_trace_targets():
    # the start's trace targets on the host (`host_trace_targets`, uniform rho) against
    # the compiled `trace_targets`, on the square, the L-shape and the disk (64 segments),
    # for rho = 1 and rho = 3; and the whole `init` carry with them
    import jax

    from diffmesh import _solve
    from diffmesh._boundary import host_trace_targets, trace_targets

    cases = (
        (dm.initial_mesh(dm.disk(), 600, seed=1), dm.disk()),  # every boundary vertex a corner
        (dm.initial_mesh(dm.l_shape(), 500, kind="jittered", seed=7), dm.l_shape()),
        (dm.initial_mesh(dm.unit_square(), 900, seed=2), dm.unit_square()),
    )
    for mesh, domain in cases:
        for value in (1.0, 3.0):
            rho = dm.Uniform(value)
            host = host_trace_targets(
                np.asarray(mesh.points),
                np.asarray(mesh.segments),
                np.asarray(mesh.vertex_kind),
                np.asarray(mesh.vertex_segment),
                value**0.25,
            )
            ref = np.asarray(trace_targets(mesh, rho))
            np.testing.assert_allclose(host, ref, rtol=0, atol=1e-14)
            sliding = np.asarray(mesh.vertex_kind) == dm.VertexKind.SLIDING
            if domain is not cases[0][1]:
                assert sliding.any()
            assert not sliding.any() or not np.array_equal(
                host[sliding], np.asarray(mesh.points)[sliding]
            )
    opt = _solve.make_optimizer(mesh, "odt", None, domain=domain, max_steps=2)
    assert opt.problem.trace
    targets = _solve._host_targets(opt, mesh)
    assert targets is not None
    a = _solve._jit_init(opt, mesh, None, targets)
    b = _solve._jit_init(opt, mesh)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-14)
    # a graded density: the compiled init computes them
    graded = _solve.make_optimizer(
        mesh, "odt", None, domain=domain, max_steps=2, rho=dm.TanhFront()
    )
    assert _solve._host_targets(graded, mesh) is None
