"""The handlers of ``shapespace bench ...``: read the options, call the measurements, print and write JSON.

The measurements themselves take plain arguments:
:mod:`shapespace.evaluate.benchmarks` (fit, accuracy, occlusion),
:mod:`shapespace.evaluate.clean_scans`,
:mod:`shapespace.evaluate.head_completion` and
:mod:`shapespace.evaluate.report`. This module imports none of them (nor
numpy) until a handler runs: the parser is built without them.
"""
from __future__ import annotations

import time
from pathlib import Path

from ..errors import ShapespaceError

__all__ = ["model_fit_options", "fit_flags", "cmd_bench_fit", "cmd_bench_accuracy", "cmd_bench_occlusion",
           "cmd_bench_clean", "cmd_bench_head", "cmd_bench_expression", "cmd_bench_report"]


def model_fit_options(args) -> dict:
    """The ``detail`` and ``start`` of a fitting benchmark's fits (``--plain``: the paper's plain fit)."""
    if getattr(args, "plain", False):
        return {"detail": False, "start": "mean"}
    return {"detail": getattr(args, "detail", True), "start": getattr(args, "start", "global")}


def fit_flags(args) -> str:
    """The command-line flags that give :func:`model_fit_options` (for a JSON's ``command``)."""
    o = model_fit_options(args)
    if not o["detail"] and o["start"] == "mean":
        return " --plain"
    return ("" if o["detail"] else " --no-detail") + ("" if o["start"] == "global" else " --start mean")


def _write_json(path, doc) -> None:
    from ..io.jsontext import dumps
    Path(path).write_text(dumps(doc, indent=2))


# ----------------------------------------------------------------------------
# bench fit
# ----------------------------------------------------------------------------
def cmd_bench_fit(args) -> int:
    """Time the fit of each model on a synthetic or given scan: stages, peak memory, ratios to one NN pass.

    Each model is benchmarked in a fresh process (spawned), so that its peak
    memory is its own: the scan read, reduced and fitted ``--repeat`` times.
    """
    import multiprocessing
    from ..evaluate.benchmarks import fit_timing_row
    if args.scan:
        from ..io.scans import read_scan
        read_scan(args.scan, units=getattr(args, "units", None))   # a bad file: one line, before any work
    settings = dict(scan=args.scan, points=args.points, seed=args.seed, repeat=args.repeat,
                    max_level=args.max_level, samples=args.samples, box=args.box,
                    reduce=not getattr(args, "no_reduce", False), units=getattr(args, "units", None),
                    head=getattr(args, "head", False), texture_size=getattr(args, "texture_size", 2048),
                    **model_fit_options(args))
    ctx = multiprocessing.get_context("spawn")
    rows = []
    with ctx.Pool(1, maxtasksperchild=1) as pool:
        for path in args.models:
            row = pool.apply(fit_timing_row, (str(path), settings))
            rows.append(row)
            if "head" in row:
                _print_head_row(row)
                continue
            st = row["stages_s"]
            print(f"{row['kind']:8s} n={row['vertices']:6d} d={row['params']:6d} scan={row['scan_points']} "
                  f"({row['align']}): fit {row['fit_s']:.2f} s (median of {len(row['fit_s_runs'])}) = "
                  f"{row['ratio_to_nn_pass']:.0f} x one NN pass ({row['nn_pass_s'] * 1000:.1f} ms), "
                  f"CPU {row['cpu_s']:.2f} s, "
                  f"{row['nn_queries']} NN queries, surface median {row['surface_median_mm']:.3f} mm"
                  + (f", v2v mean {row['v2v_mean_mm']:.3f} mm" if "v2v_mean_mm" in row else ""))
            print("         stages: " + ", ".join(f"{k} {v:.2f}" for k, v in st.items())
                  + f" s; peak memory {row['peak_memory_mb']:.0f} MB; " + _reduction_words(row["reduction"]))
    if args.json:
        _write_json(args.json, rows)
    return 0


def _print_head_row(row) -> None:
    """``bench fit --head``'s lines: the stages, the head and texture against the fit stage, the texture measures."""
    h, e = row["head"], row["head"]["face_colour_errors"] or {"share_off": float("nan"), "points": 0}
    print(f"{row['kind']:8s} {row['scan']}: whole fit {row['fit_s']:.2f} s (median of {len(row['fit_s_runs'])}); "
          "stages: " + ", ".join(f"{k} {v:.2f}" for k, v in row["stages_s"].items()) + " s")
    print(f"         head {h['head_s']:.2f} s + texture {h['texture_s']:.2f} s = {h['head_and_texture_over_fit']:.2f}"
          f" x the fit stage ({h['texture_size']} px); back head {100 * (h['back_head_flat_share'] or 0):.1f} % "
          f"one flat colour; face points off by > 60/255: {100 * e['share_off']:.2f} % of {e['points']}")


def _reduction_words(red: dict) -> str:
    """One phrase on what the fit did with the scan's density."""
    if not red or "spacing_mm" not in red:
        return f"all {red.get('points_used', '?')} points used (reduction off)"
    what = "points" if "input_points" in red else "triangles"
    n = red.get("input_points", red.get("input_triangles"))
    if red.get("reduced"):
        return (f"{n} {what} reduced to {red['points_used']} voxel points at {red['spacing_mm']:.2f} mm")
    return f"{n} {what} not reduced (not denser than {red['spacing_mm']:.2f} mm): {red['points_used']} points used"


# ----------------------------------------------------------------------------
# bench accuracy, bench occlusion
# ----------------------------------------------------------------------------
def cmd_bench_accuracy(args) -> int:
    """Accuracy on a held-out ICT face (vertex-to-vertex) and on a real scan (surface distance)."""
    import numpy as np
    from ..evaluate.benchmarks import heldout_ict_v2v, landmarks_after_auto, scan_accuracy
    from ..store import load_model
    rows = []
    for path in args.models:
        model = load_model(path)
        row = {"model": str(path), "kind": model.kind}
        fit_kw = dict(max_level=args.max_level if model.kind == "wavelet" else None, samples=args.samples,
                      box=args.box, **model_fit_options(args))
        if args.ict:
            v2v, seconds = heldout_ict_v2v(model, args.ict, args.seed, args.points, args.noise, fit_kw)
            row["ict_heldout_v2v_mm"] = v2v
            print(f"{model.kind:8s} held-out ICT face (seed {args.seed}, noise {args.noise} mm): "
                  f"v2v mean {v2v['mean']:.3f}, median {v2v['median']:.3f} mm ({seconds:.2f} s)")
        if args.scan:
            names = args.model_landmarks.split(",") if args.model_landmarks else None
            for align in ("landmarks", "auto") if args.landmarks else ("auto",):
                st, res = scan_accuracy(model, args.scan, args.landmarks, align, names, fit_kw)
                row[f"scan_{align}_surface_mm"] = st
                line = (f"{model.kind:8s} {args.scan} ({align} alignment): surface distance median "
                        f"{st['median']:.3f} mm, mean {st['mean']:.3f} mm ({res.timings['fit']:.2f} s)")
                if args.landmarks and names and align == "auto":
                    d = landmarks_after_auto(res, args.landmarks, names)
                    row["scan_auto_landmark_mm"] = d.tolist()
                    line += f"; landmarks not used for alignment: mean {np.nanmean(d):.2f} mm"
                print(line)
        rows.append(row)
    if args.json:
        _write_json(args.json, rows)
    return 0


def cmd_bench_occlusion(args) -> int:
    """Both models on held-out ICT faces under synthesised occlusions: errors and cumulative curves."""
    import numpy as np
    from ..data import ict
    from ..evaluate.benchmarks import occlusion_errors, occlusion_rows
    from ..evaluate.errors import figure_cumulative
    from ..evaluate.occlusions import OCCLUSIONS
    from ..store import load_model
    ict_face = ict.load_ict_npz(args.ict)
    models = [load_model(p) for p in args.models]
    conditions = args.conditions.split(",")
    bad = [c for c in conditions if c not in OCCLUSIONS]
    if bad:
        raise ShapespaceError(f"--conditions: unknown condition {bad[0]!r} (known: {', '.join(OCCLUSIONS)})")
    v2v, lmd, eval_names = occlusion_errors(
        models, ict_face, conditions, args.faces, args.points, args.noise, args.seed, args.max_level,
        dict(samples=args.samples, box=args.box, **model_fit_options(args)))
    print(f"{args.faces} held-out ICT faces, {args.points} points, noise {args.noise} mm; "
          f"errors in mm (v2v on the template; {len(eval_names)} landmarks not used for alignment)")
    rows = occlusion_rows(v2v, lmd)
    for r in rows:
        e, le = r["v2v"], r["landmarks"]
        print(f"{r['kind']:8s} {r['condition']:6s} v2v mean {e['mean']:.3f} median {e['median']:.3f} "
              f"max {e['max']:.2f}  landmarks mean {le['mean']:.2f} median {le['median']:.2f}  "
              f"v2v<=2mm {100 * r['fraction_v2v_below_2mm']:.0f} %")
    if args.figure:
        curves = {f"{k} {c}": np.concatenate(v) for (k, c), v in v2v.items()}
        figure_cumulative(curves, args.figure, title="vertex-to-vertex error, held-out ICT faces",
                          max_mm=8.0)
        print(f"cumulative error curves -> {args.figure}")
    if args.json:
        _write_json(args.json, rows)
    return 0


# ----------------------------------------------------------------------------
# bench clean
# ----------------------------------------------------------------------------
def _clean_options(args):
    """The checked data folder and hyper-box sizes of ``bench clean`` (one-line errors for the rest)."""
    from ..evaluate.shared_data import shared_data_dir
    if args.data_dir:
        data_dir = Path(args.data_dir)
        if not data_dir.is_dir():
            raise ShapespaceError(f"--data-dir: {data_dir}: not a folder")
    else:
        data_dir = shared_data_dir()
        if data_dir is None:
            raise ShapespaceError("no shared data folder at ../shared/data: give --data-dir DIR "
                                  "(the folder holding scans/meshmonk and ict-facekit)")
    if not args.spacing > 0:
        raise ShapespaceError(f"--spacing must be > 0 mm, got {args.spacing}")
    if args.nricp_iter is not None and args.nricp_iter < 1:
        raise ShapespaceError(f"--nricp-iter must be >= 1, got {args.nricp_iter}")
    if args.repeat < 1:
        raise ShapespaceError(f"--repeat must be >= 1, got {args.repeat}")
    try:
        boxes = [float(b) for b in str(args.box).split(",") if b.strip()]
    except ValueError:
        raise ShapespaceError(f"--box: expected comma-separated numbers, got {args.box!r}") from None
    if not boxes or not all(b > 0 for b in boxes):
        raise ShapespaceError(f"--box: every value must be > 0, got {args.box!r}")
    return data_dir, boxes


def cmd_bench_clean(args) -> int:
    """Both models and nricp on the clean inputs (DemoFace mesh and cloud, a FaceXModel head)."""
    from ..evaluate import clean_scans as cs
    from ..io.atomic import check_writable
    from ..store import load_model
    data_dir, boxes = _clean_options(args)
    cs.check_data(data_dir)
    if args.json:
        check_writable(args.json)
    loaded = [(str(p), load_model(p)) for p in args.models]
    models = cs.as_models([m for _, m in loaded])
    inputs = cs.clean_inputs(data_dir, spacing_mm=args.spacing)
    t0 = time.perf_counter()
    first = cs.first_fits(models, inputs[0], samples=args.samples, max_level=args.max_level,
                          box=boxes[0], **model_fit_options(args))
    rows = cs.compare(models, inputs, samples=args.samples, max_level=args.max_level,
                      nricp=not args.no_nricp, nricp_iter=args.nricp_iter, boxes=boxes,
                      repeat=args.repeat, **model_fit_options(args))
    wall = time.perf_counter() - t0
    print(f"clean scans from {data_dir} (landmark alignment; errors in mm on the template vertices "
          f"(ICT: 6706) within {cs.COVER_MM:g} mm of the truth mesh; passes = the whole fit's seconds "
          f"(reading to outputs) / one nearest-neighbour pass, medians of {args.repeat} fit(s) and passes; "
          f"fit p = the fit stage's; every row follows one fit per model of {inputs[0].name}, not in the table: "
          + ", ".join(f"{k} {v:.2f} s" for k, v in first.items())
          + ", which paid the imports and the model's caches)")
    print(cs.format_table(rows))
    verdicts = cs.verdicts(rows)
    for v in verdicts:
        print(f"{v['input']}: {v['method']} (box {v['box']:g}) "
              f"{'LOSES to' if v['loses'] else 'does not lose to'} nricp "
              f"(median {v['median_mm']:.3f} vs {v['nricp_median_mm']:.3f}, "
              f"p90 {v['p90_mm']:.3f} vs {v['nricp_p90_mm']:.3f} mm)")
    print(f"wall time {wall:.0f} s")
    if args.json:
        _write_clean_json(args, data_dir, boxes, loaded, inputs, rows, verdicts, wall, first)
    return 0


def _write_clean_json(args, data_dir, boxes, loaded, inputs, rows, verdicts, wall, first) -> None:
    """``bench clean --json``: the command, the settings, the inputs, every row and the machine."""
    import os
    from ..evaluate import clean_scans as cs
    from ..io.atomic import atomic_file
    from ..io.jsontext import dumps
    doc = {"command": "shapespace bench clean " + " ".join(str(p) for p in args.models)
           + f" --data-dir {data_dir} --spacing {args.spacing:g} --samples {args.samples} "
           f"--max-level {args.max_level} --box {','.join(f'{b:g}' for b in boxes)} --repeat {args.repeat}"
           + (" --no-nricp" if args.no_nricp else "") + fit_flags(args)
           + (f" --nricp-iter {args.nricp_iter}" if args.nricp_iter else ""),
           "data_dir": str(data_dir), "models": {m.kind: p for p, m in loaded},
           "spacing_mm": args.spacing, "samples": args.samples, "max_level": args.max_level,
           "boxes": boxes,
           "nricp_iter": args.nricp_iter, "cover_mm": cs.COVER_MM,
           "inputs": [{"name": i.name, "points": i.n_points, "description": i.description}
                      for i in inputs],
           "rows": rows, "verdicts": verdicts, "wall_s": wall, "first_fit_s": first,
           "machine": {"cpus": os.cpu_count(),
                       "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}}
    with atomic_file(args.json, "w") as fh:
        fh.write(dumps(doc, indent=2))


def head_models(specs, max_level):
    """Each model of a benchmark of heads, loaded and checked to carry the ICT head, with the fit keywords
    its kind takes: yields ``(spec, model, fit_kw)``."""
    from ..store import load_model
    for spec in specs:
        model = load_model(spec)
        model.require_head()
        yield spec, model, ({"max_level": max_level} if model.kind == "wavelet" and max_level is not None else {})


def save_rows(path, rows) -> None:
    """A benchmark's ``rows`` as JSON at ``path`` (atomically), when a path was given."""
    if not path:
        return
    from ..io.atomic import atomic_file
    from ..io.jsontext import dumps
    with atomic_file(path, "w") as fh:
        fh.write(dumps(rows, indent=2))


# ----------------------------------------------------------------------------
# bench head
# ----------------------------------------------------------------------------
def cmd_bench_head(args) -> int:
    """Print the completion table of :func:`shapespace.evaluate.head_completion.completion_errors`."""
    from ..evaluate.head_completion import completion_errors
    from ..io.atomic import check_writable
    if args.json:
        check_writable(args.json)
    rows = {}
    print(f"{'model':<22} {'scan':<6} {'v2v med':>8} {'v2v p90':>8} {'pose-free med':>14} {'p90':>6} "
          f"{'generic med':>12} {'p90':>6} {'surface med':>12} {'p90':>6} {'head s':>7} {'fit s':>6}")
    for path, model, kw in head_models(args.models, args.max_level):
        kw["box"] = args.box
        r = completion_errors(model, n_faces=args.faces, part=args.part, noise=args.noise, fit_kw=kw)
        rows[path] = r
        for kind in ("face", "head"):
            k = r[kind]
            c, pf, b, s = (k[x] for x in ("completed", "completed_pose_free", "baseline_pose_free",
                                           "completed_surface"))
            print(f"{Path(path).name:<22} {kind:<6} {c['median']:8.2f} {c['p90']:8.2f} {pf['median']:14.2f} "
                  f"{pf['p90']:6.2f} {b['median']:12.2f} {b['p90']:6.2f} {s['median']:12.2f} {s['p90']:6.2f} "
                  f"{k['head_seconds']:7.2f} {k['fit_seconds']:6.2f}")
    print(f"errors in mm on '{args.part}', {args.faces} held-out identities per row; 'generic': the neutral "
          "head rigidly placed on the true face; 'pose-free': each head aligned on the true face first")
    save_rows(args.json, rows)
    return 0


def cmd_bench_expression(args) -> int:
    """Print the expressive-scan rows of :func:`shapespace.evaluate.expressions.expression_errors`."""
    from ..evaluate.expressions import SEPARABLE_SPLIT_MM, expression_errors, split_by_separable
    from ..io.atomic import check_writable
    if args.json:
        check_writable(args.json)
    if args.identifiability:
        return _print_identifiability(args)
    rows = {}
    print(f"{'model':<22} {'mode':<5} {'faces':<12} {'worst used':>10} {'mean err':>9} {'face med':>9} "
          f"{'face p90':>9} {'blink min':>10} {'mean w':>7} {'lip gap':>12} {'fit s':>6}")
    for path, model, kw in head_models(args.models, args.max_level):
        r = expression_errors(model, n_faces=args.faces, noise=args.noise, fit_kw=kw)
        rows[path] = r
        for mode in ("fit", "none"):
            for kind, row in r[mode].items():
                worst = row["worst_used_weight_error"]
                gap = "/".join(f"{g:.1f}" for g in row["lip_gap_mm"])
                print(f"{Path(path).name:<22} {mode:<5} {kind:<12} "
                      f"{'' if worst is None else f'{worst:.3f}':>10} {row['mean_weight_error']:9.4f} "
                      f"{row['neutral_face_median_mm']:9.2f} {row['neutral_face_p90_mm']:9.2f} "
                      f"{row.get('blink_weights_min', float('nan')):10.2f} "
                      f"{row.get('mean_weight', float('nan')):7.4f} {gap:>12} {row['seconds']:6.1f}")
    print(f"{args.faces} held-out identities per row, {args.noise} mm noise, face and head-and-neck visible; "
          "weight errors over the 57 shapes ('worst used': among the shapes of the true expression); "
          "'face': the neutral head's narrow face against the true identity (mm); 'lip gap': the neutral "
          "head's, mm, per face")
    for path, r in rows.items():
        for mode in ("fit", "none"):
            split = split_by_separable(r[mode]["random"]["used"])
            print(f"{Path(path).name} {mode}: used shapes by separable motion (mm rms at their weight), "
                  + "; ".join(f"{'<' if k == 'below' else '>='} {SEPARABLE_SPLIT_MM:g} mm: {g['count']} shapes"
                              + ("" if g["count"] == 0 else
                                 f", weight error median {g['median_error']:.2f}, worst {g['worst_error']:.2f}")
                              for k, g in split.items()))
    save_rows(args.json, rows)
    return 0


def _print_identifiability(args) -> int:
    """``bench expression --identifiability``: :func:`shapespace.evaluate.expressions.identifiability` per model."""
    from ..evaluate.expressions import identifiability
    rows = {}
    for path, model, _ in head_models(args.models, args.max_level):
        rows[path] = table = identifiability(model)
        print(f"{Path(path).name}: {'shape':<18} {'normal rms':>10} {'beyond id':>10} {'beyond all':>10} "
              f"{'separable':>10}")
        for r in sorted(table, key=lambda r: r["separable_mm"]):
            print(f"{'':<{len(Path(path).name) + 2}}{r['name']:<18} {r['normal_rms_mm']:10.3f} "
                  f"{r['beyond_identity']:10.3f} {r['beyond_all']:10.4f} {r['separable_mm']:10.3f}")
    print("each shape at weight 1 on the model's template: 'normal rms' its motion along the normals (mm), "
          "'beyond id' / 'beyond all' the fraction of that (squared) that the identity / the identity and "
          "the other shapes cannot make, 'separable' the rms of what is left (mm)")
    save_rows(args.json, rows)
    return 0


# ----------------------------------------------------------------------------
# bench report
# ----------------------------------------------------------------------------
def _report_command_line(args) -> str:
    """The command as typed (options in a fixed order)."""
    parts = ["shapespace bench report"]
    parts += ["--tiny"] if args.tiny else ["--quick"] if args.quick else []
    for opt in ("out", "models", "scans", "model_landmarks", "train", "data_dir"):
        v = getattr(args, opt)
        if v:
            parts.append(f"--{opt.replace('_', '-')} {v}")
    if args.no_real_scans:
        parts.append("--no-real-scans")
    flags = fit_flags(args).strip()
    if flags:
        parts.append(flags)
    if args.seed:
        parts.append(f"--seed {args.seed}")
    return " ".join(parts)


def _report_source(args):
    """``--train`` checked: None (the default source), ``"synthetic"`` or an existing path."""
    source = args.train
    if source is not None and source != "synthetic" and not source.startswith("synthetic:"):
        if not Path(source).exists():
            raise ShapespaceError(f"--train: {source}: no such file or folder")
    if source is not None and source.startswith("synthetic"):
        source = "synthetic"
    return source


def cmd_bench_report(args) -> int:
    """Run the evaluation report (:func:`shapespace.evaluate.report.run_report`) with a preset."""
    from dataclasses import replace
    from ..evaluate.report import PRESETS, run_report
    from ..evaluate.report.config import LABEL
    from ..evaluate.report.markdown import number
    name = "tiny" if args.tiny else "quick" if args.quick else "full"
    cfg = replace(PRESETS[name], seed=args.seed)
    if args.no_real_scans:
        cfg = replace(cfg, real_scans=False)
    cfg = replace(cfg, **model_fit_options(args))
    source = _report_source(args)
    models = [p for p in args.models.split(",") if p] if args.models else None
    for p in models or ():
        if not Path(p).is_file():
            raise ShapespaceError(f"--models: {p}: no such file")
    names = args.model_landmarks.split(",") if args.model_landmarks else None
    data_dir = Path(args.data_dir) if args.data_dir else None
    if data_dir is not None and not data_dir.is_dir():
        raise ShapespaceError(f"--data-dir: {data_dir}: not a folder")
    command = _report_command_line(args)
    rep = run_report(cfg, args.out, models=models, scans_dir=args.scans, source=source,
                     data_dir=data_dir, model_landmarks=names, command=command)
    cv = rep.get("cross_validation", {}).get("v2v_mm", {})
    print(f"report -> {Path(args.out) / 'report.md'} ({rep['meta']['wall_s']:.0f} s); cross-validation q80: "
          + ", ".join(f"{LABEL[k]} {number(v.get('q80'))} mm" for k, v in cv.items()))
    return 0
