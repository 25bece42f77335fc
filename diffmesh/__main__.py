"""`python -m diffmesh`: the built-in default job (until the `diffmesh run` CLI lands).

Builds a 2,000-vertex random mesh of the unit square, scrambles its connectivity with
random flips, restores Delaunay with the jit-compiled Lawson flips and prints the mesh
quality before and after.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import diffmesh as dm


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m diffmesh", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="number of vertices")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the final mesh here (.vtu/.msh/.obj)")
    args = ap.parse_args(argv)
    mesh = dm.initial_mesh(dm.unit_square(), args.n, kind="jittered", seed=args.seed)
    rng = np.random.default_rng(args.seed)
    # Move interior points by 30% of the spacing (keeping every triangle valid): the
    # triangulation stops being Delaunay and the flips have work to do.
    h = np.sqrt(2.0 / (np.sqrt(3.0) * args.n))
    pts = np.asarray(mesh.points)
    free = (np.asarray(mesh.vertex_kind) == dm.VertexKind.INTERIOR)[:, None]
    step = 0.3 * h * rng.standard_normal(pts.shape)
    while True:
        moved = mesh.with_points(np.where(free, pts + step, pts))
        if int(dm.count_inverted(moved)) == 0:
            break
        step *= 0.5
    before = dm.mesh_quality(moved)
    illegal = int(dm.count_illegal(moved))
    t0 = time.perf_counter()
    out, n_flips = dm.flip_to_delaunay(moved)
    n_flips = int(n_flips)
    elapsed = time.perf_counter() - t0
    after = dm.mesh_quality(out)
    print(f"mesh: {out.n_points} vertices, {out.n_triangles} triangles (unit square)")
    print(f"illegal edges before: {illegal}; flips: {n_flips}; after: {int(dm.count_illegal(out))}")
    print(f"flip_to_delaunay (incl. compile): {elapsed:.2f} s")
    for key in before:
        print(f"  {key:>18}: {before[key]:10.4f} -> {after[key]:10.4f}")
    if args.out:
        print(f"wrote {dm.write_mesh(args.out, out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
