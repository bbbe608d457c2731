"""How many threads the nearest-neighbour queries use.

scipy's ``cKDTree.query`` splits a query over ``workers`` threads (-1: one
per core). That is right for one fit on a whole machine, and wrong for
several fits in parallel (``shapespace batch --workers N``), which would
start N x cores threads. The setting comes from the environment variable
``SHAPESPACE_KDTREE_WORKERS`` (default -1) and can be changed in-process
with :func:`set_kdtree_workers`; :func:`thread_map` (a head's texture tiles)
follows it too.
"""
from __future__ import annotations

import os

from .errors import ShapespaceError

__all__ = ["kdtree_workers", "set_kdtree_workers", "thread_map"]

_WORKERS = None


def _parse(value, source: str) -> int:
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise ShapespaceError(f"{source}: expected an integer (-1 = all cores), got {value!r}") from None
    if n == 0 or n < -1:
        raise ShapespaceError(f"{source}: expected -1 (all cores) or a positive thread count, got {n}")
    return n


def kdtree_workers() -> int:
    """Threads per nearest-neighbour query (``workers=`` of scipy's cKDTree); -1 = all cores."""
    if _WORKERS is not None:
        return _WORKERS
    env = os.environ.get("SHAPESPACE_KDTREE_WORKERS")
    return -1 if env in (None, "") else _parse(env, "SHAPESPACE_KDTREE_WORKERS")


def set_kdtree_workers(n) -> None:
    """Set the threads per nearest-neighbour query for this process (None: back to the environment)."""
    global _WORKERS
    _WORKERS = None if n is None else _parse(n, "kdtree workers")


def thread_map(fn, items) -> list:
    """``[fn(x) for x in items]``, the calls in threads (as many as :func:`kdtree_workers` allows).

    For work that spends its time in numpy and scipy (which release the
    GIL); one thread, in order, where the setting is 1 (a batch that runs
    its fits in parallel already). Exceptions propagate as from the loop.
    """
    items = list(items)
    n = kdtree_workers()
    n = min(len(items), (os.cpu_count() or 1) if n == -1 else n)
    if n <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(n) as pool:
        return list(pool.map(fn, items))
