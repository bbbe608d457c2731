"""``shapespace fit`` and ``shapespace bench fit``."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError


class ProgressBar:
    """A one-line progress bar on stderr, only when stderr is a terminal."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last = -1

    def __call__(self, stage, done, total):
        if not self.enabled or total <= 0:
            return
        pct = int(100 * done / total)
        if pct == self._last:
            return
        self._last = pct
        bar = "#" * (pct // 4)
        self.stream.write(f"\r{stage:<6} [{bar:<25}] {pct:3d}%")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def _out_path(path) -> Path:
    out = Path(path)
    if out.is_dir():
        raise ShapespaceError(f"{out}: is a folder, expected a file name")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ShapespaceError(f"{out}: output folder {parent} does not exist")
    return out


def cmd_fit(args) -> int:
    from ..io.modelfile import load_model
    from .api import fit
    out = _out_path(args.output)
    report = _out_path(args.report) if args.report else None
    template_out = _out_path(args.template_output) if args.template_output else None
    model = load_model(args.model)
    names = args.model_landmarks.split(",") if args.model_landmarks else None
    if args.align == "landmarks" and not args.landmarks:
        raise ShapespaceError("--align landmarks needs --landmarks FILE (or use --align auto)")
    if args.max_level is not None and model.kind != "wavelet":
        raise ShapespaceError("--max-level applies to wavelet models only")
    result = fit(model, args.scan, landmarks=args.landmarks, align=args.align, tau=args.tau,
                 box=args.box, max_level=args.max_level, samples=args.samples,
                 model_landmarks=names, units=args.units, gaussian=args.gaussian,
                 refine=args.refine, gauss_newton=args.gauss_newton, seed=args.seed, progress=ProgressBar())
    if args.eval_landmarks:
        from ..io.landmarks import read_landmarks
        enames, epts = read_landmarks(args.eval_landmarks)
        if args.eval_model_landmarks:
            enames = args.eval_model_landmarks.split(",")
        if enames is None or len(enames) != len(epts):
            raise ShapespaceError(f"{args.eval_landmarks}: name the {len(epts)} evaluation landmarks "
                                  "in the file or with --eval-model-landmarks")
        errs = result.landmark_errors(epts * result.scan["scale_to_mm"], enames)
        print(f"landmark distance: mean {errs['stats']['mean']:.2f} mm over {errs['stats']['n']} landmarks")
    # every output is checked before any is written; each write is atomic
    result.save_ply(out, coords=args.coords)
    if template_out is not None:
        if result.template_vertices is None:
            raise ShapespaceError("--template-output applies to wavelet models only")
        result.save_ply(template_out, coords=args.coords, topology="template")
    if report is not None:
        result.save_report(report)
    st = result.distance_stats()
    inferred = " (inferred)" if result.scan["units_inferred"] else ""
    print(f"fitted {model.kind} model to {args.scan} (units {result.scan['units']}{inferred}) "
          f"in {result.timings['total']:.2f} s: surface distance median {st['median']:.3f} mm, "
          f"mean {st['mean']:.3f} mm -> {out}")
    return 0


def cmd_bench_fit(args) -> int:
    """Time the fit of each model on a synthetic or given scan; print ratios to one NN pass."""
    from ..io.modelfile import load_model
    from .api import fit
    from .energy import ScanTarget, scan_points_for_fit
    rows = []
    for path in args.models:
        model = load_model(path)
        if args.scan:
            from ..io.scans import read_scan
            scan = read_scan(args.scan)
            truth, lm, align = None, None, "auto"
            n_used = len(scan_points_for_fit(scan, args.points, rng=args.seed)[0])
        else:
            scan, truth, lm = _bench_scan(model, args.points, args.seed, None)
            align = "landmarks" if lm else "none"
            n_used = len(scan)
        times, res = [], None
        for _ in range(args.repeat):
            t = time.perf_counter()
            res = fit(model, scan, landmarks=lm, align=align, n_scan_samples=args.points,
                      max_level=args.max_level if model.kind == "wavelet" else None,
                      samples=args.samples, seed=args.seed)
            times.append(time.perf_counter() - t)
        # one nearest-neighbour pass: all model vertices, placed where the fit put them
        pts = scan if not args.scan else scan_points_for_fit(scan, args.points, rng=args.seed)[0]
        target = ScanTarget(pts)
        nn_times = []
        for _ in range(7):
            t = time.perf_counter()
            target.nearest(res.vertices)
            nn_times.append(time.perf_counter() - t)
        nn = float(np.median(nn_times))
        med = float(np.median(times))
        row = {"model": str(path), "kind": model.kind, "vertices": model.n_vertices,
               "params": model.n_params, "scan_points": int(n_used), "align": align, "fit_s": med,
               "fit_s_runs": times, "fit_only_s": res.timings["fit"], "nn_pass_s": nn,
               "ratio_to_nn_pass": med / nn, "nn_queries": res.stats["nn_queries"],
               "surface_median_mm": res.distance_stats()["median"]}
        if truth is not None:
            row["v2v_mean_mm"] = float(np.linalg.norm(res.vertices - truth, axis=1).mean())
        rows.append(row)
        print(f"{model.kind:8s} n={model.n_vertices:6d} d={model.n_params:6d} scan={n_used} ({align}): "
              f"fit {med:.2f} s (median of {len(times)}) = {med / nn:.0f} x one NN pass "
              f"({nn * 1000:.1f} ms), {res.stats['nn_queries']} NN queries, "
              f"surface median {row['surface_median_mm']:.3f} mm"
              + (f", v2v mean {row['v2v_mean_mm']:.3f} mm" if "v2v_mean_mm" in row else ""))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


def cmd_bench_accuracy(args) -> int:
    """Accuracy on a held-out ICT face (vertex-to-vertex) and on a real scan (surface distance)."""
    from ..data import ict
    from ..evaluate.errors import error_stats, landmark_distance
    from ..io.landmarks import read_landmarks
    from ..io.modelfile import load_model
    from ..io.scans import Scan
    from .api import DEFAULT_LANDMARKS, fit
    from .energy import scan_points_for_fit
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
            res = fit(model, pts, landmarks=lm, max_level=level, samples=args.samples)
            fitted = res.template_vertices if res.template_vertices is not None else res.vertices
            v2v = error_stats(np.linalg.norm(fitted - truth, axis=1)).to_dict()
            row["ict_heldout_v2v_mm"] = v2v
            print(f"{model.kind:8s} held-out ICT face (seed {args.seed}, noise {args.noise} mm): "
                  f"v2v mean {v2v['mean']:.3f}, median {v2v['median']:.3f} mm ({res.timings['fit']:.2f} s)")
        if args.scan:
            names = args.model_landmarks.split(",") if args.model_landmarks else None
            for align in ("landmarks", "auto") if args.landmarks else ("auto",):
                res = fit(model, args.scan, landmarks=args.landmarks if align == "landmarks" else None,
                          align=align, model_landmarks=names, max_level=level, samples=args.samples)
                st = res.distance_stats()
                row[f"scan_{align}_surface_mm"] = st
                line = (f"{model.kind:8s} {args.scan} ({align} alignment): surface distance median "
                        f"{st['median']:.3f} mm, mean {st['mean']:.3f} mm ({res.timings['fit']:.2f} s)")
                if args.landmarks and names and align == "auto":
                    _, scan_lm = read_landmarks(args.landmarks)
                    fitted_lm = np.array([res.landmarks[n] for n in names])
                    d = landmark_distance(fitted_lm, scan_lm * res.scan["scale_to_mm"])
                    row["scan_auto_landmark_mm"] = d.tolist()
                    line += f"; landmarks not used for alignment: mean {np.nanmean(d):.2f} mm"
                print(line)
        rows.append(row)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


#: synthesised test conditions of the paper's Sec. 5.4 (on held-out ICT faces)
OCCLUSIONS = ("none", "eye", "mouth", "half")


def _occluded_ict_scan(truth, faces, lms, condition, n_points, noise, rng):
    """Points of a held-out face under one condition (hole over an eye, the mouth, half missing)."""
    from ..evaluate.errors import crop_half, occlusion_mask
    from ..io.scans import Scan
    from .energy import scan_points_for_fit
    pts, _ = scan_points_for_fit(Scan(truth, faces, "mm", 1.0, "<ict>", False), n_points,
                                 rng=int(rng.integers(1 << 30)))
    pts = pts + rng.normal(scale=noise, size=pts.shape)
    if condition == "eye":
        eye = truth[[lms["36"], lms["39"]]].mean(axis=0)
        pts = pts[~occlusion_mask(pts, eye, 25.0)]
    elif condition == "mouth":
        mouth = truth[[lms["48"], lms["54"]]].mean(axis=0)
        pts = pts[~occlusion_mask(pts, mouth, 28.0)]
    elif condition == "half":
        midline = truth[lms["30"], 0]
        pts = pts[crop_half(pts, axis=0, keep="positive", at=midline - 5.0)]
    return pts


def cmd_bench_occlusion(args) -> int:
    """Both models on held-out ICT faces under synthesised occlusions: errors and cumulative curves."""
    from ..data import ict
    from ..evaluate.errors import error_stats, figure_cumulative, fraction_below
    from ..io.modelfile import load_model
    from .api import DEFAULT_LANDMARKS, fit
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
            pts = _occluded_ict_scan(truth, faces, lms, cond, args.points, args.noise, rng)
            for model in models:
                res = fit(model, pts, landmarks=lm, samples=args.samples,
                          max_level=args.max_level if model.kind == "wavelet" else None)
                fitted = res.template_vertices if res.template_vertices is not None else res.vertices
                v2v[(model.kind, cond)].append(np.linalg.norm(fitted - truth, axis=1))
                got = np.array([res.landmarks[n] for n in eval_names])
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
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


def _bench_scan(model, n_points, seed, scan_path):
    """A scan for benchmarking: a given file, or a noisy sample of the model."""
    if scan_path:
        from ..io.scans import read_scan
        from .energy import scan_points_for_fit
        pts, _ = scan_points_for_fit(read_scan(scan_path), n_points, rng=seed)
        return pts, None, None
    rng = np.random.default_rng(seed)
    truth = model.sample(rng, sigma=0.8)
    if hasattr(model, "template_mean_"):
        verts, faces = model.to_template(truth), model.template_faces_
        lm_src = {n: verts[i] for n, i in model.template_landmarks_.items()}
    else:
        verts, faces = truth, model.faces_
        lm_src = {n: truth[i] for n, i in model.landmarks_.items()}
    from ..io.scans import Scan
    from .energy import scan_points_for_fit
    pts, _ = scan_points_for_fit(Scan(verts, faces, "mm", 1.0, "<bench>", False), n_points, rng=seed)
    pts = pts[:n_points] + rng.normal(scale=0.2, size=pts[:n_points].shape)
    from .api import DEFAULT_LANDMARKS
    lm = {n: lm_src[n] for n in DEFAULT_LANDMARKS if n in lm_src}
    return pts, truth if not hasattr(model, "template_mean_") else None, (lm if len(lm) >= 3 else None)


def add_commands(sub) -> None:
    f = sub.add_parser("fit", help="fit a model to a scan")
    f.add_argument("model", help="model file (.npz)")
    f.add_argument("scan", help="scan: PLY, OBJ, OFF, STL, XYZ/TXT or VTK")
    f.add_argument("-o", "--output", required=True, help="fitted mesh (.ply, with per-vertex distance)")
    f.add_argument("--landmarks", help="scan landmarks: .txt (x y z per line), .csv, .json or MeshLab .pp")
    f.add_argument("--model-landmarks", help="model landmark names matching the scan landmarks, e.g. "
                   "right_eye_inner,left_eye_inner,nose_tip,mouth_right,mouth_left")
    f.add_argument("--align", choices=("landmarks", "auto", "none"), default="landmarks")
    f.add_argument("--tau", type=float, default=10.0, help="truncation distance, mm (default 10)")
    f.add_argument("--box", type=float, default=1.0, help="hyper-box prior, multiples of sigma (default 1)")
    f.add_argument("--max-level", type=int, help="wavelet: finest level fitted")
    f.add_argument("--samples", type=int, default=50, help="wavelet: samples per coefficient (default 50)")
    f.add_argument("--units", choices=("mm", "cm", "m"), help="scan units (default: inferred)")
    f.add_argument("--gaussian", type=float, default=0.0, help="PCA: Gaussian prior weight (default 0)")
    f.add_argument("--refine", action="store_true", help="ICP of the mean after landmark alignment")
    f.add_argument("--gauss-newton", type=int, default=30,
                   help="PCA: Gauss-Newton iterations before L-BFGS-B (default 30, 0 = off)")
    f.add_argument("--coords", choices=("scan", "model"), default="scan", help="output coordinates")
    f.add_argument("--report", help="JSON report")
    f.add_argument("--eval-landmarks", help="scan landmarks for evaluation (not alignment): their "
                   "distances to the fitted model landmarks go into the report")
    f.add_argument("--eval-model-landmarks", help="model landmark names of --eval-landmarks")
    f.add_argument("--template-output", help="wavelet: the fit on the original template mesh (.ply)")
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=cmd_fit)

    b = sub.add_parser("bench", help="benchmarks")
    bsub = b.add_subparsers(dest="bench", required=True)
    bf = bsub.add_parser("fit", help="time fits; ratios to one nearest-neighbour pass")
    bf.add_argument("models", nargs="+", help="model files")
    bf.add_argument("--scan", help="scan file, aligned automatically (default: a noisy sample of each model)")
    bf.add_argument("--points", type=int, default=35000, help="scan points (default 35000)")
    bf.add_argument("--samples", type=int, default=50)
    bf.add_argument("--max-level", type=int, default=5)
    bf.add_argument("--repeat", type=int, default=3)
    bf.add_argument("--seed", type=int, default=0)
    bf.add_argument("--json", help="write the rows as JSON")
    bf.set_defaults(func=cmd_bench_fit)
    ba = bsub.add_parser("accuracy", help="held-out ICT face (v2v) and a real scan (surface distance)")
    ba.add_argument("models", nargs="+", help="model files")
    ba.add_argument("--ict", help="ICT npz: fit a face sampled from it (seed --seed)")
    ba.add_argument("--scan", help="a real scan (surface distance; landmarks error after auto alignment)")
    ba.add_argument("--landmarks", help="the scan's landmarks")
    ba.add_argument("--model-landmarks", help="model landmark names of the scan landmarks")
    ba.add_argument("--points", type=int, default=35000)
    ba.add_argument("--noise", type=float, default=0.3, help="noise added to the ICT face, mm")
    ba.add_argument("--samples", type=int, default=50)
    ba.add_argument("--max-level", type=int, default=5)
    ba.add_argument("--seed", type=int, default=12345)
    ba.add_argument("--json")
    ba.set_defaults(func=cmd_bench_accuracy)
    bo = bsub.add_parser("occlusion", help="held-out ICT faces under synthesised occlusions (Sec. 5.4)")
    bo.add_argument("models", nargs="+", help="model files (trained on other ICT identities)")
    bo.add_argument("--ict", required=True, help="ICT npz to draw held-out faces from")
    bo.add_argument("--faces", type=int, default=3)
    bo.add_argument("--conditions", default=",".join(OCCLUSIONS),
                    help=f"comma-separated, of {', '.join(OCCLUSIONS)}")
    bo.add_argument("--points", type=int, default=35000)
    bo.add_argument("--noise", type=float, default=0.3)
    bo.add_argument("--samples", type=int, default=50)
    bo.add_argument("--max-level", type=int, default=5)
    bo.add_argument("--seed", type=int, default=2024)
    bo.add_argument("--figure", help="PNG of cumulative error curves")
    bo.add_argument("--json")
    bo.set_defaults(func=cmd_bench_occlusion)
