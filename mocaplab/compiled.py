"""What every compiled (numba) kernel of the package shares.

The kernels are cached on disk (``cache=True``), so a run either compiles
them in the process or loads them from an earlier run's cache.  Both must
give the same numbers, bit for bit: the same recording measured on a fresh
install and on a warm one, serially and on a cluster whose workers load
what the first process compiled, is the same measurement.
"""

from __future__ import annotations

__all__ = ["FASTMATH", "warm_up"]

#: The floating-point relaxations the kernels allow: fused multiply-add (``contract``),
#: reciprocals and approximate functions (``arcp``, ``afn``), the sign of zero (``nsz``).
#: Not reassociation: with it LLVM vectorises sums differently when a kernel is compiled in
#: the process than when it is loaded from the cache (numba issue 10617), and the same points
#: matched on a fresh install and on a warm one differed by 2e-12 m.  Not ``nnan`` or
#: ``ninf`` either: the kernels test for NaN and infinity to report what failed.
FASTMATH = {"contract", "arcp", "nsz", "afn"}


def warm_up() -> float:
    """Compile (or load) the kernels of the surface and tracking stages; the seconds it took.

    The kernels compile on their first call, with the argument types of that
    call, and are cached on disk: a cold first run spends about a minute of
    one core compiling the matcher's kernels before it measures anything.
    This measures the surface of a small textured plane seen by three cameras
    (:func:`mocaplab.testing.moving_plane`, 8-bit images like a recording's)
    and tracks it over three frames, with the types the stages use, so that
    a process running it beside other work (``mocaplab demo`` runs it while
    it synthesizes the studio) leaves the cache filled for the stages.
    Nothing is returned but the time; a warm cache makes it take seconds.
    """
    import time

    import numpy as np

    from .surface import auto_seeds, measure
    from .testing import moving_plane
    from .tracking import track

    t0 = time.perf_counter()
    images, rig, _ = moving_plane(np.random.default_rng(0), frames=3, size=(200, 150))
    lo, hi = images.min(), images.max()
    images = np.rint(20 + 215 * (images - lo) / (hi - lo)).astype(np.uint8)
    masks = np.ones(images.shape, bool)
    seeds = auto_seeds(images[0], rig, masks[0, 1])
    cloud = measure(images[0], rig, mask=masks[0, 1], seeds=seeds)
    track(list(images), rig, cloud.xy[:, ::50], template=1, masks=list(masks))
    return time.perf_counter() - t0
