"""Model files: one ``.npz`` per model, loadable with ``allow_pickle=False``.

Common keys (every kind): ``format_version`` (int), ``kind`` (str), ``units``
(str), ``mean`` (n, 3), ``faces`` (F, 3), ``landmark_names`` (k,) str,
``landmark_indices`` (k,), ``std`` (d,) and ``training`` (a JSON string with
the training settings). Each kind adds its own arrays (see the model classes'
``array_shapes``).
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError, one_line
from ..models import KINDS, model_class
from ..models.base import FORMAT_VERSION
from .atomic import atomic_file

COMMON_KEYS = ("format_version", "kind", "units", "mean", "faces", "landmark_names",
               "landmark_indices", "std", "training")


def save_model(model, path) -> None:
    """Write ``model`` to ``path`` atomically (a temp file, then rename)."""
    arrays = model.to_arrays()
    with atomic_file(path) as fh:
        np.savez_compressed(fh, **arrays)


def read_model(path):
    """Read a model file written by :func:`save_model`.

    Store names (``"ict-local"``) are resolved by
    :func:`shapespace.load_model` (:func:`shapespace.store.catalog.load_model`),
    which then calls this reader.

    Returns the right model class (:class:`~shapespace.models.pca.PCAModel`
    or :class:`~shapespace.models.wavelet.WaveletModel`). Any problem (no
    such file, not a model file, unknown version or kind, missing key, wrong
    shape) raises a :class:`ShapespaceError` naming the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise ShapespaceError(f"{path}: no such model file")
    if not zipfile.is_zipfile(path):
        raise ShapespaceError(f"{path}: not a shapespace model file (not an .npz archive)")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise ShapespaceError(f"{path}: not a shapespace model file ({one_line(exc)})") from None
    if not isinstance(arrays, dict) or "format_version" not in arrays or "kind" not in arrays:
        raise ShapespaceError(f"{path}: not a shapespace model file (no format_version/kind)")
    try:
        version = int(arrays["format_version"])
    except (TypeError, ValueError):
        raise ShapespaceError(f"{path}: format_version is not an integer") from None
    if version != FORMAT_VERSION:
        raise ShapespaceError(
            f"{path}: unsupported model format version {version} (this shapespace reads {FORMAT_VERSION})")
    kind = str(arrays["kind"])
    if kind not in KINDS:
        raise ShapespaceError(f"{path}: unknown model kind {kind!r} (known: {', '.join(KINDS)})")
    for key in COMMON_KEYS:
        if key not in arrays:
            raise ShapespaceError(f"{path}: missing key {key!r}")
    cls = model_class(kind)
    _check_common(path, arrays)
    expected = cls.array_shapes(arrays)
    for key, shape in expected.items():
        if key not in arrays:
            raise ShapespaceError(f"{path}: missing key {key!r} for a {kind} model")
        _check_shape(path, key, arrays[key], shape)
    try:
        return cls.from_arrays(arrays)
    except ShapespaceError as exc:
        raise ShapespaceError(f"{path}: {exc}") from None
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise ShapespaceError(f"{path}: corrupt {kind} model ({one_line(exc)})") from None


def _check_common(path, arrays):
    mean = arrays["mean"]
    _check_shape(path, "mean", mean, (None, 3))
    n = mean.shape[0]
    _check_shape(path, "faces", arrays["faces"], (None, 3))
    _check_shape(path, "std", arrays["std"], (None,))
    names, idx = arrays["landmark_names"], arrays["landmark_indices"]
    if names.shape != idx.shape or names.ndim != 1:
        raise ShapespaceError(
            f"{path}: landmark_names {names.shape} and landmark_indices {idx.shape} differ in shape")
    for key in ("mean", "std"):
        if not np.issubdtype(arrays[key].dtype, np.floating) or not np.all(np.isfinite(arrays[key])):
            raise ShapespaceError(f"{path}: {key} must be finite floats")
    faces = arrays["faces"]
    if faces.size and (not np.issubdtype(faces.dtype, np.integer) or faces.min() < 0 or faces.max() >= n):
        raise ShapespaceError(f"{path}: faces index outside 0..{n - 1}")
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ShapespaceError(f"{path}: landmark_indices outside 0..{n - 1}")


def _check_shape(path, key, array, shape):
    ok = array.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, array.shape))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ShapespaceError(f"{path}: {key} has shape {array.shape}, expected {want}")
