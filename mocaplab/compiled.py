"""What every compiled (numba) kernel of the package shares.

The kernels are cached on disk (``cache=True``), so a run either compiles
them in the process or loads them from an earlier run's cache.  Both must
give the same numbers, bit for bit: the same recording measured on a fresh
install and on a warm one, serially and on a cluster whose workers load
what the first process compiled, is the same measurement.
"""

from __future__ import annotations

__all__ = ["FASTMATH"]

#: The floating-point relaxations the kernels allow: fused multiply-add (``contract``),
#: reciprocals and approximate functions (``arcp``, ``afn``), the sign of zero (``nsz``).
#: Not reassociation: with it LLVM vectorises sums differently when a kernel is compiled in
#: the process than when it is loaded from the cache (numba issue 10617), and the same points
#: matched on a fresh install and on a warm one differed by 2e-12 m.  Not ``nnan`` or
#: ``ninf`` either: the kernels test for NaN and infinity to report what failed.
FASTMATH = {"contract", "arcp", "nsz", "afn"}

