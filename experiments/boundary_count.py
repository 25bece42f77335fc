"""CVT from random starts: how much of the gap to the 0.1650 target (issue 12, N = 1e4) is
the number of boundary vertices the start puts on each side.

Issue 12's start puts $k = \\lfloor 4\\sqrt N \\rceil / 4$ evenly spaced vertices on each side of
the unit square (spacing $1/k$), the rest uniform inside. The hexagonal lattice of $N$
points in the unit square has spacing $h = (2 / (\\sqrt3 N))^{1/2}$ (``000_6d9cd82716772d5f.txt``
"Centroidal Voronoi tessellation": the optimal CVT cells are regular hexagons), and
$1/k < h$ at every $N$ (7 % denser at $N = 10^4$: 0.0100 against 0.01075). No method moves a
vertex between the boundary and the interior, so the boundary keeps that density. The
experiment runs the same method from the issue's start and from a start with
$k = \\lfloor 1/h \\rceil$ per side (the same interior random points, as many as make
$N$), and records $N E$ and the min angle of each.
"""

from __future__ import annotations

import numpy as np
import scipy.spatial

import diffmesh as dm


NAME = "boundary_count"


def _start(n: int, per_side: int, seed: int) -> dm.Mesh:
    t = np.linspace(0, 1, per_side, endpoint=False)
    z, o = 0 * t, 1 + 0 * t
    b = np.concatenate([np.stack(c, 1) for c in ((t, z), (o, t), (1 - t, o), (z, 1 - t))])
    pts = np.concatenate([b, np.random.default_rng(seed).random((n - len(b), 2))])
    return dm.Mesh.from_arrays(pts, scipy.spatial.Delaunay(pts).simplices, domain=dm.unit_square())


def run(p: dict) -> dict:
    sq = dm.unit_square()
    cvt = dm.CVTEnergy(domain=sq)
    rows = []
    for n in p["sizes"]:
        h = float(np.sqrt(2.0 / (np.sqrt(3.0) * n)))
        starts = {"issue": int(round(4 * np.sqrt(n))) // 4, "hexagonal": int(round(1.0 / h))}
        for seed in p["seeds"]:
            for method in p["methods"]:
                for name, k in starts.items():
                    # the start's count is what is measured: `rebalance_boundary`
                    # (the default since) would give both starts the hexagonal one
                    sol = dm.optimize(
                        _start(n, k, seed),
                        "cvt",
                        method,
                        domain=sq,
                        max_steps=int(p["steps"]),
                        rebalance_boundary=False,
                    )
                    m = sol.mesh
                    rows.append(
                        {
                            "n": n,
                            "seed": seed,
                            "method": method,
                            "start": name,
                            "per_side": k,
                            "boundary_spacing": 1.0 / k,
                            "hexagonal_spacing": h,
                            "iterations": int(sol.n_steps),
                            "NE_cvt": n * float(cvt(m.points, m)),
                            "min_angle_deg": float(dm.min_angle(m, degrees=True)),
                        }
                    )
    return {"rows": rows, "steps": int(p["steps"])}
