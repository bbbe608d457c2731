"""``shapespace fit``: one scan, one model, the outputs written together."""
from __future__ import annotations

import argparse
import sys

from ..errors import ShapespaceError
from ..progress import ProgressBar
from .common import add_parser


def fit_outputs(args, model_kind=None):
    """Check the fit command's output paths before any work.

    Returns
    -------
    OutputSet
        The mesh (``-o``), and, when given, the report, the parameters and
        the template-topology mesh: written together or not at all.
    """
    from ..io.atomic import OutputSet
    from ..io.meshes import check_mesh_output
    check_mesh_output(args.output)
    if args.template_output:
        check_mesh_output(args.template_output)
    for opt, path, suffix in (("--report", args.report, ".json"), ("--params", args.params, ".npz")):
        if path and not str(path).lower().endswith(suffix):
            raise ShapespaceError(f"{path}: {opt} writes {suffix.upper()[1:]}; name the file *{suffix}")
    return OutputSet([args.output, args.report, args.params, args.template_output])


def cmd_fit(args) -> int:
    from ..io.modelfile import load_model
    from ..fitting.api import fit
    outputs = fit_outputs(args)
    model = load_model(args.model)
    names = args.model_landmarks.split(",") if args.model_landmarks else None
    # every input and output is checked before the fit; the outputs are written together
    args.align = resolve_align(args)
    if args.align == "landmarks" and not args.landmarks:
        raise ShapespaceError("--align landmarks needs --landmarks FILE (or use --align auto)")
    if args.template_output and model.kind != "wavelet":
        raise ShapespaceError("--template-output applies to wavelet models only")
    evaluation = _evaluation_landmarks(args) if args.eval_landmarks else None
    bar = ProgressBar()
    try:
        result = fit(model, args.scan, landmarks=args.landmarks, align=args.align, tau=args.tau,
                     box=args.box, max_level=args.max_level, samples=args.samples,
                     model_landmarks=names, units=args.units, gaussian=args.gaussian,
                     refine=args.refine, gauss_newton=args.gauss_newton, seed=args.seed,
                     detail=args.detail, progress=bar)
    finally:
        bar.close()
    dropped = result.scan.get("dropped_points", 0)
    if dropped:
        print(f"shapespace: warning: {args.scan}: dropped {dropped} of {dropped + result.scan['points']} "
              "points with NaN or infinite coordinates", file=sys.stderr)
    if evaluation is not None:
        enames, epts = evaluation
        errs = result.landmark_errors(epts, enames)
        print(f"landmark distance: mean {errs['stats']['mean']:.2f} mm over {errs['stats']['n']} landmarks")
    with outputs:
        result.save_mesh(outputs.staging(args.output), coords=args.coords, fmt=_fmt(args.output))
        if args.template_output:
            result.save_mesh(outputs.staging(args.template_output), coords=args.coords,
                             topology="template", fmt=_fmt(args.template_output))
        if args.report:
            result.save_report(outputs.staging(args.report))
        if args.params:
            result.save_params(outputs.staging(args.params))
        outputs.commit()
    st = result.distance_stats()
    cov = result.distance_stats(covered=True)
    inferred = " (inferred)" if result.scan["units_inferred"] else ""
    units = result.scan["units"]
    print(f"fitted {model.kind} model to {args.scan} (units {units}{inferred}) in "
          f"{result.timings['total']:.2f} s: surface distance median {st['median']:.3f} mm, "
          f"mean {st['mean']:.3f} mm; {100 * result.coverage():.0f} % of the model within tau of the "
          f"scan (median there {cov['median']:.3f} mm) -> {args.output} (in {units}"
          f"{', scan frame' if args.coords == 'scan' else ', model frame mm'})")
    return 0


def _fmt(path) -> str:
    from pathlib import Path
    return Path(path).suffix.lower().lstrip(".")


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


def add_fit_options(f) -> None:
    """The options a fit takes (shared by ``fit`` and ``batch``)."""
    f.add_argument("--model-landmarks", help="model landmark names matching the scan landmarks, in "
                   "order, e.g. right_eye_inner,left_eye_inner,nose_tip,mouth_right,mouth_left "
                   "(default: the names in the landmark file, or the default eight)")
    f.add_argument("--align", choices=("landmarks", "auto", "none"), default=None,
                   help="initial alignment: from landmarks, automatic (spin images + RANSAC + ICP), "
                        "or none (scan already in model coordinates); default: landmarks when "
                        "landmarks are given, else auto")
    f.add_argument("--tau", type=float, default=10.0, help="truncation distance of the energy, mm")
    f.add_argument("--box", type=float, default=1.0, help="hyper-box prior, multiples of sigma")
    f.add_argument("--max-level", type=int, help="wavelet: finest level fitted (default: all)")
    f.add_argument("--samples", type=int, default=50, help="wavelet: values sampled per coefficient")
    f.add_argument("--units", choices=("mm", "cm", "m"),
                   help="scan units (default: inferred from the scan's size, and reported)")
    f.add_argument("--gaussian", type=float, default=0.0, help="PCA: Gaussian prior weight, 0 = off")
    f.add_argument("--refine", action="store_true", help="ICP of the mean after landmark alignment")
    f.add_argument("--gauss-newton", type=int, default=30,
                   help="PCA: Gauss-Newton iterations before L-BFGS-B, 0 = off")
    f.add_argument("--detail", action=argparse.BooleanOptionalAction, default=True,
                   help="the detail stage after the model fit: a small, smooth displacement along the "
                        "normal where the scan is close and normal-compatible (--no-detail: the "
                        "paper's plain model fit)")
    f.add_argument("--coords", choices=("scan", "model"), default="scan",
                   help="output coordinates: the scan's own frame and units, or the model frame (mm)")
    f.add_argument("--seed", type=int, default=0, help="seed of the surface sampling and RANSAC")


def resolve_align(args) -> str:
    """``--align`` with its default: landmarks when a landmark file is given, else auto."""
    return args.align or ("landmarks" if getattr(args, "landmarks", None) else "auto")


def add_commands(sub) -> None:
    f = add_parser(sub, "fit", "fit a model to a scan",
                   "shapespace fit ict_pca.npz ../shared/data/scans/fran/fran_cut.vtk -o fran_fit.ply "
                   "--report fran_fit.json")
    f.add_argument("model", help="model file (.npz)")
    f.add_argument("scan", help="scan: PLY, OBJ, OFF, STL, XYZ/TXT/PTS/CSV or VTK legacy")
    f.add_argument("-o", "--output", required=True,
                   help="fitted mesh: .ply (with per-vertex distance as quality and error colours), "
                        ".obj or .off (colours), .stl")
    f.add_argument("--landmarks", help="scan landmarks: .txt (x y z per line), .csv, .json or MeshLab .pp")
    add_fit_options(f)
    f.add_argument("--report", help="JSON report (.json)")
    f.add_argument("--params", help="parameters, transform and vertices (.npz; any model size)")
    f.add_argument("--eval-landmarks", help="scan landmarks for evaluation (not alignment): their "
                   "distances to the fitted model landmarks go into the report")
    f.add_argument("--eval-model-landmarks", help="model landmark names of --eval-landmarks")
    f.add_argument("--template-output", help="wavelet: the fit on the original template mesh")
    f.set_defaults(func=cmd_fit)
