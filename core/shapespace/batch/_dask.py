"""Batch fitting on a Dask distributed cluster (``pip install "shapespace[dask]"``).

The model file's bytes travel once per worker, in a worker plugin
(:class:`~shapespace.batch._dask_plugin.ModelPlugin`): the scheduler keeps it and sets it up on every
worker, including workers that join or are restarted by their nanny after
a crash, and each worker loads the model once. A task fits one scan, which
the worker reads from its path (a path all workers share), and returns the
:class:`~shapespace.batch.run.BatchItem` with the fit to the client; the
client writes the outputs. A task whose worker dies is rescheduled by the
scheduler (``distributed.scheduler.allowed-failures``, 3 by default), then
recorded as failed.
"""
from __future__ import annotations

import os
import secrets

from ..errors import ShapespaceError, one_line
from .plan import sha256_bytes
from .run import BatchItem, Job, fit_job


def import_distributed():
    """``dask.distributed``, or a one-line error saying how to install it."""
    try:
        import distributed
    except ImportError:
        raise ShapespaceError('--scheduler needs dask.distributed: pip install "shapespace[dask]"') from None
    return distributed


def _dask_fit(plugin_name: str, job, options: dict) -> BatchItem:
    from distributed import get_worker
    worker = get_worker()
    plugin = worker.plugins.get(plugin_name)
    where = str(worker.address)
    if plugin is None or plugin.model is None:
        error = plugin.error if plugin is not None and plugin.error else "the model plugin is not set up on this worker"
        return BatchItem(job.index, job.scan, job.landmarks, "failed", error=error, worker=where)
    return fit_job(plugin.model, job, options, worker=where)


def run_dask(client, model_bytes: bytes, jobs: list, options: dict, threads: int = 1):
    """Fit ``jobs`` on the cluster of ``client``; yield items as they complete."""
    distributed = import_distributed()
    token = secrets.token_hex(4)
    # one plugin per batch: two batches on one cluster never remove each other's model
    name = f"shapespace-model-{sha256_bytes(model_bytes)[:12]}-{token}"
    from ._dask_plugin import ModelPlugin
    client.register_plugin(ModelPlugin(model_bytes, threads), name=name)
    futures = {}
    try:
        for job in jobs:
            # the workers read the files: absolute paths, not relative to their working folder
            job = Job(job.index, os.path.abspath(job.scan),
                      None if job.landmarks is None else os.path.abspath(job.landmarks))
            fut = client.submit(_dask_fit, name, job, options, key=f"shapespace-fit-{token}-{job.index}",
                                pure=False)
            futures[fut] = job
        for fut in distributed.as_completed(list(futures)):
            job = futures.pop(fut)
            try:
                item = fut.result()
            except distributed.KilledWorker:
                item = BatchItem(job.index, job.scan, job.landmarks, "failed",
                                 error=f"{job.scan}: every Dask worker that tried this scan died "
                                       "(a crash, or out of memory)")
            except Exception as exc:
                item = BatchItem(job.index, job.scan, job.landmarks, "failed",
                                 error=f"{type(exc).__name__}: {one_line(exc)}")
            fut.release()
            yield item
    finally:
        if futures:
            client.cancel(list(futures))
        try:
            client.unregister_worker_plugin(name)
        except Exception:          # the cluster may be gone already
            pass


def make_client(scheduler: str, workers: int, threads: int = 1):
    """A Dask client: ``"local"`` starts a LocalCluster of ``workers`` processes on loopback.

    Returns
    -------
    client, cluster
        ``cluster`` is None for a remote scheduler; close both when done.
    """
    distributed = import_distributed()
    if scheduler == "local":
        env = {k: str(threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                           host="127.0.0.1", dashboard_address=":0", env=env)
        return distributed.Client(cluster), cluster
    if "://" not in scheduler:
        raise ShapespaceError(f"--scheduler must be 'local' or an address like tcp://HOST:8786, got {scheduler!r}")
    try:
        client = distributed.Client(scheduler, timeout="30s")
    except (OSError, TimeoutError) as exc:
        raise ShapespaceError(f"--scheduler {scheduler}: cannot connect ({one_line(exc)})") from None
    return client, None
