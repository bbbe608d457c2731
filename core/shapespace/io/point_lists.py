"""Point lists: text files of points, one a line (``.xyz``, ``.txt``, ``.pts``, ``.csv``, ``.asc``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .files import is_number, number_rows, read_text

__all__ = ["read_point_list"]


def read_point_list(path: Path) -> tuple[np.ndarray, None]:
    """Points from a text file: 3+ columns, whitespace or commas, ``#`` comments.

    Extra columns (normals, colours, intensity) are ignored. The first data
    line is skipped when it is a header (not numbers) or a single integer
    (the point count of ``.pts`` files).

    Returns
    -------
    points : ndarray, shape (m, 3), float64
        In file units and order.
    faces : None
        A point list has no faces.
    """
    rows, lines = [], []
    first = True
    for lineno, line in enumerate(read_text(path).splitlines(), 1):
        fields = line.split("#", 1)[0].replace(",", " ").split()
        if not fields:
            continue
        if first:
            first = False
            count_line = len(fields) == 1 and is_number(fields[0], integer=True)
            if count_line or not any(is_number(f) for f in fields[:3]):
                continue
        rows.append(fields[:3])
        lines.append(lineno)
    return number_rows(rows, lines, "point", path), None
