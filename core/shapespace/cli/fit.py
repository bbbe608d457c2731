"""``shapespace fit``: one scan, one model, the outputs written together."""
from __future__ import annotations

import argparse
import sys

from ..errors import ShapespaceError
from ..progress import ProgressBar
from .common import add_parser


def fit_outputs(args, model_kind=None, textured=()):
    """Check the fit command's output paths before any work.

    The mesh and head outputs' suffixes must name formats of
    :mod:`shapespace.io.formats` that write meshes and heads.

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
    head = head_files(args.head, textured) if getattr(args, "head", None) else []
    return OutputSet([args.output, args.report, args.params, args.template_output, *head])


def head_files(path, textured=()) -> list:
    """The files a ``--head`` output writes (an OBJ's MTL, PNG textures), checked like every output."""
    from ..io.head_files import head_files as files
    return files(path, textured)


def scan_colours(args):
    """The scan's colours for the head's texture (None: no ``--head``, ``--no-texture`` or none in the scan)."""
    if not args.head or args.no_texture:
        return None
    from ..io.scan_colours import read_scan_colours
    return read_scan_colours(args.scan)


def cmd_fit(args) -> int:
    from ..io.modelfile import load_model
    from ..fitting.api import fit
    from ..head.texture import SKIN_MATERIALS
    colours = scan_colours(args)
    outputs = fit_outputs(args, textured=SKIN_MATERIALS if colours is not None else ())
    model = load_model(args.model)
    names = args.model_landmarks.split(",") if args.model_landmarks else None
    # every input and output is checked before the fit; the outputs are written together
    args.align = resolve_align(args)
    if args.align == "landmarks" and not args.landmarks:
        raise ShapespaceError("--align landmarks needs --landmarks FILE (or use --align auto)")
    if args.template_output and model.kind != "wavelet":
        raise ShapespaceError("--template-output applies to wavelet models only")
    if args.head:
        model.require_head()
    evaluation = _evaluation_landmarks(args) if args.eval_landmarks else None
    if args.max_evals is not None and args.max_evals < 0:
        raise ShapespaceError(f"--max-evals must be >= 0, got {args.max_evals}")
    bar = ProgressBar()
    try:
        result = fit(model, args.scan, landmarks=args.landmarks, align=args.align, tau=args.tau,
                     box=args.box, max_level=args.max_level, samples=args.samples,
                     model_landmarks=names, units=args.units, gaussian=args.gaussian,
                     refine=args.refine, gauss_newton=args.gauss_newton, max_evals=args.max_evals,
                     seed=args.seed, detail=args.detail, start=args.start, progress=bar,
                     head=bool(args.head), arkit=args.arkit, texture=colours if colours is not None else False,
                     texture_size=args.texture_size)
    finally:
        bar.close()
    dropped = result.scan.get("dropped_points", 0)
    if dropped:
        print(f"shapespace: warning: {args.scan}: dropped {dropped} of {dropped + result.scan['points']} "
              "points with NaN or infinite coordinates", file=sys.stderr)
    _check_quality(args, result)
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
        if args.head:
            result.save_head(args.head, stage=outputs.staging)
        outputs.commit()
    st = result.distance_stats()
    cov = result.distance_stats(covered=True)
    inferred = " (inferred)" if result.scan["units_inferred"] else ""
    units = result.scan["units"]
    there = f"median there {cov['median']:.3f} mm" if cov["n"] else "no vertex there"
    print(f"fitted {model.kind} model to {args.scan} (units {units}{inferred}) in "
          f"{result.timings['total']:.2f} s: surface distance median {st['median']:.3f} mm, "
          f"mean {st['mean']:.3f} mm; {100 * result.coverage():.0f} % of the model within tau of the "
          f"scan ({there}) -> {args.output} (in {units}"
          f"{', scan frame' if args.coords == 'scan' else ', model frame mm'})")
    if args.head:
        h = result.head
        tex = (f"; scan colours baked into {len(h.textures)} textures of {args.texture_size} px in "
               f"{result.timings['texture']:.2f} s" if h.textures else
               "; no texture (--no-texture)" if args.no_texture else "; no texture: the scan has no colour")
        print(f"head: {h.n_vertices} vertices, {len(h.material_names)} materials, "
              f"{len(h.expression_names)} expressions, completed in {result.timings['head']:.2f} s{tex} -> {args.head}")
    return 0


def _check_quality(args, result) -> None:
    """A poor fit: one warning line on stderr, or with ``--strict`` an error (nothing is written)."""
    from ..fitting.quality import summary_line
    quality = result.quality or {}
    if quality.get("verdict") != "poor":
        return
    if args.strict:
        raise ShapespaceError(f"{args.scan}: {summary_line(quality)} (--strict: nothing written)")
    print(f"shapespace: warning: {args.scan}: {summary_line(quality)}", file=sys.stderr)


def _fmt(path) -> str:
    """The name of the mesh format that ``path``'s suffix names (checked by :func:`fit_outputs`)."""
    from ..io.formats import find
    return find(path, "write-mesh").name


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
                   help="PCA: Gauss-Newton iterations, 0 = off (L-BFGS-B alone: the paper's fit)")
    f.add_argument("--max-evals", type=int, default=None,
                   help="PCA: L-BFGS-B energy evaluations (default: 1000 with --gauss-newton 0, "
                        "else none after the Gauss-Newton stage)")
    f.add_argument("--detail", action=argparse.BooleanOptionalAction, default=True,
                   help="the detail stage after the model fit: a small, smooth displacement along the "
                        "normal where the scan is close and normal-compatible (--no-detail: the "
                        "paper's plain model fit)")
    f.add_argument("--start", choices=("global", "mean"), default="global",
                   help="wavelet: start from a fit of the model's global part and stay near it where the "
                        "scan says nothing (default), or from the mean (the paper's fit)")
    f.add_argument("--coords", choices=("scan", "model"), default="scan",
                   help="output coordinates: the scan's own frame and units, or the model frame (mm)")
    f.add_argument("--seed", type=int, default=0, help="seed of the surface sampling and RANSAC")
    f.add_argument("--no-texture", action="store_true",
                   help="head: do not bake the scan's colours (vertex colours or texture) onto the head's UVs")
    f.add_argument("--texture-size", type=int, default=2048, help="head: width and height of each baked texture")
    f.add_argument("--arkit", action="store_true",
                   help="head expressions under ARKit's blendshape names (browInnerUp and cheekPuff "
                        "merged, ICT's extras left out: 51 of ARKit's 52, ICT has no tongueOut)")
    f.add_argument("--strict", action="store_true",
                   help="a poor fit (see the report's quality block) is an error: exit status 1, "
                        "nothing written")


def resolve_align(args) -> str:
    """``--align`` with its default: landmarks when a landmark file is given, else auto."""
    return args.align or ("landmarks" if getattr(args, "landmarks", None) else "auto")


def add_commands(sub) -> None:
    f = add_parser(sub, "fit", "fit a model to a scan",
                   "shapespace fit ict_pca.npz ../shared/data/scans/fran/fran_cut.vtk -o fran_fit.ply "
                   "--report fran_fit.json")
    f.add_argument("model", help="model file (.npz) or stored model name (shapespace models list)")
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
    f.add_argument("--head", help="the fit completed to the model's whole head (models trained from "
                   "an ICT-FaceKit head source): .glb (UVs, materials, the expressions as morph "
                   "targets), .obj (+ .mtl: quads, UVs, material groups) or .ply (triangles with MeshLab's "
                   "per-corner UVs)")
    f.set_defaults(func=cmd_fit)
