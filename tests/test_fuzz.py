"""Fuzz: random invalid meshes, domains, densities and config overrides get a clear
`ValueError` (or the CLI's exit code 2), never a crash, a hang or a NaN result marked
successful (issue 13)."""

import contextlib
import io

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import diffmesh as dm
from diffmesh._config import load_config


SETTINGS = dict(
    deadline=None,
    max_examples=40,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
_value = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-5, 5).map(float),
    st.just(0.5),
)


@settings(**SETTINGS)
@given(
    n=st.integers(0, 7),
    t=st.integers(0, 6),
    coords=st.lists(_value, min_size=14, max_size=14),
    idx=st.lists(st.integers(-2, 8), min_size=18, max_size=18),
)
def test_random_meshes_are_accepted_valid_or_refused_clearly(n, t, coords, idx):
    pts = np.asarray(coords[: 2 * n], float).reshape(n, 2)
    tri = np.asarray(idx[: 3 * t], int).reshape(t, 3)
    try:
        mesh = dm.Mesh.from_arrays(pts, tri)
    except ValueError:
        return
    # what is accepted is a valid mesh by the independent checks
    assert dm.check_mesh(mesh) == []
    assert np.isfinite(np.asarray(mesh.points)).all()


@settings(**SETTINGS)
@given(verts=st.lists(st.tuples(_value, _value), min_size=0, max_size=6))
def test_random_polygons_are_valid_or_refused_clearly(verts):
    try:
        poly = dm.Polygon(np.asarray(verts, float).reshape(-1, 2))
    except ValueError:
        return
    assert np.isfinite(poly.area) and poly.area > 0


_MESH = dm.initial_mesh(dm.unit_square(), 60, seed=1)


@settings(**SETTINGS)
@given(c=st.floats(allow_nan=True, allow_infinity=True), a=_value)
def test_bad_densities_are_refused_before_any_work(c, a):
    rho = lambda x: c + a * x[0]  # noqa: E731
    vals = c + a * np.concatenate([np.asarray(_MESH.points)[:, 0], [0.0, 1.0]])
    energy = dm.ODTEnergy(rho=rho)
    if np.isfinite(vals).all() and (vals >= 0).all() and (vals > 0).any():
        energy.validate(_MESH)
        return
    with pytest.raises(ValueError, match="`rho`"):
        dm.optimize(_MESH, energy, max_steps=2)


_KEYS = [
    "mesh.n",
    "mesh.kind",
    "mesh.seed",
    "solver.method",
    "solver.energy",
    "solver.max_steps",
    "solver.rtol",
    "solver.flip",
    "domain.name",
    "rho.kind",
    "u.kind",
    "output.figures",
    "no.such.key",
]


@settings(**SETTINGS)
@given(
    key=st.sampled_from(_KEYS),
    value=st.one_of(
        st.integers(-3, 3).map(str),
        st.sampled_from(["-1", "abc", "1e309", "nan", "true", "[1,2]", "{a: 1}", ""]),
    ),
)
def test_bad_config_overrides_are_refused_with_the_key(key, value):
    try:
        load_config(None, [f"{key}={value}"])
    except ValueError as e:
        assert key.split(".")[0] in str(e) or key in str(e)


def _files_under(path):
    import os

    return (
        [os.path.join(r, f) for r, _, fs in os.walk(path) for f in fs]
        if os.path.exists(path)
        else []
    )


@settings(**SETTINGS)
@given(
    items=st.lists(
        st.tuples(
            st.sampled_from(_KEYS),
            st.sampled_from(
                ["-1", "0", "abc", "1e309", "nan", "true", "[1,2]", "{a: 1}", "", "2.5"]
            ),
        ),
        min_size=1,
        max_size=3,
    ),
    yaml=st.one_of(st.none(), st.text(max_size=40)),
)
def test_cli_refuses_bad_configs_with_exit_2_and_writes_nothing(items, yaml, tmp_path_factory):
    """The CLI end to end: a config that `load_config` refuses (a YAML file of random text
    and random overrides) exits 2 naming the problem, with no traceback, and leaves no
    file in `output_dir` (nothing half-written)."""
    from diffmesh._cli import main

    base = tmp_path_factory.mktemp("cli")
    overrides = [f"{k}={v}" for k, v in items]
    args = ["run"]
    path = None
    if yaml is not None:
        path = base / "config.yaml"
        path.write_text(yaml)
        args.append(str(path))
    out = base / "out"
    overrides.append(f"output_dir={out}")
    try:
        load_config(path, overrides)
    except ValueError:
        pass
    else:
        return  # a valid config would start a run: not this test's business
    # stderr captured here, not by the capsys fixture, which hypothesis does not reset
    # between examples
    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        code = main(args + overrides)
    err = buf.getvalue()
    assert code == 2, err
    assert err.startswith("config error:") and "Traceback" not in err, err
    assert _files_under(out) == []
