"""``python -m shapespace_release --out DIR``: every release artifact and SHA256SUMS (see the package docstring)."""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

from . import checksums
from .parts import MESHLAB_PRECISIONS, PARTS, ReleaseError, blender_zips, meshlab_archives, python_dists


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m shapespace_release",
        description="Build the release artifacts (wheel and sdist, Blender extension zips with and without "
                    "models, MeshLab plugin archives) and SHA256SUMS into one folder.",
        epilog="example: python -m shapespace_release --out dist --models-from ../shared/data/ict-facekit/FaceXModel")
    ap.add_argument("--out", required=True, type=Path, help="folder for the artifacts and SHA256SUMS")
    ap.add_argument("--only", default=",".join(PARTS),
                    help=f"comma-separated parts, from {', '.join(PARTS)} (default: all)")
    ap.add_argument("--models-from", type=Path, metavar="SOURCE",
                    help="ICT-FaceKit FaceXModel folder or clone, or ict_head_mm.npz: the models of the "
                         "blender-models zips (needed for that part)")
    ap.add_argument("--platforms", help="Blender platforms, comma-separated (default: all that build.py knows)")
    ap.add_argument("--meshlab-precisions", default=",".join(MESHLAB_PRECISIONS),
                    help="MeshLab plugin precisions, comma-separated (default: float,double)")
    ap.add_argument("--python", default=sys.executable, help="interpreter that runs the tools (default: this one)")
    ap.add_argument("--no-isolation", action="store_true",
                    help="build the wheel and sdist with this interpreter's setuptools (>= 77) and wheel")
    ap.add_argument("--validate", action="store_true", help="check each Blender zip with bpy's extension tool")
    ap.add_argument("--jobs", "-j", type=int, default=2, help="parallel compile jobs for the MeshLab plugins")
    return ap


def build_all(args, parts: list[str], stage: Path) -> list[Path]:
    """Every asked part into ``stage``; the files written."""
    files = []
    for part in parts:
        print(f"release: {part} ...", file=sys.stderr, flush=True)
        if part == "python":
            files += python_dists(stage, args.python, isolation=not args.no_isolation)
        elif part == "blender":
            files += blender_zips(stage, args.python, args.platforms, validate=args.validate)
        elif part == "blender-models":
            files += blender_zips(stage, args.python, args.platforms, args.models_from, args.validate)
        elif part == "meshlab":
            precisions = [p.strip() for p in args.meshlab_precisions.split(",") if p.strip()]
            files += meshlab_archives(stage, args.python, precisions, args.jobs)
    return files


def main(argv=None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    parts = [p.strip() for p in args.only.split(",") if p.strip()]
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        ap.error(f"--only: unknown part {unknown[0] if unknown else '(none)'!r} (use {', '.join(PARTS)})")
    if "blender-models" in parts and args.models_from is None:
        ap.error("--models-from SOURCE is needed for the blender-models zips "
                 "(or leave that part out: --only python,blender,meshlab)")
    if args.models_from is not None and not args.models_from.exists():
        ap.error(f"--models-from: no such file or folder: {args.models_from}")
    parts = [p for p in PARTS if p in parts]
    out = args.out.expanduser()
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".release-", dir=out))
    try:
        files = build_all(args, parts, stage)
        names = [f.name for f in files]
        if len(set(names)) != len(names) or checksums.NAME in names:
            raise ReleaseError(f"two parts wrote the same file name: {sorted(names)}")
        final = []
        for f in files:                        # only now, with every part built, into --out
            os.replace(f, out / f.name)
            final.append(out / f.name)
        sums = checksums.write(out, final)
    except (ReleaseError, OSError) as exc:
        shutil.rmtree(stage, ignore_errors=True)
        if created and not any(out.iterdir()):
            out.rmdir()
        print(f"release: error: {exc}", file=sys.stderr)
        return 1
    shutil.rmtree(stage, ignore_errors=True)
    for f in final:
        print(f"{f}  ({f.stat().st_size / 1e6:.2f} MB)")
    print(sums)
    return 0


if __name__ == "__main__":
    sys.exit(main())
