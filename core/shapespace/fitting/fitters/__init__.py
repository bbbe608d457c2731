"""The fitters, by model kind: the part of a fit that depends on the model (:class:`~.base.Fitter`).

A new model kind is one module here with its :class:`~.base.Fitter`
subclass, and one line in :data:`FITTERS`.
"""
from __future__ import annotations

from ...errors import ShapespaceError
from .base import Fitter, ShapeFit
from .global_pca import GlobalFitter
from .local_wavelet import LocalFitter

__all__ = ["FITTERS", "Fitter", "ShapeFit", "fitter_for", "fit_weights", "fit_vertices"]

#: model kind (``model.kind``) -> its fitter class
FITTERS = {
    "pca": GlobalFitter,
    "wavelet": LocalFitter,
}


def fitter_for(model) -> Fitter:
    """The fitter of ``model``'s kind; a ShapespaceError for a kind without one."""
    kind = getattr(model, "kind", None)
    cls = FITTERS.get(kind)
    if cls is None:
        raise ShapespaceError(f"no fitter for models of kind {kind!r} ({type(model).__name__}); "
                              f"the kinds fitted are {', '.join(repr(k) for k in FITTERS)}")
    return cls(model)


def fit_weights(model):
    """Per-vertex energy weights (n,) of ``model``'s fit, or None (:meth:`Fitter.weights`)."""
    return fitter_for(model).weights()


def fit_vertices(model):
    """The model's mean vertices (k, 3) mm that a rigid alignment uses (:meth:`Fitter.alignment_vertices`)."""
    return fitter_for(model).alignment_vertices()
