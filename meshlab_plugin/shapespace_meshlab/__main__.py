"""python -m shapespace_meshlab {build,install-gui,fit,path}"""
from __future__ import annotations

import argparse
import sys
import time

from ._plugin import (PluginError, build_plugin, find_plugin, gui_plugin_dir, install_gui,
                      plugin_dir)
from .project import ProjectError, fit_to_project


def _precision(p):
    p.add_argument("--precision", choices=("double", "float"), default="double",
                   help="MeshLab build: double (pymeshlab, MeshLab2025.07d; default) or float "
                        "(the default MeshLab2025.07 download; untested)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m shapespace_meshlab",
                                 description="shapespace's MeshLab filter plugin: build, install, fit to a project")
    sub = ap.add_subparsers(dest="command", required=True)

    b = sub.add_parser("build", help="build the plugin against the installed pymeshlab")
    b.add_argument("--meshlab-source", metavar="DIR",
                   help="MeshLab 2025.07 headers: a tree with meshlab/ and vcglib/, or a MeshLab clone "
                        "(default: $SHAPESPACE_MESHLAB_SOURCE or ../shared/vendor/meshlab-2025.07)")
    b.add_argument("--jobs", "-j", type=int, default=2)
    b.add_argument("--build-dir", help="CMake build folder (default: beside the plugin)")
    b.add_argument("--verbose", action="store_true", help="show CMake's output")
    _precision(b)

    g = sub.add_parser("install-gui", help="copy the plugin into MeshLab's extra plugins folder")
    g.add_argument("--dir", help=f"target folder (default: {gui_plugin_dir()})")
    _precision(g)

    f = sub.add_parser("fit", help="fit a scan and write a MeshLab project (scan + colour-coded fit)")
    f.add_argument("scan")
    f.add_argument("--model", required=True, help="shapespace model (.npz)")
    f.add_argument("-o", "--output", required=True, help="MeshLab project (.mlp)")
    f.add_argument("--alignment", choices=("automatic", "landmarks", "none"), default="automatic")
    f.add_argument("--landmarks", help="scan landmarks (.pp, .csv, .json, .txt)")
    f.add_argument("--model-landmarks", help="comma-separated model landmark names")
    f.add_argument("--tau", type=float, default=10.0)
    f.add_argument("--box", type=float, default=1.0)
    f.add_argument("--max-level", type=int, default=None)
    f.add_argument("--samples", type=int, default=50)
    f.add_argument("--units", choices=("mm", "cm", "m"), default=None, help="scan units (default: inferred)")

    pth = sub.add_parser("path", help="print where the plugin is (or would be) built")
    _precision(pth)

    args = ap.parse_args(argv)
    try:
        if args.command == "build":
            t0 = time.perf_counter()
            so = build_plugin(meshlab_source=args.meshlab_source, precision=args.precision,
                              jobs=args.jobs, build_dir=args.build_dir, verbose=args.verbose)
            print(f"built {so} in {time.perf_counter() - t0:.1f} s")
        elif args.command == "install-gui":
            dest = install_gui(args.dir, precision=args.precision)
            print(f"installed {dest}\nrestart MeshLab; the filters are under Filters > "
                  "Remeshing/Measure, Create New Mesh Layer and Other")
        elif args.command == "fit":
            rep = fit_to_project(args.scan, args.model, args.output, alignment=args.alignment,
                                 landmarks=args.landmarks, model_landmarks=args.model_landmarks,
                                 tau=args.tau, box=args.box, max_level=args.max_level,
                                 samples=args.samples, units=args.units)
            d = rep["surface_distance_mm"]
            print(f"wrote {args.output}: median {d['median']:.3f} mm, mean {d['mean']:.3f} mm, "
                  f"max {d['max']:.3f} mm")
            quality = rep.get("quality") or {}
            if quality.get("verdict") == "poor":
                print(f"shapespace_meshlab: warning: poor fit: {'; '.join(quality.get('reasons') or [])}",
                      file=sys.stderr)
        elif args.command == "path":
            so = find_plugin(args.precision)
            print(so if so else f"{plugin_dir(args.precision)} (not built)")
    except (PluginError, ProjectError) as exc:
        print(f"shapespace_meshlab: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
