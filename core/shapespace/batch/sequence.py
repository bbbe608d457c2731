"""A sequence of scans fitted into a folder: per-frame fits and reports, the sequence report, the animated head.

:func:`fit_sequence` fits the frames with one identity
(:func:`shapespace.fitting.sequence.fit_frames`) and writes, in the output
folder, each frame's fitted mesh ``<stem>.ply`` and report ``<stem>.json``
as ``batch`` does (the report last, with its provenance: ``resume`` skips a
frame whose outputs are complete and made from the same frame, neutral
frame, model and settings), then ``sequence.json`` (every frame: status,
seconds, expression weights; the timings) and ``sequence.csv`` (a row per
frame, a column per expression), and the head (``head``: the neutral
identity, its expressions as morph targets, one animation of their weights,
frame ``i`` at ``i / fps`` seconds). A frame that fails is one line in the
reports; the others go on.
"""
from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ShapespaceError, one_line
from ..io.atomic import atomic_file
from ..io.jsontext import dumps
from . import plan

#: the sequence's own files in the output folder
SEQUENCE_NAMES = ("sequence.json", "sequence.csv")
#: version of the ``sequence`` block the frames' provenance carries
SEQUENCE_VERSION = 1
#: the per-frame columns of ``sequence.csv`` before one column per expression
CSV_COLUMNS = ("frame", "time_s", "scan", "status", "error", "neutral", "seconds", "distance_median_mm",
               "coverage", "quality")


@dataclass
class SequenceRun:
    """What :func:`fit_sequence` did.

    Attributes
    ----------
    rows : list of dict
        One per frame, in order: ``frame``, ``time_s``, ``status`` (``ok``,
        ``skipped`` (done by an earlier run), ``failed``, ``not run``),
        ``expression_weights`` and the columns of a batch summary.
    report : dict
        ``sequence.json`` as written.
    head : Head or None
        The neutral frame's head (fitted in this run), when one was asked for.
    animation : dict or None
        The head's animation (:func:`shapespace.fitting.sequence.animation`).
    paths : dict
        The files written: ``report``, ``csv``, ``head`` (a list).
    """

    rows: list
    report: dict
    head: object = None
    animation: dict | None = None
    paths: dict = field(default_factory=dict)

    @property
    def failed(self) -> int:
        """Frames not fitted (failed or not run)."""
        return sum(r["status"] in ("failed", "not run") for r in self.rows)


def _check_outputs(frames, out_dir, head_path, params) -> None:
    """Frame outputs that collide (``plan.check_outputs``), a frame named like the sequence's files, a head
    that would overwrite a frame or a frame's output."""
    plan.check_outputs(frames, out_dir, (), params)
    own = {Path(n).stem for n in SEQUENCE_NAMES}
    for f in frames:
        if Path(f).stem in own:
            raise ShapespaceError(f"{f}: a frame named {Path(f).stem!r} would collide with the sequence report")
    if head_path is None:
        return
    head = Path(head_path).resolve()
    taken = {Path(f).resolve(): f"the frame {f}" for f in frames}
    for f in frames:
        for name in plan.output_names(Path(f).stem, params).values():
            taken[(Path(out_dir) / name).resolve()] = f"the output {Path(out_dir) / name}"
    for name in SEQUENCE_NAMES + plan.SUMMARY_NAMES:
        taken[(Path(out_dir) / name).resolve()] = f"the sequence report {Path(out_dir) / name}"
    if head in taken:
        raise ShapespaceError(f"{head_path}: the head would overwrite {taken[head]}; choose another --head")


def _row(i, frame, fps, status, report=None, error="", seconds=None, neutral=False) -> dict:
    row = plan.summary_row(frame, status, report, error=error, seconds=seconds,
                           mesh=plan.output_names(Path(frame).stem)["mesh"] if report else None)
    weights = (report or {}).get("expression_weights") or {}
    row.update(frame=i, time_s=i / fps, neutral=neutral,
               expression_weights={str(k): float(v) for k, v in weights.items()})
    return row


def _previous_head(out_dir) -> dict | None:
    """The ``head`` entry of an earlier ``sequence.json`` in ``out_dir``, or None."""
    try:
        return json.loads((Path(out_dir) / SEQUENCE_NAMES[0]).read_text(encoding="utf-8")).get("head")
    except (OSError, ValueError, AttributeError):
        return None


def _head_done(out_dir, head_path, fps, rows) -> bool:
    """Whether the head file of an earlier run holds this run's animation (same frames, fps and size)."""
    prev = _previous_head(out_dir)
    path = Path(head_path)
    if not isinstance(prev, dict) or not path.is_file():
        return False
    frames = [r["frame"] for r in rows if r["status"] in ("ok", "skipped")]
    return (prev.get("path") == str(path.resolve()) and prev.get("fps") == fps and prev.get("frames") == frames
            and prev.get("size") == path.stat().st_size)


def fit_sequence(model, frames, out_dir, *, neutral_frame: int = 0, fps: float = 30.0, head=None,
                 resume: bool = False, options: dict | None = None, coords: str = "scan",
                 params: bool = False, on_frame=None) -> SequenceRun:
    """Fit the frames of one face with one identity into ``out_dir``; the sequence report and animated head.

    Parameters
    ----------
    model : str or path
        Model file (``.npz``) or stored model name.
    frames : iterable of str or path
        Scan files, folders (their scans, sorted) and glob patterns, as for
        ``batch`` (:func:`shapespace.batch.plan.find_scans`): the frames in order.
    out_dir : path
        An existing folder.
    neutral_frame : int
        The frame the identity comes from (0: the first; negative: from the end).
    fps : float
        Frames per second of the head's animation.
    head : path, optional
        The head to write (``.glb``: neutral identity, morph targets, one
        animation of their weights; see :func:`shapespace.io.head_files.write_head`).
    resume : bool
        Skip frames whose outputs an earlier run completed from the same inputs.
    options : dict, optional
        Fields of :class:`~shapespace.options.FitOptions` and
        :class:`~shapespace.options.HeadOptions` by name.
    coords : {"scan", "model"}
        Coordinates of the fitted meshes.
    params : bool
        Also each frame's ``<stem>.npz``.
    on_frame : callable(dict), optional
        Called with each frame's row as it is done (the command's progress).

    Returns
    -------
    SequenceRun

    Raises
    ------
    ShapespaceError
        Before any fit: no frames, a bad ``neutral_frame`` or ``fps``,
        colliding outputs, an option out of range; after: a neutral frame
        that cannot be fitted (nothing else can be).
    """
    from ..fitting.sequence import animation, check_neutral_frame, fit_frames, frame_seconds, sequence_options
    from ..store import load_model
    from ..store.catalog import resolve_model
    t0 = time.perf_counter()
    fps = float(fps)
    if not fps > 0 or fps == float("inf"):
        raise ShapespaceError(f"fps must be > 0, got {fps:g}")
    frames = plan.find_scans(frames)
    k = check_neutral_frame(neutral_frame, len(frames))
    out_dir = Path(out_dir)
    _check_outputs(frames, out_dir, head, params)
    model_path = Path(resolve_model(model))
    loaded = load_model(model_path)
    options = dict(options or {})
    want_head = head is not None
    if want_head:
        options["head"] = True
        from ..io.formats import find
        from ..io.head_files import head_files
        head_files(head)                                   # a head format, or one line
        if find(head, "write-head").name != "glb":
            raise ShapespaceError(f"{head}: a sequence's head carries an animation: name it *.glb")
    sequence_options(loaded, settings=options)          # every option checked before any fit
    model_stamp = {"path": str(model_path.resolve()), "sha256": plan.sha256_bytes(model_path.read_bytes())}
    fit_settings = {n: v for n, v in options.items() if n != "head"}
    settings = dict(fit_settings, coords=coords, params=params,
                    sequence={"version": SEQUENCE_VERSION, "neutral_frame": plan.file_stamp(frames[k])})
    provs = [plan.provenance(f, None, model_stamp, settings) for f in frames]
    rows = {}
    if resume:
        for i, f in enumerate(frames):
            report, _why = plan.completed_report(out_dir, f.stem, provs[i], params)
            if report is not None:
                rows[i] = _row(i, f, fps, "skipped", report, neutral=i == k)
    todo = [i for i in range(len(frames)) if i not in rows]
    need_head = want_head and not _head_done(out_dir, head, fps, [rows[i] for i in sorted(rows)])
    items, result_head, anim, paths, interrupted = [], None, None, {}, False
    try:
        if todo or need_head:
            try:
                for item in fit_frames(loaded, frames, neutral_frame=k, skip=rows.keys(), **options):
                    items.append(item)
                    if item.neutral and want_head:
                        result_head = item.result.head
                    if item.index not in rows:         # else the neutral frame, done by an earlier run
                        rows[item.index] = _frame_outputs(item, frames, out_dir, provs, fps, coords, params)
                        if on_frame is not None:
                            on_frame(rows[item.index])
            except ShapespaceError as exc:             # the neutral frame failed: no frame can be fitted
                rows.setdefault(k, _row(k, frames[k], fps, "failed", error=one_line(exc), neutral=True))
                raise
        ordered = [rows.get(i) or _row(i, f, fps, "not run", neutral=i == k) for i, f in enumerate(frames)]
        if want_head and result_head is not None:
            done = [(r["frame"], r["expression_weights"]) for r in ordered if r["status"] in ("ok", "skipped")]
            anim = animation(done, result_head.expression_names, fps)
            from ..io.head_files import write_head
            paths["head"] = [str(p) for p in write_head(head, result_head, animation=anim)]
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        ordered = [rows.get(i) or _row(i, f, fps, "not run", neutral=i == k) for i, f in enumerate(frames)]
        kept = _previous_head(out_dir) if want_head and not need_head else None
        report = _sequence_report(ordered, items, model_stamp, settings, k, frames, fps, head, paths, kept,
                                  time.perf_counter() - t0, interrupted, frame_seconds)
        paths.update(_write_reports(out_dir, report, ordered))
    return SequenceRun(ordered, report, result_head, anim, paths)


def _frame_outputs(item, frames, out_dir, provs, fps, coords, params) -> dict:
    """Write a fitted frame's outputs (``batch``'s, with provenance); its row (failed when they cannot be written)."""
    i = item.index
    if item.status == "ok":
        try:
            report = plan.write_outputs(out_dir, frames[i].stem, item.result, provs[i], coords=coords,
                                        params=params)
            return _row(i, frames[i], fps, "ok", report, seconds=item.seconds, neutral=item.neutral)
        except ShapespaceError as exc:
            item.error = one_line(exc)
    return _row(i, frames[i], fps, "failed", error=item.error, seconds=item.seconds, neutral=item.neutral)


def _sequence_report(rows, items, model_stamp, settings, k, frames, fps, head, paths, kept, seconds,
                     interrupted, frame_seconds) -> dict:
    """``sequence.json``: the model, settings, neutral frame, counts, timings, the head's entry (``kept``:
    an earlier run's, still valid) and every frame's row."""
    counts = {s: sum(r["status"] == s for r in rows) for s in ("ok", "skipped", "failed", "not run")}
    head_entry = kept
    if head is not None and paths.get("head"):
        p = Path(head)
        head_entry = {"path": str(p.resolve()), "fps": fps, "size": p.stat().st_size,
                      "frames": [r["frame"] for r in rows if r["status"] in ("ok", "skipped")]}
    return {"model": model_stamp, "settings": settings, "fps": fps,
            "neutral_frame": {"index": k, "scan": str(frames[k])}, "counts": counts,
            "timings_s": dict(frame_seconds(items), total=seconds), "head": head_entry,
            "interrupted": interrupted, "frames": rows}


def _write_reports(out_dir, report, rows) -> dict:
    """``sequence.json`` and ``sequence.csv`` (a column per expression, in the order first seen), atomically."""
    names = []
    for r in rows:
        names += [n for n in r["expression_weights"] if n not in names]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(CSV_COLUMNS) + names)
    for r in rows:
        cells = ["" if r.get(c) is None else r.get(c) for c in CSV_COLUMNS]
        weights = r["expression_weights"]
        w.writerow(cells + [f"{weights[n]:.6g}" if n in weights else "" for n in names])
    json_path, csv_path = (Path(out_dir) / n for n in SEQUENCE_NAMES)
    with atomic_file(json_path, "w") as fh:
        fh.write(dumps(report, indent=2))
    with atomic_file(csv_path, "w") as fh:
        fh.write(buf.getvalue())
    return {"report": str(json_path), "csv": str(csv_path)}
