"""`python -m diffmesh`: the built-in default job (until the `diffmesh run` CLI lands).

ODT on the unit square: a random 2,000-vertex mesh, optimised by the ODT fixed point with
Delaunay flips after every step, all in one compiled loop; prints the energy and mesh
quality before and after and, with `--out`, writes the final mesh.
"""

from __future__ import annotations

import argparse

import diffmesh as dm


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m diffmesh", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="number of vertices")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--energy", choices=["odt", "cvt"], default="odt")
    ap.add_argument("--method", default=None, choices=list(dm._solve.METHODS))
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--out", default=None, help="write the final mesh here (.vtu/.msh/.obj)")
    args = ap.parse_args(argv)
    domain = dm.unit_square()
    mesh = dm.initial_mesh(domain, args.n, kind="random", seed=args.seed)
    before = dm.mesh_quality(mesh)
    sol = dm.optimize(
        mesh, args.energy, args.method, max_steps=args.max_steps, domain=domain, rtol=1e-8
    )
    after = dm.mesh_quality(sol.mesh)
    h = sol.history
    print(
        f"{args.energy.upper()} on the unit square: {mesh.n_points} vertices, "
        f"{mesh.n_triangles} triangles"
    )
    print(
        f"result: {sol.result_name} after {sol.n_steps} iterations, "
        f"{int(h['flips'].sum())} flips, {sol.wall_time_s:.2f} s "
        f"(compile + first chunk {sol.compile_time_s:.2f} s)"
    )
    print(f"  {'energy':>18}: {h['energy'][0]:10.6g} -> {h['energy'][-1]:10.6g}")
    for key in before:
        print(f"  {key:>18}: {before[key]:10.4f} -> {after[key]:10.4f}")
    if args.out:
        print(f"wrote {dm.write_mesh(args.out, sol.mesh)}")
    # a stalled run still returns its last valid mesh; only a non-finite energy fails
    return 1 if sol.result == dm.Result.NONFINITE else 0


if __name__ == "__main__":
    raise SystemExit(main())
