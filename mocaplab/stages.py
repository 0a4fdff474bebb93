"""Stage orchestrators: ``run_<stage>(dataset, config) -> report``.

Each loads its inputs from the dataset, runs the algorithms, saves its
outputs and writes ``results/reports/<stage>.json``.  A rerun whose inputs and
config have not changed returns the saved report without recomputing.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import warnings
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from .biomech import fitting_exports, tracking_exports
from .calibration import CalibrationConfig, TargetConfig, calibrate_bar
from .camera import default_template
from .dataset import Dataset
from .engine import map_tasks, results_in
from .errors import ConfigError, DatasetError, MocaplabError, check_fields
from .export import cloud_ply_bytes
from .fitting.sequence import SequenceConfig
from .rigfile import rig_to_dict
from .surface import Cloud, SurfaceConfig, auto_seeds, measure
from .tracking import (
    STATUS,
    FilterConfig,
    SurfaceMaps,
    TrackingConfig,
    Trajectories,
    filter_trajectories,
    track,
    uncovered_points,
)

__all__ = ["CalibrationStageConfig", "DatasetFrames", "FittingStageConfig", "SurfaceStageConfig",
           "TrackingStageConfig", "cloud_warnings", "fitting_warnings", "run_calibration",
           "run_fitting", "run_surface", "run_tracking", "save_keypoints", "saved_report"]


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


def saved_report(dataset: Dataset, stage: str, key: str, *, force: bool = False,
                 reads_back=None) -> dict | None:
    """The saved report of ``stage`` when it is up to date, else None: the one cache rule of
    every stage.

    Up to date means: not ``force``d, made with this ``key`` (each stage's key
    covers its whole config, the whole rig and a fingerprint of its input
    images), and its results read back (``reads_back()`` loads them; a
    truncated, garbage or missing result raises a :mod:`mocaplab.errors` type
    and the stage is computed again, with a warning).  Temporary files of
    interrupted writes are removed first.
    """
    dataset.remove_stale_temporaries()
    if force:
        return None
    try:
        old = dataset.load_report(stage)
    except DatasetError:
        return None
    if old.get("key") != key:
        return None
    try:
        if reads_back is not None:
            reads_back()
    except MocaplabError as e:
        warnings.warn(f"{stage} stage: {e}; computing it again", stacklevel=3)
        return None
    return old


def run_calibration(dataset: Dataset, config: CalibrationStageConfig = CalibrationStageConfig()
                    ) -> dict:
    """Calibrate the rig from the dataset's reference-bar images; write ``rig.json``.

    Returns the precision report (also saved as ``results/reports/calibration.json``).
    """
    meta = dataset.load_meta()
    for name, v in (("focal", config.focal), ("bar_length", config.bar_length)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or not v > 0
                              or not math.isfinite(v)):
            raise ConfigError(f"CalibrationStageConfig.{name}: expected a positive number, got {v!r}")
    length = config.bar_length or meta.bar_length
    if not length:
        raise DatasetError("dataset.json has no bar_length; pass CalibrationStageConfig(bar_length=...)")
    focal = config.focal or meta.extra.get("focal_guess")
    if not focal:
        raise ConfigError("calibration needs a focal length guess in pixels: pass "
                          "CalibrationStageConfig(focal=...) or set extra.focal_guess in dataset.json")
    cfg_dict = {"focal": focal, "length": length, "adjustment": asdict(config.adjustment),
                "targets": asdict(config.targets), "cameras": list(meta.cameras),
                "count": meta.calibration_count, "source": meta.source,
                "images": dataset.input_fingerprint("calibration")}
    key = _key(cfg_dict)
    old = saved_report(dataset, "calibration", key, force=config.force, reads_back=lambda: (
        dataset.load_rig(), dataset.load_result("calibration", "observations")))
    if old is not None:
        return old
    t0 = time.perf_counter()
    images = dataset.load_frames(kind="calibration")  # (P, C, H, W), padded for mixed sizes
    cal, obs, det, _ = calibrate_bar(images, length, meta.cameras, focal=float(focal),
                                  config=config.adjustment, targets=config.targets,
                                  sizes=[meta.size_of(c) for c in meta.cameras])
    del images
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


def _surface_frame(dataset: Dataset, config: SurfaceStageConfig, rig, key: str, tpl: int,
                   k: int, progress: bool = False) -> dict:
    """Measure frame ``k`` and save its cloud unless it is saved up to date; its report row.

    A task of :func:`run_surface` (module level: executors pickle it); it reads
    the frame from the dataset and writes the cloud there, so only the
    dataset's path and the row travel.
    """
    from .images import pad_mask, stack_padded

    meta = dataset.load_meta()
    name = f"frame{k:06d}"
    ply = f"surface/{name}.ply"
    images = stack_padded(dataset.fields_at(k))  # (C, H, W)
    frame_key = _key(key, k, hashlib.sha256(np.ascontiguousarray(images).data).hexdigest())
    if not config.force and dataset.has_arrays(f"results/surface/{name}"):
        try:
            old = dataset.load_result("surface", name)
        except DatasetError as e:  # truncated or garbage: measured again
            warnings.warn(f"surface stage: {e}; measuring frame {k} again", stacklevel=2)
            old = {}
        if str(old.get("key", "")) == frame_key:
            row = json.loads(str(old["report"])) if "report" in old else \
                _frame_row(k, Cloud.from_arrays(old), len(old["seeds"]), None, [])
            if config.ply and not dataset.has_export(ply):
                dataset.save_export(ply, cloud_ply_bytes(Cloud.from_arrays(old)))
            return {**row, "cached": True}
    t0 = time.perf_counter()
    mask = None if config.mask_threshold is None else dataset.foreground_mask(
        meta.cameras[tpl], k, threshold=config.mask_threshold)
    if mask is not None:  # a smaller template camera's on the stack's size
        mask = pad_mask(mask, images.shape[1:])
    seeds = auto_seeds(images, rig, mask, template=tpl, config=config.matching)
    cloud = measure(images, rig, mask=mask, seeds=seeds, config=config.matching,
                    progress=progress)
    row = _frame_row(k, cloud, len(seeds), round(time.perf_counter() - t0, 2),
                     cloud_warnings(images[tpl], mask, len(seeds), len(cloud),
                                    config.matching.grid))
    dataset.save_result("surface", name, {**cloud.to_arrays(), "key": np.array(frame_key),
                                          "seeds": seeds.template_xy, "mask": mask,
                                          "report": np.array(json.dumps(row))})
    if config.ply:
        dataset.save_export(ply, cloud_ply_bytes(cloud))
    return row


def run_surface(dataset: Dataset, config: SurfaceStageConfig = SurfaceStageConfig(),
                *, executor=None, progress: bool = False) -> dict:
    """Measure the dense surface of the chosen frames; save one cloud per frame.

    Uses the processed images (the field of interlaced video) and the rig of
    the calibration stage in their coordinates; the person is found by
    background subtraction (the dataset's background model of the template
    camera, :meth:`~mocaplab.dataset.Dataset.foreground_mask`); seeds are
    automatic.  Only the measured frame's images are in memory at a time;
    cameras of different sizes are stacked padded
    (:func:`mocaplab.images.stack_padded`).  Frames
    already measured with the same config are not measured again, so an
    interrupted run resumes where it stopped.

    Parameters
    ----------
    dataset : Dataset
    config : SurfaceStageConfig
    executor : concurrent.futures.Executor, optional
        Measures the frames in parallel, one task per frame (e.g. from
        :func:`mocaplab.engine.open_executor`): each task reads its frame from
        the dataset and writes its cloud there.  Results do not depend on it.
    progress : bool

    Returns the report (also saved as ``results/reports/surface.json``).
    """
    from .progress import progress_bar

    meta = dataset.load_meta()
    if not dataset.has_rig(config.rig):
        raise DatasetError(f"{config.rig} not found: run the calibration stage first "
                           "(run_calibration) or save a rig")
    rig = dataset.load_field_rig(dataset.load_rig(config.rig))
    dataset.remove_stale_temporaries()  # per frame below, the rule of saved_report
    key = _key({"matching": asdict(config.matching), "mask": config.mask_threshold,
                "rig": rig_to_dict(rig), "source": meta.source})
    tpl = default_template(len(rig))
    count = len(dataset.source(meta.cameras[0]))
    for k in config.frames:
        if not 0 <= k < count:
            raise ConfigError(f"frames: frame {k} is not in the dataset (0..{count - 1})")
    if config.mask_threshold is not None:  # the background model once, saved for every task
        dataset.background(meta.cameras[tpl])
    job = (dataset, config, rig, key, tpl)
    if executor is None:
        frames = [_surface_frame(*job, int(k), progress) for k in config.frames]
    else:
        futures = [executor.submit(_surface_frame, *job, int(k)) for k in config.frames]
        frames = [f.result() for f in progress_bar(futures, desc="surface frames",
                                                   disable=not progress)]
    said = [f"frame {f['frame']}: {w}" for f in frames for w in f.get("warnings", [])]
    report = {"stage": "surface", "key": key, "frames": frames, "warnings": said}
    dataset.save_report("surface", report)
    return report


@dataclass(frozen=True)
class TrackingStageConfig:
    start: int = 0                # the frame whose surface is tracked (measured by run_surface)
    stop: int | None = None       # one past the last frame tracked (None: to the end)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    filters: FilterConfig = field(default_factory=FilterConfig)
    new_every: int | None = 10    # every this many frames, new points where no live track is
    #                               (None or 0: only the start frame's points)
    matching: SurfaceConfig = field(default_factory=SurfaceConfig)  # ... measured with this
    mask_threshold: float | None = 12.0  # the person's masks (background subtraction, grey
    #                               levels): matches weigh the person's pixels only, and new
    #                               points are measured inside them (None: no masks)
    keypoints: str = "keypoints.json"  # points of interest to track too, when the file exists
    #                               (written by save_keypoints, e.g. from the point picker)
    rig: str = "rig.json"
    trc: bool = True              # also write exports/tracking/trajectories.trc (OpenSim markers)
    c3d: bool = True              # ... and trajectories.c3d (with the biomech extra's ezc3d)
    force: bool = False

    def __post_init__(self):
        def whole(v, lo):
            return not isinstance(v, bool) and isinstance(v, int | np.integer) and v >= lo

        if not whole(self.start, 0):
            raise ConfigError(f"TrackingStageConfig.start: expected a frame number >= 0, got "
                              f"{self.start!r}")
        if self.stop is not None and not whole(self.stop, 1):
            raise ConfigError(f"TrackingStageConfig.stop: expected None or a frame number >= 1, "
                              f"got {self.stop!r}")
        if self.new_every is not None and not whole(self.new_every, 0):
            raise ConfigError(f"TrackingStageConfig.new_every: expected None or a whole number "
                              f"of frames (0: as None), got {self.new_every!r}")
        for name in ("start", "stop", "new_every"):  # numpy integers as ints: the key, the report
            if getattr(self, name) is not None:
                object.__setattr__(self, name, int(getattr(self, name)))
        for name, kind in (("tracking", TrackingConfig), ("filters", FilterConfig),
                           ("matching", SurfaceConfig)):
            check_fields(self, kind, (name,))
        m = self.mask_threshold
        if m is not None and (isinstance(m, bool) or not isinstance(m, int | float | np.number)
                              or not math.isfinite(m) or m < 0):
            raise ConfigError(f"TrackingStageConfig.mask_threshold: expected None or grey levels "
                              f">= 0, got {m!r}")
        for name in ("keypoints", "rig"):
            if not isinstance(getattr(self, name), str):
                raise ConfigError(f"TrackingStageConfig.{name}: expected a file name in the "
                                  f"dataset, got {getattr(self, name)!r}")
        check_fields(self, bool, ("trc", "c3d", "force"))


class DatasetFrames:
    """Frame ``k`` of every camera of a dataset, read when asked (picklable: a process executor's
    workers open the dataset themselves).

    Parameters
    ----------
    dataset : Dataset or MemoryDataset
    field : bool
        The processed field of interlaced video (as the stages use), else whole frames.
    """

    def __init__(self, dataset, *, field: bool = True):
        self.dataset = dataset
        self.field = field
        self.cameras = list(dataset.load_meta().cameras)

    def __call__(self, k: int) -> list[np.ndarray]:
        return (self.dataset.fields_at if self.field else self.dataset.frames_at)(int(k))


class DatasetMasks:
    """The person's masks in frame ``k`` of every camera (background subtraction of the
    processed images, :meth:`Dataset.foreground_mask`), made when asked; picklable like
    :class:`DatasetFrames`.

    The frames' masks last asked for are kept, up to ``cache_bytes`` (least recently used
    out; not pickled): the fitting asks for a frame's masks for its outline and again for
    every re-acquisition in it, and each costs a background subtraction and a morphological
    clean-up per camera (about 18 ms for a 768 x 288 field).
    """

    def __init__(self, dataset, *, threshold: float = 12.0, cache_bytes: int = 64 << 20):
        self.dataset = dataset
        self.threshold = threshold
        self.cameras = list(dataset.load_meta().cameras)
        self.cache_bytes = int(cache_bytes)
        self._cache: OrderedDict[int, list[np.ndarray]] = OrderedDict()

    def __call__(self, k: int) -> list[np.ndarray]:
        k = int(k)
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        out = [self.dataset.foreground_mask(c, k, threshold=self.threshold)
               for c in self.cameras]
        for m in out:
            m.setflags(write=False)         # shared by every caller of this frame
        self._cache[k] = out
        held = sum(m.nbytes for ms in self._cache.values() for m in ms)
        while held > self.cache_bytes and len(self._cache) > 1:
            held -= sum(m.nbytes for m in self._cache.popitem(last=False)[1])
        return out

    def __getstate__(self):
        return {**self.__dict__, "_cache": OrderedDict()}


def save_keypoints(dataset: Dataset, names, xy, *, frame: int = 0) -> None:
    """Write ``keypoints.json``: points of interest the tracking stage follows too.

    Parameters
    ----------
    dataset : Dataset
    names : sequence of str, length K
    xy : array_like, shape (C, K, 2)
        Their positions in every camera's processed image of ``frame`` (e.g.
        ``SeedPicker.seeds().xy`` after clicking them), NaN where unseen.
    frame : int
    """
    from .errors import ShapeError, check_array

    meta = dataset.load_meta()
    xy = check_array("xy", xy, (len(meta.cameras), "K", 2))
    names = [str(n) for n in names]
    if len(names) != xy.shape[1] or len(set(names)) != len(names):
        raise ShapeError(f"names: expected {xy.shape[1]} distinct names, got {names}")
    if not 0 <= frame < meta.frame_count:
        raise ConfigError(f"frame: expected 0..{meta.frame_count - 1}, got {frame}")
    dataset.save_json("keypoints.json", {
        "frame": int(frame), "names": names,
        "xy": [[[None if not np.isfinite(v) else float(v) for v in p] for p in cam] for cam in xy]})


def _load_keypoints(dataset: Dataset, name: str, n_cameras: int):
    """``(frame, names, xy (C, K, 2))`` from the key points file, or None when there is none."""
    try:
        d = dataset.load_json(name)
    except DatasetError:
        return None
    try:
        xy = np.array([[[np.nan if v is None else float(v) for v in p] for p in cam]
                       for cam in d["xy"]], dtype=np.float64).reshape(n_cameras, -1, 2)
        names = [str(n) for n in d["names"]]
        frame = int(d["frame"])
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{name}: expected frame, names and xy (C, K, 2) as written by "
                           f"save_keypoints ({e})") from None
    if len(names) != xy.shape[1]:
        raise DatasetError(f"{name}: {len(names)} names for {xy.shape[1]} points")
    return frame, names, xy


def _pad_rows(t: Trajectories, rows: np.ndarray) -> Trajectories:
    """``t`` over the frames ``rows`` (a superset of its own), NaN where it has none."""
    from dataclasses import replace

    at = np.searchsorted(rows, t.frames)
    T, N, C = len(rows), len(t), t.xy.shape[1]
    xyz = np.full((T, N, 3), np.nan)
    cov = np.full((T, N, 3, 3), np.nan)
    xy = np.full((T, C, N, 2), np.nan)
    s0 = np.full((T, N), np.nan)
    xyz[at], cov[at], xy[at], s0[at] = t.xyz, t.cov, t.xy, t.sigma0
    return replace(t, xyz=xyz, cov=cov, xy=xy, sigma0=s0, frames=np.asarray(rows))


def _tracking_result(dataset: Dataset, name: str, key: str) -> Trajectories:
    """``results/tracking/<name>.npz`` read back, or a :class:`DatasetError` when another run
    wrote it: a run stopped after its results and before its report leaves the report of the
    run before, whose key they must not pass for (files without a key, of earlier versions,
    are taken)."""
    arrays = dataset.load_result("tracking", name)
    if "key" in arrays and str(arrays["key"]) != key:
        raise DatasetError(f"results/tracking/{name}.npz: written by another run (key "
                           f"{arrays['key']}) than the report's ({key})")
    return Trajectories.from_arrays(arrays)


class _Checkpoint:
    """The finished chunks of one tracking run, kept in ``results/tracking/chunks/`` as they
    are taken, so that a run stopped mid-way (Ctrl-C, a lost worker, a machine shut down)
    resumes from them: :func:`mocaplab.tracking.track`'s ``checkpoint``.  A chunk file
    carries the run's key; one of another run is computed again, and a ``force``d run
    (``resume=False``) computes every chunk."""

    folder = "results/tracking/chunks"

    def __init__(self, dataset, key: str, *, resume: bool = True):
        self.dataset, self.key, self.resume = dataset, key, resume
        self.resumed, self.names = 0, set()

    def load(self, name: str) -> Trajectories | None:
        rel = f"{self.folder}/{name}"
        if not self.resume or not self.dataset.has_arrays(rel):
            return None
        try:
            arrays = self.dataset.load_arrays(rel)
            if str(arrays.pop("key", "")) != self.key:
                return None
            traj = Trajectories.from_arrays(arrays)
        except (DatasetError, KeyError, ValueError):  # cut short or of another version
            return None
        self.names.add(name)
        self.resumed += 1
        return traj

    def save(self, name: str, traj: Trajectories) -> None:
        self.dataset.save_arrays(f"{self.folder}/{name}", {**traj.to_arrays(),
                                                          "key": np.array(self.key)})
        self.names.add(name)

    def clear(self) -> None:
        """The run's results are saved: its chunks, and those runs stopped before it left
        (``chunk-*.npz``, the tracking stage's own), are removed."""
        for name in self.names:
            self.dataset.remove_arrays(f"{self.folder}/{name}")
        if isinstance(self.dataset, Dataset):
            folder = self.dataset.root / self.folder
            if folder.is_dir():
                for f in folder.glob("chunk-*.npz"):
                    f.unlink(missing_ok=True)
                if not any(folder.iterdir()):
                    folder.rmdir()


def tracking_warnings(traj: Trajectories, n_start: int) -> list[str]:
    """Why a tracking result is poor, in words (empty list: nothing to say)."""
    out = []
    if n_start == 0:
        out.append("no points to track: the surface of the start frame is empty")
        return out
    surv = traj.survival()
    if traj.n_frames > 1 and surv[-1] < 0.25:
        out.append(f"only {100 * surv[-1]:.0f} % of the points reach the last frame: large "
                   "motions or occlusions (try a larger TrackingConfig.radius), or a frame rate "
                   "too low for the motion")
    return out


def run_tracking(dataset: Dataset, config: TrackingStageConfig = TrackingStageConfig(), *,
                 executor=None, progress: bool = False) -> dict:
    """Track every point of the start frame's surface through the sequence (section 2.3).

    Reads the cloud saved by :func:`run_surface` for ``config.start`` and the
    calibrated rig; frames are read as the tracking needs them.  Saves
    ``results/tracking/trajectories.npz`` (every trajectory as tracked) and
    ``results/tracking/filtered.npz`` (after the filters), and the TRC
    export.  A rerun with unchanged inputs (config, rig, cloud, images)
    returns the saved report.

    Parameters
    ----------
    dataset : Dataset
    config : TrackingStageConfig
    executor : concurrent.futures.Executor, optional
        Runs the chunks of points in parallel (results do not depend on it):
        each task reads its frames from the dataset and, for a dataset folder,
        writes its trajectories there (:func:`mocaplab.engine.results_in`).
    progress : bool

    Returns
    -------
    dict
        The report (also ``results/reports/tracking.json``): survival per
        frame, why trajectories ended, how many were lost for a few frames and
        found again, what each filter removed, warnings.
    """
    meta = dataset.load_meta()
    if not dataset.has_rig(config.rig):
        raise DatasetError(f"{config.rig} not found: run the calibration stage first")
    name = f"frame{config.start:06d}"
    if not dataset.has_arrays(f"results/surface/{name}"):
        raise DatasetError(f"results/surface/{name}.npz not found: run the surface stage for "
                           f"frame {config.start} first (run_surface)")
    rig = dataset.load_field_rig(dataset.load_rig(config.rig))
    stop = meta.frame_count if config.stop is None else config.stop
    if not 0 <= config.start < stop <= meta.frame_count:
        raise ConfigError(f"start, stop: expected 0 <= start < stop <= {meta.frame_count} "
                          f"(the dataset's frames), got {config.start}, {stop}")
    saved = dataset.load_result("surface", name)
    cloud = Cloud.from_arrays(saved)
    frames = DatasetFrames(dataset)
    try:
        keyfile = dataset.load_json(config.keypoints)
    except DatasetError:
        keyfile = None
    key = _key({"tracking": asdict(config.tracking), "filters": asdict(config.filters),
                "new": [config.new_every, asdict(config.matching), config.mask_threshold],
                "keypoints": keyfile,
                "rig": rig_to_dict(rig), "cloud": str(saved.get("key", "")),
                "rows": [config.start, stop], "fps": meta.fps,
                "images": dataset.input_fingerprint("frames")})
    old = saved_report(dataset, "tracking", key, force=config.force, reads_back=lambda: [
        _tracking_result(dataset, n, key)
        for n in ("trajectories", "filtered", *(["keypoints"] if keyfile is not None else []))])
    if old is not None:
        # exports asked for now that the saved run did not write (a file there already is
        # another run's, of other trajectories), or that are gone: from its trajectories
        trc, c3d = (ask and (f"tracking/trajectories.{ext}" not in old.get("exports", [])
                             or not dataset.has_export(f"tracking/trajectories.{ext}"))
                    for ask, ext in ((config.trc, "trc"), (config.c3d, "c3d")))
        if trc or c3d:
            kept = Trajectories.from_arrays(dataset.load_result("tracking", "filtered"))
            done, said = tracking_exports(dataset, kept, trc=trc, c3d=c3d)
            old = {**old, "exports": [*old.get("exports", []),
                                      *(d for d in done if d not in old.get("exports", []))],
                   "warnings": [*old.get("warnings", []),
                                *(w for w in said if w not in old.get("warnings", []))]}
            dataset.save_report("tracking", old)
        return old
    from .images import pad_mask, stack_padded

    # the key points file checked before the tracking it would otherwise end, unsaved
    keypoints = _load_keypoints(dataset, config.keypoints, len(rig))
    if keypoints is not None and not config.start <= keypoints[0] < stop - 1:
        raise ConfigError(f"{config.keypoints}: frame {keypoints[0]}: expected one of the tracked "
                          f"frames {config.start}..{stop - 2} (the key points are tracked from it "
                          "to the next)")
    # every camera's last frame read before the tracking: a video whose header overstates
    # its length (or a cut last image) would otherwise end the run there, every chunk with it
    for c in meta.cameras:
        dataset.frame(c, stop - 1)
    t0 = time.perf_counter()
    tpl = default_template(len(rig))
    masks = (None if config.mask_threshold is None
             else DatasetMasks(dataset, threshold=config.mask_threshold))
    if masks is not None:  # the background models once, saved for every task
        for c in meta.cameras:
            dataset.background(c)
    # the chunks' trajectories come back through the dataset, not the executor's wire
    executor = results_in(dataset, executor, "results/tracking/tasks", Trajectories)
    checkpoint = _Checkpoint(dataset, key, resume=not config.force)
    run = dict(template=tpl, stop=stop, fps=meta.fps, config=config.tracking, masks=masks,
               executor=executor, progress=progress, checkpoint=checkpoint)
    stored: list[str] = []  # the surface maps this run writes for its tasks, removed at its end

    def surfaces(points: np.ndarray, k: int):
        """With ``TrackingConfig.own_surface``: the template image's surface maps of frame
        ``k`` from ``points`` (C, M, 2), stored in the dataset once when the tasks run
        elsewhere (a task then carries their path, not their pixels)."""
        if not config.tracking.own_surface:
            return None
        maps = SurfaceMaps.measure(rig, points, tpl, np.shape(frames(k)[tpl]),
                                   config.tracking.surface_jump)
        if executor is None or not isinstance(dataset, Dataset):
            return maps
        relpath = f"results/tracking/surfaces/frame-{k:05d}"
        maps = maps.store(dataset, relpath)
        stored.append(relpath)
        return maps

    def track_few(points: np.ndarray, k: int, live: np.ndarray, seen) -> Trajectories:
        """Track ``points`` (C, M, 2) from frame ``k``.  Fewer than the agreement test needs
        to estimate its variance factors (``TrackingConfig.min_calibration``) go with as
        many of the live tracks ``live`` (C, L, 2) of frame ``k``, spread over them, whose
        trajectories are dropped: the test is then calibrated as the main pass's is, not
        taken at one sigma."""
        need = config.tracking.min_calibration
        M = points.shape[1]
        ok = np.nonzero(np.all(np.isfinite(live[tpl]), axis=1))[0]
        if M >= need or not len(ok):
            return track(frames, rig, points, start=k, surface=seen, **run)
        extra = ok[np.linspace(0, len(ok) - 1, min(len(ok), 2 * need)).astype(int)]
        both = np.concatenate([points, live[:, extra]], axis=1)
        return track(frames, rig, both, start=k, surface=seen, **run).take(np.arange(M))

    try:
        traj = track(frames, rig, cloud.xy, start=config.start,
                     surface=surfaces(cloud.xy, config.start), **run)
        all_rows = np.arange(config.start, stop)
        parts, new_counts = [traj], []
        if config.new_every:
            for k in range(config.start + config.new_every, stop - 1, config.new_every):
                row = k - config.start
                live = np.concatenate([p.xy[row] for p in parts], axis=1)
                mask = (None if config.mask_threshold is None else dataset.foreground_mask(
                    meta.cameras[tpl], k, threshold=config.mask_threshold))
                images = stack_padded(frames(k))
                new = uncovered_points(images, rig, live, template=tpl,
                                       mask=None if mask is None else pad_mask(
                                           mask, images.shape[1:]),
                                       config=config.matching)
                new_counts.append({"frame": k, "points": int(new.shape[1])})
                if new.shape[1]:  # their patches weigh the surface the live tracks and they see
                    seen = surfaces(np.concatenate([live, new], axis=1), k)
                    parts.append(_pad_rows(track_few(new, k, live, seen), all_rows))
            traj = Trajectories.concatenate(parts)
        if keypoints is not None:
            kf, names, kxy = keypoints
            row = kf - config.start
            live = cloud.xy if row == 0 else np.concatenate([p.xy[row] for p in parts], axis=1)
            seen = surfaces(np.concatenate([live, kxy], 1) if row else live, kf)
            keys = _pad_rows(track_few(kxy, kf, live, seen), all_rows)
            dataset.save_result("tracking", "keypoints", {**keys.to_arrays(), "key": np.array(key),
                                                           "names": np.array(names)})
    finally:
        for relpath in stored:  # only a folder dataset stores them
            dataset.remove_arrays(relpath)
        if stored and not any((dataset.root / "results/tracking/surfaces").iterdir()):
            (dataset.root / "results/tracking/surfaces").rmdir()  # the folder made for them
    seconds = round(time.perf_counter() - t0, 2)
    kept, filt = filter_trajectories(traj, config.filters)
    dataset.save_result("tracking", "trajectories", {**traj.to_arrays(), "key": np.array(key)})
    dataset.save_result("tracking", "filtered", {**kept.to_arrays(), "key": np.array(key)})
    checkpoint.clear()
    exports, export_warnings = tracking_exports(dataset, kept, trc=config.trc, c3d=config.c3d)
    ended = np.bincount(traj.status, minlength=len(STATUS))
    report = {"stage": "tracking", "key": key, "points": len(traj), "start_points": len(cloud),
              "frames": [config.start, stop],
              "seconds": seconds,
              # chunks of points taken from a run of this key stopped before its end
              "resumed_chunks": checkpoint.resumed,
              "survival": [round(float(x), 4) for x in traj.survival()],
              "survival_filtered": [round(float(x), 4) for x in kept.survival()],
              "ended": {STATUS[i]: int(n) for i, n in enumerate(ended) if n},
              # lost for a few frames and found again (TrackingConfig.pause)
              "found_again": int(np.count_nonzero(kept.gaps())),
              "filters": filt.to_dict(),
              "new_points": new_counts,
              "keypoints": ({n: [None if not np.isfinite(p).all() else [round(float(v), 5)
                                                                       for v in p]
                                 for p in keys.xyz[:, i]] for i, n in enumerate(keypoints[1])}
                            if keypoints is not None else {}),
              "median_sigma_mm": (float(1e3 * np.nanmedian(np.sqrt(np.trace(
                  kept.cov, axis1=-2, axis2=-1)))) if kept.tracked.any() else None),
              "exports": exports,
              "warnings": tracking_warnings(traj, len(cloud)) + export_warnings}
    dataset.save_report("tracking", report)
    return report


@dataclass(frozen=True)
class FittingStageConfig:
    clicks: str = "clicks.json"   # the clicked joints (the joint placer, or the studio's simulated)
    trajectories: str = "filtered"  # results/tracking/<this>.npz: the tracked points fitted to
    sequence: SequenceConfig = field(default_factory=lambda: SequenceConfig())
    model: str | None = None      # a body model TOML (default: the packaged adult)
    rig: str = "rig.json"
    bvh: bool = True              # exports/fitting/motion.bvh
    glb: bool = True              # exports/fitting/body.glb: the skinned model and its motion
    meshes: bool = True           # exports/fitting/meshes/frameNNNNNN.ply: the model per frame
    joints: bool = True           # exports/fitting/joints.trc and .c3d (with the biomech extra)
    force: bool = False


def fitting_warnings(per_frame: list, body_residuals: dict, n_points: int) -> list[str]:
    """Why a fit is poor, in words (empty list: nothing to say)."""
    out = []
    failed = [i for i, f in enumerate(per_frame) if not f["success"]]
    if failed:
        out.append(f"{len(failed)} of {len(per_frame)} frames did not converge "
                   f"(rows {failed[:8]}{'...' if len(failed) > 8 else ''})")
    rms = (body_residuals.get("attractors") or {}).get("rms_sigma")
    if rms is not None and rms > 2.0:
        out.append(f"the surface points sit {rms:.1f} sigma from the fitted model on average: "
                   "a poor initial posture (check the clicks) or a body the model cannot take")
    if n_points < 200:
        out.append(f"only {n_points} tracked points in the clicked frame: the shape is weakly "
                   "determined")
    return out


def _mesh_ply(balls, transforms, threshold: float, groups) -> bytes:
    """The fitted model's surface in one frame (its per-part isosurfaces) as PLY bytes (a task
    of :func:`run_fitting`)."""
    from .body.mesh import isosurface
    from .export import ply_bytes

    iso = isosurface(balls, transforms, threshold, groups=groups)
    return ply_bytes(iso.vertices, faces=iso.faces)


def run_fitting(dataset: Dataset, config: FittingStageConfig = FittingStageConfig(), *,
                executor=None, progress: bool = False) -> dict:
    """Fit the body model to the tracked sequence from the clicked joints (section 4).

    Reads the calibrated rig, the tracking stage's trajectories and the
    clicks file (``clicks.json``: written by the joint placer, or by the
    studio as simulated clicks); saves ``results/fitting/motion.npz`` (the
    body: lengths, shape, radii; the motion of every frame),
    ``results/fitting/reacquired.npz`` (the trajectories with the points the
    fitted model re-acquired, :mod:`mocaplab.fitting.reacquire`), and the exports:
    the motion as BVH, the skinned layered skin with its animation as glTF,
    the fitted model of every frame as a PLY mesh.  A rerun with unchanged
    inputs returns the saved report.

    Parameters
    ----------
    dataset : Dataset
    config : FittingStageConfig
    executor : concurrent.futures.Executor, optional
        Fits the frames in parallel (results do not depend on it).
    progress : bool

    Returns
    -------
    dict
        The report (also ``results/reports/fitting.json``): lengths and shape
        by name, per-frame success and residuals, the body fit's cost per
        round and residuals by type, warnings.
    """
    from .body.model import default_model, load_model
    from .fitting.initial import clicks_from_dict
    from .fitting.layout import BodyState
    from .fitting.sequence import fit_sequence

    meta = dataset.load_meta()
    if not dataset.has_rig(config.rig):
        raise DatasetError(f"{config.rig} not found: run the calibration stage first")
    if not dataset.has_arrays(f"results/tracking/{config.trajectories}"):
        raise DatasetError(f"results/tracking/{config.trajectories}.npz not found: run the "
                           "tracking stage first (run_tracking)")
    try:
        clicks_doc = dataset.load_json(config.clicks)
    except DatasetError:
        raise DatasetError(f"{config.clicks} not found: click the key joints in one frame "
                           "(mocaplab.widgets.JointPlacer) and save them, or write the file "
                           "(mocaplab.fitting.initial.clicks_to_dict)") from None
    rig = dataset.load_field_rig(dataset.load_rig(config.rig))
    clicks = clicks_from_dict(clicks_doc, list(rig.names), source=config.clicks)
    model_path = None if config.model is None else Path(getattr(dataset, "root", ".")) / config.model
    model = default_model() if model_path is None else load_model(model_path)
    # the packaged model is an input too: a fit saved before an upgrade changed it is stale
    model_bytes = (resources.files("mocaplab.body").joinpath("data/human.toml").read_bytes()
                   if model_path is None else model_path.read_bytes())
    try:
        tracking_key = dataset.load_report("tracking").get("key")
    except DatasetError:
        tracking_key = None
    key = _key({"sequence": asdict(config.sequence), "clicks": clicks_doc,
                "trajectories": config.trajectories, "tracking": tracking_key,
                "model": hashlib.sha256(model_bytes).hexdigest(),
                "rig": rig_to_dict(rig), "exports": [config.bvh, config.glb, config.meshes]})
    old = saved_report(dataset, "fitting", key, force=config.force, reads_back=lambda: (
        BodyState.from_arrays(dataset.load_result("fitting", "motion"))))
    if old is not None:
        return old
    traj = Trajectories.from_arrays(dataset.load_result("tracking", config.trajectories))
    seq = fit_sequence(model, list(rig), traj, clicks, config.sequence, executor=executor,
                       masks=DatasetMasks(dataset), images=DatasetFrames(dataset),
                       progress=progress)
    st = seq.state
    if seq.trajectories is not None:
        dataset.save_result("fitting", "reacquired", seq.trajectories.to_arrays())
    sk = model.skeleton
    dataset.save_result("fitting", "motion", {
        **st.to_arrays(), "frames": seq.frames, "dof_names": np.array(sk.dof_names),
        "part_names": np.array(sk.part_names), "shape_names": np.array(model.shape_names),
        "initial_theta": seq.initial.theta, "world_from_fit": seq.world_from_fit})
    exports = []
    if config.bvh:
        from .export import bvh_text

        dataset.save_export("fitting/motion.bvh", bvh_text(sk, st.theta, st.scales,
                                                          fps=meta.fps).encode())
        exports.append("fitting/motion.bvh")
    if config.glb:
        from .body.skin import layered_skin
        from .export import glb_bytes

        skin = layered_skin(model, st.theta[0], st.scales, st.shape, radii=st.model_radii(model))
        dataset.save_export("fitting/body.glb", glb_bytes(skin, sk, st.theta, st.scales,
                                                          fps=meta.fps))
        exports.append("fitting/body.glb")
    if config.meshes:  # the frames' isosurfaces in parallel through the executor
        balls = model.metaballs(st.scales, st.shape, st.model_radii(model))
        groups = [[p] for p in range(len(sk.parts))]
        jobs = [(balls, model.part_transforms(st.theta[k], st.scales), model.threshold, groups)
                for k in range(len(seq.frames))]
        for f, ply in zip(seq.frames, map_tasks(executor, _mesh_ply, jobs), strict=True):
            dataset.save_export(f"fitting/meshes/frame{int(f):06d}.ply", ply)
        exports.append(f"fitting/meshes/ ({len(seq.frames)} frames)")
    done, joint_warnings = (fitting_exports(dataset, sk, st, seq.world_from_fit, seq.frames, meta.fps)
                            if config.joints else ([], []))
    exports += done
    body = seq.body
    report = {"stage": "fitting", "key": key, "frames": [int(seq.frames[0]),
                                                          int(seq.frames[-1]) + 1],
              "clicked_frame": clicks.frame, "clicks_note": clicks.note,
              "seconds": seq.seconds, "seconds_by_step": seq.steps,
              "lengths_m": {p: round(float(v), 4) for p, v in
                            zip(sk.part_names, sk.bone_lengths(st.scales), strict=True)},
              "shape": {n: round(float(v), 4) for n, v in
                        zip(model.shape_names, st.shape, strict=True)},
              "body_fit": {"success": body.success, "message": body.message,
                           "cost": [round(c, 3) for c in body.cost],
                           "residuals": body.residuals, "outliers": body.outliers,
                           "seconds": body.seconds},
              "per_frame": seq.per_frame, "exports": exports,
              "functional_joints": seq.functional,
              "hidden_frames": {} if seq.hidden is None else {
                  name: [int(f) for f in seq.frames[seq.hidden[:, d]]]
                  for d, name in enumerate(sk.dof_names) if seq.hidden[:, d].any()},
              "reacquired": None if seq.reacquired is None else int(seq.reacquired.sum()),
              "warnings": fitting_warnings(seq.per_frame, body.residuals,
                                           int(np.isfinite(traj.xyz[clicks.frame - int(
                                               traj.frames[0])]).all(1).sum()))}
    report["warnings"] += joint_warnings
    dataset.save_report("fitting", report)
    return report
