"""The full ``shapespace models download`` (issue 32): every pinned upstream file, against a local server.

A server on 127.0.0.1 serves ICT-FaceKit in upstream's layout (:mod:`ict_upstream`: the untouched
upstream files of ``../shared`` and the others written from its packed head). The download is run
as a user runs it: first against a server that dies after 50 MB, then again (it resumes), then it
builds; the same files are built with ``models build --from`` and the two stores' model files are
compared array by array. The one download and the two builds (about 2.5 minutes on two cores) are
shared by the tests of this module.
"""
import contextlib
import io
import os
import re
from pathlib import Path

import numpy as np
import pytest

import shapespace
from shapespace.cli import main
from shapespace.store import download as dl

from conftest import shared_data
from ict_upstream import layout_manifest, serve, upstream_layout

pytestmark = pytest.mark.data

DIE_AFTER = 50_000_000


def _run(argv) -> tuple:
    """``main(argv)`` -> (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _tree(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.stat().st_size for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Interrupted download, resumed download and build, list, and ``build --from`` the served files."""
    root = upstream_layout(tmp_path_factory.getbasetemp())
    manifest = layout_manifest(root)
    work = tmp_path_factory.mktemp("download")
    home = work / "home"
    mp = pytest.MonkeyPatch()
    rec = {"root": root, "home": home, "manifest": manifest}
    try:
        mp.setattr(dl, "FILES", manifest)          # the pins of the files served (checked in layout_manifest)
        mp.setenv("SHAPESPACE_HOME", str(home))
        url, log, stop = serve(root, die_after=DIE_AFTER)
        rec["died"] = _run(["models", "download", "--url", url])
        stop()
        rec["after_death"] = _tree(home)
        rec["empty_folders"] = [p for p in home.rglob("*") if p.is_dir() and not any(p.iterdir())]
        url, log, stop = serve(root)
        rec["resumed"] = _run(["models", "download", "--url", url])
        stop()
        rec["log"] = log
        rec["list"] = _run(["models", "list"])
        mp.chdir(work)                             # relative paths: the store records absolute ones
        mp.setenv("SHAPESPACE_HOME", "home2")
        rec["built"] = _run(["models", "build", "--from", os.path.relpath(root, work)])
        rec["list2"] = _run(["models", "list"])
        rec["home2"] = work / "home2"
    finally:
        mp.undo()
    return rec


def test_the_pins_are_upstream_s_list():
    """FILES is UPSTREAM_FILES.tsv (every file a build from a clone at the full commit reads)."""
    tsv = shared_data("ict-facekit", "UPSTREAM_FILES.tsv")
    rows = [line.split("\t") for line in tsv.read_text().splitlines() if not line.startswith("#")][1:]
    assert dl.FILES == tuple((p, int(s), h) for p, s, h in rows)
    assert len(dl.FILES) == 161 and dl.TOTAL_BYTES == 404_774_399
    assert sum(bool(re.fullmatch(r"FaceXModel/identity\d{3}\.obj", p)) for p, _, _ in dl.FILES) == 100
    assert re.fullmatch(r"[0-9a-f]{40}", dl.COMMIT) and dl.DEFAULT_URL.endswith("/" + dl.COMMIT)
    assert dl.COMMIT in tsv.read_text().splitlines()[0]


def test_a_server_dying_midway_is_one_line_and_keeps_what_came(run):
    rc, out, err = run["died"]
    assert rc == 1
    last = err.splitlines()[-1]
    assert last.startswith("shapespace: error: ") and "download interrupted after" in last
    assert "run it again to resume" in last and "--url" in last and dl.COMMIT in last
    assert all(line.startswith("downloaded ") for line in err.splitlines()[:-1])     # the plain progress lines
    kept = run["after_death"]
    parts = [p for p in kept if p.endswith(".part")]
    assert len(parts) == 1 and sum(kept.values()) == DIE_AFTER
    assert not run["empty_folders"]


def test_the_resumed_download_says_so_and_fetches_every_file(run):
    rc, out, err = run["resumed"]
    assert rc == 0, err
    print(out)
    assert re.search(r"resuming: 50\.0 MB of 404\.[0-9] MB already here \(\d+ of 161 files complete", out)
    assert "downloaded and verified 161 ICT-FaceKit files" in out and "built 2 models" in out
    assert "downloaded 404." in err.splitlines()[-1] and "(100 %)" in err        # plain lines: not a terminal
    ranged = [(p, r) for p, r in run["log"] if r]
    assert len(ranged) == 1 and ranged[0][1] != "bytes=0-"                 # the part file, resumed
    dest = run["home"] / "sources" / "ict-facekit"
    got = dl.manifest_entries(dest)
    assert tuple(got) == run["manifest"] and len(got) == 161               # every file there and checked
    assert not list(dest.rglob("*.part"))


def test_the_downloaded_models_have_all_identities(run, monkeypatch):
    monkeypatch.setenv("SHAPESPACE_HOME", str(run["home"]))
    glob_ = shapespace.load_model("ict-global")
    assert glob_.n_params == 30
    local = shapespace.load_model("ict-local")
    assert local.head_.identity_modes.shape[0] == 100 and len(local.head_.expression_names) == 57


def test_download_builds_the_same_models_as_build_from(run):
    rc, out, err = run["built"]
    assert rc == 0, err
    for name in ("ict-global", "ict-local"):
        a = np.load(run["home"] / "models" / f"{name}.npz", allow_pickle=False)
        b = np.load(run["home2"] / "models" / f"{name}.npz", allow_pickle=False)
        assert a.files == b.files
        numeric = [k for k in a.files if a[k].dtype.kind in "fiub"]
        assert {"mean", "std", "head_identity_modes"} <= set(numeric)
        assert ("components" in numeric) == (name == "ict-global")
        for k in numeric:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}: {k}")


def test_models_list_shows_absolute_sources(run):
    for key, home in (("list", run["home"]), ("list2", run["home2"])):
        rc, out, _ = run[key]
        assert rc == 0 and f"models in {home / 'models'}:" in out
        rows = [line.split() for line in out.splitlines() if line.strip().startswith("ict-")]
        assert len(rows) == 2
        for row in rows:
            source = row[row.index("head") + 3]
            assert Path(source).is_absolute() and Path(source).is_dir(), out
