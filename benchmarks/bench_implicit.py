"""Benchmark: the implicit derivative of the optimised mesh (`dm.optimized_points`),
matrix-free: time, peak memory, and finite differences of re-solving.

For each N, in a fresh process: the ODT energy with the density $\\rho_\\theta = 1 +
\\sum_k e^{\\theta_k} \\exp(-|x - c_k|^2 / 2 s^2)$, `dm.GaussianBumps` on a `--grid` x
`--grid` lattice of centres $c_k$ in $[0.1, 0.9]^2$, $s = 0.12$ ($\\theta$: 25 parameters
by default, $0.5\\,\\xi$ with $\\xi$ standard normal, seed 0; not a `dm.GridDensity`:
its bilinear interpolation has kinks, the energy's gradient jumps where a quadrature
point crosses a grid line, and Newton's convergence stops at that level), the start
`dm.optimize(dm.initial_mesh(dm.unit_square(), N, seed=0), energy, "lbfgs",
max_steps=--steps)`
(the typical use: a mesh `optimize` already optimised; not timed below), and the scalar
$Q(\\theta) = \\|f - f_I\\|_{L^2}$ of the optimised points, $f = \\sin 3x \\cos 2y$
(`dm.interpolation_error`). Timed, medians of `--repeats` calls after a first
(compiling) one:

- forward: `optimized_points(start, energy)` (Newton steps and Hessian-vector
  products reported);
- warm: the forward solve after $\\theta$ changed by $0.01\\,\\xi'$ (same start);
- forward + reverse: `jax.value_and_grad` of $Q$ (all 25 derivatives from one adjoint
  solve); reverse = that minus forward.

Peak memory: the process's peak resident set (`resource.getrusage`), and the same before
the first `optimized_points` call (mesh, `optimize`, imports). Finite differences (the
sizes in `--fd-sizes`): $(Q(\\theta + h e) - Q(\\theta - h e)) / 2h$ with $h = 10^{-3}$,
re-solved with `rtol=1e-12`, for $e$ the unit gradient direction and for the largest
derivative's coordinate, against the implicit $\\nabla Q \\cdot e$.
`--alternative` also times optimistix's L-BFGS (`optx.LBFGS`) on the same forward
problem in block-Jacobi scaled variables (the design comparison; it reads the private
preconditioner `diffmesh._implicit.block_jacobi`).

Pin to one core for the recorded figures (`taskset -c 1`); the results record the CPU
affinity, and the table says when it was one core.

Run:  taskset -c 1 python benchmarks/bench_implicit.py --readme
      python benchmarks/bench_implicit.py --smoke     # N = 500, a few seconds
      python benchmarks/bench_implicit.py --table     # re-render the README table
Writes benchmarks/results/implicit.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time


CHILD = r"""
import json, resource, sys, time
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import diffmesh as dm

n, grid, steps, repeats, fd, alt = (int(a) for a in sys.argv[1:7])
cache, density = sys.argv[7], sys.argv[8]
rng = np.random.default_rng(0)
shape = (grid, grid) if density == "bumps" else (10,)
theta0 = jnp.asarray(0.5 * rng.standard_normal(shape))
theta1 = theta0 + 0.01 * jnp.asarray(rng.standard_normal(shape))
f = lambda x: jnp.sin(3 * x[..., 0]) * jnp.cos(2 * x[..., 1])

c = np.linspace(0.1, 0.9, grid)
centers = np.stack(np.meshgrid(c, c), -1).reshape(-1, 2)

class LogCubic(dm.AbstractDensity):
    # log rho a cubic polynomial in (x, y): 10 coefficients, one exp per point
    c: jax.Array
    def __call__(self, x):
        X, Y = x[..., 0] - 0.5, x[..., 1] - 0.5
        terms = [X**i * Y**j for i in range(4) for j in range(4 - i)]
        return jnp.exp(sum(ci * t for ci, t in zip(self.c, terms)))

def energy(th):
    if density == "bumps":
        return dm.ODTEnergy(rho=dm.GaussianBumps(centers, 0.12, jnp.exp(th).reshape(-1)))
    return dm.ODTEnergy(rho=LogCubic(th))

def rss():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # GiB (ru_maxrss: KiB)

import os, pickle
tag = f"{grid}" if density == "bumps" else density
saved = os.path.join(cache, f"start_{n}_{tag}_{steps}.pkl") if cache != "-" else None
t0 = time.perf_counter()
if saved and os.path.exists(saved):
    with open(saved, "rb") as fh:
        mesh, setup = pickle.load(fh)
else:
    start = dm.optimize(
        dm.initial_mesh(dm.unit_square(), n, seed=0), energy(theta0), "lbfgs", max_steps=steps
    )
    mesh = start.mesh
    setup = dict(setup_s=time.perf_counter() - t0, setup_steps=int(start.n_steps),
                 setup_result=start.result_name)
    if saved:
        with open(saved, "wb") as fh:
            pickle.dump((mesh, setup), fh)
row = dict(n=n, n_points=mesh.n_points, n_free=int(np.sum(np.asarray(mesh.vertex_kind) == 0)),
           n_params=int(np.size(theta0)), density=density,
           hessian="assembled" if getattr(dm.ODTEnergy, "sum_of_triangles", False) else "products",
           **setup, rss_before_gib=rss())

def timed(fn):
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - t, out

def median(fn):
    ts = []
    for _ in range(repeats):
        t, out = timed(fn)
        ts.append(t)
    return float(np.median(ts)), out

fwd = lambda th: dm.optimized_points(mesh, energy(th), full_output=True)
first, sol = timed(lambda: fwd(theta0))
row["forward_s"], sol = median(lambda: fwd(theta0))
row["forward_compile_s"] = first - row["forward_s"]
row["forward_steps"], row["forward_hvp"] = int(sol.n_steps), int(sol.n_hvp)
row["forward_result"] = sol.message or "successful"
row["max_move"] = float(jnp.abs(sol.points - mesh.points).max())
row["warm_s"], sol1 = median(lambda: fwd(theta1))
row["warm_steps"], row["warm_hvp"] = int(sol1.n_steps), int(sol1.n_hvp)

def q(th, rtol=1e-8):
    pts = dm.optimized_points(mesh, energy(th), rtol=rtol, atol=1e-3 * rtol)
    return dm.interpolation_error(mesh.with_points(pts), f, 2)

vg = jax.value_and_grad(q)
first, _ = timed(lambda: vg(theta0))
row["total_s"], (value, grad) = median(lambda: vg(theta0))
row["total_compile_s"] = first - row["total_s"]
row["reverse_s"] = row["total_s"] - row["forward_s"]
row["grad_finite"] = bool(np.all(np.isfinite(np.asarray(grad))))
row["rss_peak_gib"] = rss()
if fd:
    h = 1e-3
    g = np.asarray(grad)
    dirs = {"gradient": g / np.linalg.norm(g)}
    k = np.unravel_index(np.argmax(np.abs(g)), g.shape)
    e = np.zeros_like(g)
    e[k] = 1.0
    dirs["largest"] = e
    for name, e in dirs.items():
        qp = float(q(theta0 + h * e, 1e-12))
        qm = float(q(theta0 - h * e, 1e-12))
        fd_val = (qp - qm) / (2 * h)
        imp = float(np.sum(g * e))
        row[f"fd_{name}"] = fd_val
        row[f"implicit_{name}"] = imp
        row[f"fd_rel_{name}"] = abs(imp - fd_val) / abs(fd_val)
if alt:
    import optimistix as optx
    from diffmesh._implicit import _free_index, block_jacobi, vertex_colouring
    free = _free_index(mesh)
    colour, nc = vertex_colouring(mesh, free)
    y0 = mesh.points[free]
    fe = energy(theta0)
    obj = lambda y: fe(mesh.points.at[free].set(y), mesh)
    _, hvp = jax.linearize(jax.grad(obj), y0)
    inv = block_jacobi(hvp, jnp.asarray(colour), nc, y0)
    lam, vec = jnp.linalg.eigh(inv)
    half = jnp.einsum("nik,nk,njk->nij", vec, jnp.sqrt(lam), vec)  # M^{-1/2}
    ref = sol.points[free]
    for tol in (1e-8, 1e-10):
        @jax.jit
        def lbfgs(z0):
            fz = lambda z, _: obj(jnp.einsum("nij,nj->ni", half, z))
            s = optx.minimise(fz, optx.LBFGS(rtol=tol, atol=1e-2 * tol), z0, max_steps=5000,
                              throw=False)
            return jnp.einsum("nij,nj->ni", half, s.value), s.stats["num_steps"]
        z0 = jnp.linalg.solve(half, y0[..., None])[..., 0]
        first, _ = timed(lambda: lbfgs(z0))
        t, (y, k) = median(lambda: lbfgs(z0))
        row[f"lbfgs_{tol:g}_s"] = t
        row[f"lbfgs_{tol:g}_steps"] = int(k)
        row[f"lbfgs_{tol:g}_err"] = float(jnp.abs(y - ref).max())
print("ROW " + json.dumps(row), flush=True)
"""


def run_child(n, args):
    cmd = [sys.executable, "-c", CHILD, str(n), str(args.grid), str(args.steps)]
    cmd += [str(args.repeats), str(int(n in args.fd_sizes)), str(int(args.alternative))]
    cmd += [args.start_cache or "-", args.density]
    out = subprocess.run(cmd, capture_output=True, text=True)
    rows = [ln[4:] for ln in out.stdout.splitlines() if ln.startswith("ROW ")]
    if out.returncode != 0 or not rows:
        raise SystemExit(f"N={n} failed ({out.returncode}):\n{out.stderr[-4000:]}")
    return json.loads(rows[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 20000, 100000])
    ap.add_argument("--fd-sizes", type=int, nargs="*", default=[1000, 10000])
    ap.add_argument("--grid", type=int, default=5, help="density grid side (grid^2 parameters)")
    ap.add_argument(
        "--density",
        choices=["bumps", "logcubic"],
        default="bumps",
        help="rho_theta: grid^2 Gaussian bumps, or log rho a cubic in (x, y) (10 parameters)",
    )
    ap.add_argument("--append", action="store_true", help="add rows to the results file")
    ap.add_argument("--steps", type=int, default=1000, help="optimize steps for the start")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--alternative", action="store_true", help="also time optx.LBFGS")
    ap.add_argument(
        "--start-cache",
        help="folder that keeps each N's optimised start (pickled mesh), reused when present",
    )
    ap.add_argument("--smoke", action="store_true", help="N = 500 only, no results file")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--table", action="store_true", help="only rewrite the README table")
    ap.add_argument("--readme", action="store_true", help="rewrite the README table after")
    args = ap.parse_args()
    path = os.path.join(args.out, "implicit.json")
    if args.table:
        with open(path) as fh:
            return write_readme(json.load(fh))
    if args.smoke:
        args.sizes, args.fd_sizes, args.steps, args.repeats = [500], [500], 50, 1
    kept, runs = [], []
    if args.append:
        with open(path) as fh:
            old = json.load(fh)
        kept, runs = old["rows"], old.get("runs", [old["meta"]])
    rows = []
    for n in args.sizes:
        row = run_child(n, args)
        print(json.dumps(row), flush=True)
        rows.append(row)
        if not args.smoke:  # after every size: a long run keeps the sizes it finished
            _write(path, kept + rows, args, runs)
    doc = _doc(kept + rows, args, runs)
    print(table(doc))
    if args.readme and not args.smoke:
        write_readme(doc)


def _doc(rows, args, runs=()) -> dict:
    import jax

    affinity = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    meta = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "affinity": affinity,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "repeats": args.repeats,
        "grid": args.grid,
        "command": "python benchmarks/bench_implicit.py " + " ".join(sys.argv[1:]),
    }
    return {"meta": meta, "runs": [*runs, meta], "rows": rows}


def _write(path, rows, args, runs=()) -> dict:
    from diffmesh.io import write_text_atomic

    doc = _doc(rows, args, runs)
    write_text_atomic(path, json.dumps(doc, indent=2) + "\n")
    return doc


_DENSITY = {"bumps": "bumps", "logcubic": "log-cubic"}


def _fd(r, name):
    key = f"fd_rel_{name}"
    return f"{100 * r[key]:.2g} %" if key in r else ""


def table(doc: dict) -> str:
    """The README table of a results file (benchmarks/README.md, "implicit" markers)."""
    lines = []
    for meta in doc.get("runs", [doc["meta"]]):
        cores = meta.get("affinity")
        where = (
            f"{len(cores)} core{'s' if len(cores) != 1 else ''} (affinity {cores})"
            if cores is not None
            else f"{meta['cpus']} CPUs"
        )
        lines.append(
            f"Measured {meta['date']} on {where} of {meta['cpus']} ({meta['machine']}), "
            f"{meta['backend']}, float64, jax {meta['jax']}; medians of {meta['repeats']}; "
            f"`{meta['command']}`."
        )
    lines += [
        "",
        "| N | interior | θ | Hessian | forward (s) | Newton steps / HVPs | warm (s) | "
        "steps / HVPs | "
        "forward + reverse (s) | reverse (s) | compile fwd / fwd+rev (s) | peak RSS (GiB) | "
        "RSS before (GiB) | FD rel. err. (gradient dir.) | FD rel. err. (largest) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        lines.append(
            f"| {r['n_points']:,} | {r['n_free']:,} | {r['n_params']} "
            f"({_DENSITY[r.get('density', 'bumps')]}) | {r.get('hessian', 'products')} | "
            f"{r['forward_s']:.2f} | "
            f"{r['forward_steps']} / {r['forward_hvp']} | {r['warm_s']:.2f} | "
            f"{r['warm_steps']} / {r['warm_hvp']} | {r['total_s']:.2f} | "
            f"{r['reverse_s']:.2f} | {r['forward_compile_s']:.1f} / {r['total_compile_s']:.1f} | "
            f"{r['rss_peak_gib']:.2f} | {r['rss_before_gib']:.2f} | "
            f"{_fd(r, 'gradient')} | {_fd(r, 'largest')} |"
        )
    alt = [r for r in doc["rows"] if any(k.startswith("lbfgs_") for k in r)]
    if alt:
        lines += [
            "",
            "| N | Newton–CG forward (s) | optx.LBFGS rtol 1e-8: s / steps / max error | "
            "rtol 1e-10: s / steps / max error |",
            "|---|---|---|---|",
        ]
        for r in alt:
            cells = [
                f"{r[f'lbfgs_{t}_s']:.2f} / {r[f'lbfgs_{t}_steps']} / {r[f'lbfgs_{t}_err']:.1e}"
                for t in ("1e-08", "1e-10")
            ]
            lines.append(f"| {r['n_points']:,} | {r['forward_s']:.2f} | {' | '.join(cells)} |")
    return "\n".join(lines)


def write_readme(doc) -> None:
    from _readme import replace_section

    replace_section("implicit", table(doc))


if __name__ == "__main__":
    main()
