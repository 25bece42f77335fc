"""The cache of traced programs (`diffmesh/_trace_cache.py`): a hit runs the program the
same call traced before, bit for bit, without tracing it; whatever cannot be keyed safely
or exported takes the ordinary `eqx.filter_jit` path; a broken file is traced again; a
`session` loads the last run's programs ahead and records this run's.

The oracle throughout is the ordinary path (`eqx.filter_jit` with the cache off), and
"traced" is observed directly: the decorated function's Python body runs only while it is
traced.
"""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffmesh as dm
from diffmesh import _solve, _trace_cache as tc
from diffmesh._trace_cache import persistent_jit


@pytest.fixture
def cache(tmp_path, monkeypatch):
    # this module's classes count as code the key covers (its source is not in the
    # digest: these tests never change it between two calls)
    monkeypatch.setattr(tc, "_VERSIONED", tc._VERSIONED | {__name__.split(".")[0]})
    tc.clear_memory()
    tc.enable_trace_cache(tmp_path)
    try:
        yield tmp_path
    finally:
        tc.enable_trace_cache(None)
        tc.clear_memory()


class Scaled(eqx.Module):
    """A module with a static field, a dynamic array and a method name as data."""

    factor: jax.Array
    power: int = eqx.field(static=True)
    how: str = eqx.field(static=True, default="sum")


TRACES = []


def _body(m, x):
    TRACES.append(1)  # runs only while the function is traced
    y = m.factor * x**m.power
    return Scaled(jnp.sum(y) if m.how == "sum" else jnp.max(y), m.power, m.how)


program = persistent_jit(_body)


def _same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(np.asarray(u), np.asarray(v)) for u, v in zip(la, lb, strict=True)
    )


def test_off_by_default_is_the_ordinary_path():
    assert tc.trace_cache_dir() is None
    m, x = Scaled(jnp.asarray(2.0), 2), jnp.arange(4.0)
    out = program(m, x)
    assert _same(out, eqx.filter_jit(_body)(m, x))


def test_hit_from_memory_and_from_file_without_tracing(cache):
    m, x = Scaled(jnp.asarray(1.5), 3), jnp.linspace(-1.0, 2.0, 7)
    expected = program.jitted(m, x)  # the ordinary path, traced once
    TRACES.clear()
    first = program(m, x)
    assert len(TRACES) == 1 and tc.stats["misses"] == 1 and tc.stats["stored"] == 1
    assert _same(first, expected)
    files = list(cache.glob("*.trace.pkl"))
    assert len(files) == 1
    again = program(m, x)
    assert len(TRACES) == 1 and tc.stats["hits"] == 1 and _same(again, expected)
    # another process, in effect: nothing in memory, the file is all there is
    tc.clear_memory()
    loaded = program(m, x)
    assert len(TRACES) == 1, "a program loaded from its file must not be traced"
    assert tc.stats["loads"] == 1 and _same(loaded, expected)
    # the output's pytree (an eqx.Module with static fields) comes back whole
    assert isinstance(loaded, Scaled) and loaded.power == 3 and loaded.how == "sum"


def test_every_static_value_shape_and_dtype_is_in_the_key(cache):
    x = jnp.arange(5.0)
    calls = [
        (Scaled(jnp.asarray(2.0), 2), x),
        (Scaled(jnp.asarray(2.0), 3), x),  # another static int
        (Scaled(jnp.asarray(2.0), 2, "max"), x),  # another static string
        (Scaled(jnp.asarray(2.0), 2), jnp.arange(6.0)),  # another shape
        (Scaled(jnp.asarray(2), 2), jnp.arange(5)),  # other dtypes
        (Scaled(jnp.asarray(2.0, dtype=jnp.float32), 2), x.astype(jnp.float32)),
    ]
    TRACES.clear()
    for m, y in calls:
        assert _same(program(m, y), program.jitted(m, y))
    assert tc.stats["misses"] == len(calls)
    assert len(set(cache.glob("*.trace.pkl"))) == len(calls)
    # the same values again: served, not traced
    n = len(TRACES)
    for m, y in calls:
        program(m, y)
    assert len(TRACES) == n and tc.stats["hits"] == len(calls)


def test_values_of_arrays_are_not_in_the_key(cache):
    m = Scaled(jnp.asarray(2.0), 2)
    program(m, jnp.arange(3.0))
    out = program(Scaled(jnp.asarray(-7.0), 2), jnp.asarray([5.0, 6.0, 7.0]))
    assert tc.stats["misses"] == 1 and tc.stats["hits"] == 1
    assert float(out.factor) == pytest.approx(-7.0 * (25 + 36 + 49))


def test_what_cannot_be_keyed_safely_takes_the_ordinary_path(cache):
    @persistent_jit
    def apply(f, x):
        return f(x)

    # a function defined here: its repr holds an address, which another process could
    # give to another function
    out = apply(lambda v: v + 1.0, jnp.ones(3))
    assert np.array_equal(out, np.full(3, 2.0))
    assert tc.stats["bypassed"] == 1 and not list(cache.glob("*.trace.pkl"))
    # a function of a dependency whose version is in the key is named by its import path
    assert tc._named(np.linalg.norm) == "numpy.linalg.norm"
    with pytest.raises(tc._Unstable):
        tc._named(lambda v: v)
    with pytest.raises(tc._Unstable):
        tc._stable(object())
    # a class of the user's own (not this package's, nor a versioned dependency's)
    user = type("UserDensity", (), {"__module__": "my_script"})
    with pytest.raises(tc._Unstable):
        tc._qualified(user)
    assert tc._qualified(dm.Uniform) == "diffmesh._density.Uniform"

    # under a transformation the arguments are tracers
    m = Scaled(jnp.asarray(2.0), 2)
    y = jax.jit(lambda x: program(m, x).factor)(jnp.arange(3.0))
    assert float(y) == pytest.approx(2.0 * 5.0)
    assert tc.stats["bypassed"] == 2 and tc.stats["misses"] == 0


def test_a_broken_or_misnamed_file_is_traced_again(cache):
    m, x = Scaled(jnp.asarray(3.0), 1), jnp.arange(4.0)
    expected = program(m, x)
    (path,) = cache.glob("*.trace.pkl")
    path.write_bytes(path.read_bytes()[:100])  # truncated
    tc.clear_memory()
    TRACES.clear()
    assert _same(program(m, x), expected)
    assert len(TRACES) == 1 and tc.stats["misses"] == 1  # traced again, and rewritten
    assert tc._loads(path.read_bytes())[0] == path.name.split(".")[0]
    # a file under another key's name is refused (and so traced again when called)
    other = cache / ("f" * 64 + ".trace.pkl")
    other.write_bytes(path.read_bytes())
    with pytest.raises(ValueError, match="key"):
        tc._load(other)


def test_session_prefetches_the_last_runs_programs(cache):
    calls = [(Scaled(jnp.asarray(2.0), p), jnp.arange(4.0)) for p in (1, 2, 3)]
    with tc.session("tag-a"):
        outs = [program(m, x) for m, x in calls]
    index = json.loads((cache / "index" / "tag-a.json").read_text())["programs"]
    assert len(index) == 3 and all(len(k) == 64 for k in index)
    tc.clear_memory()
    TRACES.clear()
    with tc.session("tag-a"):
        again = [program(m, x) for m, x in calls]
    assert not TRACES and tc.stats["prefetched"] == 3 and tc.stats["hits"] == 3
    assert all(_same(a, b) for a, b in zip(outs, again, strict=True))
    # another tag knows nothing: the programs come from their files when called
    tc.clear_memory()
    with tc.session("tag-b"):
        program(*calls[0])
    assert tc.stats["prefetched"] == 0 and tc.stats["loads"] == 1
    # an index naming files that are gone costs nothing but the attempt
    for f in cache.glob("*.trace.pkl"):
        f.unlink()
    tc.clear_memory()
    TRACES.clear()
    with tc.session("tag-a"):
        program(*calls[1])
    assert tc.stats["prefetched"] == 0 and len(TRACES) == 1


def test_optimize_with_the_cache_is_bit_identical_and_loads_without_tracing(cache, monkeypatch):
    """The loop and `init` of a real run: the cached programs give the ordinary path's
    result to the last bit, and a second process's run (memory cleared) traces neither."""
    mesh = dm.initial_mesh(dm.unit_square(), 150, kind="random", seed=4)
    options = dict(max_steps=12, warm_start=0)

    def run():
        sol = dm.optimize(mesh, "odt", "odt-fixed-point", **options)
        return sol.mesh.points, sol.history["energy"], sol.n_steps

    tc.enable_trace_cache(None)
    expected = run()
    tc.enable_trace_cache(cache)
    first = run()
    assert tc.stats["misses"] >= 2  # init and the loop
    traced = []
    for name in ("init", "run"):
        original = getattr(_solve.Optimizer, name)

        def counting(self, *a, _original=original, _name=name):
            traced.append(_name)
            return _original(self, *a)

        monkeypatch.setattr(_solve.Optimizer, name, counting)
    tc.clear_memory()
    second = run()
    assert traced == [], f"traced again: {traced}"
    assert tc.stats["loads"] >= 2 and tc.stats["misses"] == 0
    for a, b, c in zip(expected, first, second, strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
        assert np.array_equal(np.asarray(a), np.asarray(c))
