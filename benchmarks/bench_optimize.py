"""Benchmark: full optimisation runs (flips + vertex updates in one jit loop).

For each N: a random mesh of the unit square (`dm.initial_mesh(kind="random")`), then
ODT fixed point vs ODT L-BFGS, and CVT Lloyd vs CVT L-BFGS (cells clipped to the square),
each to relative energy change `--rtol` or `--max-steps`. Reports iterations, wall time
(compile separately), final energy, quality, and for each pair the iterations and the
measured time each method needs to reach a target that favours neither: the better of
the two final energies (both runs under the same `--max-steps` cap) plus `--target-tol`
relative.

Run:  python benchmarks/bench_optimize.py --sizes 10000 --max-steps 1500
      python benchmarks/bench_optimize.py --table   (only re-render the README tables)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


FIRST = 5  # the first chunk carries the compilation; later chunks time the iterations


def run(mesh, energy, method, max_steps, rtol, memory="keep"):
    import diffmesh as dm

    first = FIRST
    stamps, steps_at = [], []

    def progress(k, e):
        stamps.append(time.perf_counter())
        steps_at.append(k)

    t0 = time.perf_counter()
    sol = dm.optimize(
        mesh,
        energy,
        method,
        max_steps=max_steps,
        domain=dm.unit_square(),
        rtol=rtol,
        chunk=first,
        memory=memory,
        progress=progress,
        warm_start=0,  # each method from the random start (the ODT default warms from 5000)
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
        # the measured mean over the chunks after the first (not an estimate)
        "per_iteration_ms_estimate": 1e3 * per_step,
        # measured: seconds from the call to the end of each chunk, and its iterations
        "chunk_end_s": [t - t0 for t in stamps],
        "chunk_end_steps": steps_at,
    }


def reach(history, target):
    """The first iteration at or below `target` (None if never)."""
    hit = np.flatnonzero(history["energy"] <= target)
    return int(hit[0]) if hit.size else None


def measured_s(row, k):
    """Measured seconds from the call to the end of the chunk that holds iteration `k`
    (compilation included), and the same less the first chunk (compile + `FIRST`
    iterations)."""
    ends = [t for t, s in zip(row["chunk_end_s"], row["chunk_end_steps"], strict=True) if s >= k]
    return ends[0], ends[0] - row["chunk_end_s"][0]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000])
    ap.add_argument("--max-steps", type=int, default=1500)
    ap.add_argument("--rtol", type=float, default=1e-10)
    ap.add_argument(
        "--target-tol", type=float, default=0.005, help="target: better final energy x (1 + this)"
    )
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--table", action="store_true", help="only rewrite the README tables")
    ap.add_argument("--readme", action="store_true", help="rewrite the README tables after")
    args = ap.parse_args()
    path = os.path.join(args.out, "optimize.json")
    if args.table:
        with open(path) as fh:
            return write_readme(json.load(fh))
    import diffmesh as dm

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
            # a target neither run sets for itself: the better final energy (same cap)
            # plus a tolerance, so that the slower method is not timed to its own end
            best = min(r_fp["final_energy"], r_lb["final_energy"])
            target = best * (1 + args.target_tol)
            k_fp, k_lb = reach(s_fp.history, target), reach(s_lb.history, target)
            pair = {
                "n_points": n,
                "energy": energy,
                "target_rule": "better final energy x (1 + target_tol), same max_steps",
                "target_tol": args.target_tol,
                "max_steps": args.max_steps,
                "better_final_energy": best,
                "target_energy": target,
                "iters_fixed_point": k_fp,
                "iters_lbfgs": k_lb,
            }
            for key, k, r in (("fixed_point", k_fp, r_fp), ("lbfgs", k_lb, r_lb)):
                if k is not None:
                    total, after_first = measured_s(r, k)
                    pair[f"measured_s_{key}"] = total
                    pair[f"measured_after_first_chunk_s_{key}"] = after_first
            if k_fp is not None and k_lb is not None and min(k_fp, k_lb) > FIRST:
                pair["ratio_after_first_chunk_fixed_over_lbfgs"] = (
                    pair["measured_after_first_chunk_s_fixed_point"]
                    / pair["measured_after_first_chunk_s_lbfgs"]
                )
            print(json.dumps(pair), flush=True)
            pairs.append(pair)
    os.makedirs(args.out, exist_ok=True)
    doc = {"machine": platform.platform(), "cpus": os.cpu_count(), "runs": rows, "pairs": pairs}
    with open(path + ".tmp", "w") as f:
        json.dump(doc, f, indent=2)
    os.replace(path + ".tmp", path)
    print(table(doc))
    if args.readme:
        write_readme(doc)


def table(doc: dict) -> str:
    """The README tables of a results file (benchmarks/README.md, "optimize" markers)."""
    lines = [
        "| energy | method | memory | result | iterations | ms / iteration | final energy | "
        "N·E | min angle | radius ratio p1 | inverted (any iteration) | final illegal edges |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["runs"]:
        result = f"**{r['result']}**" if r["result"] == "successful" else r["result"]
        lines.append(
            f"| {r['energy'].upper()} | {r['method']} | {r['memory']} | {result} | "
            f"{r['iterations']} | {r['per_iteration_ms_estimate']:.1f} | "
            f"{r['final_energy']:.5e} | {r['normalized_energy']:.5f} | "
            f"{r['min_angle_deg']:.2f}° | {r['radius_ratio_p1']:.3f} | "
            f"{r['max_inverted_any_iteration']} | {r['final_illegal_edges']} |"
        )
    runs = {(r["n_points"], r["energy"], r["method"], r["memory"]): r for r in doc["runs"]}
    fixed = {"odt": "odt-fixed-point", "cvt": "cvt-lloyd"}
    if not all("target_tol" in p for p in doc["pairs"]):
        return "\n".join(lines + [""] + _old_pairs(doc["pairs"], runs, fixed))
    tol = {p["target_tol"] for p in doc["pairs"]}
    lines += [
        "",
        f"Time to a target that favours neither method: the better of the two final energies "
        f"(both runs capped at the same `--max-steps`) plus {', '.join(f'{t:g}' for t in tol)} "
        "relative. Measured: seconds from the call to the end of the 5-iteration chunk that "
        "reaches the target (compilation included), and the same less the first chunk "
        "(compilation + 5 iterations), whose ratio is the last column.",
        "",
        "| energy | target | fixed point: iterations / s / s after the first chunk | "
        "L-BFGS: iterations / s / s after the first chunk | ratio (after the first chunk) |",
        "|---|---|---|---|---|",
    ]
    for p in doc["pairs"]:
        cells = []
        for key in ("fixed_point", "lbfgs"):
            k = p[f"iters_{key}"]
            if k is None:
                cap = runs[
                    (
                        p["n_points"],
                        p["energy"],
                        fixed[p["energy"]] if key == "fixed_point" else "lbfgs",
                        "-" if key == "fixed_point" else "keep",
                    )
                ]
                cells.append(f"not reached in {cap['iterations']:,}")
            else:
                cells.append(
                    f"{k:,} / {p[f'measured_s_{key}']:.2f} s / "
                    f"{p[f'measured_after_first_chunk_s_{key}']:.2f} s"
                )
        ratio = p.get("ratio_after_first_chunk_fixed_over_lbfgs")
        if ratio is not None:
            ratio = f"**L-BFGS {ratio:.0f}× faster**" if ratio >= 1 else f"{ratio:.2f}×"
        elif p["iters_fixed_point"] is None and p["iters_lbfgs"] is not None:
            ratio = "only L-BFGS reaches it"
        elif p["iters_lbfgs"] is None and p["iters_fixed_point"] is not None:
            ratio = "only the fixed point reaches it"
        elif p["iters_lbfgs"] is not None:
            ratio = "reached in the first (compiling) chunk: no ratio"
        else:
            ratio = "—"
        lines.append(
            f"| {p['energy'].upper()} | {p['target_energy']:.5e} (the better final "
            f"{p['better_final_energy']:.5e} × (1 + {p['target_tol']:g})) | {cells[0]} | "
            f"{cells[1]} | "
            f"{ratio} |"
        )
    return "\n".join(lines)


def _old_pairs(pairs, runs, fixed):
    """The pair table of a results file written before the shared target (its target is
    the higher final energy, the slower method's own, and its times are estimates)."""
    lines = [
        "Time to the same energy, **old rule, to be re-run**: the first iteration within "
        "1e-9 relative of the higher of the two final energies, i.e. the slower method's own "
        "final energy, which favours the faster method by construction; seconds are "
        "**estimates**, iterations × the run's mean time per iteration (this results file "
        "holds no per-chunk times):",
        "",
        "| energy | target (old rule) | fixed point: iterations / est. s | "
        "L-BFGS: iterations / est. s | est. ratio (old rule) |",
        "|---|---|---|---|---|",
    ]
    for p in pairs:
        fp = runs[(p["n_points"], p["energy"], fixed[p["energy"]], "-")]
        own = "Lloyd's" if p["energy"] == "cvt" else "the fixed point's"
        when = "converged" if fp["result"] == "successful" else f"{fp['iterations']:,}-step"
        lines.append(
            f"| {p['energy'].upper()} | {own} {when} {p['target_energy']:.5e} | "
            f"{p['iters_fixed_point']:,} / {p['time_fixed_point_s']:.3g} s | "
            f"{p['iters_lbfgs']:,} / {p['time_lbfgs_s']:.2g} s | "
            f"L-BFGS {p['time_ratio_fixed_over_lbfgs']:.0f}× |"
        )
    return lines


def write_readme(doc) -> None:
    from _readme import replace_section

    replace_section("optimize", table(doc))


if __name__ == "__main__":
    main()
