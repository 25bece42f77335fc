"""Regenerate every figure from saved experiment results (running missing experiments).

`python -m paper_figures [--smoke] [--force] [--only NAME ...]` (or `diffmesh figures`).
Figures go to `paper_figures/output/{full,smoke}/*.png`, each written atomically.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import diffmesh as dm
from diffmesh import plot_mesh, save_figure
from experiments import enable_compilation_cache, get


OUT = Path(__file__).resolve().parent / "output"


def _pyplot():
    """matplotlib's pyplot on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _mesh(d):
    return dm.Mesh.from_arrays(np.asarray(d["points"]), np.asarray(d["triangles"]))


def fig_meshes(smoke, force):
    """Meshes before and after each method on the unit square."""
    q = get("quality", smoke, force)
    keys = [k for k in q["meshes"] if k.startswith("square/")]
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 5))
    for ax, key in zip(np.atleast_1d(axes), keys, strict=True):
        m = _mesh(q["meshes"][key])
        row = next(
            r
            for r in q["rows"]
            if key.endswith(f"{r['energy']}/{r['method']}") or key.endswith(r["energy"])
        )
        plot_mesh(m, ax=ax, color_by="none", title=f"{key}: min angle {row['min_angle_deg']:.1f}°")
    fig.suptitle(f"Unit square, {q['n']} vertices: initial mesh and each method's result")
    return fig


def fig_voronoi_density(smoke, force):
    """Voronoi cells of the CVT with a 1:16 density jump, coloured by rho at the site."""
    from matplotlib.collections import PolyCollection

    r = get("density_u", smoke, force)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    pc = PolyCollection(np.asarray(r["cells"]), array=np.asarray(r["rho_at_sites"]), cmap="magma")
    pc.set_edgecolor("k")
    pc.set_linewidth(0.2)
    ax.add_collection(pc)
    fig.colorbar(pc, ax=ax, label="density ρ at the site")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(
        f"CVT cells, ρ = 1 → 16 across x = 1/2: vertex ratio {r['density_ratio']:.2f} "
        f"(asymptotic ρ^1/2 = {r['predicted_ratio']:.0f})"
    )
    return fig


def fig_convergence(smoke, force):
    """Energy gap against iteration and against estimated time, log scale. The time axis
    is an estimate, iterations x the run's mean time per iteration after its first
    (compiling) chunk: the results hold no per-iteration times."""
    c = get("convergence", smoke, force)
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(13, 9))
    for row, energy in enumerate(("odt", "cvt")):
        runs = [r for r in c["runs"] if r["energy"] == energy]
        best = min(min(r["energy_history"]) for r in runs)
        for r in runs:
            e = np.asarray(r["energy_history"])
            gap = (e - best) / best
            gap = np.where(gap > 0, gap, np.nan)  # the best run reaches 0: not drawable
            label = f"{r['method']} (flips: {r['flip']})"
            t = np.arange(len(e)) * r["time_per_iteration_s"]  # an estimate, not measured
            axes[row, 0].semilogy(gap, label=label)
            axes[row, 1].semilogy(t, gap, label=label)
        axes[row, 0].set_xlabel("iteration")
        axes[row, 1].set_xlabel(
            "est. time (s) = iteration × mean s / iteration (after compilation)"
        )
        for ax in axes[row]:
            ax.set_ylabel("relative energy gap (E - E_best) / E_best")
            ax.set_title(f"{energy.upper()}, N = {c['n']}")
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def fig_min_angle_hist(smoke, force):
    """Histogram of the smallest angle of each triangle, per method, on the square."""
    q = get("quality", smoke, force)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    for r in q["rows"]:
        if r["domain"] != "square":
            continue
        ax.hist(
            np.asarray(r["triangle_min_angles"]),
            bins=60,
            range=(0, 60),
            histtype="step",
            label=f"{r['energy']} {r['method']}",
        )
    ax.set_xlabel("smallest angle of a triangle (degrees)")
    ax.set_ylabel("number of triangles")
    ax.set_title(f"Min-angle distribution, unit square, N = {q['n']}")
    ax.legend()
    return fig


def fig_lifting(smoke, force):
    """The lifting map: points on the paraboloid, the lower hull is the Delaunay
    triangulation (``000_6d9cd82716772d5f.txt`` "Lifting map")."""
    plt = _pyplot()
    pts = np.random.default_rng(3).random((25 if smoke else 40, 2)) * 2 - 1
    mesh = dm.delaunay(pts)
    t = np.asarray(mesh.triangles)
    z = np.sum(pts**2, axis=1)
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    ax.plot_trisurf(pts[:, 0], pts[:, 1], z, triangles=t, alpha=0.6, cmap="viridis", edgecolor="k")
    ax.plot_trisurf(
        pts[:, 0], pts[:, 1], np.zeros_like(z), triangles=t, color="w", edgecolor="k", alpha=0.3
    )
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("u = x² + y²")
    ax.set_title("Lifting map: the lower hull of the lifted points projects to the DT")
    return fig


def fig_lawson_flip(smoke, force):
    """One Lawson flip: the illegal diagonal replaced by the legal one."""
    pts = np.array([[0.0, 0.0], [1.0, -0.15], [1.6, 0.9], [0.2, 1.0]])
    bad = dm.Mesh.from_arrays(pts, [[0, 1, 2], [0, 2, 3]])
    good, n = dm.flip_to_delaunay(bad)
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    for ax, m, title in (
        (axes[0], bad, "before: edge (0, 2) is illegal"),
        (axes[1], good, f"after {int(n)} flip: Delaunay"),
    ):
        plot_mesh(m, ax=ax, color_by="min_angle", title=title)
        cc = np.asarray(dm.circumcenters(m.points, m.triangles))
        for c, tri in zip(cc, np.asarray(m.triangles), strict=True):
            r = np.linalg.norm(pts[tri[0]] - c)
            ax.add_patch(_pyplot().Circle(c, r, fill=False, ls="--", lw=0.8))
        ax.set_xlim(-0.6, 2.2)
        ax.set_ylim(-0.9, 1.7)
    return fig


def fig_dt_h(smoke, force):
    """ODT for u = x^T H x: DT_H, elements stretched by sqrt(lambda_max / lambda_min)."""
    a = get("anisotropic", smoke, force)
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    plot_mesh(
        _mesh(a["mesh_isotropic"]),
        ax=axes[0],
        color_by="none",
        title=f"u = |x|²: median x/y extent {a['ratio_isotropic']:.2f}",
    )
    plot_mesh(
        _mesh(a["mesh"]),
        ax=axes[1],
        color_by="none",
        title=f"u = xᵀHx, H = diag(1, {a['stretch'] ** 2:g}): extent {a['ratio_anisotropic']:.2f} "
        f"(predicted {a['predicted_ratio']:g})",
    )
    return fig


def fig_error_rate(smoke, force):
    """Q(T, |x|^2, 1) against N, with the N^(-2/n) slope."""
    r = get("interpolation_rate", smoke, force)
    rows = r["rows"]
    n = np.array([x["n"] for x in rows], float)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.loglog(
        n,
        [x["Q1_random"] for x in rows],
        "o-",
        label=f"random Delaunay (slope {r['slope_random']:.2f})",
    )
    ax.loglog(n, [x["Q1_odt"] for x in rows], "s-", label=f"after ODT (slope {r['slope_odt']:.2f})")
    ref = rows[0]["Q1_odt"] * (n / n[0]) ** -1.0
    ax.loglog(n, ref, "k--", label="N^(-2/n) = N^-1")
    ax.set_xlabel("number of vertices N")
    ax.set_ylabel("Q(T, |x|², 1) = ||f - f_I||_L1")
    ax.set_title("Interpolation error rate (seed 002, Theorems 4.1-4.2)")
    ax.legend()
    return fig


def fig_flip_counts(smoke, force):
    """Lawson flips from DT_H starts versus n, against n(n-1)/2."""
    r = get("flip_counts", smoke, force)
    rows = r["rows"]
    n = np.array([x["n"] for x in rows], float)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.loglog(
        n,
        [x["flips"] for x in rows],
        "o",
        label=f"flips (fitted slope {r['slope_flips_vs_n']:.2f})",
    )
    ns = np.unique(n)
    ax.loglog(ns, ns * (ns - 1) / 2, "k--", label="bound n(n-1)/2")
    ax.set_xlabel("number of points n")
    ax.set_ylabel("Lawson flips to the Delaunay triangulation")
    ax.set_title(f"Flips from DT_H starts, H = diag(1, {r['stretch']:g})")
    ax.legend()
    return fig


def fig_optimality(smoke, force):
    """The DT against random regular triangulations of the same points."""
    r = get("delaunay_optimality", smoke, force)
    keys = list(r["measures"])
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(14, 8))
    for ax, key in zip(axes.ravel(), keys, strict=False):
        m = r["measures"][key]
        ax.hist(np.asarray(m["others"]), bins=30, color="0.6", label="random DT_H")
        ax.axvline(m["delaunay"], color="r", label="Delaunay")
        ax.set_title(
            f"{key}: DT at least as good in {100 * m['fraction_dt_at_least_as_good']:.0f}%"
        )
        ax.set_xlabel(key)
        ax.set_ylabel("count")
        ax.legend(fontsize=7)
    fig.suptitle(f"{r['n']} points, {r['n_random']} other triangulations")
    fig.tight_layout()
    return fig


def fig_gradient_recovery(smoke, force):
    """Error of the gradient recovered by (3.1) against the ODT gradient, log-log: per
    iterate of the loop (and the polished optimum), and per vertex against the exact
    relation $3|\\nabla_{x_i}E|/|\\Omega_i|$ (seed 002, Theorem 3.5)."""
    r = get("gradient_recovery", smoke, force)
    rows = r["iterates"]
    g = np.array([x["grad_norm_inf"] for x in rows])
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    ax = axes[0]
    ax.loglog(g, [x["max_error"] for x in rows], "o-", label="max over interior vertices")
    ax.loglog(g, [x["rms_error"] for x in rows], "s-", label="RMS over interior vertices")
    for key, marker, text in (("start", "kv", "random start"), ("polished", "r*", "polished")):
        ax.loglog(r[key]["grad_norm_inf"], r[key]["max_error"], marker, ms=11, label=text)
    ax.set_xlabel("ODT gradient max |∂E/∂x_i| (interior)")
    ax.set_ylabel("|recovered − ∇f| / max|∇f|")
    ax.set_title(
        f"{r['method']} iterates, N = {r['n']}: slope {r['slope_max_error_vs_grad_norm']:.2f}"
    )
    ax.legend(fontsize=8)
    ax = axes[1]
    lo, hi = np.inf, 0.0
    for key, label in (
        ("start", "random start"),
        ("loop_end", "loop end"),
        ("polished", "polished"),
    ):
        d = r["per_vertex"][key]
        pred, err = np.asarray(d["predicted"]), np.asarray(d["error"])
        keep = (pred > 0) & (err > 0)
        ax.loglog(pred[keep], err[keep], ".", ms=3, label=label)
        lo, hi = min(lo, pred[keep].min()), max(hi, pred[keep].max())
    ax.loglog([lo, hi], [lo, hi], "k--", lw=0.8, label="error = 3|∇E_i| / |Ω_i|")
    ax.set_xlabel("3 |∂E/∂x_i| / (|Ω_i| max|∇f|)")
    ax.set_ylabel("|recovered − ∇f|(x_i) / max|∇f|")
    ax.set_title("per interior vertex: the error is the ODT gradient")
    ax.legend(fontsize=8)
    fig.suptitle(f"Gradient recovery (seed 002, (3.1)), f = {r['function']}")
    fig.tight_layout()
    return fig


def fig_learn_density(smoke, force):
    """$Q(\\mathcal T, f, 1)$ against the triangle count for the uniform, metric, learned
    and $u = f$ ODT meshes with the lower bound of seed 002 Theorem 4.2; the learned and
    metric log-densities; the learning curve."""
    r = get("learn_density", smoke, force)
    rows = r["rows"]
    plt = _pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(20, 5))
    ax = axes[0]
    labels = {
        "a_uniform": "(a) uniform ρ",
        "b_metric": "(b) ρ = (det ∇²f)^{1/2}",
        "c_learned": "(c) learned ρ",
        "d_odt_u_f": "(d) ODT with u = f",
        "e_trace": "(e) ρ = tr ∇²f",
    }
    for key, label in labels.items():
        nt = np.array([row[key]["n_triangles"] for row in rows])
        q = np.array([row[key]["Q"] for row in rows])
        ax.loglog(nt, q, "o", ms=5, label=label, alpha=0.8)
    nt = np.array(sorted({row["a_uniform"]["n_triangles"] for row in rows}))
    ax.loglog(nt, r["bound_NT_Q"] / nt, "k--", lw=1, label="lower bound (Thm 4.2)")
    ax.loglog(nt, r["isotropic_estimate_NT_Q"] / nt, "k:", lw=1, label="isotropic estimate")
    ax.set_xlabel("triangles N_T")
    ax.set_ylabel("Q(T, f, 1) = ||f − f_I||_L¹")
    ax.set_title(f"f = {r['function']}")
    ax.legend(fontsize=8)
    ax = axes[1]
    for key, label in labels.items():
        nt = np.array([row[key]["n_triangles"] for row in rows])
        ratio = np.array([row[key]["NT_Q"] for row in rows]) / r["bound_NT_Q"]
        ax.semilogx(nt, ratio, "o", ms=5, label=label, alpha=0.8)
    ax.axhline(1.0, color="k", ls="--", lw=1)
    ax.axhline(r["isotropic_estimate_NT_Q"] / r["bound_NT_Q"], color="k", ls=":", lw=1)
    ax.set_xlabel("triangles N_T")
    ax.set_ylabel("N_T Q / bound")
    ax.set_title("distance from the asymptotic lower bound")
    ax.legend(fontsize=8)
    learned = np.asarray(r["learned_log_density"])
    metric = np.asarray(r["metric_log_density"])
    lo, hi = min(learned.min(), metric.min()), max(learned.max(), metric.max())
    ax = axes[2]
    im = ax.imshow(learned, origin="lower", vmin=lo, vmax=hi, cmap="viridis")
    where = "in log ρ" if r.get("parametrization", "amplitude") == "log" else "in ρ"
    ax.set_title(f"learned log ρ ({r['n_parameters']} Gaussians {where})")
    ax.contour(metric, colors="w", linewidths=0.8, levels=6)
    fig.colorbar(im, ax=ax, fraction=0.046)
    ax = axes[3]
    hist = r["learning"]["history"]
    ax.plot([h["step"] for h in hist], [h["Q"] for h in hist], "o-", ms=3)
    how = {"gd": "normalised gradient steps", "adam": "Adam"}[r.get("optimizer", "adam")]
    ax.set_xlabel(f"outer step ({how})")
    ax.set_ylabel(f"Q at N = {r['learning']['n_learn']}")
    ax.set_title("learning curve (white contours on the left: log ρ_b)")
    fig.tight_layout()
    return fig


NEEDS = {
    "meshes": ["quality"],
    "voronoi_density": ["density_u"],
    "convergence": ["convergence"],
    "min_angle_hist": ["quality"],
    "lifting": [],
    "lawson_flip": [],
    "dt_h": ["anisotropic"],
    "error_rate": ["interpolation_rate"],
    "flip_counts": ["flip_counts"],
    "optimality": ["delaunay_optimality"],
    "gradient_recovery": ["gradient_recovery"],
    "learn_density": ["learn_density"],
}


def run_missing(names, smoke: bool, force: bool, jobs: int) -> None:
    """Run the experiments the figures need and lack, `jobs` processes at a time (the
    cost of a smoke run is compilation, which is single-threaded: processes overlap it)."""
    import os
    import subprocess
    import sys
    from concurrent.futures import ThreadPoolExecutor

    from experiments._common import results_path

    todo = sorted(
        {e for n in names for e in NEEDS[n] if force or not results_path(e, smoke).is_file()}
    )
    if not todo:
        return

    def one(name):
        cmd = [sys.executable, "-m", "experiments", name] + (["--smoke"] if smoke else [])
        out = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
        if out.returncode != 0:
            raise RuntimeError(f"experiment {name} failed:\n{out.stderr[-2000:]}")
        return out.stdout.strip()

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        for line in pool.map(one, todo):
            print(line)


FIGURES = {
    f.__name__.removeprefix("fig_"): f
    for f in (
        fig_meshes,
        fig_voronoi_density,
        fig_convergence,
        fig_min_angle_hist,
        fig_lifting,
        fig_lawson_flip,
        fig_dt_h,
        fig_error_rate,
        fig_flip_counts,
        fig_optimality,
        fig_gradient_recovery,
        fig_learn_density,
    )
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m paper_figures", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: everything in about a minute")
    ap.add_argument("--force", action="store_true", help="rerun experiments that have results")
    ap.add_argument("--only", nargs="+", choices=sorted(FIGURES), help="just these figures")
    ap.add_argument("--out", default=None, help="figure folder (default paper_figures/output/...)")
    ap.add_argument("--jobs", type=int, default=None, help="experiment processes (default: CPUs)")
    args = ap.parse_args(argv)
    import os

    enable_compilation_cache()
    out = Path(args.out) if args.out else OUT / ("smoke" if args.smoke else "full")
    t0 = time.perf_counter()
    names = args.only or list(FIGURES)
    run_missing(names, args.smoke, args.force, args.jobs or os.cpu_count() or 1)
    for name in names:
        path = save_figure(FIGURES[name](args.smoke, False), out / f"{name}.png")
        print(f"wrote {path}")
    print(f"{len(args.only or FIGURES)} figures in {time.perf_counter() - t0:.1f} s")
    return 0
