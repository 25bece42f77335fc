"""Benchmark: full optimisation runs (flips + vertex updates in one jit loop).

For each N: a random mesh of the unit square (`dm.initial_mesh(kind="random")`), then
ODT fixed point vs ODT L-BFGS, and CVT Lloyd vs CVT L-BFGS (cells clipped to the square),
each to relative energy change `--rtol` or `--max-steps`. Reports iterations, wall time
(compile separately), final energy, quality, and for each pair the iterations and time
the faster method needs to reach the other's final energy within 1e-9 relative.

Run:  python benchmarks/bench_optimize.py --sizes 10000 --max-steps 1500
"""

from __future__ import annotations

import argparse
import json
import os
import platform

import numpy as np

import diffmesh as dm


def run(mesh, energy, method, max_steps, rtol, memory="keep"):
    first = 5  # the first chunk carries the compilation; later chunks time the iterations
    sol = dm.optimize(
        mesh,
        energy,
        method,
        max_steps=max_steps,
        domain=dm.unit_square(),
        rtol=rtol,
        chunk=first,
        memory=memory,
    )
    h = sol.history
    per_step = (sol.wall_time_s - sol.compile_time_s) / max(sol.n_steps - first, 1)
    return sol, {
        "energy": energy,
        "method": method,
        "memory": memory if method == "lbfgs" else "-",
        "result": sol.result_name,
        "iterations": sol.n_steps,
        "wall_s": sol.wall_time_s,
        "compile_and_first_chunk_s": sol.compile_time_s,
        "final_energy": float(h["energy"][-1]),
        "normalized_energy": float(h["energy"][-1]) * mesh.n_points,
        "radius_ratio_p1": float(np.percentile(np.asarray(dm.radius_ratio(sol.mesh)), 1)),
        "min_angle_deg": float(h["min_angle_deg"][-1]),
        "max_inverted_any_iteration": int(h["n_inverted"].max()),
        "flips_total": int(h["flips"].sum()),
        "final_illegal_edges": int(dm.count_illegal(sol.mesh)),
        "per_iteration_ms_estimate": 1e3 * per_step,
    }


def reach(history, target):
    hit = np.flatnonzero(history["energy"] <= target * (1 + 1e-9))
    return int(hit[0]) if hit.size else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000])
    ap.add_argument("--max-steps", type=int, default=1500)
    ap.add_argument("--rtol", type=float, default=1e-10)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    rows, pairs = [], []
    for n in args.sizes:
        mesh = dm.initial_mesh(dm.unit_square(), n, kind="random", seed=0)
        for energy, fixed in (("odt", "odt-fixed-point"), ("cvt", "cvt-lloyd")):
            sols = {}
            for method in (fixed, "lbfgs"):
                sol, row = run(mesh, energy, method, args.max_steps, args.rtol)
                row["n_points"] = n
                print(json.dumps(row), flush=True)
                rows.append(row)
                sols[method] = (sol, row)
            # the pre-change baseline: memory reset after every flip (capped at 400 steps)
            _, row = run(mesh, energy, "lbfgs", min(args.max_steps, 400), args.rtol, "reset")
            row["n_points"] = n
            print(json.dumps(row), flush=True)
            rows.append(row)
            (s_fp, r_fp), (s_lb, r_lb) = sols[fixed], sols["lbfgs"]
            target = max(r_fp["final_energy"], r_lb["final_energy"])
            k_fp, k_lb = reach(s_fp.history, target), reach(s_lb.history, target)
            pair = {
                "n_points": n,
                "energy": energy,
                "target_energy": target,
                "iters_fixed_point": k_fp,
                "iters_lbfgs": k_lb,
            }
            if k_fp and k_lb:
                pair["time_fixed_point_s"] = k_fp * r_fp["per_iteration_ms_estimate"] / 1e3
                pair["time_lbfgs_s"] = k_lb * r_lb["per_iteration_ms_estimate"] / 1e3
                pair["time_ratio_fixed_over_lbfgs"] = (
                    pair["time_fixed_point_s"] / pair["time_lbfgs_s"]
                )
            print(json.dumps(pair), flush=True)
            pairs.append(pair)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "optimize.json")
    with open(path + ".tmp", "w") as f:
        json.dump(
            {"machine": platform.platform(), "cpus": os.cpu_count(), "runs": rows, "pairs": pairs},
            f,
            indent=2,
        )
    os.replace(path + ".tmp", path)


if __name__ == "__main__":
    main()
