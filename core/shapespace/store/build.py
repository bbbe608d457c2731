"""``shapespace models build``: the default models trained from an ICT-FaceKit source into the store.

Both default models carry the whole head and use ``shapespace train``'s
defaults: 100 identities drawn with seed 0, a global PCA of 30 components
(``ict-global``) and a local wavelet-PCA model on a 5 x 7 base with 6 levels
(``ict-local``). Both files are written together (all or none, each through a
temporary file and a rename), so an interrupted build leaves the store as it was.
"""
from __future__ import annotations

import time
from datetime import datetime, timezone
from pathlib import Path

from ..errors import ShapespaceError
from .catalog import models_folder, sources_folder

__all__ = ["DEFAULT_MODELS", "ict_source", "licence_text", "build_models"]

#: name -> (kind, settings), the defaults of ``shapespace train``
DEFAULT_MODELS = {
    "ict-global": ("pca", {"n_components": 30}),
    "ict-local": ("wavelet", {"base": (5, 7), "levels": 6}),
}
#: identities drawn and the seed, as ``shapespace train`` does by default
SAMPLES, SEED = 100, 0
#: folder of ``sources/`` that ``shapespace models download`` fills
DOWNLOADED = "ict-facekit"
LICENCE_NAMES = ("LICENSE", "UPSTREAM_LICENSE", "LICENSE.txt", "LICENSE.md")
#: ICT-FaceKit's licence notice, written beside the models built from it (MIT: the notice goes with them)
LICENCE_FILE = "ICT-FaceKit-LICENSE.txt"


def ict_source(source=None) -> Path:
    """The ICT-FaceKit head source to build from.

    Parameters
    ----------
    source : path, optional
        An upstream ``FaceXModel`` folder or a clone holding one, the packed
        ``ict_head_mm.npz``, or a folder holding it (preferred over a
        ``FaceXModel`` beside it: it has all 100 identities). Default: what
        ``shapespace models download`` fetched into the store.

    Raises
    ------
    ShapespaceError
        No such source, or a source without the whole head (the narrow-face npz).
    """
    if source is None:
        folder = sources_folder() / DOWNLOADED
        if not (folder / "FaceXModel" / "generic_neutral_mesh.obj").is_file():
            raise ShapespaceError(f"no ICT-FaceKit source in the store ({folder}): run 'shapespace models "
                                  "download', or give --from FOLDER_OR_NPZ")
        return folder
    path = Path(source).expanduser().resolve()        # recorded in the models: absolute
    if not path.exists():
        raise ShapespaceError(f"{path}: no such file or folder (expected an ICT-FaceKit FaceXModel folder or "
                              "ict_head_mm.npz)")
    if path.is_dir() and (path / "ict_head_mm.npz").is_file():
        return path / "ict_head_mm.npz"
    if path.is_dir() and ((path / "generic_neutral_mesh.obj").is_file()
                          or (path / "FaceXModel" / "generic_neutral_mesh.obj").is_file()):
        return path
    if path.is_file() and path.suffix == ".npz":
        import numpy as np
        try:
            with np.load(path, allow_pickle=False) as data:
                whole = "face_vertex_counts" in data.files
        except Exception as exc:                      # zip / format errors
            raise ShapespaceError(f"{path}: cannot read npz ({exc})") from None
        if not whole:
            raise ShapespaceError(f"{path}: has no whole head (use ict_head_mm.npz or a FaceXModel folder)")
        return path
    raise ShapespaceError(f"{path}: not an ICT-FaceKit head source (expected a FaceXModel folder, a clone "
                          "holding one, or ict_head_mm.npz)")


def licence_text(source) -> str | None:
    """ICT-FaceKit's licence notice found beside ``source`` (in it, or up to two folders above), or None."""
    path = Path(source).resolve()
    start = path if path.is_dir() else path.parent
    for folder in (start, start.parent, start.parent.parent):
        for name in LICENCE_NAMES:
            f = folder / name
            if f.is_file():
                try:
                    text = f.read_text(encoding="utf-8")
                except (OSError, UnicodeDecodeError):
                    continue
                if "Creative Technologies" in text:
                    return text
    return None


def _train(kind, settings, ts, n_modes):
    if kind == "pca":
        from ..models.pca import PCAModel
        # a source with fewer identity modes (a partial download) gives fewer meaningful components
        n = min(settings["n_components"], ts.n_shapes - 1, n_modes)
        return PCAModel(n_components=n).fit(ts)
    from ..models.wavelet import WaveletModel
    return WaveletModel(**settings).fit(ts)


def build_models(source=None, out=None, progress=None) -> list[Path]:
    """Train :data:`DEFAULT_MODELS` from an ICT-FaceKit source into the store.

    Parameters
    ----------
    source : path, optional
        See :func:`ict_source`.
    out : path, optional
        Folder for the model files (default: the store's ``models/``; created).
    progress : callable(stage, done, total), optional
        Called as each stage starts and at the end.

    Returns
    -------
    list of Path
        The model files written (``ict-global.npz``, ``ict-local.npz``); ICT-FaceKit's licence
        notice, when found beside the source, is written with them (:data:`LICENCE_FILE`).
    """
    from ..data import load_training_set
    from ..io.atomic import OutputSet, clean_stale
    from ..io.modelfile import save_model
    src = ict_source(source)
    folder = Path(out) if out is not None else models_folder()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ShapespaceError(f"{folder}: cannot create the model folder ({exc.strerror})") from None
    clean_stale(folder)                   # what an earlier build killed on its way left behind
    targets = [folder / f"{name}.npz" for name in DEFAULT_MODELS]
    notice = licence_text(src)
    outputs = OutputSet(targets + ([folder / LICENCE_FILE] if notice else []))
    total = len(DEFAULT_MODELS) + 2
    step = (lambda stage, done: progress(stage, done, total)) if progress else (lambda *_: None)
    step("reading source", 0)
    ts = load_training_set(src, samples=SAMPLES, seed=SEED)
    if ts.head is None:
        raise ShapespaceError(f"{src}: has no whole head (use ict_head_mm.npz or a FaceXModel folder)")
    n_modes = int(ts.head.identity_modes.shape[0])
    built = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    with outputs:
        for i, ((name, (kind, settings)), target) in enumerate(zip(DEFAULT_MODELS.items(), targets)):
            step(f"training {name}", i + 1)
            t0 = time.perf_counter()
            model = _train(kind, settings, ts, n_modes)
            model.training_ = {**model.training_, "store_name": name, "built": built,
                               "train_seconds": round(time.perf_counter() - t0, 2)}
            save_model(model, outputs.staging(target))
        step("writing", total - 1)
        if notice:
            outputs.staging(folder / LICENCE_FILE).write_text(notice, encoding="utf-8")
        outputs.commit()
    step("done", total)
    return targets
