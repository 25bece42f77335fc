"""What the optimisation loop returns: result codes with messages, and `Solution`."""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import numpy as np

from ._mesh import Mesh


class Result(enum.IntEnum):
    """Result codes of `optimize` (`Solution.result`); `Result.X.message` says what each
    means."""

    SUCCESSFUL = 0
    """A stopping tolerance was met."""
    MAX_STEPS_REACHED = 1
    """`max_steps` iterations without meeting a tolerance."""
    STALLED = 2
    """No admissible step made progress; the last valid mesh is returned."""
    NONFINITE = 3
    """The energy became non-finite; the last finite mesh is returned."""

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Result.SUCCESSFUL: "a stopping tolerance (rtol, gtol or xtol) was met",
    Result.MAX_STEPS_REACHED: "max_steps iterations ran without meeting a tolerance",
    Result.STALLED: "no admissible step made progress; the last valid mesh is returned",
    Result.NONFINITE: "the energy became non-finite; the last finite mesh is returned",
}

HISTORY_KEYS = (
    "energy",
    "grad_norm",
    "max_displacement",
    "flips",
    "min_angle_deg",
    "n_inverted",
    "step_size",
    "reset",
)
"""The per-iteration records of `Solution.history`."""


class Solution(eqx.Module):
    """What `optimize` and `Optimizer.solve` return.

    **Fields:** `mesh` (the final mesh, always valid), `result` (a `Result` code),
    `n_steps`, `history` (dict of per-iteration arrays, keys `HISTORY_KEYS`; entry `k`
    describes the mesh after iteration `k`, entry 0 the initial mesh), `wall_time_s` and
    `compile_time_s` (the first compiled call: compilation plus one iteration, or plus
    the first `chunk`; `None` from `Optimizer.solve`, which runs inside the caller's
    `jit`). From `optimize` the history holds NumPy arrays of length `n_steps + 1`; from
    `Optimizer.solve` JAX arrays of length `Optimizer.history_size` (at least
    `max_steps + 1`), zero after `n_steps`.
    `levels` (from `generate_mesh`): one dict per level; `stages` (from `optimize` with
    `warm_start`): the warm start's and the method's steps and times; `quality` (from
    `generate_mesh`): whether the mesh meets the angle target (`generate_mesh`'s
    docstring), and why not.
    """

    mesh: Mesh
    result: int | jax.Array
    n_steps: int | jax.Array
    history: dict
    wall_time_s: float | None = None
    compile_time_s: float | None = None
    levels: tuple | None = None
    stages: tuple | None = None
    quality: dict | None = None

    @property
    def result_name(self) -> str:
        return self._code.name.lower()

    @property
    def message(self) -> str:
        return self._code.message

    @property
    def _code(self) -> Result:
        return Result(int(np.asarray(self.result)))
