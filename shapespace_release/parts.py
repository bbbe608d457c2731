"""The parts of a release, one builder each; every builder writes into a staging folder and returns its files.

Each builder runs the project's own tool for its part in a child process of
the given interpreter (``python -m build``, ``blender_addon/build.py``,
``shapespace_meshlab.package``), so a release is what those tools give and
nothing else; a failure raises :class:`ReleaseError` with one line.
"""
from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: the parts, in the order they are built
PARTS = ("python", "blender", "blender-models", "meshlab")
#: the wheel must stay small (issue 32: it carries no models, no binaries)
MAX_WHEEL_BYTES = 5 * 1024 * 1024
MESHLAB_PRECISIONS = ("float", "double")


class ReleaseError(RuntimeError):
    """A part could not be built (one-line message)."""


def _run(cmd: list[str], what: str) -> str:
    """Run ``cmd`` from the repository root; its stdout, or :class:`ReleaseError` with stderr's last line."""
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        lines = [ln.strip() for ln in (proc.stderr + proc.stdout).splitlines() if ln.strip()]
        raise ReleaseError(f"{what} failed (exit {proc.returncode}): {lines[-1] if lines else 'no output'}")
    return proc.stdout


def _listed(stdout: str, stage: Path, what: str) -> list[Path]:
    """The files a tool printed one per line, each checked to be in ``stage``."""
    files = [Path(line.strip()) for line in stdout.splitlines() if line.strip()]
    for f in files:
        if not f.is_file() or f.resolve().parent != stage.resolve():
            raise ReleaseError(f"{what} printed {f}, which is not a file in {stage}")
    if not files:
        raise ReleaseError(f"{what} wrote nothing")
    return files


def python_dists(stage: Path, python: str, isolation: bool = True) -> list[Path]:
    """The sdist, then the wheel built from it (``python -m build``); the wheel under :data:`MAX_WHEEL_BYTES`."""
    if subprocess.run([python, "-c", "import build"], capture_output=True).returncode != 0:
        raise ReleaseError(f"the 'build' package is not installed in {python}: {python} -m pip install build")
    cmd = [python, "-m", "build", "--outdir", str(stage), str(ROOT)]
    _run(cmd + ([] if isolation else ["--no-isolation"]), "python -m build")
    wheels, sdists = sorted(stage.glob("shapespace-*.whl")), sorted(stage.glob("shapespace-*.tar.gz"))
    if len(wheels) != 1 or len(sdists) != 1:
        raise ReleaseError(f"python -m build wrote {[p.name for p in stage.iterdir()]}, not one wheel and one sdist")
    size = wheels[0].stat().st_size
    if size >= MAX_WHEEL_BYTES:
        raise ReleaseError(f"{wheels[0].name} is {size / 1e6:.1f} MB: a wheel must stay under 5 MB")
    return sdists + wheels


def blender_zips(stage: Path, python: str, platforms: str | None = None, models_from: Path | None = None,
                 validate: bool = False) -> list[Path]:
    """The extension zips of ``blender_addon/build.py`` (with the models built from ``models_from`` if given)."""
    cmd = [python, str(ROOT / "blender_addon" / "build.py"), "--out", str(stage), "--python", python]
    if platforms:
        cmd += ["--platforms", platforms]
    if models_from is not None:
        cmd += ["--models-from", str(Path(models_from).expanduser().resolve())]
    if validate:
        cmd.append("--validate")
    what = "blender_addon/build.py" + (" --models-from" if models_from is not None else "")
    return _listed(_run(cmd, what), stage, what)


_PACKAGE = ("import sys\n"
            "from shapespace_meshlab.package import package\n"
            "for path in package(sys.argv[1], precisions=sys.argv[2].split(','), jobs=int(sys.argv[3])):\n"
            "    print(path)\n")


def meshlab_archives(stage: Path, python: str, precisions=MESHLAB_PRECISIONS, jobs: int = 2) -> list[Path]:
    """The plugin archives of ``shapespace_meshlab.package`` (each plugin built if needed and load-checked)."""
    unknown = [p for p in precisions if p not in MESHLAB_PRECISIONS]
    if unknown or not precisions:
        raise ReleaseError(f"MeshLab precision {unknown[0] if unknown else '(none)'!r}: use float, double")
    what = "shapespace_meshlab package"
    out = _run([python, "-c", _PACKAGE, str(stage), ",".join(precisions), str(jobs)], what)
    return _listed(out, stage, what)
