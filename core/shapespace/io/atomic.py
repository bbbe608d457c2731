"""Atomic file output: readers see the old file or the complete new one, never half of it."""
from __future__ import annotations

import os
import re
import secrets
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

from ..errors import ShapespaceError, one_line

#: hidden files this module leaves beside a target while it writes: ``.<name>.<pid>-<hex>.tmp`` (atomic_file),
#: ``.<stem>.<pid>-<hex>.partial<suffix>`` (OutputSet's staging), ``.<name>.<pid>-<hex>.backup`` (a target
#: kept while a set is committed) and ``.<name>.<pid>-<hex>.probe`` (check_writable); files of versions
#: before the pid was recorded have ``<hex>`` alone
_STAGING = re.compile(r"\..+\.(?:(?P<pid>\d+)-)?[0-9a-f]{12}\.(?:tmp|probe|backup|partial(?:\.[^.]*)?)")
#: a staging file of a process still running is stale only when untouched this long (s)
STALE_SECONDS = 24 * 3600
#: when this process started (close enough: when this module was imported)
_STARTED = time.time()


def _token() -> str:
    """The part of a staging file's name that says which process made it: ``<pid>-<12 hex digits>``."""
    return f"{os.getpid()}-{secrets.token_hex(6)}"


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
    tmp = folder / f".{path.name}.{_token()}.tmp"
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
            self._staged[p] = p.parent / f".{p.stem}.{_token()}.partial{p.suffix}"
        return self._staged[p]

    def commit(self) -> None:
        """Move every staged file onto its target (targets never staged are left alone).

        A target that already exists is kept (a hard link beside it, a copy
        where the folder has no hard links) until the whole set is in place;
        when a later rename fails, every target already replaced gets its
        previous file back and new ones are removed: the set is all new or
        all as before.
        """
        done = []                          # (target, its backup or None), in the order replaced
        target = None
        try:
            for target, tmp in self._staged.items():
                backup = _backup(target)
                try:
                    os.replace(tmp, target)
                except OSError:
                    _remove(backup)
                    raise
                done.append((target, backup))
        except OSError as exc:
            kept = _restore(done)
            note = f"; the previous {', '.join(kept)} could not be put back" if kept else ""
            raise ShapespaceError(f"{target}: cannot write ({exc.strerror or one_line(exc)}){note}") from exc
        finally:
            self._cleanup()
        for _, backup in done:
            _remove(backup)
        self.committed = True

    def _cleanup(self) -> None:
        for tmp in self._staged.values():
            _remove(tmp)

    def _named_for_target(self, exc: BaseException):
        """``exc`` as a one-line error naming the target instead of its hidden staging file, or None."""
        if isinstance(exc, ShapespaceError):
            text = str(exc)
            for target, tmp in self._staged.items():
                text = text.replace(str(tmp), str(target))
            return None if text == str(exc) else ShapespaceError(text)
        if isinstance(exc, OSError) and exc.filename:
            name = Path(os.fsdecode(exc.filename)).name
            for target, tmp in self._staged.items():
                if tmp.name in name:
                    return ShapespaceError(f"{target}: cannot write ({exc.strerror or one_line(exc)})")
        return None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if not self.committed:
            self._cleanup()
            named = self._named_for_target(exc) if exc is not None else None
            if named is not None:
                raise named from None
        return False


def _remove(path) -> None:
    if path is not None:
        try:
            os.unlink(path)
        except OSError:
            pass


def _backup(target: Path):
    """A hidden second name (or copy) of an existing ``target``, kept while a set is committed; None if none."""
    if not os.path.lexists(target):
        return None
    backup = target.parent / f".{target.name}.{_token()}.backup"
    try:
        os.link(target, backup, follow_symlinks=False)
    except (OSError, NotImplementedError):
        try:
            shutil.copy2(target, backup, follow_symlinks=False)
        except OSError as exc:
            _remove(backup)
            raise OSError(exc.errno, f"cannot keep the previous file while replacing it: "
                          f"{exc.strerror or one_line(exc)}") from exc
    return backup


def _restore(done) -> list:
    """Put back what a failed commit replaced (newest first); the targets that could not be restored."""
    failed = []
    for target, backup in reversed(done):
        try:
            if backup is None:
                os.unlink(target)
            else:
                os.replace(backup, target)
        except OSError:
            failed.append(f"{target} (kept as {backup})" if backup is not None else str(target))
    return failed


def clean_stale(folder) -> list:
    """Remove the staging files an interrupted writer (a crash, a SIGKILL) left in ``folder``.

    A staging file (see :data:`_STAGING`) is stale when the process that made
    it is no longer running (POSIX), when it is older than
    :data:`STALE_SECONDS` (where that cannot be told), or, for names without
    a process id, when it is older than this process. Files of this process
    and of running ones are left alone, and so is anything else.

    Returns
    -------
    list of Path
        The files removed (errors removing one are ignored).
    """
    folder = Path(folder)
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    now = time.time()
    for entry in entries:
        match = _STAGING.fullmatch(entry.name)
        if match is None:
            continue
        try:
            if not entry.is_file(follow_symlinks=False):
                continue
            mtime = entry.stat(follow_symlinks=False).st_mtime
        except OSError:
            continue
        if _is_stale(match.group("pid"), mtime, now):
            try:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
            except OSError:
                pass
    return removed


def _is_stale(pid, mtime: float, now: float) -> bool:
    if pid is None:
        return mtime < _STARTED
    pid = int(pid)
    if pid == os.getpid():
        return False
    running = _running(pid)
    return (running is False) or (now - mtime > STALE_SECONDS)


def _running(pid: int):
    """Whether process ``pid`` runs (POSIX); None where that cannot be told (Windows: signal 0 is Ctrl-C there)."""
    if os.name != "posix":
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return None
    return True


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
    probe = folder / f".{p.name}.{_token()}.probe"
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
