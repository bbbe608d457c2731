"""``shapespace fit``: one scan, one model, the outputs written together."""
from __future__ import annotations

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
    if not args.head or not args.texture:
        return None
    from ..io.scan_colours import read_scan_colours
    args.colour_warnings = []
    source = read_scan_colours(args.scan, warnings=args.colour_warnings)
    for line in args.colour_warnings:
        print(f"shapespace: warning: {line}", file=sys.stderr)
    return source


def fit_options(args, model):
    """The fit's and the head's options from the command line, each value checked once against ``model``.

    Returns
    -------
    (FitOptions, HeadOptions)
        ``align`` resolved (landmarks when ``--landmarks`` is given, else
        auto); ``head`` set when ``--head`` is. Errors name the flag
        (``--tau must be > 0 mm``).
    """
    from ..options import FitOptions, HeadOptions
    options = FitOptions.from_args(args)
    options = options.replace(align=options.resolved_align(bool(args.landmarks))).validate(model, shown=flag)
    head = HeadOptions.from_args(args, head=bool(args.head)).validate(model, shown=flag)
    return options, head


def flag(opt) -> str:
    """How a command-line error names an option: its flag (``--max-level``)."""
    return opt.flag


def cmd_fit(args) -> int:
    from ..store import load_model
    from ..fitting.api import fit
    from ..head.texture import SKIN_MATERIALS
    colours = scan_colours(args)
    outputs = fit_outputs(args, textured=SKIN_MATERIALS if colours is not None else ())
    model = load_model(args.model)
    # every input and output is checked before the fit; the outputs are written together
    options, head = fit_options(args, model)
    if options.align == "landmarks" and not args.landmarks:
        raise ShapespaceError("--align landmarks needs --landmarks FILE (or use --align auto)")
    if args.template_output and model.kind != "wavelet":
        raise ShapespaceError("--template-output applies to wavelet models only")
    if args.head:
        model.require_head()
    evaluation = _evaluation_landmarks(args) if args.eval_landmarks else None
    head = head.replace(texture=colours if colours is not None else False)
    bar = ProgressBar()
    try:
        result = fit(model, args.scan, landmarks=args.landmarks, progress=bar, **options.as_dict(),
                     **head.as_dict())
    finally:
        bar.close()
    if args.head and args.texture and colours is None:
        from ..fitting.head_stage import no_colour
        result.head.info["texture"] = no_colour(args.colour_warnings)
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
        tex = (f"; scan colours baked into {len(h.textures)} textures of {head.texture_size} px in "
               f"{result.timings['texture']:.2f} s" if h.textures else
               "; no texture (--no-texture)" if not args.texture else
               "; no texture: " + h.info["texture"].removeprefix("none: ").split(" (")[0])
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
    """The options a fit takes (shared by ``fit`` and ``batch``): FitOptions' and HeadOptions', then ours."""
    from ..options import FitOptions, HeadOptions, add_arguments
    add_arguments(f, FitOptions.options())
    add_arguments(f, HeadOptions.options(), prefix="head: ")
    f.add_argument("--coords", choices=("scan", "model"), default="scan",
                   help="output coordinates: the scan's own frame and units, or the model frame (mm)")
    f.add_argument("--strict", action="store_true",
                   help="a poor fit (see the report's quality block) is an error: exit status 1, "
                        "nothing written")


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
