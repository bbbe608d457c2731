"""``shapespace models build | list | download``: the per-user model store (:mod:`shapespace.store`)."""
from __future__ import annotations

import time

from .common import _Parser, add_parser


def _size(n: int) -> str:
    return f"{n / 1e6:.1f} MB" if n >= 1e5 else f"{n / 1e3:.0f} kB"


def _build(source, out=None) -> int:
    from ..progress import ProgressBar
    from ..store import build_models, ict_source
    src = ict_source(source)
    bar = ProgressBar()
    t0 = time.perf_counter()
    try:
        paths = build_models(src, out=out, progress=bar)
    finally:
        bar.close()
    seconds = time.perf_counter() - t0
    for p in paths:
        print(f"built {p.stem} -> {p} ({_size(p.stat().st_size)})")
    print(f"built {len(paths)} models from {src} in {seconds:.1f} s")
    return 0


def cmd_build(args) -> int:
    return _build(args.source, args.out)


def cmd_list(args) -> int:
    from ..store import list_models, models_folder
    models = list_models()
    folder = models_folder()
    if not models:
        print(f"no models in {folder}: run 'shapespace models build --from SOURCE' or 'shapespace models download'")
        return 0
    rows = [(m.name, "BROKEN" if m.broken else m.kind + (" + head" if m.head else ""), _size(m.size),
             m.problem if m.broken else m.source, m.date) for m in models]
    head = ("name", "kind", "size", "source", "date")
    good = [r for r, m in zip(rows, models) if not m.broken]
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(3)]
    widths.append(max(len(r[3]) for r in good + [head]))      # a broken file's reason does not widen the table
    print(f"models in {folder}:")
    for r in [head] + rows:
        print("  " + "  ".join(c.ljust(w) for c, w in zip(r[:4], widths)) + "  " + r[4])
    broken = [m.name for m in models if m.broken]
    if broken:
        print(f"{len(broken)} broken ({', '.join(broken)}): rebuild with 'shapespace models build --from SOURCE' "
              "(the default models) or retrain with 'shapespace train'")
    return 0


def cmd_download(args) -> int:
    import sys
    from ..progress import ByteProgress
    from ..store import download as dl
    from ..store.build import DOWNLOADED
    from ..store.catalog import sources_folder
    folder = sources_folder() / DOWNLOADED
    n, total = len(dl.FILES), sum(size for _, size, _ in dl.FILES)
    print(f"downloading {n} ICT-FaceKit files ({_size(total)}, commit {dl.COMMIT[:8]}) from "
          f"{args.url or dl.DEFAULT_URL} into {folder}", flush=True)
    have, complete = dl.bytes_here(folder)
    if have:
        print(f"resuming: {_size(have)} of {_size(total)} already here ({complete} of {n} files complete; "
              "their SHA-256 is checked again)", flush=True)
    bar = ByteProgress(sys.stderr)
    t0 = time.perf_counter()
    try:
        folder = dl.download_source(args.url, dest=folder, progress=bar)
    finally:
        bar.close()
    print(f"downloaded and verified {n} ICT-FaceKit files ({_size(total)}, commit {dl.COMMIT[:8]}) -> {folder} "
          f"in {time.perf_counter() - t0:.1f} s")
    if args.no_build:
        return 0
    return _build(folder)


def cmd_import(args) -> int:
    from ..store.imports import import_model
    model, target = import_model(args.file, name=args.name, units=args.units, landmarks=args.landmarks)
    tr = model.training_
    lms = tr.get("landmarks_from")
    print(f"imported {tr['source_format']} {args.file} -> {target.stem} ({target}): {model.n_vertices} vertices, "
          f"{model.n_params} parameters ({', '.join(f'{k} {v}' for k, v in tr['parts'].items())}), "
          f"units {tr['source_units']} ({tr['units_from']}) -> mm, basis "
          f"{'orthonormal' if tr['orthonormal'] else 'not orthonormal (kept as the file defines it)'}, "
          f"{len(model.landmarks_)} landmarks"
          + (f" (snapped to the mean's vertices, at most {lms['max_snap_mm']:.2f} mm away)" if lms else ""))
    return 0


def add_commands(sub) -> None:
    """Register ``models`` and its subcommands."""
    m = add_parser(sub, "models", "manage the per-user model store (SHAPESPACE_HOME, else the user data folder)",
                   "shapespace models build --from ../shared/data/ict-facekit")
    msub = m.add_subparsers(dest="models_command", metavar="COMMAND", parser_class=_Parser, required=True)
    b = add_parser(msub, "build", "train the default models ict-global and ict-local (with the whole head) "
                   "into the store", "shapespace models build --from ICT-FaceKit/FaceXModel")
    b.add_argument("--from", dest="source", help="an ICT-FaceKit FaceXModel folder or clone, or ict_head_mm.npz "
                   "(default: what 'shapespace models download' fetched)")
    b.add_argument("--out", help="model folder (default: the store's models folder)")
    b.set_defaults(func=cmd_build)
    ls = add_parser(msub, "list", "show the stored models: name, kind, size, source, date", "shapespace models list")
    ls.set_defaults(func=cmd_list)
    d = add_parser(msub, "download", "fetch the ICT-FaceKit files the build needs (pinned commit, SHA-256 "
                   "checked, resumable), then build", "shapespace models download --url http://127.0.0.1:8000")
    d.add_argument("--url", help="base URL holding upstream's layout (default: upstream's raw files at the "
                   "pinned commit)")
    d.add_argument("--no-build", action="store_true", help="only download")
    d.set_defaults(func=cmd_download)
    im = add_parser(msub, "import", "add a model from elsewhere to the store, converted: a statismo / Scalismo / "
                    "Basel Face Model HDF5 file or a FLAME npz", "shapespace models import model2017-1_bfm_nomouth.h5 "
                    "--name bfm2017")
    im.add_argument("file", help="the model file (.h5 statismo / BFM, .npz FLAME; recognised by its content)")
    im.add_argument("--name", help="its store name (default: the file's stem)")
    im.add_argument("--units", choices=("mm", "m"), help="the file's length unit (default: inferred from the size: "
                    "a face or head about 0.2 across is in metres)")
    im.add_argument("--landmarks", help="landmarks to attach, in the file's units (Scalismo .json, .pp, .csv, ...): "
                    "each becomes the nearest vertex of the mean")
    im.set_defaults(func=cmd_import)
