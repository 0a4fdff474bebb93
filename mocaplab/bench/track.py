"""Benchmark of the tracking (section 2.3) against the studio's true surface motion.

Frame 0's surface (measured as ``bench surface`` does, with the true rig) is
tracked through the sequence; every point's truth is the surface point its
template pixel sees in frame 0, followed through the frames by the studio
(each mesh triangle moves rigidly with its body part).  Beside ours, OpenCV's
pyramidal Lucas-Kanade runs in every camera from the same points, and its
tracks go through the same forward intersection.
"""

from __future__ import annotations

import time
from dataclasses import replace
from itertools import pairwise

import numpy as np

from data_synth import StudioTruth

from ..camera import Rig, default_template
from ..dataset import Dataset
from ..engine import open_executor
from ..geometry import intersect
from ..images import foreground_mask, median_background, subtract_background
from ..surface import SurfaceConfig, auto_seeds, measure
from ..tracking import TrackingConfig, Trajectories, filter_trajectories, track
from ..tracking.trajectories import FILTERED
from .data import default_dataset, processed_view
from .figures import Figure
from .memory import PeakMemory
from .peers import lucas_kanade

__all__ = ["bench_track"]

FALSE_M = 0.02  # a trajectory is false where its error exceeds this anywhere


class _Truth:
    """True positions of the tracked surface points in every frame and camera."""

    def __init__(self, truth: StudioTruth, xy0: np.ndarray, template: int, rows: np.ndarray):
        meta = truth.meta
        parity = meta.parity if meta.interlaced else 0
        src = processed_view(meta, template, int(rows[0]))
        tri, bary, _ = truth.surface_points(src, xy0[template])
        self.xyz = np.stack([truth.pose_surface_points(tri, bary, int(k), parity) for k in rows])
        C = len(meta.cameras)
        self.visible = np.ones(xy0.shape[1], bool)
        self.xy = np.full((len(rows), C, xy0.shape[1], 2), np.nan)
        for i, k in enumerate(rows):
            for c in range(C):
                cr = truth.correspond(src, xy0[template], processed_view(meta, c, int(k)))
                self.visible &= cr.visible
                self.xy[i, c] = cr.xy
        self.fps = meta.fps

    def errors(self, traj: Trajectories) -> np.ndarray:
        """(T, N) 3-D error of every tracked position (NaN where not tracked)."""
        return np.linalg.norm(traj.xyz - self.xyz, axis=-1)


def _false(err: np.ndarray) -> np.ndarray:
    """(N,) the trajectory's error exceeds FALSE_M in some frame."""
    return np.nanmax(np.where(np.isfinite(err), err, 0.0), axis=0) > FALSE_M


def _lk_tracks(frames: np.ndarray, rig: Rig, xy0: np.ndarray, template: int, fps: float
               ) -> Trajectories:
    """OpenCV pyramidal LK frame to frame in every camera, the same unweighted intersection rule
    (the template camera and at least one other), no filters."""
    T, C = frames.shape[:2]
    N = xy0.shape[1]
    xy = np.full((T, C, N, 2), np.nan)
    xy[0] = xy0
    for c in range(C):
        alive = np.all(np.isfinite(xy0[c]), axis=1)
        for k in range(1, T):
            idx = np.nonzero(alive)[0]
            if not len(idx):
                break
            p, ok = lucas_kanade(frames[k - 1, c], frames[k, c], xy[k - 1, c, idx],
                                 xy[k - 1, c, idx], max_level=3)
            xy[k, c, idx[ok]] = p[ok]
            alive[idx[~ok]] = False
    xyz = np.full((T, N, 3), np.nan)
    cov = np.full((T, N, 3, 3), np.nan)
    s0 = np.full((T, N), np.nan)
    alive = np.ones(N, bool)
    for k in range(T):
        seen = np.all(np.isfinite(xy[k]), axis=-1)
        alive &= seen[template] & (seen.sum(0) >= 2)
        res = intersect(rig, np.where(alive[None, :, None], xy[k], np.nan), sigma_px=0.1)
        xyz[k, alive], cov[k, alive], s0[k, alive] = (res.xyz[alive], res.cov[alive],
                                                      res.sigma0[alive])
        alive &= np.isfinite(xyz[k, :, 0])
    return Trajectories(xyz, cov, xy, s0, np.zeros(N, np.int64), np.arange(T), fps, template)


def _round_trip(frames: np.ndarray, masks: np.ndarray, rig: Rig, xy0: np.ndarray, template: int,
                depth: int, config: TrackingConfig, true_xy: np.ndarray | None = None
                ) -> tuple[np.ndarray, ...]:
    """Template-camera round-trip error (N,) of ours and of LK: tracked over frames 0 .. depth,
    then tracked anew (no history) from where they arrived back over depth .. 0; and, with
    ``true_xy`` (N, 2) the points' true positions in frame ``depth``, how far each arrived
    there (N,), ours and LK's (else NaN)."""
    there = track(frames[: depth + 1], rig, xy0, template=template, config=config,
                  masks=masks[: depth + 1])
    back = track(frames[depth::-1], rig, there.xy[-1], template=template, config=config,
                 masks=masks[depth::-1])
    e_ours = np.linalg.norm(back.xy[-1, template] - xy0[template], axis=1)
    p = xy0[template].copy()
    ok = np.all(np.isfinite(p), axis=1)
    at_depth = np.full_like(p, np.nan)
    path = list(range(depth + 1)) + list(range(depth - 1, -1, -1))
    for i, (a, b) in enumerate(pairwise(path)):
        idx = np.nonzero(ok)[0]
        q, good = lucas_kanade(frames[a, template], frames[b, template], p[idx], p[idx],
                               max_level=3)
        p[idx[good]] = q[good]
        ok[idx[~good]] = False
        if i == depth - 1:
            at_depth = np.where(ok[:, None], p, np.nan)
    e_lk = np.where(ok, np.linalg.norm(p - xy0[template], axis=1), np.nan)
    if true_xy is None:
        true_xy = np.full_like(p, np.nan)
    f_ours = np.linalg.norm(there.xy[-1, template] - true_xy, axis=1)
    f_lk = np.linalg.norm(at_depth - true_xy, axis=1)
    return e_ours, e_lk, f_ours, f_lk


def _scores(traj: Trajectories, gt: _Truth) -> dict:
    """The trajectories against the truth, before and after the default filters."""
    kept, rep = filter_trajectories(traj)
    T = traj.n_frames
    started = np.isfinite(traj.xyz[0, :, 0])
    vis = gt.visible & started
    err = gt.errors(traj)
    err_kept = gt.errors(kept)
    e = err_kept[np.isfinite(err_kept)]
    false_before = _false(err) & started
    good = started & ~false_before
    removed_good = good & np.isin(kept.status, FILTERED)
    # predicted against empirical 3-D error, over the kept positions
    sig = np.sqrt(np.trace(kept.cov, axis1=-2, axis2=-1))
    fin = np.isfinite(err_kept) & np.isfinite(sig)
    return {
        "kept": kept, "report": rep, "started": started, "visible": vis, "err": err,
        "err_kept": err_kept, "e": e, "rms": float(np.sqrt(np.mean(e**2))),
        "survival": [float(np.mean(np.isfinite(kept.xyz[k, vis, 0]))) for k in range(T)],
        "false_before": false_before,
        "false_after": _false(err_kept) & kept.tracked.any(0),
        "good_removed": float(removed_good.sum() / max(good.sum(), 1)),
        "honesty": float(np.sqrt(np.mean(err_kept[fin] ** 2)) / np.sqrt(np.mean(sig[fin] ** 2))),
    }


def progressive_dataset(progress: bool = False) -> Dataset:
    """The default walk filmed progressively at 50 frames per second (full frames, 30 of them:
    0.6 s), synthesized into the cache the first time."""
    from data_synth import cached_dataset, preset

    cfg = preset("default").with_overrides({"name": "walk-default-progressive-50",
                                            "render": {"interlaced": False},
                                            "motion": {"fps": 50.0}})
    return cached_dataset(cfg, progress=progress)


def bench_track(dataset: Dataset | None) -> list[Figure]:
    """Track frame 0's surface through the sequence against the true surface motion; on the
    default dataset also the progressive 50 fps variant (figures named ``p50_...``)."""
    if dataset is not None:
        return _bench(dataset)
    figures = _bench(default_dataset(progress=False))
    return figures + _bench(progressive_dataset(), prefix="p50_", thin=2, full=False)


def _bench(ds: Dataset, *, prefix: str = "", thin: int = 1, full: bool = True) -> list[Figure]:
    """The figures of one dataset: every ``thin``-th point of frame 0's surface; ``full``: also
    the cost of half the points and the round trip (names start with ``prefix``)."""
    truth = StudioTruth.load(ds)
    meta = truth.meta
    images = ds.load_field()
    rig = ds.load_field_rig(truth.rig)
    tpl = default_template(len(rig))
    cfg = SurfaceConfig()
    mask = foreground_mask(images[:, tpl], 0)
    seeds = auto_seeds(images[0], rig, mask, config=cfg)
    cloud = measure(images[0], rig, mask=mask, seeds=seeds, config=cfg)
    xy0 = cloud.xy[:, ::thin]
    N = xy0.shape[1]
    T = len(images)
    rows = np.arange(T)
    config = TrackingConfig()
    backgrounds = [median_background(images[:, c]) for c in range(len(rig))]
    masks = np.array([[subtract_background(im, bg) for im, bg in zip(frame, backgrounds,
                                                                     strict=True)]
                      for frame in images])
    track(images[:2], rig, xy0[:, :20], template=tpl, config=config, masks=masks[:2])  # compile

    half = xy0[:, ::2]
    t_half = np.nan
    if full:
        with open_executor("processes", workers=2) as pool:
            t0 = time.perf_counter()
            track(images, rig, half, template=tpl, fps=meta.fps, config=config, masks=masks,
                  executor=pool)
            t_half = time.perf_counter() - t0
    with PeakMemory() as memory, open_executor("processes", workers=2) as pool:
        t0 = time.perf_counter()
        traj = track(images, rig, xy0, template=tpl, fps=meta.fps, config=config, masks=masks,
                     executor=pool)
        t_all = time.perf_counter() - t0
    peak = memory.peak / 2**20
    gt = _Truth(truth, xy0, tpl, rows)
    sc = _scores(traj, gt)
    kept, rep, started, vis = sc["kept"], sc["report"], sc["started"], sc["visible"]
    e, rms, surv = sc["e"], sc["rms"], sc["survival"]
    false_before, false_after, honesty = sc["false_before"], sc["false_after"], sc["honesty"]
    alive_last = np.isfinite(kept.xyz[-1, :, 0])
    v = kept.velocity()
    v_true = np.gradient(gt.xyz, 1.0 / meta.fps, axis=0)
    ve = np.linalg.norm(v - v_true, axis=-1)
    v_rms = float(np.sqrt(np.nanmean(ve[np.isfinite(ve)] ** 2)))

    lk = _lk_tracks(images, rig, xy0, tpl, meta.fps)
    err_lk = gt.errors(lk)
    e_lk = err_lk[np.isfinite(err_lk)]
    rms_lk = float(np.sqrt(np.mean(e_lk**2)))
    surv_lk = float(np.mean(np.isfinite(lk.xyz[-1, vis, 0])))
    false_lk = float(np.mean(_false(err_lk)[started]))
    lk_name = "opencv_pyramidal_lk"
    curve = ", ".join(f"{s:.2f}" for s in surv[:: max(1, T // 10)])
    kind = "field" if meta.interlaced else "frame"
    grid = "1-pixel grid" if thin == 1 else f"every {thin}th point of the 1-pixel grid"
    out = [
        Figure("points", N, "", note=f"frame 0 surface, {grid}, {T} {kind}s at "
                                     f"{meta.fps:g} fps, center {kind} template, the true rig"),
        Figure("survival_visible", surv[-1], "", ">= 0.85",
               peer={"name": lk_name, "value": surv_lk},
               note=f"of {int(vis.sum())} points whose true surface point stays visible in all "
                    f"cameras, the share tracked (after the filters) at the last frame; curve "
                    f"every {max(1, T // 10)} frames: {curve}"),
        Figure("survival_all", float(alive_last[started].mean()), "",
               note="every first-frame point, visible or not"),
        Figure("rms_3d_mm", 1e3 * rms, "mm", "<= 2", peer={"name": lk_name, "value": 1e3 * rms_lk},
               note="all kept positions against the true surface point, every frame"),
        Figure("median_3d_mm", 1e3 * float(np.median(e)), "mm",
               peer={"name": lk_name, "value": 1e3 * float(np.median(e_lk))}),
        Figure("rms_over_lk", rms / rms_lk, "x", "<= 0.5",
               note="at no lower survival: see survival_visible and its peer"),
        Figure("velocity_rms_mps", v_rms, "m/s", note="central differences against the true "
                                                       "surface velocity"),
        Figure("sigma_3d_empirical_over_predicted", honesty, "x", "0.7-1.5",
               note="RMS 3-D error over RMS predicted sigma, kept positions"),
        Figure("false_before_filters", float(false_before[started].mean()), "",
               peer={"name": lk_name, "value": false_lk},
               note=f"share of trajectories off by more than {1e3 * FALSE_M:.0f} mm in some "
                    "frame"),
        Figure("false_after_filters", float(np.mean(false_after[started])), "", "<= 0.005",
               note=f"filters: {rep.to_dict()}"),
        Figure("good_removed_by_filters", sc["good_removed"], "",
               "<= 0.05", note="share of true trajectories the filters truncated or removed"),
        Figure("wall_time_s", t_all, "s", "<= 60" if full else None,
               note=f"all {N} points over {T} frames, 2 worker processes"),
        Figure("peak_memory_mb", peak, "MB", note="largest resident size of the bench process "
                                                  "and its 2 workers together while they track "
                                                  "all points"),
    ]
    if full:
        sub = np.arange(0, N, max(1, N // 600))
        depth = min(5, T - 1)
        trip_ours, trip_lk, fwd_ours, fwd_lk = _round_trip(images, masks, rig, xy0[:, sub], tpl,
                                                           depth, config, gt.xy[depth, tpl, sub])
        both = np.isfinite(trip_ours) & np.isfinite(trip_lk)
        fwd = both & np.isfinite(fwd_ours) & np.isfinite(fwd_lk)
        out += [
            Figure("round_trip_median_px", float(np.median(trip_ours[both])), "px",
                   peer={"name": lk_name, "value": float(np.median(trip_lk[both]))},
                   note=f"template camera, frames 0..5 and back to 0 (ours: anew from frame 5), "
                        f"{int(both.sum())} points both tracked back (goal: no larger than the "
                        f"peer's)"),
            Figure("round_trip_over_lk", float(np.median(trip_ours[both]) /
                                               np.median(trip_lk[both])), "x", "<= 1"),
            Figure("round_trip_forward_error_px", float(np.median(fwd_ours[fwd])), "px",
                   peer={"name": lk_name, "value": float(np.median(fwd_lk[fwd]))},
                   note=f"the same points in frame {depth}, median distance from the truth "
                        f"where they arrived: what the round trip's consistency says about "
                        f"accuracy ({int(fwd.sum())} points)"),
            Figure("half_to_whole_cost", t_all / t_half, "x", "<= 2.2",
                   note=f"{N // 2 + N % 2} points took {t_half:.1f} s"),
        ]
        # the tracker without its two options (own_surface, model_error): what they buy
        plain = replace(config, own_surface=False, model_error=False)
        with open_executor("processes", workers=2) as pool:
            t0 = time.perf_counter()
            alt = track(images, rig, xy0, template=tpl, fps=meta.fps, config=plain, masks=masks,
                        executor=pool)
            t_alt = time.perf_counter() - t0
        so = _scores(alt, gt)
        how = "TrackingConfig(own_surface=False, model_error=False): without the two options"
        out += [
            Figure("plain_survival_visible", so["survival"][-1], "", ">= 0.85", note=how),
            Figure("plain_rms_3d_mm", 1e3 * so["rms"], "mm", "<= 2", note=how),
            Figure("plain_median_3d_mm", 1e3 * float(np.median(so["e"])), "mm", note=how),
            Figure("plain_sigma_3d_empirical_over_predicted", so["honesty"], "x", "0.7-1.5",
                   note=how),
            Figure("plain_false_after_filters", float(np.mean(so["false_after"][so["started"]])),
                   "", "<= 0.005", note=how),
            Figure("plain_good_removed_by_filters", so["good_removed"], "", "<= 0.05", note=how),
            Figure("plain_wall_time_s", t_alt, "s", "<= 60", note=how),
        ]
    return [replace(f, name=prefix + f.name) for f in out]
