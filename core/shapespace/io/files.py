"""Input files for the readers: the file checked, its bytes or text, rows of numbers parsed.

Every problem a user can cause raises :class:`~shapespace.errors.ShapespaceError`
with one line that names the file (and the line, for a bad number).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError, one_line

__all__ = ["existing_file", "read_bytes", "read_text", "is_number", "number_rows", "bad_number_line"]


def existing_file(path) -> Path:
    """Return ``path`` as a Path, or raise if it is not a readable file."""
    p = Path(path)
    if not p.exists():
        raise ShapespaceError(f"{p}: no such file")
    if not p.is_file():
        raise ShapespaceError(f"{p}: not a file")
    return p


def read_bytes(path: Path) -> bytes:
    """Read a whole file, turning OS errors into one-line errors."""
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ShapespaceError(f"{path}: cannot read ({exc.strerror or one_line(exc)})") from exc


def read_text(path: Path) -> str:
    """Read a whole text file (UTF-8, BOM tolerated, bad bytes replaced)."""
    return read_bytes(path).decode("utf-8-sig", errors="replace")


def is_number(tok: str, integer: bool = False) -> bool:
    """True when ``tok`` parses as a float (or an int)."""
    try:
        (int if integer else float)(tok)
    except ValueError:
        return False
    return True


def bad_number_line(rows, lines, what: str, path: Path, want: int, cast) -> None:
    """Find and report the first row that cannot be converted (error path: always raises).

    Parameters
    ----------
    rows : sequence of sequences of str
        The number strings of each row.
    lines : sequence of int
        File line of each row (1-based).
    what : str
        What a row is (``'vertex'``, ``'face'``), for the message.
    want : int
        Numbers a row needs.
    cast : callable
        ``float`` or ``int``.
    """
    for row, line in zip(rows, lines):
        if len(row) < want:
            raise ShapespaceError(
                f"{path} line {line}: {what} needs {want} numbers, got {len(row)}")
        for tok in row:
            try:
                cast(tok)
            except ValueError:
                raise ShapespaceError(
                    f"{path} line {line}: {what}: {tok!r} is not a number") from None
    raise ShapespaceError(f"{path}: cannot parse {what} lines")


def number_rows(rows: list, lines: list, what: str, path: Path) -> np.ndarray:
    """Convert rows of 3 number strings to an (n, 3) float64 array.

    On failure the first offending line is reported by number.
    """
    if not rows:
        return np.zeros((0, 3), dtype=np.float64)
    try:
        arr = np.array(rows, dtype=np.float64)
    except ValueError:
        arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1] != 3:
        bad_number_line(rows, lines, what, path, 3, float)
    return arr
