"""The XLA CPU flag `import diffmesh` adds (diffmesh/_compiler.py): when, and when not."""

import json
import os
import subprocess
import sys

import jax

import diffmesh as dm
from diffmesh import _compiler


FLAG = _compiler.FUSION_EMITTER_FLAG
PROBE = (
    "import json, os, diffmesh as dm, jax.numpy as jnp; jnp.ones(2).block_until_ready(); "
    "print(json.dumps([dm.xla_defaults(), os.environ.get('XLA_FLAGS', '')]))"
)


def _fresh_import(**env) -> tuple[dict, str]:
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "DIFFMESH_XLA_DEFAULTS")}
    out = subprocess.run(
        [sys.executable, "-c", PROBE],
        env={**base, **env},
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    status, flags = json.loads(out.strip().splitlines()[-1])
    return status, flags


def test_a_fresh_process_gets_the_flag():
    # one real process for what `import diffmesh` does before any backend exists
    status, flags = _fresh_import()
    assert status["applied"] and status["reason"] == "added"
    assert flags.split() == [FLAG]


def test_the_users_flags_and_opt_out_are_respected(monkeypatch):
    monkeypatch.setattr(_compiler, "_backends_initialised", lambda: False)
    for off in ("0", "off", "False", " no "):
        env = {"DIFFMESH_XLA_DEFAULTS": off}
        assert _compiler.apply_xla_defaults(env)["reason"] == "opted out"
        assert "XLA_FLAGS" not in env
    # the user's own flags are kept, and their own choice of this flag wins
    env = {"XLA_FLAGS": "--xla_cpu_enable_fast_math=false", "DIFFMESH_XLA_DEFAULTS": "1"}
    assert _compiler.apply_xla_defaults(env)["applied"]
    assert env["XLA_FLAGS"].split() == ["--xla_cpu_enable_fast_math=false", FLAG]
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    assert _compiler.apply_xla_defaults(env)["reason"] == "already in XLA_FLAGS"
    assert env == {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}


def test_this_process_runs_with_the_flag():
    # the suite runs what users run: the flag is in force in every worker (set at this
    # worker's import of diffmesh, or inherited from the controller's)
    if _compiler.opted_out(os.environ):
        assert FLAG not in dm.xla_defaults()["xla_flags"]
    else:
        assert _compiler.FLAG_NAME in dm.xla_defaults()["xla_flags"]


def test_no_flag_once_a_backend_exists_or_for_an_old_jaxlib(monkeypatch):
    jax.devices()  # a backend now exists: XLA has read its flags
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    status = _compiler.apply_xla_defaults(env)
    assert status == dict(flag=FLAG, applied=False, reason="backend already initialised")
    assert env == {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}

    monkeypatch.setattr(_compiler, "_backends_initialised", lambda: None)
    env = {}
    assert _compiler.apply_xla_defaults(env)["reason"] == "cannot tell whether a backend exists"
    assert env == {}

    monkeypatch.setattr(_compiler, "_backends_initialised", lambda: False)
    monkeypatch.setattr(_compiler, "_jaxlib_version", lambda: (0, 4))
    env = {}
    assert _compiler.apply_xla_defaults(env)["reason"] == "jaxlib too old"
    assert env == {}
    monkeypatch.setattr(_compiler, "_jaxlib_version", lambda: (0, 5))
    assert _compiler.apply_xla_defaults(env)["applied"]
    assert env == {"XLA_FLAGS": FLAG}
    # a dict environment is not the process's: what `import diffmesh` did is unchanged
    assert dm.xla_defaults()["reason"] != "jaxlib too old"
