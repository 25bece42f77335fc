"""Reading and writing meshes through meshio, atomically."""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from pathlib import Path

import meshio
import numpy as np

from ._free import tag_ghosts
from ._mesh import Mesh, VertexKind, host_array, is_padding


# Formats whose meshio writers keep point data, so the boundary tags survive a round trip.
_POINT_DATA_SUFFIXES = {".vtu", ".vtk", ".msh", ".xdmf", ".xmf"}


def read_mesh(path: str | os.PathLike, *, domain=None) -> Mesh:
    """Read any triangle mesh meshio understands (`.vtu`, `.msh`, `.obj`, `.off`, ...).

    Points with a third coordinate must be planar (all z equal). Boundary vertices are
    re-inferred (or tagged against `domain`); vertex tags written by `write_mesh` are
    restored where the format keeps point data.

    **Raises:** `ValueError` for a missing, unreadable or malformed file (naming the file
    and meshio's reason), a file without triangles, or a non-planar point set.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"`path` {str(path)!r} does not exist or is not a file.")
    m = _meshio_call("read", path, lambda: meshio.read(path))
    tri = [c.data for c in m.cells if c.type == "triangle"]
    if not tri:
        kinds = sorted({c.type for c in m.cells})
        raise ValueError(f"`path` {str(path)!r} holds no triangle cells (found {kinds}).")
    triangles = np.concatenate(tri)
    pts = np.asarray(m.points, dtype=np.float64)
    if pts.shape[1] == 3:
        if np.ptp(pts[:, 2]) > 1e-12 * max(1.0, float(np.abs(pts).max())):
            raise ValueError(f"`path` {str(path)!r} is not planar: its z coordinates vary.")
        pts = pts[:, :2]
    used = np.unique(triangles)
    if used.size != pts.shape[0]:
        # Drop points no triangle uses (meshio readers often keep such orphans).
        remap = np.full(pts.shape[0], -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        pts = pts[used]
        triangles = remap[triangles]
        kind = None
    else:
        kind = m.point_data.get("vertex_kind")
    fixed = None
    ghost = None
    if kind is not None and domain is None:
        kind = np.asarray(kind).astype(np.int64).reshape(-1)
        fixed = np.flatnonzero(kind == VertexKind.FIXED)
        ghost = kind == VertexKind.GHOST
    mesh = Mesh.from_arrays(pts, triangles, domain=domain, fixed=fixed)
    if ghost is not None and ghost.any():
        # a free-site mesh (`free_site_mesh`): its hull vertices are the ghosts again
        mesh = tag_ghosts(mesh, ghost)
    return mesh


def write_mesh(path: str | os.PathLike, mesh: Mesh, *, file_format: str | None = None) -> Path:
    """Write `mesh` with meshio (format from the suffix, e.g. `.vtu`, `.msh`, `.obj`).

    The file is written to a temporary name in the same folder and renamed into place,
    so a crash never leaves a half-written file at `path`. Padding triangles
    (`shard_mesh`, `pad_mesh`) are left out; a mesh sharded across processes is gathered
    (every process must call this, and each writes the file: give each its own `path`
    or write from one process after `strip_padding`).

    **Returns:** the path written.
    """
    path = Path(path)
    if not path.parent.exists():
        raise ValueError(f"the folder of `path` {str(path.parent)!r} does not exist.")
    pts = host_array(mesh.points).astype(np.float64)
    pts3 = np.column_stack([pts, np.zeros(pts.shape[0])])
    point_data = {}
    if path.suffix.lower() in _POINT_DATA_SUFFIXES:
        point_data = {"vertex_kind": host_array(mesh.vertex_kind).astype(np.int32)}
    tri = host_array(mesh.triangles).astype(np.int64)
    tri = tri[~is_padding(tri)]  # the padding of `shard_mesh` is no triangle
    out = meshio.Mesh(pts3, [("triangle", tri)], point_data=point_data)
    if path.suffix.lower() == ".msh" and file_format is None:
        file_format = "gmsh22"
    if file_format is None and path.suffix.lower() not in meshio.extension_to_filetypes:
        known = ", ".join(sorted(meshio.extension_to_filetypes)[:12])
        raise ValueError(
            f"`path` {str(path)!r}: meshio knows no mesh format with the suffix "
            f"{path.suffix!r} (known suffixes include {known}, ...); pass `file_format`."
        )
    with atomic_path(path) as tmp:
        _meshio_call("write", path, lambda: meshio.write(tmp, out, file_format=file_format), tmp)
    return path


def _meshio_call(what: str, path: Path, call, tmp=None):
    """Run a meshio read or write with its console output captured; any failure (meshio
    ends the process with `SystemExit` on some malformed files) becomes a `ValueError`
    that names `path` (never the temporary file) and meshio's reason."""
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            return call()
    except (Exception, SystemExit) as e:
        said = " ".join(out.getvalue().split())
        reason = f"{type(e).__name__}: {e}" if not isinstance(e, SystemExit) else ""
        reason = "; ".join(r for r in (said, reason) if r) or type(e).__name__
        if tmp is not None:
            reason = reason.replace(str(tmp), str(path))
        raise ValueError(f"meshio could not {what} `path` {str(path)!r}: {reason}") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """A temporary file beside `path` to write into; on a clean exit it gets the mode a
    plain `open` would give and is renamed onto `path`, otherwise it is removed. A crash
    never leaves a half-written file at `path`.

    **Yields:** the temporary file's path (same suffix as `path`).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def _umask() -> int:
    """The process umask (read by setting and restoring it): files written through
    `mkstemp` (mode 0600) get the mode a plain `open` would give them."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write `text` (UTF-8, newlines as given) to a temporary file beside `path`, then
    rename it into place."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to a temporary file beside `path`, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
    return path
