"""Benchmark: XLA's compile time of the default job's loop (ODT fixed point, 2,000
vertices, the unit square), with the boundary placement (`Problem.trace`, the default)
and without it (`boundary="fixed"`), with JAX's persistent cache off; each in a fresh
process, alternating, so that nothing is reused between them.

Why: the placement (`Problem.trace`) used to hold a second copy of the flips, the
feasibility limit and the energy in the loop's body (`Optimizer._place_boundary`, until
2026-12-22); it now runs in the method's own search (`Placement`, `FixedPoint.placed_step`),
and this measures what the placement still costs the cold start of `diffmesh run`.

`--extra "LABEL=PATH"` (repeatable) adds the default boundary with PATH first on
`PYTHONPATH` (a worktree of an older commit), measured in the same alternation.

Run:  python benchmarks/bench_loop_compile.py --repeats 3 [--extra "before=/tmp/wt"]
Writes benchmarks/results/loop_compile.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path


# the shared helpers beside this script (`benchmarks/_readme.py`), also when a test
# loads the script by its path
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _readme import extra_flags, first_on_path, measured_on, run_meta, save  # noqa: E402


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
boundary = None if sys.argv[1] in ("default", "extra") else sys.argv[1]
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
        measured_on(meta)
        + f", `python benchmarks/bench_loop_compile.py --repeats {meta['repeats']}"
        + extra_flags(meta)
        + "`; median of the runs (all runs in the file).",
        "",
        "| code | boundary | `Problem.trace` | lower (s) | XLA compile (s) |",
        "|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        name = "default (trace)" if r["boundary"] == "default" else f'`"{r["boundary"]}"`'
        code = r.get("code", "this commit")
        lines.append(
            f"| {code} | {name} | {r['trace']} | {r['median_lower_s']:.2f} "
            f"| {r['median_compile_s']:.2f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--readme", action="store_true", help="write the README table too")
    ap.add_argument("--extra", action="append", default=[], help="LABEL=PATH: older code")
    args = ap.parse_args()

    variants = {
        "default": ("this commit", "default", None),
        "fixed": ("this commit", "fixed", None),
    }
    for item in args.extra:
        label, path = item.split("=", 1)
        variants[label] = (label, "extra", path)
    runs = {name: [] for name in variants}
    for _ in range(args.repeats):
        for name, (_, arg, path) in variants.items():
            env = first_on_path(dict(os.environ), path) if path else None
            out = subprocess.run(
                [sys.executable, "-c", CHILD, arg],
                capture_output=True,
                text=True,
                check=True,
                env=env,
                cwd=path or None,
            )
            runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
    rows = [
        dict(
            code=variants[name][0],
            boundary="default" if variants[name][1] == "extra" else name,
            trace=rs[0]["trace"],
            runs=rs,
            median_lower_s=round(statistics.median(r["lower_s"] for r in rs), 3),
            median_compile_s=round(statistics.median(r["compile_s"] for r in rs), 3),
        )
        for name, rs in runs.items()
    ]
    save(
        RESULTS,
        dict(meta=run_meta(repeats=args.repeats, extra=args.extra), rows=rows),
        "loop_compile",
        table,
        args.readme,
    )


if __name__ == "__main__":
    main()
