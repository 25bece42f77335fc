"""`rebalance_boundary` (issue 12, CVT at 1e4): each segment gets the number of boundary
vertices of the hexagonal spacing, the vertex count is kept, and the mesh stays valid,
Delaunay and on its domain; `optimize` runs it by default where it applies.

Oracles: the hexagonal spacing computed here from the domain's area and the vertex count,
re-tagging the result from its geometry (`Mesh.from_arrays`), exact orientation and
empty-circle predicates (tests/helpers.py), and the start's corners and area.
"""

import numpy as np
import pytest
import scipy.spatial
from helpers import exact_orientations, is_delaunay_exact

import diffmesh as dm
from diffmesh._host_lloyd import host_delaunay
from diffmesh._mesh import point_segment_distance
from diffmesh._options import OptionError
from diffmesh._rebalance import rebalance_boundary, vertex_weight


def _square_start(n, per_side, seed):
    """Issue 12's kind of start: `per_side` evenly spaced vertices on each side of the
    unit square, the rest uniform inside, scipy's Delaunay."""
    t = np.linspace(0, 1, per_side, endpoint=False)
    z, o = 0 * t, 1 + 0 * t
    b = np.concatenate([np.stack(c, 1) for c in ((t, z), (o, t), (1 - t, o), (z, 1 - t))])
    pts = np.concatenate([b, np.random.default_rng(seed).random((n - len(b), 2))])
    return dm.Mesh.from_arrays(pts, scipy.spatial.Delaunay(pts).simplices, domain=dm.unit_square())


def _hexagonal_gaps(domain, n):
    """Gaps per segment at the hexagonal spacing $h = (2|\\Omega| / (\\sqrt3 n))^{1/2}$,
    each loop's running length over $h$ rounded."""
    h = np.sqrt(2 * domain.area / (np.sqrt(3) * n))
    out = []
    for loop in domain.loops:
        length = np.linalg.norm(np.roll(loop, -1, axis=0) - loop, axis=1)
        run = np.round(np.concatenate([[0.0], np.cumsum(length)]) / h)
        out.append(np.maximum(1, np.diff(run)))
    return np.concatenate(out).astype(int)


def _check_valid(out, start, domain):
    p = np.asarray(out.points)
    tri = np.asarray(out.triangles)
    assert dm.check_mesh(out) == []
    assert exact_orientations(p, tri).min() > 0
    assert is_delaunay_exact(p, tri)
    # the tags are the geometry's: re-tagging from the domain gives the same
    again = dm.Mesh.from_arrays(p, tri, domain=domain)
    assert np.array_equal(np.asarray(again.vertex_kind), np.asarray(out.vertex_kind))
    assert np.array_equal(np.asarray(again.vertex_segment), np.asarray(out.vertex_segment))
    # corners where they were; interior vertices strictly inside, boundary ones on
    # their segment
    k0 = np.asarray(start.vertex_kind)
    corners = k0 == dm.VertexKind.CORNER
    assert np.array_equal(p[corners], np.asarray(start.points)[corners])
    assert np.array_equal(np.asarray(out.vertex_kind)[corners], k0[corners])
    inner = np.asarray(out.vertex_kind) == dm.VertexKind.INTERIOR
    assert domain.contains(p[inner]).all()
    segs = domain.segments()
    sliding = np.asarray(out.vertex_kind) == dm.VertexKind.SLIDING
    on = segs[np.asarray(out.vertex_segment)[sliding]]
    assert point_segment_distance(p[sliding], on).diagonal().max() <= 1e-12
    # Euler: one more boundary vertex is one triangle fewer
    nb = int(np.sum(np.asarray(out.vertex_kind) != dm.VertexKind.INTERIOR))
    assert out.n_triangles == 2 * out.n_points - nb - 2 + 2 * len(domain.holes)


@pytest.mark.parametrize("per_side, seed", [(30, 0), (8, 1), (45, 2)])
def test_each_side_gets_the_hexagonal_count(per_side, seed):
    sq = dm.unit_square()
    n = 400
    start = _square_start(n, per_side, seed)
    out, rec = rebalance_boundary(start, sq)
    _check_valid(out, start, sq)
    assert out.n_points == n
    kind, seg = np.asarray(out.vertex_kind), np.asarray(out.vertex_segment)
    have = np.bincount(seg[kind == dm.VertexKind.SLIDING], minlength=4)
    assert np.array_equal(have + 1, _hexagonal_gaps(sq, n))
    moved = 4 * (per_side - 1) - int(have.sum())
    assert rec["to_interior"] - rec["to_boundary"] == moved
    assert rec["boundary_after"] == 4 + int(have.sum())
    assert rec["boundary_before"] == 4 * per_side
    # the interior vertices that did not change stay where they were
    k0 = np.asarray(start.vertex_kind)
    same = (k0 == dm.VertexKind.INTERIOR) & (kind == dm.VertexKind.INTERIOR)
    assert same.sum() >= n - 4 * per_side - rec["to_boundary"]
    p0, p = np.asarray(start.points), np.asarray(out.points)
    assert (np.all(p0 == p, axis=1) | ~same).all()


def test_a_balanced_start_is_left_alone():
    sq = dm.unit_square()
    start = dm.initial_mesh(sq, 300, seed=3)
    out, rec = rebalance_boundary(start, sq)
    assert out is start
    assert rec["to_interior"] == rec["to_boundary"] == 0
    # optimize records no stage for it
    sol = dm.optimize(start, "cvt", domain=sq, max_steps=3, improve_angles=0)
    assert "rebalance_boundary" not in [s["stage"] for s in (sol.stages or ())]


@pytest.mark.parametrize("name", ["l_shape", "square_with_hole", "disk"])
def test_other_domains(name):
    domain = getattr(dm, name)()
    start = dm.initial_mesh(domain, 600, seed=4)
    n = start.n_points
    # too many boundary vertices: the start of a mesh twice as fine along the boundary
    dense = dm.initial_mesh(domain, 2400, seed=4)
    b = np.asarray(dense.vertex_kind) != dm.VertexKind.INTERIOR
    inner = np.asarray(start.points)[np.asarray(start.vertex_kind) == dm.VertexKind.INTERIOR]
    pts = np.concatenate([np.asarray(dense.points)[b], inner[: n - b.sum()]])
    tri, _ = host_delaunay(domain, pts, _loop_edges(pts, domain))
    mesh = dm.Mesh.from_arrays(pts, tri, domain=domain)
    out, rec = rebalance_boundary(mesh, domain)
    _check_valid(out, mesh, domain)
    assert rec["to_interior"] > 0 and out.n_points == mesh.n_points
    kind, seg = np.asarray(out.vertex_kind), np.asarray(out.vertex_segment)
    m = len(domain.segments())
    have = np.bincount(seg[kind == dm.VertexKind.SLIDING], minlength=m)
    k0, s0 = np.asarray(mesh.vertex_kind), np.asarray(mesh.vertex_segment)
    before = np.bincount(s0[k0 == dm.VertexKind.SLIDING], minlength=m)
    target = _hexagonal_gaps(domain, n)
    # a segment off by one from its target is within the tolerance and left alone
    off = np.abs(before + 1 - target) > 1
    assert off.any()
    assert np.array_equal(have[off] + 1, target[off])
    assert np.array_equal(have[~off], before[~off])


def _loop_edges(pts, domain):
    """Boundary edges of the points on `domain`'s boundary, in order along each loop."""
    edges, start = [], 0
    segs = domain.segments()
    for loop in domain.loops:
        order = []
        for s in range(start, start + loop.shape[0]):
            a, b = segs[s]
            d = b - a
            t = (pts - a) @ d / (d @ d)
            off = np.abs((pts[:, 0] - a[0]) * d[1] - (pts[:, 1] - a[1]) * d[0])
            on = np.flatnonzero((off < 1e-9) & (t >= -1e-12) & (t < 1 - 1e-12))
            order.extend(on[np.argsort(t[on])].tolist())
        c = np.asarray(order)
        edges.append(np.stack([c, np.roll(c, -1)], 1))
        start += loop.shape[0]
    return np.concatenate(edges)


def test_a_density_grades_the_sides():
    sq = dm.unit_square()
    rho = dm.as_density(lambda x: 1.0 + 15.0 * x[..., 0])
    start = _square_start(900, 40, 5)
    out, _ = rebalance_boundary(start, sq, vertex_weight(rho))
    _check_valid(out, start, sq)
    kind, seg = np.asarray(out.vertex_kind), np.asarray(out.vertex_segment)
    have = np.bincount(seg[kind == dm.VertexKind.SLIDING], minlength=4)
    # segments: bottom, right (x = 1, rho = 16), top, left (x = 0, rho = 1); spacing
    # rho^{-1/4}: the right side twice as dense as the left
    assert 1.8 < (have[1] + 1) / (have[3] + 1) < 2.2
    # bottom and top are the same by symmetry
    assert abs(int(have[0]) - int(have[2])) <= 1


def test_optimize_runs_it_by_default_and_records_it():
    sq = dm.unit_square()
    start = _square_start(400, 30, 6)
    sol = dm.optimize(start, "cvt", domain=sq, max_steps=5, improve_angles=0)
    names = [s["stage"] for s in sol.stages]
    assert names == ["rebalance_boundary", "lbfgs"]
    rec = sol.stages[0]
    assert rec["to_interior"] > 0 and rec["compile_time_s"] == 0.0
    assert sol.mesh.n_points == start.n_points
    assert sol.mesh.n_triangles == start.n_triangles + rec["to_interior"] - rec["to_boundary"]
    assert sol.wall_time_s >= rec["wall_time_s"]
    # off: the start's boundary and triangle count
    off = dm.optimize(
        start, "cvt", domain=sq, max_steps=5, improve_angles=0, rebalance_boundary=False
    )
    assert off.stages is None and off.mesh.n_triangles == start.n_triangles
    # the ODT warm start follows it
    odt = dm.optimize(start, "odt", domain=sq, max_steps=4, improve_angles=0)
    assert [s["stage"] for s in odt.stages][:2] == [
        "rebalance_boundary",
        "host-lloyd (cvt) warm start",
    ]


def test_where_it_does_not_apply():
    sq = dm.unit_square()
    start = _square_start(400, 30, 7)
    # not a bool: the options' type check names the field
    for bad in (1, "yes"):
        with pytest.raises(TypeError, match="rebalance_boundary"):
            dm.SolverOptions(rebalance_boundary=bad)
    # a fixed boundary is the user's: not by default, refused when asked
    sol = dm.optimize(start, "cvt", domain=sq, max_steps=3, boundary="fixed", improve_angles=0)
    assert sol.stages is None and sol.mesh.n_triangles == start.n_triangles
    with pytest.raises(OptionError, match="rebalance_boundary.*fixed"):
        dm.optimize(start, "cvt", domain=sq, max_steps=3, boundary="fixed", rebalance_boundary=True)
    u = dm.QuadraticForm(np.array([[1.0, 0.0], [0.0, 9.0]]))
    with pytest.raises(OptionError, match="rebalance_boundary"):
        dm.optimize(start, "odt", u=u, domain=sq, max_steps=3, rebalance_boundary=True)
    with pytest.raises(OptionError, match="rebalance_boundary.*domain"):
        dm.optimize(start, "odt", max_steps=3, rebalance_boundary=True)


def test_resume_after_a_rebalance(tmp_path):
    sq = dm.unit_square()
    start = _square_start(400, 30, 8)
    run = dict(domain=sq, max_steps=8, improve_angles=0, warm_start=4)
    ref = dm.optimize(start, "odt", **run)
    asked = []
    first = dm.optimize(
        start,
        "odt",
        **run,
        checkpoint_every=4,
        checkpoint_dir=tmp_path,
        stop=lambda: asked.append(0) or len(asked) >= 1,
    )
    assert first.n_steps == 4
    resumed = dm.optimize(
        start, "odt", **run, checkpoint_every=4, checkpoint_dir=tmp_path, resume=True
    )
    assert [s["stage"] for s in resumed.stages] == [s["stage"] for s in ref.stages]
    assert np.array_equal(np.asarray(resumed.mesh.points), np.asarray(ref.mesh.points))
    assert np.array_equal(np.asarray(resumed.mesh.triangles), np.asarray(ref.mesh.triangles))
    assert np.array_equal(resumed.history["energy"], ref.history["energy"])
