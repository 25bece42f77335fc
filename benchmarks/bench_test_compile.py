"""Benchmark: where the test suite's cold run spends its time, per test module: XLA's
compile time, the number of programs compiled, tracing and lowering, and the tests' own
wall time, with an empty persistent compilation cache.

One run of the README's test command (`python -m pytest`, its xdist workers) with a
fresh cache folder (`DIFFMESH_TEST_JAX_CACHE`) and the plugin `_compile_profile.py`,
which adds JAX's compile events (`jax.monitoring`) to the test that is running. A
program compiled once and read back from the persistent cache by a later test counts
as a cache hit, not a compile; its read time is in the compile seconds (small).
Worker-seconds add over the workers: the wall time of the run is about their sum over
the worker count.

Run:  python benchmarks/bench_test_compile.py --readme     # ~22 min here
      python benchmarks/bench_test_compile.py --table      # re-render the README table
Writes benchmarks/results/test_compile.json.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path


# the shared helpers beside this script (`benchmarks/_readme.py`), also when a test
# loads the script by its path
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _readme import first_on_path, replace_section, run_meta, save  # noqa: E402


ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "test_compile.json"
SUMMARY = re.compile(r"^(?:=+ )?(.*\d+ (?:passed|failed|error).*) in ([0-9.]+)s")
COMPILE = "/jax/core/compile/backend_compile_duration"
TRACE = "/jax/core/compile/jaxpr_trace_duration"
LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
HITS = "/jax/compilation_cache/cache_hits:n"
TOP = 12


def _row(name: str, counters: list[collections.Counter]) -> dict:
    total = collections.Counter()
    for c in counters:
        total.update(c)
    return dict(
        name=name,
        tests=len(counters),
        compile_s=round(total[COMPILE + ":s"], 1),
        compiled=int(total[COMPILE + ":n"] - total[HITS]),
        cache_hits=int(total[HITS]),
        trace_s=round(total[TRACE + ":s"], 1),
        lower_s=round(total[LOWER + ":s"], 1),
        wall_s=round(total["wall:s"], 1),
    )


def measure(extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = first_on_path(
            dict(
                os.environ,
                DIFFMESH_TEST_JAX_CACHE=os.path.join(tmp, "cache"),
                COMPILE_PROFILE_OUT=os.path.join(tmp, "profile"),
            ),
            str(ROOT / "benchmarks"),
        )
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"]
        t0 = time.perf_counter()
        proc = subprocess.run(
            [*cmd, "-p", "_compile_profile", *extra],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t0
        per_test: dict[str, collections.Counter] = {}
        programs: collections.Counter = collections.Counter()
        for f in sorted(Path(tmp, "profile").glob("*.json")):
            doc = json.loads(f.read_text())
            for test, c in doc["tests"].items():
                per_test.setdefault(test, collections.Counter()).update(c)
            programs.update(doc["programs"])
    lines = [ln for ln in proc.stdout.splitlines() if SUMMARY.match(ln)]
    modules = collections.defaultdict(list)
    for test, c in per_test.items():
        modules[test.split("::")[0]].append(c)
    by_module = sorted((_row(m, cs) for m, cs in modules.items()), key=lambda r: -r["compile_s"])
    tests = sorted(
        (_row(t, [c]) for t, c in per_test.items() if "::" in t), key=lambda r: -r["compile_s"]
    )
    return dict(
        wall_s=round(wall, 1),
        exit_code=proc.returncode,
        summary=SUMMARY.match(lines[-1]).group(1) if lines else "no summary line",
        total=_row("all", list(per_test.values())),
        modules=by_module,
        top_tests=tests[:TOP],
        programs=_programs(programs),
    )


def _programs(programs: collections.Counter) -> list[dict]:
    """Compile seconds and compilations (persistent-cache reads included) per program
    name, longest first."""
    names = {k.rsplit(":", 1)[0] for k in programs}
    rows = [
        dict(name=n, compile_s=round(programs[n + ":s"], 1), compiles=int(programs[n + ":n"]))
        for n in names
    ]
    return sorted(rows, key=lambda r: -r["compile_s"])[:TOP]


def table(doc: dict) -> str:
    meta, run = doc["meta"], doc["run"]
    tot = run["total"]
    head = (
        f"Measured {meta['date']} on {meta['machine']} ({meta['cpus']} CPUs), commit "
        f"`{meta['commit']}`, `python benchmarks/bench_test_compile.py`: one cold run "
        f"({run['summary']}, {run['wall_s']:.0f} s wall). Seconds are worker-seconds, "
        f"summed over the xdist workers: {tot['compile_s']:.0f} s of XLA compile for "
        f"{tot['compiled']:,} programs ({tot['cache_hits']:,} more read back from the "
        f"cache), {tot['trace_s'] + tot['lower_s']:.0f} s of tracing and lowering, in "
        f"{tot['wall_s']:.0f} s of tests."
    )
    lines = [
        head,
        "",
        "| module | tests | compile (s) | programs | trace + lower (s) | tests' wall (s) |",
        "|---|---|---|---|---|---|",
    ]
    for r in run["modules"][:TOP]:
        lines.append(
            f"| `{r['name'].removeprefix('tests/')}` | {r['tests']} | {r['compile_s']:.0f} "
            f"| {r['compiled']:,} | {r['trace_s'] + r['lower_s']:.0f} | {r['wall_s']:.0f} |"
        )
    rest = run["modules"][TOP:]
    if rest:
        lines.append(
            f"| {len(rest)} other modules | {sum(r['tests'] for r in rest)} "
            f"| {sum(r['compile_s'] for r in rest):.0f} | {sum(r['compiled'] for r in rest):,} "
            f"| {sum(r['trace_s'] + r['lower_s'] for r in rest):.0f} "
            f"| {sum(r['wall_s'] for r in rest):.0f} |"
        )
    if "programs" in run:
        lines += [
            "",
            "The programs that compile longest, by name (compilations count the "
            "persistent-cache reads):",
            "",
            "| program | compile (s) | compilations |",
            "|---|---|---|",
        ]
        for r in run["programs"]:
            lines.append(f"| `{r['name']}` | {r['compile_s']:.0f} | {r['compiles']:,} |")
    lines += ["", "The tests that compile longest:", "", "| test | compile (s) | programs |"]
    lines.append("|---|---|---|")
    for r in run["top_tests"]:
        lines.append(
            f"| `{r['name'].removeprefix('tests/')}` | {r['compile_s']:.1f} | {r['compiled']} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", action="store_true", help="write the README table too")
    ap.add_argument("--table", action="store_true", help="only re-render the saved table")
    ap.add_argument("pytest_args", nargs="*", help="extra pytest arguments")
    args = ap.parse_args()

    if args.table:
        doc = json.loads(RESULTS.read_text())
        print(table(doc))
        replace_section("test_compile", table(doc))
        return
    run = measure(args.pytest_args)
    save(
        RESULTS,
        dict(meta=run_meta(pytest_args=args.pytest_args), run=run),
        "test_compile",
        table,
        args.readme,
    )


if __name__ == "__main__":
    main()
