"""Benchmark: coarse-to-fine generation (`dm.generate_mesh`) against one-level Lloyd.

Each case runs in a fresh process (cold: import, compilation and the run all count, as a
user sees it), with JAX's persistent compilation cache off, then again with it on and
warm (the second of two runs with the same cache folder). Reports the vertex count, N E_CVT
(cells clipped to the square), N_T Q_ODT, min and max angle, wall seconds in the process
and the compile share, per level.

Run:  python benchmarks/bench_generate.py --sizes 10000 100000 --seeds 0 1 --compiled-coarse
Writes benchmarks/results/generate.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time


CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import numpy as np
import jax
cache = sys.argv[4]
if cache != "-":
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
import diffmesh as dm
n, seed, how = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
sq = dm.unit_square()
t1 = time.perf_counter()
if how in ("generate", "generate-loop"):
    solver = "loop" if how == "generate-loop" else None
    sol = dm.generate_mesh(sq, n, seed=seed, coarse_solver=solver)
    levels = list(sol.levels)
else:  # one level: Lloyd from the random start, the same number of steps as the coarse level
    sol = dm.optimize(dm.initial_mesh(sq, n, seed=seed), "cvt", domain=sq, max_steps=300)
    levels = []
t2 = time.perf_counter()
m = sol.mesh
ang = np.asarray(dm.angles(m, degrees=True))
print("ROW " + json.dumps(dict(
    how=how, n=n, seed=seed, n_points=m.n_points,
    count_error=(m.n_points - n) / n,
    NE_cvt=m.n_points * float(dm.CVTEnergy(domain=sq)(m.points, m)),
    NTQ_odt=m.n_triangles * float(dm.ODTEnergy()(m.points, m)),
    min_angle_deg=float(ang.min()), max_angle_deg=float(ang.max()),
    n_below_30=int((ang.min(1) < 30).sum()),
    inverted=int(dm.count_inverted(m)), illegal=int(dm.count_illegal(m)),
    process_s=t2 - t0, import_s=t1 - t0, run_s=t2 - t1,
    compile_s=sol.compile_time_s, levels=levels,
)), flush=True)
"""


def child(n, seed, how, cache):
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(n), str(seed), how, cache],
        capture_output=True,
        text=True,
        check=True,
    )
    row = [line for line in out.stdout.splitlines() if line.startswith("ROW ")][-1]
    return json.loads(row[4:])


def table(doc: dict) -> str:
    """The README table of a results file (benchmarks/README.md, "generate" markers)."""
    metas = doc["meta"] if isinstance(doc["meta"], list) else [doc["meta"]]
    lines = [
        f"Measured {meta['date']}, {meta['cpus']} CPUs ({meta['machine']}), "
        f"Python {meta['python']}; `{meta['command']}`."
        for meta in metas
    ]
    lines += [
        "",
        "| method | n | seed | vertices | N·E_CVT | N_T·Q_ODT | min / max angle | "
        "process s | of which compile s | cache |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        how = {
            "generate": "generate_mesh",
            "generate-loop": "generate_mesh, coarse_solver='loop'",
        }.get(r["how"], "Lloyd 300 steps, one level")
        lines.append(
            f"| {how} | {r['n']} | {r['seed']} | {r['n_points']} | {r['NE_cvt']:.5f} | "
            f"{r['NTQ_odt']:.4f} | {r['min_angle_deg']:.1f}° / {r['max_angle_deg']:.1f}° | "
            f"{r['process_s']:.1f} | {r['compile_s']:.1f} | {r['cache']} |"
        )
    return "\n".join(lines)


def write_readme(doc) -> None:
    from _readme import replace_section

    replace_section("generate", table(doc))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--table", action="store_true", help="only rewrite the README table from the results"
    )
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--baseline", action="store_true", help="also one-level Lloyd (cold)")
    ap.add_argument("--no-warm", action="store_true", help="only the cold runs")
    ap.add_argument(
        "--compiled-coarse",
        action="store_true",
        help="also generate_mesh(coarse_solver='loop') cold, after each cold default run",
    )
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument(
        "--append",
        action="store_true",
        help="add the rows to the results file (a row of the same method, n, seed and "
        "cache is replaced) and its command to the file's list",
    )
    args = ap.parse_args()
    out = os.path.join(args.out, "generate.json")
    if args.table:
        with open(out) as fh:
            write_readme(json.load(fh))
        return
    rows = []
    for n in args.sizes:
        for seed in args.seeds:
            rows.append(dict(child(n, seed, "generate", "-"), cache="off (cold)"))
            print(json.dumps(rows[-1]), flush=True)
            if args.compiled_coarse:
                rows.append(dict(child(n, seed, "generate-loop", "-"), cache="off (cold)"))
                print(json.dumps(rows[-1]), flush=True)
            if args.no_warm:
                continue
            with tempfile.TemporaryDirectory() as cache:
                child(n, seed, "generate", cache)  # fills the cache
                rows.append(dict(child(n, seed, "generate", cache), cache="warm"))
            print(json.dumps(rows[-1]), flush=True)
        if args.baseline:
            rows.append(dict(child(n, args.seeds[0], "lloyd", "-"), cache="off (cold)"))
            print(json.dumps(rows[-1]), flush=True)
    meta = dict(
        machine=platform.machine(),
        processor=platform.processor(),
        cpus=os.cpu_count(),
        python=platform.python_version(),
        date=time.strftime("%Y-%m-%d"),
        command=" ".join(["benchmarks/bench_generate.py", *sys.argv[1:]]),
    )
    os.makedirs(args.out, exist_ok=True)
    from diffmesh.io import write_text_atomic

    doc = dict(meta=meta, rows=rows)
    if args.append:
        from _readme import merged

        doc = merged(out, meta, rows, lambda r: (r["how"], r["n"], r["seed"], r["cache"]))
    write_text_atomic(out, json.dumps(doc, indent=1))
    write_readme(doc)


if __name__ == "__main__":
    main()
