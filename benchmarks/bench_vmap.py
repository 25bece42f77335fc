"""Benchmark: a batch of same-shape problems in one compiled call (`jax.vmap`) against
one call per problem.

B jittered meshes of the unit square (same N, hence the same shapes), ODT value+grad
and a full ODT optimisation (`Optimizer.solve`, L-BFGS) for each; throughput per mesh.

Run:  python benchmarks/bench_vmap.py --n 2000 --batch 8
"""

from __future__ import annotations

import argparse
import json
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffmesh as dm


def timed(fn, repeats):
    jax.block_until_ready(fn())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    meshes = [
        dm.initial_mesh(dm.unit_square(), args.n, kind="jittered", seed=s)
        for s in range(args.batch)
    ]
    assert len({(m.n_points, m.n_triangles) for m in meshes}) == 1
    batch = jax.tree.map(lambda *x: jnp.stack(x), *meshes)
    energy = dm.ODTEnergy()
    vg = eqx.filter_jit(lambda m: jax.value_and_grad(energy)(m.points, m))
    vvg = eqx.filter_jit(jax.vmap(lambda m: jax.value_and_grad(energy)(m.points, m)))
    loop = timed(lambda: [vg(m) for m in meshes], args.repeats)
    batched = timed(lambda: vvg(batch), args.repeats)
    opt = dm.make_optimizer(
        meshes[0], "odt", "lbfgs", max_steps=args.steps, domain=dm.unit_square()
    )
    solve = eqx.filter_jit(lambda o, m: o.solve(m))
    vsolve = eqx.filter_jit(jax.vmap(lambda o, m: o.solve(m), in_axes=(None, 0)))
    loop_s = timed(lambda: [solve(opt, m) for m in meshes], 1)
    batched_s = timed(lambda: vsolve(opt, batch), 1)
    rows = {
        "n": meshes[0].n_points,
        "batch": args.batch,
        "value_grad_loop_ms_per_mesh": 1e3 * loop / args.batch,
        "value_grad_vmap_ms_per_mesh": 1e3 * batched / args.batch,
        "solve_loop_s_per_mesh": loop_s / args.batch,
        "solve_vmap_s_per_mesh": batched_s / args.batch,
        "steps": args.steps,
    }
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
