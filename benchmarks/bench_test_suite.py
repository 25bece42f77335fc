"""Benchmark: the wall time of the README's test command (`python -m pytest`), with an
empty persistent compilation cache and then with the cache that run filled.

The suite keeps JAX's persistent compilation cache (tests/conftest.py,
`DIFFMESH_TEST_JAX_CACHE`). A clean machine starts empty (the cold figure, what a fresh CI
clone pays); a developer's second run, or a CI machine that keeps `~/.cache`, starts warm.
Both runs use a fresh folder given through `DIFFMESH_TEST_JAX_CACHE`, so the user's own
cache is neither used nor touched. Every run is one `pytest` process with its xdist
workers (`-n auto`, as in pyproject.toml); the pass/fail counts are recorded, and a run
with failures is reported as such, not dropped.

`--env "LABEL=VAR=VALUE"` (repeatable) also runs this code with one more environment
variable, for instance `DIFFMESH_XLA_DEFAULTS=0` (without the compiler flag `import
diffmesh` adds), each variant with its own cache folder, the runs alternating.

Run:  python benchmarks/bench_test_suite.py --readme      # cold + warm, ~20 min here
      python benchmarks/bench_test_suite.py --env "MLIR emitters=DIFFMESH_XLA_DEFAULTS=0" --readme
      python benchmarks/bench_test_suite.py --table       # re-render the README table
Writes benchmarks/results/test_suite.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path


# the shared helpers beside this script (`benchmarks/_readme.py`), also when a test
# loads the script by its path
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _readme import env_variants  # noqa: E402


ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "test_suite.json"
# runs pytest as its child and prints the peak resident set of its largest descendant
# (the controller or an xdist worker; Linux's RUSAGE_CHILDREN ru_maxrss, in KiB)
WRAP = (
    "import resource, subprocess, sys; "
    "rc = subprocess.run(sys.argv[1:]).returncode; "
    "print('PEAK_RSS_KIB', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, "
    "file=sys.stderr); sys.exit(rc)"
)
SUMMARY = re.compile(r"^(?:=+ )?(.*\d+ (?:passed|failed|error).*) in ([0-9.]+)s")


def run_suite(cache: str, extra: list[str], extra_env=None) -> dict:
    env = dict(os.environ, **(extra_env or {}), DIFFMESH_TEST_JAX_CACHE=cache)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            WRAP,
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            *extra,
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    lines = [ln for ln in proc.stdout.splitlines() if SUMMARY.match(ln)]
    summary = SUMMARY.match(lines[-1]).group(1) if lines else "no summary line"
    peak = re.findall(r"^PEAK_RSS_KIB (\d+)$", proc.stderr, re.M)
    counts = {k: int(v) for v, k in re.findall(r"(\d+) (passed|failed|error|deselected)", summary)}
    return {
        "wall_s": round(wall, 1),
        "exit_code": proc.returncode,
        "summary": summary,
        **counts,
        "failures": [ln for ln in proc.stdout.splitlines() if ln.startswith(("FAILED", "ERROR"))],
        "cache_files": sum(1 for _ in Path(cache).iterdir()) if Path(cache).is_dir() else 0,
        "peak_rss_mib": round(int(peak[-1]) / 1024) if peak else None,
        # what the run's processes started with (`import diffmesh` may add its flag)
        "xla_flags": env.get("XLA_FLAGS", ""),
        "diffmesh_xla_defaults": env.get("DIFFMESH_XLA_DEFAULTS", "on"),
    }


def table(doc: dict) -> str:
    # files before 2026-12-23 evening have one variant and no `variant` key
    variants = any("variant" in r for r in doc["runs"])
    rows = [
        ("| variant " if variants else "")
        + "| cache | wall (s) | passed | failed | exit code | cache files after "
        "| peak RSS of one process (MiB) |",
        ("|---" if variants else "") + "|---|---|---|---|---|---|---|",
    ]
    for r in doc["runs"]:
        rows.append(
            (f"| {r.get('variant', 'this commit')} " if variants else "")
            + f"| {r['cache']} | {r['wall_s']:.0f} | {r.get('passed', 0)} | {r.get('failed', 0)} "
            f"| {r['exit_code']} | {r['cache_files']} | {r.get('peak_rss_mib') or '-'} |"
        )
    head = (
        f"`python -m pytest` at commit {doc['commit']}, {doc['date']}, on {doc['machine']} "
        f"({doc['cpus']} CPUs, xdist `-n auto`); one run each (a full run takes minutes)."
        + "".join(
            f" Variant `{label}`: `{var}={value}` set."
            for label, extra_env in env_variants(doc.get("env") or ()).items()
            for var, value in extra_env.items()
        )
        + (
            " The variants' runs alternate: every cold run, then every warm one."
            if variants
            else ""
        )
    )
    return head + "\n\n" + "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--readme", action="store_true", help="also update benchmarks/README.md")
    ap.add_argument("--table", action="store_true", help="only re-render the README table")
    ap.add_argument(
        "--env",
        action="append",
        default=[],
        help="LABEL=VAR=VALUE: also run this code with VAR=VALUE set (its own cache)",
    )
    ap.add_argument("pytest_args", nargs="*", help="extra pytest arguments (after --)")
    args = ap.parse_args()
    if args.table:
        from _readme import replace_section

        replace_section("test-suite", table(json.loads(RESULTS.read_text())))
        return
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    variants = {"this commit": {}, **env_variants(args.env)}
    runs = []
    with tempfile.TemporaryDirectory(prefix="diffmesh-test-cache-") as tmp:
        caches = {name: os.path.join(tmp, f"cache-{i}") for i, name in enumerate(variants)}
        for label in ("empty", "warm (filled by the run above)"):
            for name, extra_env in variants.items():
                r = run_suite(caches[name], args.pytest_args, extra_env)
                runs.append({**({"variant": name} if args.env else {}), "cache": label, **r})
                print(json.dumps(runs[-1]), flush=True)
    doc = {
        "commit": commit,
        "date": time.strftime("%Y-%m-%d"),
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "pytest_args": args.pytest_args,
        "env": args.env,
        "runs": runs,
    }
    from diffmesh.io import write_text_atomic

    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(RESULTS, json.dumps(doc, indent=2) + "\n")
    print(table(doc))
    if args.readme:
        from _readme import replace_section  # benchmarks/ is the script's folder on sys.path

        replace_section("test-suite", table(doc))


if __name__ == "__main__":
    main()
