"""The `diffmesh` command: `run`, `sweep`, `figures`, `config`.

An argparse front end over Hydra: `run` composes one config (`_config.load_config`, Hydra's
compose API) and runs it here; `run -m` (and `sweep`) is a Hydra multirun: Hydra's sweeper
expands the overrides and its launcher (`hydra/launcher=basic`, the default, in this
process; `joblib`, `submitit_slurm` with `diffmesh[cluster]`) runs one job per folder of
`hydra.sweep.dir`, and this module writes `summary.csv` across them.

Exit codes: 0 success, 1 a failed run (the reason is printed), 2 a bad config or bad
command line, 130 an interrupt (SIGINT or SIGTERM: the run stops at the next chunk
boundary and writes what it reached; a sweep also writes the summary of its runs so far).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import io as _io
import math
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

from ._config import ConfigError, load_config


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
    `on_signal(name)`, when given, is called at the first signal (a multirun's parallel
    launcher: it tells the workers).
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_signal=None):
        self.requested: str | None = None
        self.on_signal = on_signal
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
        if self.on_signal is not None:
            self.on_signal(name)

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
    levels = metrics.get("levels")
    if levels:  # mesh.kind=multilevel: the finest level's run, after the coarser ones
        sizes = " -> ".join(str(r["n_points"]) for r in levels)
        steps = "+".join(str(r["n_steps"]) for r in levels)
        ran = f"{len(levels)} levels ({sizes} vertices, {steps} iterations); the last"
        timing = f"{metrics['wall_time_s']:.2f} s (compilation {metrics['compile_time_s']:.2f} s)"
    else:
        ran = "after"
        timing = (
            f"{metrics['wall_time_s']:.2f} s (compile + first chunk "
            f"{metrics['compile_time_s']:.2f} s)"
        )
    target = metrics.get("angle_target")
    if target and not target["met"]:
        timing += f"; angle target not met: {target['reason']}"
    return (
        f"{metrics['energy']} {metrics['method']}: {metrics['result']} {ran} "
        f"{metrics['iterations']} iterations, E {metrics['initial_energy']:.6g} -> "
        f"{metrics['final_energy']:.6g}, min angle {metrics['min_angle_deg']:.2f}°, "
        f"max angle {metrics['max_angle_deg']:.2f}°, {metrics['n_flips_total']} flips, "
        f"{timing}"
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


def _one_line(text: str, limit: int = 300) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _quote(value: str) -> str:
    """`value` as one element of Hydra's override grammar."""
    if re.fullmatch(r"[A-Za-z0-9_./+-]+", value):
        return value
    return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"


class _SweepStopped(BaseException):
    """Raised by a job of the in-process (basic) launcher after an interrupt: Hydra's
    `run_job` catches `Exception` only, so this ends the sweep without starting the next
    job."""


class _Job:
    """Hydra's task function for one job of a multirun: run the composed config in the
    job's folder (`hydra.runtime.output_dir`) and return its row of `summary.csv`.

    A failing job (an exception, a non-finite energy, a bad config) returns a row with
    `status: failed: <reason>` instead of raising, so the sweep goes on. With the basic
    launcher the jobs run in this process, one after another: the summary is rewritten
    after each one, and an interrupt ends the sweep after the job it stopped. A parallel
    launcher (joblib, submitit) pickles this object into its workers, which return rows;
    there an interrupt of the command (`signal_workers`: the file `STOP_MARKER` in the
    sweep folder) stops the running jobs at a chunk boundary and starts no other.
    """

    STOP_MARKER = ".interrupted"

    def __init__(self, total, keys, root, interrupts, quiet):
        self.total, self.keys, self.root, self.quiet = total, keys, root, quiet
        self.interrupts = interrupts
        self.pid = os.getpid()
        self.rows: dict[int, dict] = {}
        self.stopped: str | None = None
        self.marker = Path(root) / self.STOP_MARKER

    def signal_workers(self, name: str) -> None:
        from .io import write_text_atomic

        with contextlib.suppress(OSError):
            write_text_atomic(self.marker, name + "\n")

    def __getstate__(self):  # what a worker process gets: no signal handlers, no rows
        state = dict(self.__dict__)
        state.update(interrupts=None, rows={}, stopped=None)
        return state

    def __call__(self, cfg):
        from hydra.core.hydra_config import HydraConfig
        from omegaconf import open_dict, read_write

        from ._config import validate_config

        hc = HydraConfig.get()
        num, out = int(hc.job.num), Path(hc.runtime.output_dir)
        combo = [o for o in hc.overrides.task if o.split("=", 1)[0] != "output.quiet"]
        job = f"[{num + 1}/{self.total}]"
        here = os.getpid() == self.pid
        interrupts = self.interrupts if here else _Interrupts()
        if here and interrupts.stop():  # between two jobs: start no other
            self.stopped = f"interrupted by {interrupts.requested} before run {num + 1}"
            if out.is_dir() and not any(out.iterdir()):
                out.rmdir()
            raise _SweepStopped
        if not here and self.marker.exists():  # a worker after the command's interrupt
            if out.is_dir() and not any(out.iterdir()):
                out.rmdir()
            values = dict(kv.split("=", 1) for kv in hc.overrides.task if "=" in kv)
            row = {"run": out.name, "status": "interrupted", "result": "not started"}
            return {**row, **{k: values.get(k, "") for k in self.keys}}
        stop = interrupts.stop if here else lambda: interrupts.stop() or self.marker.exists()
        cfg = copy.deepcopy(cfg)  # Hydra's own stays as it was
        with read_write(cfg), open_dict(cfg):
            cfg.output_dir = str(out)
        metrics, failed = {}, None
        with contextlib.nullcontext(interrupts) if here else interrupts:
            try:
                validate_config(cfg)
                metrics, out, failed = _one_run(
                    cfg, out, stop=stop, label=f"{job} {' '.join(combo)}"
                )
                _say(cfg, f"{job} {' '.join(combo)}: {_summary(metrics)}")
            except Exception as e:  # one broken combination must not lose the others
                failed = f"{type(e).__name__}: {e}"
                metrics = {"result": f"error: {failed}"}
        if _interrupted(metrics):
            status = "interrupted"
            if here:
                self.stopped = (
                    f"{_where(metrics, interrupts)} in run {num + 1} of {self.total} ({out})"
                )
        elif failed:
            status = f"failed: {_one_line(failed)}"
            print(f"run {out} failed: {_one_line(failed)}", file=sys.stderr, flush=True)
        else:
            status = "ok"
        values = dict(kv.split("=", 1) for kv in hc.overrides.task if "=" in kv)
        row = {"run": out.name, "status": status, **{k: values.get(k, "") for k in self.keys}}
        row.update(metrics)
        if here:
            self.rows[num] = row
            _write_summary(self.root, self.keys, self.rows)
            if self.stopped:
                raise _SweepStopped
        return row


def _write_summary(root: Path, keys, rows: dict[int, dict]) -> None:
    from ._run import METRIC_KEYS
    from .io import write_text_atomic

    buf = _io.StringIO()
    w = csv.DictWriter(
        buf, fieldnames=["run", "status", *keys, *METRIC_KEYS], extrasaction="ignore"
    )
    w.writeheader()
    w.writerows(rows[k] for k in sorted(rows))
    write_text_atomic(root / "summary.csv", buf.getvalue())


def _launcher_and_sweeper(hydra_overrides) -> tuple[str, str]:
    """The launcher and the sweeper a multirun asks for (`ConfigError` naming an unknown
    one, with those installed)."""
    from hydra._internal.config_loader_impl import ConfigLoaderImpl
    from hydra._internal.utils import create_config_search_path
    from hydra.core.plugins import Plugins

    Plugins.instance()  # imports the plugins, which store their configs (hydra/launcher/...)
    loader = ConfigLoaderImpl(config_search_path=create_config_search_path(None))
    chosen = {"launcher": "basic", "sweeper": "basic"}
    for item in hydra_overrides:
        key, _, value = item.partition("=")
        key = key.lstrip("+~").removeprefix("override ")
        for kind in chosen:
            if key == f"hydra/{kind}":
                options = loader.get_group_options(f"hydra/{kind}")
                if value not in options:
                    extra = (
                        " (the joblib and submitit launchers: pip install 'diffmesh[cluster]')"
                        if kind == "launcher"
                        else ""
                    )
                    raise ConfigError(
                        f"unknown {kind} {value!r} ({item}): installed are "
                        f"{', '.join(sorted(options))}{extra}."
                    )
                chosen[kind] = value
    return chosen["launcher"], chosen["sweeper"]


def _sweep(path, overrides, quiet) -> int:
    """A multirun on Hydra: `hydra.sweep.dir` (or `output_dir`) holds one folder per job
    and `summary.csv`; `hydra/launcher=...` and the other `hydra` overrides go to Hydra."""
    from hydra import version
    from hydra._internal.callbacks import Callbacks
    from hydra._internal.hydra import Hydra
    from hydra._internal.utils import create_config_search_path
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.plugins import Plugins
    from hydra.core.utils import JobStatus
    from hydra.types import HydraContext, RunMode

    from ._config import CONFIG_NAME, expand_sweep, hydra_message, parse_overrides, prepare
    from ._run import default_output_dir

    parsed = parse_overrides(overrides)
    hydra_items = [o for o, p in zip(overrides, parsed, strict=True) if p.is_hydra_override()]
    ours = [o for o, p in zip(overrides, parsed, strict=True) if not p.is_hydra_override()]
    root = None
    for item in list(ours):
        if item.split("=", 1)[0].lstrip("+") == "output_dir":  # the sweep's folder
            ours.remove(item)
            root = item.split("=", 1)[1]
    if any(o.split("=", 1)[0].lstrip("+") == "hydra.sweep.dir" for o in hydra_items):
        root = None
    launcher, sweeper = _launcher_and_sweeper(hydra_items)
    extra = ["output.quiet=true"] if quiet else []
    # validate every job before running any (a sweeper plugin chooses its own jobs)
    if sweeper == "basic":
        combos = expand_sweep(ours)
        cfgs = [load_config(path, combo + extra) for combo in combos]
    else:
        fixed = [
            o for o, p in zip(ours, parse_overrides(ours), strict=True) if not p.is_sweep_override()
        ]
        cfgs = [load_config(path, fixed + extra)]
        combos = None
    if root is None and not any(o.startswith("hydra.sweep.dir=") for o in hydra_items):
        root = str(default_output_dir(cfgs[0].name + "-sweep"))
    items = prepare(path, ours + extra, multirun=True)[0] + hydra_items
    if root is not None:
        items.append(f"hydra.sweep.dir={_quote(str(root))}")
    keys = [o.split("=", 1)[0].lstrip("+") for o in ours]
    version.setbase(None)
    hydra = Hydra.create_main_hydra2(
        task_name="diffmesh", config_search_path=create_config_search_path(None)
    )
    interrupts, job = _Interrupts(), None
    try:
        try:
            cfg = hydra.compose_config(
                CONFIG_NAME, items, run_mode=RunMode.MULTIRUN, with_log_configuration=True
            )
            root = Path(cfg.hydra.sweep.dir)
            job = _Job(len(combos) if combos is not None else "?", keys, root, interrupts, quiet)
            if launcher != "basic":
                interrupts.on_signal = job.signal_workers
            callbacks = Callbacks(cfg)
            context = HydraContext(config_loader=hydra.config_loader, callbacks=callbacks)
            sweep = Plugins.instance().instantiate_sweeper(
                config=cfg, hydra_context=context, task_function=job
            )
        except Exception as e:  # an unknown option of a hydra group, a bad hydra.* override
            raise ConfigError(hydra_message(e)) from None
        with interrupts:
            callbacks.on_multirun_start(config=cfg, config_name=CONFIG_NAME)
            try:
                returns = sweep.sweep(arguments=_task_overrides(cfg))
            except _SweepStopped:
                returns = []
            except Exception as e:  # a launcher that broke on the interrupt (a worker died)
                if interrupts.requested is None:
                    raise
                print(f"the {launcher} launcher stopped: {_one_line(e)}", file=sys.stderr)
                returns = []
            callbacks.on_multirun_end(config=cfg, config_name=CONFIG_NAME)
    finally:
        GlobalHydra.instance().clear()
        if job is not None:
            job.marker.unlink(missing_ok=True)
    if interrupts.requested and not job.stopped:  # a parallel launcher's interrupted sweep
        job.stopped = f"interrupted by {interrupts.requested}"
    rows = dict(job.rows)
    num = 0
    for batch in returns:
        for ret in batch:
            if ret.status == JobStatus.COMPLETED:
                row = ret.return_value
            else:  # the task itself raised (composition in a worker, unpickling)
                why = _one_line(f"{type(ret._return_value).__name__}: {ret._return_value}")
                row = {"run": str(num), "status": f"failed: {why}"}
                print(f"run {num} failed: {why}", file=sys.stderr)
            rows.setdefault(num, row)
            num += 1
    _write_summary(root, keys, rows)
    if job.stopped:
        print(
            f"{job.stopped}; summary of {len(rows)} runs in {root / 'summary.csv'}",
            file=sys.stderr,
        )
        return 130
    if not quiet:
        print(f"{len(rows)} runs ({launcher} launcher); summary written to {root / 'summary.csv'}")
    failed = any(r["status"].startswith("failed") for r in rows.values())
    interrupted = any(r["status"] == "interrupted" for r in rows.values())
    return 130 if interrupted else 1 if failed else 0


def _task_overrides(cfg) -> list[str]:
    from omegaconf import OmegaConf

    return list(OmegaConf.to_container(cfg.hydra.overrides.task, resolve=False))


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
    items_help = (
        "an optional YAML config, then overrides in Hydra's grammar: key=value "
        "(mesh.n=4000), group=option (domain=disk), and with -m sweeps (mesh.n=1000,4000) "
        "and hydra settings (hydra/launcher=joblib, hydra.sweep.dir=DIR)"
    )
    r = sub.add_parser("run", help="run one experiment (the built-in default with no arguments)")
    r.add_argument("items", nargs="*", help=items_help)
    r.add_argument(
        "-m",
        "--multirun",
        action="store_true",
        help="a Hydra multirun: one job per combination of comma-separated values",
    )
    r.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    r.set_defaults(func=cmd_run)
    s = sub.add_parser("sweep", help="the same as run -m")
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


CACHE_ENV = "DIFFMESH_JAX_CACHE"
"""A folder for JAX's persistent compilation cache of the command, or `off`."""

_CACHE_MIN_COMPILE_TIME_S = "0"


def compilation_cache_dir(environ=None) -> str | None:
    """Where `diffmesh run` keeps compiled XLA programs between runs: `$DIFFMESH_JAX_CACHE`
    (`off` for none), else `$JAX_COMPILATION_CACHE_DIR`, else `~/.cache/diffmesh/jax`."""
    environ = os.environ if environ is None else environ
    value = environ.get(CACHE_ENV, "").strip()
    if value.lower() in ("off", "0", "false", "no", "none"):
        return None
    return (
        value
        or environ.get("JAX_COMPILATION_CACHE_DIR")
        or os.path.join(os.path.expanduser("~"), ".cache", "diffmesh", "jax")
    )


TRACE_CACHE_ENV = "DIFFMESH_TRACE_CACHE"
"""A folder for the cache of traced programs (`_trace_cache.py`), or `off`."""


def trace_cache_path(jax_cache: str, environ=None) -> str | None:
    """Where `diffmesh run` keeps its traced programs, which a warm run loads instead of
    tracing them again (`_trace_cache.py`): `$DIFFMESH_TRACE_CACHE` (`off` for none),
    else the folder `diffmesh-traces` in JAX's cache folder `jax_cache`."""
    environ = os.environ if environ is None else environ
    value = environ.get(TRACE_CACHE_ENV, "").strip()
    if value.lower() in ("off", "0", "false", "no", "none"):
        return None
    return value or os.path.join(jax_cache, "diffmesh-traces")


def enable_compilation_cache() -> str | None:
    """Turn JAX's persistent compilation cache on for this process and its children (the
    launchers' workers inherit the environment), and the trace cache beside it
    (`trace_cache_path`); returns JAX's folder, `None` when off (both are)."""
    import jax

    from ._trace_cache import enable_trace_cache

    path = compilation_cache_dir()
    if path is None:
        jax.config.update("jax_enable_compilation_cache", False)
        enable_trace_cache(None)
        return None
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", _CACHE_MIN_COMPILE_TIME_S)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )
    enable_trace_cache(trace_cache_path(path))
    return path


def main(argv=None, *, program: bool | None = None) -> int:
    """The `diffmesh` command. `program` (default: `argv is None`, the command line) turns
    on JAX's persistent compilation cache for `run` and `sweep` (`compilation_cache_dir`;
    `DIFFMESH_JAX_CACHE=off` opts out); calls from Python (tests) leave JAX as it is."""
    args = build_parser().parse_args(argv)
    if (argv is None if program is None else program) and args.command in ("run", "sweep"):
        enable_compilation_cache()
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # the library's input checks, before any work
        print(f"invalid experiment: {e}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, _SweepStopped) as e:  # a signal outside a run, or a second one
        print(f"interrupted: {e}" if str(e) else "interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        print(f"run failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


def console_main(argv=None) -> None:
    """The `diffmesh` console script (and `python -m diffmesh`): `main`, then an exit that
    skips the interpreter's teardown when nothing is left to finish.

    Why: after a run, Python's teardown (freeing modules and XLA's compiled programs and
    clients, one object at a time) took 0.45 s of the default job's 5.8 s, measured on
    this machine. The exit flushes the standard streams and runs the `atexit` handlers
    (JAX's, logging's, a launcher's), as a normal exit does; every file is already
    written and closed (`io.write_bytes_atomic`). With a thread still running, the exit
    is the normal one, which waits for it.
    """
    code = main(argv, program=True)
    sys.stdout.flush()
    sys.stderr.flush()
    if threading.active_count() > 1:
        raise SystemExit(code)
    import atexit

    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
