"""Benchmark: milliseconds per iteration of the compiled loop, this commit against older
code (`--extra "LABEL=PATH"`, a worktree of an older commit first on `PYTHONPATH`) or
against this commit under another environment (`--env "LABEL=VAR=VALUE"`, e.g.
`DIFFMESH_XLA_DEFAULTS=0`: without the compiler flag `import diffmesh` adds), each
variant in a fresh process, alternating, in the same run.

For each N: one random mesh of the unit square (`dm.initial_mesh(kind="random",
seed=0)`, no warm start), and the four methods of `bench_scale.py` (ODT fixed point, ODT
L-BFGS, CVT Lloyd, CVT L-BFGS; cells clipped to the square). Each method is initialised
and compiled once (not timed), then runs `--chunks` chunks of `--steps` iterations
(`rtol = 1e-30`: none stops early unless its energy stops changing), each chunk one call
of the compiled loop. The time per iteration is the chunk's wall time over the
iterations it made; a row reports the median over every chunk of every repeat. Each
variant keeps its own persistent compilation cache for the run (a temporary folder), so
only the first repeat compiles.

Why: a change to the loop's program (a constant becoming a traced value, a new tolerance
in a comparison) can cost per iteration while leaving every result bit-identical; this
measures it against the code before, on the same machine in the same hour.

Run:  python benchmarks/bench_iteration_ab.py --sizes 10000 100000 --extra "before=/tmp/wt"
      python benchmarks/bench_iteration_ab.py --env "no flag=DIFFMESH_XLA_DEFAULTS=0" \
          --tag iteration_xla
Writes benchmarks/results/iteration_ab.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


# the shared helpers beside this script (`benchmarks/_readme.py`), also when a test
# loads the script by its path
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _readme import (  # noqa: E402
    env_flags,
    env_variants,
    extra_flags,
    first_on_path,
    measured_on,
    run_meta,
    save,
)


ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "iteration_ab.json"
METHODS = (
    ("odt", "odt-fixed-point"),
    ("odt", "lbfgs"),
    ("cvt", "cvt-lloyd"),
    ("cvt", "lbfgs"),
)

CHILD = r"""
import json, sys, time
import jax, numpy as np
import diffmesh as dm
from diffmesh import _solve

compiled = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, secs, **_: compiled.append(secs)
    if event == "/jax/core/compile/backend_compile_duration" else None
)
n, steps, chunks = (int(a) for a in sys.argv[1:4])
methods = json.loads(sys.argv[4])
domain = dm.unit_square()
mesh = dm.initial_mesh(domain, n, kind="random", seed=0)
out = []
for energy, method in methods:
    options = dm.SolverOptions(max_steps=steps * (chunks + 1), rtol=1e-30, warm_start=0)
    opt = _solve.make_optimizer(mesh, energy, method, domain=domain, options=options)
    carry = _solve._jit_init(
        opt, mesh, _solve._host_evaluation(opt, mesh), _solve._host_targets(opt, mesh)
    )
    # the first chunk compiles (or reads the cache) and is not timed; XLA's seconds in it
    compiled.clear()
    carry = _solve._jit_run(opt, carry, np.int32(steps))
    jax.block_until_ready(carry.k)
    compile_s = sum(compiled)
    ms = []
    for _ in range(chunks):
        k0 = int(carry.k)
        t0 = time.perf_counter()
        carry = _solve._jit_run(opt, carry, np.int32(k0 + steps))
        k1 = int(jax.block_until_ready(carry.k))
        if k1 > k0:
            ms.append(1e3 * (time.perf_counter() - t0) / (k1 - k0))
    out.append(dict(energy=energy, method=method, ms=ms, steps=int(carry.k), compile_s=compile_s))
xla = dm.xla_defaults() if hasattr(dm, "xla_defaults") else None
print(json.dumps(dict(source=dm.__file__, methods=out, xla=xla)))
"""


def _rounded(v):
    return None if v is None else round(v, 3)


def table(doc: dict) -> str:
    meta = doc["meta"]
    codes = list(dict.fromkeys(r["code"] for r in doc["rows"]))
    methods = [tuple(m) for m in meta.get("methods", METHODS)]
    by = {(r["n"], r["energy"], r["method"], r["code"]): r for r in doc["rows"]}
    # XLA's seconds compiling the loop, first repeat (files written before 2026-12-23 lack it)
    with_compile = any(r.get("compile_s") is not None for r in doc["rows"])
    lines = [
        measured_on(meta)
        + f", `python benchmarks/bench_iteration_ab.py --sizes {' '.join(map(str, meta['sizes']))}"
        + f" --steps {meta['steps']} --chunks {meta['chunks']} --repeats {meta['repeats']}"
        + (
            ""
            if methods == list(METHODS)
            else " --methods " + " ".join(f"{e}:{m}" for e, m in methods)
        )
        + ("" if meta.get("tag", "iteration_ab") == "iteration_ab" else f" --tag {meta['tag']}")
        + extra_flags(meta)
        + env_flags(meta)
        + "`; median ms per iteration over every chunk of every repeat (all chunks in the "
        "file)"
        + (
            "; compile s: XLA's seconds in the loop's first call, first repeat."
            if with_compile
            else "."
        ),
        "",
        "| N | method | "
        + " | ".join(codes)
        + " | ratio (this commit ÷ "
        + codes[-1]
        + ") |"
        + "".join(f" compile s, {c} |" for c in codes if with_compile),
        "|---|---|" + "---|" * (len(codes) + 1) + "---|" * (len(codes) if with_compile else 0),
    ]
    for n in meta["sizes"]:
        for energy, method in methods:
            rows = [by[(n, energy, method, c)] for c in codes]
            cells = [r["median_ms"] for r in rows]
            ratio = cells[0] / cells[-1]
            lines.append(
                f"| {n:,} | {method} ({energy}) | "
                + " | ".join(f"{v:.2f}" for v in cells)
                + f" | {ratio:.3f} |"
                + "".join(
                    f" {r['compile_s']:.2f} |" if r.get("compile_s") is not None else " – |"
                    for r in rows
                    if with_compile
                )
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--steps", type=int, default=5, help="iterations per timed chunk")
    ap.add_argument("--chunks", type=int, default=6, help="timed chunks per method")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--readme", action="store_true", help="write the README table too")
    ap.add_argument("--table", action="store_true", help="only re-render the saved table")
    ap.add_argument("--extra", action="append", default=[], help="LABEL=PATH: older code")
    ap.add_argument(
        "--env", action="append", default=[], help="LABEL=VAR=VALUE: this code, VAR=VALUE set"
    )
    ap.add_argument(
        "--methods", nargs="+", default=None, help="ENERGY:METHOD pairs (default: all four)"
    )
    ap.add_argument(
        "--tag", default="iteration_ab", help="results/TAG.json and the README section TAG"
    )
    args = ap.parse_args()
    results = RESULTS.with_name(f"{args.tag}.json")
    if args.table:
        print(table(json.loads(results.read_text())))
        return
    methods = METHODS
    if args.methods:
        pairs = [m.split(":", 1) for m in args.methods]
        bad = [m for m, p in zip(args.methods, pairs, strict=True) if tuple(p) not in METHODS]
        if bad:
            raise SystemExit(
                f"--methods {bad}: each must be one of {[':'.join(m) for m in METHODS]}"
            )
        methods = tuple(tuple(p) for p in pairs)
    if not args.extra and not args.env:
        raise SystemExit(
            '`--extra "LABEL=PATH"` or `--env "LABEL=VAR=VALUE"`: what to compare against'
        )

    variants: dict = {"this commit": (None, {})}
    for item in args.extra:
        label, path = item.split("=", 1)
        if not Path(path, "diffmesh").is_dir():
            raise SystemExit(f"--extra {item!r}: {path!r} has no diffmesh package")
        variants[label] = (path, {})
    for label, extra_env in env_variants(args.env).items():
        variants[label] = (None, extra_env)
    xla: dict = {}
    compile_s: dict = {}
    runs: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for n in args.sizes:
                for label, (path, extra_env) in variants.items():
                    env = dict(os.environ, **extra_env)
                    env["JAX_COMPILATION_CACHE_DIR"] = os.path.join(tmp, label.replace(" ", "_"))
                    if path:
                        env = first_on_path(env, path)
                    out = subprocess.run(
                        [
                            sys.executable,
                            "-c",
                            CHILD,
                            str(n),
                            str(args.steps),
                            str(args.chunks),
                            json.dumps(methods),
                        ],
                        capture_output=True,
                        text=True,
                        env=env,
                        cwd=path or None,
                    )
                    if out.returncode:
                        raise SystemExit(
                            f"{label}, N = {n}: the child failed\n{out.stderr[-3000:]}"
                        )
                    got = json.loads(out.stdout.strip().splitlines()[-1])
                    want = Path(path or ROOT, "diffmesh").resolve()
                    if Path(got["source"]).resolve().parent != want:
                        raise SystemExit(f"{label}: imported {got['source']}, not {want}")
                    xla[label] = got.get("xla")
                    for r in got["methods"]:
                        key = (n, r["energy"], r["method"], label)
                        runs.setdefault(key, []).extend(r["ms"])
                        # the first repeat compiles; later ones read the variant's cache
                        compile_s.setdefault(key, r.get("compile_s"))
    rows = [
        dict(
            n=n,
            energy=energy,
            method=method,
            code=label,
            ms=[round(v, 4) for v in ms],
            median_ms=round(statistics.median(ms), 4),
            compile_s=_rounded(compile_s.get((n, energy, method, label))),
        )
        for (n, energy, method, label), ms in runs.items()
    ]
    meta = run_meta(
        sizes=args.sizes,
        steps=args.steps,
        chunks=args.chunks,
        repeats=args.repeats,
        extra=args.extra,
        env=args.env,
        xla=xla,
        methods=methods,
        tag=args.tag,
    )
    save(results, dict(meta=meta, rows=rows), args.tag, table, args.readme)


if __name__ == "__main__":
    main()
