"""A persistent cache of traced programs, whose key needs no tracing.

JAX's persistent compilation cache keys a program by its lowered HLO, so a warm process
still traces and lowers every program before that cache can answer: for `diffmesh run`'s
default job (2,000 vertices, ODT fixed point) the loop's and `init`'s tracing and
lowering took about 1 s, against 0.3 s for the 200 iterations (measured on this
2-core machine). This cache stores each traced program with `jax.export` (StableHLO, the
format JAX keeps compatible across versions) and keys a call by what determines the
program, without tracing it:

- the function and the source of the whole `diffmesh` package (a digest of every
  module), the versions of Python, JAX, jaxlib, Equinox, Optimistix, Lineax and NumPy;
- the backend (platform, its version, the device kind and count) and JAX's
  trace-affecting configuration (`x64` and the rest);
- the arguments' pytree structure with every static value (`eqx.partition` by
  `eqx.is_array`: what `eqx.filter_jit` treats as static), and the shape, dtype and weak
  type of every array.

A hit deserialises the program and compiles it through `jax.jit`, where JAX's own
persistent cache answers as before. A call whose static parts are not all plain data
(numbers, strings, enums, tuples, dicts, classes: a function's or an object's `repr`
holds its address, which could mean another object in another process), whose arrays
are tracers or placed on anything but the default device, or whose program `jax.export`
refuses (host callbacks among them) takes the ordinary `eqx.filter_jit` path. Nothing
here changes a program: `tests/test_trace_cache.py` checks that hits and misses give
bit-identical results.

Off unless turned on (`enable_trace_cache`); `diffmesh run` and `diffmesh sweep` turn it
on beside JAX's cache (`_cli.enable_compilation_cache`). The files are pickles (the
output's pytree structure beside the serialised program): the folder must be yours.
"""

from __future__ import annotations

import contextlib
import enum
import functools
import hashlib
import importlib.metadata
import json
import os
import pickle
import sys
import threading
import types
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import numpy as np


_FORMAT = 1  # bump when the file layout changes
_SUFFIX = ".trace.pkl"
MAX_BYTES = 1 << 30
"""The folder is pruned, oldest first, when a write takes it past this size."""

_dir: Path | None = None
_memory: dict[str, tuple] = {}  # key -> (jitted program or None, output treedef, compiled)
_pending: dict[str, threading.Event] = {}  # keys a `prefetch` thread is loading
_recorders: list[list[str]] = []  # the open `session`s' keys, in order of first use
_lock = threading.Lock()
stats = {"hits": 0, "loads": 0, "misses": 0, "bypassed": 0, "stored": 0, "prefetched": 0}
"""Calls counted since the process started (or `clear_memory`): `hits` served from
memory, `loads` from a file, `misses` traced and exported (`stored` of them written),
`bypassed` on the ordinary path; and `prefetched`, programs a `session` loaded ahead."""


def enable_trace_cache(path: str | os.PathLike | None) -> Path | None:
    """Turn the cache on with its files in `path` (created when first written), or off
    with `None`; returns the folder."""
    global _dir
    _dir = None if path is None else Path(path)
    return _dir


def trace_cache_dir() -> Path | None:
    """The folder of the cache, `None` when it is off."""
    return _dir


def clear_memory() -> None:
    """Forget the programs loaded in this process (the files stay) and reset `stats`."""
    with _lock:
        _memory.clear()
        _pending.clear()
        for k in stats:
            stats[k] = 0


class _Unstable(Exception):
    """A value whose `repr` need not mean the same in another process."""


_PLAIN = (bool, int, float, complex, str, bytes, type(None))


def _stable(x) -> str:
    """`repr` of plain data, which means the same in every process; `_Unstable` else."""
    if isinstance(x, _PLAIN):
        return f"{type(x).__name__}:{x!r}"
    if isinstance(x, enum.Enum):
        return f"{_qualified(type(x))}.{x.name}"
    if isinstance(x, tuple | list):
        return f"{type(x).__name__}(" + ",".join(_stable(v) for v in x) + ")"
    if isinstance(x, dict):
        items = sorted((_stable(k), _stable(v)) for k, v in x.items())
        return "dict(" + ",".join(f"{k}={v}" for k, v in items) + ")"
    if isinstance(x, frozenset):
        return "frozenset(" + ",".join(sorted(_stable(v) for v in x)) + ")"
    if isinstance(x, type):
        return f"class:{_qualified(x)}"
    if isinstance(x, np.dtype):
        return f"dtype:{x.str}"
    if type(x).__name__ == "_Missing" and type(x).__module__.startswith("equinox."):
        return "eqx-missing"  # Equinox's sentinel for a Module's absent wrapper fields
    if isinstance(x, types.FunctionType | types.BuiltinFunctionType):
        return f"function:{_named(x)}"
    raise _Unstable(type(x).__qualname__)


_VERSIONED = {"diffmesh", "jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy"}
"""The packages whose code the key covers: this one by its source digest, the others by
their versions (`_environment`)."""


def _named(fn) -> str:
    """A function by its import path, when that names it in every process: defined at
    the top level of a module of this package or of a dependency whose version is in the
    key (optimistix's `max_norm` in a minimiser, for one)."""
    module, name = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if not module or module.split(".")[0] not in _VERSIONED or "<" in name:
        raise _Unstable(f"function {name or fn!r}")
    found = sys.modules.get(module)
    for part in name.split("."):
        found = getattr(found, part, None)
    if found is not fn:
        raise _Unstable(f"function {module}.{name}")
    return f"{module}.{name}"


def _qualified(cls: type) -> str:
    """A class by its import path, when its code is in the key: a builtin, or a class of
    this package or of a dependency whose version is in the key. A class of the user's
    own (a density subclass in a script) could change between two runs with the same
    name, so its calls are not cached."""
    name = f"{cls.__module__}.{cls.__qualname__}"
    top = cls.__module__.split(".")[0]
    if "<locals>" in name or (top != "builtins" and top not in _VERSIONED):
        raise _Unstable(name)
    return name


def _structure(treedef) -> str:
    """The pytree structure with every node's type and static data."""
    data = treedef.node_data()
    if data is None:
        return "*"
    cls, aux = data
    children = ",".join(_structure(c) for c in treedef.children())
    return f"{_qualified(cls)}[{_stable(aux)}]({children})"


def _aval(leaf, device) -> str:
    if isinstance(leaf, jax.core.Tracer):
        raise _Unstable("a tracer: the call is inside a transformation")
    if isinstance(leaf, jax.Array):
        sharding = leaf.sharding
        if not isinstance(sharding, jax.sharding.SingleDeviceSharding) or (
            sharding.device_set != {device}
        ):
            raise _Unstable("an array placed on other devices")
    aval = jax.typeof(leaf)
    return f"{aval.dtype.name}{list(aval.shape)}{'w' if aval.weak_type else ''}"


@functools.cache
def _source_digest() -> str:
    """A digest of every module of the package (its code defines every program)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


@functools.cache
def _environment() -> str:
    """What else decides a traced program: the versions and the backend."""
    versions = []
    for dist in ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy"):
        try:
            versions.append(f"{dist}={importlib.metadata.version(dist)}")
        except importlib.metadata.PackageNotFoundError:
            versions.append(f"{dist}=none")
    device = jax.devices()[0]
    parts = [
        f"format={_FORMAT}",
        f"python={sys.version}",
        *versions,
        f"platform={device.platform}",
        f"platform_version={device.client.platform_version}",
        f"device_kind={device.device_kind}",
        f"devices={jax.device_count()}/{jax.local_device_count()}/{jax.process_count()}",
    ]
    return "\n".join(parts)


def _trace_config() -> str:
    """JAX's trace-affecting configuration (what its own jit cache keys on)."""
    from jax._src import config

    parts = []
    for value in config.trace_context():
        if type(value).__name__ == "AxisEnv":
            # the axis environment of a vmap or shard_map: empty outside them
            if any(getattr(value, s, None) for s in value.__slots__ if s != "__weakref__"):
                raise _Unstable("inside a named-axis transformation")
            parts.append("axis-env:empty")
        else:
            parts.append(_stable(value))
    return ",".join(parts)


def call_key(name: str, args: tuple) -> tuple[str, list, object] | None:
    """`(key, dynamic leaves, (dynamic treedef, static part))` for a call of the function
    `name` with `args`, or `None` when the call is not cacheable."""
    dynamic, static = eqx.partition(args, eqx.is_array)
    leaves, dyndef = jax.tree.flatten(dynamic)
    static_leaves, static_def = jax.tree.flatten(static)
    device = jax.devices()[0]
    try:
        text = "\n".join(
            [
                f"function={name}",
                f"source={_source_digest()}",
                _environment(),
                f"config={_trace_config()}",
                f"dynamic={_structure(dyndef)}",
                f"static={_structure(static_def)}",
                "static_leaves=" + ",".join(_stable(v) for v in static_leaves),
                "avals=" + ",".join(_aval(v, device) for v in leaves),
            ]
        )
    except _Unstable:
        return None
    return hashlib.sha256(text.encode()).hexdigest(), leaves, (dyndef, static)


class _Pickler(pickle.Pickler):
    # Equinox's sentinel must come back as the same object (its unflatten tests `is`)
    def persistent_id(self, obj):
        if type(obj).__name__ == "_Missing" and type(obj).__module__.startswith("equinox."):
            return "eqx-missing"
        return None


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        if pid == "eqx-missing":
            from equinox._module._flatten import MISSING

            return MISSING
        raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")


def _dumps(obj) -> bytes:
    import io

    with io.BytesIO() as f:
        _Pickler(f, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
        return f.getvalue()


def _loads(data: bytes):
    import io

    return _Unpickler(io.BytesIO(data)).load()


def _load(path: Path):
    """`(jitted program, output treedef, compiled program)` from the file at `path`."""
    key, payload, out_def = _loads(path.read_bytes())
    if key != path.name[: -len(_SUFFIX)]:
        raise ValueError("the file's key is not its name")
    return _compiled(jax.export.deserialize(bytearray(payload)), out_def)


def _compiled(exported, out_def):
    """The exported program compiled ahead of time for its argument shapes: the same
    program (and so the same entry of JAX's cache) whether it was just traced or loaded,
    and whatever the placement of the arrays it is then called with. A `jax.jit` call
    with the arrays would lower it again for their placements (committed or not), and
    compile it once more: measured 0.33 s for the default job's loop, against 0.03 s
    through the compiled program."""
    run = jax.jit(exported.call)
    return run, out_def, run.lower(*exported.in_avals).compile()


def _export(fn: Callable, parts, leaves):
    """Trace and lower `fn` as a function of the dynamic leaves: `(exported, output
    treedef)`; the output must be arrays only."""
    dyndef, static = parts
    box = []

    def flat(*leaves):
        out = fn(*eqx.combine(jax.tree.unflatten(dyndef, leaves), static))
        out_leaves, out_def = jax.tree.flatten(out)
        if not all(eqx.is_array(v) for v in out_leaves):
            raise _Unstable("the output has non-array leaves")
        box.append(out_def)
        return out_leaves

    # `jax.export` refuses what it cannot serialise (host callbacks among them)
    return jax.export.export(jax.jit(flat))(*leaves), box[0]


def _store(key: str, exported, out_def) -> None:
    from .io import write_bytes_atomic

    data = _dumps((key, bytes(exported.serialize()), out_def))
    write_bytes_atomic(_dir / f"{key}{_SUFFIX}", data)
    stats["stored"] += 1
    _prune(_dir)


def _prune(folder: Path) -> None:
    files = []
    for p in folder.glob(f"*{_SUFFIX}"):
        try:
            st = p.stat()
        except OSError:
            continue
        files.append((st.st_mtime, st.st_size, p))
    total = sum(size for _, size, _ in files)
    for _, size, p in sorted(files, key=lambda t: t[0]):
        if total <= MAX_BYTES:
            break
        try:
            p.unlink()
        except OSError:
            pass
        total -= size


def _index_path(tag: str) -> Path:
    return _dir / "index" / f"{tag}.json"


def session_tag(text: str) -> str:
    """The index name of a run described by `text` (`run_experiment`: its resolved
    config), in this source and environment."""
    return hashlib.sha256(f"{_source_digest()}\n{_environment()}\n{text}".encode()).hexdigest()


def _prefetch(keys: list[str]) -> threading.Thread | None:
    with _lock:
        keys = [k for k in dict.fromkeys(keys) if k not in _memory and k not in _pending]
        events = {k: threading.Event() for k in keys}
        _pending.update(events)
    if not keys:
        return None

    def work():
        for k in keys:
            try:
                entry = _load(_dir / f"{k}{_SUFFIX}")
            except Exception:  # gone or stale: the call will trace it
                entry = None
            with _lock:
                if entry is not None and k not in _memory:
                    _memory[k] = entry
                    stats["prefetched"] += 1
                _pending.pop(k, None)
            events[k].set()

    thread = threading.Thread(target=work, name="diffmesh-prefetch", daemon=True)
    thread.start()
    return thread


@contextlib.contextmanager
def session(tag: str):
    """A run's use of the cache: on entry, a worker thread starts loading and compiling
    the programs that the last run with the same `tag` (`session_tag`) used, in their
    order; on a normal exit, the programs this run used become that list (written
    atomically to `index/<tag>.json`).

    Why: loading a program is mostly XLA's work outside the GIL, so on a second core it
    overlaps what the run does first on the host (the default job's 100 host Lloyd
    iterations: measured 0.48 s, with the loop's program loading for 0.7 s). A call whose
    program is on its way waits for it; a program the last run used and this one does
    not costs only the worker's time. Nothing happens while the cache is off.
    """
    if _dir is None:
        yield
        return
    try:
        keys = json.loads(_index_path(tag).read_text())["programs"]
        keys = [k for k in keys if isinstance(k, str) and len(k) == 64]
    except (OSError, ValueError, KeyError, TypeError):
        keys = []
    thread = _prefetch(keys)
    used: list[str] = []
    _recorders.append(used)
    try:
        yield
    finally:
        _recorders.remove(used)
        if thread is not None:
            thread.join()
    if used and used != keys:
        from .io import write_text_atomic

        try:
            write_text_atomic(_index_path(tag), json.dumps({"programs": used}) + "\n")
        except OSError:
            pass


def persistent_jit(fn: Callable) -> Callable:
    """`eqx.filter_jit(fn)`, whose traced programs also persist across processes while the
    cache is on (`enable_trace_cache`). Positional arguments only."""
    jitted = eqx.filter_jit(fn)
    name = f"{fn.__module__}.{fn.__qualname__}"

    @functools.wraps(fn)
    def call(*args):
        if _dir is None or jax.config.jax_disable_jit:
            return jitted(*args)
        found = call_key(name, args)
        if found is None:
            stats["bypassed"] += 1
            return jitted(*args)
        key, leaves, parts = found
        for used in _recorders:
            if key not in used:
                used.append(key)
        event = _pending.get(key)
        if event is not None:  # a `session`'s worker is loading it
            event.wait()
        entry = _memory.get(key)
        if entry is not None:
            stats["hits" if entry[0] is not None else "bypassed"] += 1
        else:
            path = _dir / f"{key}{_SUFFIX}"
            if path.is_file():
                try:
                    entry = _load(path)
                    stats["loads"] += 1
                except Exception:  # a truncated or stale file: trace again and replace it
                    entry = None
            if entry is None:
                try:
                    exported, out_def = _export(fn, parts, leaves)
                except Exception:  # not exportable: the ordinary path, every time
                    entry = (None, None, None)
                    stats["bypassed"] += 1
                else:
                    entry = _compiled(exported, out_def)
                    stats["misses"] += 1
                    try:
                        _store(key, exported, out_def)
                    except (OSError, ValueError, ImportError, pickle.PicklingError):
                        pass  # a cache that cannot write is a slower run, not a failed one
            with _lock:
                _memory[key] = entry
        run, out_def, compiled = entry
        if run is None:
            return jitted(*args)
        if compiled is not None:
            try:
                return jax.tree.unflatten(out_def, compiled(*leaves))
            except TypeError:  # arguments it was not compiled for: checked before it runs
                pass
        return jax.tree.unflatten(out_def, run(*leaves))

    call.jitted = jitted
    return call
