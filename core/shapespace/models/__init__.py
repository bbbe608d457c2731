"""Shape models sharing one interface (:class:`~shapespace.models.base.ShapeModel`)."""
from .base import ShapeModel  # noqa: F401
from .pca import PCAModel  # noqa: F401
from .wavelet import WaveletModel  # noqa: F401
