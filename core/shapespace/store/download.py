"""``shapespace models download``: the ICT-FaceKit files the default models are built from.

Files are fetched from ``BASE/<path>`` (``BASE`` defaults to upstream's raw
files at the pinned commit :data:`COMMIT`), into ``<store>/sources/ict-facekit/``
in upstream's layout. Each file is streamed into ``<file>.part`` (an
interrupted download resumes there with an HTTP ``Range`` request; a server
that ignores ``Range`` sends the whole file again), checked against its
SHA-256 in :data:`FILES`, and only then renamed into place; a mismatch
removes the part file and raises a one-line error.

:data:`FILES` lists the files whose SHA-256 is known: those computed from the
untouched upstream files available where this was written (3 of upstream's
100 identity OBJs and 3 of its 57 expression OBJs). The remaining upstream
files must be pinned from a machine with internet access and a clone at
:data:`COMMIT`: ``python -m shapespace.store.download CLONE`` prints the
entries of every file the build reads, to paste into :data:`FILES`.
"""
from __future__ import annotations

import hashlib
import http.client
import os
import re
import sys
import urllib.error
import urllib.request
from pathlib import Path

from ..errors import ShapespaceError, one_line
from .build import DOWNLOADED
from .catalog import sources_folder

__all__ = ["COMMIT", "DEFAULT_URL", "FILES", "download_source", "manifest_entries"]

#: upstream ICT-FaceKit commit the hashes belong to (``../shared/data/README.md``)
COMMIT = "da5f95a6"
#: where the files are fetched from by default (untested here: no internet access)
DEFAULT_URL = f"https://raw.githubusercontent.com/ICT-VGL/ICT-FaceKit/{COMMIT}"
#: (path under BASE, size in bytes, SHA-256) of every file fetched: the files the build reads
#: (the neutral head, identity modes, expressions, landmark indices) and the licence notice
FILES = (
    ("LICENSE", 1096, "b20a78d8fc51657e14f3e00c8abb538d786ad00aa63210328c22565e583167e1"),
    ("FaceXModel/generic_neutral_mesh.obj", 2555599, "eedbc2576d8e5ea57f55255b8f98263213a1efb5431d8bfceed1d7aef10271f9"),
    ("FaceXModel/vertex_indices.json", 164052, "4f9b35306299980dd46bee4a6b79bb95dfae1953693b74b35a64f7febfd081a5"),
    ("FaceXModel/identity000.obj", 2559425, "918160cf82d541336b4c367cf93199c9827832bde02511b8fbdf9019d6f1a773"),
    ("FaceXModel/identity001.obj", 2558978, "325115059deb6691cb2d55da07ae38bb08ce36e4ea146982f294a17513155b3b"),
    ("FaceXModel/identity002.obj", 2559778, "e140e8305cd5232def3b94331d08450a13f312e525130fca8eeaa653231decc3"),
    ("FaceXModel/eyeBlink_L.obj", 2558269, "f5ed1c3072a400083b7d4f7f5cb3d73882b7ebb95c3232f957394db8cf7fe19e"),
    ("FaceXModel/jawOpen.obj", 2558596, "8d84355e10f48b05550980cee385bcd426f4797090da76a20de0535bb2f99f4a"),
    ("FaceXModel/mouthSmile_R.obj", 2556994, "3fb3de3da9f8358edbb933a65ce6e44c25a2501f30dcb240daea725b68adac84"),
)
CHUNK = 1 << 16


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fetch(url: str, part: Path, size: int, progress, label: str, timeout: float) -> None:
    """Stream ``url`` into ``part``, resuming after the bytes already there."""
    have = part.stat().st_size if part.is_file() else 0
    if have > size:
        part.unlink()
        have = 0
    if have == size:
        return
    req = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        resp = urllib.request.urlopen(req, timeout=timeout)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have:             # nothing left to send: the part is complete (or wrong)
            return
        if exc.code in (301, 302, 303, 307, 308):       # urllib gave up: a redirect loop
            raise ShapespaceError(f"{url}: the server redirects in a loop (HTTP {exc.code}); "
                                  f"give a mirror with --url") from None
        raise ShapespaceError(f"{url}: HTTP {exc.code} {one_line(exc.reason) if exc.reason else ''}".rstrip()) \
            from None
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", None) or exc
        raise ShapespaceError(f"{url}: cannot download ({one_line(reason) if isinstance(reason, BaseException) else ' '.join(str(reason).split())})") from None
    with resp:
        append = have and resp.status == 206 and resp.headers.get("Content-Range", "").startswith(f"bytes {have}-")
        done = have if append else 0
        length = resp.headers.get("Content-Length")
        if length is not None and length.isdigit() and done + int(length) != size:
            part.unlink(missing_ok=True)
            raise ShapespaceError(f"{url}: the server has {done + int(length)} bytes, expected {size} "
                                  f"(pinned to ICT-FaceKit {COMMIT}); nothing was kept")
        try:
            with open(part, "ab" if append else "wb") as fh:
                while True:
                    block = resp.read(CHUNK)
                    if not block:
                        break
                    done += len(block)
                    if done > size:
                        fh.close()
                        part.unlink(missing_ok=True)
                        raise ShapespaceError(f"{url}: the server sends more than the expected {size} bytes "
                                              f"(pinned to ICT-FaceKit {COMMIT}); nothing was kept")
                    fh.write(block)
                    if progress:
                        progress(label, done, size)
                if done < size:
                    raise ConnectionError("the connection closed early")
        except (OSError, urllib.error.URLError, http.client.HTTPException) as exc:
            if part.is_file() and part.stat().st_size == 0:
                part.unlink(missing_ok=True)
            raise ShapespaceError(f"{url}: download interrupted after {done} of {size} bytes "
                                  f"({type(exc).__name__}); run it again to resume") from None


def download_source(url: str | None = None, dest=None, progress=None, timeout: float = 60.0,
                    files=FILES) -> Path:
    """Fetch and verify :data:`FILES`; return the folder holding them (upstream layout).

    Parameters
    ----------
    url : str, optional
        Base URL (``BASE/<path>`` is fetched); default :data:`DEFAULT_URL`.
    dest : path, optional
        Destination folder; default ``<store>/sources/ict-facekit``.
    progress : callable(stage, done, total), optional
        Bytes of the current file.
    timeout : float
        Seconds to wait for a connection or data.

    Raises
    ------
    ShapespaceError
        One line: a network error, an HTTP error, a size or SHA-256 mismatch
        (the bad file is removed; files already verified are kept).
    """
    base = (url or DEFAULT_URL).rstrip("/")
    folder = Path(dest) if dest is not None else sources_folder() / DOWNLOADED
    created = _missing_folders(folder, files)
    try:
        _fetch_all(base, folder, files, progress, timeout)
    except BaseException:
        _remove_if_empty(created)           # a failed first download leaves no empty folders
        raise
    return folder


def _missing_folders(folder: Path, files) -> list:
    """The folders a download of ``files`` into ``folder`` would create, deepest first."""
    wanted = {folder, *((folder / rel).parent for rel, _, _ in files)}
    missing = set()
    for d in wanted:
        while not d.exists() and d not in missing:
            missing.add(d)
            d = d.parent
    return sorted(missing, key=lambda d: len(d.parts), reverse=True)


def _remove_if_empty(folders) -> None:
    for d in folders:
        try:
            d.rmdir()                       # only empty ones: what was fetched stays
        except OSError:
            pass


def _fetch_all(base: str, folder: Path, files, progress, timeout: float) -> None:
    """Fetch, check and move into place each of ``files`` not already in ``folder``."""
    for rel, size, digest in files:
        target = folder / rel
        if target.is_file() and target.stat().st_size == size and _sha256(target) == digest:
            if progress:
                progress(Path(rel).name, size, size)
            continue
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ShapespaceError(f"{target.parent}: cannot create ({exc.strerror})") from None
        part = target.with_name(target.name + ".part")
        file_url = f"{base}/{rel}"
        _fetch(file_url, part, size, progress, Path(rel).name, timeout)
        got = _sha256(part) if part.is_file() else ""
        if got != digest:
            have = part.stat().st_size if part.is_file() else 0
            part.unlink(missing_ok=True)
            what = f"{have} bytes, expected {size}" if have != size else f"SHA-256 {got[:12]}..., expected {digest[:12]}..."
            raise ShapespaceError(f"{file_url}: {what} (pinned to ICT-FaceKit {COMMIT}); the file was removed")
        os.replace(part, target)


def manifest_entries(folder) -> list[tuple[str, int, str]]:
    """The :data:`FILES` entries of an ICT-FaceKit clone (or a folder holding its ``FaceXModel``):
    ``LICENSE``, the neutral head, ``vertex_indices.json``, every ``identityNNN.obj`` and expression OBJ."""
    root = Path(folder)
    fx = root / "FaceXModel"
    if not (fx / "generic_neutral_mesh.obj").is_file():
        raise ShapespaceError(f"{root}: no FaceXModel/generic_neutral_mesh.obj (not an ICT-FaceKit clone)")
    paths = [root / "LICENSE", fx / "generic_neutral_mesh.obj", fx / "vertex_indices.json"]
    objs = sorted(p for p in fx.glob("*.obj") if p.name != "generic_neutral_mesh.obj")
    paths += [p for p in objs if re.fullmatch(r"identity\d+\.obj", p.name)]
    paths += [p for p in objs if not re.fullmatch(r"identity\d+\.obj", p.name)]
    return [(p.relative_to(root).as_posix(), p.stat().st_size, _sha256(p)) for p in paths if p.is_file()]


if __name__ == "__main__":           # pin the full list: python -m shapespace.store.download CLONE
    for entry in manifest_entries(sys.argv[1]):
        print(f"    {entry!r},")
