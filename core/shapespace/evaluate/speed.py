"""Speed in units of one nearest-neighbour pass, which does not drift with the machine's speed.

A fit's seconds divided by :func:`nn_pass` (measured in the same run, right
after the fit) compare across machines and loads where raw seconds do not.
"""
from __future__ import annotations

import time

import numpy as np

__all__ = ["nn_pass"]


def nn_pass(points, vertices, reps: int = 7) -> float:
    """Seconds of one nearest-neighbour pass of ``vertices`` into ``points`` (median of ``reps``).

    Parameters
    ----------
    points : array_like, shape (m, 3)
        The points a fit used, mm; their k-d tree is built beforehand, not timed.
    vertices : array_like, shape (n, 3)
        The query points (the fitted model's vertices), mm.
    reps : int
        Timed passes; the median is returned.

    Returns
    -------
    float
        Seconds.
    """
    from ..fitting.energy import ScanTarget
    target = ScanTarget(points)
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        target.nearest(vertices)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))
