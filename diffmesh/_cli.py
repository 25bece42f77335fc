"""The `diffmesh` command: `run`, `sweep`, `figures`, `config`.

Exit codes: 0 success, 1 a failed run (the reason is printed), 2 a bad config or bad
command line.
"""

from __future__ import annotations

import argparse
import csv
import io as _io
import re
import sys
from pathlib import Path

from ._config import ConfigError, expand_sweep, load_config


def _split_args(items):
    """The optional config file (first item without `=`) and the overrides."""
    path, overrides = None, []
    for item in items:
        if "=" in item:
            overrides.append(item)
        elif path is None:
            path = item
        else:
            raise ConfigError(f"unexpected argument {item!r}: expected key=value overrides.")
    return path, overrides


class _Progress:
    """A rich progress bar over iterations, or nothing when quiet."""

    def __init__(self, total: int, label: str, enabled: bool):
        self.bar = None
        if enabled:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total} it"),
                TextColumn("E = {task.fields[energy]}"),
                TimeElapsedColumn(),
                transient=True,
            )
            self.task = self.bar.add_task(label, total=total, energy="…")

    def __enter__(self):
        if self.bar is not None:
            self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.__exit__(*exc)

    def __call__(self, k: int, energy: float):
        if self.bar is not None:
            self.bar.update(self.task, completed=k, energy=f"{energy:.6g}")


def _say(cfg, *msg):
    if not cfg.output.quiet:
        print(*msg)


def _one_run(cfg, output_dir=None):
    from ._run import run_experiment, run_failed

    show = cfg.output.progress and not cfg.output.quiet and sys.stderr.isatty()
    label = f"{cfg.solver.energy} {cfg.solver.method or 'default'}"
    with _Progress(int(cfg.solver.max_steps), label, show) as bar:
        metrics, out = run_experiment(cfg, output_dir, progress=bar)
    return metrics, out, run_failed(metrics)


def _summary(metrics: dict) -> str:
    return (
        f"{metrics['energy']} {metrics['method']}: {metrics['result']} after "
        f"{metrics['iterations']} iterations, E {metrics['initial_energy']:.6g} -> "
        f"{metrics['final_energy']:.6g}, min angle {metrics['min_angle_deg']:.2f}°, "
        f"max angle {metrics['max_angle_deg']:.2f}°, {metrics['n_flips_total']} flips, "
        f"{metrics['wall_time_s']:.2f} s (compile + first chunk {metrics['compile_time_s']:.2f} s)"
    )


def cmd_run(args) -> int:
    path, overrides = _split_args(args.items)
    if args.multirun:
        return _sweep(path, overrides, args.quiet)
    extra = ["output.quiet=true"] if args.quiet else []
    cfg = load_config(path, overrides + extra)
    metrics, out, failed = _one_run(cfg)
    _say(cfg, _summary(metrics))
    _say(cfg, f"results written to {out}")
    if failed:
        print(f"run failed: {failed}", file=sys.stderr)
        return 1
    return 0


def _slug(overrides) -> str:
    s = ",".join(overrides) or "default"
    return re.sub(r"[^A-Za-z0-9._=,+-]", "_", s)[:120]


def _sweep(path, overrides, quiet) -> int:
    from ._run import METRIC_KEYS, default_output_dir
    from .io import write_text_atomic

    combos = expand_sweep(overrides)
    extra = ["output.quiet=true"] if quiet else []
    # validate every combination before running any
    cfgs = [load_config(path, combo + extra) for combo in combos]
    base = load_config(path, [o for o in overrides if "," not in o.split("=", 1)[1]] + extra)
    root = Path(base.output_dir) if base.output_dir else default_output_dir(base.name + "-sweep")
    keys = [o.split("=", 1)[0] for o in overrides]
    rows, status = [], 0
    for i, (combo, cfg) in enumerate(zip(combos, cfgs, strict=True)):
        out = root / f"{i:03d}-{_slug(combo)}"
        try:
            metrics, out, failed = _one_run(cfg, out)
            _say(cfg, f"[{i + 1}/{len(combos)}] {' '.join(combo)}: {_summary(metrics)}")
        except Exception as e:  # one broken combination must not lose the others
            metrics, failed = {"result": f"error: {type(e).__name__}: {e}"}, str(e)
        if failed:
            print(f"run {out} failed: {failed}", file=sys.stderr)
            status = 1
        values = dict(kv.split("=", 1) for kv in combo)
        rows.append({"run": out.name, **{k: values.get(k, "") for k in keys}, **metrics})
        buf = _io.StringIO()
        w = csv.DictWriter(buf, fieldnames=["run", *keys, *METRIC_KEYS], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        write_text_atomic(root / "summary.csv", buf.getvalue())
    if not quiet:
        print(f"{len(combos)} runs; summary written to {root / 'summary.csv'}")
    return status


def cmd_sweep(args) -> int:
    path, overrides = _split_args(args.items)
    return _sweep(path, overrides, args.quiet)


def cmd_config(args) -> int:
    from omegaconf import OmegaConf

    path, overrides = _split_args(args.items)
    print(OmegaConf.to_yaml(load_config(path, overrides)), end="")
    return 0


def cmd_figures(args) -> int:
    # the figures are the application layer above the library: reached as a program,
    # never imported, so that diffmesh does not depend on them
    import importlib.util
    import subprocess

    if importlib.util.find_spec("paper_figures") is None:
        print(
            "`paper_figures` is not importable: install diffmesh from its repository "
            "(pip install -e .) to regenerate the figures.",
            file=sys.stderr,
        )
        return 1
    argv = (["--smoke"] if args.smoke else []) + (["--force"] if args.force else [])
    return subprocess.call([sys.executable, "-m", "paper_figures", *argv])


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="diffmesh", description="Differentiable ODT and CVT mesh optimisation."
    )
    sub = ap.add_subparsers(dest="command", required=True)
    items_help = "an optional YAML config, then key=value overrides (e.g. mesh.n=4000)"
    r = sub.add_parser("run", help="run one experiment (the built-in default with no arguments)")
    r.add_argument("items", nargs="*", help=items_help)
    r.add_argument(
        "-m", "--multirun", action="store_true", help="sweep comma-separated override values"
    )
    r.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    r.set_defaults(func=cmd_run)
    s = sub.add_parser("sweep", help="run every combination of comma-separated overrides")
    s.add_argument("items", nargs="*", help=items_help)
    s.add_argument("-q", "--quiet", action="store_true")
    s.set_defaults(func=cmd_sweep)
    c = sub.add_parser("config", help="print the resolved config")
    c.add_argument("items", nargs="*", help=items_help)
    c.set_defaults(func=cmd_config)
    f = sub.add_parser("figures", help="regenerate the paper figures (python -m paper_figures)")
    f.add_argument("--smoke", action="store_true", help="tiny sizes, under a minute")
    f.add_argument("--force", action="store_true", help="rerun experiments with saved results")
    f.set_defaults(func=cmd_figures)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # the library's input checks, before any work
        print(f"invalid experiment: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        print(f"run failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
