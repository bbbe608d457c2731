"""``SHA256SUMS``: one ``<hex digest>  <file name>`` line per file, as ``sha256sum`` writes and ``-c`` checks."""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

NAME = "SHA256SUMS"


def sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes, in lower-case hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write(folder: Path, files: list[Path]) -> Path:
    """Write ``folder/SHA256SUMS`` for ``files`` (all directly in ``folder``), sorted by name; atomic."""
    lines = []
    for f in sorted(files, key=lambda p: p.name):
        if f.parent.resolve() != folder.resolve():
            raise ValueError(f"{f}: not in {folder}")
        lines.append(f"{sha256(f)}  {f.name}\n")
    out = folder / NAME
    tmp = folder / (NAME + ".tmp")
    tmp.write_text("".join(lines))
    os.replace(tmp, out)
    return out


def verify(folder: Path) -> list[str]:
    """The names in ``folder/SHA256SUMS`` whose file is missing or differs (empty: all match)."""
    bad = []
    for line in (folder / NAME).read_text().splitlines():
        digest, name = line.split("  ", 1)
        path = folder / name
        if not path.is_file() or sha256(path) != digest:
            bad.append(name)
    return bad
