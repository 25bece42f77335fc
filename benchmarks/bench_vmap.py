"""Benchmark: a batch of same-shape problems in one compiled call (`jax.vmap`) against
one call per problem.

B jittered meshes of the unit square (same N, hence the same shapes), ODT value+grad
and a full ODT optimisation (`Optimizer.solve`, L-BFGS) for each; throughput per mesh.

Run:  python benchmarks/bench_vmap.py --n 2000 --batch 8 --readme
      python benchmarks/bench_vmap.py --table   (only re-render the README table)

Writes benchmarks/results/vmap.json (`--out` moves it).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def table(doc: dict) -> str:
    """The README table of a results file (benchmarks/README.md, "vmap" markers)."""
    b = doc["batch"]
    vg = doc["value_grad_loop_ms_per_mesh"] / doc["value_grad_vmap_ms_per_mesh"]
    solve = doc["solve_loop_s_per_mesh"] / doc["solve_vmap_s_per_mesh"]
    return "\n".join(
        [
            f"{b} jittered meshes of {doc['n']:,} vertices ({b} seeds), measured "
            f"{doc['meta']['date']}, {doc['meta']['cpus']} CPUs:",
            "",
            f"| operation | one call per mesh | vmap over {b} | throughput gain |",
            "|---|---|---|---|",
            f"| ODT value+grad (ms per mesh) | {doc['value_grad_loop_ms_per_mesh']:.3f} | "
            f"{doc['value_grad_vmap_ms_per_mesh']:.3f} | {vg:.2f}× |",
            f"| `Optimizer.solve`, L-BFGS, {doc['steps']} steps (s per mesh) | "
            f"{doc['solve_loop_s_per_mesh']:.3f} | {doc['solve_vmap_s_per_mesh']:.3f} | "
            f"{solve:.2f}× |",
        ]
    )


def write_readme(doc) -> None:
    from _readme import replace_section

    replace_section("vmap", table(doc))


def timed(fn, repeats):
    import jax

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
    ap.add_argument(
        "--out", default=os.path.join(os.path.dirname(__file__), "results", "vmap.json")
    )
    ap.add_argument("--table", action="store_true", help="only rewrite the README table")
    ap.add_argument("--readme", action="store_true", help="rewrite the README table after")
    args = ap.parse_args()
    if args.table:
        with open(args.out) as fh:
            return write_readme(json.load(fh))
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import diffmesh as dm
    from diffmesh.io import write_text_atomic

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
        "repeats": args.repeats,
        "meta": {
            "machine": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "date": time.strftime("%Y-%m-%d"),
        },
    }
    print(json.dumps(rows, indent=1))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    write_text_atomic(args.out, json.dumps(rows, indent=1))
    print(table(rows))
    if args.readme:
        write_readme(rows)


if __name__ == "__main__":
    main()
