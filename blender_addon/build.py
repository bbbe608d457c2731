"""Build the Blender extension zips, one per platform: ``python blender_addon/build.py --out DIR``.

Each zip holds the add-on, a wheel of the shapespace core (``pip wheel
--no-deps`` of this repository) and unmodified PyPI wheels of the core's
dependencies for Blender's Python 3.11 on that platform, listed in the
zip's ``blender_manifest.toml``. numpy is not bundled: Blender ships it
(numpy 1.26 in Blender 4.2 to 4.5). Downloaded wheels are kept in a cache
folder, so a second build needs no network.

Options: ``--platforms linux-x64,windows-x64,macos-arm64,macos-x64`` (default
all), ``--cache DIR`` (default ``$SHAPESPACE_WHEEL_CACHE`` or
``~/.cache/shapespace-blender-wheels``), ``--validate`` (check each zip with
the extension validator bundled with the ``bpy`` module, when it is
installed in this interpreter), ``--models-from SOURCE`` (an ICT-FaceKit
``FaceXModel`` folder or clone, or ``ict_head_mm.npz``: the default models
``ict-global`` and ``ict-local`` are built from it, as ``shapespace models
build`` does, and go into the zip's ``models/`` folder with ICT-FaceKit's
licence notice, so that the panel offers them right after installing;
Blender's extension rules ask for no functional downloads; such a zip is named
``shapespace-<version>-<platform>-with-models.zip``, beside the plain ones).
Needs setuptools (>= 77) and wheel in that interpreter to build the core's wheel without
network, else pip's isolated build fetches them; ``--platforms`` other than this machine's
download their wheels from PyPI once (then the cache serves them).
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PYTHON_VERSION = "3.11"          # Blender 4.2 to 4.5
#: wheel platform tags pip may use for each Blender platform (pip also accepts older macOS/glibc)
PLATFORM_TAGS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_12_0_arm64", "macosx_11_0_arm64"],
    "macos-x64": ["macosx_11_0_x86_64", "macosx_10_9_x86_64"],
}
#: packages Blender ships (numpy), or that the add-on never imports (pygltflib writes the CLI's
#: .glb heads; in Blender the head is an object, and Blender's own exporter writes glTF): never bundled
BLENDER_SHIPS = {"numpy", "pygltflib"}
#: versions known to work with Blender's numpy 1.26 (the ones the bpy tests use, .ci/blender.sh)
PINS = {"scipy": "scipy>=1.11,<1.14"}
#: add-on files that stay out of the zip
EXCLUDE_DIRS = {"__pycache__", "dist", ".wheels", "models"}
EXCLUDE_FILES = {"build.py"}


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def core_requirements() -> list[str]:
    """The core's dependencies from pyproject.toml, minus what Blender ships, with the pins above."""
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    out = []
    for spec in deps:
        name = re.split(r"[\s<>=!~;\[]", spec, maxsplit=1)[0].lower()
        if name not in BLENDER_SHIPS:
            out.append(PINS.get(name, spec))
    return out


def _pip(args, python) -> None:
    cmd = [python, "-m", "pip", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}")


def build_core_wheel(dest: Path, python: str) -> Path:
    """``pip wheel --no-deps`` of the repository (no build isolation when setuptools allows it)."""
    dest.mkdir(parents=True, exist_ok=True)
    base = ["wheel", "--no-deps", "--quiet", "-w", str(dest), str(ROOT)]
    try:
        _pip(base[:1] + ["--no-build-isolation"] + base[1:], python)
    except RuntimeError:
        _pip(base, python)
    wheels = sorted(dest.glob("shapespace-*.whl"), key=lambda p: p.stat().st_mtime)
    if not wheels:
        raise RuntimeError(f"pip wheel wrote no shapespace wheel into {dest}")
    return wheels[-1]


def download_wheels(platform: str, requirements: list[str], cache: Path, python: str) -> list[Path]:
    """Binary wheels for ``platform`` and CPython 3.11 (from the cache, else from PyPI)."""
    folder = cache / platform
    folder.mkdir(parents=True, exist_ok=True)
    common = ["download", "--quiet", "--only-binary=:all:", "--no-deps", "-d", str(folder),
              "--python-version", PYTHON_VERSION, "--implementation", "cp", "--abi", "cp311", "--abi", "abi3",
              "--abi", "none"]
    for tag in PLATFORM_TAGS[platform] + ["any"]:
        common += ["--platform", tag]
    try:
        _pip(common + ["--no-index", "--find-links", str(folder), *requirements], python)
    except RuntimeError:
        log(f"  downloading {', '.join(requirements)} for {platform}")
        _pip(common + requirements, python)
    chosen = []
    for req in requirements:
        name = re.split(r"[\s<>=!~;\[]", req, maxsplit=1)[0].lower().replace("-", "_")
        found = sorted(p for p in folder.glob("*.whl") if p.name.lower().startswith(name + "-"))
        if not found:
            raise RuntimeError(f"no {name} wheel for {platform} in {folder}")
        chosen.append(_newest(found))
    return chosen


def _newest(paths: list[Path]) -> Path:
    def key(p):
        version = p.name.split("-")[1]
        return tuple(int(x) if x.isdigit() else 0 for x in re.split(r"[.+]", version))
    return max(paths, key=key)


def manifest_for(platform: str, wheel_names: list[str]) -> str:
    """The add-on's manifest with ``platforms`` and ``wheels`` for one platform."""
    text = (HERE / "blender_manifest.toml").read_text()
    lines = text.splitlines()
    first_table = next(i for i, line in enumerate(lines) if line.startswith("["))
    extra = [f'platforms = ["{platform}"]',
             "wheels = [" + ", ".join(f'"./wheels/{w}"' for w in wheel_names) + "]", ""]
    out = "\n".join(lines[:first_table] + extra + lines[first_table:]) + "\n"
    tomllib.loads(out)            # still valid TOML
    return out


def addon_files() -> list[Path]:
    files = []
    for path in sorted(HERE.rglob("*")):
        rel = path.relative_to(HERE)
        if path.is_dir() or any(part in EXCLUDE_DIRS for part in rel.parts):
            continue
        if rel.name in EXCLUDE_FILES or path.suffix in (".zip", ".pyc") or rel.name == "blender_manifest.toml":
            continue
        files.append(path)
    return files


def build_models(source: Path, dest: Path, python: str) -> list[Path]:
    """``shapespace models build --from SOURCE --out DEST`` with this repository's core; the files written."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "core"), os.environ.get("PYTHONPATH", "")]))
    cmd = [python, "-m", "shapespace", "models", "build", "--from", str(source), "--out", str(dest)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"building the models failed: {proc.stderr.strip()[-500:]}")
    log(proc.stdout.strip())
    files = sorted(dest.glob("*.npz"))
    notice = dest / "ICT-FaceKit-LICENSE.txt"
    if not notice.is_file():
        raise RuntimeError(f"{source}: no ICT-FaceKit licence notice (LICENSE or UPSTREAM_LICENSE) beside the "
                           "source; its MIT licence asks for the notice to go with the models")
    return files + [notice]


def zip_name(version: str, platform: str, with_models: bool = False) -> str:
    """``shapespace-<version>-<platform>.zip``; ``...-<platform>-with-models.zip`` with bundled models."""
    return f"shapespace-{version}-{platform.replace('-', '_')}{'-with-models' if with_models else ''}.zip"


def write_zip(path: Path, platform: str, wheels: list[Path], models: list[Path] = ()) -> None:
    tmp = path.with_suffix(".zip.tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("blender_manifest.toml", manifest_for(platform, [w.name for w in wheels]))
        for f in addon_files():
            zf.write(f, f.relative_to(HERE).as_posix())
        for w in wheels:
            zf.write(w, f"wheels/{w.name}", compress_type=zipfile.ZIP_STORED)
        for m in models:             # the .npz files are compressed already
            zf.write(m, f"models/{m.name}", compress_type=zipfile.ZIP_STORED if m.suffix == ".npz" else None)
    os.replace(tmp, path)


def validate(path: Path) -> None:
    """Check a zip with the extension validator bundled with the bpy module (if installed)."""
    try:
        import importlib.util
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        spec = None
    if spec is None or spec.origin is None:
        log("  --validate: the bpy module is not installed in this interpreter; skipped")
        return
    tool = next(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"), None)
    if tool is None:
        log("  --validate: blender_ext.py not found in the bpy module; skipped")
        return
    proc = subprocess.run([sys.executable, str(tool), "validate", str(path)], capture_output=True, text=True)
    if proc.returncode != 0 or "error" in proc.stdout.lower():
        raise RuntimeError(f"{path.name}: {proc.stdout.strip()} {proc.stderr.strip()}")
    log(f"  {path.name}: {proc.stdout.strip() or 'valid'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Build the Shape Space Blender extension zips (one per platform).")
    ap.add_argument("--out", required=True, type=Path, help="folder for the zips")
    ap.add_argument("--platforms", default=",".join(PLATFORM_TAGS),
                    help=f"comma-separated, from {', '.join(PLATFORM_TAGS)} (default: all)")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get(
        "SHAPESPACE_WHEEL_CACHE", Path.home() / ".cache" / "shapespace-blender-wheels")),
        help="downloaded wheels are kept here")
    ap.add_argument("--python", default=sys.executable, help="interpreter whose pip is used")
    ap.add_argument("--validate", action="store_true", help="validate each zip with bpy's extension tool")
    ap.add_argument("--models-from", type=Path, metavar="SOURCE",
                    help="bundle the default models built from this ICT-FaceKit source (FaceXModel folder or "
                    "clone, or ict_head_mm.npz) with ICT-FaceKit's licence notice")
    args = ap.parse_args(argv)
    platforms = [p.strip() for p in args.platforms.split(",") if p.strip()]
    unknown = [p for p in platforms if p not in PLATFORM_TAGS]
    if unknown or not platforms:
        print(f"build.py: error: unknown platform {unknown[0] if unknown else '(none)'!r} "
              f"(use {', '.join(PLATFORM_TAGS)})", file=sys.stderr)
        return 2
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        version = tomllib.loads((HERE / "blender_manifest.toml").read_text())["version"]
        requirements = core_requirements()
        with tempfile.TemporaryDirectory() as tmp:
            core = build_core_wheel(Path(tmp), args.python)
            models = []
            if args.models_from is not None:
                (Path(tmp) / "models").mkdir()
                models = build_models(args.models_from, Path(tmp) / "models", args.python)
            for platform in platforms:
                wheels = [core] + download_wheels(platform, requirements, args.cache, args.python)
                path = args.out / zip_name(version, platform, bool(models))
                write_zip(path, platform, wheels, models)
                log(f"{path}: {', '.join(w.name for w in wheels)}")
                if args.validate:
                    validate(path)
                print(path)
    except (RuntimeError, OSError) as exc:
        print(f"build.py: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
