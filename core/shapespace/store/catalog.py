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

import os
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from ..errors import ShapespaceError

__all__ = ["home", "models_folder", "sources_folder", "StoredModel", "list_models", "resolve_model",
           "load_model", "is_model_name", "display_label", "MODEL_LABELS"]

#: labels the front ends show for the default models
MODEL_LABELS = {"ict-global": "ICT global", "ict-local": "ICT local"}
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def home() -> Path:
    """The store folder (absolute): ``$SHAPESPACE_HOME``, else the platform's user data folder for shapespace."""
    env = os.environ.get("SHAPESPACE_HOME", "").strip()
    if env:
        return Path(os.path.abspath(Path(env).expanduser()))     # absolute: the sources recorded are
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
    problem : str
        Why the file cannot be used (one line, what loading it would say); ``""`` for a good one.
    """

    name: str
    path: Path
    kind: str
    size: int
    source: str
    date: str
    head: bool
    problem: str = ""

    @property
    def label(self) -> str:
        return display_label(self.name)

    @property
    def broken(self) -> bool:
        """Whether the file cannot be used (:attr:`problem` says why)."""
        return bool(self.problem)


def _describe(path: Path) -> StoredModel:
    """A model file's entry, never an exception: a file that cannot be used is listed with its problem."""
    from ..io.modelfile import REBUILD, describe_model
    kind, source, date, head, problem = "?", "", "", False, ""
    try:
        facts = describe_model(path)
        kind, head, training = facts["kind"], facts["head"], facts["training"]
        source = str(training.get("source", "?"))
        date = str(training.get("built", ""))
    except ShapespaceError as exc:
        problem = str(exc).replace(f"{path}: ", "", 1).replace(f"; {REBUILD}", "")    # the listing says how
    except Exception as exc:          # noqa: BLE001 - one bad file must not break the listing of the others
        problem = f"unreadable ({type(exc).__name__}: {' '.join(str(exc).split())})"
    try:
        st = path.stat()
        size, mtime = st.st_size, st.st_mtime
    except OSError as exc:
        size, mtime, problem = 0, 0.0, problem or f"unreadable ({exc.strerror})"
    if not date:
        date = datetime.fromtimestamp(mtime, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return StoredModel(path.stem, path, kind, size, source, date, head, problem)


def _model_files(folders=None) -> dict:
    """name -> path of the model files of ``folders`` and then the store (earlier folders win on equal names)."""
    found = {}
    for folder in [*(folders or ()), models_folder()]:
        folder = Path(folder)
        try:
            paths = sorted(folder.glob("*.npz")) if folder.is_dir() else []
        except OSError:
            continue
        for path in paths:
            if path.name.startswith(".") or path.stem in found or not path.is_file():
                continue
            found[path.stem] = path
    return found


def list_models(folders=None) -> list[StoredModel]:
    """The models of the store, and of ``folders`` before it (earlier folders win on equal names).

    Each file's headers, small fields and CRC-32 are checked (its arrays are
    not loaded): a file that cannot be used is listed with its
    :attr:`~StoredModel.problem`, and the others are listed as they are. The
    staging files an interrupted build left in the store are removed
    (:func:`shapespace.io.atomic.clean_stale`).

    Parameters
    ----------
    folders : list of path, optional
        Extra model folders searched before the store (e.g. the models bundled
        with the Blender add-on).

    Returns
    -------
    list of StoredModel, sorted by name
    """
    from ..io.atomic import clean_stale
    clean_stale(models_folder())
    found = _model_files(folders)
    return [_describe(found[k]) for k in sorted(found)]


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
    models = _model_files(folders)              # names only: the files are read when one is loaded
    if is_model_name(text):
        stem = text[:-4] if text.endswith(".npz") else text
        if stem in models:
            return models[stem]
    where = models_folder()
    if models:
        have = f"stored models: {', '.join(sorted(models))} (store {where})"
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
