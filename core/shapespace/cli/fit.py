"""``shapespace fit``: one scan, one model, the outputs written together."""
from __future__ import annotations

import sys

from ..errors import ShapespaceError
from ..progress import ProgressBar
from .common import Deferred, add_parser, refuse_overwriting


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


def default_output(scan) -> str:
    """``-o``'s default: ``<scan stem>_fit.ply`` beside the scan."""
    from pathlib import Path
    scan = Path(scan)
    return str(scan.with_name(f"{scan.stem}_fit.ply"))


def output_labels(args, textured=()) -> list:
    """Every file the fit command writes, as (flag, path): the mesh, report, parameters, template mesh, head files."""
    out = [("-o", args.output), ("--report", args.report), ("--params", args.params),
           ("--template-output", args.template_output)]
    if getattr(args, "head", None):
        out += [("--head", p) for p in head_files(args.head, textured)]
    return out


def fit_inputs(args, model_path) -> list:
    """Every file the fit command reads, as (what, path): the scan, the files it names (an OBJ's MTL and
    textures, a PLY's texture), the landmark files and the model file."""
    out = [("the scan", args.scan)]
    out += [("a file the scan names", p) for p in scan_companions(args.scan)]
    out += [("the landmarks", args.landmarks), ("the evaluation landmarks", args.eval_landmarks),
            ("the model", model_path)]
    return out


def check_no_overwrite(args, model_path) -> None:
    """Refuse, before any work, an output of ``fit`` that is the same file as an input or another output.

    The head's texture PNGs are checked as if the scan had colours (what
    could be written).

    Raises
    ------
    ShapespaceError
        One line naming the output, the input and its path (nothing is read or written).
    """
    textured = ()
    if getattr(args, "head", None) and args.texture:
        from ..head.texture import SKIN_MATERIALS
        textured = SKIN_MATERIALS
    refuse_overwriting(output_labels(args, textured), fit_inputs(args, model_path))


def scan_companions(scan) -> list:
    """The files a scan file names that a reader also opens: an OBJ's MTL files and their texture
    maps, a PLY's ``comment TextureFile``, a glTF's buffers and images (paths beside the scan).

    A file that cannot be read names none (its reader reports it later).
    """
    import re
    from pathlib import Path
    p = Path(scan)
    folder, suffix = p.parent, p.suffix.lower()
    names = []
    try:
        if suffix == ".obj":
            for mtl in _obj_mtllibs(p):
                names.append(mtl)
                names += _mtl_maps(folder / mtl)
        elif suffix == ".ply":
            with open(p, "rb") as fh:
                header = fh.read(1 << 16).split(b"end_header", 1)[0].decode("latin-1")
            names += re.findall(r"(?m)^comment\s+TextureFile\s+(.+?)\s*$", header)
        elif suffix == ".gltf":
            import json
            if p.stat().st_size <= 64 << 20:
                doc = json.loads(p.read_text(encoding="utf-8", errors="replace"))
                names += [item["uri"] for key in ("buffers", "images") for item in doc.get(key) or []
                          if isinstance(item, dict) and isinstance(item.get("uri"), str)
                          and not item["uri"].startswith("data:")]
    except (OSError, ValueError, AttributeError):
        pass
    out = []
    for name in names:
        for cand in (folder / name, folder / Path(name.replace("\\", "/")).name):
            if cand not in out:
                out.append(cand)
    return out


def _obj_mtllibs(path) -> list:
    """The ``mtllib`` names of an OBJ (read in blocks; a name may hold spaces, so each word is one too)."""
    import re
    pattern = re.compile(rb"(?m)^[ \t]*mtllib[ \t]+([^\r\n]+)")
    names, tail = [], b""
    with open(path, "rb") as fh:
        while True:
            block = fh.read(1 << 24)
            data = tail + block
            cut = data.rfind(b"\n") + 1 if block else len(data)
            for m in pattern.finditer(data, 0, cut):
                text = m.group(1).decode("utf-8", errors="replace").strip()
                names += [text] + [w for w in text.split() if w != text]
            tail = data[cut:]
            if not block:
                return names


def _mtl_maps(path) -> list:
    """The texture files an MTL names (``map_Kd``, ``bump``, ...: the last word of each such line)."""
    if not path.is_file() or path.stat().st_size > 16 << 20:
        return []
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        words = line.split()
        if len(words) >= 2 and (words[0].lower().startswith("map_")
                                or words[0].lower() in ("bump", "disp", "decal", "norm", "refl")):
            out.append(words[-1])
    return out


def check_head_flags(args) -> None:
    """The head's options without ``--head``: an error (they would be ignored).

    Raises
    ------
    ShapespaceError
        A head option's value out of range, or ``--arkit``, ``--no-texture``
        or ``--texture-size`` given without ``--head``.
    """
    from ..options import HeadOptions
    HeadOptions.from_args(args).validate(shown=flag)        # a value out of range says so first
    if getattr(args, "head", None):
        return
    given = [opt.flag if opt.kind is not bool or getattr(args, opt.name) else "--no-" + opt.flag[2:]
             for opt in HeadOptions.options()
             if opt.cli and hasattr(args, opt.name) and getattr(args, opt.name) != opt.default_for("cli")]
    if given:
        raise ShapespaceError(f"{', '.join(given)} {'applies' if len(given) == 1 else 'apply'} to the "
                              "whole head only: add --head FILE, or leave "
                              f"{'it' if len(given) == 1 else 'them'} out")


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
    from ..store import load_model, resolve_model
    from ..fitting.api import fit
    check_head_flags(args)
    args.output = args.output or default_output(args.scan)      # checked below like a given -o
    model_path = resolve_model(args.model)
    check_no_overwrite(args, model_path)
    colours = scan_colours(args)
    textured = ()
    if colours is not None:             # the texture's code (scipy.ndimage) loads only for a head's bake
        from ..head.texture import SKIN_MATERIALS
        textured = SKIN_MATERIALS
    outputs = fit_outputs(args, textured=textured)
    model = load_model(model_path)
    # every input and output is checked before the fit; the outputs are written together
    options, head = fit_options(args, model)
    if options.align == "landmarks" and not args.landmarks:
        raise ShapespaceError("--align landmarks needs --landmarks FILE (or use --align auto)")
    if args.template_output and model.kind != "wavelet":
        raise ShapespaceError("--template-output applies to wavelet models only")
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


def landmarks_help() -> str:
    """The help of ``--landmarks``: the suffixes :func:`shapespace.io.landmarks.read_landmarks` reads."""
    from ..io.formats import or_list
    from ..io.landmarks import READ_SUFFIXES
    notes = {".txt": ".txt (x y z or name x y z per line)", ".pp": ".pp (MeshLab picked points)",
             ".ljson": ".ljson (menpo)", ".json": ".json (names and points)"}
    return "scan landmarks: " + or_list([notes.get(s, s) for s in READ_SUFFIXES])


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
    f.add_argument("-o", "--output",
                   help="fitted mesh: .ply (with per-vertex distance as quality and error colours), "
                        ".obj or .off (colours), .stl (default: <scan stem>_fit.ply beside the scan)")
    f.add_argument("--landmarks", help=Deferred(landmarks_help))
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
