"""Optional matplotlib support: import on demand, save atomically."""
from __future__ import annotations

import os

from ..errors import ShapespaceError
from .atomic import atomic_file


def pyplot():
    """Return ``matplotlib.pyplot`` with the Agg backend, or a clear error."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ShapespaceError(
            "figures need matplotlib: pip install 'shapespace[figures]'") from None
    return plt


def write_png(fig, path, **savefig_kw) -> str:
    """Write a matplotlib figure as PNG atomically (no pyplot needed); return the path as a string.

    ``savefig_kw`` go to ``fig.savefig`` (e.g. ``dpi``, ``facecolor``).
    """
    path = os.fspath(path)
    with atomic_file(path) as fh:
        fig.savefig(fh, format="png", **savefig_kw)
    return path


def save_figure(fig, path) -> None:
    """Save a pyplot figure as PNG atomically, then close it."""
    try:
        write_png(fig, path, dpi=110)
    finally:
        pyplot().close(fig)
