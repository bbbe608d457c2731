"""``shapespace batch``: fit a model to many scans (a thin layer over :func:`shapespace.batch.fit_many`)."""
from __future__ import annotations

import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

from ..errors import ShapespaceError, one_line
from ..io.formats import formats
from .common import add_parser, same_file
from .fit import add_fit_options, check_head_flags, flag

EXAMPLE = ("shapespace batch ict_pca.npz scans/ '../more/*.obj' --out fits --workers 2 --resume\n"
           "  shapespace batch ict_pca.npz /shared/scans --out /shared/fits --scheduler tcp://HOST:8786")


def add_commands(sub) -> None:
    """Register ``shapespace batch``."""
    b = add_parser(sub, "batch", "fit a model to many scans (all cores, or a Dask cluster), resumable", EXAMPLE)
    b.add_argument("model", help="model file (.npz) or stored model name (shapespace models list)")
    b.add_argument("scans", nargs="+", metavar="SCAN",
                   help="scan files, folders (their scan files) and quoted glob patterns")
    b.add_argument("--out", required=True, help="output folder: <stem>.ply, <stem>.json, summary.csv/.json")
    b.add_argument("--landmarks-dir", help="folder of landmark files <stem>.pp/.json/.csv/.txt, looked in "
                   "before the scan's own folder")
    add_fit_options(b)               # the options of shapespace fit
    b.add_argument("--params", action="store_true", help="also write <stem>.npz (parameters, transform)")
    b.add_argument("--template", action="store_true",
                   help="wavelet: also write <stem>_template.ply (the fit on the original template)")
    heads = [f.name for f in formats("write-head")]
    b.add_argument("--head", choices=heads,
                   help=f"also write <stem>_head.{'/.'.join(heads)}: the fit completed to the model's whole head "
                        "(see shapespace fit --head)")
    b.add_argument("--workers", type=int, default=None,
                   help="worker processes; 0 = fit in this process (default: one per core)")
    b.add_argument("--threads-per-worker", type=int, default=1,
                   help="BLAS / OpenMP / KD-tree threads per worker process")
    b.add_argument("--scheduler", help="run on Dask: 'local' (a LocalCluster of --workers processes) or "
                   "a scheduler address tcp://HOST:PORT (the workers read the scans: give paths they share)")
    b.add_argument("--resume", action="store_true",
                   help="skip scans whose outputs are complete and made from the same scan, landmarks, "
                        "model and settings")
    b.set_defaults(func=cmd_batch)


# ------------------------------------------------------------------ helpers
def _fit_options(args, model) -> dict:
    """The fit's options of the command line (and the head's with ``--head``), checked once against ``model``.

    Errors name the flag, once before any scan (fit() would report them for
    every scan). ``align`` stays None when not given: each scan's own
    landmarks decide.
    """
    from ..options import FitOptions, HeadOptions
    options = FitOptions.from_args(args).validate(model, shown=flag)
    out = {opt.name: getattr(options, opt.name) for opt in FitOptions.options() if opt.cli}
    if args.head:
        head = HeadOptions.from_args(args, head=True).validate(model, shown=flag)
        out.update({opt.name: getattr(head, opt.name) for opt in HeadOptions.options()
                    if opt.cli or opt.name == "head"})
    return out


def _check_options(args, model) -> None:
    """The batch's own settings: errors once, before any scan."""
    if args.workers is not None and args.workers < 0:
        raise ShapespaceError(f"--workers must be >= 0, got {args.workers}")
    if args.threads_per_worker < 1:
        raise ShapespaceError(f"--threads-per-worker must be >= 1, got {args.threads_per_worker}")
    if args.scheduler is not None:
        if args.workers == 0:
            raise ShapespaceError("--workers 0 (this process) and --scheduler exclude each other")
        if args.scheduler != "local" and "://" not in args.scheduler:
            raise ShapespaceError(f"--scheduler must be 'local' or an address like tcp://HOST:8786, "
                                  f"got {args.scheduler!r}")
        from ..batch._dask import import_distributed
        import_distributed()
    if model.kind != "wavelet" and args.template:
        raise ShapespaceError("--template applies to wavelet models only")
    if args.landmarks_dir is not None and not Path(args.landmarks_dir).is_dir():
        raise ShapespaceError(f"{args.landmarks_dir}: --landmarks-dir is not a folder")


def _check_model_kept(args, scans, out) -> None:
    """Refuse, before any work, a scan's output that is the model file (``--params`` of a scan named like it)."""
    model = Path(args.model)
    if not same_file(model.parent, out):
        return                      # every output is in ``out``
    for scan in scans:
        for name in _output_names(scan.stem, args).values():
            if same_file(out / name, model):
                raise ShapespaceError(f"{out / name}: the output of {scan} would overwrite the model "
                                      f"({model}); choose another --out folder")


def _output_names(stem, args) -> dict:
    """The output file names of the scan ``stem`` (:func:`shapespace.batch.plan.output_names`)."""
    from ..batch.plan import output_names
    return output_names(stem, args.params, args.template, args.head)


def _out_dir(path) -> Path:
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ShapespaceError(f"{out}: --out must be a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise ShapespaceError(f"{out}: cannot write into this folder ({exc.strerror or one_line(exc)})") from None
    return out


class _Progress:
    """One tqdm bar over scans on a terminal; one line per scan otherwise."""

    def __init__(self, total: int, skipped: int):
        self.total, self.ok, self.failed, self.skipped = total, 0, 0, skipped
        self.tty = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
        self.bar = None
        if self.tty:
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=skipped, unit="scan", file=sys.stderr, dynamic_ncols=True,
                            desc="batch")
            self._postfix()

    def _postfix(self):
        left = self.total - self.skipped - self.ok - self.failed
        self.bar.set_postfix_str(f"done {self.skipped + self.ok}, failed {self.failed}, left {left}")

    def update(self, row: dict):
        if row["status"] == "ok":
            self.ok += 1
        else:
            self.failed += 1
        k = self.skipped + self.ok + self.failed
        if row["status"] == "ok":
            med = row.get("distance_median_mm")
            med = f"{med:.3f} mm" if med is not None else "none"
            line = f"[{k}/{self.total}] ok {row['scan']} ({row['seconds'] or 0:.1f} s, median distance {med})"
            if (row.get("quality") or "").startswith("poor"):
                line += f"; warning: {row['quality']}"
            if row.get("warning"):
                line += f"; warning: {row['warning']}"
        else:
            error = row["error"]
            line = f"[{k}/{self.total}] failed " + (error if error.startswith(row["scan"]) else
                                                    f"{row['scan']}: {error}")
        if self.bar is not None:
            if row["status"] != "ok" or "; warning: " in line:
                self.bar.write(f"shapespace: {line}", file=sys.stderr)
            self.bar.update(1)
            self._postfix()
        else:
            print(line, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _term_as_interrupt():
    """SIGTERM (a job scheduler's stop) ends the batch as Ctrl-C does: workers stopped, summary written.

    Returns the previous handler, or None when not in the main thread (where
    signal handlers cannot be set).
    """
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


# ------------------------------------------------------------------ command
def cmd_batch(args) -> int:
    from ..store import load_model
    from ..batch import plan
    from ..batch.run import default_workers, fit_many
    from ..store.catalog import resolve_model
    t0 = time.perf_counter()
    check_head_flags(args)
    args.model = str(resolve_model(args.model))       # a store name -> its file, for the workers and the stamp
    model = load_model(args.model)
    options = _fit_options(args, model)
    _check_options(args, model)
    scans = plan.find_scans(args.scans)
    out = _out_dir(args.out)
    landmarks = {str(s): plan.find_landmarks(s, args.landmarks_dir) for s in scans}
    plan.check_outputs(scans, out, landmarks.values(), args.params, args.template, args.head)
    _check_model_kept(args, scans, out)
    model_bytes = Path(args.model).read_bytes()
    model_stamp = {"path": str(Path(args.model).resolve()), "sha256": plan.sha256_bytes(model_bytes)}
    settings = dict(options, coords=args.coords, params=args.params, template=args.template,
                    **({"head_format": args.head} if args.head else {}))

    rows, provs, todo = {}, {}, []
    for i, scan in enumerate(scans):
        lm = landmarks[str(scan)]
        provs[i] = plan.provenance(scan, lm, model_stamp, settings)
        if args.resume:
            report, _why = plan.completed_report(out, scan.stem, provs[i], args.params, args.template,
                                                 args.head)
            if report is not None:
                rows[i] = plan.summary_row(scan, "skipped", report, landmarks=lm,
                                           mesh=plan.output_names(scan.stem)["mesh"])
                continue
        todo.append(i)

    workers = default_workers() if args.workers is None else args.workers
    workers = min(workers, len(todo)) if todo else 0
    client = cluster = None
    where = "this process" if workers == 0 else f"{workers} worker process{'es' if workers != 1 else ''}"
    if not todo:
        where = "nothing left to fit"
    if args.scheduler is not None and todo:
        from ..batch._dask import make_client
        client, cluster = make_client(args.scheduler, max(1, workers), args.threads_per_worker)
        where = f"Dask scheduler {client.scheduler.address}"
    progress = _Progress(len(scans), len(rows))
    t_fit = time.perf_counter()
    items = fit_many(args.model, [scans[i] for i in todo], landmarks={str(scans[i]): landmarks[str(scans[i])]
                                                                         for i in todo},
                     workers=workers, client=client, threads=args.threads_per_worker, **options)
    interrupted = False
    old_term = _term_as_interrupt()
    try:
        for item in items:
            i = todo[item.index]
            scan = scans[i]
            row = None
            if item.status == "ok" and args.strict and (item.result.quality or {}).get("verdict") == "poor":
                from ..fitting.quality import summary_line
                item.error = f"{summary_line(item.result.quality)} (--strict: nothing written)"
            elif item.status == "ok":
                try:
                    report = plan.write_outputs(out, scan.stem, item.result, provs[i], coords=args.coords,
                                                params=args.params, template=args.template,
                                                head=args.head)
                    row = plan.summary_row(scan, "ok", report, landmarks=item.landmarks,
                                           seconds=item.seconds, mesh=plan.output_names(scan.stem)["mesh"])
                except ShapespaceError as exc:
                    item.error = one_line(exc)
            if row is None:
                row = plan.summary_row(scan, "failed", error=item.error, landmarks=item.landmarks,
                                       seconds=item.seconds)
            rows[i] = row
            progress.update(row)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        items.close()
        progress.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        seconds = time.perf_counter() - t0
        fit_seconds = time.perf_counter() - t_fit
        ordered = [rows.get(i) or plan.summary_row(s, "not run", landmarks=landmarks[str(s)])
                   for i, s in enumerate(scans)]
        counts = {k: sum(r["status"] == k for r in ordered) for k in ("ok", "skipped", "failed", "not run")}
        fitted = counts["ok"]
        meta = {"model": model_stamp, "settings": settings, "ran_on": where, "counts": counts,
                "seconds": seconds, "fit_seconds": fit_seconds,
                "scans_per_minute": 60.0 * fitted / fit_seconds if fitted and fit_seconds > 0 else None,
                "interrupted": interrupted}
        csv_path, _ = plan.write_summary(out, ordered, meta)
    done = counts["ok"] + counts["skipped"]
    rate = f", {meta['scans_per_minute']:.1f} scans/min" if meta["scans_per_minute"] else ""
    earlier = f", {counts['skipped']} from an earlier run" if counts["skipped"] else ""
    print(f"batch: {done} of {len(scans)} scans succeeded ({counts['failed']} failed{earlier}) "
          f"in {seconds:.1f} s{' on ' if todo else ', '}{where}{rate} -> {csv_path}")
    return 0 if done == len(scans) else 1
