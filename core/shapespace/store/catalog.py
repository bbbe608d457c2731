"""The per-user model store: where it is, what it holds, and model names resolved to files.

The store is a folder (``SHAPESPACE_HOME``, else the platform's user data
folder from :mod:`platformdirs`, e.g. ``~/.local/share/shapespace`` on Linux)
with ``models/<name>.npz`` (models by name) and ``sources/`` (downloaded
training sources). A model *name* is a file stem without a folder part,
such as ``ict-local``; it works wherever a model path does
(:func:`resolve_model`, and :func:`load_model`, which is
:func:`shapespace.load_model`).
"""
from __future__ import annotations

import json
import os
import re
import zipfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError

__all__ = ["home", "models_folder", "sources_folder", "StoredModel", "list_models", "resolve_model",
           "load_model", "is_model_name", "display_label", "MODEL_LABELS"]

#: labels the front ends show for the default models
MODEL_LABELS = {"ict-global": "ICT global", "ict-local": "ICT local"}
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def home() -> Path:
    """The store folder: ``$SHAPESPACE_HOME``, else the platform's user data folder for shapespace."""
    env = os.environ.get("SHAPESPACE_HOME", "").strip()
    if env:
        return Path(env).expanduser()
    import platformdirs
    return Path(platformdirs.user_data_dir("shapespace", appauthor=False))


def models_folder() -> Path:
    """``<home>/models``: one ``<name>.npz`` per stored model."""
    return home() / "models"


def sources_folder() -> Path:
    """``<home>/sources``: training sources fetched by ``shapespace models download``."""
    return home() / "sources"


def is_model_name(text) -> bool:
    """Whether ``text`` can be a store name (a bare file stem such as ``ict-local``, no folder part)."""
    text = str(text)
    return bool(_NAME.fullmatch(text)) and "/" not in text and "\\" not in text


def display_label(name: str) -> str:
    """The label a front end shows for a stored model (``ict-local`` -> ``ICT local``)."""
    return MODEL_LABELS.get(name, name)


@dataclass
class StoredModel:
    """One model of the store (or of an extra model folder).

    Attributes
    ----------
    name : str
        The file stem, used as the model's name.
    path : Path
    kind : str
        ``pca`` or ``wavelet`` (``?`` when the file cannot be read).
    size : int
        File size, bytes.
    source : str
        The training source recorded in the model.
    date : str
        When it was built (UTC, ISO 8601 to the second; the file time when not recorded).
    head : bool
        Whether the model carries a whole-head asset.
    """

    name: str
    path: Path
    kind: str
    size: int
    source: str
    date: str
    head: bool

    @property
    def label(self) -> str:
        return display_label(self.name)


def _describe(path: Path) -> StoredModel:
    kind, source, date, head = "?", "unreadable model file", "", False
    try:
        with np.load(path, allow_pickle=False) as data:      # only the small members are read
            kind = str(data["kind"])
            training = json.loads(str(data["training"]))
            head = any(k.startswith("head_") for k in data.files)
        source = str(training.get("source", "?"))
        date = str(training.get("built", ""))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError):
        pass
    st = path.stat()
    if not date:
        date = datetime.fromtimestamp(st.st_mtime, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return StoredModel(path.stem, path, kind, st.st_size, source, date, head)


def list_models(folders=None) -> list[StoredModel]:
    """The models of the store, and of ``folders`` before it (earlier folders win on equal names).

    Parameters
    ----------
    folders : list of path, optional
        Extra model folders searched before the store (e.g. the models bundled
        with the Blender add-on).

    Returns
    -------
    list of StoredModel, sorted by name
    """
    found = {}
    for folder in [*(folders or ()), models_folder()]:
        folder = Path(folder)
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.npz")):
            if path.name.startswith(".") or path.stem in found or not path.is_file():
                continue
            found[path.stem] = _describe(path)
    return [found[k] for k in sorted(found)]


def resolve_model(spec, folders=None) -> Path:
    """A model path or store name -> the model file.

    An existing file is returned as it is. Otherwise a bare name (``ict-local``,
    also ``ict-local.npz``) is looked up in ``folders`` and then in the store.

    Raises
    ------
    ShapespaceError
        One line naming ``spec`` and listing the store's models (or how to fill it).
    """
    path = Path(spec)
    if path.is_file():
        return path
    text = str(spec)
    models = list_models(folders)
    if is_model_name(text):
        stem = text[:-4] if text.endswith(".npz") else text
        for m in models:
            if m.name == stem:
                return m.path
    where = models_folder()
    if models:
        have = f"stored models: {', '.join(m.name for m in models)} (store {where})"
    else:
        have = f"the store {where} is empty: run 'shapespace models build --from SOURCE' or 'models download'"
    raise ShapespaceError(f"{text}: no such model file, and no stored model of that name; {have}")


def load_model(spec):
    """Load a model file, or a stored model by name (``"ict-local"``).

    Parameters
    ----------
    spec : str or path
        A model file (``.npz``, written by :func:`shapespace.save_model`) or
        the name of a model in the store (see :func:`resolve_model`).

    Returns
    -------
    PCAModel or WaveletModel
        The model of the file's kind (:func:`shapespace.io.modelfile.read_model`).

    Raises
    ------
    ShapespaceError
        One line: no such file or stored model, or what is wrong with the file.
    """
    from ..io.modelfile import read_model
    return read_model(resolve_model(spec))
