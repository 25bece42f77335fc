"""The CVT cells of a non-convex domain cut by its boundary (`CVTEnergy(domain=...)` with
an L-shape or a square with a hole), against shapely (GEOS) polygon intersection of each
interior vertex's circumcenter polygon with $\\Omega$: independent of diffmesh's fan
pieces, flags and convex parts.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from helpers import exact_orientations

import diffmesh as dm
from diffmesh import VertexKind as K
from diffmesh._voronoi import _leaves_polygon, polygon_clip


DOMAINS = {"l_shape": dm.l_shape, "square_with_hole": dm.square_with_hole}


def _shape(domain) -> shapely.Polygon:
    return shapely.Polygon(domain.vertices, holes=list(domain.holes))


def _circumcenter(p):
    a, b, c = p
    d = 2 * ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    la, lb = (b - a) @ (b - a), (c - a) @ (c - a)
    return (
        a
        + np.array(
            [(c[1] - a[1]) * la - (b[1] - a[1]) * lb, (b[0] - a[0]) * lb - (c[0] - a[0]) * la]
        )
        / d
    )


def _moments(poly: shapely.Polygon, site):
    """Area, centroid and $\\int |x - p|^2$ of a shapely polygon oriented by
    `shapely.geometry.polygon.orient` (exterior counter-clockwise, holes clockwise), by
    signed triangles from the site: exact for any simple polygon with holes."""
    mass, first, second = 0.0, np.zeros(2), 0.0
    for ring in [poly.exterior, *poly.interiors]:
        x = np.asarray(ring.coords)[:-1] - site
        y = np.roll(x, -1, axis=0)
        area = 0.5 * (x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0])
        mass += area.sum()
        first += (area[:, None] * (x + y) / 3.0).sum(axis=0)
        second += (area / 6.0 * ((x * x).sum(1) + (y * y).sum(1) + (x * y).sum(1))).sum()
    return mass, site + first / mass, second


def _hull_cell(i, pts, tri, cc):
    """The dual cell of a boundary vertex as one polygon: $p_i$, the midpoint of its
    first boundary edge, the circumcenters of its triangles in counter-clockwise order
    (walked by shared edges), the midpoint of its last boundary edge."""
    ring = np.flatnonzero((tri == i).any(axis=1))
    step = {}  # the triangle (i, j, k), counter-clockwise, leads from edge ij to edge ik
    for t in ring:
        r = list(tri[t])
        k = r.index(i)
        step[r[(k + 1) % 3]] = (r[(k + 2) % 3], t)
    (j,) = set(step) - {k for k, _ in step.values()}  # the first boundary edge
    chain = [pts[i], 0.5 * (pts[i] + pts[j])]
    while j in step:
        j, t = step[j]
        chain.append(cc[t])
    chain.append(0.5 * (pts[i] + pts[j]))
    return shapely.Polygon(chain)


def _oracle(mesh, domain):
    """Moments of $V_i \\cap \\Omega$ for every interior vertex and every boundary
    vertex whose cell polygon is simple, by shapely."""
    pts = np.asarray(mesh.points)
    tri = np.asarray(mesh.triangles)
    omega = _shape(domain)
    kinds = np.asarray(mesh.vertex_kind)
    cc = np.array([_circumcenter(pts[t]) for t in tri])
    out = {}
    for i in range(len(pts)):
        if kinds[i] == K.INTERIOR:
            ring = np.flatnonzero((tri == i).any(axis=1))
            c = cc[ring]
            order = np.argsort(np.arctan2(c[:, 1] - pts[i, 1], c[:, 0] - pts[i, 0]))
            cell = shapely.Polygon(c[order])
            assert cell.is_valid, i  # a Delaunay vertex's cell is convex
        else:
            cell = _hull_cell(i, pts, tri, cc)
            if not cell.is_valid:  # a circumcenter chain that crosses itself
                continue
        cut = cell.intersection(omega)
        parts = list(cut.geoms) if hasattr(cut, "geoms") else [cut]
        mass, first, second = 0.0, np.zeros(2), 0.0
        for part in parts:
            if part.area == 0:
                continue
            m, c0, s = _moments(shapely.geometry.polygon.orient(part), pts[i])
            mass, first, second = mass + m, first + m * c0, second + s
        out[i] = (mass, first / mass, second)
    return out


def _mesh(domain_name, n, seed, optimise):
    domain = DOMAINS[domain_name]()
    mesh = dm.initial_mesh(domain, n, seed=seed)
    if optimise:
        mesh = dm.optimize(mesh, "cvt", domain=domain, max_steps=20).mesh
    return domain, dm.flip_to_delaunay(mesh)[0] if not optimise else mesh


@pytest.mark.parametrize(
    "domain_name", ["l_shape", pytest.param("square_with_hole", marks=pytest.mark.slow)]
)
@pytest.mark.parametrize("optimise", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_cut_cells_match_shapely(domain_name, optimise):
    domain, mesh = _mesh(domain_name, 300, 3, optimise)
    energy = dm.CVTEnergy(domain=domain)
    _, mass, centroid, terms = energy.terms(mesh.points, mesh)
    mass, centroid, terms = map(np.asarray, (mass, centroid, terms))
    oracle = _oracle(mesh, domain)
    kinds = np.asarray(mesh.vertex_kind)
    inner = int((kinds == K.INTERIOR).sum())
    assert inner > 100 and len(oracle) >= inner + 0.8 * (len(kinds) - inner)
    got = np.array([[mass[i], *centroid[i], terms[i]] for i in oracle])
    want = np.array([[m, *c, s] for m, c, s in oracle.values()])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-13)
    if not optimise:
        # the cut changes something: on the start, interior cells reach outside uncut
        uncut = dm.CVTEnergy().terms(mesh.points, mesh)[1]
        assert np.abs(np.asarray(uncut) - mass).max() > 1e-6
    # every vertex has a cell, and the cells partition the domain (shapely's area and
    # first moment of Omega, which no cell construction enters)
    assert np.all(mass > 0)
    omega = _shape(domain)
    np.testing.assert_allclose(mass.sum(), omega.area, rtol=1e-12)
    first = (mass[:, None] * centroid).sum(axis=0)
    np.testing.assert_allclose(first, omega.area * np.asarray(omega.centroid.coords[0]), rtol=1e-12)
    assert float(energy(mesh.points, mesh)) == pytest.approx(terms.sum(), rel=1e-13)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_unflagged_fan_pieces_lie_in_the_domain(seed):
    """The flag's claim (`_leaves_polygon`): a triangle it does not flag has all six fan
    pieces inside $\\bar\\Omega$. Checked on jittered (non-Delaunay) meshes, whose
    circumcenters stray far, of both domains."""
    rng = np.random.default_rng(seed)
    for name in sorted(DOMAINS):
        domain = DOMAINS[name]()
        mesh = dm.initial_mesh(domain, 200, seed=seed)
        inner = np.asarray(mesh.vertex_kind) == K.INTERIOR
        tri = np.asarray(mesh.triangles)
        pts = np.asarray(mesh.points).copy()
        for i in np.flatnonzero(inner):  # each vertex moved where its ring stays valid
            ring = tri[(tri == i).any(axis=1)]
            trial = pts.copy()
            trial[i] += 0.03 * rng.standard_normal(2)
            if (exact_orientations(trial, ring) > 0).all() and domain.contains(trial[i : i + 1])[0]:
                pts = trial
        assert (exact_orientations(pts, tri) > 0).all()
        clip = polygon_clip(domain)
        xs = tuple(jnp.asarray(pts[tri[:, k], 0]) for k in range(3))
        ys = tuple(jnp.asarray(pts[tri[:, k], 1]) for k in range(3))
        cc = np.array([_circumcenter(pts[t]) for t in tri])
        flag = np.asarray(
            _leaves_polygon(xs, ys, jnp.asarray(cc[:, 0]), jnp.asarray(cc[:, 1]), clip)
        )
        omega = _shape(domain).buffer(1e-9)
        leaves = np.zeros(len(tri), bool)
        for t, (a, b, c) in enumerate(pts[tri]):
            kite = shapely.MultiPoint([a, b, c, cc[t]]).convex_hull
            leaves[t] = not omega.contains(kite)
        assert leaves.any()  # the case occurs
        assert not (leaves & ~flag).any()  # never missed
        # and the flag is not everything: most triangles need no clipping
        assert flag.mean() < 0.5


@pytest.mark.slow
def test_cut_cvt_lloyd_keeps_vertices_off_the_l_shape_edges():
    """The issue-13 case: Lloyd on the L-shape left a vertex 0.0025 from an edge (min
    angle 5.3 degrees at n=500). With the cut cells no triangle is that bad; measured
    35.2 and 38.2 degrees on seeds 0 and 1 (200 steps), here seed 4, 60 steps."""
    domain = dm.l_shape()
    mesh = dm.initial_mesh(domain, 400, seed=4)
    sol = dm.optimize(mesh, "cvt", domain=domain, max_steps=60)
    ang = np.degrees(np.asarray(dm.angles(sol.mesh))).min()
    assert ang > 25.0, ang
    inner = np.asarray(sol.mesh.vertex_kind) == K.INTERIOR
    assert domain.contains(np.asarray(sol.mesh.points)[inner]).all()


# the holed square's 8-part clip compiles for minutes in a loop: slow, as elsewhere
@pytest.mark.parametrize(
    "domain_name", ["l_shape", pytest.param("square_with_hole", marks=pytest.mark.slow)]
)
def test_cut_energy_gradient_is_the_seeds_formula_and_lloyd_descends(domain_name):
    """Finite differences of the energy against the seed's $2 m_i (p_i - c_i)$ (from the
    shapely-checked moments), on the start and after Lloyd steps. The sum over interior
    cells alone failed this beside the boundary (its FD 5.9e-4 against the formula's
    -1.2e-6 on the square with a hole), so near the optimum Lloyd's step raised it."""
    for optimise in (False, True):
        domain, mesh = _mesh(domain_name, 150, 5, optimise)
        energy = dm.CVTEnergy(domain=domain)
        mass, centroid = (np.asarray(x) for x in energy.terms(mesh.points, mesh)[1:3])
        p = np.asarray(mesh.points)
        formula = 2.0 * mass[:, None] * (p - centroid)
        inner = np.flatnonzero(np.asarray(mesh.vertex_kind) == K.INTERIOR)
        d = np.zeros_like(p)
        d[inner] = np.random.default_rng(0).standard_normal((inner.size, 2))
        h = 1e-6
        fd = (float(energy(p + h * d, mesh)) - float(energy(p - h * d, mesh))) / (2 * h)
        assert np.sum(formula * d) == pytest.approx(fd, rel=1e-6)
        g = np.asarray(jax.grad(energy)(mesh.points, mesh))
        np.testing.assert_allclose(g[inner], formula[inner], rtol=1e-9, atol=1e-15)
        # Lloyd's step (interior vertices to their centroids) lowers the energy
        lloyd = np.zeros_like(p)
        lloyd[inner] = (centroid - p)[inner]
        e0 = float(energy(p, mesh))
        for alpha in (1e-3, 1e-2):
            assert float(energy(p + alpha * lloyd, mesh)) < e0


def _flag(triangle):
    p = np.asarray(triangle, dtype=np.float64)
    c = _circumcenter(p)
    xs = tuple(jnp.asarray(p[k : k + 1, 0]) for k in range(3))
    ys = tuple(jnp.asarray(p[k : k + 1, 1]) for k in range(3))
    return c, bool(
        _leaves_polygon(xs, ys, jnp.asarray(c[:1]), jnp.asarray(c[1:]), polygon_clip(dm.l_shape()))[
            0
        ]
    )


def test_flag_catches_a_kite_across_the_notch_with_its_circumcenter_inside():
    """Hand-drawn on the L-shape: tau = (0.1, 0.45), (0.7, 0.45), (0.4, 0.3) lies in the
    lower arm; its circumcenter (0.4, 0.675) is in the upper arm, inside Omega; the side
    from c to (0.7, 0.45) crosses the notch (x, y > 0.5) and the reentrant corner
    (0.5, 0.5) is inside (c, B, A)."""
    c, flagged = _flag([[0.1, 0.45], [0.7, 0.45], [0.4, 0.3]])
    np.testing.assert_allclose(c, [0.4, 0.675])
    assert dm.l_shape().contains(c[None])[0]
    assert flagged
    # controls: an acute triangle away from the notch, and an obtuse one lower down
    # (circumcenter (0.4, 0.425) in the lower arm, kite inside)
    assert not _flag([[0.1, 0.1], [0.3, 0.1], [0.2, 0.25]])[1]
    c2, flagged2 = _flag([[0.1, 0.2], [0.7, 0.2], [0.4, 0.05]])
    assert dm.l_shape().contains(c2[None])[0] and not flagged2


def test_more_flagged_triangles_than_the_capacity_is_refused_or_nan():
    domain, mesh = _mesh("l_shape", 300, 3, False)
    n = int(dm.CVTEnergy(domain=domain).clipped_count(mesh))
    assert n > 2
    small = dm.CVTEnergy(domain=domain, clip_capacity=n - 1)
    with pytest.raises(ValueError, match=f"{n} triangles.*clip_capacity={n - 1}"):
        small.check(mesh)
    assert np.isnan(float(small(mesh.points, mesh)))
    exact = dm.CVTEnergy(domain=domain, clip_capacity=n)
    exact.check(mesh)
    assert float(exact(mesh.points, mesh)) == pytest.approx(
        float(dm.CVTEnergy(domain=domain)(mesh.points, mesh)), rel=1e-14
    )
