"""Benchmark: mesh quality per method from random starts (issue 12's measurements).

The start is issue 12's: 4 sqrt(N) evenly spaced boundary points on the unit square, the
rest uniform in the square, scipy's Delaunay. For each N and seed, each variant runs in
this process (one compilation per variant and size; wall time includes it) and reports
N_T Q_ODT, N E_CVT (cells clipped to the square), min angle, the number of triangles
below 20 degrees and the iterations.

Variants (`VARIANTS`): every solver method with `optimize`'s defaults (robust methods,
the boundary trace, the ODT warm start), against the old behaviour (no warm start,
optimistix's minimisers, the sliding CVT boundary). Each row also gives the largest
angle and the iterations (of the method, after any warm start) until both N_T Q <= 0.600
(ODT) or N E <= 0.1650 (CVT) and a min angle >= 30 degrees held, from the history
(`--variants` picks rows; at 1e5 the README table has the default rows only).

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


# name: (energy, method, options). "default" is `optimize`'s defaults (robust solver
# methods, the boundary trace, the ODT warm start: 100 CVT L-BFGS iterations before the
# 200 of the method, `improve_angles` after it, `rebalance_boundary` before it, Lloyd
# and CVT nonlinear-CG over-relaxed by 1.8); "old" is the behaviour before them.
VARIANTS = {
    "odt-fixed-point, old (no warm start), 300 steps": (
        "odt",
        "odt-fixed-point",
        dict(
            max_steps=300,
            warm_start=0,
            fix_boundary=True,
            improve_angles=0,
            rebalance_boundary=False,
        ),
    ),
    "odt-fixed-point, no warm start, 200 steps": ("odt", "odt-fixed-point", dict(warm_start=0)),
    "odt-fixed-point, default (100 + 200 steps)": ("odt", "odt-fixed-point", dict()),
    "lbfgs (odt), old (optimistix, no warm start), 200 steps": (
        "odt",
        "lbfgs",
        dict(
            robust=False,
            warm_start=0,
            fix_boundary=True,
            improve_angles=0,
            rebalance_boundary=False,
        ),
    ),
    "lbfgs (odt), default (100 + 200 steps)": ("odt", "lbfgs", dict()),
    "nonlinear-cg (odt), default (100 + 200 steps)": ("odt", "nonlinear-cg", dict()),
    "gradient-descent (odt), default (100 + 200 steps)": ("odt", "gradient-descent", dict()),
    "cvt-lloyd, old (sliding boundary), 300 steps": (
        "cvt",
        "cvt-lloyd",
        dict(
            max_steps=300,
            boundary="slide",
            improve_angles=0,
            rebalance_boundary=False,
            relaxation=1.0,
        ),
    ),
    "cvt-lloyd, default, 300 steps": ("cvt", "cvt-lloyd", dict(max_steps=300)),
    "cvt-lloyd, default, 600 steps": ("cvt", "cvt-lloyd", dict(max_steps=600)),
    "cvt-lloyd, default, 800 steps": ("cvt", "cvt-lloyd", dict(max_steps=800)),
    "lbfgs (cvt), old (optimistix, sliding), 300 steps": (
        "cvt",
        "lbfgs",
        dict(
            max_steps=300,
            robust=False,
            boundary="slide",
            improve_angles=0,
            rebalance_boundary=False,
        ),
    ),
    "lbfgs (cvt), default, 300 steps": ("cvt", "lbfgs", dict(max_steps=300)),
    "nonlinear-cg (cvt), default, 300 steps": ("cvt", "nonlinear-cg", dict(max_steps=300)),
    "nonlinear-cg (cvt), default, 800 steps": ("cvt", "nonlinear-cg", dict(max_steps=800)),
}
SMALL = [
    "odt-fixed-point, no warm start, 200 steps",
    "odt-fixed-point, default (100 + 200 steps)",
]
"""At N < 5000 (the CLI's default job has 2000): the automatic warm start is the host
Lloyd there (`SolverOptions.warm_start`)."""
DEFAULTS_1E5 = [
    "odt-fixed-point, default (100 + 200 steps)",
    "lbfgs (odt), default (100 + 200 steps)",
    "cvt-lloyd, default, 300 steps",
    "lbfgs (cvt), default, 300 steps",
]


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


TARGET = {"cvt": 0.1650, "odt": 0.600}
"""Issue 12's quality target: the largest N E_CVT (CVT) or N_T Q_ODT (ODT)."""
MIN_ANGLE = 30.0
"""The smallest min angle (degrees) of issue 12's quality target."""


def first_at_quality(sol, mesh, energy):
    """The first iteration of the method whose energy meets the quality target (N_T Q <=
    0.600 for ODT, N E <= 0.1650 for CVT; the history is the energy per iteration) with a
    min angle >= 30 degrees; None when never."""
    h = sol.history
    scale = mesh.n_triangles if energy == "odt" else mesh.n_points
    ok = (scale * h["energy"] <= TARGET[energy]) & (h["min_angle_deg"] >= MIN_ANGLE)
    hit = np.flatnonzero(ok)
    return int(hit[0]) if hit.size else None


def _first(first, warm):
    if first is None:
        return "never"
    if first == 0 and warm:
        return f"met by the warm start ({warm})"
    return str(first)


def table(doc):
    metas = doc["meta"] if isinstance(doc["meta"], list) else [doc["meta"]]
    lines = [
        f"Measured {meta['date']}, {meta['cpus']} CPUs ({meta['machine']}), "
        f"Python {meta['python']}; `{meta['command']}`."
        for meta in metas
    ]
    lines += [
        "",
        "| variant | N | seed | N_T·Q_ODT | N·E_CVT | min / max angle | triangles < 20° | "
        "iterations (+ warm start) | first at quality | vertices moved by improve_angles "
        "(– : measured before it) | wall s (the first seed of a size includes compilation) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        warm = r.get("warm_start_steps", 0)
        first = r.get("first_at_quality")
        lines.append(
            f"| {r['variant']} | {r['n']} | {r['seed']} | {r['NTQ_odt']:.4f} | "
            f"{r['NE_cvt']:.5f} | {r['min_angle_deg']:.1f}° / "
            f"{r.get('max_angle_deg', float('nan')):.1f}° | {r['below_20']} | "
            f"{r['iterations']}{f' (+ {warm})' if warm else ''} | "
            f"{_first(first, warm)} | {r.get('improved_vertices', '–')} | {r['wall_s']:.1f} |"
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
    ap.add_argument(
        "--append",
        action="store_true",
        help="add the rows to the results file (a row of the same variant, N and seed is "
        "replaced) and its command to the file's list",
    )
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
            names = args.variants
            if n >= 100_000 and args.variants == list(VARIANTS):
                names = DEFAULTS_1E5
            elif n < 5000 and args.variants == list(VARIANTS):
                names = SMALL
            elif args.variants == list(VARIANTS):
                names = [v for v in VARIANTS if v != SMALL[0]]
            for name in names:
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
                        max_angle_deg=float(np.asarray(dm.angles(m, degrees=True)).max()),
                        warm_start_steps=sum(
                            st["n_steps"]
                            for st in sol.stages or ()
                            if st["stage"].endswith("warm start")
                        ),
                        improved_vertices=sum(
                            st["moved"]
                            for st in sol.stages or ()
                            if st["stage"] == "improve_angles"
                        ),
                        # the run's own energy (N_T Q or N E) and min angle before
                        # improve_angles (None: it did not run)
                        before_improve=next(
                            (
                                (m.n_triangles if energy == "odt" else m.n_points)
                                * st["energy_before"]
                                for st in sol.stages or ()
                                if st["stage"] == "improve_angles"
                            ),
                            None,
                        ),
                        min_angle_before_improve=next(
                            (
                                st["min_angle_before"]
                                for st in sol.stages or ()
                                if st["stage"] == "improve_angles"
                            ),
                            None,
                        ),
                        first_at_quality=first_at_quality(sol, m, energy),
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
    if args.append:
        from _readme import merged

        doc = merged(out, meta, rows, lambda r: (r["variant"], r["n"], r["seed"]))
    write_text_atomic(out, json.dumps(doc, indent=1))
    write_readme(doc)


if __name__ == "__main__":
    main()
