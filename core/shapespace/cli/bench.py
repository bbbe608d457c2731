"""``shapespace bench``: benchmarks as commands (timings, accuracy, occlusion, clean scans, the evaluation report)."""
from __future__ import annotations

from .common import add_parser


def add_commands(sub) -> None:
    """Register ``shapespace bench`` and its benchmarks."""
    from ..bench import OCCLUSIONS, cmd_bench_accuracy, cmd_bench_clean, cmd_bench_fit, cmd_bench_occlusion
    b = add_parser(sub, "bench", "benchmarks (timings and accuracy as commands)",
                   "shapespace bench fit ict_pca.npz ict_wavelet.npz --repeat 3")
    bsub = b.add_subparsers(dest="bench", required=True, metavar="BENCHMARK", parser_class=type(b))
    bf = add_parser(bsub, "fit", "time fits; ratios to one nearest-neighbour pass", "shapespace bench fit ict_pca.npz ict_wavelet.npz --json bench.json")
    bf.add_argument("models", nargs="+", help="model files")
    bf.add_argument("--scan", help="scan file, aligned automatically (default: a noisy sample of each model)")
    bf.add_argument("--points", type=int, default=35000, help="scan points")
    bf.add_argument("--repeat", type=int, default=3, help="fits per model (the median is reported)")
    bf.add_argument("--seed", type=int, default=0, help="seed of the synthetic scan and sampling")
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
    bc.add_argument("--box", default="1", help="comma-separated hyper-box sizes c (Eq. 14) to fit the "
                    "models with, one row each (the paper's c = 1; e.g. 1,3)")
    bc.add_argument("--no-nricp", action="store_true", help="skip trimesh's nricp_amberg")
    bc.add_argument("--nricp-iter", type=int, help="cap on the iterations of each of nricp's 4 stages (None: trimesh's 10)")
    _add_fit_bench_options(bc, box=False)
    bc.set_defaults(func=cmd_bench_clean)
    _add_report(bsub)


def _add_report(bsub) -> None:
    """Register ``shapespace bench report`` under the ``bench`` subparsers."""
    from ..evaluate.report import cmd_bench_report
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
                   help="fit without the detail stage (the paper's plain model fit)")
    r.add_argument("--seed", type=int, default=0, help="seed of identities, folds and simulated scans")
    r.set_defaults(func=cmd_bench_report)


def _add_fit_bench_options(parser, box: bool = True) -> None:
    """Options every fitting benchmark takes: the wavelet fit's settings, the box and a JSON output."""
    if box:
        parser.add_argument("--box", type=float, default=1.0, help="hyper-box size c of Eq. 14 (the paper's 1)")
    parser.add_argument("--samples", type=int, default=50, help="wavelet: values sampled per coefficient")
    parser.add_argument("--max-level", type=int, default=5, help="wavelet: finest level fitted")
    parser.add_argument("--json", help="write the rows as JSON")
    parser.add_argument("--no-detail", dest="detail", action="store_false",
                        help="fit without the detail stage (the paper's plain model fit)")
