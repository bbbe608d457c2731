"""``shapespace batch --scheduler``: the batch on a Dask LocalCluster of 2 worker processes (loopback).

Skips when dask.distributed is not installed; fails instead under
``SHAPESPACE_CI=1`` (CI installs it with the ``test`` extra).
"""
import os
import signal
import threading
import time

import pytest

from test_batch import (DEMO_NAMES, check_outputs, make_inputs, read_summary, run_cli,
                        synthetic_scan, train_model)


def _distributed():
    if os.environ.get("SHAPESPACE_CI") == "1":
        import distributed               # CI must have it: an ImportError fails the test
        return distributed
    return pytest.importorskip("distributed", reason='dask.distributed is not installed '
                               '(pip install "shapespace[dask]"); SHAPESPACE_CI=1 makes this a failure')


@pytest.fixture(scope="module")
def cluster():
    distributed = _distributed()
    cl = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=":0")
    client = distributed.Client(cl)
    yield cl, client
    client.close()
    cl.close()


def _worker_pids(client):
    return client.run(os.getpid)


def test_dask_batch_survives_a_killed_worker(cluster, tmp_path):
    cl, client = cluster
    model = train_model(tmp_path / "pca.npz")
    scans, lm, expected = make_inputs(tmp_path, n_synthetic=3)
    out = tmp_path / "out"
    result = {}

    def run():
        result["rc"], result["stdout"] = run_cli(
            ["batch", str(model), str(scans), "--landmarks-dir", str(lm), "--model-landmarks", DEMO_NAMES,
             "--out", str(out), "--scheduler", cl.scheduler_address])

    before = _worker_pids(client)
    thread = threading.Thread(target=run)
    thread.start()
    # kill a worker while it holds a fit (the nanny restarts it; the scheduler reschedules its tasks)
    victim = None
    deadline = time.monotonic() + 120
    while victim is None and thread.is_alive() and time.monotonic() < deadline:
        busy = {w: keys for w, keys in client.processing().items()
                if any(str(k).startswith("shapespace-fit-") for k in keys)}
        if busy and list(out.glob("*.json")):
            victim = sorted(busy)[0]
            os.kill(before[victim], signal.SIGKILL)
        time.sleep(0.02)
    thread.join(240)
    assert not thread.is_alive()
    assert victim is not None, "the batch ended before a worker could be killed"
    n = len(expected)
    assert result["rc"] == 1, result                          # the broken file
    rows = check_outputs(out, expected, model)
    ok = sum(r["status"] == "ok" for r in rows.values())
    assert ok >= n - 2                                        # all but broken.ply (and perhaps fran)
    last = result["stdout"].strip().splitlines()[-1]
    assert last.startswith(f"batch: {ok} of {n} scans succeeded ({n - ok} failed)"), last
    assert "Dask scheduler" in last
    # the killed worker was replaced
    client.wait_for_workers(2, timeout=60)
    assert set(_worker_pids(client).values()) != set(before.values())


def test_dask_local_cluster_option(tmp_path):
    _distributed()
    model = train_model(tmp_path / "pca.npz")
    scans = tmp_path / "scans"
    scans.mkdir()
    synthetic_scan(scans, "d0", seed=40)
    (scans / "empty.ply").write_text("")
    rc, stdout = run_cli(["batch", str(model), str(scans), "--out", str(tmp_path / "out"),
                          "--scheduler", "local", "--workers", "2"])
    assert rc == 1
    rows = read_summary(tmp_path / "out")
    assert rows["d0.ply"]["status"] == "ok" and rows["d0.ply"]["alignment"] == "landmarks"
    assert rows["empty.ply"]["status"] == "failed" and rows["empty.ply"]["error"]
    assert stdout.strip().splitlines()[-1].startswith("batch: 1 of 2 scans succeeded (1 failed)")
