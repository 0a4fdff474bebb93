"""Peak resident memory of one measured step, for the benchmarks (Linux).

``getrusage``'s ``ru_maxrss`` is the largest a process has ever been, and a
child's counts its parent's size at the fork: in ``mocaplab bench all``
every benchmark after the first reported the whole run's peak (2.7 GB for the
tracking of all points and for reading one frame, 690 MB and 4 MB when each
ran on its own).  :class:`PeakMemory` instead resets the kernel's high-water
mark of this process (``/proc/self/clear_refs``), samples the resident size
of the process and of all its descendants (the executor's workers) while the
step runs, and reports the largest of those sums and of the process's own
high-water mark.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

__all__ = ["PeakMemory", "high_water_bytes", "reset_high_water", "resident_bytes", "tree_bytes"]


def _status_kb(pid: int | str, key: str) -> int:
    """A ``kB`` field of ``/proc/PID/status`` (0 where it cannot be read)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def reset_high_water() -> bool:
    """Reset this process's peak resident size to its current one; False where it cannot be."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def resident_bytes() -> int:
    """This process's resident size now (``VmRSS``), bytes; 0 where it cannot be read."""
    return 1024 * _status_kb("self", "VmRSS")


def high_water_bytes() -> int:
    """This process's peak resident size since its start or the last
    :func:`reset_high_water` (``VmHWM``), bytes; 0 where it cannot be read."""
    return 1024 * _status_kb("self", "VmHWM")


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for t in tasks:
            try:
                kids = Path(f"/proc/{p}/task/{t}/children").read_text().split()
            except OSError:
                continue
            for k in kids:
                out.append(int(k))
                todo.append(int(k))
    return out


def tree_bytes(pid: int | None = None) -> int:
    """The resident size of a process and all its descendants now, bytes."""
    pid = os.getpid() if pid is None else pid
    return 1024 * sum(_status_kb(p, "VmRSS") for p in [pid, *_descendants(pid)])


class PeakMemory:
    """``with PeakMemory() as m: ...`` then ``m.peak``: the largest resident size, bytes, of
    this process with its descendants (sampled every ``interval`` seconds) or of this process
    alone (its high-water mark, reset on entry) while the block ran.

    Examples
    --------
    >>> import numpy as np
    >>> with PeakMemory() as m:
    ...     a = np.ones(50_000_000 // 8)          # 50 MB, touched
    ...     del a
    >>> m.peak > 50e6 or m.peak == 0              # 0 where /proc cannot be read
    True
    """

    def __init__(self, interval: float = 0.1):
        self.interval = float(interval)
        self.peak = 0

    def __enter__(self) -> PeakMemory:
        reset_high_water()
        self.peak = tree_bytes()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, name="mocaplab-peak-memory",
                                        daemon=True)
        self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, tree_bytes())

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, tree_bytes(), high_water_bytes())
