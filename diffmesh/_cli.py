"""The `diffmesh` command: `run`, `sweep`, `figures`, `config`.

Exit codes: 0 success, 1 a failed run (the reason is printed), 2 a bad config or bad
command line, 130 an interrupt (SIGINT or SIGTERM: the run stops at the next chunk
boundary and writes what it reached; a sweep also writes the summary of its runs so far).
"""

from __future__ import annotations

import argparse
import csv
import io as _io
import math
import re
import signal
import sys
import threading
import time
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


class _Interrupts:
    """SIGINT and SIGTERM handlers for the duration of a run or a sweep.

    The first signal only records itself (`requested`, the signal's name); the chunk loop
    asks `stop()` between chunks and ends the run there. A second signal raises
    `KeyboardInterrupt` at once (`main` exits 130): the files already written stay whole
    (every write is a temporary file and a rename). The previous handlers come back on
    exit. Outside the main thread (where Python cannot set handlers) this does nothing.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested: str | None = None
        self._previous = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, previous in self._previous.items():
            signal.signal(sig, signal.SIG_DFL if previous is None else previous)
        self._previous.clear()

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.requested is not None:
            raise KeyboardInterrupt(
                f"{name} after {self.requested}: stopped at once (the files already written "
                "are whole)"
            )
        self.requested = name

    def stop(self) -> bool:
        return self.requested is not None


_PLAIN_EVERY_S = 5.0
"""Without a terminal, at most one progress line per this many seconds (and the last)."""


class _Progress:
    """Progress of one run on stderr: a rich bar on a terminal, plain lines (at most one
    per `_PLAIN_EVERY_S`, and one at the end) otherwise, or nothing when disabled. Both
    show a `compiling…` phase until the first chunk returns."""

    def __init__(self, total: int, label: str, enabled: bool):
        self.label = label
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.bar = None
        self.t0 = time.monotonic()
        self.last_line = -math.inf
        if self.tty:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total} it"),
                TextColumn("E = {task.fields[energy]}"),
                TextColumn("min angle {task.fields[angle]}"),
                TimeElapsedColumn(),
                console=Console(stderr=True),
                transient=True,
            )
            self.task = self.bar.add_task(label, total=total, energy="…", angle="…")

    def __enter__(self):
        if self.bar is not None:
            self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.__exit__(*exc)

    def _line(self, text: str):
        print(f"{self.label}: {text}", file=sys.stderr, flush=True)
        self.last_line = time.monotonic()

    def __call__(self, event):
        if not self.enabled:
            return
        if event.phase == "compiling":
            self.t0 = time.monotonic()
            if self.bar is not None:
                self.bar.update(self.task, description=f"{self.label}: compiling…")
            else:
                self._line("compiling…")
            return
        if self.bar is not None:
            self.bar.update(
                self.task,
                description=self.label,
                completed=event.iteration,
                energy=f"{event.energy:.6g}",
                angle=f"{event.min_angle_deg:.2f}°",
            )
            return
        final = event.phase != "running"
        if final or time.monotonic() - self.last_line >= _PLAIN_EVERY_S:
            self._line(
                f"iteration {event.iteration}/{event.max_steps}"
                + (f" ({event.phase})" if final else "")
                + f", E {event.energy:.6g}, min angle {event.min_angle_deg:.2f}°, "
                f"{time.monotonic() - self.t0:.1f} s"
            )


def _say(cfg, *msg):
    if not cfg.output.quiet:
        print(*msg)


def _one_run(cfg, output_dir=None, *, stop=None, label=None):
    from ._run import run_experiment, run_failed

    show = cfg.output.progress and not cfg.output.quiet
    label = label or f"{cfg.solver.energy} {cfg.solver.method or 'default'}"
    with _Progress(int(cfg.solver.max_steps), label, show) as bar:
        metrics, out = run_experiment(cfg, output_dir, progress=bar, stop=stop)
    return metrics, out, run_failed(metrics)


def _interrupted(metrics: dict) -> bool:
    from ._run import INTERRUPTED

    return metrics.get("result") == INTERRUPTED


def _where(metrics: dict, interrupts: _Interrupts) -> str:
    return (
        f"interrupted by {interrupts.requested or 'a signal'} at iteration "
        f"{metrics['iterations']} of {metrics['max_steps']}"
    )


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
    with _Interrupts() as interrupts:
        metrics, out, failed = _one_run(cfg, stop=interrupts.stop)
    _say(cfg, _summary(metrics))
    _say(cfg, f"results written to {out}")
    if _interrupted(metrics):
        print(f"{_where(metrics, interrupts)}; partial results in {out}", file=sys.stderr)
        if cfg.output.checkpoint_every is not None:
            print(
                f"resume: the same command with output_dir={out} output.resume=true",
                file=sys.stderr,
            )
        return 130
    if failed:
        print(f"run failed: {failed}", file=sys.stderr)
        return 1
    return 0


def _slug(overrides) -> str:
    s = ",".join(overrides) or "default"
    return re.sub(r"[^A-Za-z0-9._=,+-]", "_", s)[:120]


def _one_line(text: str, limit: int = 300) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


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
    fields = ["run", "status", *keys, *METRIC_KEYS]
    rows, status, stopped = [], 0, None
    with _Interrupts() as interrupts:
        for i, (combo, cfg) in enumerate(zip(combos, cfgs, strict=True)):
            if interrupts.stop():  # between two jobs: start no other
                stopped = f"interrupted by {interrupts.requested} before run {i + 1}"
                break
            out = root / f"{i:03d}-{_slug(combo)}"
            job = f"[{i + 1}/{len(combos)}]"
            try:
                metrics, out, failed = _one_run(
                    cfg, out, stop=interrupts.stop, label=f"{job} {' '.join(combo)}"
                )
                _say(cfg, f"{job} {' '.join(combo)}: {_summary(metrics)}")
            except Exception as e:  # one broken combination must not lose the others
                failed = f"{type(e).__name__}: {e}"
                metrics = {"result": f"error: {failed}"}
            if _interrupted(metrics):
                row_status = "interrupted"
                stopped = f"{_where(metrics, interrupts)} in run {i + 1} of {len(combos)} ({out})"
            elif failed:
                row_status = f"failed: {_one_line(failed)}"
                print(f"run {out} failed: {_one_line(failed)}", file=sys.stderr)
                status = 1
            else:
                row_status = "ok"
            values = dict(kv.split("=", 1) for kv in combo)
            row = {"run": out.name, "status": row_status, **{k: values.get(k, "") for k in keys}}
            rows.append({**row, **metrics})
            buf = _io.StringIO()
            w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
            write_text_atomic(root / "summary.csv", buf.getvalue())
            if stopped:
                break
    if stopped:
        print(f"{stopped}; summary of {len(rows)} runs in {root / 'summary.csv'}", file=sys.stderr)
        return 130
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
    except KeyboardInterrupt as e:  # a signal outside a run, or a second one inside
        print(f"interrupted: {e}" if str(e) else "interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        print(f"run failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
