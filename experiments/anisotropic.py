"""Anisotropic Delaunay $DT_H$ and ODT for $u = x^T H x$: long thin elements.

``002_37b963742fc69a97.txt`` §2, Theorem 2.4: for $u = x^T H x$ the optimal connectivity
is $DT_H$, the Delaunay triangulation in the metric of $H$; ODT for that $u$ gives
elements stretched by $\\sqrt{\\lambda_{\\max}/\\lambda_{\\min}}$ along the eigenvector of
the small eigenvalue. Measured: the mean ratio of the x-extent to the y-extent of the
triangles, against that prediction.
"""

from __future__ import annotations

import numpy as np

import diffmesh as dm

from ._common import mesh_dict, optimize_summary


NAME = "anisotropic"


def _extent_ratio(mesh):
    p = np.asarray(mesh.points)[np.asarray(mesh.triangles)]
    ext = p.max(axis=1) - p.min(axis=1)
    return float(np.median(ext[:, 0] / ext[:, 1]))


def run(p: dict) -> dict:
    a = float(p["stretch"])
    H = np.diag([1.0, a * a])
    domain = dm.unit_square()
    mesh = dm.initial_mesh(domain, int(p["n"]), kind="random", seed=0)
    sol = dm.optimize(
        mesh, "odt", u=H, max_steps=int(p["max_steps"]), domain=domain, rtol=float(p["rtol"])
    )
    iso = dm.optimize(
        mesh, "odt", max_steps=int(p["max_steps"]), domain=domain, rtol=float(p["rtol"])
    )
    in_metric = sol.mesh.with_points(np.asarray(sol.mesh.points) * np.array([1.0, a]))
    return {
        "stretch": a,
        "predicted_ratio": a,
        "ratio_anisotropic": _extent_ratio(sol.mesh),
        "ratio_isotropic": _extent_ratio(iso.mesh),
        # the boundary vertices stay at their Euclidean spacing (ODT fixes them), which
        # in the metric of H is `stretch` times too coarse on the vertical sides: the
        # minimum sits there, the median describes the interior
        "min_angle_in_metric_deg": float(dm.min_angle(in_metric, degrees=True)),
        "median_min_angle_in_metric_deg": float(
            np.median(np.asarray(dm.angles(in_metric, degrees=True)).min(axis=1))
        ),
        "median_min_angle_euclidean_deg": float(
            np.median(np.asarray(dm.angles(sol.mesh, degrees=True)).min(axis=1))
        ),
        "illegal_edges_for_H": int(dm.count_illegal(sol.mesh, H)),
        "anisotropic": optimize_summary(sol),
        "mesh": mesh_dict(sol.mesh),
        "mesh_isotropic": mesh_dict(iso.mesh),
    }
