"""Figures of meshes from host arrays, in NumPy and matplotlib only (no JAX, no other
module of this package), so that this file also runs as a program of its own: the
figure process of `diffmesh run` (`_run._FigureProcess`).

Why a process: drawing a figure is Python work that holds the GIL (about 0.25 s at
2,000 vertices, and 0.5 s to import matplotlib), and the run's own host work before the
loop (the host Lloyd warm start) holds it too; measured, a drawing thread started with
it slowed the run by 0.5 s. A process draws on the other core with no lock to share.

As a program (`python -P _figures.py`): it reads pickled requests
`{"name", "points", "triangles", "title"}` from standard input until it closes, and
answers each, in order, with a pickled `(name, png bytes, None)` or `(name, None,
error)` on standard output. It writes no file.
"""

from __future__ import annotations

import io
import pickle
import sys

import numpy as np


FIGSIZE = (6, 6)


def host_angles(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """The angles of the triangles `tri` in degrees, `(n_triangles, 3)`, on the host in
    NumPy (the angle at corner k in column k): for host-side reports and figures, which
    would otherwise compile a program for one evaluation."""
    p = np.asarray(points, dtype=np.float64)[tri]
    ang = []
    for k in range(3):
        u, w = p[:, (k + 1) % 3] - p[:, k], p[:, (k + 2) % 3] - p[:, k]
        cross = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
        ang.append(np.arctan2(np.abs(cross), (u * w).sum(1)))
    return np.degrees(np.stack(ang, 1))


def draw(fig, ax, p, t, title, color_by):
    """Draw the triangles `t` of the points `p` into `ax` (padding rows `(v, v, v)` left
    out), coloured by their smallest angle when `color_by == "min_angle"`."""
    t = t[~((t[:, 0] == t[:, 1]) & (t[:, 1] == t[:, 2]))]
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


def mesh_png(points, triangles, title: str | None = None, dpi: int = 150) -> bytes:
    """The PNG `plot_mesh` writes, as bytes, drawn on a bare `Figure` without pyplot
    (no pyplot state: safe in a thread or this file's process); the host arrays are all
    it reads."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=FIGSIZE)
    draw(fig, fig.add_subplot(), np.asarray(points), np.asarray(triangles), title, "min_angle")
    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, bbox_inches="tight", format="png")
    return buf.getvalue()


def serve(stdin, stdout) -> None:
    """The figure process: answer every request on `stdin` (see the module's text)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure  # noqa: F401  (imported before the first request)

    while True:
        try:
            request = pickle.load(stdin)
        except EOFError:
            return
        name = request.get("name")
        try:
            png = mesh_png(request["points"], request["triangles"], request["title"])
            reply = (name, png, None)
        except Exception as e:  # the parent draws it itself and reports its own error
            reply = (name, None, f"{type(e).__name__}: {e}")
        pickle.dump(reply, stdout, protocol=pickle.HIGHEST_PROTOCOL)
        stdout.flush()


if __name__ == "__main__":
    serve(sys.stdin.buffer, sys.stdout.buffer)
