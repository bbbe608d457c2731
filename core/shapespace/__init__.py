"""shapespace: statistical 3D shape spaces of human faces.

Train a global PCA or a local wavelet-PCA model from registered meshes and
fit it to noisy, incomplete or occluded scans (Brunton et al., a review of
statistical shape spaces).
"""
from .data import TrainingSet, load_training_set
from .errors import ShapespaceError
from .io.modelfile import load_model, save_model
from .models.pca import PCAModel

__version__ = "0.1.0"

__all__ = ["PCAModel", "WaveletModel", "TrainingSet", "ShapespaceError", "fit", "fit_many",
           "FitResult", "load_model", "save_model", "load_training_set", "read_scan", "Scan", "__version__"]


def __getattr__(name):
    # heavier parts load on first use
    if name == "WaveletModel":
        from .models.wavelet import WaveletModel
        return WaveletModel
    if name == "fit":
        from .fitting import fit
        return fit
    if name == "fit_many":
        from .batch import fit_many
        return fit_many
    if name == "FitResult":
        from .fitting.result import FitResult
        return FitResult
    if name == "read_scan":
        from .io.scans import read_scan
        return read_scan
    if name == "Scan":
        from .io.scans import Scan
        return Scan
    raise AttributeError(f"module 'shapespace' has no attribute {name!r}")
