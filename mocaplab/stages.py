"""Stage orchestrators: ``run_<stage>(dataset, config) -> report``.

Each loads its inputs from the dataset, runs the algorithms, saves its
outputs and writes ``results/reports/<stage>.json``.  A rerun whose inputs and
config have not changed returns the saved report without recomputing.
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np

from .calibration import CalibrationConfig, TargetConfig, calibrate_bar
from .camera import default_template
from .dataset import Dataset
from .errors import ConfigError, DatasetError
from .export import cloud_ply_bytes
from .rigfile import rig_to_dict
from .surface import Cloud, SurfaceConfig, auto_seeds, measure

__all__ = ["CalibrationStageConfig", "SurfaceStageConfig", "cloud_warnings", "run_calibration", "run_surface"]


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


@dataclass(frozen=True)
class SurfaceStageConfig:
    frames: tuple = (0,)          # which frames to measure
    matching: SurfaceConfig = field(default_factory=SurfaceConfig)
    mask_threshold: float = 12.0  # background subtraction, grey levels (None: match everywhere)
    rig: str = "rig.json"         # the calibrated rig to intersect with
    ply: bool = True              # also write exports/surface/frameNNNNNN.ply (MeshLab, CloudCompare)
    force: bool = False


def cloud_warnings(template, mask, n_seeds: int, n_points: int, grid: int = 1,
                   *, min_share: float = 0.05) -> list[str]:
    """Why a frame's cloud is empty or nearly so, in words (empty list: nothing to say).

    Parameters
    ----------
    template : ndarray, shape (H, W)
        The template camera's image of the frame.
    mask : ndarray of bool, shape (H, W), or None
        Where the person was looked for.
    n_seeds, n_points : int
        Seeds found and points measured.
    grid : int
        Matching grid spacing (a point per ``grid**2`` template pixels at most).
    min_share : float
        A cloud with fewer points than this share of the grid points of the
        mask is nearly empty.
    """
    out = []
    if float(np.std(template)) < 1.0:
        out.append("the template image is blank (no contrast): check the frames")
    if mask is not None and not np.any(mask):
        out.append("the foreground mask is empty: nothing differs from the background model")
    if n_seeds == 0:
        out.append("no seeds were found: no texture in the template image, or the cameras do "
                   "not overlap (check the rig's camera order and orientation)")
    area = int(np.count_nonzero(mask)) if mask is not None else int(np.size(template))
    expected = area / grid**2
    if n_points < min_share * expected:
        out.append(f"nearly empty cloud: {n_points} points for {int(expected)} grid points to "
                   "match")
    return out


def _frame_row(k: int, cloud: Cloud, n_seeds: int, seconds, warnings: list[str]) -> dict:
    """The report's entry for one measured frame."""
    n = len(cloud)
    return {"frame": k, "points": n, "seeds": n_seeds,
            "triplets": float(np.mean(cloud.n_views == 3)) if n else 0.0,
            "median_residual_px": float(np.median(cloud.residual)) if n else None,
            "median_sigma0": float(np.median(cloud.sigma0)) if n else None,
            "rejected": dict(cloud.rejected), "seconds": seconds, "warnings": warnings}


def run_surface(dataset: Dataset, config: SurfaceStageConfig = SurfaceStageConfig(),
                *, progress: bool = False) -> dict:
    """Measure the dense surface of the chosen frames; save one cloud per frame.

    Uses the processed images (the field of interlaced video) and the rig of
    the calibration stage in their coordinates; the person is found by
    background subtraction over the sequence; seeds are automatic.  Frames
    already measured with the same config are not measured again, so an
    interrupted run resumes where it stopped.

    Returns the report (also saved as ``results/reports/surface.json``).
    """
    from .images import foreground_mask

    meta = dataset.load_meta()
    if not dataset.has_rig(config.rig):
        raise DatasetError(f"{config.rig} not found: run the calibration stage first "
                           "(run_calibration) or save a rig")
    rig = dataset.load_field_rig(dataset.load_rig(config.rig))
    images = dataset.load_field()  # (T, C, H, W)
    key = _key({"matching": asdict(config.matching), "mask": config.mask_threshold,
                "rig": rig_to_dict(rig), "source": meta.source})
    tpl = default_template(len(rig))
    frames = []
    for k in config.frames:
        if not 0 <= k < len(images):
            raise ConfigError(f"frames: frame {k} is not in the dataset (0..{len(images) - 1})")
        name = f"frame{k:06d}"
        ply = f"surface/{name}.ply"
        frame_key = _key(key, k, hashlib.sha256(np.ascontiguousarray(images[k]).data).hexdigest())
        if not config.force and dataset.has_arrays(f"results/surface/{name}"):
            try:
                old = dataset.load_result("surface", name)
            except DatasetError as e:  # truncated or garbage: measured again
                warnings.warn(f"surface stage: {e}; measuring frame {k} again", stacklevel=2)
                old = {}
            if str(old.get("key", "")) == frame_key:
                row = json.loads(str(old["report"])) if "report" in old else \
                    _frame_row(k, Cloud.from_arrays(old), len(old["seeds"]), None, [])
                frames.append({**row, "cached": True})
                if config.ply and not dataset.has_export(ply):
                    dataset.save_export(ply, cloud_ply_bytes(Cloud.from_arrays(old)))
                continue
        t0 = time.perf_counter()
        mask = None if config.mask_threshold is None else foreground_mask(
            images[:, tpl], k, threshold=config.mask_threshold)
        seeds = auto_seeds(images[k], rig, mask, template=tpl, config=config.matching)
        cloud = measure(images[k], rig, mask=mask, seeds=seeds, config=config.matching,
                        progress=progress)
        row = _frame_row(k, cloud, len(seeds), round(time.perf_counter() - t0, 2),
                         cloud_warnings(images[k, tpl], mask, len(seeds), len(cloud),
                                        config.matching.grid))
        dataset.save_result("surface", name, {**cloud.to_arrays(), "key": np.array(frame_key),
                                              "seeds": seeds.template_xy, "mask": mask,
                                              "report": np.array(json.dumps(row))})
        if config.ply:
            dataset.save_export(ply, cloud_ply_bytes(cloud))
        frames.append(row)
    said = [f"frame {f['frame']}: {w}" for f in frames for w in f.get("warnings", [])]
    report = {"stage": "surface", "key": key, "frames": frames, "warnings": said}
    dataset.save_report("surface", report)
    return report
