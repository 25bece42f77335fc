"""One experiment run from a config: build, optimise, write every result atomically."""

from __future__ import annotations

import csv
import datetime
import io as _io
import json
import os
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from ._config import build_convex, build_density, build_domain, solver_options
from ._initial import initial_mesh
from ._metrics import mesh_quality
from ._solution import HISTORY_KEYS, Result
from ._solve import default_method, optimize
from .io import write_mesh, write_text_atomic


METRIC_KEYS = (
    "energy",
    "method",
    "n_vertices",
    "n_triangles",
    "iterations",
    "result",
    "initial_energy",
    "final_energy",
    "grad_norm",
    "n_flips_total",
    "min_angle_deg",
    "max_angle_deg",
    "mean_radius_ratio",
    "min_radius_ratio",
    "n_inverted",
    "n_inverted_any_iteration",
    "wall_time_s",
    "compile_time_s",
)


def default_output_dir(name: str, root: str | os.PathLike = "outputs") -> Path:
    """`outputs/<UTC timestamp>-<name>`, made unique with a counter."""
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{stamp}-{name}"
    path, k = base, 1
    while path.exists():
        path = Path(f"{base}-{k}")
        k += 1
    return path


def history_csv(history: dict) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf)
    w.writerow(("iteration",) + HISTORY_KEYS)
    n = len(history["energy"])
    for k in range(n):
        w.writerow([k] + [repr(float(history[key][k])) for key in HISTORY_KEYS])
    return buf.getvalue()


def run_experiment(cfg: DictConfig, output_dir: str | os.PathLike | None = None, *, progress=None):
    """Run the config and write its results into `output_dir`.

    Writes `config.yaml` (resolved), `initial.vtu`, `mesh.vtu`, `history.csv`,
    `metrics.json` and, when `cfg.output.figures`, `initial.png` and `mesh.png`; every
    file through a temporary file and a rename.

    **Arguments:** `cfg`: a validated config (`load_config`); `output_dir`: the folder
    (default `cfg.output_dir`, else a timestamped folder under `outputs/`); `progress`:
    optional callback `(n_steps, energy)`.

    **Returns:** `(metrics dict, output folder)`.
    """
    out = Path(output_dir or cfg.output_dir or default_output_dir(cfg.name))
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    domain = build_domain(cfg)
    mesh = initial_mesh(domain, int(cfg.mesh.n), kind=cfg.mesh.kind, seed=int(cfg.mesh.seed))
    write_mesh(out / "initial.vtu", mesh)
    s = cfg.solver
    sol = optimize(
        mesh,
        s.energy,
        s.method,
        rho=build_density(cfg),
        u=build_convex(cfg) if s.energy == "odt" else None,
        domain=domain,
        chunk=int(s.chunk),
        progress=progress,
        options=solver_options(cfg),
    )
    h = sol.history
    quality = mesh_quality(sol.mesh)
    metrics = {
        "energy": s.energy,
        "method": s.method or default_method(s.energy),
        "n_vertices": int(sol.mesh.n_points),
        "n_triangles": int(sol.mesh.n_triangles),
        "iterations": int(sol.n_steps),
        "result": sol.result_name,
        "initial_energy": float(h["energy"][0]),
        "final_energy": float(h["energy"][-1]),
        "grad_norm": float(h["grad_norm"][-1]),
        "n_flips_total": int(np.sum(h["flips"])),
        **quality,
        "n_inverted_any_iteration": int(np.max(h["n_inverted"])),
        "wall_time_s": float(sol.wall_time_s),
        "compile_time_s": float(sol.compile_time_s),
        "domain": cfg.domain.name,
        "seed": int(cfg.mesh.seed),
    }
    write_mesh(out / "mesh.vtu", sol.mesh)
    write_text_atomic(out / "history.csv", history_csv(h))
    if cfg.output.figures:
        from ._plot import plot_mesh

        label = f"{s.energy.upper()} {metrics['method']}"
        before = mesh_quality(mesh)
        plot_mesh(
            mesh,
            out / "initial.png",
            title=f"initial mesh: {mesh.n_points} vertices, min angle {before['min_angle_deg']:.1f}°",
        )
        plot_mesh(
            sol.mesh,
            out / "mesh.png",
            title=f"{label} after {sol.n_steps} iterations: min angle {quality['min_angle_deg']:.1f}°",
        )
    # last: a folder with metrics.json is a finished run
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    return metrics, out


def run_failed(metrics: dict) -> str | None:
    """Why a finished run counts as failed (exit code 1), or `None`."""
    if metrics["result"] == Result.NONFINITE.name.lower():
        return "the energy became non-finite (the last finite mesh was written)"
    if metrics["n_inverted"] > 0:
        return f"{metrics['n_inverted']} inverted triangles in the final mesh"
    return None
