"""Domains and initial meshes."""

import numpy as np
import pytest

import diffmesh as dm
from diffmesh import VertexKind as K


DOMAINS = {
    "square": dm.unit_square,
    "rectangle": lambda: dm.rectangle(-1.0, 0.0, 2.0, 0.5),
    "disk": lambda: dm.disk(24, radius=2.0),
    "l_shape": dm.l_shape,
    "holed": dm.square_with_hole,
    "two_holes": lambda: dm.Polygon(
        [[0, 0], [3, 0], [3, 1], [0, 1]],
        holes=[
            [[0.5, 0.3], [1.0, 0.3], [1.0, 0.7], [0.5, 0.7]],
            [[2.0, 0.3], [2.5, 0.5], [2.0, 0.7]],
        ],
    ),
}


def test_areas_and_convexity():
    assert dm.unit_square().area == pytest.approx(1.0)
    assert dm.l_shape().area == pytest.approx(0.75)
    assert dm.square_with_hole(0.5).area == pytest.approx(0.75)
    assert dm.unit_square().is_convex and dm.disk(12).is_convex
    assert not dm.l_shape().is_convex and not dm.square_with_hole().is_convex


def test_orientation_is_normalised():
    cw = dm.Polygon([[0, 0], [0, 1], [1, 1], [1, 0]])
    assert cw.area == pytest.approx(1.0)
    hole = dm.square_with_hole().holes[0]
    x, y = hole[:, 0], hole[:, 1]
    assert np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0


def test_contains():
    d = dm.square_with_hole(0.5)
    pts = np.array([[0.1, 0.1], [0.5, 0.5], [1.5, 0.5], [0.9, 0.5]])
    assert d.contains(pts).tolist() == [True, False, False, True]
    assert d.contains(pts, margin=0.2).tolist() == [False, False, False, False]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"vertices": [[0, 0], [1, 1], [1, 0], [0, 1]]}, "self-intersects"),
        ({"vertices": [[0, 0], [1, 0], [2, 0]]}, "no area"),
        ({"vertices": [[0, 0], [1, 0], [1, 0], [0, 1]]}, "repeats"),
        ({"vertices": [[0, 0], [1, 0]]}, "at least 3"),
        ({"vertices": [[0, 0], [1, np.nan], [0, 1]]}, "NaN"),
        (
            {"vertices": [[0, 0], [1, 0], [1, 1], [0, 1]], "holes": [[[2, 2], [3, 2], [3, 3]]]},
            "outside",
        ),
        (
            {
                "vertices": [[0, 0], [1, 0], [1, 1], [0, 1]],
                "holes": [[[0.5, 0.5], [1.5, 0.5], [0.5, 0.8]]],
            },
            "crosses",
        ),
        (
            {
                "vertices": [[0, 0], [4, 0], [4, 4], [0, 4]],
                "holes": [[[1, 1], [3, 1], [3, 3], [1, 3]], [[1.5, 1.5], [2, 1.5], [2, 2]]],
            },
            "nested",
        ),
    ],
)
def test_bad_polygons(kwargs, match):
    with pytest.raises(ValueError, match=match):
        dm.Polygon(**kwargs)


@pytest.mark.parametrize("kind", ["random", "jittered", "triangle"])
@pytest.mark.parametrize("name", list(DOMAINS))
def test_initial_mesh(name, kind):
    domain = DOMAINS[name]()
    n = 400
    mesh = dm.initial_mesh(domain, n, kind=kind, seed=1)
    assert dm.check_mesh(mesh) == []
    if kind == "triangle":
        assert abs(mesh.n_points - n) <= 0.1 * n
        assert float(dm.min_angle(mesh, degrees=True)) >= 29.9
    else:
        assert mesh.n_points == n
    assert float(np.sum(dm.triangle_areas(mesh))) == pytest.approx(domain.area, rel=1e-10)
    centroids = np.asarray(mesh.points)[np.asarray(mesh.triangles)].mean(1)
    assert domain.contains(centroids).all()
    kind_ = np.asarray(mesh.vertex_kind)
    n_vertices = sum(len(v) for v in domain.loops)
    assert (kind_ == K.CORNER).sum() == n_vertices
    # sliding vertices sit on their own segment
    sl = np.flatnonzero(kind_ == K.SLIDING)
    seg = np.asarray(mesh.segments)[np.asarray(mesh.vertex_segment)[sl]]
    p = np.asarray(mesh.points)[sl]
    d = seg[:, 1] - seg[:, 0]
    cross = d[:, 0] * (p - seg[:, 0])[:, 1] - d[:, 1] * (p - seg[:, 0])[:, 0]
    assert np.abs(cross).max() < 1e-12
    assert int(dm.count_inverted(mesh)) == 0
    # Delaunay (constrained): no flippable unconstrained edge remains
    assert int(dm.count_illegal(mesh)) == 0


def test_initial_mesh_is_seeded():
    a = dm.initial_mesh(dm.unit_square(), 200, seed=3)
    b = dm.initial_mesh(dm.unit_square(), 200, seed=3)
    c = dm.initial_mesh(dm.unit_square(), 200, seed=4)
    assert np.array_equal(np.asarray(a.points), np.asarray(b.points))
    assert not np.array_equal(np.asarray(a.points), np.asarray(c.points))


def test_boundary_points_with_a_constant_spacing_function_are_the_even_ones():
    from diffmesh._initial import boundary_points

    h = 0.037
    for dom in (dm.unit_square(), dm.square_with_hole(), dm.disk(24, radius=2.0)):
        even, seg = boundary_points(dom, h)
        same, seg2 = boundary_points(dom, h, spacing=lambda x: np.full(len(x), h))
        assert np.array_equal(seg, seg2)
        assert np.allclose(same, even, rtol=0, atol=1e-12)


def test_weighted_start_follows_the_weight_inside_and_on_the_boundary():
    """`initial_mesh(weight=w)`: interior points with density proportional to w, and
    boundary spacing proportional to w^(-1/2) (the spacing of that density). Oracles:
    the integrals of w = 1 + 3x over the two halves, and of w^(1/2) along the sides."""
    sq = dm.unit_square()
    w = lambda x: 1.0 + 3.0 * np.asarray(x)[:, 0]  # noqa: E731
    m = dm.initial_mesh(sq, 6000, seed=5, weight=w)
    assert dm.check_mesh(m) == []
    p = np.asarray(m.points)
    inner = np.asarray(m.vertex_kind) == K.INTERIOR
    left = (p[inner, 0] < 0.5).sum() / (p[inner, 0] >= 0.5).sum()
    # int_0^.5 (1 + 3x) dx = 0.875, int_.5^1 = 1.625 (the 0.3 h margin changes it little)
    assert left == pytest.approx(0.875 / 1.625, rel=0.06)
    on = ~inner
    x0 = (on & (p[:, 0] == 0.0) & (p[:, 1] > 0) & (p[:, 1] < 1)).sum()
    x1 = (on & (p[:, 0] == 1.0) & (p[:, 1] > 0) & (p[:, 1] < 1)).sum()
    assert x1 / x0 == pytest.approx(2.0, rel=0.06)  # w^(1/2) is 1 at x = 0 and 2 at x = 1
    bottom = np.sort(p[on & (p[:, 1] == 0.0), 0])
    gaps = np.diff(bottom)
    # along y = 0 the spacing falls as (1 + 3x)^(-1/2), halving from one end to the other
    scaled = gaps * np.sqrt(1.0 + 3.0 * 0.5 * (bottom[1:] + bottom[:-1]))
    assert scaled.std() <= 0.02 * scaled.mean()
    assert gaps[0] / gaps[-1] == pytest.approx(2.0, rel=0.1)
    assert m.n_points == 6000


def test_initial_mesh_bad_input():
    with pytest.raises(ValueError, match="kind"):
        dm.initial_mesh(dm.unit_square(), 100, kind="quadtree")
    with pytest.raises(ValueError, match="`n`"):
        dm.initial_mesh(dm.unit_square(), -5)
    with pytest.raises(ValueError, match="too small"):
        dm.initial_mesh(dm.unit_square(), 5)
    with pytest.raises(ValueError, match="`weight`"):
        dm.initial_mesh(dm.unit_square(), 100, kind="jittered", weight=lambda x: x[:, 0])
    # a ValueError from our check, or the TypeError of the runtime type checker
    with pytest.raises((ValueError, TypeError), match="domain"):
        dm.initial_mesh("square", 100)
