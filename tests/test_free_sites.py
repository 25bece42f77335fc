"""Free-site CVT (issue 13): every site free in a convex domain, cells clipped exactly.

The oracle is scipy's Voronoi diagram of the sites and their mirror images across the
domain's edge lines (`helpers.clipped_voronoi_moments`), which shares no code with the
fan or polygon algorithms or with the ghost construction.
"""

import numpy as np
import pytest
from helpers import clipped_voronoi_moments

import diffmesh as dm


def _sites(n, seed, domain):
    rng = np.random.default_rng(seed)
    lo, hi = domain.vertices.min(axis=0), domain.vertices.max(axis=0)
    out = np.empty((0, 2))
    while out.shape[0] < n:
        x = lo + (hi - lo) * rng.random((2 * n, 2))
        out = np.vstack([out, x[domain.contains(x, margin=1e-3 * (hi - lo).max())]])
    return out[:n]


def _hexagon():
    t = np.pi / 3 * np.arange(6) + 0.2
    return dm.Polygon(np.stack([np.cos(t), 0.7 * np.sin(t)], axis=1) + [0.3, -0.1])


DOMAINS = {
    "square": dm.unit_square,
    "hexagon": _hexagon,
    "triangle": lambda: dm.Polygon([[0.0, 0.0], [2.0, 0.3], [0.4, 1.5]]),
}


@pytest.mark.parametrize(
    ("domain", "n"),
    [
        ("square", 100),
        pytest.param("hexagon", 100, marks=pytest.mark.slow),
        ("hexagon", 1000),
        pytest.param("square", 10_000, marks=pytest.mark.slow),
    ],
)
def test_free_site_cells_match_the_mirror_oracle(domain, n):
    dom = DOMAINS[domain]()
    sites = _sites(n, 11, dom)
    mesh = dm.free_site_mesh(sites, dom)
    assert mesh.n_points == n + 8
    assert dm.check_mesh(mesh) == []
    kind = np.asarray(mesh.vertex_kind)
    assert (kind[:n] == dm.VertexKind.INTERIOR).all() and (kind[n:] == dm.VertexKind.GHOST).all()
    np.testing.assert_array_equal(np.asarray(mesh.points)[:n], sites)
    mass, centroid, second = clipped_voronoi_moments(sites, dom.vertices)
    assert np.isclose(mass.sum(), dom.area, rtol=1e-12)
    energy = dm.CVTEnergy(domain=dom).for_mesh(mesh)
    assert energy.algorithm == "fan"  # the ghosts make the fan exact (no degree limit)
    _, m, c, e = energy.terms(mesh.points, mesh)
    m, c, e = np.asarray(m), np.asarray(c), np.asarray(e)
    np.testing.assert_allclose(m[:n], mass, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(c[:n], centroid, atol=1e-10)
    np.testing.assert_allclose(e[:n], second, rtol=1e-8, atol=1e-16)
    # the ghosts' cells miss the domain: their signed fan pieces, of the ghosts' own
    # size (areas ~ 10 |domain|), cancel to round-off
    assert np.abs(m[n:]).max() <= 1e-13 * dom.area
    assert np.abs(e[n:]).max() <= 1e-13 * dom.area
    assert np.isclose(float(energy(mesh.points, mesh)), second.sum(), rtol=1e-10)


@pytest.mark.parametrize(
    ("method", "domain"),
    [
        pytest.param("cvt-lloyd", "square", marks=pytest.mark.slow),
        ("lbfgs", "triangle"),
        pytest.param("lbfgs", "square", marks=pytest.mark.slow),
        ("cvt-lloyd", "triangle"),
    ],
)
def test_free_site_cvt_moves_every_site_inside_the_domain(method, domain):
    dom = DOMAINS[domain]()
    n = 200
    # clustered start: every site in one corner region, so the hull must change a lot
    lo = dom.vertices.min(axis=0)
    sites = _sites(4 * n, 3, dom)
    sites = sites[np.argsort(np.linalg.norm(sites - lo, axis=1))[:n]]
    sol = dm.optimize(dm.delaunay(sites), "cvt", method, domain=dom, max_steps=150)
    assert sol.result_name in {"successful", "max_steps_reached"}
    p = np.asarray(sol.mesh.points)
    ghosts = np.asarray(dm.free_site_mesh(sites, dom).points)[n:]
    np.testing.assert_array_equal(p[n:], ghosts)  # ghosts fixed
    moved = np.linalg.norm(p[:n] - sites, axis=1)
    assert (moved > 0).mean() > 0.99  # every site moves, the old hull sites included
    # no site leaves the closed domain
    a, b = dom.vertices, np.roll(dom.vertices, -1, axis=0)
    w = p[:n, None, :] - a[None]
    d = (b - a)[None]
    cross = d[..., 0] * w[..., 1] - d[..., 1] * w[..., 0]
    assert (cross >= -1e-12).all()
    # against the oracle: the energy fell, and the sites are near their centroids
    mass0, _, e0 = clipped_voronoi_moments(sites, dom.vertices)
    mass1, c1, e1 = clipped_voronoi_moments(p[:n], dom.vertices)
    assert np.isclose(float(sol.history["energy"][-1]), e1.sum(), rtol=1e-9)
    assert e1.sum() < 0.2 * e0.sum()
    h = np.sqrt(dom.area / n)
    assert np.max(np.linalg.norm(p[:n] - c1, axis=1)) < 0.05 * h
    # the energy the loop records is non-increasing
    e = np.asarray(sol.history["energy"])
    assert (np.diff(e) <= 1e-12 * e[0]).all()


def test_free_site_start_is_recognised_only_for_cvt_in_a_convex_domain():
    sq = dm.unit_square()
    sites = _sites(60, 0, sq)
    mesh = dm.delaunay(sites)
    with pytest.raises(ValueError, match="boundary vertex"):
        dm.optimize(mesh, "odt", domain=sq, max_steps=2)
    # sites outside the domain are not free sites of it
    with pytest.raises(ValueError, match="boundary vertex"):
        dm.optimize(dm.delaunay(sites * 1.5), "cvt", domain=sq, max_steps=2)
    with pytest.raises(ValueError, match="outside `domain`"):
        dm.free_site_mesh(sites * 1.5, sq)
    with pytest.raises(ValueError, match="not convex"):
        dm.free_site_mesh(sites, dm.l_shape())
    with pytest.raises(ValueError, match="n_ghosts"):
        dm.free_site_mesh(sites, sq, n_ghosts=3)
    ghosted = dm.free_site_mesh(sites, sq)
    with pytest.raises(ValueError, match="domain"):
        dm.optimize(ghosted, "cvt", max_steps=2)
    with pytest.raises(ValueError, match="CVT energy"):
        dm.optimize(ghosted, "odt", domain=sq, max_steps=2)
    # ghosts too near the domain could own part of it: refused
    near = dm.free_site_mesh(sites, dm.rectangle(0.0, 0.0, 3.0, 3.0))
    with pytest.raises(ValueError, match="ghost vertex is within"):
        dm.optimize(near, "cvt", domain=dm.rectangle(-2.0, -2.0, 5.0, 5.0), max_steps=2)


def test_strip_ghosts_and_io_round_trip(tmp_path):
    sq = dm.unit_square()
    sites = _sites(80, 1, sq)
    mesh = dm.free_site_mesh(sites, sq)
    plain = dm.strip_ghosts(mesh)
    np.testing.assert_array_equal(np.asarray(plain.points), sites)
    # Euler: the sites' own triangulation has 2n - 2 - h triangles
    h = np.unique(plain.boundary_edges()).size
    assert plain.n_triangles == 2 * 80 - 2 - h
    assert dm.strip_ghosts(plain) is plain
    path = dm.io.write_mesh(tmp_path / "free.vtu", mesh)
    back = dm.read_mesh(path)
    np.testing.assert_array_equal(np.asarray(back.vertex_kind), np.asarray(mesh.vertex_kind))
    dm.internal.check_free_sites(back, sq)  # raises if the ghosts did not come back


@pytest.mark.slow
def test_free_site_lloyd_step_is_the_oracle_centroid():
    dom = _hexagon()
    sites = _sites(150, 5, dom)
    sol = dm.optimize(dm.delaunay(sites), "cvt", "cvt-lloyd", domain=dom, max_steps=1)
    _, c, _ = clipped_voronoi_moments(sites, dom.vertices)
    p = np.asarray(sol.mesh.points)[:150]
    # a Lloyd step moves each site straight towards its centroid, by the step size
    # (`relaxation` included), except the sites the search slows or holds this once,
    # because a triangle of theirs would invert before half the step (`hold_blocking`):
    # those move along the same line, less far
    step = p - sites
    to_c = c - sites
    alpha = float(sol.history["step_size"][1])
    full = np.all(np.abs(step - alpha * to_c) <= 1e-10, axis=1)
    assert full.mean() > 0.9
    rest = ~full
    cross = step[rest, 0] * to_c[rest, 1] - step[rest, 1] * to_c[rest, 0]
    assert np.abs(cross).max(initial=0.0) <= 1e-12
    t = np.sum(step[rest] * to_c[rest], axis=1) / (alpha * np.sum(to_c[rest] ** 2, axis=1))
    assert np.all((t >= -1e-12) & (t < 1.0))
