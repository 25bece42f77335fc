"""Mesh quality per method and domain: min angle, radius-ratio percentiles.

Domains: the unit square, the L-shape and the square with a hole (CVT there uses
interior cells: the mesh-smoothing variant).
"""

from __future__ import annotations

import numpy as np

import diffmesh as dm

from ._common import mesh_dict


NAME = "quality"

DOMAINS = {"square": dm.unit_square, "l_shape": dm.l_shape, "hole": dm.square_with_hole}


def run(p: dict) -> dict:
    rows, meshes = [], {}
    for dname in p["domains"]:
        domain = DOMAINS[dname]()
        mesh = dm.initial_mesh(domain, int(p["n"]), kind="random", seed=0)
        meshes[f"{dname}/initial"] = mesh_dict(mesh)
        rows.append(_row(dname, "initial", "-", mesh, None))
        for energy, method in p["methods"]:
            sol = dm.optimize(
                mesh,
                energy,
                method,
                max_steps=int(p["max_steps"]),
                domain=domain,
                rtol=float(p["rtol"]),
            )
            rows.append(_row(dname, energy, method, sol.mesh, sol))
            meshes[f"{dname}/{energy}/{method}"] = mesh_dict(sol.mesh)
    return {"n": int(p["n"]), "rows": rows, "meshes": meshes}


def _row(dname, energy, method, mesh, sol):
    ang = np.asarray(dm.angles(mesh, degrees=True))
    rr = np.asarray(dm.radius_ratio(mesh))
    return {
        "domain": dname,
        "energy": energy,
        "method": method,
        "result": sol.result_name if sol else "-",
        "iterations": sol.n_steps if sol else 0,
        "min_angle_deg": float(ang.min()),
        "max_angle_deg": float(ang.max()),
        "radius_ratio_p1": float(np.percentile(rr, 1)),
        "radius_ratio_p5": float(np.percentile(rr, 5)),
        "radius_ratio_p50": float(np.percentile(rr, 50)),
        "triangle_min_angles": ang.min(axis=1),
    }
