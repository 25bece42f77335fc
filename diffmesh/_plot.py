"""Figures of meshes (matplotlib, headless), written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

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
    from ._metrics import angles

    plt = _pyplot()
    p = np.asarray(mesh.points)
    t = np.asarray(mesh.triangles)
    if ax is None:
        fig, ax = plt.subplots(figsize=(6, 6))
    else:
        fig = ax.figure
    if color_by == "min_angle":
        a = np.asarray(angles(mesh, degrees=True)).min(axis=1)
        pc = ax.tripcolor(p[:, 0], p[:, 1], t, facecolors=a, cmap="viridis", vmin=0, vmax=60)
        fig.colorbar(pc, ax=ax, shrink=0.8, label="smallest angle of the triangle (degrees)")
    lw = max(0.05, min(0.6, 30.0 / np.sqrt(len(t))))
    ax.triplot(p[:, 0], p[:, 1], t, color="k", lw=lw)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    if title:
        ax.set_title(title)
    if path is not None:
        save_figure(fig, path)
    return fig
