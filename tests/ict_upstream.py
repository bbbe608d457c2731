"""ICT-FaceKit in upstream's layout at the pinned commit, served on 127.0.0.1, for the download tests.

``../shared/data/ict-facekit`` holds 10 of the 161 pinned upstream files untouched (the licence, the
neutral head, ``vertex_indices.json``, the material file, 3 identity and 3 expression OBJs; they are
linked here as they are). The other 151 OBJs are written from ``ict_head_mm.npz`` (the same identity
modes and expression deltas, packed from upstream's files): the neutral OBJ with each vertex moved,
printed as upstream prints (``%g``, centimetres). They hold upstream's geometry to float32
precision but are not byte-identical to upstream's (their SHA-256 differs), so a test that downloads
them pins their own SHA-256 (:func:`layout_manifest`), after checking that the paths are exactly
those of :data:`shapespace.store.download.FILES` and that the untouched files match their pins.
"""
import http.server
import os
import threading
from pathlib import Path

import numpy as np

from conftest import shared_data


def upstream_layout(base: Path) -> Path:
    """``base/upstream``: every pinned file in upstream's layout (made once per ``base``)."""
    from shapespace.store.download import FILES
    root = base / "upstream"
    done = root / ".complete"
    if done.is_file():
        return root
    src = shared_data("ict-facekit", "ict_head_mm.npz").parent
    fx = root / "FaceXModel"
    fx.mkdir(parents=True, exist_ok=True)
    os.symlink(src / "UPSTREAM_LICENSE", root / "LICENSE")
    for p in (src / "FaceXModel").iterdir():
        os.symlink(p, fx / p.name)
    lines = (src / "FaceXModel" / "generic_neutral_mesh.obj").read_text().split("\n")
    rows = [i for i, line in enumerate(lines) if line.startswith("v ")]
    neutral_cm = np.array([lines[i].split()[1:4] for i in rows], dtype=np.float64)
    with np.load(src / "ict_head_mm.npz", allow_pickle=False) as head:
        shapes = {f"identity{k:03d}": m for k, m in enumerate(head["identity_modes"])}
        shapes.update(zip(map(str, head["expression_names"]), head["expression_deltas"]))
    for rel, _, _ in FILES:
        target = root / rel
        if target.exists():
            continue
        vertices = neutral_cm + shapes[target.stem].astype(np.float64) / 10.0       # mm deltas -> cm
        text = np.char.mod("%g", vertices)
        out = list(lines)
        for i, (x, y, z) in zip(rows, text):
            out[i] = f"v {x} {y} {z}"
        target.write_text("\n".join(out))
    done.touch()
    return root


def layout_manifest(root: Path) -> tuple:
    """The (path, size, SHA-256) of every file of ``root``, in :data:`FILES`' order (checked against the pins)."""
    from shapespace.store.download import FILES, manifest_entries
    entries = tuple(manifest_entries(root))
    assert [e[0] for e in entries] == [f[0] for f in FILES], "the layout holds exactly the pinned paths"
    pinned = dict(((rel, (size, digest)) for rel, size, digest in FILES))
    untouched = [e for e in entries if (root / e[0]).is_symlink()]
    assert len(untouched) == 10 and all(pinned[rel] == (size, digest) for rel, size, digest in untouched)
    return entries


class RangeHandler(http.server.SimpleHTTPRequestHandler):
    """Serves a folder with ``Range: bytes=N-``; records each request; can cut a file short or die.

    ``cut`` (file name -> bytes) drops the connection after that many bytes of that file, once;
    ``budget`` (a one-element list) shuts the whole server down once that many bytes are sent;
    ``support_range=False`` answers every request with the whole file (200).
    """

    log = None
    budget = None              # a one-element list: bytes left before the server dies (None: never)
    cut = {}
    support_range = True
    server_obj = None

    def log_message(self, *args):
        pass

    def do_GET(self):
        path = Path(self.translate_path(self.path))
        self.log.append((self.path, self.headers.get("Range")))
        if not path.is_file():
            self.send_error(404)
            return
        data = path.read_bytes()
        rng = self.headers.get("Range") if self.support_range else None
        start = int(rng.split("=")[1].rstrip("-")) if rng else 0
        self.send_response(206 if rng else 200)
        if rng:
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        self.send_header("Content-Length", str(len(data) - start))
        self.end_headers()
        body = data[start:]
        limit = self.cut.pop(path.name, None)
        if limit is not None:
            self.wfile.write(body[:limit])
            self.close_connection = True
        elif self.budget is not None and self.budget[0] < len(body):
            self.wfile.write(body[:self.budget[0]])            # the server dies in the middle of a file
            self.budget[0] = 0
            self.close_connection = True
            threading.Thread(target=self.server_obj.shutdown, daemon=True).start()
        else:
            if self.budget is not None:
                self.budget[0] -= len(body)
            self.wfile.write(body)


def serve(root: Path, die_after=None, support_range: bool = True, cut=None):
    """Start a server over ``root`` (:class:`RangeHandler`); returns (url, log of (path, Range), stop())."""
    log = []
    handler = type("H", (RangeHandler,), {
        "log": log, "budget": None if die_after is None else [die_after], "support_range": support_range,
        "cut": dict(cut or {}),
        "__init__": lambda self, *a, **k: RangeHandler.__init__(self, *a, directory=str(root), **k)})
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    handler.server_obj = httpd
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()

    def stop():
        httpd.shutdown()
        httpd.server_close()
    return f"http://127.0.0.1:{httpd.server_address[1]}", log, stop
