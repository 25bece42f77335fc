"""Shared plumbing of the experiments: parameters from `configs/experiments/NAME.yaml`
(a `full` and a `smoke` section), results saved atomically as JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

import diffmesh as dm
from diffmesh.io import write_text_atomic


ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = ROOT / "configs" / "experiments"
RESULTS_DIR = ROOT / "experiments" / "results"  # DIFFMESH_RESULTS overrides


def params(name: str, smoke: bool) -> dict:
    cfg = OmegaConf.load(CONFIG_DIR / f"{name}.yaml")
    return OmegaConf.to_container(cfg["smoke" if smoke else "full"], resolve=True)


def results_path(name: str, smoke: bool) -> Path:
    import os

    root = Path(os.environ.get("DIFFMESH_RESULTS", RESULTS_DIR))
    return root / ("smoke" if smoke else "full") / f"{name}.json"


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if hasattr(x, "shape") and x.shape == ():  # a JAX scalar
        return float(x)
    return x


def save(name: str, smoke: bool, result: dict) -> Path:
    path = results_path(name, smoke)
    write_text_atomic(path, json.dumps(_plain(result), indent=1) + "\n")
    return path


def load(name: str, smoke: bool) -> dict | None:
    path = results_path(name, smoke)
    return json.loads(path.read_text()) if path.is_file() else None


def slope(x, y) -> float:
    """Least-squares slope of log y against log x."""
    return float(np.polyfit(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)), 1)[0])


def mesh_dict(mesh) -> dict:
    """Points and triangles as lists, for figures."""
    return {"points": np.asarray(mesh.points), "triangles": np.asarray(mesh.triangles)}


def optimize_summary(sol, chunk: int | None = None) -> dict:
    """The numbers an experiment keeps of a `Solution`. With the `chunk` the run used,
    the time per iteration excludes the first (compiling) chunk."""
    h = sol.history
    q = dm.mesh_quality(sol.mesh)
    if chunk is not None and sol.n_steps > chunk:
        per = (sol.wall_time_s - sol.compile_time_s) / (sol.n_steps - chunk)
    else:
        per = sol.wall_time_s / max(sol.n_steps, 1)
    return {
        "result": sol.result_name,
        "iterations": sol.n_steps,
        "energy_history": h["energy"],
        "grad_norm": h["grad_norm"],
        "flips": h["flips"],
        "min_angle_history": h["min_angle_deg"],
        "n_inverted_any_iteration": int(h["n_inverted"].max()),
        "wall_time_s": sol.wall_time_s,
        "compile_time_s": sol.compile_time_s,
        "time_per_iteration_s": per,
        **q,
    }
