"""Fit many scans: in this process, on local worker processes, or on a Dask cluster.

:func:`fit_many` yields one :class:`BatchItem` per scan as the fits
complete. A scan that cannot be fitted (unreadable, empty, degenerate,
failed alignment, or any other exception) gives an item with
``status == "failed"`` and a one-line ``error``; the other scans go on.
A landmark file found for a scan that cannot be used (unreadable, in a
labelling no model landmark matches, too few or degenerate points) does not
fail the scan unless ``align="landmarks"`` was asked for: the scan is aligned
automatically, with a one-line ``warning`` on its item (and in its report,
``settings.alignment.landmarks_unusable``).
"""
from __future__ import annotations

import collections
import os
import shutil
import signal
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from ..errors import ShapespaceError, one_line
from ..io.modelfile import save_model
from ..options import FitOptions, HeadOptions
from .plan import find_landmarks

#: keyword arguments of :func:`shapespace.fit` that a batch passes on: the fit's and the head's options
FIT_OPTIONS = FitOptions.names() + HeadOptions.names()
#: environment variables that cap numpy's BLAS / OpenMP threads in worker processes
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
#: a scan whose worker process dies this many times is recorded as failed
MAX_WORKER_DEATHS = 2


@dataclass
class Job:
    """One scan to fit (what travels to a worker)."""

    index: int
    scan: str
    landmarks: str | None


@dataclass
class BatchItem:
    """The outcome of one scan of a batch.

    Attributes
    ----------
    index : int
        Position of the scan in the input order.
    scan : str
        The scan file.
    landmarks : str or None
        The landmark file used (or found), if any.
    status : {"ok", "failed"}
    result : FitResult or None
        The fit, when ``status == "ok"``.
    error : str
        One line naming the problem, when ``status == "failed"``
        (``TypeName: message`` for errors that are not a ShapespaceError).
    warning : str
        One line, when the scan's landmark file could not be used and the
        scan was aligned automatically instead (else empty).
    seconds : float
        Wall time of the fit in its worker.
    worker : str
        Where it ran: ``"main"``, ``"pid N"`` or a Dask worker address.
    """

    index: int
    scan: str
    landmarks: str | None
    status: str
    result: object = None
    error: str = ""
    seconds: float = 0.0
    worker: str = "main"
    warning: str = ""


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# ------------------------------------------------------------- one scan
def _landmark_names_for(path, model, model_landmarks):
    """``model_landmarks`` applies to a landmark file whose points are unnamed (or not model names)."""
    if model_landmarks is None:
        return None
    from ..io.landmarks import read_landmarks
    names, _ = read_landmarks(path)
    if names is not None and all(n in model.landmarks_ for n in names):
        return None
    return list(model_landmarks)


def _usable_landmarks(path, model, model_landmarks):
    """The ``model_landmarks`` a fit with the landmark file ``path`` takes, after the checks the fit makes.

    Raises
    ------
    ShapespaceError
        The file cannot be read, or its points are no model landmarks, too
        few or degenerate (what the fit's landmark alignment would refuse).
    """
    from ..fitting.landmarks import scan_landmarks
    names = _landmark_names_for(path, model, model_landmarks)
    scan_landmarks(path, model, names, 1.0)        # the checks do not depend on the scan's units
    return names


def fit_job(model, job: Job, options: dict, worker: str = "main") -> BatchItem:
    """Fit one scan; every exception becomes a failed item (never raised).

    Without ``align`` in ``options``, a landmark file that cannot be used
    gives an automatic alignment and the item's ``warning``, not a failure.
    """
    from ..fitting.api import fit
    t0 = time.perf_counter()
    warning = ""
    try:
        opts = dict(options)
        asked = opts.pop("align", None)
        align = asked or ("landmarks" if job.landmarks else "auto")
        landmarks = None
        if align == "landmarks":
            if job.landmarks is None:
                raise ShapespaceError(
                    f"{job.scan}: no landmark file (looked for <stem>.pp, .json, .ljson, .csv, .txt and "
                    "<stem>_landmarks.* beside the scan and in --landmarks-dir); use --align auto")
            try:
                opts["model_landmarks"] = _usable_landmarks(job.landmarks, model, opts.get("model_landmarks"))
                landmarks = job.landmarks
            except ShapespaceError as exc:
                if asked:
                    raise
                warning = f"landmarks not used, aligned automatically: {one_line(exc)}"
                align = "auto"
        if align != "landmarks":
            opts.pop("model_landmarks", None)
        result = fit(model, job.scan, landmarks=landmarks, align=align, **opts)
        if warning:
            result.settings.setdefault("alignment", {})["landmarks_unusable"] = warning
        return BatchItem(job.index, job.scan, job.landmarks, "ok", result=result,
                         seconds=time.perf_counter() - t0, worker=worker, warning=warning)
    except ShapespaceError as exc:
        error = one_line(exc)
    except MemoryError:
        error = "MemoryError: out of memory while fitting this scan"
    except Exception as exc:          # one bad scan never stops the batch
        error = f"{type(exc).__name__}: {one_line(exc)}"
    return BatchItem(job.index, job.scan, job.landmarks, "failed", error=error,
                     seconds=time.perf_counter() - t0, worker=worker, warning=warning)


def _failed(job: Job, error: str, worker: str = "") -> BatchItem:
    return BatchItem(job.index, job.scan, job.landmarks, "failed", error=error, worker=worker)


# ------------------------------------------------------------- threads
@contextmanager
def thread_env(threads: int):
    """Set the BLAS / OpenMP thread variables for processes started inside (restored after)."""
    old = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update({k: str(int(threads)) for k in THREAD_ENV})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


_REAL_CPU_COUNT = os.cpu_count


def cap_process_threads(threads: int | None) -> None:
    """Make ``workers=-1`` KD-tree queries in this process use ``threads`` threads (None: restore).

    scipy's ``cKDTree.query(..., workers=-1)`` (used throughout the fitting
    core) starts ``os.cpu_count()`` threads per query; with one worker
    process per core that oversubscribes the machine, so worker processes
    report ``threads`` cores to it. Only ever called in worker processes.
    """
    if threads is None:
        os.cpu_count = _REAL_CPU_COUNT
    else:
        n = max(1, int(threads))
        os.cpu_count = lambda: n


# ------------------------------------------------------- local processes
_WORKER = {}


def _exit_with_parent(parent: int) -> None:
    """A worker whose batch process is gone (killed) exits instead of fitting on as an orphan."""
    import threading

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="shapespace-parent-watch", daemon=True).start()


def _pool_init(model_path: str, threads: int, started, parent: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # the main process handles Ctrl-C
    _exit_with_parent(parent)
    cap_process_threads(threads)
    _WORKER["started"] = started
    try:
        from ..store import load_model
        _WORKER["model"] = load_model(model_path)
    except Exception as exc:
        _WORKER["error"] = f"worker could not load the model: {one_line(exc)}"


def _pool_fit(job: Job, options: dict) -> BatchItem:
    _WORKER["started"].put(job.index)
    if "error" in _WORKER:
        return _failed(job, _WORKER["error"], f"pid {os.getpid()}")
    return fit_job(_WORKER["model"], job, options, worker=f"pid {os.getpid()}")


def _stop_pool(executor, terminate: bool) -> None:
    procs = list((getattr(executor, "_processes", None) or {}).values())
    executor.shutdown(wait=not terminate, cancel_futures=True)
    if terminate:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(5)


def _run_pool(model_path: str, jobs: list, options: dict, workers: int, threads: int):
    """Fit on ``workers`` spawned processes; a worker that dies costs its scan one retry."""
    import multiprocessing
    ctx = multiprocessing.get_context("spawn")
    pending = {job.index: job for job in jobs}
    deaths = collections.Counter()
    breaks = 0
    while pending:
        started_q = ctx.SimpleQueue()
        started = set()
        with thread_env(threads):
            # the spawned processes inherit the capped thread variables before they import numpy
            executor = ProcessPoolExecutor(max_workers=min(workers, len(pending)), mp_context=ctx,
                                           initializer=_pool_init,
                                           initargs=(str(model_path), threads, started_q, os.getpid()))
            futures = {executor.submit(_pool_fit, job, options): job for job in pending.values()}
        broken, clean = False, False
        try:
            todo = set(futures)
            while todo and not broken:
                done, todo = wait(todo, return_when=FIRST_COMPLETED)
                while not started_q.empty():
                    started.add(started_q.get())
                for fut in done:
                    job = futures[fut]
                    try:
                        item = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    pending.pop(job.index, None)
                    yield item
            clean = not broken
        finally:
            _stop_pool(executor, terminate=not clean)
        if not broken:
            break
        breaks += 1
        while not started_q.empty():
            started.add(started_q.get())
        # results that arrived before the pool broke
        for fut, job in futures.items():
            if job.index in pending and fut.done() and not fut.cancelled() and fut.exception() is None:
                pending.pop(job.index)
                yield fut.result()
        suspects = [i for i in started if i in pending]
        if not suspects or breaks > len(jobs) + MAX_WORKER_DEATHS:
            suspects = list(pending)      # cannot tell which scan it was: do not loop forever
        for i in suspects:
            deaths[i] += 1
            if deaths[i] >= MAX_WORKER_DEATHS:
                job = pending.pop(i)
                yield _failed(job, f"{job.scan}: the worker process died while fitting this scan "
                                   f"({deaths[i]} times: a crash, or out of memory)")


# -------------------------------------------------------------- fit_many
def _jobs(scans, landmarks, landmarks_dir) -> list:
    jobs = []
    given = None
    if isinstance(landmarks, dict):
        given = {str(Path(k)): v for k, v in landmarks.items()}
    for i, scan in enumerate(scans):
        scan = str(scan)
        if landmarks is False:
            lm = None
        elif given is not None:
            lm = given.get(str(Path(scan)))
        else:
            lm = find_landmarks(scan, landmarks_dir)
        jobs.append(Job(i, scan, None if lm is None else str(lm)))
    return jobs


def _check_options(options: dict) -> dict:
    """``options`` checked by :class:`FitOptions` and :class:`HeadOptions` (once, before any scan)."""
    unknown = sorted(set(options) - set(FIT_OPTIONS))
    if unknown:
        raise TypeError(f"fit_many() got unexpected options {', '.join(unknown)} "
                        f"(fit options: {', '.join(FIT_OPTIONS)})")
    checked = {}
    for cls in (FitOptions, HeadOptions):
        given = {k: v for k, v in options.items() if k in cls.names()}
        checked.update(cls.from_kwargs(given, "fit_many()").validate().as_dict())
    return {k: checked[k] for k in options}


def fit_many(model, scans, *, landmarks=None, landmarks_dir=None, workers: int | None = 0,
             client=None, threads: int = 1, **options):
    """Fit a model to many scans; yield a :class:`BatchItem` per scan as each fit completes.

    Parameters
    ----------
    model : path or PCAModel or WaveletModel
        A model file is read by every worker once; a model object is saved to
        a temporary file (local workers) or sent as bytes (Dask).
    scans : iterable of path
        Scan files (read by the workers: on a cluster, from a path they share).
    landmarks : None, False or dict
        None: each scan's landmark file is found by its name (see
        :func:`shapespace.batch.find_landmarks`); False: none; a dict: scan
        path -> landmark file.
    landmarks_dir : path, optional
        Looked in before the scan's own folder.
    workers : int or None
        0: fit in this process; N >= 1: N local worker processes (spawned,
        each loading the model once, BLAS/OpenMP and KD-tree threads capped to
        ``threads``); None: one per core. Ignored with ``client``.
    client : dask.distributed.Client, optional
        Fit on its cluster instead: the model goes to every worker once (a
        worker plugin, which also reaches workers that join or restart), and a
        task whose worker dies is retried by Dask (up to its
        ``allowed-failures``).
    threads : int
        Threads per worker process (local or Dask) for BLAS and KD-tree queries.
    **options
        The fit's options, keyword arguments of :func:`shapespace.fit`: the
        fields of :class:`~shapespace.options.FitOptions` and
        :class:`~shapespace.options.HeadOptions` (``align``, ``tau``, ``box``,
        ..., checked once before any scan). ``align=None`` (the default) uses the landmarks where a scan
        has them and automatic alignment elsewhere; ``"landmarks"`` makes a
        scan without landmarks fail. ``model_landmarks`` names the points of
        landmark files that do not name them with model landmark names.

    Yields
    ------
    BatchItem
        In completion order (``item.index`` is the position in ``scans``).

    Notes
    -----
    Local workers are spawned, not forked: a script that calls this with
    ``workers >= 1`` needs the ``if __name__ == "__main__":`` guard.
    """
    options = _check_options(options)
    jobs = _jobs(scans, landmarks, landmarks_dir)
    if not jobs:
        return
    threads = max(1, int(threads))
    if client is not None:
        from ._dask import run_dask
        yield from run_dask(client, _model_bytes(model), jobs, options, threads)
        return
    workers = default_workers() if workers is None else int(workers)
    if workers < 0:
        raise ShapespaceError(f"workers must be >= 0, got {workers}")
    if workers == 0:
        from ..store import load_model
        m = load_model(model) if isinstance(model, (str, Path)) else model
        for job in jobs:
            yield fit_job(m, job, options)
        return
    tmp = None
    try:
        if isinstance(model, (str, Path)):
            path = Path(model)
        else:
            tmp = tempfile.mkdtemp(prefix="shapespace-batch-")
            path = Path(tmp) / "model.npz"
            save_model(model, path)
        yield from _run_pool(str(path.resolve()), jobs, options, workers, threads)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def _model_bytes(model) -> bytes:
    if isinstance(model, (str, Path)):
        try:
            return Path(model).read_bytes()
        except OSError as exc:
            raise ShapespaceError(f"{model}: cannot read the model file ({exc.strerror or one_line(exc)})") from None
    with tempfile.TemporaryDirectory(prefix="shapespace-batch-") as tmp:
        path = Path(tmp) / "model.npz"
        save_model(model, path)
        return path.read_bytes()
