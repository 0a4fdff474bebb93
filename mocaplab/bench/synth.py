"""Benchmark of the synthetic studio: synthesis time and size, and how true its correspondences are."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from data_synth import StudioTruth, preset, synthesize
from data_synth.truth import ViewKey

from ..dataset import Dataset
from ..images import ncc, sample_patches
from .data import default_dataset, processed_view
from .figures import Figure

__all__ = ["bench_synth"]


def _synthesis_figures(dataset: Dataset | None) -> tuple[Dataset, list[Figure]]:
    """The dataset to measure, and its synthesis time and size (a fresh run without one)."""
    if dataset is None:
        with tempfile.TemporaryDirectory(prefix="mocaplab-bench-") as tmp:
            t0 = time.perf_counter()
            ds = synthesize(Path(tmp) / "default", preset("default"), progress=False)
            seconds = time.perf_counter() - t0
            size = ds.size_on_disk()
        dataset = default_dataset(progress=False)
        timing = Figure("synthesis_time_s", seconds, "s", "<= 120",
                        note="default preset, fresh, 2 threads")
    else:
        info = dataset.load_json("truth/studio.json")
        size = dataset.size_on_disk()
        timing = Figure("synthesis_time_s", info.get("seconds"), "s", "<= 120",
                        note="as recorded when the dataset was synthesized")
    return dataset, [timing, Figure("dataset_size_mb", size / 1e6, "MB")]


def bench_synth(dataset: Dataset | None) -> list[Figure]:
    """The studio: synthesis time and size, and how true its correspondences are.

    Patches around true correspondences should look alike (NCC), and a point
    carried to another camera and back should land where it started.
    """
    dataset, figs = _synthesis_figures(dataset)
    rng = np.random.default_rng(0)
    truth = StudioTruth.load(dataset)
    meta = truth.meta
    src = processed_view(meta, "center" if "center" in meta.cameras else meta.cameras[0])
    imgs = dataset.load_field()
    ys, xs = np.nonzero(truth.body_mask(src))
    pick = rng.choice(len(xs), min(4000, len(xs)), replace=False)
    xy = np.stack([xs[pick], ys[pick]], 1) + rng.uniform(-0.5, 0.5, (len(pick), 2))
    ci = truth.camera_index(src.camera)
    nccs, loops = [], []
    for c, name in enumerate(meta.cameras):
        if c == ci:
            continue
        dst = ViewKey(name, 0, src.parity)
        co = truth.correspond(src, xy, dst)
        v = co.visible
        a = sample_patches(imgs[0, ci], xy[v], 5)
        b = sample_patches(imgs[0, c], co.xy[v], 5)
        nccs.append(ncc(a, b))
        back = truth.correspond(dst, co.xy[v], src)
        loops.append(np.linalg.norm(back.xy - xy[v], axis=1)[back.visible])
    nccs = np.concatenate(nccs)
    loops = np.concatenate(loops)
    return figs + [
        Figure("true_correspondence_ncc_median", np.nanmedian(nccs), "", ">= 0.9",
               note=f"11x11 patches at true positions, {len(nccs)} points, field of "
                    "frame 0 (motion between fields does not enter: same exposure)"),
        Figure("correspondence_roundtrip_px_p99", np.percentile(loops, 99), "px",
               "<= 0.005", note="center -> other camera -> center"),
        Figure("correspondence_roundtrip_px_max", loops.max(), "px"),
    ]
