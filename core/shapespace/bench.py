"""``shapespace bench ...``: timing and accuracy benchmarks (commands, not timed tests).

* ``bench fit``: fit times, also as a ratio to one nearest-neighbour pass of
  the model vertices (which does not drift with the machine's speed);
* ``bench accuracy``: vertex-to-vertex error on a held-out ICT face, surface
  and landmark distances on a real scan;
* ``bench occlusion``: held-out ICT faces under synthesised occlusions (the
  paper's Sec. 5.4), with cumulative error curves.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .errors import ShapespaceError
from .io.jsontext import dumps
from .evaluate.scans_sim import OCCLUSIONS  # the synthesised conditions of the paper's Sec. 5.4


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


def cmd_bench_fit(args) -> int:
    """Time the fit of each model on a synthetic or given scan: stages, peak memory, ratios to one NN pass.

    Each model is benchmarked in a fresh process (spawned), so that its peak
    memory is its own: the scan read, reduced and fitted ``--repeat`` times.
    """
    import multiprocessing
    if args.scan:
        from .io.scans import read_scan
        read_scan(args.scan, units=getattr(args, "units", None))   # a bad file: one line, before any work
    settings = dict(scan=args.scan, points=args.points, seed=args.seed, repeat=args.repeat,
                    max_level=args.max_level, samples=args.samples, box=args.box,
                    reduce=not getattr(args, "no_reduce", False), units=getattr(args, "units", None),
                    **model_fit_options(args))
    ctx = multiprocessing.get_context("spawn")
    rows = []
    with ctx.Pool(1, maxtasksperchild=1) as pool:
        for path in args.models:
            row = pool.apply(_bench_fit_one, (str(path), settings))
            rows.append(row)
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
        Path(args.json).write_text(dumps(rows, indent=2))
    return 0


def _reduction_words(red: dict) -> str:
    """One phrase on what the fit did with the scan's density."""
    if not red or "spacing_mm" not in red:
        return f"all {red.get('points_used', '?')} points used (reduction off)"
    what = "points" if "input_points" in red else "triangles"
    n = red.get("input_points", red.get("input_triangles"))
    if red.get("reduced"):
        return (f"{n} {what} reduced to {red['points_used']} voxel points at {red['spacing_mm']:.2f} mm")
    return f"{n} {what} not reduced (not denser than {red['spacing_mm']:.2f} mm): {red['points_used']} points used"


def _bench_fit_one(path: str, settings: dict) -> dict:
    """Benchmark one model in this (fresh) process: a row of ``bench fit``'s output."""
    import resource
    from .io.modelfile import load_model
    from .fitting.api import _fit_points, fit
    from .fitting.energy import ScanTarget
    model = load_model(path)
    read_s = None
    if settings["scan"]:
        from .io.scans import read_scan
        t = time.perf_counter()
        scan = read_scan(settings["scan"], units=settings["units"])
        read_s = time.perf_counter() - t
        truth, lm, align = None, None, "auto"
    else:
        scan, truth, lm = _bench_scan(model, settings["points"], settings["seed"])
        align = "landmarks" if lm else "none"
    times, cpu, stages, res = [], [], [], None
    for _ in range(settings["repeat"]):
        t, c = time.perf_counter(), time.process_time()
        res = fit(model, scan, landmarks=lm, align=align, n_scan_samples=settings["points"],
                  max_level=settings["max_level"] if model.kind == "wavelet" else None,
                  samples=settings["samples"], seed=settings["seed"], box=settings["box"],
                  reduce=settings["reduce"], detail=settings["detail"], start=settings["start"])
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        stages.append(res.timings)
    # one nearest-neighbour pass: all model vertices, placed where the fit put them, into the fit's points
    from .io.scans import Scan
    scan_obj = scan if isinstance(scan, Scan) else Scan.from_arrays(scan, None, "mm")
    pts = _fit_points(scan_obj, model, res.settings["tau_mm"], settings["reduce"], settings["points"],
                      settings["seed"])[2]
    target = ScanTarget(pts)
    nn_times = []
    for _ in range(7):
        t = time.perf_counter()
        target.nearest(res.vertices_mm)
        nn_times.append(time.perf_counter() - t)
    nn = float(np.median(nn_times))
    med = float(np.median(times))
    stage_s = {} if read_s is None else {"read": read_s}
    for key in ("reduce", "align", "refine", "fit", "outputs"):
        if key in stages[0]:
            stage_s[key] = float(np.median([st.get(key, 0.0) for st in stages]))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0     # Linux: kB
    row = {"model": path, "kind": model.kind, "vertices": model.n_vertices,
           "params": model.n_params, "scan_points": int(res.scan.get("points", len(pts))),
           "fit_points": int(len(pts)), "align": align, "fit_s": med,
           "fit_s_runs": times, "cpu_s": float(np.median(cpu)), "fit_only_s": res.timings["fit"],
           "stages_s": stage_s,
           "peak_memory_mb": peak, "reduction": res.scan.get("reduction", {}), "nn_pass_s": nn,
           "ratio_to_nn_pass": med / nn, "nn_queries": res.stats["nn_queries"],
           "surface_median_mm": res.distance_stats()["median"]}
    if truth is not None:
        row["v2v_mean_mm"] = float(np.linalg.norm(res.vertices_mm - truth, axis=1).mean())
    return row


def cmd_bench_accuracy(args) -> int:
    """Accuracy on a held-out ICT face (vertex-to-vertex) and on a real scan (surface distance)."""
    from .data import ict
    from .evaluate.errors import error_stats, landmark_distance
    from .io.landmarks import read_landmarks
    from .io.modelfile import load_model
    from .io.scans import Scan
    from .fitting.api import DEFAULT_LANDMARKS, fit
    from .fitting.energy import scan_points_for_fit
    rows = []
    for path in args.models:
        model = load_model(path)
        row = {"model": str(path), "kind": model.kind}
        level = args.max_level if model.kind == "wavelet" else None
        if args.ict:
            neutral, modes, faces, lms = ict.load_ict_npz(args.ict)
            rng = np.random.default_rng(args.seed)
            truth = neutral + np.tensordot(rng.standard_normal(modes.shape[0]), modes, axes=1)
            pts, _ = scan_points_for_fit(Scan(truth, faces, "mm", 1.0, "<ict>", False), args.points,
                                         rng=args.seed)
            pts = pts + rng.normal(scale=args.noise, size=pts.shape)
            lm = {n: truth[lms[n]] for n in DEFAULT_LANDMARKS}
            res = fit(model, pts, landmarks=lm, max_level=level, samples=args.samples, box=args.box,
                      **model_fit_options(args))
            fitted = res.template_vertices_mm if res.template_vertices is not None else res.vertices_mm
            v2v = error_stats(np.linalg.norm(fitted - truth, axis=1)).to_dict()
            row["ict_heldout_v2v_mm"] = v2v
            print(f"{model.kind:8s} held-out ICT face (seed {args.seed}, noise {args.noise} mm): "
                  f"v2v mean {v2v['mean']:.3f}, median {v2v['median']:.3f} mm ({res.timings['fit']:.2f} s)")
        if args.scan:
            names = args.model_landmarks.split(",") if args.model_landmarks else None
            for align in ("landmarks", "auto") if args.landmarks else ("auto",):
                res = fit(model, args.scan, landmarks=args.landmarks if align == "landmarks" else None,
                          align=align, model_landmarks=names, max_level=level, samples=args.samples,
                          box=args.box, **model_fit_options(args))
                st = res.distance_stats()
                row[f"scan_{align}_surface_mm"] = st
                line = (f"{model.kind:8s} {args.scan} ({align} alignment): surface distance median "
                        f"{st['median']:.3f} mm, mean {st['mean']:.3f} mm ({res.timings['fit']:.2f} s)")
                if args.landmarks and names and align == "auto":
                    _, scan_lm = read_landmarks(args.landmarks)
                    fitted_lm = np.array([res.landmarks[n] for n in names]) * res.scale_to_mm
                    d = landmark_distance(fitted_lm, scan_lm * res.scale_to_mm)
                    row["scan_auto_landmark_mm"] = d.tolist()
                    line += f"; landmarks not used for alignment: mean {np.nanmean(d):.2f} mm"
                print(line)
        rows.append(row)
    if args.json:
        Path(args.json).write_text(dumps(rows, indent=2))
    return 0


def cmd_bench_occlusion(args) -> int:
    """Both models on held-out ICT faces under synthesised occlusions: errors and cumulative curves."""
    from .data import ict
    from .evaluate.errors import error_stats, figure_cumulative, fraction_below
    from .io.modelfile import load_model
    from .fitting.api import DEFAULT_LANDMARKS, fit
    from .evaluate.scans_sim import occluded_scan
    neutral, modes, faces, lms = ict.load_ict_npz(args.ict)
    models = [load_model(p) for p in args.models]
    conditions = args.conditions.split(",")
    bad = [c for c in conditions if c not in OCCLUSIONS]
    if bad:
        raise ShapespaceError(f"--conditions: unknown condition {bad[0]!r} (known: {', '.join(OCCLUSIONS)})")
    # landmarks for evaluation: the Multi-PIE points not used for the alignment
    align_idx = {lms[n] for n in DEFAULT_LANDMARKS}
    eval_names = [str(i) for i in range(68) if lms[str(i)] not in align_idx]
    rng = np.random.default_rng(args.seed)
    v2v = {(m.kind, c): [] for m in models for c in conditions}
    lmd = {(m.kind, c): [] for m in models for c in conditions}
    for face in range(args.faces):
        truth = neutral + np.tensordot(rng.standard_normal(modes.shape[0]), modes, axes=1)
        lm = {n: truth[lms[n]] for n in DEFAULT_LANDMARKS}
        for cond in conditions:
            pts = occluded_scan(truth, faces, {n: truth[i] for n, i in lms.items()}, cond, rng,
                                n_points=args.points, noise_mm=args.noise).points
            for model in models:
                res = fit(model, pts, landmarks=lm, samples=args.samples, box=args.box,
                          max_level=args.max_level if model.kind == "wavelet" else None,
                          **model_fit_options(args))
                fitted = res.template_vertices_mm if res.template_vertices is not None else res.vertices_mm
                v2v[(model.kind, cond)].append(np.linalg.norm(fitted - truth, axis=1))
                got = np.array([res.landmarks[n] for n in eval_names]) * res.scale_to_mm
                lmd[(model.kind, cond)].append(np.linalg.norm(got - truth[[lms[n] for n in eval_names]], axis=1))
    rows = []
    print(f"{args.faces} held-out ICT faces, {args.points} points, noise {args.noise} mm; "
          f"errors in mm (v2v on the template; {len(eval_names)} landmarks not used for alignment)")
    for (kind, cond), values in v2v.items():
        e = error_stats(np.concatenate(values))
        le = error_stats(np.concatenate(lmd[(kind, cond)]))
        below = fraction_below(np.concatenate(values), 2.0)
        rows.append({"kind": kind, "condition": cond, "v2v": e.to_dict(), "landmarks": le.to_dict(),
                     "fraction_v2v_below_2mm": float(below)})
        print(f"{kind:8s} {cond:6s} v2v mean {e.mean:.3f} median {e.median:.3f} max {e.max:.2f}  "
              f"landmarks mean {le.mean:.2f} median {le.median:.2f}  v2v<=2mm {100 * below:.0f} %")
    if args.figure:
        curves = {f"{k} {c}": np.concatenate(v) for (k, c), v in v2v.items()}
        figure_cumulative(curves, args.figure, title="vertex-to-vertex error, held-out ICT faces",
                          max_mm=8.0)
        print(f"cumulative error curves -> {args.figure}")
    if args.json:
        Path(args.json).write_text(dumps(rows, indent=2))
    return 0


def _bench_scan(model, n_points, seed):
    """A noisy point sample (n_points, 3) of a random face of the model, its truth and landmarks."""
    rng = np.random.default_rng(seed)
    truth = model.sample(rng, sigma=0.8)
    if hasattr(model, "template_mean_"):
        verts, faces = model.to_template(truth), model.template_faces_
        lm_src = {n: verts[i] for n, i in model.template_landmarks_.items()}
    else:
        verts, faces = truth, model.faces_
        lm_src = {n: truth[i] for n, i in model.landmarks_.items()}
    from .io.scans import Scan
    from .fitting.energy import scan_points_for_fit
    pts, _ = scan_points_for_fit(Scan(verts, faces, "mm", 1.0, "<bench>", False), n_points, rng=seed)
    pts = pts[:n_points] + rng.normal(scale=0.2, size=pts[:n_points].shape)
    from .fitting.api import DEFAULT_LANDMARKS
    lm = {n: lm_src[n] for n in DEFAULT_LANDMARKS if n in lm_src}
    return pts, truth if not hasattr(model, "template_mean_") else None, (lm if len(lm) >= 3 else None)


def cmd_bench_clean(args) -> int:
    """Both models and nricp on the clean inputs (DemoFace mesh and cloud, a FaceXModel head)."""
    import os
    from .evaluate import clean_scans as cs
    from .evaluate.report import _shared_data_dir
    from .io.atomic import atomic_file, check_writable
    from .io.modelfile import load_model
    if args.data_dir:
        data_dir = Path(args.data_dir)
        if not data_dir.is_dir():
            raise ShapespaceError(f"--data-dir: {data_dir}: not a folder")
    else:
        data_dir = _shared_data_dir()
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
    cs.check_data(data_dir)
    if args.json:
        check_writable(args.json)
    loaded = [(str(p), load_model(p)) for p in args.models]
    models = cs._as_models([m for _, m in loaded])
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
    return 0
