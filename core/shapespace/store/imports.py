"""``shapespace models import``: a model from elsewhere (statismo, Basel Face Model, FLAME) added to the store.

The file is read by its content (:func:`shapespace.io.imported_models.read_foreign`), converted to
millimetres, given the landmarks of a landmark file if one is named, and saved as a shapespace model
``<store>/models/<name>.npz``: from then on its name works wherever a model does (``fit``, ``info``,
``batch``, the Blender drop-down, the MeshLab filter).
"""
from __future__ import annotations

import re
from pathlib import Path

from ..errors import ShapespaceError
from .catalog import is_model_name, models_folder

__all__ = ["import_model", "default_name"]


def default_name(path) -> str:
    """The store name of an imported file: its stem with anything but letters, digits, ``.``, ``_``, ``-``
    replaced by ``-`` (``model2017-1_bfm_nomouth.h5`` -> ``model2017-1_bfm_nomouth``)."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "-", Path(path).stem).strip("-.") or "imported"
    return stem if stem[0].isalnum() else f"m{stem}"


def import_model(path, name: str | None = None, units: str | None = None, landmarks=None, out=None,
                 overwrite: bool = False):
    """Convert a statismo / BFM HDF5 file or a FLAME npz into a stored model.

    Parameters
    ----------
    path : str or Path
        The model file (recognised by its content, not its suffix).
    name : str, optional
        Its store name (default: :func:`default_name`).
    units : {"mm", "m"} or None
        The file's unit; None infers it from the size (a face or head ~0.2 across is in metres).
    landmarks : str or Path, optional
        A landmark file in the model file's units (Scalismo JSON, ``.pp``, CSV, ...): each point
        becomes the nearest vertex of the mean.
    out : str or Path, optional
        The model folder (default: the store's).
    overwrite : bool
        Replace a model of that name.

    Returns
    -------
    model : PCAModel
    target : Path
        The model file written.

    Raises
    ------
    ShapespaceError
        One line: a bad name, a name taken, or what is wrong with the file; nothing is written then.
    """
    from ..io.imported_models import attach_landmarks, foreign_format, read_foreign
    from ..io.modelfile import save_model
    path = Path(path)
    if not path.is_file():
        raise ShapespaceError(f"{path}: no such model file")
    name = default_name(path) if name is None else str(name)
    if name.endswith(".npz"):
        name = name[:-4]
    if not is_model_name(name):
        raise ShapespaceError(f"--name {name!r}: a model name is letters, digits, '.', '_' and '-' "
                              "(starting with a letter or digit)")
    folder = Path(out) if out is not None else models_folder()
    target = folder / f"{name}.npz"
    if target.exists() and not overwrite:
        raise ShapespaceError(f"{target}: a model called {name!r} exists already; choose another --name")
    fmt = foreign_format(path)
    if fmt is None:
        raise ShapespaceError(f"{path}: not a statismo / Basel Face Model HDF5 file nor a FLAME npz "
                              "(a shapespace model needs no import: copy it into the store's models folder)")
    model = read_foreign(path, units=units, fmt=fmt)
    if landmarks is not None:
        attach_landmarks(model, landmarks)
    model.training_["imported_as"] = name
    folder.mkdir(parents=True, exist_ok=True)
    save_model(model, target)
    return model, target
