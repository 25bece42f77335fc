"""Lawson flips from a bad start versus n, against the n(n-1)/2 bound.

``000_6d9cd82716772d5f.txt`` "Lawson flip algorithm": from any triangulation of n points,
at most n(n-1)/2 flips reach the Delaunay triangulation. The bad start is the
anisotropic Delaunay triangulation $DT_H$ of the same points with $H = \\mathrm{diag}(1, s)$
(a valid triangulation of long thin triangles); the flips run in parallel passes.
"""

from __future__ import annotations

import numpy as np

import diffmesh as dm


NAME = "flip_counts"


def run(p: dict) -> dict:
    rows = []
    H = np.diag([1.0, float(p["stretch"])])
    for n in p["sizes"]:
        for seed in range(int(p["seeds"])):
            pts = np.random.default_rng(seed).random((n, 2))
            bad = dm.delaunay(pts, lift=H)
            out, flips = dm.flip_to_delaunay(bad)
            ref = dm.delaunay(pts)
            same = {tuple(sorted(t)) for t in np.asarray(out.triangles).tolist()} == {
                tuple(sorted(t)) for t in np.asarray(ref.triangles).tolist()
            }
            rows.append(
                {
                    "n": n,
                    "seed": seed,
                    "flips": int(flips),
                    "bound": n * (n - 1) // 2,
                    "reached_delaunay": bool(same),
                    "min_angle_start_deg": float(dm.min_angle(bad, degrees=True)),
                    "min_angle_end_deg": float(dm.min_angle(out, degrees=True)),
                }
            )
    ns = np.array([r["n"] for r in rows], float)
    fl = np.array([r["flips"] for r in rows], float)
    from ._common import slope

    return {"rows": rows, "slope_flips_vs_n": slope(ns, np.maximum(fl, 1)), "stretch": p["stretch"]}
