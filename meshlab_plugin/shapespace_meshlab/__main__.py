"""python -m shapespace_meshlab {build,build-gui,install-gui,package,fit,path}"""
from __future__ import annotations

import argparse
import sys
import time

from shapespace.options import FitOptions, add_arguments

from ._plugin import (PluginError, build_plugin, find_plugin, gui_plugin_dir, install_gui,
                      plugin_dir)
from .project import FIT_OPTIONS as PROJECT_OPTIONS, ProjectError, fit_to_project

_PRECISION_HELP = {
    "double": "double: pymeshlab and MeshLab2025.07d",
    "float": "float: the MeshLab 2025.07 GUI (its default download), built against that GUI's own "
             "libraries (the GUI is built from source first, once, about 5 minutes)",
}


def _precision(p, default="double", both=False):
    choices = ("double", "float", "both") if both else ("double", "float")
    p.add_argument("--precision", choices=choices, default=default,
                   help=f"{_PRECISION_HELP['double']}; {_PRECISION_HELP['float']}"
                        + ("; both" if both else "") + f" (default: {default})")


def _meshlab_source(p):
    p.add_argument("--meshlab-source", metavar="DIR",
                   help="MeshLab 2025.07 sources: a tree with meshlab/ and vcglib/, or a MeshLab clone "
                        "(default: $SHAPESPACE_MESHLAB_SOURCE or ../shared/vendor/meshlab-2025.07)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m shapespace_meshlab",
                                 description="shapespace's MeshLab filter plugin: build, install, fit to a project")
    sub = ap.add_subparsers(dest="command", required=True)

    b = sub.add_parser("build", help="build the plugin: for pymeshlab (double) and/or the MeshLab GUI (float)")
    _meshlab_source(b)
    b.add_argument("--jobs", "-j", type=int, default=2)
    b.add_argument("--build-dir", help="CMake build folder (default: beside the plugin; one precision only)")
    b.add_argument("--meshlab-lib-dir", metavar="DIR",
                   help="link the libmeshlab-common.so in DIR (another MeshLab 2025.07 of that precision) "
                        "instead of pymeshlab's (double) or the GUI built here (float)")
    b.add_argument("--gui-cache", metavar="DIR",
                   help="where the MeshLab GUI is built for --precision float (default: "
                        "$SHAPESPACE_MESHLAB_GUI_DIR or ~/.cache/shapespace-meshlab-gui)")
    b.add_argument("--verbose", action="store_true", help="show CMake's output")
    _precision(b, both=True)

    bg = sub.add_parser("build-gui", help="build (or reuse) the MeshLab 2025.07 GUI from source; "
                                          "prints the meshlab program")
    _meshlab_source(bg)
    bg.add_argument("--cache", metavar="DIR", help="build folder (default: $SHAPESPACE_MESHLAB_GUI_DIR "
                                                   "or ~/.cache/shapespace-meshlab-gui)")
    bg.add_argument("--jobs", "-j", type=int, default=2)
    bg.add_argument("--verbose", action="store_true", help="show CMake's output")

    g = sub.add_parser("install-gui", help="check that the plugin loads in MeshLab, then copy it into "
                                           "MeshLab's extra plugins folder")
    g.add_argument("--dir", help=f"target folder (default: {gui_plugin_dir('float')} for float, "
                                 f"{gui_plugin_dir('double')} for double)")
    g.add_argument("--plugin", metavar="FILE", help="install this plugin file (e.g. from a release "
                                                    "archive) instead of the one built here")
    _precision(g, default="float")

    pk = sub.add_parser("package", help="release archives of the plugin for both precisions")
    pk.add_argument("--out", required=True, metavar="DIR", help="folder for the .tar.gz archives")
    pk.add_argument("--jobs", "-j", type=int, default=2)

    f = sub.add_parser("fit", help="fit a scan and write a MeshLab project (scan + colour-coded fit)")
    f.add_argument("scan")
    f.add_argument("--model", required=True, help="shapespace model (.npz)")
    f.add_argument("-o", "--output", required=True, help="MeshLab project (.mlp)")
    f.add_argument("--alignment", choices=("automatic", "landmarks", "none"), default="automatic")
    f.add_argument("--landmarks", help="scan landmarks (.pp, .csv, .json, .txt)")
    add_arguments(f, [FitOptions.get(name) for name in PROJECT_OPTIONS])    # as shapespace fit has them

    pth = sub.add_parser("path", help="print where the plugin is (or would be) built")
    _precision(pth)

    args = ap.parse_args(argv)
    try:
        if args.command == "build":
            precisions = ("double", "float") if args.precision == "both" else (args.precision,)
            if args.build_dir and len(precisions) > 1:
                raise PluginError("--build-dir takes one precision, not both")
            for precision in precisions:
                t0 = time.perf_counter()
                so = build_plugin(meshlab_source=args.meshlab_source, precision=precision,
                                  jobs=args.jobs, build_dir=args.build_dir, verbose=args.verbose,
                                  meshlab_lib_dir=args.meshlab_lib_dir, gui_cache=args.gui_cache)
                print(f"built {so} ({precision}) in {time.perf_counter() - t0:.1f} s")
        elif args.command == "build-gui":
            from .gui import build_gui, find_gui, gui_cache_dir
            if find_gui(args.cache) is None:
                print(f"shapespace_meshlab: building the MeshLab GUI into {args.cache or gui_cache_dir()} "
                      "(once; about 5 minutes on 2 cores)", file=sys.stderr)
            print(build_gui(args.meshlab_source, cache=args.cache, jobs=args.jobs,
                            verbose=args.verbose).executable)
        elif args.command == "install-gui":
            dest = install_gui(args.dir, precision=args.precision, plugin=args.plugin)
            print(f"checked and installed {dest}\nrestart MeshLab; the filters are under Filters > "
                  "Remeshing, Simplification and Reconstruction (and Quality Measure and "
                  "Computations), Create New Mesh Layer and Other")
        elif args.command == "package":
            from .package import package
            for path in package(args.out, jobs=args.jobs):
                print(f"wrote {path}")
        elif args.command == "fit":
            rep = fit_to_project(args.scan, args.model, args.output, alignment=args.alignment,
                                 landmarks=args.landmarks,
                                 **{name: getattr(args, name) for name in PROJECT_OPTIONS})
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
