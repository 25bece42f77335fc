"""Benchmark: seconds to a quality target, ours and two peers, from issue 12's random start.

The start (`bench_quality.issue_start`): 4 sqrt(N) evenly spaced boundary points on the
unit square, the rest uniform, scipy's Delaunay. The target (issue 12): N E_CVT <= 0.1650
for the CVT methods, N_T Q_ODT <= 0.600 for the ODT ones, each with a min angle >= 30
degrees; N E_CVT with cells clipped to the square.

- **ours**: `dm.optimize` with its defaults (`--max-steps` iterations of the method, plus
  the automatic ODT warm start), one compiled call per iteration (`chunk=1`; the host
  round trip per call is counted against us). The first iteration at quality comes from
  the history; its time is measured: the wall clock from the call of `optimize` to the
  end of that iteration's call, so it includes validation, the warm start and every
  compilation. "compile excluded" subtracts the `compile_time_s` of each stage (its
  compilation plus one iteration) and adds that one iteration back at the stage's
  median measured iteration time.
- **CGAL** `lloyd_optimize_mesh_2` (Python bindings, `pip install -e ".[bench]"`) on the
  constrained Delaunay triangulation of the same points with the square's sides as
  constraints (CGAL keeps their vertices fixed), convergence and freeze bounds off. It
  runs in calls of a few iterations (Lloyd has no memory, so k calls of one iteration are
  k iterations), checked after each call at 1..10, 12, 15, 20, 25, 30, 40, ... iterations:
  the first check at quality is an upper bound of the iterations; the seconds are the sum
  of the measured calls up to it. The triangulation's construction is not counted.
  CGAL's Lloyd weights the cells by a density from its sizing field (measured here: from
  the random start at N = 2000 it levels off at N E 0.2017 after 60 iterations, against
  0.1723 for ours), so it keeps much of the start's non-uniform spacing and is not
  expected to reach the uniform target; its row shows what it reaches. Its iteration
  cost grows faster than N (measured, /tmp script: 0.07 s at N = 1e4, 0.54 s at 3e4), so
  at 1e5 `--peer-budget-s` stops it after about a minute.
- **NumPy Jacobi ODT**, the optimesh algorithm: every interior vertex at once to the
  area-weighted mean of its triangles' circumcenters (`odt_update`'s formula for
  uniform rho, ``002_37b963742fc69a97.txt`` §4), circumcenters outside the square moved
  onto it (iFEM's rule for obtuse boundary triangles), then scipy's Delaunay of the new
  points; boundary points fixed. The seconds are the measured sum of the updates and
  re-triangulations (the quality checks between them are not counted).

Run:  python benchmarks/bench_time_to_quality.py --sizes 10000 100000 --seeds 0 1 --peer-budget-s 60
(`--lloyd-steps 800`: our Lloyd's budget, about what it needs at 1e4; the others keep
`--max-steps`).
Writes benchmarks/results/time_to_quality.json and the table in benchmarks/README.md.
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


sys.path.insert(0, os.path.dirname(__file__))

from bench_quality import MIN_ANGLE, TARGET, first_at_quality, issue_start  # noqa: E402

import diffmesh as dm  # noqa: E402


OURS = [("odt", "odt-fixed-point"), ("odt", "lbfgs"), ("cvt", "cvt-lloyd"), ("cvt", "lbfgs")]
CHECKS = [*range(1, 11), 12, 15, 20, 25, 30, 40, 50, 60, 80, 100, 120, 150, 200, 250, 300]


def _min_angles(p, t):
    """Each triangle's smallest angle in degrees (NumPy)."""
    a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]

    def ang(u, v, w):
        x, y = v - u, w - u
        cos = np.sum(x * y, 1) / (np.linalg.norm(x, axis=1) * np.linalg.norm(y, axis=1))
        return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))

    return np.minimum(np.minimum(ang(a, b, c), ang(b, c, a)), ang(c, a, b))


def _ntq(p, t):
    """N_T Q_ODT for u = |x|^2, uniform rho: Q = sum |tau| sum l^2 / 12."""
    a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    area = 0.5 * np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    l2 = np.sum((b - a) ** 2, 1) + np.sum((c - b) ** 2, 1) + np.sum((a - c) ** 2, 1)
    return t.shape[0] * float(np.sum(area * l2) / 12.0)


def ours(start, energy, method, max_steps):
    sq = dm.unit_square()
    ends = []
    t0 = time.perf_counter()
    sol = dm.optimize(
        start,
        energy,
        method,
        domain=sq,
        max_steps=max_steps,
        chunk=1,
        progress=lambda k, e: ends.append((k, time.perf_counter() - t0)),
    )
    total = time.perf_counter() - t0
    h = sol.history
    # the method's mesh, not the start: `rebalance_boundary` changes the triangle count
    # (measured: scaling by the start's understated N_T Q by 0.14 % at 1e4)
    m = sol.mesh
    scale = m.n_triangles if energy == "odt" else m.n_points
    first = first_at_quality(sol, m, energy)
    stages = sol.stages or (dict(wall_time_s=sol.wall_time_s, compile_time_s=sol.compile_time_s),)
    warm = sum(st["n_steps"] for st in stages[:-1])
    k_end = dict(ends)
    t_iter = np.diff([0.0, *[k_end[k] for k in sorted(k_end)]])[1:]
    median_iter = float(np.median(t_iter)) if t_iter.size else float("nan")
    row = dict(
        peer="diffmesh",
        energy=energy,
        method=f"{method} (default{', + warm start' if warm else ''})",
        max_steps=max_steps,
        warm_start_steps=warm,
        iterations=sol.n_steps,
        result=sol.result_name,
        total_s=total,
        compile_s=float(sol.compile_time_s),
        median_iteration_s=median_iter,
        final=float(scale * h["energy"][-1]),
        final_min_angle=float(h["min_angle_deg"][-1]),
        first_at_quality=None,
        seconds=None,
        seconds_compile_excluded=None,
    )
    if first is not None:
        k = first
        # k = 0: met by the warm start, known at the end of the main stage's first call
        s = k_end[max(k, 1)]
        # each stage's compile_time_s is its compilation plus one iteration: take the
        # compilation out, put one median iteration back (one per stage)
        compiled = sum(1 for st in stages if st.get("compile_time_s", 1.0) > 0)
        excl = s - float(sol.compile_time_s) + compiled * median_iter
        row.update(first_at_quality=k, seconds=s, seconds_compile_excluded=excl)
    return row


def _cgal_cdt(pts):
    from CGAL import CGAL_Mesh_2 as M
    from CGAL.CGAL_Kernel import Point_2

    cdt = M.Mesh_2_Constrained_Delaunay_triangulation_2()
    handles = [cdt.insert(Point_2(float(x), float(y))) for x, y in pts]
    for axis, value in ((1, 0.0), (0, 1.0), (1, 1.0), (0, 0.0)):
        on = np.flatnonzero(np.abs(pts[:, axis] - value) < 1e-12)
        on = on[np.argsort(pts[on, 1 - axis])]
        for a, b in zip(on[:-1], on[1:], strict=True):
            cdt.insert_constraint(handles[a], handles[b])
    for f in cdt.finite_faces():
        f.set_in_domain(True)
    return cdt


def _cgal_arrays(cdt):
    index, pts = {}, []
    for v in cdt.finite_vertices():
        index[(v.point().x(), v.point().y())] = len(pts)
        pts.append((v.point().x(), v.point().y()))
    tris = [
        [index[(f.vertex(i).point().x(), f.vertex(i).point().y())] for i in range(3)]
        for f in cdt.finite_faces()
    ]
    return np.asarray(pts), np.asarray(tris)


def cgal(start, max_steps, budget_s=None):
    from CGAL import CGAL_Mesh_2 as M

    sq = dm.unit_square()
    cdt = _cgal_cdt(np.asarray(start.points))
    cvt = dm.CVTEnergy(domain=sq)
    spent, done = 0.0, 0
    for k in [c for c in CHECKS if c <= max_steps]:
        par = M.Mesh_2_parameters()
        par.set_max_iteration_number(k - done)
        par.set_convergence(0.0)
        par.set_freeze_bound(0.0)
        t = time.perf_counter()
        M.lloyd_optimize_mesh_2(cdt, par)
        spent += time.perf_counter() - t
        done = k
        p, tri = _cgal_arrays(cdt)
        mesh = dm.Mesh.from_arrays(p, tri, domain=sq)
        ne = mesh.n_points * float(cvt(mesh.points, mesh))
        ang = float(_min_angles(p, tri).min())
        row = _peer_check("cvt", ne, ang, k, spent)
        if row["seconds"] is not None or (budget_s is not None and spent > budget_s):
            break
    return dict(peer="CGAL 6.0 lloyd_optimize_mesh_2", method="Lloyd (boundary fixed)", **row)


def _peer_check(energy, value, angle, k, spent):
    """A peer's row after its check at `k` iterations and `spent` measured seconds:
    the seconds to quality are set at the first check that meets the target."""
    met = value <= TARGET[energy] and angle >= MIN_ANGLE
    seconds = spent if met else None
    return dict(
        energy=energy,
        final=value,
        final_min_angle=angle,
        iterations=k,
        total_s=spent,
        first_at_quality=k if met else None,
        seconds=seconds,
        # a peer compiles nothing
        seconds_compile_excluded=seconds,
    )


def _delaunay(p):
    """scipy's Delaunay triangles without the zero-area ones Qhull leaves along the
    straight, evenly sampled sides of the square (whose circumcenters are at infinity)."""
    t = scipy.spatial.Delaunay(p).simplices.astype(np.int64)
    a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    cross = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    return t[np.abs(cross) > 1e-12 * np.abs(cross).mean()]


def numpy_odt(start, max_steps, budget_s=None):
    p = np.asarray(start.points, dtype=np.float64).copy()
    t = np.asarray(start.triangles, dtype=np.int64)
    n = p.shape[0]
    kind = np.asarray(start.vertex_kind)
    free = kind == dm.VertexKind.INTERIOR
    ref = start.n_triangles * float(dm.ODTEnergy()(start.points, start))
    assert abs(_ntq(p, t) - ref) <= 1e-9 * ref, "the NumPy ODT energy disagrees with ours"
    spent = 0.0
    for k in range(1, max_steps + 1):
        s = time.perf_counter()
        a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
        e1, e2 = b - a, c - a
        cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        l1, l2 = np.sum(e1 * e1, 1), np.sum(e2 * e2, 1)
        cc = a + np.stack([e2[:, 1] * l1 - e1[:, 1] * l2, e1[:, 0] * l2 - e2[:, 0] * l1], 1) / (
            2.0 * cross[:, None]
        )
        # a circumcenter outside the square (obtuse boundary triangles) is moved onto
        # it, as iFEM's odtmesh2d does: without it the first iteration threw vertices
        # out of the domain (measured at N = 2000: N_T Q 1.29 -> 1.65 -> 1.7e7)
        cc = np.clip(cc, 0.0, 1.0)
        area = 0.5 * np.abs(cross)
        w = np.bincount(t.ravel(), np.repeat(area, 3), minlength=n)
        sx = np.bincount(t.ravel(), np.repeat(area * cc[:, 0], 3), minlength=n)
        sy = np.bincount(t.ravel(), np.repeat(area * cc[:, 1], 3), minlength=n)
        q = np.stack([sx, sy], 1) / w[:, None]
        p = np.where(free[:, None], q, p)
        t = _delaunay(p)
        spent += time.perf_counter() - s
        ntq, ang = _ntq(p, t), float(_min_angles(p, t).min())
        row = _peer_check("odt", ntq, ang, k, spent)
        if row["seconds"] is not None or (budget_s is not None and spent > budget_s):
            break
    return dict(
        peer="NumPy + scipy Delaunay",
        method="Jacobi ODT fixed point, re-triangulated (optimesh's algorithm)",
        **row,
    )


def _s(x):
    return "not reached" if x is None else f"{x:.2f}"


def table(doc):
    metas = doc["meta"] if isinstance(doc["meta"], list) else [doc["meta"]]
    meta = metas[0]
    lloyd = ", ".join(
        sorted(
            {
                str(m["lloyd_steps"])
                for m in metas
                if m.get("lloyd_steps") not in (None, m["max_steps"])
            }
        )
    )
    runs = "; ".join(
        f"{m['date']}, {m['cpus']} CPUs ({m['machine']}), Python {m['python']}: `{m['command']}`"
        for m in metas
    )
    lines = [
        f"Measured {runs}. Target: N·E_CVT ≤ "
        f"{TARGET['cvt']} (CVT) or N_T·Q_ODT ≤ {TARGET['odt']} (ODT) with min angle ≥ "
        f"{MIN_ANGLE:.0f}°, within {meta['max_steps']} iterations ("
        + (f"our Lloyd: {lloyd} in the runs with `--lloyd-steps`; " if lloyd else "")
        + "+ the ODT warm start"
        + (
            f"; a peer stops at its first check after {meta['peer_budget_s']:.0f} s"
            if meta.get("peer_budget_s") is not None
            else ""
        )
        + "). "
        "Seconds are measured (the script's docstring says how); the runs of a size share "
        "one process, so a later seed may reuse compilations of the first ('compile "
        "excluded' takes out what each run compiled). 'vs our Lloyd': the ratio of "
        "seconds with compilation to those of `cvt-lloyd` at the same N and seed ('–' "
        "where either does not reach the target).",
        "",
        "| N | seed | peer | energy | method | iterations to quality | s (with compilation) | "
        "s (compile excluded) | vs our Lloyd | final N·E or N_T·Q | final min angle |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        base = next(
            (
                x
                for x in doc["rows"]
                if x["n"] == r["n"]
                and x["seed"] == r["seed"]
                and x["peer"] == "diffmesh"
                and x["method"].startswith("cvt-lloyd")
            ),
            None,
        )
        ratio = (
            f"{r['seconds'] / base['seconds']:.2f}"
            if r["seconds"] is not None and base is not None and base["seconds"] is not None
            else "–"
        )
        k = r["first_at_quality"]
        its = "not reached" if k is None else str(k)
        if r.get("warm_start_steps") and k is not None:
            its += f" (+ {r['warm_start_steps']} warm start)"
        if k is None:
            its += f" (ran {r['iterations']})"
        lines.append(
            f"| {r['n']} | {r['seed']} | {r['peer']} | {r['energy']} | {r['method']} | {its} | "
            f"{_s(r['seconds'])} | {_s(r['seconds_compile_excluded'])} | {ratio} | "
            f"{r['final']:.4f} | {r['final_min_angle']:.1f}° |"
        )
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument(
        "--lloyd-steps",
        type=int,
        default=None,
        help="iterations for our cvt-lloyd (default: --max-steps); Lloyd needs about 800 at "
        "1e4 to reach the CVT target",
    )
    ap.add_argument(
        "--peer-budget-s",
        type=float,
        default=None,
        help="stop a peer's checks once its measured seconds pass this",
    )
    ap.add_argument("--table", action="store_true", help="only rewrite the README table")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument(
        "--append",
        action="store_true",
        help="add the rows to the results file (a row of the same N, seed, peer and method "
        "is replaced) and its command to the file's list (same --max-steps and budget)",
    )
    args = ap.parse_args()
    args.lloyd_steps = args.lloyd_steps or args.max_steps
    out = os.path.join(args.out, "time_to_quality.json")
    if args.table:
        with open(out) as fh:
            from _readme import replace_section

            replace_section("time_to_quality_peers", table(json.load(fh)))
        return
    if args.append and os.path.exists(out):  # checked before the work, not after it
        with open(out) as fh:
            first = json.load(fh)["meta"]
        first = first[0] if isinstance(first, list) else first
        if (first["max_steps"], first.get("peer_budget_s")) != (args.max_steps, args.peer_budget_s):
            raise SystemExit("--append: --max-steps and --peer-budget-s must match the file's")
    try:
        import CGAL  # noqa: F401

        have_cgal = True
    except ImportError:
        have_cgal = False
        print("CGAL bindings not installed: no CGAL peer", flush=True)
    from diffmesh.io import write_text_atomic

    partial = out + ".partial"
    rows = []
    for n in args.sizes:
        for seed in args.seeds:
            start = issue_start(n, seed)
            runs = [
                (ours, (start, e, m, args.lloyd_steps if m == "cvt-lloyd" else args.max_steps))
                for e, m in OURS
            ]
            if have_cgal:
                runs.append((cgal, (start, args.max_steps, args.peer_budget_s)))
            runs.append((numpy_odt, (start, args.max_steps, args.peer_budget_s)))
            for fn, fargs in runs:
                row = dict(n=n, seed=seed, **fn(*fargs))
                rows.append(row)
                print(json.dumps(row), flush=True)
                # every row as it comes (a long run stopped halfway keeps its rows)
                os.makedirs(args.out, exist_ok=True)
                write_text_atomic(partial, json.dumps(dict(rows=rows), indent=1))
    meta = dict(
        machine=platform.machine(),
        cpus=os.cpu_count(),
        python=platform.python_version(),
        date=time.strftime("%Y-%m-%d"),
        max_steps=args.max_steps,
        lloyd_steps=args.lloyd_steps,
        peer_budget_s=args.peer_budget_s,
        command=" ".join(["benchmarks/bench_time_to_quality.py", *sys.argv[1:]]),
    )
    doc = dict(meta=meta, rows=rows)
    if args.append:
        from _readme import merged

        doc = merged(out, meta, rows, lambda r: (r["n"], r["seed"], r["peer"], r["method"]))
    write_text_atomic(out, json.dumps(doc, indent=1))
    os.remove(partial)
    if os.path.abspath(args.out) == os.path.abspath(
        os.path.join(os.path.dirname(__file__), "results")
    ):
        from _readme import replace_section

        replace_section("time_to_quality_peers", table(doc))


if __name__ == "__main__":
    main()
