"""Benchmark: repairing a perturbed Delaunay mesh with jit-compiled flips vs Qhull rebuild.

For each N: a random Delaunay mesh of the unit square (``dm.initial_mesh``), its
interior points moved by a small random displacement (a fraction of the local spacing,
small enough that no triangle inverts), then

- one parallel flip pass (``dm.flip_pass``),
- a full flip-to-Delaunay (``dm.flip_to_delaunay``),
- ``scipy.spatial.Delaunay`` from scratch on the same points (the peer),
- ``dm.delaunay`` (lifting map + Qhull ConvexHull, plus validation and tagging).

Times are medians over ``--repeats`` runs after one warm-up (compile) call; compile time
is reported separately.

Run:  python benchmarks/bench_flips.py --sizes 100000 1000000 --repeats 5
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
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def perturbed_mesh(n, perturb, seed=0):
    mesh = dm.initial_mesh(dm.unit_square(), n, kind="jittered", seed=seed)
    rng = np.random.default_rng(seed + 1)
    pts = np.asarray(mesh.points).copy()
    h = np.sqrt(2.0 / (np.sqrt(3.0) * n))
    interior = np.asarray(mesh.vertex_kind) == dm.VertexKind.INTERIOR
    step = perturb * h * rng.standard_normal((n, 2))
    moved = mesh.with_points(np.where(interior[:, None], pts + step, pts))
    scale = 1.0
    while int(dm.count_inverted(moved)) > 0:  # shrink until every triangle stays valid
        scale *= 0.5
        moved = mesh.with_points(np.where(interior[:, None], pts + scale * step, pts))
    return moved, perturb * scale


def run(n, repeats, perturb):
    mesh, used = perturbed_mesh(n, perturb)
    pts = np.asarray(mesh.points)
    row = {"n_points": n, "n_triangles": mesh.n_triangles, "perturbation_h": used}
    row["illegal_edges"] = int(dm.count_illegal(mesh))

    t0 = time.perf_counter()
    jax.block_until_ready(dm.flip_pass(mesh))
    row["compile_pass_s"] = time.perf_counter() - t0
    row["flip_pass_s"], (m1, n1) = _median_time(lambda: dm.flip_pass(mesh), repeats)
    row["flips_first_pass"] = int(n1)

    t0 = time.perf_counter()
    jax.block_until_ready(dm.flip_to_delaunay(mesh))
    row["compile_full_s"] = time.perf_counter() - t0
    row["flip_full_s"], (mf, nf) = _median_time(lambda: dm.flip_to_delaunay(mesh), repeats)
    row["flips_total"] = int(nf)
    assert int(dm.count_illegal(mf)) == 0

    passes, m = 0, mesh
    while True:  # count passes (host loop, for the table only)
        m, k = dm.flip_pass(m, pass_index=passes)
        passes += 1
        if int(k) == 0:
            break
    row["passes"] = passes  # the last one finds nothing

    row["scipy_delaunay_s"], _ = _median_time(lambda: scipy.spatial.Delaunay(pts), repeats)
    row["dm_delaunay_s"], _ = _median_time(lambda: dm.delaunay(pts), max(1, repeats // 2))
    ref = scipy.spatial.Delaunay(pts).simplices
    same = {tuple(sorted(t)) for t in ref.tolist()} == {
        tuple(sorted(t)) for t in np.asarray(mf.triangles).tolist()
    }
    row["same_as_scipy"] = same
    row["ratio_full_vs_scipy"] = row["scipy_delaunay_s"] / row["flip_full_s"]
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--perturb", type=float, default=0.05, help="displacement / spacing")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--table", action="store_true", help="only rewrite the README table")
    ap.add_argument("--readme", action="store_true", help="rewrite the README table after")
    args = ap.parse_args()
    if args.table:
        with open(os.path.join(args.out, "flips.json")) as fh:
            return write_readme(json.load(fh))
    rows = []
    for n in args.sizes:
        row = run(n, args.repeats, args.perturb)
        print(json.dumps(row), flush=True)
        rows.append(row)
    os.makedirs(args.out, exist_ok=True)
    meta = {
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
    }
    path = os.path.join(args.out, "flips.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=2)
    os.replace(tmp, path)
    doc = {"meta": meta, "rows": rows}
    print(table(doc))
    if args.readme:
        write_readme(doc)


def table(doc: dict) -> str:
    """The README table of a results file (benchmarks/README.md, "flips" markers)."""
    lines = [
        "| N | T | illegal edges | 1 pass (ms) | flips in pass 1 | full repair (ms) | passes | "
        "flips | scipy Delaunay (ms) | dm.delaunay (ms) | scipy / repair | compile (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        lines.append(
            f"| {r['n_points']:,} | {r['n_triangles']:,} | {r['illegal_edges']:,} | "
            f"{1e3 * r['flip_pass_s']:.1f} | {r['flips_first_pass']:,} | "
            f"{1e3 * r['flip_full_s']:.1f} | {r['passes']} | {r['flips_total']:,} | "
            f"{1e3 * r['scipy_delaunay_s']:.1f} | {1e3 * r['dm_delaunay_s']:.1f} | "
            f"**{r['ratio_full_vs_scipy']:.1f}×** | {r['compile_full_s']:.2f} |"
        )
    return "\n".join(lines)


def write_readme(doc) -> None:
    from _readme import replace_section

    replace_section("flips", table(doc))


if __name__ == "__main__":
    main()
