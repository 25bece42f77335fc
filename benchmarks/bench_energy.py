"""Benchmark: energy + gradient, jit-compiled, for ODT (closed form, quadrature) and CVT
(exactly clipped cells), against a plain NumPy vectorised ODT energy + gradient.

Each (method, N) runs in its own process so that its peak resident memory can be
reported (it includes building the mesh). Times are medians over ``--repeats`` calls
after the compiling first call, whose time is reported separately.

Run:  python benchmarks/bench_energy.py --sizes 10000 100000 1000000 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import numpy as np


METHODS = ["numpy-odt", "odt-closed", "odt-quadrature", "cvt-clipped", "cvt-fan"]


def numpy_odt_value_and_grad(points, triangles):
    """$E = \\sum |\\tau|/12 \\sum \\ell^2$ and its gradient, vectorised NumPy (the peer)."""
    p = points[triangles]
    e = np.roll(p, -1, axis=1) - p  # e_k = p_{k+1} - p_k
    area = 0.5 * (e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0])
    s = np.sum(e * e, axis=(1, 2))
    value = np.sum(area * s) / 12.0
    d = np.roll(p, -2, axis=1) - np.roll(p, -1, axis=1)
    grad_area = 0.5 * np.stack([-d[..., 1], d[..., 0]], axis=-1)
    # d s / d p_k = 2 (e_{k-1} - e_k) = 2 (2 p_k - p_{k-1} - p_{k+1})
    grad_s = 2.0 * (np.roll(e, 1, axis=1) - e)
    g = (grad_area * s[:, None, None] + area[:, None, None] * grad_s) / 12.0
    flat = triangles.reshape(-1)
    n = points.shape[0]
    out = np.stack(
        [np.bincount(flat, g[..., 0].reshape(-1), n), np.bincount(flat, g[..., 1].reshape(-1), n)],
        axis=1,
    )
    return value, out


def one(method, n, repeats):
    import equinox as eqx
    import jax

    import diffmesh as dm

    mesh = dm.initial_mesh(dm.unit_square(), n, kind="jittered", seed=0)
    row = {"method": method, "n_points": mesh.n_points, "n_triangles": mesh.n_triangles}
    if method == "numpy-odt":
        pts = np.asarray(mesh.points)
        tri = np.asarray(mesh.triangles)
        fn = lambda: numpy_odt_value_and_grad(pts, tri)
        block = lambda x: x
    else:
        if method == "odt-closed":
            energy = dm.ODTEnergy()
        elif method == "odt-quadrature":
            rho = dm.GaussianBumps([[0.3, 0.6]], [0.2], [4.0])
            energy = dm.ODTEnergy(u=dm.ExpSquaredNorm(1.0), rho=rho, quad_degree=4)
        elif method == "cvt-fan":
            energy = dm.CVTEnergy(domain=dm.unit_square())
        else:  # cvt-clipped: the cell-polygon reference algorithm
            energy = dm.CVTEnergy(domain=dm.unit_square(), max_degree=12, algorithm="polygon")
        vg = eqx.filter_jit(jax.value_and_grad(energy))
        fn = lambda: vg(mesh.points, mesh)
        block = jax.block_until_ready
    t0 = time.perf_counter()
    block(fn())
    row["first_call_s"] = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - t0)
    row["median_s"] = float(np.median(times))
    row["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--methods", nargs="+", default=METHODS, choices=METHODS)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--one", nargs=2, metavar=("METHOD", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--tag", default="energy", help="results file name (and README markers)")
    ap.add_argument(
        "--table",
        action="store_true",
        help="only rewrite the README tables (energy, energy_fan) from their results",
    )
    args = ap.parse_args()
    if args.table:
        with open(os.path.join(args.out, "energy.json")) as fh:
            clipped = json.load(fh)
        write_readme(clipped)
        with open(os.path.join(args.out, "energy_fan.json")) as fh:
            write_readme(json.load(fh), clipped, "energy_fan")
        return
    if args.one:
        print(json.dumps(one(args.one[0], int(args.one[1]), args.repeats)))
        return
    rows = []
    for n in args.sizes:
        for m in args.methods:
            out = subprocess.run(
                [sys.executable, __file__, "--one", m, str(n), "--repeats", str(args.repeats)],
                capture_output=True,
                text=True,
                check=True,
            )
            row = json.loads(out.stdout.strip().splitlines()[-1])
            print(json.dumps(row), flush=True)
            rows.append(row)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"{args.tag}.json")
    doc = {"machine": platform.platform(), "cpus": os.cpu_count(), "rows": rows}
    with open(path + ".tmp", "w") as f:
        json.dump(doc, f, indent=2)
    os.replace(path + ".tmp", path)
    print(table(doc))


def table(doc: dict, clipped: dict | None = None) -> str:
    """The README table of a results file (benchmarks/README.md, "energy" markers; with
    `clipped`, the results holding the cvt-clipped rows, the "energy_fan" table and its
    comparison column). A method run at some sizes but not at others gets a "not run" row
    with its peak memory projected linearly in N."""
    rows = doc["rows"]
    ref = {r["n_points"]: r["median_s"] for r in rows if r["method"] == "numpy-odt"}
    head = (
        "| method | N | T | value+grad (ms) | speed vs NumPy ODT (same run) | first call (s) | "
        "peak RSS (MiB) |"
    )
    lines = [head + (" vs cvt-clipped |" if clipped else ""), "|---|---|---|---|---|---|---|"]
    lines[1] += "---|" if clipped else ""
    clip = {
        r["n_points"]: r for r in (clipped or {}).get("rows", []) if r["method"] == "cvt-clipped"
    }
    sizes = sorted({r["n_points"] for r in rows})
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for n in sizes:
        for m in methods:
            row = [r for r in rows if r["method"] == m and r["n_points"] == n]
            if not row:
                done = [r for r in rows if r["method"] == m and r["n_points"] < n]
                big = max(done, key=lambda r: r["n_points"])
                rss = big["peak_rss_mib"] * n / big["n_points"]
                lines.append(
                    f"| {m} | {n:,} | — | not run | — | — | projected ≈ {round(rss, -3):,.0f} |"
                )
                continue
            r = row[0]
            line = (
                f"| {r['method']} | {r['n_points']:,} | {r['n_triangles']:,} | "
                f"{1e3 * r['median_s']:.2f} | {ref[n] / r['median_s']:.2f}× | "
                f"{r['first_call_s']:.2f} | {r['peak_rss_mib']:.0f} |"
            )
            if clipped:
                c = clip.get(n)
                if r["method"] == "numpy-odt":
                    cell = ""
                elif c is None:
                    cell = "(clipped not run)"
                else:
                    cell = f"{c['median_s'] / r['median_s']:.0f}× faster"
                    if c["peak_rss_mib"] >= 2 * r["peak_rss_mib"]:
                        cell += f", {c['peak_rss_mib'] / r['peak_rss_mib']:.0f}× less memory"
                line += f" {cell} |"
            lines.append(line)
    return "\n".join(lines)


def write_readme(doc: dict, clipped: dict | None = None, tag: str = "energy") -> None:
    from _readme import replace_section

    replace_section(tag, table(doc, clipped))


if __name__ == "__main__":
    main()
