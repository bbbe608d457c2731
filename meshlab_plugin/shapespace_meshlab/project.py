"""Fit a scan with the shapespace core and write a MeshLab project (``.mlp``).

For people who do not want to install the plugin: the project has the scan
and the colour-coded fit (vertex quality = distance in mm) as two layers and
opens in MeshLab (File > Open Project) or ``pymeshlab.MeshSet.load_project``.
Needs neither pymeshlab nor the plugin.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from xml.sax.saxutils import quoteattr

from shapespace.options import FitOptions

#: scan formats MeshLab opens itself (others are written as PLY beside the project)
MESHLAB_FORMATS = {".ply", ".obj", ".off", ".stl"}

ALIGN_ARGS = {"automatic": "auto", "landmarks": "landmarks", "none": "none"}
#: the core's fit options a project fit takes, passed on to ``shapespace fit`` by their flags
FIT_OPTIONS = ("model_landmarks", "tau", "box", "max_level", "samples", "units", "expression")

_IDENTITY = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1 \n"


class ProjectError(RuntimeError):
    """A one-line error (bad argument, or the core's own message)."""


def write_mlp(path, layers) -> None:
    """Write a MeshLab project; ``layers`` is a list of (label, mesh file) pairs.

    Mesh files are referenced relative to the project's folder, as MeshLab does.
    """
    path = Path(path)
    rows = ["<!DOCTYPE MeshLabDocument>", "<MeshLabProject>", " <MeshGroup>"]
    for label, mesh in layers:
        rel = os.path.relpath(Path(mesh).resolve(), path.resolve().parent)
        rows.append(f"  <MLMesh label={quoteattr(str(label))} filename={quoteattr(rel)} idInFile=\"-1\" visible=\"1\">")
        rows.append(f"   <MLMatrix44>\n{_IDENTITY}</MLMatrix44>")
        rows.append("  </MLMesh>")
    rows += [" </MeshGroup>", " <RasterGroup/>", "</MeshLabProject>", ""]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(rows))
    os.replace(tmp, path)


def _scan_for_meshlab(scan: Path, out_prefix: Path, units: str | None) -> Path:
    """The scan itself if MeshLab reads its format, else a PLY copy in the file's own units."""
    if scan.suffix.lower() in MESHLAB_FORMATS:
        return scan
    from shapespace.errors import ShapespaceError
    from shapespace.io.meshes import write_ply
    from shapespace.io.scans import read_scan
    try:
        s = read_scan(scan, units=units)
        dest = out_prefix.with_name(out_prefix.name + "_scan.ply")
        write_ply(dest, s.points / s.scale_to_mm, s.faces)
    except ShapespaceError as exc:
        raise ProjectError(str(exc)) from None
    return dest


def fit_to_project(scan, model, output, alignment="automatic", landmarks=None, model_landmarks=None,
                   tau=FitOptions.tau, box=FitOptions.box, max_level=None, samples=FitOptions.samples,
                   units=None, expression=None) -> dict:
    """Fit ``model`` to ``scan`` and write ``output`` (.mlp) with ``<stem>_fit.ply`` and ``<stem>_fit.json``.

    ``model_landmarks`` ... ``expression`` are the core's fit options
    (:class:`shapespace.options.FitOptions`, whose defaults these are;
    ``max_level`` < 0: all levels). Returns the fit report (the core's JSON).
    Raises ProjectError with the core's one-line message on failure; then no
    project is written.
    """
    import json
    scan, model, output = Path(scan), Path(model), Path(output)
    if output.suffix.lower() != ".mlp":
        raise ProjectError(f"{output}: the output must be a MeshLab project (.mlp)")
    if alignment not in ALIGN_ARGS:
        raise ProjectError(f"--alignment must be automatic, landmarks or none, got {alignment!r}")
    if not output.resolve().parent.is_dir():
        raise ProjectError(f"{output}: folder does not exist")
    prefix = output.with_suffix("")
    fit_ply = prefix.with_name(prefix.name + "_fit.ply")
    report = prefix.with_name(prefix.name + "_fit.json")
    cmd = [sys.executable, "-m", "shapespace", "fit", str(model), str(scan), "-o", str(fit_ply),
           "--report", str(report), "--align", ALIGN_ARGS[alignment]]
    if landmarks:
        cmd += ["--landmarks", str(landmarks)]
    values = dict(model_landmarks=model_landmarks, tau=tau, box=box, samples=samples, units=units,
                  expression=expression,
                  max_level=None if max_level is None or max_level < 0 else max_level)
    for name in FIT_OPTIONS:             # the command line checks them (one-line errors)
        cmd += FitOptions.get(name).argv(values[name])
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if proc.returncode != 0:
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        errs = [ln for ln in lines if ln.startswith("shapespace: error:")]
        raise ProjectError((errs or lines or [f"shapespace fit failed ({proc.returncode})"])[-1])
    scan_file = _scan_for_meshlab(scan, prefix, units)
    write_mlp(output, [(scan.name, scan_file), (f"{scan.name} fit", fit_ply)])
    return json.loads(report.read_text())
