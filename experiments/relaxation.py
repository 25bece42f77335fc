"""Over-relaxed fixed-point steps (`SolverOptions.relaxation`) for CVT from random starts:
how much of Lloyd's gap to the 0.1650 target (issue 12, N = 1e4) a longer first trial
closes, and for which methods.

Lloyd's map $T(p)_i = c_i$ (``000_6d9cd82716772d5f.txt`` "Centroidal Voronoi
tessellation") damps a mesh's rough modes at once and its smooth ones slowly; the step
$p + \\omega (T(p) - p)$ speeds the smooth ones by up to $\\omega$ and leaves the rough
ones oscillating by $\\omega - 1$ (`FeasibleBacktracking` accepts a trial only if the
energy does not rise, else the plain step). Each case runs from issue 12's start
(`benchmarks/bench_quality.issue_start`: 4 sqrt(N) boundary points, the rest uniform)
with the defaults (`rebalance_boundary` among them) but `relaxation` and `max_steps`.
"""

from __future__ import annotations

import numpy as np

import diffmesh as dm

from .boundary_count import _start


NAME = "relaxation"


def run(p: dict) -> dict:
    sq = dm.unit_square()
    cvt = dm.CVTEnergy(domain=sq)
    rows = []
    for n in p["sizes"]:
        for seed in p["seeds"]:
            # issue 12's start (bench_quality.issue_start): round(4 sqrt(N)) / 4 per side
            start = _start(n, int(round(4 * np.sqrt(n))) // 4, seed)
            for method, omega, steps in p["cases"]:
                sol = dm.optimize(
                    start, "cvt", method, domain=sq, max_steps=int(steps), relaxation=float(omega)
                )
                m = sol.mesh
                alpha = np.asarray(sol.history["step_size"])[1 : sol.n_steps + 1]
                rows.append(
                    {
                        "n": n,
                        "seed": seed,
                        "method": method,
                        "relaxation": float(omega),
                        "steps": int(steps),
                        "iterations": int(sol.n_steps),
                        "relaxed_steps": int(np.sum(alpha > 1.0)),
                        "NE_cvt": m.n_points * float(cvt(m.points, m)),
                        "min_angle_deg": float(dm.min_angle(m, degrees=True)),
                    }
                )
    return {"rows": rows}
