"""Mesh construction, validation errors, boundary tagging, consistency checker, io."""

import jax
import jax.numpy as jnp
import meshio
import numpy as np
import pytest
from helpers import tri_set

import diffmesh as dm
from diffmesh import VertexKind as K


def unit_grid(k=4):
    g = np.linspace(0, 1, k + 1)
    pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    idx = np.arange((k + 1) ** 2).reshape(k + 1, k + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tris = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    return pts, tris


def test_from_arrays_fields_and_dtypes():
    pts, tris = unit_grid()
    mesh = dm.Mesh.from_arrays(pts, tris)
    assert mesh.points.dtype == np.float64
    assert mesh.triangles.dtype == np.int32 and mesh.neighbors.dtype == np.int32
    assert mesh.triangles.shape == (32, 3) and mesh.neighbors.shape == (32, 3)
    assert dm.check_mesh(mesh) == []
    assert float(np.min(dm.triangle_areas(mesh))) > 0


def test_clockwise_input_is_reoriented():
    pts, tris = unit_grid(2)
    mesh = dm.Mesh.from_arrays(pts, tris[:, [0, 2, 1]])
    assert dm.check_mesh(mesh) == []
    assert tri_set(mesh.triangles) == tri_set(tris)


def test_float32_dtype_is_kept():
    pts, tris = unit_grid(2)
    mesh = dm.Mesh.from_arrays(pts.astype(np.float32), tris)
    assert mesh.points.dtype == np.float32
    mesh64 = dm.Mesh.from_arrays(pts.astype(np.float32), tris, dtype=np.float64)
    assert mesh64.points.dtype == np.float64


def test_boundary_tags_inferred_from_geometry():
    pts, tris = unit_grid(4)
    mesh = dm.Mesh.from_arrays(pts, tris)
    kind = np.asarray(mesh.vertex_kind)
    corners = np.flatnonzero(kind == K.CORNER)
    assert sorted(map(tuple, pts[corners].tolist())) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    sliding = np.flatnonzero(kind == K.SLIDING)
    assert sliding.size == 4 * 3
    seg = np.asarray(mesh.segments)[np.asarray(mesh.vertex_segment)[sliding]]
    # each sliding vertex lies on its segment
    a, b = seg[:, 0], seg[:, 1]
    cross = (b - a)[:, 0] * (pts[sliding] - a)[:, 1] - (b - a)[:, 1] * (pts[sliding] - a)[:, 0]
    assert np.allclose(cross, 0)
    assert (np.asarray(mesh.vertex_segment)[kind != K.SLIDING] == -1).all()
    assert (kind[(pts > 0).all(1) & (pts < 1).all(1)] == K.INTERIOR).all()


def test_boundary_tags_against_domain():
    mesh = dm.initial_mesh(dm.l_shape(), 300, kind="triangle")
    kind = np.asarray(mesh.vertex_kind)
    assert (kind == K.CORNER).sum() == 6
    segs = np.asarray(mesh.segments)
    assert segs.shape == (6, 2, 2)
    pts = np.asarray(mesh.points)
    reflex = np.flatnonzero(np.all(np.isclose(pts, [0.5, 0.5]), axis=1))
    assert kind[reflex] == K.CORNER


def test_fixed_and_constrained_tags():
    pts, tris = unit_grid(4)
    centre = int(np.flatnonzero(np.all(np.isclose(pts, 0.5), 1))[0])
    other = int(np.flatnonzero(np.all(np.isclose(pts, [0.25, 0.25]), 1))[0])
    mesh = dm.Mesh.from_arrays(pts, tris, fixed=[centre], constrained_edges=[[other, centre]])
    kind = np.asarray(mesh.vertex_kind)
    assert kind[centre] == K.FIXED and kind[other] == K.FIXED
    ce = {tuple(e) for e in mesh.constrained_edges().tolist()}
    assert tuple(sorted((other, centre))) in ce
    assert dm.check_mesh(mesh) == []


def test_check_mesh_detects_corruption():
    pts, tris = unit_grid(3)
    mesh = dm.Mesh.from_arrays(pts, tris)
    nbr = np.asarray(mesh.neighbors).copy()
    t = int(np.argmax((nbr >= 0).all(1)))
    nbr[t, 0] = (nbr[t, 0] + 1) % mesh.n_triangles
    broken = dm.Mesh(**{**vars_of(mesh), "neighbors": jnp.asarray(nbr, jnp.int32)})
    assert any("neighbors" in p for p in dm.check_mesh(broken))
    flipped = np.asarray(mesh.triangles).copy()
    flipped[0] = flipped[0, [0, 2, 1]]
    bad = dm.Mesh(**{**vars_of(mesh), "triangles": jnp.asarray(flipped, jnp.int32)})
    assert any("CCW" in p for p in dm.check_mesh(bad))
    con = np.asarray(mesh.constrained).copy()
    con[np.asarray(mesh.neighbors) < 0] = False
    assert any(
        "boundary" in p
        for p in dm.check_mesh(dm.Mesh(**{**vars_of(mesh), "constrained": jnp.asarray(con)}))
    )


def vars_of(mesh):
    names = [
        "points",
        "triangles",
        "neighbors",
        "constrained",
        "vertex_kind",
        "vertex_segment",
        "segments",
    ]
    return {k: getattr(mesh, k) for k in names}


# -------------------------------------------------------------------------------------
# Bad input: a ValueError that names the argument
# -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "points, triangles, match",
    [
        ([[0, 0], [1, np.nan], [0, 1]], [[0, 1, 2]], "points.*NaN"),
        ([[0, 0], [1, np.inf], [0, 1]], [[0, 1, 2]], "points.*infinite"),
        ([[0, 0], [1, 0]], [[0, 1, 1]], "points.*at least 3"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], r"points.*shape"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1, 3]], r"triangles.*out of range"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1, -1]], r"triangles.*out of range"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1, 1]], r"triangles.*repeats"),
        ([[0, 0], [1, 0], [2, 0]], [[0, 1, 2]], r"triangles.*degenerate"),
        ([[0, 0], [1, 0], [0, 1], [5, 5]], [[0, 1, 2]], r"points.*not vertices"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1, 2], [0, 2, 1]], r"triangles.*more than once"),
        ([[0, 0], [1, 0], [0, 1]], [[0.5, 1, 2]], r"triangles.*integer"),
    ],
)
def test_from_arrays_bad_input(points, triangles, match):
    with pytest.raises(ValueError, match=match):
        dm.Mesh.from_arrays(np.asarray(points, dtype=float), np.asarray(triangles))


def test_overlapping_triangles_are_rejected():
    #  two triangles stacked on the same three... a fold: 0-1-2 and 1-3-2 with 3 inside 0-1-2
    pts = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [0.5, 0.5]])
    with pytest.raises(ValueError, match="overlap"):
        dm.Mesh.from_arrays(pts, [[0, 1, 2], [1, 3, 2]])


def test_nonmanifold_edge_is_rejected():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 1.0], [0.5, -1.0], [0.5, 2.0]])
    with pytest.raises(ValueError, match="more than two"):
        dm.Mesh.from_arrays(pts, [[0, 1, 2], [0, 3, 1], [0, 1, 4]])


def test_domain_mismatch_is_rejected():
    pts, tris = unit_grid(2)
    with pytest.raises(ValueError, match="domain"):
        dm.Mesh.from_arrays(pts * 0.5, tris, domain=dm.unit_square())


def test_bad_constrained_edge_is_rejected():
    pts, tris = unit_grid(2)
    with pytest.raises(ValueError, match="constrained_edges.*not an edge"):
        dm.Mesh.from_arrays(pts, tris, constrained_edges=[[0, 8]])


def test_with_points_shape_check():
    pts, tris = unit_grid(2)
    mesh = dm.Mesh.from_arrays(pts, tris)
    moved = mesh.with_points(pts + 0.01)
    assert np.allclose(np.asarray(moved.points), pts + 0.01)
    with pytest.raises(ValueError, match="points"):
        mesh.with_points(pts[:-1])


# -------------------------------------------------------------------------------------
# io
# -------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".vtu", ".msh", ".obj"])
def test_write_read_roundtrip(tmp_path, suffix):
    mesh = dm.initial_mesh(dm.square_with_hole(), 200, kind="triangle")
    path = dm.write_mesh(tmp_path / f"m{suffix}", mesh)
    assert path.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"m{suffix}"]  # no temp left
    back = dm.read_mesh(path)
    assert np.allclose(np.asarray(back.points), np.asarray(mesh.points))
    assert tri_set(back.triangles) == tri_set(mesh.triangles)
    assert np.array_equal(np.asarray(back.vertex_kind) > 0, np.asarray(mesh.vertex_kind) > 0)
    tagged = dm.read_mesh(path, domain=dm.square_with_hole())
    assert np.array_equal(np.asarray(tagged.vertex_kind), np.asarray(mesh.vertex_kind))


def test_read_foreign_mesh_with_orphans_and_z(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [9, 9, 0]], dtype=float)
    meshio.write(tmp_path / "f.vtk", meshio.Mesh(pts, [("triangle", [[0, 2, 1], [1, 2, 3]])]))
    mesh = dm.read_mesh(tmp_path / "f.vtk")
    assert mesh.n_points == 4 and dm.check_mesh(mesh) == []


def test_read_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        dm.read_mesh(tmp_path / "missing.vtu")
    pts = np.array([[0, 0, 0], [1, 0, 1], [0, 1, 0]], dtype=float)
    meshio.write(tmp_path / "z.vtk", meshio.Mesh(pts, [("triangle", [[0, 1, 2]])]))
    with pytest.raises(ValueError, match="planar"):
        dm.read_mesh(tmp_path / "z.vtk")
    meshio.write(tmp_path / "l.vtk", meshio.Mesh(pts, [("line", [[0, 1]])]))
    with pytest.raises(ValueError, match="no triangle"):
        dm.read_mesh(tmp_path / "l.vtk")


def test_failed_write_leaves_previous_file(tmp_path, monkeypatch):
    mesh = dm.delaunay(np.random.default_rng(0).random((20, 2)))
    path = dm.write_mesh(tmp_path / "m.vtu", mesh)
    before = path.read_bytes()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(meshio, "write", boom)
    with pytest.raises(
        ValueError, match=r"could not write `path` '.*m\.vtu': RuntimeError: disk full"
    ):
        dm.write_mesh(path, mesh)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.vtu"]


def _truncated_vtu(path):
    good = dm.write_mesh(
        path.with_name("good.vtu"), dm.delaunay(np.random.default_rng(1).random((9, 2)))
    )
    data = good.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    good.unlink()
    return path


@pytest.mark.parametrize(
    "name,make",
    [
        ("junk.vtu", lambda p: p.write_text("junk\n")),
        ("half.vtu", _truncated_vtu),
        ("junk.msh", lambda p: p.write_text("junk\n")),
        ("empty.obj", lambda p: p.write_bytes(b"")),
    ],
)
def test_malformed_files_raise_value_error_naming_the_file(tmp_path, name, make):
    # meshio ends the process (SystemExit) on some of these; read_mesh must not
    path = tmp_path / name
    make(path)
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        dm.read_mesh(path)


def test_unknown_suffix_is_refused_before_writing(tmp_path):
    mesh = dm.delaunay(np.random.default_rng(0).random((12, 2)))
    with pytest.raises(ValueError, match=r"out\.xyz.*suffix '\.xyz'") as info:
        dm.write_mesh(tmp_path / "out.xyz", mesh)
    assert ".out." not in str(info.value)  # the message names the file, not a temporary
    with pytest.raises(ValueError, match=r"could not write `path` '.*out\.stl'.*nosuch"):
        dm.write_mesh(tmp_path / "out.stl", mesh, file_format="nosuch")
    assert list(tmp_path.iterdir()) == []


# -- padding triangles (`pad_mesh`, added by `shard_mesh`) ----------------------------------


def _padded(multiple=7):
    pts, tris = unit_grid(4)
    mesh = dm.Mesh.from_arrays(pts, tris)
    return mesh, dm.pad_mesh(mesh, multiple)


def test_pad_mesh_appends_inert_rows_and_strip_padding_removes_them():
    mesh, padded = _padded(7)
    T = mesh.n_triangles
    assert padded.n_triangles == 35
    tri, nbr = np.asarray(padded.triangles), np.asarray(padded.neighbors)
    assert np.array_equal(tri[:T], mesh.triangles) and np.array_equal(nbr[:T], mesh.neighbors)
    v = tri[T:]
    assert (v == v[:, :1]).all() and np.isin(v[0, 0], mesh.boundary_edges())
    assert (nbr[T:] == -1).all() and np.asarray(padded.constrained)[T:].all()
    assert np.asarray(dm.internal.is_padding(tri)).sum() == 35 - T
    # the host views and the checker see the real triangles only
    assert dm.check_mesh(padded) == [] and dm.check_mesh(padded, reference=mesh) == []
    assert np.array_equal(padded.edges(), mesh.edges())
    assert np.array_equal(padded.boundary_edges(), mesh.boundary_edges())
    assert np.array_equal(padded.constrained_edges(), mesh.constrained_edges())
    back = dm.strip_padding(padded)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(mesh), strict=True):
        assert np.array_equal(a, b)
    assert dm.pad_mesh(mesh, 1) is mesh and dm.pad_mesh(mesh, T) is mesh
    with pytest.raises(ValueError, match="`multiple` must be a positive integer"):
        dm.pad_mesh(mesh, 0)


def test_check_mesh_flags_padding_that_is_not_inert():
    _, padded = _padded(7)
    bad = padded.replace(neighbors=padded.neighbors.at[-1, 0].set(0))
    assert dm.check_mesh(bad) == [
        "padding triangles must have no neighbour and every edge constrained"
    ]


@jax.jit
def _inert_kernels(m):
    disp = jnp.full(m.n_points, 1e-3)
    return dict(
        loop=dm.internal.loop_metrics(m.points, m.triangles, disp),
        fused=dm.internal.odt_closed_form_fused(
            m.points, m.triangles, jnp.any(m.neighbors < 0, axis=1)
        ),
        update=dm.ODTEnergy().update(m),
        spacing=dm.internal.local_spacing(m),
        angles=(dm.min_angle(m), dm.max_angle(m)),
        n_inverted=dm.count_inverted(m),
    )


def test_padding_counts_in_no_metric_and_no_fused_kernel():
    mesh, padded = _padded(7)
    got, want = _inert_kernels(padded), _inert_kernels(mesh)
    assert int(got["n_inverted"]) == 0
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-16)


def test_write_mesh_leaves_the_padding_out(tmp_path):
    mesh, padded = _padded(7)
    back = dm.read_mesh(dm.write_mesh(tmp_path / "m.vtu", padded))
    assert tri_set(back.triangles) == tri_set(mesh.triangles)
