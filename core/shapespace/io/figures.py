"""Optional matplotlib support: import on demand, save atomically."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from ..errors import ShapespaceError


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
    path = Path(path)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=path.parent if str(path.parent) else ".")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110, format="png")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        pyplot().close(fig)
