"""Benchmark: point location and nearest vertex (`dm.locate`, `dm.nearest_vertex`)
against scipy's `Delaunay.find_simplex` and `cKDTree.query`, in the same run.

For each N: the random Delaunay mesh `dm.initial_mesh(dm.unit_square(), N, seed=0)` and
`--queries` points uniform in the unit square (all inside). scipy gets its index built
beforehand and not timed: `scipy.spatial.Delaunay` of the same points (the same
triangles) with its barycentric transforms filled in, and `cKDTree` (its build time is
reported). Ours builds its grid inside every call, and that is timed. Times are medians
over ``--repeats`` calls; our first call (compilation) is reported separately. The
answers are checked against scipy's: every located triangle contains its query and
scipy finds the same set inside, and the nearest distances equal cKDTree's.

Run:  python benchmarks/bench_locate.py --sizes 100000 --queries 1000000 --repeats 5
      python benchmarks/bench_locate.py --smoke   # tiny sizes, a few seconds
      python benchmarks/bench_locate.py --table   # re-render the README table
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np
import scipy.spatial

import diffmesh as dm


def _median_time(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def scipy_delaunay(points):
    """`scipy.spatial.Delaunay(points)` with its barycentric transforms filled in by the
    closed-form inverse of the 2 x 2 matrices (the same values to rounding). scipy
    computes them on first use with LAPACK calls per triangle, which with XLA's threads
    in the same process took over a second for a hundred triangles on the 2-core VM;
    that is index building, not the query the benchmark times."""
    d = scipy.spatial.Delaunay(points)
    v = d.points[d.simplices]
    r = v[:, 2]
    a, b = v[:, 0] - r, v[:, 1] - r
    det = a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]
    inv = np.stack([np.stack([b[:, 1], -b[:, 0]], 1), np.stack([-a[:, 1], a[:, 0]], 1)], 1)
    d._transform = np.concatenate([inv / det[:, None, None], r[:, None, :]], axis=1)
    return d


def run(n, n_queries, repeats):
    mesh = dm.initial_mesh(dm.unit_square(), n, seed=0)
    pts = np.asarray(mesh.points)
    tri = np.asarray(mesh.triangles)
    queries = np.random.default_rng(1).random((n_queries, 2))
    q = jax.numpy.asarray(queries)
    row = {"n_points": mesh.n_points, "n_triangles": mesh.n_triangles, "n_queries": n_queries}

    t0 = time.perf_counter()
    jax.block_until_ready(dm.locate(mesh, q))
    first = time.perf_counter() - t0
    row["locate_s"], (t, lam) = _median_time(lambda: dm.locate(mesh, q), repeats)
    row["locate_compile_s"] = first - row["locate_s"]
    t0 = time.perf_counter()
    jax.block_until_ready(dm.nearest_vertex(mesh, q))
    first = time.perf_counter() - t0
    row["nearest_s"], near = _median_time(lambda: dm.nearest_vertex(mesh, q), repeats)
    row["nearest_compile_s"] = first - row["nearest_s"]

    d = scipy_delaunay(pts)
    row["same_triangles"] = {tuple(sorted(x)) for x in d.simplices.tolist()} == {
        tuple(sorted(x)) for x in tri.tolist()
    }
    row["scipy_find_simplex_s"], simplex = _median_time(lambda: d.find_simplex(queries), repeats)
    t0 = time.perf_counter()
    tree = scipy.spatial.cKDTree(pts)
    row["kdtree_build_s"] = time.perf_counter() - t0
    row["kdtree_query_s"], (dist, _) = _median_time(lambda: tree.query(queries), repeats)

    t, lam = np.asarray(t), np.asarray(lam)
    inside = t >= 0
    p = pts[tri[t[inside]]]
    back = np.einsum("qk,qkd->qd", lam[inside], p)
    row["located_all"] = bool(inside.all())
    row["same_inside_as_scipy"] = bool(np.array_equal(inside, simplex >= 0))
    row["max_barycentric_residual"] = float(np.abs(back - queries[inside]).max())
    row["min_barycentric"] = float(lam[inside].min())
    ours = np.linalg.norm(pts[np.asarray(near)] - queries, axis=1)
    row["max_nearest_distance_diff"] = float(np.abs(ours - dist).max())
    row["locate_speedup"] = row["scipy_find_simplex_s"] / row["locate_s"]
    row["nearest_speedup"] = row["kdtree_query_s"] / row["nearest_s"]
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000], help="vertex counts")
    ap.add_argument("--queries", type=int, default=1_000_000, help="queries per size")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: 2,000 vertices, 10^4 queries")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--table", action="store_true", help="only rewrite the README table")
    ap.add_argument("--readme", action="store_true", help="rewrite the README table after")
    args = ap.parse_args()
    path = os.path.join(args.out, "locate.json")
    if args.table:
        with open(path) as fh:
            return write_readme(json.load(fh))
    if args.smoke:
        args.sizes, args.queries, args.repeats = [2000], 10_000, 3
    rows = []
    for n in args.sizes:
        row = run(n, args.queries, args.repeats)
        print(json.dumps(row), flush=True)
        rows.append(row)
    meta = {
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "repeats": args.repeats,
    }
    doc = {"meta": meta, "rows": rows}
    if args.smoke:
        print(table(doc))
        return
    from diffmesh.io import write_text_atomic

    write_text_atomic(path, json.dumps(doc, indent=2) + "\n")
    print(table(doc))
    if args.readme:
        write_readme(doc)


def table(doc: dict) -> str:
    """The README table of a results file (benchmarks/README.md, "locate" markers)."""
    lines = [
        "| N | T | queries | `locate` (ms) | scipy `find_simplex` (ms) | speed-up | "
        "`nearest_vertex` (ms) | `cKDTree.query` (ms) | speed-up | compile (s) | "
        "cKDTree build (ms) | agrees with scipy |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        agree = (
            r["located_all"]
            and r["same_inside_as_scipy"]
            and r["max_nearest_distance_diff"] <= 1e-12
            and r["min_barycentric"] >= -1e-13
        )
        lines.append(
            f"| {r['n_points']:,} | {r['n_triangles']:,} | {r['n_queries']:,} | "
            f"{1e3 * r['locate_s']:.1f} | {1e3 * r['scipy_find_simplex_s']:.1f} | "
            f"**{r['locate_speedup']:.1f}×** | {1e3 * r['nearest_s']:.1f} | "
            f"{1e3 * r['kdtree_query_s']:.1f} | **{r['nearest_speedup']:.1f}×** | "
            f"{r['locate_compile_s']:.2f} / {r['nearest_compile_s']:.2f} | "
            f"{1e3 * r['kdtree_build_s']:.1f} | {'yes' if agree else 'NO'} |"
        )
    return "\n".join(lines)


def write_readme(doc) -> None:
    from _readme import replace_section

    replace_section("locate", table(doc))


if __name__ == "__main__":
    main()
