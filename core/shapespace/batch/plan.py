"""What a batch fits and what it has already done.

Scan discovery (files, folders, globs), landmark files found by the scan's
name, the output files of a scan, the provenance recorded in each report and
the check that lets ``--resume`` skip a scan, and the summary tables.

Nothing here fits anything; :mod:`shapespace.batch.run` does.
"""
from __future__ import annotations

import csv
import glob
import hashlib
import io
import json
import math
import os
from pathlib import Path

from ..errors import ShapespaceError, one_line
from ..fitting.quality import summary_line
from ..io import formats
from ..io.jsontext import dumps
from ..io.atomic import atomic_file
from ..io.landmarks import READ_SUFFIXES

#: suffixes read as scans (the scan formats of :mod:`shapespace.io.formats`)
SCAN_SUFFIXES = formats.suffixes("read-scan")
#: suffixes of landmark files, in the order they are looked for
LANDMARK_SUFFIXES = READ_SUFFIXES
#: the format of a batch's meshes (PLY keeps the per-vertex distance and error colours)
MESH_FORMAT = "ply"
#: file names looked for, per scan stem, in the order they are tried
LANDMARK_NAMES = ("{stem}", "{stem}_landmarks")
#: the summary files in the output folder
SUMMARY_NAMES = ("summary.csv", "summary.json")
#: version of the ``batch`` block in the reports
PROVENANCE_VERSION = 1


# ---------------------------------------------------------------- discovery
def _has_magic(text: str) -> bool:
    return any(c in text for c in "*?[")


def _candidates(files) -> list[Path]:
    """Scan files among a folder's or a glob's matches: scan suffixes, not hidden, no landmark files.

    A ``.txt`` or ``.csv`` file is taken as a landmark file (and not as a
    scan) when another match is named ``<its stem>`` with a non-text suffix
    (``face.txt`` beside ``face.ply``), or when it is named
    ``<another match's stem>_landmarks``.
    """
    files = [Path(f) for f in files]
    files = [f for f in files if f.is_file() and not f.name.startswith(".")
             and f.suffix.lower() in SCAN_SUFFIXES]
    stems = {(f.parent, f.stem) for f in files}
    mesh_stems = {(f.parent, f.stem) for f in files if f.suffix.lower() not in LANDMARK_SUFFIXES}
    out = []
    for f in files:
        if f.suffix.lower() in LANDMARK_SUFFIXES:
            if (f.parent, f.stem) in mesh_stems:
                continue
            if f.stem.endswith("_landmarks") and (f.parent, f.stem[:-len("_landmarks")]) in stems:
                continue
        out.append(f)
    return out


def find_scans(inputs) -> list[Path]:
    """The scans named by files, folders and glob patterns, in order, each once.

    Parameters
    ----------
    inputs : iterable of str or Path
        A file is taken as a scan whatever its suffix; a folder contributes
        its scan files (not recursively), sorted by name; a pattern
        (``*``, ``?``, ``[``) its matching scan files, sorted. In folders and
        patterns, hidden files and the landmark files of other scans
        (``<stem>.txt`` / ``<stem>.csv`` beside ``<stem>.ply``) are left out.

    Raises
    ------
    ShapespaceError
        An input that does not exist, a folder or pattern with no scan, or
        no input at all.
    """
    seen, out = set(), []
    inputs = list(inputs)
    if not inputs:
        raise ShapespaceError("no scans given")
    for item in inputs:
        text = str(item)
        path = Path(text).expanduser()
        if path.is_dir():
            found = _candidates(sorted(path.iterdir()))
            if not found:
                raise ShapespaceError(f"{path}: no scan files ({', '.join(SCAN_SUFFIXES)}) in this folder")
        elif path.is_file():
            found = [path]
        elif _has_magic(text):
            found = _candidates(sorted(glob.glob(os.path.expanduser(text))))
            if not found:
                raise ShapespaceError(f"{text}: no scan file matches this pattern")
        else:
            raise ShapespaceError(f"{path}: no such scan file or folder")
        for f in found:
            key = f.resolve()
            if key not in seen:
                seen.add(key)
                out.append(f)
    return out


def find_landmarks(scan, landmarks_dir=None) -> Path | None:
    """The landmark file of a scan, found by the scan's name, or None.

    Looks for ``<stem>.pp``, ``.json``, ``.ljson``, ``.csv``, ``.txt``, then
    ``<stem>_landmarks.*`` with the same suffixes, first in
    ``landmarks_dir`` (when given), then beside the scan. The scan file
    itself never counts.
    """
    scan = Path(scan)
    folders = ([Path(landmarks_dir)] if landmarks_dir is not None else []) + [scan.parent]
    for folder in folders:
        for name in LANDMARK_NAMES:
            for suffix in LANDMARK_SUFFIXES:
                p = folder / (name.format(stem=scan.stem) + suffix)
                if p.is_file() and p.resolve() != scan.resolve():
                    return p
    return None


# ------------------------------------------------------------------ outputs
def output_names(stem: str, params: bool = False, template: bool = False, head=None) -> dict:
    """The output file names of a scan, by role: mesh, report and optional params / template mesh /
    whole head (``head``: the name of a head format of :mod:`shapespace.io.formats`, ``"glb"``,
    ``"obj"`` (with its ``.mtl``, role ``head_mtl``) or ``"ply"``)."""
    mesh = formats.named(MESH_FORMAT, "write-mesh").suffix
    names = {"mesh": f"{stem}{mesh}"}
    if template:
        names["template"] = f"{stem}_template{mesh}"
    if head:
        fmt = formats.named(head, "write-head")
        names["head"] = f"{stem}_head{fmt.suffix}"
        for suffix in fmt.head_companions:
            names["head_" + suffix.lstrip(".")] = f"{stem}_head{suffix}"
    if params:
        names["params"] = f"{stem}.npz"
    names["report"] = f"{stem}.json"     # written last: it marks the scan as done
    return names


def check_outputs(scans, out_dir, landmarks=(), params=False, template=False, head=None) -> None:
    """Refuse, before any work, outputs that collide with each other, the summary or an input.

    Raises
    ------
    ShapespaceError
        Two scans with one stem, a scan named ``summary``, or an output that
        would overwrite a scan or landmark file.
    """
    out_dir = Path(out_dir)
    by_stem = {}
    inputs = {Path(p).resolve() for p in list(scans) + [lm for lm in landmarks if lm is not None]}
    summary_stems = {Path(n).stem for n in SUMMARY_NAMES}
    for scan in scans:
        scan = Path(scan)
        if scan.stem in by_stem:
            raise ShapespaceError(f"{by_stem[scan.stem]} and {scan} have the same name {scan.stem!r}: "
                                  "their outputs would collide (rename one or run two batches)")
        if scan.stem in summary_stems:
            raise ShapespaceError(f"{scan}: a scan named {scan.stem!r} would collide with the batch summary")
        by_stem[scan.stem] = scan
        for name in output_names(scan.stem, params, template, head).values():
            if (out_dir / name).resolve() in inputs:
                raise ShapespaceError(f"{out_dir / name}: this output would overwrite an input; "
                                      "choose another --out folder")


def file_stamp(path) -> dict | None:
    """Resolved path, size and modification time (ns) of an input file, or None."""
    if path is None:
        return None
    p = Path(path)
    st = p.stat()
    return {"path": str(p.resolve()), "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def provenance(scan, landmarks, model_stamp: dict, settings: dict) -> dict:
    """What a scan's outputs were made from: the ``batch`` block of its report (without ``outputs``)."""
    return {"version": PROVENANCE_VERSION, "scan": file_stamp(scan), "landmarks": file_stamp(landmarks),
            "model": model_stamp, "settings": _jsonable(settings)}


def _jsonable(value):
    return json.loads(json.dumps(value))


def write_outputs(out_dir, stem: str, result, prov: dict, coords: str = "scan",
                  params: bool = False, template: bool = False, head=None) -> dict:
    """Write a scan's outputs, each atomically, the report last; returns the report written.

    An earlier report of the scan is removed first, so a batch killed
    between two of these writes leaves no report, and the scan is not taken
    as done by ``--resume``. The report is :meth:`FitResult.to_report` plus
    a ``batch`` block: the provenance and each output's size.
    """
    out_dir = Path(out_dir)
    names = output_names(stem, params, template, head)
    report_path = out_dir / names["report"]
    try:
        report_path.unlink()
    except FileNotFoundError:
        pass
    except OSError as exc:
        raise ShapespaceError(f"{report_path}: cannot replace ({exc.strerror or one_line(exc)})") from None
    result.save_mesh(out_dir / names["mesh"], coords=coords, fmt=MESH_FORMAT)
    if template:
        result.save_mesh(out_dir / names["template"], coords=coords, topology="template", fmt=MESH_FORMAT)
    if params:
        result.save_params(out_dir / names["params"])
    extra = []
    if head:
        extra = [p for p in result.save_head(out_dir / names["head"]) if p.name not in names.values()]
    sizes = {}
    for role, name in names.items():
        if role != "report":
            sizes[name] = (out_dir / name).stat().st_size
    for p in extra:                       # the head's PNG textures, when the scan had colours
        sizes[p.name] = p.stat().st_size
    report = result.to_report()
    report["batch"] = dict(prov, outputs=sizes)
    with atomic_file(report_path, "w") as fh:
        fh.write(dumps(report, indent=2))
    return report


def completed_report(out_dir, stem: str, prov: dict, params: bool = False,
                     template: bool = False, head=None) -> tuple[dict | None, str]:
    """The report of a scan done earlier with the same inputs and settings, or None and why not.

    Done means: the report parses, its ``batch`` block names the same scan
    (resolved path, size, mtime), landmark file, model (SHA-256) and
    settings, and every other output it lists is present with the size it
    had when the report was written. Temporary files (``.name.*.tmp``) never
    count: only the final names are looked at.
    """
    out_dir = Path(out_dir)
    names = output_names(stem, params, template, head)
    path = out_dir / names["report"]
    if not path.is_file():
        return None, "no report"
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return None, f"report unreadable ({one_line(exc)})"
    batch = report.get("batch") if isinstance(report, dict) else None
    if not isinstance(batch, dict):
        return None, "report has no batch block"
    for key in ("version", "scan", "landmarks", "model", "settings"):
        if batch.get(key) != prov.get(key):
            return None, f"{key} changed"
    sizes = batch.get("outputs")
    if not isinstance(sizes, dict):
        return None, "report lists no outputs"
    for role, name in names.items():
        if role == "report":
            continue
        f = out_dir / name
        if name not in sizes or not f.is_file() or f.stat().st_size != sizes[name]:
            return None, f"{name} missing or changed"
    return report, "done"


# ------------------------------------------------------------------ summary
#: summary columns, in order
COLUMNS = ("scan", "status", "error", "landmarks", "units", "units_inferred", "alignment",
           "energy_mm2", "distance_mean_mm", "distance_median_mm", "distance_max_mm", "coverage",
           "quality", "warning", "seconds", "mesh")


def _num(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def summary_row(scan, status: str, report: dict | None = None, error: str = "", landmarks=None,
                seconds=None, mesh=None) -> dict:
    """One summary row; the numbers come from a fit report (fresh, or from an earlier run).

    ``warning`` is the report's ``settings.alignment.landmarks_unusable``: why
    the scan's landmark file was not used (the scan was aligned automatically).
    """
    row = dict.fromkeys(COLUMNS)
    row.update(scan=str(scan), status=status, error=error or "",
               landmarks=None if landmarks is None else str(landmarks), mesh=mesh)
    if report:
        sc = report.get("scan") or {}
        st = report.get("surface_distance_mm") or {}
        align = ((report.get("settings") or {}).get("alignment") or {}).get("method")
        row.update(units=sc.get("units"), units_inferred=sc.get("units_inferred"), alignment=align,
                   energy_mm2=_num((report.get("energy") or {}).get("final")),
                   distance_mean_mm=_num(st.get("mean")), distance_median_mm=_num(st.get("median")),
                   distance_max_mm=_num(st.get("max")), coverage=_num(report.get("coverage")),
                   quality=summary_line(report.get("quality")) or None,
                   warning=((report.get("settings") or {}).get("alignment") or {}).get("landmarks_unusable"))
        if seconds is None:
            seconds = (report.get("timings_s") or {}).get("total")
    row["seconds"] = _num(seconds)
    return row


def write_summary(out_dir, rows, meta: dict) -> tuple[Path, Path]:
    """Write ``summary.csv`` and ``summary.json`` (rows plus ``meta``), each atomically."""
    out_dir = Path(out_dir)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in COLUMNS})
    csv_path, json_path = (out_dir / n for n in SUMMARY_NAMES)
    with atomic_file(csv_path, "w") as fh:
        fh.write(buf.getvalue())
    with atomic_file(json_path, "w") as fh:
        fh.write(dumps(dict(meta, scans=list(rows)), indent=2))
    return csv_path, json_path
