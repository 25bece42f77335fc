"""The Delaunay triangulation against other triangulations of the same points.

Claims checked (every value of the DT at least as good as every other triangulation):
max-min angle (``000_6d9cd82716772d5f.txt`` "Delaunay triangulation"), the interpolation
error $Q(\\mathcal T, \\|x\\|^2, p)$ for $p = 1, 2, \\infty$ (``002_37b963742fc69a97.txt``
Theorem 2.1), Rajan's max min-containment radius and weighted edge sum
(``001_29beb783ef663dcb.txt`` Theorems 3-4). The other triangulations are $DT_H$ for random
SPD matrices $H$ (regular triangulations of the same points).
"""

from __future__ import annotations

import numpy as np

import diffmesh as dm


NAME = "delaunay_optimality"


def _measures(mesh):
    f = dm.SquaredNorm()
    return {
        "min_angle_deg": float(dm.min_angle(mesh, degrees=True)),
        "Q1": float(dm.interpolation_error(mesh, f, 1)),
        "Q2": float(dm.interpolation_error(mesh, f, 2)),
        "Qinf": float(dm.interpolation_error(mesh, f, float("inf"))),
        "max_min_containment_radius": float(dm.max_min_containment_radius(mesh)),
        "weighted_edge_sum": float(dm.weighted_edge_sum(mesh)),
    }


MAXIMISED = {"min_angle_deg"}


def run(p: dict) -> dict:
    rng = np.random.default_rng(int(p["seed"]))
    pts = rng.random((int(p["n"]), 2))
    dt = _measures(dm.delaunay(pts))
    others = []
    for _ in range(int(p["n_random"])):
        a = rng.normal(size=(2, 2))
        H = a @ a.T + float(p["min_eig"]) * np.eye(2)
        others.append(_measures(dm.delaunay(pts, lift=H)))
    summary = {}
    for key, v in dt.items():
        vals = np.array([o[key] for o in others])
        tol = 1e-12 * max(abs(v), 1e-300)
        better = vals <= v + tol if key in MAXIMISED else vals >= v - tol
        summary[key] = {
            "delaunay": v,
            "others": vals,
            "fraction_dt_at_least_as_good": float(better.mean()),
        }
    return {"n": int(p["n"]), "n_random": int(p["n_random"]), "measures": summary}
