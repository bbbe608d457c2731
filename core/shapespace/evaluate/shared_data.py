"""Where the shared data folder (real scans, ICT-FaceKit) is, when the caller names none.

No numpy: the command line asks before it loads anything.
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["shared_data_dir"]


def shared_data_dir() -> Path | None:
    """The folder ``shared/data`` beside the working directory or beside this source tree, or None.

    Returns
    -------
    Path or None
        ``../shared/data`` from the current directory when it is a folder,
        else the one next to the repository holding this package, else None.
    """
    for cand in (Path.cwd().parent / "shared" / "data", Path(__file__).resolve().parents[4] / "shared" / "data"):
        if cand.is_dir():
            return cand
    return None
