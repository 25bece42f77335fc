"""Benchmark: per-iteration cost, compile time, memory and final quality from N = 1e3 to 1e6.

For every N one mesh (random points in the unit square, `dm.initial_mesh(kind="random")`,
saved once so that every method and peer starts from the same points) and, each in its
own process (so that peak memory is the method's own):

- `--steps` iterations of each method (ODT fixed point, ODT L-BFGS, CVT Lloyd, CVT
  L-BFGS), one compiled call per iteration: median wall time per iteration, compile
  time (first call minus one iteration), flips per iteration, peak RSS, and the quality
  of the final mesh: min angle, radius-ratio percentiles, N E_CVT / |Omega|^2 (cells
  clipped to the square), N_T Q_ODT / |Omega|^2;
- with `--converge`, the same methods to rtol 1e-10 (capped at `--max-steps`), and
  the iterations each needs to come within 0.5 % of the best energy reached by either
  method of that energy (time to quality), with the estimated seconds (iterations x
  the mean time per iteration) and the measured ones (from the saved chunk times);
- peers in the same run, when installed (`pip install -e ".[bench]"`): CGAL's
  `lloyd_optimize_mesh_2` on a constrained Delaunay triangulation of the same points,
  and a plain NumPy vectorised ODT energy + gradient (`bench_energy.py`'s peer).
  geogram's Python bindings are not on this machine's package index; the optimesh 0.8
  figures are quoted from elsewhere (closed licence, not installed).

Run:  python benchmarks/bench_scale.py --sizes 1000 10000 100000 1000000 --steps 20
      python benchmarks/bench_scale.py --sizes 10000 100000 --converge --max-steps 3000
      python benchmarks/bench_scale.py --table --tag TAG   (re-render a README section)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np


METHODS = (
    ("odt", "odt-fixed-point"),
    ("odt", "lbfgs"),
    ("cvt", "cvt-lloyd"),
    ("cvt", "lbfgs"),
)
OPTIMESH_MS = {"odt-fixed-point": 93.0, "cvt-lloyd": 188.0}  # N = 1e5, quoted (see README)


def quality(dm, mesh):
    area = 1.0  # the unit square
    rr = np.asarray(dm.radius_ratio(mesh))
    cvt = dm.CVTEnergy(domain=dm.unit_square())
    return {
        "min_angle_deg": float(dm.min_angle(mesh, degrees=True)),
        "radius_ratio_p1": float(np.percentile(rr, 1)),
        "radius_ratio_p5": float(np.percentile(rr, 5)),
        "radius_ratio_p50": float(np.percentile(rr, 50)),
        "n_e_cvt": float(cvt.value(mesh)) * mesh.n_points / area**2,
        "nt_q_odt": float(dm.ODTEnergy().value(mesh)) * mesh.n_triangles / area**2,
        "n_inverted": int(dm.count_inverted(mesh)),
        "illegal_edges": int(dm.count_illegal(mesh)),
    }


def run_method(path, energy, method, steps, converge, max_steps):
    import diffmesh as dm

    d = np.load(path)
    mesh = dm.Mesh.from_arrays(d["points"], d["triangles"], domain=dm.unit_square())
    n = mesh.n_points
    stamps, steps_at = [], []

    def progress(k, e):
        stamps.append(time.perf_counter())
        steps_at.append(k)

    t0 = time.perf_counter()
    sol = dm.optimize(
        mesh,
        energy,
        method,
        max_steps=steps,
        domain=dm.unit_square(),
        rtol=1e-300,
        chunk=1,
        progress=progress,
    )
    per = np.diff(np.asarray(stamps))
    first = stamps[0] - t0
    med = float(np.median(per)) if per.size else float("nan")
    row = {
        "n_points": n,
        "n_triangles": mesh.n_triangles,
        "energy": energy,
        "method": method,
        "steps": sol.n_steps,
        "per_iteration_ms": 1e3 * med,
        "per_iteration_ms_p90": 1e3 * float(np.percentile(per, 90)) if per.size else None,
        "compile_s": first - med,
        "flips_per_iteration": float(np.mean(sol.history["flips"][1:])),
        "max_inverted_any_iteration": int(sol.history["n_inverted"].max()),
        **quality(dm, sol.mesh),
    }
    if converge:
        stamps.clear()
        steps_at.clear()
        t0 = time.perf_counter()
        sol = dm.optimize(
            mesh,
            energy,
            method,
            max_steps=max_steps,
            domain=dm.unit_square(),
            rtol=1e-10,
            chunk=10,
            progress=progress,
        )
        ts = np.asarray(stamps)
        # after the first chunk of 10 (which may compile), the mean time per iteration
        per_it = (ts[-1] - ts[0]) / max(sol.n_steps - 10, 1)
        row.update(
            converge_result=sol.result_name,
            converge_iterations=sol.n_steps,
            converge_per_iteration_ms=1e3 * per_it,
            # an estimate (iterations x the mean), not a measurement: see the next two
            converge_est_s=float(per_it * sol.n_steps),
            # measured: seconds from the call to the end of each chunk, and its iterations
            converge_chunk_end_s=(ts - t0).tolist(),
            converge_chunk_end_steps=list(steps_at),
            converge_energy_normalized=float(sol.history["energy"][-1]) * n,
            converge_min_angle_deg=float(sol.history["min_angle_deg"][-1]),
            energy_history=(np.asarray(sol.history["energy"]) * n).tolist(),
        )
    row["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return row


def run_cgal(path, steps):
    from bench_time_to_quality import _cgal_arrays, _cgal_cdt
    from CGAL import CGAL_Mesh_2 as M

    import diffmesh as dm

    d = np.load(path)
    pts = d["points"]

    def lloyd(k):
        # the square's sides as constraints, through its boundary vertices in order
        cdt = _cgal_cdt(pts)
        par = M.Mesh_2_parameters()
        par.set_max_iteration_number(k)
        par.set_convergence(0.0)
        par.set_freeze_bound(0.0)
        t = time.perf_counter()
        M.lloyd_optimize_mesh_2(cdt, par)
        return time.perf_counter() - t, cdt

    t1, _ = lloyd(1)
    tk, cdt = lloyd(steps + 1)
    out_pts, tris = _cgal_arrays(cdt)
    mesh = dm.Mesh.from_arrays(out_pts, tris)
    moved = float(np.abs(np.sort(out_pts, axis=0) - np.sort(pts, axis=0)).max())
    return {
        "n_points": len(pts),
        "energy": "cvt",
        "method": "peer: CGAL lloyd_optimize_mesh_2",
        "steps": steps,
        "per_iteration_ms": 1e3 * (tk - t1) / steps,
        "moved_max": moved,
        **quality(dm, mesh),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def run_numpy(path, repeats=7):
    sys.path.insert(0, os.path.dirname(__file__))
    from bench_energy import numpy_odt_value_and_grad

    d = np.load(path)
    p, t = d["points"], d["triangles"].astype(np.int64)
    numpy_odt_value_and_grad(p, t)
    ts = []
    for _ in range(repeats):
        s = time.perf_counter()
        numpy_odt_value_and_grad(p, t)
        ts.append(time.perf_counter() - s)
    return {
        "n_points": len(p),
        "energy": "odt",
        "method": "peer: NumPy energy + gradient",
        "per_iteration_ms": 1e3 * float(np.median(ts)),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def child(args):
    if args.child == "cgal":
        row = run_cgal(args.mesh, args.steps)
    elif args.child == "numpy":
        row = run_numpy(args.mesh)
    else:
        energy, method = args.child.split(":")
        row = run_method(args.mesh, energy, method, args.steps, args.converge, args.max_steps)
    print("ROW " + json.dumps(row), flush=True)


def spawn(kind, mesh_path, args):
    cmd = [sys.executable, __file__, "--child", kind, "--mesh", mesh_path]
    cmd += ["--steps", str(args.steps), "--max-steps", str(args.max_steps)]
    if args.converge:
        cmd.append("--converge")
    res = subprocess.run(cmd, capture_output=True, text=True)
    rows = [line[4:] for line in res.stdout.splitlines() if line.startswith("ROW ")]
    if res.returncode != 0 or not rows:
        return {"method": kind, "error": res.stderr.strip().splitlines()[-1:]}
    return json.loads(rows[-1])


def time_to_quality(rows, tol=0.005):
    """Per energy and N: the iterations each method needs to come within `tol` of the
    better of the two final energies (both runs under the same `--max-steps` cap), the
    estimated seconds (iterations times the run's mean time per iteration), and, where
    the run saved its chunk times, the measured seconds from the call to the end of the
    chunk that reaches it (compilation included)."""
    out = []
    for n in sorted({r["n_points"] for r in rows if "energy_history" in r}):
        for energy in ("odt", "cvt"):
            group = [r for r in rows if r.get("n_points") == n and r.get("energy") == energy]
            group = [r for r in group if "energy_history" in r]
            if len(group) < 2:
                continue
            best = min(min(r["energy_history"]) for r in group)
            for r in group:
                h = np.asarray(r["energy_history"])
                hit = np.flatnonzero(h <= best * (1 + tol))
                it = int(hit[0]) if hit.size else None
                # an estimate: iterations x the run's mean time per iteration
                sec = None if it is None else it * r["converge_per_iteration_ms"] / 1e3
                wall = {}
                if "converge_chunk_end_s" in r:  # measured: the first chunk end at or past it
                    ends = [
                        s
                        for s, k in zip(
                            r["converge_chunk_end_s"], r["converge_chunk_end_steps"], strict=True
                        )
                        if it is not None and k >= it
                    ]
                    wall = dict(seconds_measured=ends[0] if ends else None)
                out.append(
                    dict(
                        **wall,
                        n_points=n,
                        energy=energy,
                        method=r["method"],
                        best=best,
                        iterations=it,
                        seconds=sec,
                        converged=r["converge_result"],
                        total_iterations=r["converge_iterations"],
                    )
                )
    return out


def table(rows):
    lines = [
        "| N | method | ms / iteration | vs optimesh 0.8 (quoted) | vs peer in this run | compile (s) | flips / it | peak RSS (MiB) | min angle | RR p1 / p50 | N·E_CVT | N_T·Q_ODT |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    peers = {
        (r["n_points"], r["energy"]): r for r in rows if r.get("method", "").startswith("peer")
    }
    for r in rows:
        if "error" in r:
            lines.append(f"| ? | {r['method']} | failed: {r['error']} | | | | | | | | | |")
            continue
        n = r["n_points"]
        ms = r["per_iteration_ms"]
        quoted = ""
        if n == 100_000 and r["method"] in OPTIMESH_MS:
            quoted = f"{OPTIMESH_MS[r['method']] / ms:.1f}×"
        peer = peers.get((n, r["energy"]))
        vs = ""
        if peer and not r["method"].startswith("peer"):
            vs = f"{peer['per_iteration_ms'] / ms:.1f}× ({peer['method'][6:]})"
        rr = (
            f"{r['radius_ratio_p1']:.3f} / {r['radius_ratio_p50']:.3f}"
            if "radius_ratio_p1" in r
            else ""
        )

        def f(key, fmt, r=r):
            return format(r[key], fmt) if r.get(key) is not None else ""

        lines.append(
            f"| {n:,} | {r['method']} ({r['energy']}) | {ms:.2f} | {quoted} | {vs} | "
            f"{f('compile_s', '.1f')} | {f('flips_per_iteration', '.0f')} | "
            f"{f('peak_rss_mib', '.0f')} | {f('min_angle_deg', '.1f')} | {rr} | "
            f"{f('n_e_cvt', '.5f')} | {f('nt_q_odt', '.5f')} |"
        )
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--converge", action="store_true")
    ap.add_argument("--max-steps", type=int, default=3000)
    ap.add_argument("--methods", nargs="*", default=None, help="subset, e.g. odt:lbfgs")
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--tag", default="scale")
    ap.add_argument("--readme", action="store_true", help="rewrite the README section")
    ap.add_argument(
        "--table", action="store_true", help="only rewrite the --tag section from its results"
    )
    ap.add_argument(
        "--compare",
        nargs=2,
        metavar=("BEFORE", "AFTER"),
        help="only rewrite the --tag section: two saved results (names under --out) side by side",
    )
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--mesh", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    if args.compare:
        docs = []
        for name in args.compare:
            with open(os.path.join(args.out, f"{name}.json")) as fh:
                docs.append(json.load(fh))
        return write_readme_section(args.tag, compare_table(*docs))
    if args.table:
        with open(os.path.join(args.out, f"{args.tag}.json")) as fh:
            return write_readme_section(args.tag, section(json.load(fh)))
    import diffmesh as dm

    kinds = [f"{e}:{m}" for e, m in METHODS]
    if args.methods:
        kinds = [k for k in kinds if k in args.methods]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            mesh = dm.initial_mesh(dm.unit_square(), n, kind="random", seed=0)
            path = os.path.join(tmp, f"mesh_{n}.npz")
            np.savez(path, points=np.asarray(mesh.points), triangles=np.asarray(mesh.triangles))
            todo = list(kinds)
            if not args.no_peers:
                todo += ["numpy"]
                try:
                    import CGAL  # noqa: F401

                    if n <= 100_000:
                        todo += ["cgal"]
                except ImportError:
                    print("CGAL bindings not installed: no CGAL peer", flush=True)
            for kind in todo:
                row = spawn(kind, path, args)
                slim = {
                    k: v for k, v in row.items() if k not in ("energy_history", "chunk_times_s")
                }
                print(json.dumps(slim), flush=True)
                rows.append(row)
    ttq = time_to_quality(rows)
    os.makedirs(args.out, exist_ok=True)
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d"),
    }
    doc = {"meta": meta, "rows": rows, "time_to_quality": ttq}
    with open(os.path.join(args.out, f"{args.tag}.json"), "w") as fh:
        json.dump(doc, fh, indent=1)
    text = section(doc)
    print(text)
    if args.readme:
        write_readme_section(args.tag, text)


def section(doc: dict) -> str:
    """The README section of a results file (benchmarks/README.md, between the markers of
    its `--tag`): the date line, the table, the time-to-quality table, the N-slopes."""
    meta, rows, ttq = doc["meta"], doc["rows"], doc["time_to_quality"]
    stamp = (
        f"Measured {meta['date']}, {meta['cpus']} CPUs ({meta['machine']}), "
        f"Python {meta['python']}."
    )
    text = [stamp, "", table(rows)]
    if ttq:
        measured = all("seconds_measured" in t for t in ttq)
        text.append("")
        text.append(
            "| N | energy | method | iterations to within 0.5 % of the better final energy "
            "(same cap) | est. s (iterations × mean s / iteration) | "
            + (
                "measured s (from the call to the end of that 10-iteration chunk, compile "
                "included) | "
                if measured
                else ""
            )
            + "result (iterations) |"
        )
        text.append("|---|---|---|---|---|" + ("---|" if measured else "") + "---|")
        for t in ttq:
            sec = "not reached" if t["seconds"] is None else f"{t['seconds']:.2f}"
            its = "not reached" if t["iterations"] is None else t["iterations"]
            wall = ""
            if measured:
                w = t["seconds_measured"]
                wall = ("not reached" if w is None else f"{w:.2f}") + " | "
            text.append(
                f"| {t['n_points']:,} | {t['energy']} | {t['method']} | {its} | "
                f"{sec} | {wall}{t['converged']} ({t['total_iterations']}) |"
            )
    # N-slope of the per-iteration cost per method (log-log fit over the sizes run)
    slopes = []
    for e, m in METHODS:
        pts = [
            (r["n_points"], r["per_iteration_ms"])
            for r in rows
            if r.get("method") == m and r.get("energy") == e and "per_iteration_ms" in r
        ]
        if len(pts) >= 2:
            x, y = np.log10(np.asarray(pts, dtype=float)).T
            slopes.append(f"{m} ({e}) {np.polyfit(x, y, 1)[0]:.2f}")
    if slopes:
        text.append("")
        text.append("Slope of log(ms / iteration) against log N: " + "; ".join(slopes) + ".")
    return "\n".join(text)


def compare_table(before: dict, after: dict) -> str:
    """Two results files of the same sizes and methods side by side (the README's loop
    redesign table, `--compare BEFORE AFTER`)."""
    lines = [
        "| N | method | ms / it before | ms / it after | compile (s) before → after | "
        "min angle before / after | N·E_CVT before / after | N_T·Q_ODT before / after |",
        "|---|---|---|---|---|---|---|---|",
    ]
    old = {(r["n_points"], r["energy"], r["method"]): r for r in before["rows"]}
    for r in after["rows"]:
        b = old[(r["n_points"], r["energy"], r["method"])]
        lines.append(
            f"| {r['n_points']:,} | {r['method']} ({r['energy']}) | "
            f"{b['per_iteration_ms']:.2f} | {r['per_iteration_ms']:.2f} | "
            f"{b['compile_s']:.1f} → {r['compile_s']:.1f} | "
            f"{b['min_angle_deg']:.3f} / {r['min_angle_deg']:.3f} | "
            f"{b['n_e_cvt']:.5f} / {r['n_e_cvt']:.5f} | {b['nt_q_odt']:.5f} / {r['nt_q_odt']:.5f} |"
        )
    return "\n".join(lines)


def write_readme_section(tag, text):
    """Replace the `tag` section of benchmarks/README.md with the new tables."""
    from _readme import replace_section

    replace_section(tag, text)


if __name__ == "__main__":
    main()
