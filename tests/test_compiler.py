"""The XLA CPU flag `import diffmesh` adds (diffmesh/_compiler.py): when, and when not. And
the suite's own compile level (tests/conftest.py): XLA makes users' programs at it, and
the loops give users' results."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import LEVEL_FLAG, LEVEL_VARIABLE, xla_flags_at_level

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


# test_methods' start and runs (their programs are shared), reported as JSON
_LOOPS = """
import json, numpy as np, diffmesh as dm

def run_loops():
    domain = dm.unit_square()
    mesh = dm.initial_mesh(domain, 300, kind="random", seed=3)
    out = {}
    for energy, method in (("odt", "odt-fixed-point"), ("cvt", "lbfgs")):
        s = dm.optimize(mesh, energy, method, domain=domain, max_steps=150, warm_start=0)
        out[energy] = dict(
            points=np.asarray(s.mesh.points).tolist(),
            triangles=np.asarray(s.mesh.triangles).tolist(),
            n_steps=int(s.n_steps),
            energy=float(s.history["energy"][int(s.n_steps)]),
            min_angle=float(dm.min_angle(s.mesh)),
        )
    return out

if __name__ == "__main__":
    print(json.dumps(run_loops()))
"""


def test_the_suites_compile_level_gives_users_results():
    """The suite compiles at LLVM optimisation level 0 (tests/conftest.py); users at
    XLA's default. The ODT fixed point and CVT L-BFGS from test_methods' start, run here
    and in a process at users' level (no level flag), end on the same triangles, the ODT
    points to round-off, the CVT run within its stopping tolerance (measured: 8e-16 in
    the ODT points; 143 against 144 L-BFGS steps, energies 7e-11 apart)."""
    flags = os.environ.get("XLA_FLAGS", "")
    run = subprocess.run(
        [sys.executable, "-c", _LOOPS],
        env=dict(os.environ, XLA_FLAGS=xla_flags_at_level(flags, None)),
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    theirs = json.loads(run.stdout.strip().splitlines()[-1])
    namespace = {"__name__": "loops"}
    exec(_LOOPS, namespace)
    ours = namespace["run_loops"]()
    for energy in ("odt", "cvt"):
        a, b = ours[energy], theirs[energy]
        assert a["triangles"] == b["triangles"], energy
        assert abs(a["n_steps"] - b["n_steps"]) <= 3, energy
        assert a["energy"] == pytest.approx(b["energy"], rel=1e-8), energy
        assert abs(a["min_angle"] - b["min_angle"]) <= 1e-4, energy
    gap = np.abs(np.asarray(ours["odt"]["points"]) - np.asarray(theirs["odt"]["points"]))
    assert gap.max() <= 1e-12
    # and this process compiled at a level of its own (tests/conftest.py's, or the user's
    # XLA_FLAGS'), unless the suite was asked to compile as users do
    if os.environ.get(LEVEL_VARIABLE, "0").strip().lower() != "default":
        assert any(f.startswith(f"--{LEVEL_FLAG}=") for f in flags.split())


def test_the_suites_level_compiles_users_programs():
    """XLA's HLO passes make the same program at the suite's level as at users' level 2:
    the optimised HLO of the CVT (default algorithm, clipped to the square) and ODT
    energies' value and gradient is the same text; only LLVM's machine code differs.
    (The level takes effect: this CVT program compiled in 1.5 s at level 0 and 3.9 s at
    level 2, measured.)"""
    domain = dm.unit_square()
    mesh = dm.initial_mesh(domain, 300, kind="random", seed=3)
    for energy in (dm.CVTEnergy(domain=domain), dm.ODTEnergy()):
        lowered = jax.jit(jax.value_and_grad(energy)).lower(mesh.points, mesh)
        ours = lowered.compile().as_text()
        users = lowered.compile(compiler_options={LEVEL_FLAG: 2}).as_text()
        assert ours.count("\n") > 100  # a whole program, not an empty text
        assert ours == users, type(energy).__name__
