"""Fitting a model to a scan (paper Sec. 4).

- :mod:`.api`: :func:`fit`, the workflow: the pipeline, then the whole head and its texture.
- :mod:`.pipeline`: the stages that do not depend on the model's kind (read, reduce, align, fit,
  detail, outputs, quality) on one :class:`~.pipeline.FitContext`.
- :mod:`.fitters`: the registry of fitters by model kind (:data:`~.fitters.FITTERS`) and what a
  fitter is (:mod:`.fitters.base`); :mod:`.fitters.global_pca` and :mod:`.fitters.local_wavelet`.
- :mod:`.truncation`: tau in each frame a fit measures in.
- :mod:`.head_stage`: the whole head and the texture bake after a fit.
- :mod:`.landmarks`: the scan landmarks of a landmark alignment.
- The algorithms: :mod:`.energy` (Eq. 12 and the scan target), :mod:`.global_fit`,
  :mod:`.local_fit`, :mod:`.detail`, :mod:`.reduction` (dense scans); :mod:`.result` and
  :mod:`.quality` (the outcome and its verdict).
"""
from .api import DEFAULT_LANDMARKS, fit  # noqa: F401
from .result import FitResult  # noqa: F401
