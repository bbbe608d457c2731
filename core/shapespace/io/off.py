"""OFF (Object File Format): meshes and point clouds read by trimesh, written here as ASCII OFF
(COFF, with RGBA per vertex, when there are colours: trimesh's OFF writer drops them)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import write_bytes_atomic
from .mesh_arrays import vertex_colors, writer_arrays
from .trimesh_exchange import trimesh_arrays

__all__ = ["read_off", "write_off"]


def read_off(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices (file order) and faces (polygons fan-split) of an OFF file."""
    return trimesh_arrays(path, "OFF")


def write_off(path, vertices, faces=None, colors=None, quality=None) -> None:
    """Write an ASCII OFF mesh (COFF with colours), atomically.

    Parameters
    ----------
    path : str or Path
    vertices : array_like, shape (n, 3)
        Written with 9 significant digits.
    faces : array_like, shape (F, 3), int, optional
    colors : array_like, shape (n, 3) or (n, 4), uint8, optional
        RGBA per vertex (alpha 255 when not given).
    quality : array_like, shape (n,), optional
        Not stored (OFF has no per-vertex scalar).
    """
    p = Path(path)
    v, f = writer_arrays(p, vertices, faces)
    write_bytes_atomic(p, _off_bytes(v, f, None if colors is None else vertex_colors(p, colors, len(v))))


def _off_bytes(v: np.ndarray, f: np.ndarray, colors) -> bytes:
    """ASCII OFF (COFF with RGBA per vertex when ``colors`` is given)."""
    lines = [("COFF" if colors is not None else "OFF"), f"{len(v)} {len(f)} 0"]
    if colors is not None:
        rgba = colors if colors.shape[1] == 4 else np.column_stack([colors, np.full(len(v), 255, np.uint8)])
        lines += [f"{x:.9g} {y:.9g} {z:.9g} {r} {g} {b} {a}" for (x, y, z), (r, g, b, a) in zip(v, rgba)]
    else:
        lines += [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    lines += [f"3 {a} {b} {c}" for a, b, c in f]
    return ("\n".join(lines) + "\n").encode("ascii")

