"""Optional matplotlib support: import on demand, save atomically."""
from __future__ import annotations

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


def save_figure(fig, path) -> None:
    """Save a matplotlib figure as PNG atomically, then close it."""
    try:
        with atomic_file(path) as fh:
            fig.savefig(fh, dpi=110, format="png")
    finally:
        pyplot().close(fig)
