"""Benchmark: XLA's compile time of the default job's loop (ODT fixed point, 2,000
vertices, the unit square), with the boundary placement (`Problem.trace`, the default)
and without it (`boundary="fixed"`), with JAX's persistent cache off; each in a fresh
process, alternating, so that nothing is reused between them.

Why: the placement (`Optimizer._place_boundary`) holds a second copy of the flips, the
feasibility limit and the energy in the loop's body; this measures what that copy costs
the cold start of `diffmesh run`.

Run:  python benchmarks/bench_loop_compile.py --repeats 3
Writes benchmarks/results/loop_compile.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "loop_compile.json"

CHILD = r"""
import dataclasses, json, sys, time
import jax, numpy as np
from diffmesh import _run, _solve
from diffmesh._config import load_config
jax.config.update("jax_enable_compilation_cache", False)
cfg = load_config(None, [])
mesh, kw = _run.build_start(cfg)
boundary = None if sys.argv[1] == "default" else sys.argv[1]
opts = dataclasses.replace(kw["options"], boundary=boundary, warm_start=0)
opt = _solve.make_optimizer(mesh, "odt", None, rho=kw["rho"], u=kw["u"], domain=kw["domain"], options=opts)
carry = _solve._jit_init(opt, mesh, _solve._host_evaluation(opt, mesh), _solve._host_targets(opt, mesh))
t0 = time.perf_counter()
lowered = _solve._jit_run.jitted.lower(opt, carry, np.int32(1))
t1 = time.perf_counter()
lowered.compile()
t2 = time.perf_counter()
print(json.dumps(dict(trace=bool(opt.problem.trace), lower_s=t1 - t0, compile_s=t2 - t1)))
"""


def table(doc: dict) -> str:
    meta = doc["meta"]
    lines = [
        f"Measured {meta['date']} on {meta['machine']} ({meta['cpus']} CPUs), commit "
        f"`{meta['commit']}`, `python benchmarks/bench_loop_compile.py --repeats "
        f"{meta['repeats']}`; median of the runs (all runs in the file).",
        "",
        "| boundary | `Problem.trace` | lower (s) | XLA compile (s) |",
        "|---|---|---|---|",
    ]
    for r in doc["rows"]:
        name = "default (trace)" if r["boundary"] == "default" else f'`"{r["boundary"]}"`'
        lines.append(
            f"| {name} | {r['trace']} | {r['median_lower_s']:.2f} | {r['median_compile_s']:.2f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--readme", action="store_true", help="write the README table too")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).parent))
    from _readme import run_meta, save

    runs = {"default": [], "fixed": []}
    for _ in range(args.repeats):
        for name in runs:
            out = subprocess.run(
                [sys.executable, "-c", CHILD, name], capture_output=True, text=True, check=True
            )
            runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
    rows = [
        dict(
            boundary=name,
            trace=rs[0]["trace"],
            runs=rs,
            median_lower_s=round(statistics.median(r["lower_s"] for r in rs), 3),
            median_compile_s=round(statistics.median(r["compile_s"] for r in rs), 3),
        )
        for name, rs in runs.items()
    ]
    save(
        RESULTS,
        dict(meta=run_meta(repeats=args.repeats), rows=rows),
        "loop_compile",
        table,
        args.readme,
    )


if __name__ == "__main__":
    main()
