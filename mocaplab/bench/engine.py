"""Benchmark of the distributed engine: the surface stage on a two-worker Dask cluster.

Eight frames of the studio's sequence are measured by
:func:`mocaplab.stages.run_surface` three ways: serially in one process of
one thread (numba's and BLAS's: one worker alone), serially in this process
with its compiled kernels' threads on every core, and as one task per frame
on a ``LocalCluster`` of two worker processes of one thread each
(:func:`mocaplab.engine.open_executor` ``("local", workers=2)``), each task
reading its frame from the dataset folder and writing its cloud there.  The
speedup is the engine's: two workers over one.  On two cores the threaded
serial run already uses both cores inside the kernels, so the cluster's ratio
to it says what the processes add to the threads (the stages' Python and
numpy work between kernels).  Every run is timed warm: its process has
measured a frame before (compiled kernels loaded, modules imported); the
cluster's start is a figure of its own.  The saved clouds of the runs are
compared array by array.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from data_synth import StudioTruth

from ..dataset import Dataset
from ..engine import open_executor
from ..stages import SurfaceStageConfig, run_surface
from .data import default_dataset
from .figures import Figure

__all__ = ["bench_engine"]

FRAMES = tuple(range(8))
WORKERS = 2


def _clouds(ds: Dataset, frames) -> list[dict]:
    """The saved clouds of ``frames`` (every array but the report, whose timings differ)."""
    return [{k: v for k, v in ds.load_result("surface", f"frame{k:06d}").items() if k != "report"}
            for k in frames]


def _same(a: dict, b: dict) -> bool:
    return sorted(a) == sorted(b) and all(
        a[k].dtype == b[k].dtype and a[k].shape == b[k].shape
        and np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f") for k in a)


def _one_thread_serial(root: str, warm: int) -> float:
    """In a process of one thread: a warm-up frame, then the surface stage over
    :data:`FRAMES`; the seconds of the latter."""
    ds = Dataset(root)
    run_surface(ds, SurfaceStageConfig(frames=(warm,), force=True))
    t0 = time.perf_counter()
    run_surface(ds, SurfaceStageConfig(frames=FRAMES, force=True))
    return time.perf_counter() - t0


def bench_engine(dataset: Dataset | None) -> list[Figure]:
    """Speedup of the surface stage on 8 frames with a 2-worker LocalCluster over serial."""
    src = dataset if dataset is not None else default_dataset(progress=False)
    meta = src.load_meta()
    if meta.frame_count < len(FRAMES) + WORKERS:
        return [Figure("speedup_2_workers", None, "x", ">= 1.6",
                       note=f"the dataset has {meta.frame_count} frames; the benchmark needs "
                            f"{len(FRAMES) + WORKERS}")]
    warm = tuple(range(len(FRAMES), len(FRAMES) + WORKERS))  # frames for the warm-up runs
    with tempfile.TemporaryDirectory(prefix="mocaplab-engine-") as tmp:
        # a folder of its own (the stage writes its clouds there) with the true rig
        root = Path(tmp) / "ds"
        shutil.copytree(src.root, root, ignore=shutil.ignore_patterns(
            "results", "exports", "truth", "calibration"))
        ds = Dataset(root)
        ds.save_rig(StudioTruth.load(src).rig)
        cfg = SurfaceStageConfig(frames=FRAMES, force=True)
        run_surface(ds, SurfaceStageConfig(frames=warm[:1], force=True))  # warm, the background
        load = os.getloadavg()[0]
        with open_executor("processes", workers=1, threads=1) as one:
            t_one = one.submit(_one_thread_serial, str(root), warm[0]).result()
        one_thread = _clouds(ds, FRAMES)
        t0 = time.perf_counter()
        serial = run_surface(ds, cfg)
        t_serial = time.perf_counter() - t0
        before = _clouds(ds, FRAMES)
        t0 = time.perf_counter()
        with open_executor("local", workers=WORKERS) as ex:
            t_start = time.perf_counter() - t0
            workers = len({f.result() for f in [ex.submit(os.getpid) for _ in range(8 * WORKERS)]})
            run_surface(ds, SurfaceStageConfig(frames=warm, force=True), executor=ex)  # warm
            t0 = time.perf_counter()
            run_surface(ds, cfg, executor=ex)
            t_cluster = time.perf_counter() - t0
        load = max(load, os.getloadavg()[0])
        after = _clouds(ds, FRAMES)
    same = sum(_same(a, b) and _same(a, c)
               for a, b, c in zip(before, after, one_thread, strict=True))
    points = [f["points"] for f in serial["frames"]]
    busy = (f"; the machine's load average reached {load:.1f} on {os.cpu_count()} cores during "
            "the runs (other processes share the cores)") if load > (os.cpu_count() or 1) else ""
    return [
        Figure("speedup_2_workers", t_one / t_cluster, "x", ">= 1.6",
               note=f"surface stage, frames {FRAMES[0]}..{FRAMES[-1]} ({sum(points)} points): "
                    f"one process of one thread over a {WORKERS}-worker LocalCluster of one "
                    f"thread each ({workers} worker processes answered){busy}"),
        Figure("over_threaded_serial", t_serial / t_cluster, "x",
               note="the threaded serial run's wall time over the cluster's: on this machine's "
                    f"{os.cpu_count()} cores the serial run's compiled kernels already use "
                    "every core, so this is what the processes add to the threads"),
        Figure("one_thread_serial_s", t_one, "s", note="run_surface over the 8 frames in one "
               "process of one thread (numba's and BLAS's): one worker alone"),
        Figure("serial_s", t_serial, "s", note="run_surface over the 8 frames in this process "
               "(its compiled kernels on every core)"),
        Figure("cluster_s", t_cluster, "s", note="the same on the cluster, one task per frame "
               "reading its frame from the dataset folder and writing its cloud there"),
        Figure("cluster_start_s", t_start, "s",
               note="starting the LocalCluster and connecting to it (not in cluster_s)"),
        Figure("identical_frames", same, "frames", f">= {len(FRAMES)}",
               note="frames whose saved cloud (every array: points, image coordinates, "
                    "covariances, residuals, seeds, mask) is bit for bit the same in the "
                    "three runs"),
    ]
