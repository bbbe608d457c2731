"""trimesh's exchange loaders and exporters, used without any processing of the mesh.

Reading keeps the file's vertices and their order (nothing merged, split or
dropped); writing keeps the order given. PLY, OFF and STL are read here,
OBJ and STL written (:mod:`shapespace.io.formats` says which format uses what).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError, one_line
from .mesh_arrays import fan_triangles, vertex_colors

__all__ = ["trimesh_load", "trimesh_arrays", "trimesh_export"]


def _kwargs_arrays(kw: dict) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices and faces from a trimesh loader's keyword dict."""
    if "vertices" in kw:
        return np.asarray(kw["vertices"]), kw.get("faces")
    parts = list((kw.get("geometry") or {}).values())
    vs, fs, offset = [], [], 0
    for sub in parts:
        v, f = _kwargs_arrays(sub)
        vs.append(np.asarray(v, dtype=np.float64).reshape(-1, 3))
        if f is not None:
            fs.append(np.asarray(f, dtype=np.int64).reshape(-1, 3) + offset)
        offset += len(vs[-1])
    if not vs:
        return np.zeros((0, 3)), None
    return np.concatenate(vs), (np.concatenate(fs) if fs else None)


def trimesh_load(path: Path, kind: str) -> dict:
    """Run one of trimesh's exchange loaders on an open file."""
    from trimesh.exchange import off, ply, stl

    loader = {
        "PLY": lambda fh: ply.load_ply(fh, fix_texture=False, skip_materials=True),
        "OFF": off.load_off,
        "STL": stl.load_stl,
    }[kind]
    try:
        if path.stat().st_size == 0:
            raise ShapespaceError(f"{path}: empty file")
        with open(path, "rb") as fh:
            return loader(fh)
    except ShapespaceError:
        raise
    except OSError as exc:
        raise ShapespaceError(f"{path}: cannot read ({exc.strerror or one_line(exc)})") from exc
    except Exception as exc:  # trimesh raises anything on malformed input
        raise ShapespaceError(f"{path}: cannot read {kind} file ({one_line(exc)})") from exc


def trimesh_arrays(path: Path, kind: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices (file order) and faces of a ``kind`` (``'PLY'``, ``'OFF'``, ``'STL'``) file read by trimesh.

    Polygons that trimesh leaves as ragged lists are fan-split.
    """
    v, f = _kwargs_arrays(trimesh_load(path, kind))
    try:                                     # ragged rows (an ASCII PLY row short of a number) -> objects
        v = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        v = None
    if v is not None and v.size == 0:
        v = v.reshape(0, 3)
    if v is None or v.ndim != 2 or v.shape[1] != 3:
        raise ShapespaceError(f"{path}: cannot read {kind} file (vertex rows without 3 numbers each)")
    if f is not None and np.asarray(f).size:
        f = np.asarray(f)
        if f.ndim != 2 or f.shape[1] != 3:
            # ragged polygon lists that trimesh did not triangulate
            polys = [np.asarray(p, dtype=np.int64).ravel() for p in f]
            counts = np.array([len(p) for p in polys], dtype=np.int64)
            f = fan_triangles(np.concatenate(polys), counts)
    return v, f


def trimesh_export(path: Path, v: np.ndarray, f: np.ndarray, colors, kind: str, **kwargs) -> bytes:
    """The bytes of trimesh's ``kind`` exporter for a mesh (vertex order kept; colours when given)."""
    import trimesh
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False, validate=False)
    if colors is not None:
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=vertex_colors(path, colors, len(v)))
    data = mesh.export(file_type=kind, **kwargs)
    return data.encode("utf-8") if isinstance(data, str) else data
