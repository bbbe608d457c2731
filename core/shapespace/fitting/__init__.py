"""Fitting a model to a scan (paper Sec. 4): alignment, energy, optimizers, results."""
from .api import DEFAULT_LANDMARKS, fit  # noqa: F401
from .result import FitResult  # noqa: F401
