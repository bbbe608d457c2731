"""``shapespace train``, ``info``, ``sample``, ``export``, ``stats`` and ``demo``."""
from __future__ import annotations

import json
import time
from pathlib import Path

from ..errors import ShapespaceError
from ..models import KINDS
from .common import add_parser, out_path


def _parse_base(text: str):
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ShapespaceError(f"--base must look like 5x7, got {text!r}") from None
    if w < 2 or h < 2:
        raise ShapespaceError(f"--base needs at least 2x2 coarse points, got {text!r}")
    return w, h


def _train_model(args):
    from ..data import load_training_set
    ts = load_training_set(args.source, samples=args.samples, seed=args.seed)
    if args.kind == "pca":
        from ..models.pca import PCAModel
        if args.components is not None and args.variance is not None:
            raise ShapespaceError("give --components or --variance, not both")
        nc = args.variance if args.variance is not None else (args.components or 30)
        if args.variance is None:
            nc = min(int(nc), ts.n_shapes - 1)
        return PCAModel(n_components=nc, scale=not args.no_scale).fit(ts), ts
    from ..models.wavelet import WaveletModel
    return WaveletModel(base=_parse_base(args.base), levels=args.levels,
                        scale=not args.no_scale).fit(ts), ts


# -------------------------------------------------------------- commands
def cmd_train(args) -> int:
    from ..io.modelfile import save_model
    out = out_path(args.output)
    t0 = time.perf_counter()
    model, ts = _train_model(args)
    seconds = time.perf_counter() - t0
    save_model(model, out)
    print(f"trained {model.kind} model on {ts.n_shapes} shapes ({ts.source}) in {seconds:.2f} s: "
          f"{model.n_vertices} vertices, {model.n_params} parameters -> {out}")
    return 0


def cmd_info(args) -> int:
    from ..store import load_model
    model = load_model(args.model)
    info = model.summary()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{args.model}: {info['kind']} model")
    print(f"  vertices     {info['vertices']} ({info['triangles']} triangles), units {info['units']}")
    print(f"  parameters   {info['parameters']}")
    if "compactness" in info:
        print(f"  compactness  C({info['components']}) = {100 * info['compactness']:.2f} %")
    for key in ("grid", "base", "levels", "template_vertices"):
        if key in info:
            print(f"  {key:<12} {info[key]}")
    lms = info["landmarks"]
    if args.landmarks:
        print(f"  landmarks    {len(lms)} (name: model vertex index)")
        for name in lms:
            print(f"    {name:<18} {model.landmarks_[name]}")
    else:
        print(f"  landmarks    {len(lms)}: {', '.join(lms[:12])}{' ...' if len(lms) > 12 else ''}"
              f"{'  (all: --landmarks)' if len(lms) > 12 else ''}")
    tr = info["training"]
    if tr.get("imported"):
        _print_imported(model, tr)
    else:
        print(f"  trained on   {tr.get('n_shapes')} shapes from {tr.get('source')}")
    head = info.get("head")
    if head:
        print(f"  head         {head['vertices']} vertices ({head['quads']} quads of {head['polygons']} polygons), "
              f"{len(head['materials'])} materials, {len(head['parts'])} parts, {head['expressions']} expressions, "
              f"{head['identity_modes']} identity modes (--head on fit)")
    elif tr.get("imported"):
        print("  head         none (an imported model has no ICT head: --head needs a model trained from ICT-FaceKit)")
    else:
        print("  head         none (train from an ICT-FaceKit head source for whole heads)")
    return 0


def _print_imported(model, tr: dict) -> None:
    """What ``info`` says of a model from elsewhere: source format, units, parts, basis, colour model."""
    print(f"  imported     {tr.get('source_format')} from {tr.get('source_file')}")
    print(f"  file units   {tr.get('source_units')} ({tr.get('units_from')}), converted to mm")
    parts = tr.get("parts") or {}
    print(f"  parts        {', '.join(f'{k} {v}' for k, v in parts.items())}"
          + ("  (expression parameters follow the identity's)" if "expression" in parts else ""))
    if tr.get("orthonormal", True):
        print("  basis        orthonormal")
    else:
        print(f"  basis        not orthonormal (max |B^T B - I| = {tr.get('orthonormality_error', float('nan')):.3g}), "
              "kept as the file defines it: instance = mean + basis @ (sqrt(variance) * alpha)")
    if model.color_ is not None:
        print(f"  colour       per-vertex colour model, {len(model.color_['std'])} components "
              "(sample and export write its colours)")
    lms = tr.get("landmarks_from")
    if lms:
        print(f"  landmarks    from {lms['file']} (snapped to the mean, at most {lms['max_snap_mm']:.2f} mm away)")


def _vertex_colors(model, alpha=None):
    """An imported colour model's per-vertex colours as uint8 RGB (n, 3), or None."""
    rgb = model.colors(alpha) if hasattr(model, "colors") else None
    return None if rgb is None else (rgb * 255.0 + 0.5).astype("uint8")


def cmd_convert(args) -> int:
    from ..io.modelfile import save_model
    from ..store import load_model
    out = out_path(args.output)
    model = load_model(args.model)
    suffix = out.suffix.lower()
    if suffix in (".h5", ".hdf5"):
        from ..io.statismo import write_statismo
        write_statismo(out, model)
        what = "a statismo 0.9 file (Scalismo reads it)"
    elif suffix == ".npz":
        save_model(model, out)
        what = "a shapespace model"
    else:
        raise ShapespaceError(f"{out}: unknown model format {suffix or '(no suffix)'} (.h5 for statismo, "
                              ".npz for shapespace)")
    print(f"wrote {model.kind} model {args.model} ({model.n_vertices} vertices, {model.n_params} parameters) as "
          f"{what} -> {out}")
    return 0


def cmd_sample(args) -> int:
    import numpy as np
    from ..io.meshes import write_ply
    from ..store import load_model
    model = load_model(args.model)
    out = out_path(args.output)
    if args.sigma < 0:
        raise ShapespaceError(f"--sigma must be >= 0, got {args.sigma}")
    rng = np.random.default_rng(args.seed)
    shape = model.sample(rng, sigma=args.sigma)
    color = getattr(model, "color_", None)
    alpha = None if color is None else rng.standard_normal(len(color["std"])) * args.sigma
    write_ply(out, shape, model.faces_, colors=_vertex_colors(model, alpha))
    print(f"wrote a random face (seed {args.seed}, sigma {args.sigma}) -> {out}")
    return 0


def cmd_export(args) -> int:
    import numpy as np
    from ..io.meshes import write_ply
    from ..store import load_model
    model = load_model(args.model)
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    write_ply(folder / "mean.ply", model.mean_, model.faces_, colors=_vertex_colors(model))
    written = ["mean.ply"]
    if args.component is not None:
        i = args.component
        if not 0 <= i < model.n_params:
            raise ShapespaceError(f"--component must be in 0..{model.n_params - 1}, got {i}")
        for sign, tag in ((1, "plus"), (-1, "minus")):
            params = np.zeros(model.n_params)
            params[i] = sign * args.k * model.std_[i]
            name = f"component{i}_{tag}{args.k:g}sigma.ply"
            write_ply(folder / name, model.reconstruct(params), model.faces_, colors=_vertex_colors(model))
            written.append(name)
    print(f"wrote {', '.join(written)} -> {folder}")
    return 0


def _stats_model(source):
    """The model file ``source`` names (a model path, store name, statismo / FLAME file), or None for a
    training source."""
    from ..io.modelfile import describe_model
    from ..store import resolve_model
    try:
        path = resolve_model(source)
        facts = describe_model(path, verify=False)
    except ShapespaceError:
        return None
    return path if facts["kind"] == "pca" else None


def cmd_stats_model(args, path) -> int:
    """``stats`` of a global model file (e.g. an imported one): its compactness, from its variances."""
    from ..store import load_model
    if args.figure:
        raise ShapespaceError(f"--figure: a model file has no training shapes for generalization and specificity "
                              f"({args.source}); give a training source, or leave --figure out for compactness")
    model = load_model(path)
    comp = model.compactness()
    ds = sorted({d for d in (1, 2, 3, 5, 10, 20, 30, 50, 100, 200, 300, len(comp)) if 1 <= d <= len(comp)})
    for d in ds:
        print(f"d={d:3d}  compactness {100 * comp[d - 1]:6.2f} %")
    print("(a model file: generalization and specificity need its training shapes)")
    if args.json:
        Path(args.json).write_text(json.dumps({"compactness": {"d": ds, "mean": [float(comp[d - 1]) for d in ds]},
                                               "model": str(path)}, indent=2))
    return 0


def cmd_stats(args) -> int:
    model_path = _stats_model(args.source)
    if model_path is not None:
        return cmd_stats_model(args, model_path)
    if args.kind == "wavelet":
        return cmd_stats_wavelet(args)
    from ..data import load_training_set
    from ..evaluate import measures
    from ..models.pca import PCAModel
    ts = load_training_set(args.source, samples=args.samples, seed=args.seed)
    model = PCAModel(n_components=None, scale=not args.no_scale).fit(ts)
    comp = measures.compactness(model)
    t = ts.n_shapes
    ds = sorted({d for d in (1, 2, 3, 5, 10, 15, 20, 30, 40, 50, 70, 90, t - 2) if 1 <= d <= t - 2})
    gen = measures.generalization(ts, ds=ds, scale=not args.no_scale)
    spec = measures.specificity(model, model.procrustes_.aligned, ds=ds, n_samples=args.n_samples,
                                seed=args.seed)
    result = {"compactness": comp.to_dict(), "generalization": gen.to_dict(),
              "specificity": spec.to_dict(), "n_shapes": t, "source": ts.source}
    for d in ds:
        c = comp.mean[d - 1]
        g, gs = gen.at(d)
        s, ss = spec.at(d)
        print(f"d={d:3d}  compactness {100 * c:6.2f} %  generalization {g:.3f} +/- {gs:.3f} mm"
              f"  specificity {s:.3f} +/- {ss:.3f} mm")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    if args.figure:
        measures.figure_model_statistics(comp, gen, spec, args.figure, title=ts.source)
        print(f"figure -> {args.figure}")
    return 0


def cmd_stats_wavelet(args) -> int:
    from ..data import load_training_set
    from ..evaluate import wavelet_stats as ws
    from ..models.wavelet import WaveletModel
    ts = load_training_set(args.source, samples=args.samples, seed=args.seed)
    model = WaveletModel(base=_parse_base(args.base), levels=args.levels, scale=not args.no_scale).fit(ts)
    comp = ws.compactness_by_level(model, ts)
    gen = ws.generalization_by_level(model, ts)
    spec = ws.wavelet_specificity(model, ts, n_samples=args.n_samples, seed=args.seed)
    for lv in range(len(comp.d)):
        print(f"levels 0..{comp.d[lv]}  compactness {100 * comp.mean[lv]:6.2f} %  generalization "
              f"{gen.mean[lv]:.3f} +/- {gen.std[lv]:.3f} mm")
    s, ss = float(spec.mean[0]), float(spec.std[0])
    print(f"specificity (all levels, {args.n_samples} samples) {s:.3f} +/- {ss:.3f} mm")
    if args.json:
        Path(args.json).write_text(json.dumps({"compactness_by_level": comp.to_dict(),
                                               "generalization_by_level": gen.to_dict(),
                                               "specificity": spec.to_dict()}, indent=2))
    if args.figure:
        ws.figure_variability(model, args.figure, ply_prefix=args.ply_prefix)
        print(f"per-level variability figure -> {args.figure}")
    return 0


def cmd_demo(args) -> int:
    from ..demo import run_demo
    run_demo(Path(args.out), verbose=True)
    return 0


def add_commands(sub) -> None:
    """Register the model commands."""
    t = add_parser(sub, "train", "train a model from registered meshes",
                   "shapespace train ../shared/data/ict-facekit/ict_narrow_face_mm.npz -o ict_pca.npz")
    t.add_argument("source", help="mesh folder, ICT-FaceKit folder or npz, or synthetic:N")
    t.add_argument("-o", "--output", required=True, help="model file (.npz)")
    t.add_argument("--kind", choices=KINDS, default="pca",
                   help="global PCA or local wavelet-PCA model")
    t.add_argument("--components", type=int, help="PCA: number of components (default: 30)")
    t.add_argument("--variance", type=float, help="PCA: fraction of variance to keep, e.g. 0.98")
    t.add_argument("--base", default="5x7", help="wavelet: base grid WxH")
    t.add_argument("--levels", type=int, default=6, help="wavelet: levels")
    t.add_argument("--no-scale", action="store_true", help="keep scale in the Procrustes alignment")
    t.add_argument("--samples", type=int, default=100, help="ICT: identities to draw")
    t.add_argument("--seed", type=int, default=0, help="seed for sampled sources")
    t.set_defaults(func=cmd_train)

    i = add_parser(sub, "info", "describe a model file", "shapespace info ict_pca.npz --landmarks")
    i.add_argument("model", help="model file (.npz; statismo .h5 or FLAME .npz too) or store name")
    i.add_argument("--json", action="store_true", help="print JSON")
    i.add_argument("--landmarks", action="store_true", help="list every landmark with its vertex")
    i.set_defaults(func=cmd_info)

    s = add_parser(sub, "sample", "write a random face of a model as a mesh",
                   "shapespace sample ict_pca.npz -o face.ply --seed 3")
    s.add_argument("model", help="model file (.npz)")
    s.add_argument("-o", "--output", required=True, help="mesh file (.ply, .obj, .off or .stl)")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--sigma", type=float, default=1.0,
                   help="scale of the standard deviations (0 gives the mean face)")
    s.set_defaults(func=cmd_sample)

    e = add_parser(sub, "export", "write the mean (and mean +/- k sigma of a component) as PLY",
                   "shapespace export ict_pca.npz --out modes --component 0 -k 3")
    e.add_argument("model", help="model file (.npz)")
    e.add_argument("--out", required=True, help="output folder")
    e.add_argument("--component", type=int, help="component index")
    e.add_argument("-k", type=float, default=3.0, help="multiples of sigma")
    e.set_defaults(func=cmd_export)

    st = add_parser(sub, "stats", "compactness, generalization, specificity (Sec. 3.1)",
                    "shapespace stats synthetic:40 --figure fig8.png")
    st.add_argument("source", help="training source, as for train (or a global model file or store name, "
                    "e.g. an imported one: its compactness)")
    st.add_argument("--kind", choices=KINDS, default="pca", help="model kind")
    st.add_argument("--base", default="5x7", help="wavelet: base grid WxH")
    st.add_argument("--levels", type=int, default=6, help="wavelet: levels")
    st.add_argument("--ply-prefix", help="wavelet: also write per-level variability PLYs with this prefix")
    st.add_argument("--samples", type=int, default=100, help="ICT: identities to draw")
    st.add_argument("--seed", type=int, default=0, help="seed for sampled sources and specificity")
    st.add_argument("--no-scale", action="store_true", help="keep scale in the Procrustes alignment")
    st.add_argument("--n-samples", type=int, default=1000, help="random samples for specificity")
    st.add_argument("--figure", help="PNG: like the paper's Figure 8 (pca) or Figure 3 (wavelet)")
    st.add_argument("--json", help="write the curves as JSON")
    st.set_defaults(func=cmd_stats)

    c = add_parser(sub, "convert", "write a model in another format: statismo 0.9 HDF5 (.h5, Scalismo reads it) or "
                   "shapespace (.npz); a statismo / BFM / FLAME file converts to .npz", "shapespace convert ict-global "
                   "ict-global.h5")
    c.add_argument("model", help="model file (.npz, .h5, FLAME .npz) or store name")
    c.add_argument("output", help="the file to write: .h5 (statismo) or .npz (shapespace)")
    c.set_defaults(func=cmd_convert)

    d = add_parser(sub, "demo", "train on synthetic faces, fit a noisy occluded scan, write results",
                   "shapespace demo --out demo")
    d.add_argument("--out", default="shapespace-demo", help="output folder")
    d.set_defaults(func=cmd_demo)
