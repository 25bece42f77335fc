"""Benchmark: mesh quality per method from random starts (issue 12's measurements).

The start is issue 12's: 4 sqrt(N) evenly spaced boundary points on the unit square, the
rest uniform in the square, scipy's Delaunay. For each N and seed, each variant runs in
this process (one compilation per variant and size; wall time includes it) and reports
N_T Q_ODT, N E_CVT (cells clipped to the square), min angle, the number of triangles
below 20 degrees and the iterations.

Variants: the ODT fixed point (300 steps) against the same after a Lloyd warm start
(`warm_start=250`, then 50 steps); ODT L-BFGS (200 steps).

Run:  python benchmarks/bench_quality.py --sizes 10000 --seeds 0 1
Writes benchmarks/results/quality.json and the table in benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import scipy.spatial

import diffmesh as dm


VARIANTS = {
    "odt-fixed-point, 300 steps": ("odt", "odt-fixed-point", dict(max_steps=300)),
    "odt-fixed-point, warm_start=250 + 50 steps": (
        "odt",
        "odt-fixed-point",
        dict(max_steps=50, warm_start=250),
    ),
    "lbfgs (odt), 200 steps": ("odt", "lbfgs", dict(max_steps=200)),
}


def issue_start(n, seed):
    sq = dm.unit_square()
    k = int(round(4 * np.sqrt(n))) // 4
    t = np.linspace(0, 1, k, endpoint=False)
    z, o = 0 * t, 1 + 0 * t
    b = np.concatenate([np.stack(c, 1) for c in ((t, z), (o, t), (1 - t, o), (z, 1 - t))])
    pts = np.concatenate([b, np.random.default_rng(seed).random((n - len(b), 2))])
    return dm.Mesh.from_arrays(pts, scipy.spatial.Delaunay(pts).simplices, domain=sq)


def angles(mesh):
    """Each triangle's smallest angle, degrees."""
    return np.asarray(dm.angles(mesh, degrees=True)).min(axis=1)


def table(doc):
    meta = doc["meta"]
    lines = [
        f"Measured {meta['date']}, {meta['cpus']} CPUs ({meta['machine']}), "
        f"Python {meta['python']}; `{meta['command']}`.",
        "",
        "| variant | N | seed | N_T·Q_ODT | N·E_CVT | min angle | triangles < 20° | "
        "iterations | wall s (the first seed of a size includes compilation) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        lines.append(
            f"| {r['variant']} | {r['n']} | {r['seed']} | {r['NTQ_odt']:.4f} | "
            f"{r['NE_cvt']:.5f} | {r['min_angle_deg']:.1f}° | {r['below_20']} | "
            f"{r['iterations']} | {r['wall_s']:.1f} |"
        )
    return "\n".join(lines)


def write_readme(doc) -> None:
    from _readme import replace_section

    replace_section("quality", table(doc))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--table", action="store_true", help="only rewrite the README table")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    out = os.path.join(args.out, "quality.json")
    if args.table:
        with open(out) as fh:
            write_readme(json.load(fh))
        return
    sq = dm.unit_square()
    rows = []
    for n in args.sizes:
        for seed in args.seeds:
            start = issue_start(n, seed)
            for name in args.variants:
                energy, method, kw = VARIANTS[name]
                t = time.perf_counter()
                sol = dm.optimize(start, energy, method, domain=sq, **kw)
                wall = time.perf_counter() - t
                m = sol.mesh
                ang = angles(m)
                rows.append(
                    dict(
                        variant=name,
                        n=n,
                        seed=seed,
                        NTQ_odt=m.n_triangles * float(dm.ODTEnergy()(m.points, m)),
                        NE_cvt=m.n_points * float(dm.CVTEnergy(domain=sq)(m.points, m)),
                        min_angle_deg=float(ang.min()),
                        below_20=int((ang < 20).sum()),
                        iterations=sol.n_steps,
                        result=sol.result_name,
                        max_inverted=int(np.max(sol.history["n_inverted"])),
                        wall_s=wall,
                    )
                )
                print(json.dumps(rows[-1]), flush=True)
    meta = dict(
        machine=platform.machine(),
        cpus=os.cpu_count(),
        python=platform.python_version(),
        date=time.strftime("%Y-%m-%d"),
        command=" ".join(["benchmarks/bench_quality.py", *sys.argv[1:]]),
    )
    from diffmesh.io import write_text_atomic

    doc = dict(meta=meta, rows=rows)
    write_text_atomic(out, json.dumps(doc, indent=1))
    write_readme(doc)


if __name__ == "__main__":
    main()
