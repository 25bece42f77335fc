"""`python -m experiments NAME|all [--smoke]`."""

from __future__ import annotations

import argparse

from . import EXPERIMENTS, enable_compilation_cache, run_experiment


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments")
    ap.add_argument("name", choices=sorted(EXPERIMENTS) + ["all"])
    ap.add_argument("--smoke", action="store_true", help="tiny sizes")
    args = ap.parse_args(argv)
    enable_compilation_cache()
    names = sorted(EXPERIMENTS) if args.name == "all" else [args.name]
    for name in names:
        r = run_experiment(name, args.smoke)
        print(f"{name}: done in {r['elapsed_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
