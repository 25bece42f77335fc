"""`improve_angles` (issue 12, the best methods' min angle): the smallest angle never
goes down, the mesh stays valid and Delaunay, the boundary stays on its segments, and
`optimize` runs it by default where it applies.

Oracles: the regular hexagon (its centre is the one position whose six triangles are all
equilateral, 60 degrees), exact orientation and empty-circle predicates (tests/helpers.py),
and the meshes before the step.
"""

import numpy as np
import pytest
from helpers import exact_orientations, is_delaunay_exact, mesh_angles

import diffmesh as dm
from diffmesh._angles import _independent, improve_angles
from diffmesh._metrics import host_angles
from diffmesh._options import OptionError


def _hexagon(centre):
    """Six triangles around vertex 6 inside the regular hexagon of radius 1 (a
    `Polygon` domain whose boundary vertices are the hexagon's)."""
    t = np.arange(6) * np.pi / 3
    ring = np.stack([np.cos(t), np.sin(t)], 1)
    dom = dm.Polygon(ring)
    pts = np.concatenate([ring, [centre]])
    tri = np.array([[i, (i + 1) % 6, 6] for i in range(6)])
    return dm.Mesh.from_arrays(pts, tri, domain=dom), dom


def test_a_displaced_hexagon_centre_goes_back_to_the_centre():
    mesh, dom = _hexagon([0.31, -0.17])
    before = mesh_angles(mesh).min()
    out, rec = improve_angles(mesh, dom, target=59.0, sweeps=10)
    p = np.asarray(out.points)
    # the hexagon's corners do not move (they are the domain's corners)
    assert np.array_equal(p[:6], np.asarray(mesh.points)[:6])
    assert np.linalg.norm(p[6]) < 0.01
    assert rec["min_angle_before"] == pytest.approx(before)
    assert rec["min_angle_after"] > 59.0 > before + 10
    assert rec["moved"] >= 1


def test_the_moved_vertices_share_no_triangle():
    rng = np.random.default_rng(4)
    pts = rng.random((300, 2))
    tri = dm.delaunay(pts).triangles
    tri = np.asarray(tri)
    cand = rng.random(300) < 0.5
    priority = np.round(rng.random(300), 1)  # ties on purpose
    freedom = rng.integers(0, 3, 300)
    chosen = _independent(cand, priority, freedom, tri)
    assert chosen.any()
    assert not (chosen & ~cand).any()
    assert chosen[tri].sum(axis=1).max() <= 1
    # every candidate that is left out shares a triangle with a better-ranked candidate
    key = np.lexsort((np.arange(300), -freedom, priority))
    rank = np.empty(300, int)
    rank[key] = np.arange(300)
    for v in np.flatnonzero(cand & ~chosen):
        rows = tri[(tri == v).any(axis=1)]
        others = rows[cand[rows] & (rows != v)]
        assert (rank[others] < rank[v]).any()


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_improve_angles_on_optimised_meshes(seed):
    sq = dm.unit_square()
    start = dm.initial_mesh(sq, 500, kind="random", seed=seed)
    sol = dm.optimize(start, "odt", domain=sq, max_steps=30, improve_angles=0, warm_start=0)
    assert sol.stages is None
    mesh = sol.mesh
    out, rec = improve_angles(mesh, sq, target=35.0, sweeps=20)
    p0, p = np.asarray(mesh.points), np.asarray(out.points)
    tri = np.asarray(out.triangles)
    after = host_angles(p, tri).min()
    assert after >= mesh_angles(mesh).min() - 1e-9
    assert after == pytest.approx(rec["min_angle_after"])
    assert rec["moved"] > 0 and after > rec["min_angle_before"] + 1.0
    assert (exact_orientations(p, tri) > 0).all()
    assert is_delaunay_exact(p, tri, rtol=1e-9)
    assert out.n_triangles == mesh.n_triangles
    kind = np.asarray(out.vertex_kind)
    assert np.array_equal(kind, np.asarray(mesh.vertex_kind))
    corners = kind == dm.VertexKind.CORNER
    assert np.array_equal(p[corners], p0[corners])
    # sliding vertices stay on their side of the square
    sliding = kind == dm.VertexKind.SLIDING
    on_side = np.min(np.abs(np.concatenate([p[sliding], 1 - p[sliding]], 1)), axis=1)
    assert on_side.max() <= 1e-12
    # the boundary is the square's: the constrained edges lie on it
    b = out.boundary_edges()
    mid = 0.5 * (p[b[:, 0]] + p[b[:, 1]])
    assert np.min(np.abs(np.concatenate([mid, 1 - mid], 1)), axis=1).max() <= 1e-12
    # held boundary: nothing but interior vertices moves
    held, _ = improve_angles(mesh, sq, target=35.0, hold_sliding=True)
    b0 = kind != dm.VertexKind.INTERIOR
    assert np.array_equal(np.asarray(held.points)[b0], p0[b0])


def test_optimize_runs_it_by_default_and_records_it():
    sq = dm.unit_square()
    start = dm.initial_mesh(sq, 500, kind="random", seed=21)
    plain = dm.optimize(start, "odt", domain=sq, max_steps=30, improve_angles=0, warm_start=0)
    sol = dm.optimize(start, "odt", domain=sq, max_steps=30, warm_start=0)
    assert [s["stage"] for s in sol.stages] == ["odt-fixed-point", "improve_angles"]
    rec = sol.stages[-1]
    assert rec["min_angle_before"] == pytest.approx(mesh_angles(plain.mesh).min())
    assert rec["min_angle_after"] == pytest.approx(mesh_angles(sol.mesh).min())
    assert rec["min_angle_after"] > rec["min_angle_before"]
    # the history is the method's, the same with and without the step
    assert np.array_equal(sol.history["energy"], plain.history["energy"])
    assert rec["energy_before"] == plain.history["energy"][-1]
    exact = float(dm.ODTEnergy()(sol.mesh.points, sol.mesh))
    assert rec["energy_after"] == pytest.approx(exact, rel=1e-12)
    # one vertex's share of the energy per moved vertex, not a different mesh
    assert 0 <= rec["energy_after"] - rec["energy_before"] < 0.02 * rec["energy_before"]


def test_where_it_does_not_apply():
    sq = dm.unit_square()
    start = dm.initial_mesh(sq, 300, kind="random", seed=2)
    u = dm.QuadraticForm(np.array([[1.0, 0.0], [0.0, 9.0]]))
    # anisotropic ODT flips to DT_u, not Delaunay: off by default, refused when asked
    sol = dm.optimize(start, "odt", u=u, domain=sq, max_steps=5)
    assert sol.stages is None or "improve_angles" not in [s["stage"] for s in sol.stages]
    with pytest.raises(OptionError, match="improve_angles"):
        dm.optimize(start, "odt", u=u, domain=sq, max_steps=5, improve_angles=3)
    with pytest.raises(OptionError, match="domain"):
        dm.optimize(start, "odt", max_steps=5, improve_angles=3)
    for bad in (-1, True):
        with pytest.raises(OptionError, match="improve_angles"):
            dm.SolverOptions(improve_angles=bad)
    for bad in (0, 60, float("nan")):
        with pytest.raises(OptionError, match="angle_target"):
            dm.SolverOptions(angle_target=bad)
