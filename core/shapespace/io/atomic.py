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


class OutputSet:
    """Several output files written together: all of them or none.

    Every path is checked when the set is made (before any work): its folder
    exists and accepts a new file, and it is not a folder. Writers write to
    :meth:`staging` paths (hidden files beside the targets, keeping the
    suffix); :meth:`commit` renames them all into place. On an error before
    the commit (or when the set is closed without a commit) the staging files
    are removed and no target is touched.

    Parameters
    ----------
    paths : iterable of str or Path or None
        Output files; ``None`` entries are ignored.

    Examples
    --------
    >>> outs = OutputSet(["fit.ply", "fit.json"])          # doctest: +SKIP
    >>> with outs:
    ...     write_ply(outs.staging("fit.ply"), v, f)
    ...     save_json(outs.staging("fit.json"))
    ...     outs.commit()
    """

    def __init__(self, paths):
        self.targets = []
        for path in paths:
            if path is None:
                continue
            p = Path(path)
            if p in self.targets:
                raise ShapespaceError(f"{p}: named as two different outputs")
            check_writable(p)
            self.targets.append(p)
        self._staged = {}
        self.committed = False

    def staging(self, path) -> Path:
        """The staging file to write instead of ``path`` (one of the set's targets)."""
        p = Path(path)
        if p not in self.targets:
            raise ShapespaceError(f"{p}: not one of the outputs {', '.join(map(str, self.targets))}")
        if p not in self._staged:
            self._staged[p] = p.parent / f".{p.stem}.{secrets.token_hex(6)}.partial{p.suffix}"
        return self._staged[p]

    def commit(self) -> None:
        """Move every staged file onto its target (targets never staged are left alone)."""
        done = []
        try:
            for target, tmp in self._staged.items():
                os.replace(tmp, target)
                done.append(target)
        except OSError as exc:
            for target in done:            # do not leave a partial set behind
                try:
                    os.unlink(target)
                except OSError:
                    pass
            raise ShapespaceError(f"{target}: cannot write ({exc.strerror or one_line(exc)})") from exc
        finally:
            self._cleanup()
        self.committed = True

    def _cleanup(self) -> None:
        for tmp in self._staged.values():
            try:
                os.unlink(tmp)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if not self.committed:
            self._cleanup()
        return False


def check_writable(path) -> Path:
    """Check, before any work, that ``path`` can be created or replaced.

    Raises
    ------
    ShapespaceError
        The path is a folder, its folder does not exist, or the folder does
        not accept a new file (read-only, no permission).
    """
    p = Path(path)
    if p.is_dir():
        raise ShapespaceError(f"{p}: is a folder, expected a file name")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise ShapespaceError(f"{p}: output folder {folder} does not exist")
    probe = folder / f".{p.name}.{secrets.token_hex(6)}.probe"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise ShapespaceError(f"{p}: cannot write ({exc.strerror or one_line(exc)})") from None
    os.close(fd)
    os.unlink(probe)
    if p.exists() and not os.access(p, os.W_OK) and not os.access(folder, os.W_OK):
        raise ShapespaceError(f"{p}: cannot write (permission denied)")
    return p


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` (bytes) to ``path`` atomically (see :func:`atomic_file`)."""
    with atomic_file(path) as fh:
        fh.write(data)
