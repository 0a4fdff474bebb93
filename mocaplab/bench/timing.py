"""Wall-time measurement for the benchmarks: the best of a few calls."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["best_time"]


def best_time(fn: Callable, *args, repeat: int = 3, settle: bool = False,
              warm_up: bool = False) -> tuple[float, Any]:
    """Shortest wall time of ``repeat`` calls ``fn(*args)``, and the last call's result.

    Parameters
    ----------
    fn : callable
    *args
        Passed to every call.
    repeat : int
        Timed calls (default three).
    settle : bool
        Pause half a second before each call, so that the compiled kernels'
        worker threads, which spin for a while after a parallel region, have
        gone to sleep and do not take CPU from the function timed (OpenCV's
        own threads).
    warm_up : bool
        Make one untimed call first (compilation, caches).

    Returns
    -------
    seconds : float
    result
        What the last call returned.

    Examples
    --------
    >>> seconds, out = best_time(sum, [1, 2, 3])
    >>> out, seconds >= 0
    (6, True)
    """
    out = fn(*args) if warm_up else None
    best = np.inf
    for _ in range(repeat):
        if settle:
            time.sleep(0.5)
        t0 = time.perf_counter()
        out = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best, out
