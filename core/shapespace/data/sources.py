"""Resolve a training SOURCE (mesh folder, ICT folder, ICT npz, ``synthetic:N``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from .training import TrainingSet

MESH_SUFFIXES = (".obj", ".ply", ".off")


def load_training_set(source, samples: int = 100, seed: int = 0) -> TrainingSet:
    """Load a registered training set.

    Parameters
    ----------
    source : str or path or list of paths
        ``synthetic:N`` (the project's generator, N faces, seeded by
        ``seed``); an ICT-FaceKit npz or ``FaceXModel`` folder (``samples``
        identities drawn with ``seed``); a folder or list of meshes with
        identical topology.
    samples, seed : int
        For ICT sources: how many identities to draw, and the seed.
    """
    if isinstance(source, (list, tuple)):
        return from_meshes(source)
    text = str(source)
    if text.startswith("synthetic:") or text == "synthetic":
        from . import synthetic
        count = text.partition(":")[2] or "100"
        try:
            n = int(count)
        except ValueError:
            raise ShapespaceError(f"synthetic source needs a count, e.g. synthetic:100, got {text!r}") from None
        if n < 2:
            raise ShapespaceError(f"synthetic source needs at least 2 faces, got {n}")
        return synthetic.training_set(n, seed=seed)
    path = Path(text)
    if not path.exists():
        raise ShapespaceError(f"{path}: no such file or folder")
    from . import ict
    if path.is_file() and path.suffix == ".npz":
        return ict.sample_ict(*ict.load_ict_npz(path), samples=samples, seed=seed, source=str(path),
                              head=ict.load_ict_head_npz(path))
    if path.is_dir() and ((path / "generic_neutral_mesh.obj").is_file()
                          or (path / "FaceXModel" / "generic_neutral_mesh.obj").is_file()):
        return ict.sample_ict(*ict.load_ict_folder(path), samples=samples, seed=seed, source=str(path),
                              head=ict.load_ict_head_folder(path))
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
        if not files:
            raise ShapespaceError(f"{path}: no meshes ({', '.join(MESH_SUFFIXES)}) in folder")
        ts = from_meshes(files)
        lm_file = path / "landmarks.json"
        if lm_file.is_file():
            ts.landmarks = _read_landmark_indices(lm_file, ts.n_vertices)
        ts.source = str(path)
        return ts
    raise ShapespaceError(f"{path}: not a training source (expected a mesh folder, an ICT npz/folder or synthetic:N)")


def from_meshes(paths) -> TrainingSet:
    """Training set from meshes with identical topology (vertex order kept).

    A mesh whose vertex count or triangles differ from the first is refused
    with its file name.
    """
    from ..io.meshes import read_mesh
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise ShapespaceError(f"need at least 2 meshes, got {len(paths)}")
    first_v, first_f = read_mesh(paths[0])
    shapes = [first_v]
    for p in paths[1:]:
        v, f = read_mesh(p)
        if v.shape != first_v.shape:
            raise ShapespaceError(
                f"{p}: {v.shape[0]} vertices, but {paths[0].name} has {first_v.shape[0]} (meshes must share one topology)")
        if f.shape != first_f.shape or not np.array_equal(f, first_f):
            raise ShapespaceError(f"{p}: triangles differ from {paths[0].name} (meshes must share one topology)")
        shapes.append(v)
    return TrainingSet(np.stack(shapes), first_f, {}, "mm", [p.stem for p in paths],
                       str(paths[0].parent))


def _read_landmark_indices(path: Path, n: int) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ShapespaceError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ShapespaceError(f"{path}: expected an object name -> vertex index")
    out = {}
    for name, idx in data.items():
        if not isinstance(idx, int) or not 0 <= idx < n:
            raise ShapespaceError(f"{path}: landmark {name!r}: {idx!r} is not a vertex index in 0..{n - 1}")
        out[str(name)] = idx
    return out
