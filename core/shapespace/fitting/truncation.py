"""The truncation distance tau (Eq. 12) in every frame a fit measures in: its one place of conversion.

The user gives tau in scan millimetres (:attr:`FitOptions.tau
<shapespace.options.FitOptions.tau>`). A fit measures in the scan frame (mm)
or in the model frame, whose lengths are scan millimetres divided by the
alignment's scale; the wavelet model's start is truncated at a fraction of
tau; the detail stage's lengths are given for the paper's tau and scale with
tau; the texture bake works in the scan's own units.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..options import PAPER_TAU_MM


@dataclass(frozen=True)
class Truncation:
    """tau of one fit and its conversions.

    Attributes
    ----------
    scan_mm : float
        tau in the scan frame, mm (the option as given).
    to_units : float
        Scan units per millimetre (``1 / Scan.scale_to_mm``).
    """

    scan_mm: float
    to_units: float = 1.0

    def in_frame(self, scale: float) -> float:
        """tau (mm) in a frame whose lengths are scan mm divided by ``scale`` (the model frame: the pose's scale)."""
        return self.scan_mm / scale

    def fraction(self, f: float) -> float:
        """``f`` times tau, scan mm (the wavelet model's global start truncates at a fraction of tau)."""
        return f * self.scan_mm

    def detail(self, scale: float) -> dict:
        """The detail stage's lengths, mm, in a frame of scale ``scale`` (1: the scan frame).

        :mod:`~shapespace.fitting.detail`'s constants are given for the
        paper's tau (:data:`~shapespace.options.PAPER_TAU_MM`) and scale with
        tau, so that a scan scaled with its tau (another unit, a smaller face)
        gets the same stage.

        Returns
        -------
        dict
            ``tau``, ``smoothing``, ``noise_mm`` and ``bound`` (keywords of
            :func:`~shapespace.fitting.detail.detail_displacement`), and
            ``grid_smoothing`` (its ``smoother`` for the wavelet grid).
        """
        from .detail import DETAIL_GRID_SMOOTHING, DETAIL_NOISE_MM, DETAIL_SMOOTHING, DETAIL_TAU
        f = self.scan_mm / PAPER_TAU_MM
        return {"tau": DETAIL_TAU * f / scale, "smoothing": DETAIL_SMOOTHING * f / scale,
                "noise_mm": DETAIL_NOISE_MM * f / scale, "bound": self.scan_mm / scale,
                "grid_smoothing": DETAIL_GRID_SMOOTHING * f / scale}

    @property
    def scan_units(self) -> float:
        """tau in the scan's own units (the texture bake's frame)."""
        return self.scan_mm * self.to_units
