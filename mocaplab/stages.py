"""Stage orchestrators: ``run_<stage>(dataset, config) -> report``.

Each loads its inputs from the dataset, runs the algorithms, saves its
outputs and writes ``results/reports/<stage>.json``.  A rerun whose inputs and
config have not changed returns the saved report without recomputing.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .calibration import CalibrationConfig, TargetConfig, calibrate_bar
from .dataset import Dataset
from .errors import ConfigError, DatasetError

__all__ = ["CalibrationStageConfig", "run_calibration"]


@dataclass(frozen=True)
class CalibrationStageConfig:
    focal: float | None = None    # focal length guess, pixels (default: dataset.json extra.focal_guess)
    bar_length: float | None = None  # metres (default: dataset.json bar_length)
    # the image sigma is estimated from the data unless given (variance component estimation)
    adjustment: CalibrationConfig = field(
        default_factory=lambda: CalibrationConfig(estimate_sigma=True))
    targets: TargetConfig = field(default_factory=TargetConfig)
    force: bool = False           # recompute even when the saved result is up to date


def _key(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def run_calibration(dataset: Dataset, config: CalibrationStageConfig = CalibrationStageConfig()
                    ) -> dict:
    """Calibrate the rig from the dataset's reference-bar images; write ``rig.json``.

    Returns the precision report (also saved as ``results/reports/calibration.json``).
    """
    meta = dataset.load_meta()
    length = config.bar_length or meta.bar_length
    if not length:
        raise DatasetError("dataset.json has no bar_length; pass CalibrationStageConfig(bar_length=...)")
    focal = config.focal or meta.extra.get("focal_guess")
    if not focal:
        raise ConfigError("calibration needs a focal length guess in pixels: pass "
                          "CalibrationStageConfig(focal=...) or set extra.focal_guess in dataset.json")
    cfg_dict = {"focal": focal, "length": length, "adjustment": asdict(config.adjustment),
                "targets": asdict(config.targets), "cameras": list(meta.cameras),
                "count": meta.calibration_count, "source": meta.source}
    key = _key(cfg_dict)
    if not config.force and dataset.has_rig():
        try:
            old = dataset.load_report("calibration")
            if old.get("key") == key:
                return old
        except DatasetError:
            pass
    t0 = time.perf_counter()
    images = dataset.load_frames(kind="calibration")  # (P, C, H, W)
    cal, obs, det, _ = calibrate_bar(images, length, meta.cameras, focal=float(focal),
                                  config=config.adjustment, targets=config.targets)
    dataset.save_rig(cal.rig)
    dataset.save_result("calibration", "observations", {
        "xy": obs.xy, "points": cal.points, "residuals": cal.residuals,
        "rejected": cal.rejected, "bar_lengths": cal.bar_lengths,
        "candidates": np.array([len(d.xy) for per in det for d in per]).reshape(len(det), -1)})
    report = {"stage": "calibration", "key": key, "seconds": round(time.perf_counter() - t0, 2),
              **cal.summary()}
    dataset.save_report("calibration", report)
    return report
