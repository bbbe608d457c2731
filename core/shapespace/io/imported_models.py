"""Models from elsewhere: what a model file is by its content, and the PCA model built from a foreign file.

A model path may name a shapespace ``.npz``, a statismo / Scalismo / Basel Face Model HDF5 file
(:mod:`~shapespace.io.statismo`) or a FLAME model in its open ``.npz`` layout (:mod:`~shapespace.io.flame`):
:func:`foreign_format` tells them apart by their bytes, never by the name. A foreign model becomes a
:class:`~shapespace.models.pca.PCAModel` in millimetres whose basis is the file's own (orthonormal or not:
an instance is ``mean + basis @ (std * alpha)``); its ``training_`` says where it came from, its units
before the conversion and how they were decided, and whether its basis is orthonormal.
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError

#: the signature of an HDF5 file (at offset 0, or after a user block of 512, 1024, 2048, ... bytes)
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
#: length units a foreign model may be in, and their size in millimetres
UNIT_MM = {"mm": 1.0, "m": 1000.0}
#: a face or head whose largest extent is below this is in metres (a face is ~0.2 m, ~200 mm)
METRES_BELOW = 2.0
#: ... and above this in millimetres; between the two the units must be given (``--units``)
MM_ABOVE = 50.0
#: the largest deviation of B^T B from the identity for a basis to count as orthonormal (float32 files)
ORTHONORMAL_TOL = 1e-3


def foreign_format(path) -> str | None:
    """What a model file is by its bytes: ``"statismo"`` (HDF5), ``"flame"`` (an npz with ``v_template`` and
    ``shapedirs`` and no ``format_version``), ``"pickle"`` (a pickled model, refused), or None (anything
    else: a shapespace model file, or not a model; :func:`~shapespace.io.modelfile.read_model` says which)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            if head == HDF5_MAGIC:
                return "statismo"
            size = path.stat().st_size
            offset = 512
            while offset + 8 <= min(size, 1 << 20):       # a user block before the HDF5 superblock
                fh.seek(offset)
                if fh.read(8) == HDF5_MAGIC:
                    return "statismo"
                offset *= 2
    except OSError:
        return None
    if head[:1] == b"\x80" or head[:2] in (b"(d", b"(l", b"}q", b"]q", b"(i"):
        return "pickle"
    if head[:4] == b"PK\x03\x04":
        try:
            with zipfile.ZipFile(path) as zf:
                names = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
        except (zipfile.BadZipFile, OSError, ValueError, NotImplementedError, EOFError):
            return None
        if {"v_template", "shapedirs"} <= names and "format_version" not in names:
            return "flame"
    return None


def read_foreign(path, units: str | None = None, fmt: str | None = None):
    """The :class:`~shapespace.models.pca.PCAModel` of a statismo / BFM HDF5 file or a FLAME npz.

    Parameters
    ----------
    path : str or Path
    units : {"mm", "m"} or None
        The file's length unit; None infers it from the size (:func:`decide_units`).
    fmt : str or None
        :func:`foreign_format`'s answer when the caller has it.

    Raises
    ------
    ShapespaceError
        One line naming the file: a pickled model (how to convert it), a damaged or incomplete file,
        a field of the wrong shape, or no h5py for an HDF5 file.
    """
    path = Path(path)
    fmt = fmt or foreign_format(path)
    if fmt == "statismo":
        from .statismo import read_statismo
        return read_statismo(path, units=units)
    if fmt in ("flame", "pickle"):
        from .flame import read_flame
        return read_flame(path, units=units)
    raise ShapespaceError(f"{path}: not a statismo / Basel Face Model HDF5 file nor a FLAME npz")


def decide_units(path, mean_points: np.ndarray, units: str | None) -> tuple[float, str, str]:
    """The file's unit: ``(millimetres per file unit, unit, how it was decided)``.

    Parameters
    ----------
    mean_points : ndarray, shape (n, 3)
        The mean shape, in file units.
    units : {"mm", "m"} or None
        Given by the user; None infers it from the mean's largest extent (below
        :data:`METRES_BELOW`: metres; above :data:`MM_ABOVE`: millimetres).
    """
    if units is not None:
        if units not in UNIT_MM:
            raise ShapespaceError(f"--units {units!r} unknown (mm or m)")
        return UNIT_MM[units], units, "given"
    extent = float(np.ptp(mean_points, axis=0).max()) if len(mean_points) else 0.0
    if 0.0 < extent < METRES_BELOW:
        return UNIT_MM["m"], "m", f"inferred from the size ({extent:.3g} across)"
    if extent > MM_ABOVE:
        return UNIT_MM["mm"], "mm", f"inferred from the size ({extent:.3g} across)"
    raise ShapespaceError(f"{path}: the mean is {extent:.3g} units across: neither a face in metres (~0.2) nor "
                          "in millimetres (~200); give the units (--units mm or --units m)")


def orthonormality(components: np.ndarray) -> float:
    """The largest entry of ``|B^T B - I|`` of a basis (d, n, 3) (0 for an orthonormal one)."""
    phi = components.reshape(components.shape[0], -1)
    gram = phi @ phi.T
    return float(np.abs(gram - np.eye(len(gram))).max()) if len(gram) else 0.0


def build_model(path, *, mean, faces, components, std, source_format: str, units: str | None, parts: dict,
                landmarks: dict | None = None, color: dict | None = None, extra: dict | None = None):
    """A :class:`~shapespace.models.pca.PCAModel` in millimetres from a foreign model's arrays in file units.

    Parameters
    ----------
    mean : ndarray, shape (n, 3)
        Mean shape, file units.
    faces : ndarray, shape (F, 3)
    components : ndarray, shape (d, n, 3)
        The file's basis, unchanged (orthonormal or not).
    std : ndarray, shape (d,)
        Standard deviation of each coefficient, file units (``sqrt(pcaVariance)``; FLAME: 1 per
        unit of its coefficients).
    source_format : str
        ``"statismo 0.9"``, ``"Basel Face Model (statismo 0.9)"``, ``"FLAME npz"``, ...
    units : {"mm", "m"} or None
        See :func:`decide_units`.
    parts : dict of str to int
        Components per part in order (``{"identity": 199, "expression": 100}``).
    landmarks : dict of str to int, optional
        Landmark name -> vertex index.
    color : dict, optional
        Per-vertex colour model: ``mean`` (n, 3), ``components`` (c, n, 3), ``std`` (c,), RGB in 0..1.
    extra : dict, optional
        More facts for ``training_`` (JSON-serialisable).
    """
    from ..models.pca import PCAModel
    mean = np.asarray(mean, dtype=np.float64)
    components = np.asarray(components, dtype=np.float64)
    std = np.asarray(std, dtype=np.float64)
    n = mean.shape[0]
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise ShapespaceError(f"{path}: a triangle indexes a vertex outside 0..{n - 1}")
    for what, array in (("mean", mean), ("basis", components), ("variance", std)):
        if not np.isfinite(array).all():
            raise ShapespaceError(f"{path}: the {what} holds numbers that are not finite")
    keep = std > 0
    if not keep.any():
        raise ShapespaceError(f"{path}: every component has zero variance: the model has no shape space")
    factor, unit, how = decide_units(path, mean, units)
    kept = {name: int(keep[start:start + k].sum()) for name, k, start in _spans(parts)}
    error = orthonormality(components[keep])
    training = {
        "source": f"{source_format}: {Path(path).name}", "source_file": str(Path(path).resolve()),
        "source_format": source_format, "source_units": unit, "units_from": how, "imported": True,
        "n_shapes": None, "n_components": int(keep.sum()), "parts": kept,
        "orthonormal": bool(error < ORTHONORMAL_TOL), "orthonormality_error": error,
        "dropped_zero_variance": int((~keep).sum()), **(extra or {}),
    }
    model = PCAModel.__new__(PCAModel)
    std_mm = std[keep] * factor
    # compactness from the variance of the shape along each component: std^2 |B_i|^2 (std^2 for a unit basis)
    spread = std_mm ** 2 * (components[keep].reshape(int(keep.sum()), -1) ** 2).sum(axis=1)
    model._set_parts(mean * factor, faces, landmarks or {}, "mm", components[keep], std_mm, spread)
    model.n_components, model.scale, model.training_, model.head_ = int(keep.sum()), False, training, None
    model.color_ = _checked_color(path, color, n)
    return model


def _spans(parts: dict):
    start = 0
    for name, k in parts.items():
        yield name, int(k), start
        start += int(k)


def _checked_color(path, color, n):
    if color is None:
        return None
    mean, comp, std = (np.asarray(color[k], dtype=np.float64) for k in ("mean", "components", "std"))
    if mean.shape != (n, 3) or comp.shape[1:] != (n, 3) or std.shape != (comp.shape[0],):
        raise ShapespaceError(f"{path}: the colour model's {mean.shape[0]} vertices are not the shape's {n}")
    keep = std > 0
    if not (np.isfinite(mean).all() and np.isfinite(comp).all() and np.isfinite(std).all()):
        raise ShapespaceError(f"{path}: the colour model holds numbers that are not finite")
    return {"mean": mean, "components": comp[keep], "std": std[keep]}


def attach_landmarks(model, path, factor: float | None = None) -> dict:
    """Landmarks of a file put on the model's mean: each point snapped to its nearest mean vertex.

    Parameters
    ----------
    model : PCAModel
        In millimetres; its ``landmarks_`` are replaced.
    path : str or Path
        Any landmark file :func:`~shapespace.io.landmarks.read_landmarks` reads (Scalismo's JSON
        landmarks, MeshLab ``.pp``, CSV, ...), in the model file's units; unnamed points are
        named ``"0"``, ``"1"``, ...
    factor : float, optional
        Millimetres per unit of the landmark file (default: the model file's units, as imported).

    Returns
    -------
    dict
        ``file``, ``count``, ``max_snap_mm`` (the largest distance from a point to its vertex).
    """
    from .landmarks import read_landmarks
    names, points = read_landmarks(path)
    if factor is None:
        factor = UNIT_MM[model.training_.get("source_units", "mm")]
    points = np.asarray(points, dtype=np.float64) * float(factor)
    names = names if names is not None else [str(i) for i in range(len(points))]
    nearest = np.zeros(len(points), dtype=np.int64)
    snap = np.zeros(len(points))
    for i, p in enumerate(points):                      # one point at a time: k x n distances never held
        d2 = ((model.mean_ - p) ** 2).sum(axis=1)
        nearest[i] = int(d2.argmin())
        snap[i] = float(np.sqrt(d2[nearest[i]]))
    model.landmarks_ = {str(name): int(i) for name, i in zip(names, nearest)}
    facts = {"file": str(Path(path).name), "count": len(names),
             "max_snap_mm": float(snap.max()) if len(snap) else 0.0}
    model.training_["landmarks_from"] = facts
    return facts
