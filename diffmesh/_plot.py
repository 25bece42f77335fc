"""Figures of meshes (matplotlib, headless), written atomically."""

from __future__ import annotations

import io as _io
import os
from pathlib import Path

import numpy as np

from ._geometry import is_padding
from ._metrics import host_angles
from .io import atomic_path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | os.PathLike, dpi: int = 150) -> Path:
    """`fig.savefig` into a temporary file beside `path`, then an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format=path.suffix.lstrip(".") or "png")
    finally:
        _pyplot().close(fig)
    return path


def plot_mesh(mesh, path=None, *, title: str | None = None, color_by: str = "min_angle", ax=None):
    """Draw a mesh, triangles coloured by their smallest angle (degrees).

    **Arguments:** `mesh`: a `Mesh`; `path`: write a PNG there (atomically) when given;
    `title`; `color_by`: `"min_angle"` or `"none"`; `ax`: draw into an existing axes.

    **Returns:** the figure.
    """
    plt = _pyplot()
    if ax is None:
        fig, ax = plt.subplots(figsize=_FIGSIZE)
    else:
        fig = ax.figure
    _draw(fig, ax, np.asarray(mesh.points), np.asarray(mesh.triangles), title, color_by)
    if path is not None:
        save_figure(fig, path)
    return fig


def mesh_png(points, triangles, title: str | None = None, dpi: int = 150) -> bytes:
    """The PNG `plot_mesh` writes, as bytes, drawn on a bare `Figure` without pyplot.

    Safe in a worker thread (no pyplot state), so `run_experiment` draws the initial
    mesh while the optimisation loop compiles; the host arrays are all it reads.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=_FIGSIZE)
    _draw(fig, fig.add_subplot(), np.asarray(points), np.asarray(triangles), title, "min_angle")
    buf = _io.BytesIO()
    fig.savefig(buf, dpi=dpi, bbox_inches="tight", format="png")
    return buf.getvalue()


_FIGSIZE = (6, 6)


def _draw(fig, ax, p, t, title, color_by):
    t = t[~is_padding(t)]
    if color_by == "min_angle":
        a = host_angles(p, t).min(axis=1)  # NumPy: nothing to compile for a figure
        pc = ax.tripcolor(p[:, 0], p[:, 1], t, facecolors=a, cmap="viridis", vmin=0, vmax=60)
        fig.colorbar(pc, ax=ax, shrink=0.8, label="smallest angle of the triangle (degrees)")
    lw = max(0.05, min(0.6, 30.0 / np.sqrt(len(t))))
    ax.triplot(p[:, 0], p[:, 1], t, color="k", lw=lw)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    if title:
        ax.set_title(title)
