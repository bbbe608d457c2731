"""``shapespace fit-sequence``: the frames of one face, one identity, an expression per frame, an animated head.

A thin layer over :func:`shapespace.batch.sequence.fit_sequence`.
"""
from __future__ import annotations

from .batch import _out_dir
from .common import add_parser
from .fit import check_head_flags, flag

EXAMPLE = ("shapespace fit-sequence ict-global frames/ --out seq --head seq/head.glb --fps 30\n"
           "  shapespace fit-sequence model.npz 'take1/*.ply' --out seq --neutral-frame 12 --resume")


def add_commands(sub) -> None:
    """Register ``shapespace fit-sequence``."""
    from ..options import FitOptions, HeadOptions, add_arguments
    s = add_parser(sub, "fit-sequence", "fit the frames of a performance: one identity, an expression per "
                   "frame, the head's expressions animated (resumable)", EXAMPLE)
    s.add_argument("model", help="model file (.npz) or stored model name (shapespace models list); the "
                   "expressions need a model trained from an ICT-FaceKit head source")
    s.add_argument("frames", nargs="+", metavar="FRAME",
                   help="the frames in order: scan files, folders (their scan files, sorted by name) and quoted "
                        "glob patterns")
    s.add_argument("--out", required=True, help="output folder: <stem>.ply and <stem>.json per frame, "
                   "sequence.json (every frame's weights and timings) and sequence.csv (a column per expression)")
    s.add_argument("--head", help="the neutral identity's whole head with one animation of its expressions' "
                   "weights, frame i at i / fps seconds (.glb)")
    s.add_argument("--neutral-frame", type=int, default=0,
                   help="the frame the identity is fitted from (0 = the first; -1 = the last) (default: 0)")
    s.add_argument("--fps", type=float, default=30.0, help="frames per second of the animation (default: 30)")
    s.add_argument("--resume", action="store_true",
                   help="skip frames whose outputs are complete and made from the same frame, neutral frame, "
                        "model and settings")
    s.add_argument("--params", action="store_true", help="also write <stem>.npz (parameters, transform)")
    add_arguments(s, FitOptions.options())
    add_arguments(s, HeadOptions.options(), prefix="head: ")
    s.add_argument("--coords", choices=("scan", "model"), default="scan",
                   help="output coordinates: the scan's own frame and units, or the model frame (mm)")
    s.set_defaults(func=cmd_fit_sequence)


def _options(args, model) -> dict:
    """The fit's options (and the head's with ``--head``), checked once against ``model``; errors name the flag."""
    from ..options import FitOptions, HeadOptions
    options = FitOptions.from_args(args).validate(model, shown=flag)
    out = {opt.name: getattr(options, opt.name) for opt in FitOptions.options() if opt.cli}
    if args.head:
        head = HeadOptions.from_args(args, head=True).validate(model, shown=flag)
        out.update({opt.name: getattr(head, opt.name) for opt in HeadOptions.options() if opt.cli})
    return out


def _frame_line(row) -> str:
    where = f"frame {row['frame']}" + (" (neutral)" if row.get("neutral") else "")
    if row["status"] == "ok":
        med = row.get("distance_median_mm")
        used = sorted(row["expression_weights"].items(), key=lambda kv: -kv[1])[:3]
        top = ", ".join(f"{n} {w:.2f}" for n, w in used if w >= 0.05) or "none above 0.05"
        return (f"{where}: ok {row['scan']} ({row['seconds'] or 0:.1f} s, median distance "
                f"{'none' if med is None else f'{med:.3f} mm'}; strongest weights: {top})")
    error = row["error"]
    return f"{where}: failed " + (error if error.startswith(row["scan"]) else f"{row['scan']}: {error}")


def cmd_fit_sequence(args) -> int:
    from ..batch.sequence import fit_sequence
    from ..store import load_model, resolve_model
    check_head_flags(args)
    model_path = resolve_model(args.model)
    options = _options(args, load_model(model_path))
    out = _out_dir(args.out)
    run = fit_sequence(model_path, args.frames, out, neutral_frame=args.neutral_frame, fps=args.fps,
                       head=args.head, resume=args.resume, options=options, coords=args.coords,
                       params=args.params, on_frame=lambda row: print(_frame_line(row), flush=True))
    counts, t = run.report["counts"], run.report["timings_s"]
    total = len(run.rows)
    done = counts["ok"] + counts["skipped"]
    earlier = f", {counts['skipped']} from an earlier run" if counts["skipped"] else ""
    timing = ""
    if t["neutral_frame_s"] is not None:
        timing = f"; neutral frame {t['neutral_frame_s']:.1f} s"
        if t["other_frames"]:
            timing += f", other frames {t['other_frames_mean_s']:.1f} s each (mean)"
    print(f"fit-sequence: {done} of {total} frames fitted ({counts['failed']} failed{earlier}) in "
          f"{t['total']:.1f} s{timing} -> {run.paths['report']}")
    if run.paths.get("head"):
        print(f"head: {len(run.animation['times'])} frames of {len(run.animation['names'])} expression weights "
              f"at {args.fps:g} fps -> {args.head}")
    return 0 if done == total else 1


# ------------------------------------------------------------------ bench sequence
def add_bench(bsub) -> None:
    """Register ``shapespace bench sequence`` under the ``bench`` subparsers."""
    b = add_parser(bsub, "sequence", "a synthesised take (one held-out ICT identity, a random sparse expression "
                   "per frame, 0.3 mm noise, a slowly moving head) fitted as a sequence and frame by frame: "
                   "weight errors, one identity, seconds per frame",
                   "shapespace bench sequence ict-global --frames 30 --json sequence.json")
    b.add_argument("models", nargs="+", help="model files or stored names with the ICT head")
    b.add_argument("--frames", type=int, default=30, help="frames of the take (default: 30)")
    b.add_argument("--noise", type=float, default=0.3, help="scan noise, mm (default: 0.3)")
    b.add_argument("--seed", type=int, default=0, help="seed of the expressions, sampling and noise (default: 0)")
    b.add_argument("--no-plain", dest="plain", action="store_false",
                   help="skip the plain fit of every frame (no timing comparison)")
    b.add_argument("--max-level", type=int, help="wavelet: finest level fitted (default: all)")
    b.add_argument("--json", help="write every number as JSON")
    b.set_defaults(func=cmd_bench_sequence)


def cmd_bench_sequence(args) -> int:
    """Print :func:`shapespace.evaluate.sequences.sequence_errors` per model."""
    from .bench_commands import head_models, save_rows
    from ..errors import ShapespaceError
    from ..evaluate.sequences import sequence_errors
    from ..io.atomic import check_writable
    if args.frames < 2:
        raise ShapespaceError(f"--frames must be >= 2, got {args.frames}")
    if args.json:
        check_writable(args.json)
    rows = {}
    print(f"{'model':<22} {'frames':>6} {'worst used':>10} {'mean':>7} {'alone: worst':>12} {'mean':>7} "
          f"{'one identity':>12} {'first s':>8} {'frame s':>8} {'plain s':>8} {'ratio':>6}")
    for spec, model, kw in head_models(args.models, args.max_level):
        r = sequence_errors(model, n_frames=args.frames, noise=args.noise, rng=args.seed, plain=args.plain,
                            fit_kw=kw)
        rows[spec] = r
        s = r["summary"]
        num = (lambda v, f: "-" if v is None else format(v, f))
        print(f"{str(spec)[-22:]:<22} {s['fitted']:>3}/{s['frames']:<2} {s['worst_used']:10.3f} {s['mean']:7.3f} "
              f"{num(s['plain_worst_used'], '12.3f'):>12} {num(s['plain_mean'], '7.3f'):>7} "
              f"{'yes' if s['same_identity'] else 'NO':>12} {s['neutral_frame_s']:8.2f} "
              f"{num(s['sequence_frame_s'], '8.2f'):>8} {num(s['plain_frame_s'], '8.2f'):>8} {num(s['ratio'], '6.2f'):>6}")
    print("weights: the worst error among the shapes each frame used, the mean over all shapes and frames, in the "
          "sequence and with each frame fitted alone; seconds: the neutral frame, then the mean of the others in "
          "the sequence and fitted alone")
    save_rows(args.json, rows)
    return 0
