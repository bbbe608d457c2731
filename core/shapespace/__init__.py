"""shapespace: statistical 3D shape spaces of human faces.

Train a global PCA or a local wavelet-PCA model from registered meshes and
fit it to noisy, incomplete or occluded scans (Brunton et al., a review of
statistical shape spaces).

Every public name loads on first use, so that ``import shapespace`` (and the
command line's ``--help``) imports neither numpy nor scipy.
"""
from .errors import ShapespaceError

__version__ = "0.1.0"

#: public name -> the module that defines it
_HOMES = {
    "PCAModel": "models.pca",
    "WaveletModel": "models.wavelet",
    "TrainingSet": "data.training",
    "load_training_set": "data.sources",
    "load_model": "store.catalog",
    "save_model": "io.modelfile",
    "fit": "fitting",
    "fit_many": "batch",
    "FitResult": "fitting.result",
    "read_scan": "io.scans",
    "Scan": "io.scans",
}

__all__ = [*_HOMES, "ShapespaceError", "__version__"]


def __getattr__(name):
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'shapespace' has no attribute {name!r}")
    import importlib
    value = getattr(importlib.import_module(f".{home}", __name__), name)
    globals()[name] = value          # later look-ups skip this function
    return value


def __dir__():
    return sorted({*globals(), *_HOMES})
