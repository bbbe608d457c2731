"""``models download`` when the server misbehaves: one line, nothing half-kept, no empty folders (issue 33, item 8)."""
import hashlib
import http.server
import threading

import pytest

from shapespace.errors import ShapespaceError
from shapespace.store.download import download_source

BODY = b"the licence text\n" * 8
FILES = (("LICENSE", len(BODY), hashlib.sha256(BODY).hexdigest()),
         ("FaceXModel/identity000.obj", len(BODY), hashlib.sha256(BODY).hexdigest()))


class _Handler(http.server.BaseHTTPRequestHandler):
    mode = "ok"

    def log_message(self, *args):
        pass

    def do_GET(self):
        if self.mode == "loop":                     # every path redirects to itself
            self.send_response(302)
            self.send_header("Location", self.path)
            self.end_headers()
            return
        body = BODY + b"and more" if self.mode == "oversize" else BODY
        self.send_response(200)
        if self.mode != "oversize":                 # no Content-Length: the size shows while reading
            self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)
        self.close_connection = True


@pytest.fixture
def serve():
    servers = []

    def start(mode):
        handler = type("H", (_Handler,), {"mode": mode})
        httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=httpd.serve_forever, daemon=True).start()
        servers.append(httpd)
        return f"http://127.0.0.1:{httpd.server_address[1]}"
    yield start
    for httpd in servers:
        httpd.shutdown()
        httpd.server_close()


def test_a_redirect_loop_is_one_line_and_leaves_no_folder(serve, tmp_path):
    dest = tmp_path / "store" / "sources" / "ict-facekit"
    with pytest.raises(ShapespaceError) as err:
        download_source(serve("loop"), dest=dest, files=FILES, timeout=10)
    assert "\n" not in str(err.value) and "redirects in a loop" in str(err.value)
    assert not (tmp_path / "store").exists()          # the folders it made are gone


def test_an_oversize_file_keeps_no_part(serve, tmp_path):
    dest = tmp_path / "src"
    with pytest.raises(ShapespaceError, match="more than the expected"):
        download_source(serve("oversize"), dest=dest, files=FILES, timeout=10)
    assert not dest.exists() or not any(p.is_file() for p in dest.rglob("*"))


def test_an_unreachable_server_leaves_no_empty_folders(tmp_path):
    dest = tmp_path / "a" / "b"
    with pytest.raises(ShapespaceError, match="cannot download"):
        download_source("http://127.0.0.1:9", dest=dest, files=FILES, timeout=5)
    assert not (tmp_path / "a").exists()


def test_a_good_download_keeps_its_files(serve, tmp_path):
    dest = tmp_path / "src"
    assert download_source(serve("ok"), dest=dest, files=FILES, timeout=10) == dest
    assert (dest / "LICENSE").read_bytes() == BODY and (dest / "FaceXModel" / "identity000.obj").is_file()
    assert not list(dest.rglob("*.part"))


def test_progress_is_in_bytes_over_the_whole_download(serve, tmp_path):
    """The callback counts the bytes of all files together, files already here included."""
    calls = []
    download_source(serve("ok"), dest=tmp_path / "src", files=FILES, timeout=10, progress=lambda *a: calls.append(a))
    total = 2 * len(BODY)
    assert calls[-1] == ("identity000.obj", total, total)
    assert all(t == total for _, _, t in calls) and [d for _, d, _ in calls] == sorted(d for _, d, _ in calls)
    calls.clear()
    download_source(serve("ok"), dest=tmp_path / "src", files=FILES, timeout=10, progress=lambda *a: calls.append(a))
    assert calls == [("LICENSE", len(BODY), total), ("identity000.obj", total, total)]     # verified, not fetched


def test_byte_progress_plain_lines_off_a_terminal_and_a_bar_on_one():
    import io
    from shapespace.progress import ByteProgress
    plain = io.StringIO()
    bar = ByteProgress(plain)
    for done in [*range(0, 404_800_000, 1_000_000), 404_800_000]:
        bar("identity000.obj", done, 404_800_000)
    bar.close()
    lines = plain.getvalue().splitlines()
    assert len(lines) == 10 and lines[0] == "downloaded 41.0 MB of 404.8 MB (10 %)"
    assert lines[-1] == "downloaded 404.8 MB of 404.8 MB (100 %)"

    class Tty(io.StringIO):
        def isatty(self):
            return True
    tty = Tty()
    bar = ByteProgress(tty)
    bar("identity042.obj", 212_000_000, 404_800_000)
    shown = tty.getvalue()
    bar.close()
    assert "identity042.obj" in shown and "212M" in shown and "405M" in shown and "52%" in shown


def test_models_download_offline_says_what_to_do(tmp_path, monkeypatch, capsys):
    """No network: one line naming --url and the clone at the pinned commit; the store is left as it was."""
    from shapespace.cli import main
    from shapespace.store import download as dl
    monkeypatch.setenv("SHAPESPACE_HOME", str(tmp_path / "home"))
    assert main(["models", "download", "--url", "http://127.0.0.1:9"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("shapespace: error: http://127.0.0.1:9/LICENSE: cannot download")
    assert f"clone {dl.UPSTREAM} at commit {dl.COMMIT}" in err and "'shapespace models build --from CLONE'" in err
    assert "give a mirror with --url URL" in err
    assert not (tmp_path / "home").exists()
