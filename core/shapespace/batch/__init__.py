"""Batch fitting: many scans, one call, on local worker processes or a Dask cluster.

* :func:`fit_many` fits a model to many scans and yields a
  :class:`BatchItem` per scan as the fits complete (``workers=0`` in this
  process, ``workers=N`` on N local processes, ``client=`` on Dask).
* :mod:`shapespace.batch.plan`: scan discovery, landmark files by name,
  output files, the provenance that ``--resume`` checks, the summary.
* ``shapespace batch`` (:mod:`shapespace.cli.batch`) is a thin layer over both.
"""
from .plan import find_landmarks, find_scans
from .run import BatchItem, default_workers, fit_many

__all__ = ["fit_many", "BatchItem", "find_scans", "find_landmarks", "default_workers"]
