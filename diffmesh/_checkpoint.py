"""Checkpoints of the optimisation loop: the whole carry in one `.npz` file, written
atomically, with the fingerprint that ties it to its run.

`drive` writes `checkpoint.npz` every `checkpoint_every` iterations (at chunk
boundaries) and when `stop` ends a run; `resume` reads it back into the structure of
`Optimizer.init`, so the loop goes on from the same carry and ends with the same mesh,
history and result as a run that was never interrupted. The file holds every array leaf
of the `LoopState`, the main stage's starting mesh (what a warm start produced), the
vertex order of `spatial_order`, the times so far, the warm start's records and a
fingerprint (method, `max_steps`, digests of the optimizer, of the starting mesh and of
the carry's structure); a checkpoint of another run is refused, naming what differs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import zipfile
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .io import atomic_path


FORMAT_VERSION = 1
"""The version of the checkpoint layout; a file of another version is refused."""
CHECKPOINT_NAME = "checkpoint.npz"
"""The file name of a checkpoint inside `checkpoint_dir`."""

_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


@dataclasses.dataclass(frozen=True)
class Checkpoints:
    """Checked checkpoint arguments (`checkpoints`).

    **Fields:** `every` (iterations between checkpoints, or `None`: write none), `path`
    (the file to write, or `None`), `resume` (the file to continue from, or `None`).
    """

    every: int | None = None
    path: Path | None = None
    resume: Path | None = None


def checkpoints(
    checkpoint_every: int | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    resume: bool | str | os.PathLike = False,
    chunk: int | None = None,
) -> Checkpoints:
    """Check the checkpoint arguments of `optimize` and `drive` before any work.

    **Arguments:** as `optimize`'s: `checkpoint_every` (a positive integer, a multiple of
    `chunk` when that is given), `checkpoint_dir` (the folder, made if missing; with
    `resume` as a path and no `checkpoint_dir`, the checkpoint's own folder), `resume`
    (`True`: `checkpoint_dir/checkpoint.npz`; a path: that file, or a folder holding
    one).

    **Returns:** a `Checkpoints`.

    **Raises:** `ValueError` naming the argument.
    """
    every = checkpoint_every
    if every is not None and (
        isinstance(every, bool) or not isinstance(every, int | np.integer) or every < 1
    ):
        raise ValueError(f"`checkpoint_every` must be a positive integer or None, got {every!r}.")
    if not isinstance(resume, bool | str | os.PathLike):
        raise ValueError(f"`resume` must be a bool or a path, got {type(resume).__name__}.")
    source = None
    if resume is True:
        if checkpoint_dir is None:
            raise ValueError(
                f"`resume=True` reads `checkpoint_dir`/{CHECKPOINT_NAME}, but `checkpoint_dir` "
                "is None: pass it, or pass `resume` as the checkpoint's path."
            )
        source = Path(checkpoint_dir) / CHECKPOINT_NAME
    elif resume is not False:
        source = Path(resume)
        if source.is_dir():
            source = source / CHECKPOINT_NAME
    if source is not None and not source.is_file():
        raise ValueError(f"`resume`: there is no checkpoint file at {str(source)!r}.")
    path = None
    if every is not None:
        if checkpoint_dir is None and source is None:
            raise ValueError(
                "`checkpoint_every` needs `checkpoint_dir`, the folder to write "
                f"{CHECKPOINT_NAME} into."
            )
        folder = Path(checkpoint_dir) if checkpoint_dir is not None else source.parent
        if folder.exists() and not folder.is_dir():
            raise ValueError(f"`checkpoint_dir` {str(folder)!r} is not a folder.")
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / CHECKPOINT_NAME
        if isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1 and every % chunk:
            raise ValueError(
                f"`checkpoint_every` ({every}) must be a multiple of `chunk` ({chunk}): "
                "checkpoints are written at chunk boundaries."
            )
        every = int(every)
    elif checkpoint_dir is not None and source is None:
        raise ValueError(
            "`checkpoint_dir` is given but `checkpoint_every` is None: pass "
            "`checkpoint_every` to write checkpoints (or `resume` to read one)."
        )
    return Checkpoints(every=every, path=path, resume=source)


def _digest(leaves) -> str:
    """A short SHA-256 of arrays (dtype, shape, bytes) and other leaves (their `repr`,
    functions by qualified name)."""
    h = hashlib.sha256()
    for leaf in leaves:
        if isinstance(leaf, jax.Array | np.ndarray | np.generic):
            a = np.ascontiguousarray(np.asarray(leaf))
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.tobytes())
        elif callable(leaf):
            name = getattr(leaf, "__qualname__", type(leaf).__qualname__)
            h.update(f"{getattr(leaf, '__module__', '')}.{name}".encode())
        else:
            h.update(_ADDRESS.sub("", repr(leaf)).encode())
    return h.hexdigest()[:16]


def _structure(tree) -> str:
    return _ADDRESS.sub("", str(jax.tree.structure(tree)))


def mesh_digest(mesh) -> str:
    """The digest of a mesh's arrays (points, connectivity, tags)."""
    return _digest(jax.tree.leaves(mesh))


def state_digest(carry) -> str:
    """The digest of a carry's structure: its tree and each leaf's dtype and shape (a
    `ShapeDtypeStruct` template gives the same as the arrays)."""
    parts = [_structure(carry)]
    for leaf in jax.tree.leaves(carry):
        if eqx.is_array(leaf) or isinstance(leaf, jax.ShapeDtypeStruct):
            parts.append(f"{np.dtype(leaf.dtype)}{tuple(leaf.shape)}")
        else:
            parts.append(type(leaf).__qualname__)
    return _digest(parts)


def fingerprint(opt, origin, *, reorder: bool, stages) -> dict:
    """What identifies a run, less the carry's structure (`state_digest`): the method,
    `max_steps`, the digest of the `Optimizer` (its tree, options and energy
    parameters), the digest of the mesh the run started from (`origin`, before any warm
    start), `reorder` and the warm start's stages (names and steps)."""
    warm = None if stages is None else [[s["stage"], int(s["n_steps"])] for s in stages]
    return dict(
        method=opt.method_name,
        max_steps=int(opt.max_steps),
        optimizer=_digest([_structure(opt), *jax.tree.leaves(opt)]),
        mesh=mesh_digest(origin),
        reorder=bool(reorder),
        warm_start=warm,
    )


_WHAT = {
    "method": "the method",
    "max_steps": "`max_steps`",
    "optimizer": "the energy or the solver options",
    "mesh": "the starting mesh",
    "reorder": "`reorder`",
    "warm_start": "the warm start",
    "state": "the loop state's structure",
}
_SHOWN = ("method", "max_steps", "reorder", "warm_start")


def check_fingerprint(path: Path, saved: dict, current: dict) -> None:
    """Refuse to resume a checkpoint of another run.

    **Raises:** `ValueError` naming `resume`, the file and every item that differs.
    """
    diffs = []
    for key in current:
        if saved.get(key) != current[key]:
            what = _WHAT.get(key, key)
            if key in _SHOWN:
                what += f" ({saved.get(key)!r} in the checkpoint, {current[key]!r} here)"
            diffs.append(what)
    if diffs:
        raise ValueError(
            f"`resume`: the checkpoint {str(path)!r} belongs to a different run; what "
            "differs: " + "; ".join(diffs) + "."
        )


@dataclasses.dataclass(frozen=True)
class Saved:
    """A checkpoint read back (`load`): `state` (the carry's array leaves), `start` (the
    main stage's starting mesh's leaves), `order` (or `None`), `fingerprint`,
    `wall_time_s`, `compile_time_s`, `stages` (the warm start's records, or `None`)."""

    path: Path
    state: list
    start: list
    order: np.ndarray | None
    fingerprint: dict
    wall_time_s: float
    compile_time_s: float
    stages: tuple | None


def save(
    path: Path,
    carry,
    *,
    start,
    order,
    fingerprint: dict,
    wall_time_s: float,
    compile_time_s: float,
    stages=None,
) -> Path:
    """Write a checkpoint: a temporary `.npz` beside `path`, renamed onto it.

    **Arguments:** `carry` (the `LoopState`), `start` (the mesh this stage started from,
    before any renumbering), `order` (`spatial_order`'s, or `None`), `fingerprint` (with
    `state`), the times so far and the warm start's records.

    **Returns:** `path`.
    """
    arrays = {}
    for i, leaf in enumerate(x for x in jax.tree.leaves(carry) if eqx.is_array(x)):
        arrays[f"state_{i:05d}"] = np.asarray(leaf)
    for i, leaf in enumerate(jax.tree.leaves(start)):
        arrays[f"start_{i:05d}"] = np.asarray(leaf)
    if order is not None:
        arrays["order"] = np.asarray(order)
    meta = dict(
        version=FORMAT_VERSION,
        fingerprint=fingerprint,
        wall_time_s=float(wall_time_s),
        compile_time_s=float(compile_time_s),
        stages=None if stages is None else list(stages),
    )
    arrays["meta"] = np.asarray(json.dumps(meta))
    with atomic_path(path) as tmp:
        np.savez(tmp, **arrays)
    return path


def load(path: Path) -> Saved:
    """Read a checkpoint written by `save`.

    **Raises:** `ValueError` naming `resume` for a file that is not a diffmesh
    checkpoint or one of another format version.
    """
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            names = sorted(f.files)
            state = [f[n] for n in names if n.startswith("state_")]
            start = [f[n] for n in names if n.startswith("start_")]
            order = f["order"] if "order" in names else None
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise ValueError(
            f"`resume`: {str(path)!r} is not a diffmesh checkpoint ({type(e).__name__}: {e})."
        ) from None
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"`resume`: {str(path)!r} has checkpoint format {meta.get('version')!r}; this "
            f"diffmesh reads format {FORMAT_VERSION}."
        )
    stages = meta["stages"]
    return Saved(
        path=Path(path),
        state=state,
        start=start,
        order=order,
        fingerprint=meta["fingerprint"],
        wall_time_s=meta["wall_time_s"],
        compile_time_s=meta["compile_time_s"],
        stages=None if stages is None else tuple(stages),
    )


def _as_leaf(value: np.ndarray, like: jax.ShapeDtypeStruct) -> jax.Array:
    """`value` as a JAX array of `like`'s dtype, weakly typed where `like` is (a weak
    scalar comes back as one, so the compiled loop is reused rather than retraced)."""
    if like.weak_type and value.ndim == 0:
        weak = jnp.asarray(value.item())
        if weak.dtype == like.dtype:
            return weak
    return jnp.asarray(value, dtype=like.dtype)


def restore(saved: Saved, template):
    """The carry of a checkpoint in the structure of `template` (`eqx.filter_eval_shape`
    of `Optimizer.init`): its array leaves are replaced by the saved ones, in order;
    other leaves are the template's."""
    leaves, treedef = jax.tree.flatten(template)
    values = iter(saved.state)
    out = [_as_leaf(next(values), t) if isinstance(t, jax.ShapeDtypeStruct) else t for t in leaves]
    return jax.tree.unflatten(treedef, out)


def start_mesh(saved: Saved, like):
    """The main stage's starting mesh of a checkpoint, in the structure of `like`."""
    return jax.tree.unflatten(jax.tree.structure(like), [jnp.asarray(a) for a in saved.start])
