"""Benchmark: per-iteration time of the first and the later ODT fixed-point iterations at
N = 1e5, timed one iteration per compiled call (`chunk=1`, so each time includes one
host round trip), for the code in whatever `diffmesh` is imported (run it with
`PYTHONPATH=<old checkout>` from outside the repository to time an older commit).

Run:  python benchmarks/bench_first_iterations.py --out FILE.json   (appends one row)
      python benchmarks/bench_first_iterations.py --out FILE.json --table   (README table)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time

import numpy as np


def table(doc: dict) -> str:
    """The README table of a results file ("first_iterations" markers): one line per
    commit, in the order first run, the first labelled before and the second after."""
    commits = list(dict.fromkeys(r["commit"] for r in doc["rows"]))
    labels = dict(zip(commits, ("before", "after"), strict=False))
    runs = max(sum(r["commit"] == c for r in doc["rows"]) for c in commits)
    lines = [
        f"| code | iterations 2–20, median ms ({runs} runs) | iterations 2–20, mean ms | "
        "later iterations, median ms |",
        "|---|---|---|---|",
    ]
    for c in commits:
        rows = [r for r in doc["rows"] if r["commit"] == c]

        def col(key, rows=rows):
            return ", ".join(f"{r[key]:.1f}" for r in rows)

        lines.append(
            f"| {labels.get(c, c)} ({c}) | {col('iterations_2_to_20_median_ms')} | "
            f"{col('iterations_2_to_20_mean_ms')} | {col('later_median_ms')} |"
        )
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--out", required=True)
    ap.add_argument("--table", action="store_true", help="only rewrite the README table")
    args = ap.parse_args()
    if args.table:
        from _readme import replace_section

        with open(args.out) as fh:
            return replace_section("first_iterations", table(json.load(fh)))
    import diffmesh as dm

    m = dm.initial_mesh(dm.unit_square(), args.n, seed=0)
    stamps = []
    sol = dm.optimize(
        m,
        "odt",
        "odt-fixed-point",
        max_steps=args.steps,
        chunk=1,
        progress=lambda k, e: stamps.append(time.perf_counter()),
    )
    ms = np.diff(stamps) * 1e3  # ms[i]: iteration i + 2 (the first call compiles)
    root = os.path.dirname(os.path.dirname(dm.__file__))
    commit = subprocess.run(
        ["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    row = dict(
        code=root,
        commit=commit,
        n=args.n,
        iterations_2_to_20_median_ms=float(np.median(ms[:19])),
        iterations_2_to_20_mean_ms=float(np.mean(ms[:19])),
        later_median_ms=float(np.median(ms[19:])),
        final_energy=float(sol.history["energy"][-1]),
    )
    rows = []
    if os.path.exists(args.out):
        with open(args.out) as fh:
            rows = json.load(fh)["rows"]
    rows.append(row)
    # written here, not by diffmesh.io: older commits lack write_text_atomic
    tmp = args.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(dict(rows=rows), fh, indent=1)
    os.replace(tmp, args.out)
    print(json.dumps(row))


if __name__ == "__main__":
    main()
