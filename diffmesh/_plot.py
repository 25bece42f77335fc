"""Figures of meshes (matplotlib, headless), written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ._figures import FIGSIZE as _FIGSIZE, draw as _draw, mesh_png as mesh_png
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
