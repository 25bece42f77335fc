"""Benchmark: the wall time of `diffmesh run`, the README's default job (ODT on the unit
square, 2,000 vertices, figures on), as a user starts it: one process per run, cold (an
empty cache folder) and warm (the folder a first run filled).

Variants, alternated run by run so that they share the machine's load:

- `default`: the command as installed, with its caches (JAX's persistent compilation
  cache and the cache of traced programs, `diffmesh/_trace_cache.py`) in a fresh folder
  given through `DIFFMESH_JAX_CACHE`, so the user's own cache is neither used nor touched;
- `no trace cache`: the same with `DIFFMESH_TRACE_CACHE=off` (JAX's cache only, what the
  command did before the trace cache);
- `ml_dtypes DIR` (with `--alt-site DIR`): the default with DIR first on `PYTHONPATH`,
  for instance a folder holding ml_dtypes 0.7.0, whose import takes 0.7-0.8 s
  (pyproject.toml pins `ml_dtypes<0.7`);
- `--extra "LABEL=PATHS"` (repeatable): `python -m diffmesh` with PATHS first on
  `PYTHONPATH`, for instance a worktree of an older commit and the ml_dtypes folder: the
  code before a change, measured in the same run;
- `--env "LABEL=VAR=VALUE"` (repeatable): the default with one more environment
  variable, for instance `DIFFMESH_XLA_DEFAULTS=0` (without the compiler flag `import
  diffmesh` adds, `diffmesh/_compiler.py`).

Each run's `metrics.json` is read back: the final energy and smallest angle of every run
are recorded, so that a faster variant is seen to give the same mesh.

Run:  python benchmarks/bench_default_job.py --cold 3 --warm 8 --readme
      python benchmarks/bench_default_job.py --table     # re-render the README table
Writes benchmarks/results/default_job.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


# the shared helpers beside this script (`benchmarks/_readme.py`), also when a test
# loads the script by its path
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _readme import (  # noqa: E402
    env_flags,
    env_variants,
    extra_flags,
    first_on_path,
    measured_on,
    replace_section,
    run_meta,
    save,
)


ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "default_job.json"


def command() -> list[str]:
    """The installed console script beside this interpreter, else `python -m diffmesh`."""
    script = Path(sys.executable).with_name("diffmesh")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "diffmesh"]


def one_run(cmd: list[str], env: dict, out: Path) -> dict:
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [*cmd, "run", f"output_dir={out}", "-q"], env=env, capture_output=True, text=True
    )
    wall = time.perf_counter() - t0
    row = {"wall_s": round(wall, 3), "exit_code": proc.returncode}
    try:
        m = json.loads((out / "metrics.json").read_text())
        row.update(
            final_energy=m["final_energy"],
            min_angle_deg=m["min_angle_deg"],
            iterations=m["iterations"],
            compile_time_s=round(m["compile_time_s"], 3),
        )
    except (OSError, ValueError, KeyError):
        row["error"] = proc.stderr.strip().splitlines()[-1:] or ["no metrics.json"]
    return row


def variants(alt_site: str | None, extra=(), env=()) -> dict[str, tuple[list[str], dict]]:
    """`{label: (command, environment)}`."""
    base = dict(os.environ)
    for k in ("DIFFMESH_JAX_CACHE", "DIFFMESH_TRACE_CACHE", "JAX_COMPILATION_CACHE_DIR"):
        base.pop(k, None)
    cmd = command()
    out = {
        "default": (cmd, base),
        "no trace cache": (cmd, dict(base, DIFFMESH_TRACE_CACHE="off")),
    }

    if alt_site:
        out[f"ml_dtypes {_version_in(alt_site)} first on PYTHONPATH"] = (
            cmd,
            first_on_path(base, alt_site),
        )
    for item in extra:
        label, paths = item.split("=", 1)
        out[label] = ([sys.executable, "-m", "diffmesh"], first_on_path(base, paths))
    for label, extra_env in env_variants(env).items():
        out[label] = (cmd, dict(base, **extra_env))
    return out


def _version_in(site: str) -> str:
    """The ml_dtypes version a folder on `PYTHONPATH` would give (its dist-info)."""
    found = sorted(Path(site).glob("ml_dtypes-*.dist-info"))
    return found[0].name[len("ml_dtypes-") : -len(".dist-info")] if found else "(unknown)"


def measure(n_cold: int, n_warm: int, alt_site: str | None, extra=(), env=()) -> list[dict]:
    envs = variants(alt_site, extra, env)
    runs = {(name, mode): [] for name in envs for mode in ("cold", "warm")}
    with tempfile.TemporaryDirectory(prefix="bench-default-job-") as tmp:
        tmp = Path(tmp)
        # cold: every run with its own empty cache folder, the variants alternating
        for i in range(n_cold):
            for name, (cmd, env) in envs.items():
                cache = tmp / f"cold-{i}-{len(runs[(name, 'cold')])}-{abs(hash(name))}"
                e = dict(env, DIFFMESH_JAX_CACHE=str(cache))
                runs[(name, "cold")].append(one_run(cmd, e, tmp / "out"))
                shutil.rmtree(cache, ignore_errors=True)
        # warm: one folder per variant, filled by one run first (not counted)
        folders = {name: tmp / f"warm-{abs(hash(name))}" for name in envs}
        for name, (cmd, env) in envs.items():
            one_run(cmd, dict(env, DIFFMESH_JAX_CACHE=str(folders[name])), tmp / "out")
        for _ in range(n_warm):
            for name, (cmd, env) in envs.items():
                e = dict(env, DIFFMESH_JAX_CACHE=str(folders[name]))
                runs[(name, "warm")].append(one_run(cmd, e, tmp / "out"))
    rows = []
    for (name, mode), rs in runs.items():
        walls = [r["wall_s"] for r in rs if r["exit_code"] == 0]
        rows.append(
            dict(
                variant=name,
                mode=mode,
                runs=rs,
                ok=len(walls),
                median_s=round(statistics.median(walls), 2) if walls else None,
                min_s=min(walls, default=None),
                max_s=max(walls, default=None),
                final_energies=sorted({r["final_energy"] for r in rs if "final_energy" in r}),
                min_angles_deg=sorted({r["min_angle_deg"] for r in rs if "min_angle_deg" in r}),
            )
        )
    return rows


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for dist in ("jax", "jaxlib", "ml_dtypes", "numpy", "equinox", "hydra-core", "matplotlib"):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            out[dist] = None
    return out


def table(doc: dict) -> str:
    meta = doc["meta"]
    lines = [
        measured_on(meta)
        + f", with `python benchmarks/bench_default_job.py --cold {meta['cold']} --warm "
        f"{meta['warm']}"
        + (" --alt-site DIR" if meta.get("alt_site") else "")
        + extra_flags(meta)
        + env_flags(meta)
        + "`; one process per run, wall time from start to exit; median (min-max) of the "
        "runs. The `--extra` rows run `python -m diffmesh run` with their folders first on "
        "`PYTHONPATH`.",
        "",
        "| variant | cold (empty cache) | warm | final energy (all runs) | min angle |",
        "|---|---|---|---|---|",
    ]
    by = {(r["variant"], r["mode"]): r for r in doc["rows"]}
    for name in dict.fromkeys(r["variant"] for r in doc["rows"]):
        cells = []
        for mode in ("cold", "warm"):
            r = by.get((name, mode))
            if r is None or r["median_s"] is None:
                cells.append("failed")
            else:
                failed = len(r["runs"]) - r["ok"]
                note = f", {failed} failed" if failed else ""
                cells.append(
                    f"{r['median_s']:.2f} s ({r['min_s']:.2f}-{r['max_s']:.2f}, "
                    f"{r['ok']} runs{note})"
                )
        energies = sorted(
            {e for mode in ("cold", "warm") for e in by[(name, mode)]["final_energies"]}
        )
        angles = sorted(
            {a for mode in ("cold", "warm") for a in by[(name, mode)]["min_angles_deg"]}
        )
        e = ", ".join(f"{v:.10g}" for v in energies)
        a = ", ".join(f"{v:.2f}°" for v in angles)
        lines.append(f"| {name} | {cells[0]} | {cells[1]} | {e} | {a} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cold", type=int, default=3, help="cold runs per variant")
    ap.add_argument("--warm", type=int, default=8, help="warm runs per variant")
    ap.add_argument("--alt-site", help="a folder put first on PYTHONPATH for a third variant")
    ap.add_argument("--extra", action="append", default=[], help="LABEL=PATHS: another variant")
    ap.add_argument(
        "--env", action="append", default=[], help="LABEL=VAR=VALUE: the default, VAR=VALUE set"
    )
    ap.add_argument("--readme", action="store_true", help="write the README table too")
    ap.add_argument("--table", action="store_true", help="only re-render the README table")
    args = ap.parse_args()

    if args.table:
        replace_section("default_job", table(json.loads(RESULTS.read_text())))
        return
    rows = measure(args.cold, args.warm, args.alt_site, args.extra, args.env)
    meta = run_meta(
        python=platform.python_version(),
        command=" ".join(command()) + " run output_dir=... -q",
        cold=args.cold,
        warm=args.warm,
        alt_site=args.alt_site,
        extra=args.extra,
        env=args.env,
        versions=_versions(),
    )
    save(RESULTS, dict(meta=meta, rows=rows), "default_job", table, args.readme)


if __name__ == "__main__":
    main()
