"""ODT and CVT convergence: energy gap against iteration and estimated time (iterations
times the run's mean time per iteration, `time_per_iteration_s`), per method, with and
without flips (``000_6d9cd82716772d5f.txt`` "Basic algorithm"; Liu et al. 2009 for
L-BFGS on CVT)."""

from __future__ import annotations

import diffmesh as dm

from ._common import optimize_summary


NAME = "convergence"


def run(p: dict) -> dict:
    domain = dm.unit_square()
    mesh = dm.initial_mesh(domain, int(p["n"]), kind="random", seed=int(p["seed"]))
    runs = []
    for energy, methods in (("odt", p["odt_methods"]), ("cvt", p["cvt_methods"])):
        for method in methods:
            # the CVT energy is defined by the Delaunay dual: no run without flips
            for flip in p["flips"] if energy == "odt" else ["every"]:
                sol = dm.optimize(
                    mesh,
                    energy,
                    method,
                    max_steps=int(p["max_steps"]),
                    domain=domain,
                    rtol=float(p["rtol"]),
                    flip=flip,
                    chunk=int(p["chunk"]),
                )
                runs.append(
                    {
                        "energy": energy,
                        "method": method,
                        "flip": flip,
                        **optimize_summary(sol, int(p["chunk"])),
                    }
                )
    return {"n": int(p["n"]), "runs": runs}
