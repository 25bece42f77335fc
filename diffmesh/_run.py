"""One experiment run from a config: build, optimise, write every result atomically."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime
import io as _io
import json
import os
import pickle
import queue
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from omegaconf import DictConfig, OmegaConf

from . import _figures
from ._checkpoint import CHECKPOINT_NAME, checkpoints
from ._config import build_convex, build_density, build_domain, solver_options
from ._generate import coarse_start, generate_mesh
from ._initial import initial_mesh
from ._mesh import host_array
from ._metrics import host_mesh_quality
from ._options import SolverOptions
from ._solution import HISTORY_KEYS, Result, Solution
from ._solve import (
    default_method,
    drive,
    make_optimizer,
    warm_start,
    with_improved_angles,
    with_stages,
)
from ._trace_cache import session as trace_session, session_tag
from .io import write_bytes_atomic, write_mesh, write_text_atomic


METRIC_KEYS = (
    "energy",
    "method",
    "n_vertices",
    "n_triangles",
    "iterations",
    "result",
    "initial_energy",
    "final_energy",
    "method_energy",
    "improved_vertices",
    "grad_norm",
    "n_flips_total",
    "min_angle_deg",
    "max_angle_deg",
    "mean_radius_ratio",
    "min_radius_ratio",
    "n_inverted",
    "n_inverted_any_iteration",
    "wall_time_s",
    "compile_time_s",
)


def default_output_dir(name: str, root: str | os.PathLike = "outputs") -> Path:
    """`outputs/<UTC timestamp>-<name>`, made unique with a counter."""
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{stamp}-{name}"
    path, k = base, 1
    while path.exists():
        path = Path(f"{base}-{k}")
        k += 1
    return path


def history_csv(history: dict) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf)
    w.writerow(("iteration",) + HISTORY_KEYS)
    n = len(history["energy"])
    for k in range(n):
        w.writerow([k] + [repr(float(history[key][k])) for key in HISTORY_KEYS])
    return buf.getvalue()


INTERRUPTED = "interrupted"
"""`metrics["result"]` of a run that `stop` ended at a chunk boundary."""


@dataclasses.dataclass(frozen=True)
class ProgressEvent:
    """What `run_experiment` (and this module's `optimize`) tell a `progress` callback.

    **Fields:** `phase`: `"compiling"` (once, before the first compiled call, where JAX
    traces and XLA compiles the loop), `"running"` (after each chunk but the last), then
    `"finished"` or `"interrupted"` (after the last chunk); `iteration` (iterations done)
    and `max_steps`; `energy` and `min_angle_deg` of the mesh after `iteration` (NaN
    while compiling).
    """

    phase: str
    iteration: int
    max_steps: int
    energy: float = float("nan")
    min_angle_deg: float = float("nan")


def optimize(
    mesh,
    energy="odt",
    method: str | None = None,
    *,
    rho=None,
    u=None,
    domain=None,
    chunk: int | None = None,
    progress: Callable[[ProgressEvent], None] | None = None,
    stop: Callable[[], bool] | None = None,
    options=None,
    checkpoint_every: int | None = None,
    checkpoint_dir=None,
    resume=False,
) -> tuple[Solution, bool]:
    """`diffmesh.optimize` with the CLI's progress events and a `stop()` asked between
    chunks (`_solve.drive`: the same loop, compiled programs, reordering and timings),
    and its checkpoints (`checkpoint_every`, `checkpoint_dir`, `resume`).

    **Returns:** `(solution, interrupted)`; an interrupted solution's `result` is the
    loop's provisional code (`MAX_STEPS_REACHED`).
    """
    if options is None:
        options = SolverOptions()
    saving = dict(checkpoint_every=checkpoint_every, checkpoint_dir=checkpoint_dir, resume=resume)
    resumed = checkpoints(**saving, chunk=chunk).resume
    # the warm start (SolverOptions.warm_start) runs first, without progress or stop:
    # it is at most 100 iterations; a resumed run reads it from the checkpoint
    origin = mesh
    mesh, options, stages = warm_start(mesh, energy, rho, u, domain, options, resume=resumed)
    opt = make_optimizer(mesh, energy, method, rho=rho, u=u, domain=domain, options=options)
    saving.update(origin=origin, stages=stages)
    sol, interrupted = _drive_with_progress(opt, mesh, chunk, progress, stop, saving)
    sol = with_stages(sol, stages, opt.method_name)
    if not interrupted:
        sol = with_improved_angles(sol, opt, options, domain)
    return sol, interrupted


def _drive_with_progress(opt, mesh, chunk, progress, stop, saving):
    max_steps = int(opt.max_steps)

    def tell(phase, carry):
        # a traced index: one compiled gather for every chunk (a Python int would be a
        # static slice, compiled anew for each iteration count)
        angle = jax.lax.dynamic_index_in_dim(
            carry.history["min_angle_deg"], carry.k, keepdims=False
        )
        progress(ProgressEvent(phase, int(carry.k), max_steps, float(carry.energy), float(angle)))

    if progress is None:
        return drive(opt, mesh, chunk=chunk, stop=stop, **saving)

    sol, interrupted = drive(
        opt,
        mesh,
        chunk=chunk,
        stop=stop,
        **saving,
        on_compile=lambda: progress(ProgressEvent("compiling", 0, max_steps)),
        on_chunk=lambda c: None if bool(c.done) else tell("running", c),
    )
    h = sol.history
    progress(
        ProgressEvent(
            INTERRUPTED if interrupted else "finished",
            sol.n_steps,
            max_steps,
            float(h["energy"][-1]),
            float(h["min_angle_deg"][-1]),
        )
    )
    return sol, interrupted


def build_start(cfg: DictConfig):
    """The config's start mesh, and the arguments `optimize` and `make_optimizer` take
    beside it (`rho`, `u` for ODT, `domain`, `options`).

    **Returns:** `(mesh, kwargs)`.
    """
    domain = build_domain(cfg)
    n, seed = int(cfg.mesh.n), int(cfg.mesh.seed)
    rho = build_density(cfg)
    if cfg.mesh.kind == "multilevel":
        mesh = coarse_start(domain, n, seed=seed, coarse=int(cfg.mesh.coarse), rho=rho)
    else:
        mesh = initial_mesh(domain, n, kind=cfg.mesh.kind, seed=seed)
    kwargs = dict(
        rho=rho,
        u=build_convex(cfg) if cfg.solver.energy == "odt" else None,
        domain=domain,
        options=solver_options(cfg),
    )
    return mesh, kwargs


def run_experiment(
    cfg: DictConfig,
    output_dir: str | os.PathLike | None = None,
    *,
    progress: Callable[[ProgressEvent], None] | None = None,
    stop: Callable[[], bool] | None = None,
):
    """Run the config and write its results into `output_dir`.

    Writes `config.yaml` (resolved), `initial.vtu`, `mesh.vtu`, `history.csv`,
    `metrics.json` and, when `cfg.output.figures`, `initial.png` and `mesh.png`; every
    file through a temporary file and a rename.

    **Arguments:** `cfg`: a validated config (`load_config`); `output_dir`: the folder
    (default `cfg.output_dir`, else a timestamped folder under `outputs/`); `progress`:
    optional callback taking a `ProgressEvent` (compilation, then every chunk); `stop`:
    optional callable asked after every chunk. When it returns true the run ends at that
    chunk boundary and writes what it reached: `mesh.vtu` (the last valid mesh),
    `history.csv` and `metrics.json` with `"result": "interrupted"` (no figures).
    With `cfg.output.checkpoint_every` it also writes `checkpoint.npz` (every that many
    iterations and at the interrupt); `cfg.output.resume` continues from the one in
    `output_dir` (`optimize(resume=...)`) and writes the same files a run never
    interrupted would.

    **Returns:** `(metrics dict, output folder)`.
    """
    # the programs are those of the experiment: where the results go does not matter
    program = OmegaConf.to_yaml(
        {k: cfg[k] for k in cfg if k not in ("output", "output_dir", "name")}, resolve=True
    )
    with trace_session(session_tag(program)):
        return _run_experiment(cfg, output_dir, progress, stop)


def _run_experiment(cfg, output_dir, progress, stop):
    out = Path(output_dir or cfg.output_dir or default_output_dir(cfg.name))
    every, resume = cfg.output.checkpoint_every, bool(cfg.output.resume)
    if resume and not (out / CHECKPOINT_NAME).is_file():
        raise ValueError(
            f"output.resume=true continues the run in `output_dir` from its {CHECKPOINT_NAME}, "
            f"but {str(out)!r} holds none: pass output_dir=<the interrupted run's folder> "
            "(a run with output.checkpoint_every=K writes one)."
        )
    if not resume and out.is_dir() and any(out.iterdir()) and not cfg.output.overwrite:
        raise ValueError(
            f"`output_dir` {str(out)!r} is not empty: choose another folder or pass "
            "output.overwrite=true (its files would be replaced)."
        )
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    # the figures are drawn in a process of their own (`_FigureProcess`), started first:
    # it imports matplotlib while this one builds the start, and draws the initial mesh
    # while the warm start runs; the PNGs are written at the end, if the run finished
    figures = _FigureProcess() if cfg.output.figures else None
    try:
        return _run_and_write(cfg, out, every, resume, progress, stop, figures)
    finally:
        if figures is not None:
            figures.close()


def _run_and_write(cfg, out, every, resume, progress, stop, figures):
    mesh, kwargs = build_start(cfg)
    write_mesh(out / "initial.vtu", mesh)
    if figures is not None:
        figures.draw("initial.png", mesh, _initial_title(mesh))
    s = cfg.solver
    if cfg.mesh.kind == "multilevel":
        sol, interrupted = _generate(cfg, kwargs, stop)
    else:
        sol, interrupted = optimize(
            mesh,
            s.energy,
            s.method,
            **kwargs,
            chunk=int(s.chunk),
            progress=progress,
            stop=stop,
            checkpoint_every=every,
            checkpoint_dir=out if every is not None else None,
            resume=out / CHECKPOINT_NAME if resume else False,
        )
    h = sol.history
    quality = host_mesh_quality(host_array(sol.mesh.points), host_array(sol.mesh.triangles))
    # its time is in `wall_time_s`; the record is what it did (the same after a resume)
    improved = next(
        (
            {k: v for k, v in st.items() if k != "wall_time_s"}
            for st in sol.stages or ()
            if st["stage"] == "improve_angles"
        ),
        None,
    )
    metrics = {
        "energy": s.energy,
        "method": s.method or default_method(s.energy),
        "n_vertices": int(sol.mesh.n_points),
        "n_triangles": int(sol.mesh.n_triangles),
        "iterations": int(sol.n_steps),
        "result": INTERRUPTED if interrupted else sol.result_name,
        "initial_energy": float(h["energy"][0]),
        # the written mesh's energy: after `improve_angles` when it ran (then
        # `method_energy`, the history's last entry, is the method's)
        "final_energy": float(improved["energy_after"] if improved else h["energy"][-1]),
        "method_energy": float(h["energy"][-1]),
        "improved_vertices": int(improved["moved"]) if improved else 0,
        "grad_norm": float(h["grad_norm"][-1]),
        "n_flips_total": int(np.sum(h["flips"])),
        **quality,
        "n_inverted_any_iteration": int(np.max(h["n_inverted"])),
        "wall_time_s": float(sol.wall_time_s),
        "compile_time_s": float(sol.compile_time_s),
        "domain": cfg.domain.name,
        "seed": int(cfg.mesh.seed),
        "max_steps": int(s.max_steps),
    }
    if improved:
        metrics["improve_angles"] = improved
    if sol.levels is not None:
        # the history (and so the iterations, flips and inversion counts) is the finest
        # level's; every level's count and steps are in `levels`
        metrics["levels"] = [dict(r) for r in sol.levels]
        metrics["angle_target"] = dict(sol.quality)
    write_mesh(out / "mesh.vtu", sol.mesh)
    write_text_atomic(out / "history.csv", history_csv(h))
    if figures is not None and not interrupted:  # an interrupted run stops quickly
        label = f"{s.energy.upper()} {metrics['method']}"
        title = f"{label} after {sol.n_steps} iterations: min angle {quality['min_angle_deg']:.1f}°"
        figures.draw("mesh.png", sol.mesh, title)
        for name, png in figures.collect().items():
            write_bytes_atomic(out / name, png)
    # last: a folder with metrics.json is a run that ended (finished or interrupted)
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    return metrics, out


def _initial_title(mesh) -> str:
    before = host_mesh_quality(host_array(mesh.points), host_array(mesh.triangles))
    return f"initial mesh: {mesh.n_points} vertices, min angle {before['min_angle_deg']:.1f}°"


class _FigureProcess:
    """The run's figures, drawn by `_figures.py` run as a program (NumPy and
    matplotlib, no JAX: see there why a process). `draw` hands a mesh over as soon as it
    is known (a writer thread sends it: the pipe takes 64 KiB at a time, and the
    process reads only between figures); `collect` waits for the PNGs, in the order
    sent. A figure the process could not draw (it failed to start, died, timed out or
    answered with an error) is drawn here instead, so the run's files are the same
    either way."""

    TIMEOUT_S = 300.0

    def __init__(self):
        self.requests: list[dict] = []
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        try:
            self.proc = subprocess.Popen(
                # -P: the script's folder (this package, with its `io.py`) is not put
                # first on the module path
                [sys.executable, "-P", _figures.__file__],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
            )
        except OSError:
            self.proc = None
            return
        self.writer = threading.Thread(target=self._send, name="diffmesh-figures", daemon=True)
        self.writer.start()

    def _send(self) -> None:
        stdin = self.proc.stdin
        try:
            while (request := self.queue.get()) is not None:
                pickle.dump(request, stdin, protocol=pickle.HIGHEST_PROTOCOL)
                stdin.flush()
        except (OSError, ValueError):  # it died: `collect` draws what is missing
            pass
        finally:
            with contextlib.suppress(OSError, ValueError):
                stdin.close()

    def draw(self, name: str, mesh, title: str) -> None:
        request = dict(
            name=name,
            points=host_array(mesh.points),
            triangles=host_array(mesh.triangles),
            title=title,
        )
        self.requests.append(request)
        if self.proc is not None:
            self.queue.put(request)

    def collect(self) -> dict[str, bytes]:
        got = {}
        if self.proc is not None:
            self.queue.put(None)  # the last request: the process ends after answering
            out = []
            reader = threading.Thread(target=lambda: out.append(self.proc.stdout.read()))
            reader.start()
            reader.join(self.TIMEOUT_S)
            if reader.is_alive():
                self.close()
                reader.join()
            stream = _io.BytesIO(out[0] if out else b"")
            while True:
                try:
                    name, png, error = pickle.load(stream)
                except Exception:  # the end, or what a dying process left
                    break
                if error is None:
                    got[name] = png
        return {
            r["name"]: got.get(r["name"])
            or _figures.mesh_png(r["points"], r["triangles"], r["title"])
            for r in self.requests
        }

    def close(self) -> None:
        """End the process (killed if still drawing: an interrupted or failed run) and
        release its pipes."""
        if self.proc is None:
            return
        self.queue.put(None)
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self.writer.join()  # it closes the process's stdin
        self.proc.stdout.close()


def _generate(cfg, kwargs, stop):
    """`generate_mesh` for `mesh.kind=multilevel`: `(solution, interrupted)`; `stop` is
    asked between levels."""
    options = kwargs["options"]
    defaults = SolverOptions()
    # only the options the config sets: generate_mesh treats a given `fix_boundary` or
    # `warm_start` differently from an absent one
    given = {
        f.name: getattr(options, f.name)
        for f in dataclasses.fields(options)
        if f.name != "max_steps" and getattr(options, f.name) != getattr(defaults, f.name)
    }
    stopped = []

    def asked():
        if stop is not None and stop():
            stopped.append(True)
        return bool(stopped)

    s = cfg.solver
    extra = {"u": kwargs["u"]} if s.energy == "odt" else {}
    sol = generate_mesh(
        kwargs["domain"],
        int(cfg.mesh.n),
        s.energy,
        rho=kwargs["rho"],
        seed=int(cfg.mesh.seed),
        coarse=int(cfg.mesh.coarse),
        method=s.method,
        coarse_steps=int(s.max_steps),
        level_steps=int(cfg.mesh.level_steps),
        max_splits=int(cfg.mesh.max_splits),
        coarse_solver=None if cfg.mesh.coarse_solver == "auto" else str(cfg.mesh.coarse_solver),
        stop=asked,
        **extra,
        **given,
    )
    return sol, bool(stopped)


def run_failed(metrics: dict) -> str | None:
    """Why a finished run counts as failed (exit code 1), or `None`."""
    if metrics["result"] == Result.NONFINITE.name.lower():
        return "the energy became non-finite (the last finite mesh was written)"
    if metrics["n_inverted"] > 0:
        return f"{metrics['n_inverted']} inverted triangles in the final mesh"
    return None
