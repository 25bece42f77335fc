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

import diffmesh as dm


def quality(mesh):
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
    args = ap.parse_args()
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
    with open(os.path.join(args.out, f"million_{args.method}.json"), "w") as fh:
        json.dump(row, fh, indent=1)


if __name__ == "__main__":
    main()
