"""Interpolation error $Q(\\mathcal T, f, 1) = \\|f - f_I\\|_{L^1}$ against N for $f = \\|x\\|^2$.

``002_37b963742fc69a97.txt`` Theorems 4.1-4.2: for quasi-uniform (and for optimal) meshes
$Q \\sim N^{-2/n}$, slope $-1$ in 2D. Compared: random Delaunay starts and the same meshes
after the ODT fixed point.
"""

from __future__ import annotations

import diffmesh as dm

from ._common import slope


NAME = "interpolation_rate"


def run(p: dict) -> dict:
    domain = dm.unit_square()
    f = dm.SquaredNorm()
    rows = []
    for n in p["sizes"]:
        mesh = dm.initial_mesh(domain, int(n), kind="random", seed=0)
        sol = dm.optimize(
            mesh, "odt", max_steps=int(p["max_steps"]), domain=domain, rtol=float(p["rtol"])
        )
        rows.append(
            {
                "n": int(mesh.n_points),
                "Q1_random": float(dm.interpolation_error(mesh, f, 1)),
                "Q1_odt": float(dm.interpolation_error(sol.mesh, f, 1)),
            }
        )
    ns = [r["n"] for r in rows]
    return {
        "rows": rows,
        "slope_random": slope(ns, [r["Q1_random"] for r in rows]),
        "slope_odt": slope(ns, [r["Q1_odt"] for r in rows]),
        "predicted_slope": -1.0,
    }
