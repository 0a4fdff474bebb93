"""Benchmark of the distributed engine: the surface stage on a two-worker Dask cluster.

Eight frames of the studio's sequence are measured by
:func:`mocaplab.stages.run_surface` serially in this process, then as one
task per frame on a ``LocalCluster`` of two worker processes
(:func:`mocaplab.engine.open_executor` ``("local", workers=2)``), each task
reading its frame from the dataset folder and writing its cloud there.  Both
are timed warm: this process has measured a frame before its run, and each
worker one before the cluster's (compiled kernels loaded, modules imported);
the cluster's start is a figure of its own.  The saved clouds of the two runs
are compared array by array.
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
        t0 = time.perf_counter()
        serial = run_surface(ds, cfg)
        t_serial = time.perf_counter() - t0
        before = _clouds(ds, FRAMES)
        load = os.getloadavg()[0]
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
    same = sum(_same(a, b) for a, b in zip(before, after, strict=True))
    points = [f["points"] for f in serial["frames"]]
    busy = (f"; the machine's load average reached {load:.1f} on {os.cpu_count()} cores during "
            "the runs (other processes share the cores)") if load > (os.cpu_count() or 1) else ""
    return [
        Figure("speedup_2_workers", t_serial / t_cluster, "x", ">= 1.6",
               note=f"surface stage, frames {FRAMES[0]}..{FRAMES[-1]} ({sum(points)} points), "
                    f"serial wall time over a {WORKERS}-worker LocalCluster's (one thread each, "
                    f"{workers} worker processes answered){busy}"),
        Figure("serial_s", t_serial, "s", note="run_surface over the 8 frames in this process "
               "(its compiled kernels on every core)"),
        Figure("cluster_s", t_cluster, "s", note="the same on the cluster, one task per frame "
               "reading its frame from the dataset folder and writing its cloud there"),
        Figure("cluster_start_s", t_start, "s",
               note="starting the LocalCluster and connecting to it (not in cluster_s)"),
        Figure("identical_frames", same, "frames", f">= {len(FRAMES)}",
               note="frames whose saved cloud (every array: points, image coordinates, "
                    "covariances, residuals, seeds, mask) is bit for bit the serial run's"),
    ]
