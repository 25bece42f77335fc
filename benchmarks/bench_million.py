"""Benchmark: a whole ODT optimisation of a 10⁶-vertex mesh on the CPU, time and memory.

A random mesh of the unit square (`dm.initial_mesh(kind="random")`), then
`dm.optimize(mesh, "odt", method, max_steps, rtol)` with progress every `--chunk`
iterations. Records mesh generation time, compile time, iterations, wall time, the
result code, peak RSS of the process and the quality before and after.

Run:  python benchmarks/bench_million.py --n 1000000 --max-steps 200 --rtol 1e-8
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time

import numpy as np


def table(doc: dict) -> str:
    """The README tables of a results file (benchmarks/README.md, "million" markers)."""
    it = doc["iterations"]
    cap = "the cap" if doc["result"] == "max_steps_reached" else doc["result"]
    lines = [
        f"| mesh generation | compile + first {doc.get('chunk', 10)} iterations | per iteration | "
        f"{it} iterations, total | flips | peak RSS | inverted, any iteration |",
        "|---|---|---|---|---|---|---|",
        f"| {doc['mesh_generation_s']:.1f} s | {doc['compile_and_first_chunk_s']:.1f} s | "
        f"{doc['per_iteration_s']:.2f} s | {doc['wall_s']:.1f} s | {doc['flips_total']:,} | "
        f"{doc['peak_rss_mib'] / 1024:.1f} GiB | {doc['max_inverted_any_iteration']} |",
        "",
        "| | min angle | max angle | radius ratio p1 / p50 | N_T·Q_ODT | illegal edges |",
        "|---|---|---|---|---|---|",
    ]
    for name, q in (("start", doc["before"]), (f"after {it} iterations ({cap})", doc["after"])):
        lines.append(
            f"| {name} | {q['min_angle_deg']:.{2 if q['min_angle_deg'] < 1 else 1}f}° | "
            f"{q['max_angle_deg']:.1f}° | {q['radius_ratio_p1']:.3f} / "
            f"{q['radius_ratio_p50']:.3f} | {q['nt_q_odt']:.3f} | {q['illegal_edges']} |"
        )
    return "\n".join(lines)


def quality(mesh):
    import diffmesh as dm

    rr = np.asarray(dm.radius_ratio(mesh))
    return {
        "min_angle_deg": float(dm.min_angle(mesh, degrees=True)),
        "max_angle_deg": float(dm.max_angle(mesh, degrees=True)),
        "radius_ratio_p1": float(np.percentile(rr, 1)),
        "radius_ratio_p50": float(np.percentile(rr, 50)),
        "nt_q_odt": float(dm.ODTEnergy().value(mesh)) * mesh.n_triangles,
        "n_inverted": int(dm.count_inverted(mesh)),
        "illegal_edges": int(dm.count_illegal(mesh)),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--method", default="odt-fixed-point")
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--chunk", type=int, default=10)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--table", action="store_true", help="only rewrite the README tables")
    args = ap.parse_args()
    path = os.path.join(args.out, f"million_{args.method}.json")
    if args.table:
        from _readme import replace_section

        with open(path) as fh:
            return replace_section("million", table(json.load(fh)))
    import diffmesh as dm

    t = time.perf_counter()
    mesh = dm.initial_mesh(dm.unit_square(), args.n, kind="random", seed=0)
    t_mesh = time.perf_counter() - t
    before = quality(mesh)
    stamps = []
    sol = dm.optimize(
        mesh,
        "odt",
        args.method,
        max_steps=args.max_steps,
        rtol=args.rtol,
        domain=dm.unit_square(),
        chunk=args.chunk,
        progress=lambda k, e: stamps.append((k, e, time.perf_counter())),
    )
    ts = np.asarray([s[2] for s in stamps])
    per = (ts[-1] - ts[0]) / max(sol.n_steps - args.chunk, 1)
    row = {
        "n_points": mesh.n_points,
        "n_triangles": mesh.n_triangles,
        "method": args.method,
        "rtol": args.rtol,
        "result": sol.result_name,
        "iterations": sol.n_steps,
        "mesh_generation_s": t_mesh,
        "chunk": args.chunk,
        "wall_s": sol.wall_time_s,
        "compile_and_first_chunk_s": sol.compile_time_s,
        "per_iteration_s": per,
        "flips_total": int(sol.history["flips"].sum()),
        "max_inverted_any_iteration": int(sol.history["n_inverted"].max()),
        "energy_first_last": [float(sol.history["energy"][0]), float(sol.history["energy"][-1])],
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "before": before,
        "after": quality(sol.mesh),
    }
    print(json.dumps(row, indent=1))
    os.makedirs(args.out, exist_ok=True)
    with open(path, "w") as fh:
        json.dump(row, fh, indent=1)


if __name__ == "__main__":
    main()
