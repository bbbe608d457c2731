"""Shape models sharing one interface (:class:`~shapespace.models.base.ShapeModel`).

The models know nothing of files: :mod:`shapespace.io.modelfile` writes and
reads their arrays (``to_arrays`` / ``from_arrays``). Each class loads on
first use, so that reading a PCA model imports nothing of the wavelet model
(scipy.sparse).
"""
import importlib

#: model kind (the ``kind`` key of a model file) -> (module, class)
_KINDS = {"pca": ("pca", "PCAModel"), "wavelet": ("wavelet", "WaveletModel")}

#: The model kinds, in the order they are listed to users.
KINDS = tuple(_KINDS)

_CLASSES = {"ShapeModel": "base", **{cls: module for module, cls in _KINDS.values()}}

__all__ = ["KINDS", "model_class", "file_schema", *_CLASSES]


def model_class(kind: str):
    """The model class of ``kind`` (one of :data:`KINDS`); a KeyError for any other."""
    module, cls = _KINDS[kind]
    return getattr(importlib.import_module(f".{module}", __name__), cls)


def file_schema(kind: str):
    """The :class:`~shapespace.models.schema.FileSchema` of ``kind`` (imports no model class); a KeyError
    for a kind not in :data:`KINDS`."""
    from .schema import SCHEMAS
    return SCHEMAS[kind]


def __getattr__(name):
    if name in _CLASSES:
        return getattr(importlib.import_module(f".{_CLASSES[name]}", __name__), name)
    raise AttributeError(f"module 'shapespace.models' has no attribute {name!r}")
