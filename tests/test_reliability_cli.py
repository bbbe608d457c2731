"""Issue 33, the command line and the API: no input overwritten, Ctrl-C exits 130, store names in the API,
head options without a head, one default per option in the help, the report's covered-RMS threshold.
"""
import fcntl
import hashlib
import json
import os
import pty
import signal
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import err_line, shared_data

import shapespace
from shapespace.cli import main
from shapespace.errors import ShapespaceError


def _digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A store (SHAPESPACE_HOME) holding ``tiny``: a PCA model of 12 synthetic faces; and a scan, its mesh."""
    home = tmp_path_factory.mktemp("home")
    (home / "models").mkdir()
    model = shapespace.PCAModel(n_components=5).fit(shapespace.load_training_set("synthetic:12"))
    shapespace.save_model(model, home / "models" / "tiny.npz")
    scan = home / "scan.ply"
    assert main(["sample", str(home / "models" / "tiny.npz"), "-o", str(scan), "--seed", "1"]) == 0
    return home


@pytest.fixture
def work(store, tmp_path, monkeypatch):
    """tmp_path with the scan, its landmarks and a copy of the model; SHAPESPACE_HOME set to the store."""
    monkeypatch.setenv("SHAPESPACE_HOME", str(store))
    (tmp_path / "scan.ply").write_bytes((store / "scan.ply").read_bytes())
    (tmp_path / "model.npz").write_bytes((store / "models" / "tiny.npz").read_bytes())
    (tmp_path / "lm.json").write_text(json.dumps({"nose_tip": [0, 0, 0], "chin": [0, -60, 0],
                                                  "mouth_left": [20, -30, 0]}))
    return tmp_path


# ------------------------------------------------------------------ item 1: no input is overwritten
def _refused(argv, folder, capsys, monkeypatch, says):
    """``argv`` fails with one line naming ``says``, before any fit, and every file in ``folder`` is as it was."""
    import shapespace.fitting.api as api
    monkeypatch.setattr(api, "fit", lambda *a, **k: pytest.fail("the fit ran"))
    before = {p.name: _digest(p) for p in folder.iterdir() if p.is_file()}
    capsys.readouterr()
    assert main(argv) == 1
    line = err_line(capsys)
    assert says in line, line
    assert {p.name: _digest(p) for p in folder.iterdir() if p.is_file()} == before
    return line


@pytest.mark.parametrize("extra, says", [
    (["-o", "scan.ply"], "-o would overwrite the scan"),
    (["-o", "./sub/../scan.ply"], "-o would overwrite the scan"),
    (["-o", "link.ply"], "-o would overwrite the scan"),                        # a symlink to the scan
    (["-o", "fit.ply", "--params", "model.npz"], "--params would overwrite the model"),
    (["-o", "fit.ply", "--report", "lm.json"], "--report would overwrite the landmarks"),
    (["-o", "fit.ply", "--eval-landmarks", "lm.json", "--report", "./lm.json"], "overwrite the landmarks"),
    (["-o", "fit.ply", "--template-output", "./fit.ply"], "--template-output and -o"),
    (["-o", "fit.ply", "--head", "scan.ply"], "--head would overwrite the scan"),
])
def test_fit_refuses_an_output_that_is_an_input(work, extra, says, capsys, monkeypatch):
    (work / "sub").mkdir()
    (work / "link.ply").symlink_to(work / "scan.ply")
    monkeypatch.chdir(work)
    _refused(["fit", "model.npz", "scan.ply", "--landmarks", "lm.json", *extra], work, capsys, monkeypatch, says)


def test_fit_refuses_overwriting_a_stored_model(work, store, capsys, monkeypatch):
    monkeypatch.chdir(work)
    line = _refused(["fit", "tiny", "scan.ply", "-o", "fit.ply", "--params", str(store / "models" / "tiny.npz")],
                    store / "models", capsys, monkeypatch, "--params would overwrite the model")
    assert "tiny.npz" in line


def test_fit_refuses_overwriting_the_files_an_obj_scan_names(work, capsys, monkeypatch):
    """An OBJ scan's MTL and its texture: ``--head h.obj`` writes h.mtl and h_M_Face.png."""
    monkeypatch.chdir(work)
    v = np.random.default_rng(0).normal(size=(30, 3))
    body = "".join(f"v {x} {y} {z}\n" for x, y, z in v) + "".join(f"f {i + 1} {i + 2} {i + 3}\n"
                                                                for i in range(0, 27, 3))
    (work / "scan.obj").write_text("mtllib h.mtl\n" + body)
    (work / "h.mtl").write_text("newmtl skin\nmap_Kd skin.png\n")
    line = _refused(["fit", "model.npz", "scan.obj", "-o", "fit.ply", "--head", "h.obj"], work, capsys,
                    monkeypatch, "--head would overwrite a file the scan names")
    assert "h.mtl" in line
    (work / "scan.obj").write_text(body + "mtllib scan.mtl\n")                  # mtllib after the vertices
    (work / "scan.mtl").write_text("newmtl skin\nmap_Kd -s 1 1 1 h_M_Face.png\n")
    (work / "h_M_Face.png").write_bytes(b"\x89PNG")
    line = _refused(["fit", "model.npz", "scan.obj", "-o", "fit.ply", "--head", "h.obj"], work, capsys,
                    monkeypatch, "--head would overwrite a file the scan names")
    assert "h_M_Face.png" in line


def test_batch_refuses_overwriting_the_model(work, capsys, monkeypatch):
    """``batch --params`` writes <stem>.npz: a scan named like the model, with --out the model's folder."""
    monkeypatch.chdir(work)
    (work / "scans").mkdir()
    (work / "scans" / "model.ply").write_bytes((work / "scan.ply").read_bytes())
    _refused(["batch", "model.npz", "scans", "--out", ".", "--params", "--workers", "0"], work, capsys,
             monkeypatch, "would overwrite the model")


def test_good_outputs_still_written(work, capsys, monkeypatch):
    monkeypatch.chdir(work)
    assert main(["fit", "model.npz", "scan.ply", "-o", "fit.ply", "--params", "fit.npz", "--report", "fit.json"]) == 0
    assert (work / "fit.ply").is_file() and (work / "fit.npz").is_file()
    report = json.loads((work / "fit.json").read_text())
    th, measures = report["quality"]["thresholds"], report["quality"]["measures"]
    # item 13: the covered-RMS limit is a fraction of tau, and given in mm beside covered_rms_mm
    assert "max_covered_rms" not in th
    assert th["max_covered_rms_fraction_of_tau"] == 0.4
    assert th["max_covered_rms_mm"] == pytest.approx(0.4 * 10.0)
    assert measures["covered_rms_mm"] < th["max_covered_rms_mm"]


# ------------------------------------------------------------------ item 12: the API takes names and paths
def test_fit_takes_a_store_name_or_a_path_with_the_command_lines_defaults(work, store):
    by_name = shapespace.fit("tiny", work / "scan.ply")                       # align: auto without landmarks
    by_path = shapespace.fit(str(work / "model.npz"), work / "scan.ply")
    by_model = shapespace.fit(shapespace.load_model(work / "model.npz"), work / "scan.ply")
    np.testing.assert_array_equal(by_name.vertices, by_model.vertices)
    np.testing.assert_array_equal(by_path.vertices, by_model.vertices)
    assert by_name.settings.get("align") == "auto"
    with pytest.raises(ShapespaceError, match="no such model file, and no stored model") as exc:
        shapespace.fit("no-such-model", work / "scan.ply")
    assert "\n" not in str(exc.value)
    with pytest.raises(ShapespaceError, match="no head asset"):
        shapespace.fit("tiny", work / "scan.ply", head=True)


def test_the_command_lines_defaults_are_the_apis():
    """What ``shapespace fit`` passes when no option is given is each option's default in the API."""
    from shapespace.cli import build_parser
    from shapespace.options import FitOptions, HeadOptions
    args = build_parser().parse_args(["fit", "m.npz", "s.ply", "-o", "o.ply"])
    for opt in FitOptions.options() + HeadOptions.options():
        if opt.cli:
            assert getattr(args, opt.name) == opt.default, opt.name


# ------------------------------------------------------------------ item 13: head options, help texts
@pytest.mark.parametrize("flags, says", [(["--arkit"], "--arkit applies to the whole head only"),
                                          (["--no-texture", "--texture-size", "512"],
                                           "--no-texture, --texture-size apply to the whole head only")])
@pytest.mark.parametrize("command", ["fit", "batch"])
def test_head_options_without_head_are_an_error(work, command, flags, says, capsys, monkeypatch):
    monkeypatch.chdir(work)
    out = ["-o", "fit.ply"] if command == "fit" else ["--out", "fits", "--workers", "0"]
    _refused([command, "model.npz", "scan.ply", *out, *flags], work, capsys, monkeypatch, says)
    assert not (work / "fits").exists()


def _helps(command):
    """Each option of ``command``'s parser -> its help text as shown."""
    from shapespace.cli import build_parser
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    fmt = sub._get_formatter()
    return {a.option_strings[-1] if a.option_strings else a.dest: fmt._expand_help(a)
            for a in sub._actions if a.help}


@pytest.mark.parametrize("command", ["fit", "batch", "train", "sample", "export", "info"])
def test_help_shows_one_default_per_option_and_none_for_none(command):
    for flag, text in _helps(command).items():
        assert text.count("default:") <= 1, (flag, text)
        assert "(default: None)" not in text and "(default: False)" not in text, (flag, text)
    fit = _helps("fit")
    assert "(default: 10.0 mm)" in fit["--tau"] and "(default: 50)" in fit["--samples"]


def test_landmarks_help_names_every_landmark_format():
    from shapespace.io.landmarks import READ_SUFFIXES
    text = _helps("fit")["--landmarks"]
    assert all(s in text for s in READ_SUFFIXES) and ".ljson" in text


def test_the_parser_still_loads_no_numpy():
    """The landmark suffixes come from io/landmarks.py (numpy) only when ``fit --help`` is shown."""
    code = ("import contextlib, io, sys\nfrom shapespace.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
            "    main(['sample', '--help'])\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'numpy', 'scipy'}))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stderr


# ------------------------------------------------------------------ item 9: Ctrl-C exits 130
_SWALLOWER = """
import os, signal
try:                            # like Cython's module init and trimesh's optional imports
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(200000):
        pass
except BaseException:
    pass
"""

_DRIVER = """
import sys, time
sys.path.insert(0, sys.argv[1])
from shapespace.cli.common import DeferredInterrupts
try:
    with DeferredInterrupts():
        import swallower
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30:
            pass
    print("not interrupted")
except KeyboardInterrupt:
    print("interrupted")
"""


_JOINER = """
import os, signal, threading, time
from shapespace.cli.common import DeferredInterrupts
done = []

def work():                     # like scipy's cKDTree.query(workers=...): the main thread joins it
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.3)
    done.append(1)

try:
    with DeferredInterrupts():
        t = threading.Thread(target=work, daemon=True)
        t.start()
        t.join()
        print("joined", bool(done))
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30:
            pass
    print("not interrupted")
except KeyboardInterrupt:
    print("interrupted", bool(done))
"""


def _default_sigint():
    """In the child: SIGINT as a terminal gives it, even when this test runs with SIGINT ignored (nohup, &)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_inside_an_import_is_raised_after_it(tmp_path):
    """A SIGINT inside an import that swallows it (the fit then ran on) is raised once the import is done."""
    (tmp_path / "swallower.py").write_text(_SWALLOWER)
    proc = subprocess.run([sys.executable, "-c", _DRIVER, str(tmp_path)], capture_output=True, text=True,
                          timeout=60, preexec_fn=_default_sigint)
    assert proc.stdout.strip() == "interrupted", proc.stdout + proc.stderr


def test_ctrl_c_while_joining_a_thread_is_raised_after_the_join(tmp_path):
    """Raised inside ``Thread.join``, the main thread would free what the running thread writes into."""
    proc = subprocess.run([sys.executable, "-c", _JOINER], capture_output=True, text=True, timeout=60,
                          preexec_fn=_default_sigint)
    assert proc.stdout.split() == ["joined", "True", "interrupted", "True"], proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def head_model(tmp_path_factory):
    """A small PCA model of 10 ICT identities that carries the head (``fit --head`` works with it)."""
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=10, seed=0)
    path = tmp_path_factory.mktemp("head_model") / "head.npz"
    shapespace.save_model(shapespace.PCAModel(n_components=5).fit(ts), path)
    return path


def _interrupted_fit(head_model, folder, when):
    """Run ``shapespace fit --head`` with its progress bar on a terminal; SIGINT when ``when`` says.

    ``when``: ``"imports"`` (as soon as numpy's core is loaded, i.e. while the numerical stack is
    being imported) or the name of a stage of the progress bar (``"global fit"``, ``"head"``).
    Returns the exit status and what the command wrote on its terminal.
    """
    scan = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    lms = shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv")
    cmd = [sys.executable, "-m", "shapespace", "fit", str(head_model), str(scan), "-o", str(folder / "fit.ply"),
           "--head", str(folder / "head.glb"), "--report", str(folder / "fit.json"), "--landmarks", str(lms),
           "--model-landmarks", "right_eye_inner,left_eye_inner,nose_tip,mouth_right,mouth_left"]
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))   # tqdm draws on a sized tty
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave,
                            preexec_fn=_default_sigint)
    os.close(slave)
    seen, sent = b"", False
    try:
        while True:
            if not sent and when == "imports":
                maps = Path(f"/proc/{proc.pid}/maps")
                if maps.exists() and "_multiarray_umath" in maps.read_text(errors="replace"):
                    proc.send_signal(signal.SIGINT)
                    sent = True
                time.sleep(0.002)
                if proc.poll() is not None:
                    break
                continue
            try:
                chunk = os.read(master, 4096)
            except OSError:             # the child closed the terminal
                break
            if not chunk:
                break
            seen += chunk
            if not sent and when.encode() in seen:
                proc.send_signal(signal.SIGINT)
                sent = True
        rc = proc.wait(timeout=120)
        try:
            while True:
                chunk = os.read(master, 4096)
                if not chunk:
                    break
                seen += chunk
        except OSError:
            pass
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
    assert sent, f"never saw {when!r}: {seen[-500:]!r}"
    return rc, seen.decode(errors="replace")


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs Linux /proc and a pty")
@pytest.mark.parametrize("when", ["imports", "global fit", "head"])
def test_ctrl_c_during_fit_head_exits_130(head_model, tmp_path, when):
    rc, seen = _interrupted_fit(head_model, tmp_path, when)
    assert rc == 130, (rc, seen[-800:])
    assert "shapespace: interrupted" in seen
    assert "Fatal Python error" not in seen and "Traceback" not in seen
    assert sorted(p.name for p in tmp_path.iterdir()) == []             # no output, no staging file
