"""``shapespace bench``: benchmarks as commands (timings, accuracy, occlusion, clean scans, the evaluation report).

The parsers; the handlers are in :mod:`~shapespace.cli.bench_commands`.
"""
from __future__ import annotations

from ..options import FitOptions
from .common import add_parser
from .bench_commands import (cmd_bench_accuracy, cmd_bench_clean, cmd_bench_expression, cmd_bench_fit,
                             cmd_bench_head, cmd_bench_occlusion, cmd_bench_report)

#: the fit's default hyper-box size (FitOptions), the benchmarks' default too
_BOX = FitOptions.get("box").default


def add_commands(sub) -> None:
    """Register ``shapespace bench`` and its benchmarks."""
    from ..evaluate.occlusions import OCCLUSIONS
    b = add_parser(sub, "bench", "benchmarks (timings and accuracy as commands)",
                   "shapespace bench fit ict_pca.npz ict_wavelet.npz --repeat 3")
    bsub = b.add_subparsers(dest="bench", required=True, metavar="BENCHMARK", parser_class=type(b))
    bf = add_parser(bsub, "fit", "time fits: stages, peak memory, ratios to one nearest-neighbour pass",
                    "shapespace bench fit ict_pca.npz ict_wavelet.npz --scan big_scan.ply --repeat 1")
    bf.add_argument("models", nargs="+", help="model files")
    bf.add_argument("--scan", help="scan file, aligned automatically (default: a noisy sample of each model)")
    bf.add_argument("--points", type=int, default=35000, help="scan points")
    bf.add_argument("--repeat", type=int, default=3, help="fits per model (the median is reported)")
    bf.add_argument("--seed", type=int, default=0, help="seed of the synthetic scan and sampling")
    bf.add_argument("--units", choices=("mm", "cm", "m"), help="units of --scan (default: inferred)")
    bf.add_argument("--no-reduce", action="store_true", help="fit every point of a dense scan "
                    "(default: reduce it to the density the fit can use; see docs/method.md, Big scans)")
    bf.add_argument("--head", action="store_true", help="also complete the head and bake the texture (a model "
                    "with a head; default scan: a synthetic face with a two-photograph texture atlas)")
    bf.add_argument("--texture-size", type=int, default=2048, help="with --head: texture width and height, texels")
    _add_fit_bench_options(bf)
    bf.set_defaults(func=cmd_bench_fit)
    ba = add_parser(bsub, "accuracy", "held-out ICT face (v2v) and a real scan (surface distance)", "shapespace bench accuracy ict_pca.npz --ict ../shared/data/ict-facekit/ict_narrow_face_mm.npz")
    ba.add_argument("models", nargs="+", help="model files")
    ba.add_argument("--ict", help="ICT npz: fit a face sampled from it (seed --seed)")
    ba.add_argument("--scan", help="a real scan (surface distance; landmarks error after auto alignment)")
    ba.add_argument("--landmarks", help="the scan's landmarks")
    ba.add_argument("--model-landmarks", help="model landmark names of the scan landmarks")
    ba.add_argument("--points", type=int, default=35000, help="points of the ICT scan")
    ba.add_argument("--noise", type=float, default=0.3, help="noise added to the ICT face, mm")
    ba.add_argument("--seed", type=int, default=12345, help="seed of the held-out identity")
    _add_fit_bench_options(ba)
    ba.set_defaults(func=cmd_bench_accuracy)
    bo = add_parser(bsub, "occlusion", "held-out ICT faces under synthesised occlusions (Sec. 5.4)", "shapespace bench occlusion ict_pca.npz --ict ../shared/data/ict-facekit/ict_narrow_face_mm.npz --faces 3")
    bo.add_argument("models", nargs="+", help="model files (trained on other ICT identities)")
    bo.add_argument("--ict", required=True, help="ICT npz to draw held-out faces from")
    bo.add_argument("--faces", type=int, default=3, help="held-out faces")
    bo.add_argument("--conditions", default=",".join(OCCLUSIONS),
                    help=f"comma-separated, of {', '.join(OCCLUSIONS)}")
    bo.add_argument("--points", type=int, default=35000, help="points per scan")
    bo.add_argument("--noise", type=float, default=0.3, help="noise, mm")
    bo.add_argument("--seed", type=int, default=2024, help="seed of the faces and occlusions")
    bo.add_argument("--figure", help="PNG of cumulative error curves")
    _add_fit_bench_options(bo)
    bo.set_defaults(func=cmd_bench_occlusion)
    bc = add_parser(bsub, "clean", "both models and non-rigid ICP (no prior) on clean scans: DemoFace, "
                    "DemoFace at 4 mm, a FaceXModel head; median and p90 on the template, time in NN passes",
                    "shapespace bench clean ict_pca.npz ict_wavelet.npz --json clean.json")
    bc.add_argument("models", nargs="+", help="model files (one global and/or one wavelet, ICT topology)")
    bc.add_argument("--data-dir", help="shared data folder (default ../shared/data when present)")
    bc.add_argument("--spacing", type=float, default=4.0, help="point spacing of the subsampled clouds, mm")
    bc.add_argument("--box", default=f"{_BOX:g}", help="comma-separated hyper-box sizes c (Eq. 14) to fit the "
                    "models with, one row each (the paper's c = 1; e.g. 1,3)")
    bc.add_argument("--no-nricp", action="store_true", help="skip trimesh's nricp_amberg")
    bc.add_argument("--nricp-iter", type=int, help="cap on the iterations of each of nricp's 4 stages (None: trimesh's 10)")
    bc.add_argument("--repeat", type=int, default=3, help="fits per shape-model row; seconds and passes are "
                    "medians over them (errors: the fits are deterministic)")
    _add_fit_bench_options(bc, box=False)
    bc.set_defaults(func=cmd_bench_clean)
    bh = add_parser(bsub, "head", "whole-head completion on held-out ICT identities: face-only and "
                    "whole-head scans, errors on a head part against the generic head, seam, time",
                    "shapespace bench head ict_pca.npz ict_wavelet.npz --faces 3")
    bh.add_argument("models", nargs="+", help="model files with a head (trained from an ICT head source)")
    bh.add_argument("--faces", type=int, default=3, help="held-out identities (the rows after the training ones)")
    bh.add_argument("--part", default="head_and_neck", help="head part the errors are measured on")
    bh.add_argument("--noise", type=float, default=0.1, help="scan noise, mm")
    bh.add_argument("--max-level", type=int, help="wavelet: finest level fitted (default: all)")
    bh.add_argument("--box", type=float, default=_BOX, help="hyper-box prior of the face fits, multiples of sigma")
    bh.add_argument("--json", help="write every number as JSON")
    bh.set_defaults(func=cmd_bench_head)
    bx = add_parser(bsub, "expression", "expressive scans of held-out ICT identities (random sparse "
                    "expressions, closed eyes, neutral): weight errors, the neutral head, lip gap, fit vs none",
                    "shapespace bench expression ict_pca.npz ict_wavelet.npz --faces 3")
    bx.add_argument("models", nargs="+", help="model files with a head (trained from an ICT head source)")
    bx.add_argument("--faces", type=int, default=3, help="held-out identities (the rows after the training ones)")
    bx.add_argument("--noise", type=float, default=0.3, help="scan noise, mm")
    bx.add_argument("--max-level", type=int, help="wavelet: finest level fitted (default: all)")
    bx.add_argument("--identifiability", action="store_true",
                    help="print instead how much of each shape's motion the identity and the other shapes "
                    "cannot make (no fits)")
    bx.add_argument("--json", help="write every number as JSON")
    bx.set_defaults(func=cmd_bench_expression)
    _add_report(bsub)
    from .sequence import add_bench as _add_sequence_bench
    _add_sequence_bench(bsub)


def _add_report(bsub) -> None:
    """Register ``shapespace bench report`` under the ``bench`` subparsers."""
    r = add_parser(bsub, "report", "the paper's Section 5 as one report (measures, cross-validation, "
                   "initialization, occlusion, noisy scans, timing) beside a non-rigid ICP baseline",
                   "shapespace bench report --quick --out report_quick")
    r.add_argument("--out", required=True, help="output folder (report.md, report.json, PNG figures)")
    size = r.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="quick protocol (3 folds, fewer faces; minutes)")
    size.add_argument("--tiny", action="store_true", help="test-size protocol (2 folds, a few faces, "
                      "4 occlusions, coarse fits; for CI)")
    r.add_argument("--models", help="comma-separated model files (one global, one wavelet) instead of "
                   "training them on the training identities")
    r.add_argument("--scans", help="folder of your scans, with landmark files by stem "
                   "(<stem>.pp/.json/.csv/.txt or <stem>_landmarks.*)")
    r.add_argument("--model-landmarks", help="model landmark names of unnamed landmark files in --scans")
    r.add_argument("--train", help="training source: ICT npz or FaceXModel folder, or 'synthetic' "
                   "(default: ../shared ICT data when present, else synthetic)")
    r.add_argument("--data-dir", help="shared data folder with the real scans (default ../shared/data when present)")
    r.add_argument("--no-real-scans", action="store_true", help="skip the shared real scans")
    r.add_argument("--no-detail", dest="detail", action="store_false",
                   help="fit without the detail stage")
    r.add_argument("--start", choices=("global", "mean"), default="global",
                   help="wavelet: start from a fit of the model's global part (default) or from the mean")
    r.add_argument("--plain", action="store_true",
                   help="the paper's plain model fit: --no-detail --start mean")
    r.add_argument("--seed", type=int, default=0, help="seed of identities, folds and simulated scans")
    r.set_defaults(func=cmd_bench_report)


def _add_fit_bench_options(parser, box: bool = True) -> None:
    """Options every fitting benchmark takes: the wavelet fit's settings, the box and a JSON output."""
    if box:
        parser.add_argument("--box", type=float, default=_BOX, help="hyper-box size c of Eq. 14 (the paper's 1)")
    parser.add_argument("--samples", type=int, default=FitOptions.get("samples").default,
                        help="wavelet: values sampled per coefficient")
    parser.add_argument("--max-level", type=int, default=5, help="wavelet: finest level fitted")
    parser.add_argument("--json", help="write the rows as JSON")
    parser.add_argument("--no-detail", dest="detail", action="store_false",
                        help="fit without the detail stage")
    parser.add_argument("--start", choices=("global", "mean"), default="global",
                        help="wavelet: start from a fit of the model's global part and stay near it "
                             "(default), or from the mean (the paper's fit)")
    parser.add_argument("--plain", action="store_true",
                        help="the paper's plain model fit: --no-detail --start mean")
