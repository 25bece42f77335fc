"""Non-uniform density and a general convex $u$.

CVT with $\\rho$ jumping from 1 to 16 across $x = 1/2$: the point density of an optimal
CVT scales like $\\rho^{d/(d+2)} = \\rho^{1/2}$ in 2D (Gersho's conjecture, proved in 2D),
so the asymptotic ratio of vertex counts between equal high- and low-$\\rho$ areas is 4.
ODT for $u = \\exp(\\|x\\|^2/10)$ on $[-5, 5]^2$ (``000_6d9cd82716772d5f.txt``
"Generalization"): converges, and its final connectivity is $DT_u$.
"""

from __future__ import annotations

import numpy as np

import diffmesh as dm

from ._common import mesh_dict, optimize_summary


NAME = "density_u"


def run(p: dict) -> dict:
    domain = dm.unit_square()
    rho = dm.TanhFront(normal=(1.0, 0.0), offset=0.5, width=0.02, low=1.0, high=16.0)
    mesh = dm.initial_mesh(domain, int(p["n_cvt"]), kind="jittered", seed=0)
    sol = dm.optimize(
        mesh,
        "cvt",
        p["cvt_method"],
        max_steps=int(p["max_steps"]),
        domain=domain,
        rho=rho,
        rtol=float(p["rtol"]),
        quad_degree=6,
    )
    x = np.asarray(sol.mesh.points)[:, 0]
    inner = np.asarray(sol.mesh.vertex_kind) == dm.VertexKind.INTERIOR
    left = int(np.sum(inner & (x > 0.05) & (x < 0.4)))
    right = int(np.sum(inner & (x > 0.6) & (x < 0.95)))
    rho_sites = np.asarray(rho(sol.mesh.points))
    cells = dm.CVTEnergy(rho=rho, domain=domain).cells(sol.mesh)

    u = dm.ExpSquaredNorm(10.0)
    box = dm.rectangle(-5.0, -5.0, 5.0, 5.0)
    m2 = dm.initial_mesh(box, int(p["n_odt"]), kind="random", seed=0)
    s2 = dm.optimize(
        m2, "odt", u=u, max_steps=int(p["max_steps"]), domain=box, rtol=float(p["rtol"])
    )
    r = np.linalg.norm(np.asarray(s2.mesh.points), axis=1)
    return {
        "cvt": optimize_summary(sol),
        "count_low_rho": left,
        "count_high_rho": right,
        "density_ratio": right / max(left, 1),
        "predicted_ratio": 4.0,
        "mesh_cvt": mesh_dict(sol.mesh),
        "rho_at_sites": rho_sites,
        "cells": np.asarray(cells.polygons),
        "odt_exp_u": optimize_summary(s2),
        "odt_exp_u_illegal_edges_for_u": int(dm.count_illegal(s2.mesh, u)),
        "odt_exp_u_vertices_inside_r2": int(np.sum(r < 2.0)),
        "odt_exp_u_vertices_outside_r4": int(np.sum(r > 4.0)),
        "mesh_odt": mesh_dict(s2.mesh),
    }
