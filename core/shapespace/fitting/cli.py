"""``shapespace fit`` (and the registration of ``shapespace bench``, see :mod:`shapespace.bench`)."""
from __future__ import annotations

import sys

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


def cmd_fit(args) -> int:
    from ..cli import _out_path
    from ..io.modelfile import load_model
    from .api import fit
    out = _out_path(args.output)
    report = _out_path(args.report) if args.report else None
    template_out = _out_path(args.template_output) if args.template_output else None
    params_out = _out_path(args.params) if args.params else None
    model = load_model(args.model)
    names = args.model_landmarks.split(",") if args.model_landmarks else None
    # every input and output is checked before the fit; each write is atomic
    if args.align == "landmarks" and not args.landmarks:
        raise ShapespaceError("--align landmarks needs --landmarks FILE (or use --align auto)")
    if template_out is not None and model.kind != "wavelet":
        raise ShapespaceError("--template-output applies to wavelet models only")
    evaluation = _evaluation_landmarks(args) if args.eval_landmarks else None
    result = fit(model, args.scan, landmarks=args.landmarks, align=args.align, tau=args.tau,
                 box=args.box, max_level=args.max_level, samples=args.samples,
                 model_landmarks=names, units=args.units, gaussian=args.gaussian,
                 refine=args.refine, gauss_newton=args.gauss_newton, seed=args.seed, progress=ProgressBar())
    if evaluation is not None:
        enames, epts = evaluation
        errs = result.landmark_errors(epts * result.scan["scale_to_mm"], enames)
        print(f"landmark distance: mean {errs['stats']['mean']:.2f} mm over {errs['stats']['n']} landmarks")
    result.save_ply(out, coords=args.coords)
    if template_out is not None:
        result.save_ply(template_out, coords=args.coords, topology="template")
    if report is not None:
        result.save_report(report)
    if params_out is not None:
        result.save_params(params_out)
    st = result.distance_stats()
    inferred = " (inferred)" if result.scan["units_inferred"] else ""
    print(f"fitted {model.kind} model to {args.scan} (units {result.scan['units']}{inferred}) "
          f"in {result.timings['total']:.2f} s: surface distance median {st['median']:.3f} mm, "
          f"mean {st['mean']:.3f} mm -> {out}")
    return 0


def _evaluation_landmarks(args):
    """Names and points (file units) of ``--eval-landmarks``, checked."""
    from ..io.landmarks import read_landmarks
    enames, epts = read_landmarks(args.eval_landmarks)
    if args.eval_model_landmarks:
        enames = args.eval_model_landmarks.split(",")
    if enames is None or len(enames) != len(epts):
        raise ShapespaceError(f"{args.eval_landmarks}: name the {len(epts)} evaluation landmarks "
                              "in the file or with --eval-model-landmarks")
    return enames, epts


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
    f.add_argument("--params", help="parameters, transform and vertices as .npz (any model size)")
    f.add_argument("--eval-landmarks", help="scan landmarks for evaluation (not alignment): their "
                   "distances to the fitted model landmarks go into the report")
    f.add_argument("--eval-model-landmarks", help="model landmark names of --eval-landmarks")
    f.add_argument("--template-output", help="wavelet: the fit on the original template mesh (.ply)")
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=cmd_fit)

    from ..bench import OCCLUSIONS, cmd_bench_accuracy, cmd_bench_fit, cmd_bench_occlusion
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
