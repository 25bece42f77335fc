"""The XLA CPU compiler setting diffmesh makes at import: the elemental fusion emitter.

XLA's CPU backend compiles every fusion of a program to its own LLVM module. Since jaxlib
0.5 it can emit them through its MLIR fusion emitters (the default in recent jaxlib) or
through the older elemental emitter (`--xla_cpu_use_fusion_emitters=false`). diffmesh's
programs are hundreds of small elementwise fusions over per-triangle arrays (the fan
clip, the flip predicates, the fused ODT kernel), and for them the elemental emitter
compiles faster for the same speed per iteration: the loop of each of the four methods
compiled in 36-45 % less time at 300 vertices and 17-27 % less at 10^5 (3.9-6.0 s
against 4.7-8.3 s), and the test suite's cold run took 796 s against 1,125 s in the
same run (jaxlib 0.10.2 on this project's 2-core machine; benchmarks/README.md,
"Compiling with the elemental fusion emitter" and "The test suite's wall time").
Results agree to round-off (the fixed-point loops bit for bit).

XLA reads `XLA_FLAGS` once, when JAX creates its first backend, so the flag is added to
the environment at `import diffmesh`, before any array exists, and only:

- where `DIFFMESH_XLA_DEFAULTS` is not `0`/`off`/`false`/`no` (the opt-out);
- where `XLA_FLAGS` does not already name `xla_cpu_use_fusion_emitters` (the user's, or
  a parent diffmesh process's, choice stands);
- where no JAX backend exists yet (afterwards the flag would change nothing);
- with jaxlib 0.5 or newer (older ones abort on a flag they do not know; the flag's name
  is in the binaries of jaxlib 0.5.3, 0.6.2, 0.7.2, 0.8.3, 0.9.2 and 0.10.2).

It is a CPU flag: GPU and TPU compilation is unchanged. Child processes inherit it with
the environment. `xla_defaults()` says what was done and why.
"""

from __future__ import annotations

import os


FLAG_NAME = "xla_cpu_use_fusion_emitters"
FUSION_EMITTER_FLAG = f"--{FLAG_NAME}=false"
OPT_OUT_VARIABLE = "DIFFMESH_XLA_DEFAULTS"
_FIRST_JAXLIB = (0, 5)

_status: dict | None = None


def _jaxlib_version() -> tuple[int, ...] | None:
    try:
        from jaxlib import version as jaxlib_version
    except ImportError:
        return None
    parts = []
    for p in jaxlib_version.__version__.split(".")[:2]:
        digits = "".join(c for c in p if c.isdigit())
        if not digits:
            return None
        parts.append(int(digits))
    return tuple(parts)


def _backends_initialised() -> bool | None:
    """Whether JAX has created a backend; `None` where this JAX cannot say (the function
    is private to JAX), and then XLA_FLAGS is left alone."""
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):
        return None


def opted_out(environ) -> bool:
    """Whether `environ` sets `OPT_OUT_VARIABLE` to `0`, `off`, `false` or `no` (any case,
    spaces around allowed)."""
    return environ.get(OPT_OUT_VARIABLE, "").strip().lower() in ("0", "off", "false", "no")


def apply_xla_defaults(environ=None) -> dict:
    """Add `FUSION_EMITTER_FLAG` to `XLA_FLAGS` where it is safe and useful (see the module
    docstring); called once by `import diffmesh`.

    **Arguments:**

    - `environ`: the environment to read and change (default `os.environ`).

    **Returns:** `{"flag", "applied", "reason"}`: `applied` is whether this call added the
    flag; `reason` one of `"added"`, `"opted out"`, `"already in XLA_FLAGS"`, `"backend
    already initialised"`, `"cannot tell whether a backend exists"`, `"jaxlib too old"`.
    """
    global _status
    environ = os.environ if environ is None else environ

    def done(applied: bool, reason: str) -> dict:
        return dict(flag=FUSION_EMITTER_FLAG, applied=applied, reason=reason)

    flags = environ.get("XLA_FLAGS", "")
    if opted_out(environ):
        status = done(False, "opted out")
    elif FLAG_NAME in flags:
        status = done(False, "already in XLA_FLAGS")
    elif (initialised := _backends_initialised()) is None:
        status = done(False, "cannot tell whether a backend exists")
    elif initialised:
        status = done(False, "backend already initialised")
    elif (_jaxlib_version() or (0, 0)) < _FIRST_JAXLIB:
        status = done(False, "jaxlib too old")
    else:
        environ["XLA_FLAGS"] = f"{flags} {FUSION_EMITTER_FLAG}".strip()
        status = done(True, "added")
    if environ is os.environ:
        _status = status
    return status


def xla_defaults() -> dict:
    """What `import diffmesh` did to `XLA_FLAGS` (`apply_xla_defaults`'s answer), with
    the `XLA_FLAGS` in force now."""
    status = dict(_status) if _status is not None else dict(flag=FUSION_EMITTER_FLAG)
    status["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    return status
