"""Atomic file output: readers see the old file or the complete new one, never half of it."""
from __future__ import annotations

import os
import secrets
from contextlib import contextmanager
from pathlib import Path

from ..errors import ShapespaceError, one_line


@contextmanager
def atomic_file(path, mode: str = "wb"):
    """Open a temporary file beside ``path``; on success it replaces ``path``.

    The temporary file lives in the target folder, so the final rename is
    atomic. On any failure (inside the ``with`` block or while replacing) the
    temporary file is removed, ``path`` is left as it was, and an ``OSError``
    becomes a one-line :class:`~shapespace.errors.ShapespaceError`.

    Parameters
    ----------
    path : str or Path
        Destination file; its folder must exist.
    mode : {"wb", "w"}
        Binary, or UTF-8 text.

    Yields
    ------
    file object
    """
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise ShapespaceError(f"{path}: folder {folder} does not exist")
    if path.is_dir():
        raise ShapespaceError(f"{path}: is a folder")
    tmp = folder / f".{path.name}.{secrets.token_hex(6)}.tmp"
    try:
        # os.open with 0o666 lets the process umask set the final permissions
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    except OSError as exc:
        raise ShapespaceError(f"{path}: cannot write ({exc.strerror or one_line(exc)})") from exc
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise ShapespaceError(f"{path}: cannot write ({exc.strerror or one_line(exc)})") from exc
        raise
