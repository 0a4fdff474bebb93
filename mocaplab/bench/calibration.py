"""Benchmark of the reference-bar calibration (section 2.1) against the studio's true rig.

The calibration runs on 80 % of the bar positions; every fifth position is
held out and triangulated with the calibrated rig, with the true rig (the
limit the detections allow) and with aniposelib's rig from the same
starting cameras.
"""

from __future__ import annotations

import time

import numpy as np

from data_synth import StudioTruth

from ..calibration import (
    CalibrationConfig,
    bar_observations,
    calibrate_bar,
    detect_targets,
    perturbed_rig,
)
from ..dataset import Dataset
from ..evaluate import bar_aligned_rms, camera_error, length_rms, wand_score
from ..geometry import intersect
from .data import default_dataset
from .figures import Figure
from .peers import anipose_bundle_adjust

__all__ = ["bench_calib"]


def _check_bars(rig, obs, sigma_px):
    """Triangulated check targets (P, 2, 3), their covariances (P, 2, 3, 3) and bar lengths (P,)."""
    C = len(rig)
    res = intersect(rig, obs.xy.reshape(C, -1, 2), sigma_px=sigma_px)
    X = res.xyz.reshape(-1, 2, 3)
    cov = res.cov.reshape(-1, 2, 3, 3)
    L = np.linalg.norm(X[:, 0] - X[:, 1], axis=1)
    return X, cov, L


def _detector_errors(detections, bar) -> np.ndarray:
    """2-D errors (M, 2) of the accepted candidates nearest to visible true targets (within 1.5 px)."""
    errs = []
    for p, per_cam in enumerate(detections):
        for c, det in enumerate(per_cam):
            acc = det.accepted
            for k in range(2):
                if bar["state"][c, p, k] == 0 and len(acc):
                    d = acc - bar["projections"][c, p, k]
                    j = np.argmin(np.hypot(*d.T))
                    if np.hypot(*d[j]) < 1.5:
                        errs.append(d[j])
    return np.array(errs)


def _interior_figures(cal, true, names) -> list[Figure]:
    """Focal length, principal point and distortion of every camera against the truth."""
    f_pct, f_ratio, pp, pp_ratio, dist_rms, dist_ratio = [], [], [], [], [], []
    for name in names:
        err = camera_error(cal.rig[name], true[name])
        f_pct.append(err.focal_pct)
        f_ratio.append(abs(err.focal_px) / cal.std_of(name, "f"))
        for e, q in zip(err.principal_point_px, ("cx", "cy"), strict=True):
            pp.append(abs(e))
            pp_ratio.append(abs(e) / cal.std_of(name, q))
        dist_rms.append(err.distortion_rms_px)
        for i, q in enumerate(("k1", "k2", "p1", "p2")):
            if f"{name}.{q}" in cal.param_names:
                dist_ratio.append(abs(err.distortion[i]) / cal.std_of(name, q))
    return [
        Figure("focal_error_pct_max", max(f_pct), "%", "<= 0.1"),
        Figure("focal_error_over_sigma_max", max(f_ratio), "sigma", "<= 3"),
        Figure("principal_point_error_px_max", max(pp), "px", "<= 0.5"),
        Figure("principal_point_error_over_sigma_max", max(pp_ratio), "sigma", "<= 3"),
        Figure("distortion_difference_rms_px_max", max(dist_rms), "px", "<= 0.1",
               note="difference of the distortion displacement over a 24x18 grid, worst camera"),
        Figure("distortion_error_over_sigma_max", max(dist_ratio), "sigma", "<= 3",
               note="k1, k2, p1, p2 of every camera"),
    ]


def _predicted_length_precision(cal, obs, sigma_px, X, L):
    """Predicted variance of each check bar's length (P,): from image noise and from the cameras.

    The cameras' part propagates their covariance through central
    differences of the lengths in every adjusted parameter.
    """
    _, cov, _ = _check_bars(cal.rig, obs, sigma_px)
    u = (X[:, 0] - X[:, 1]) / L[:, None]
    var_img = np.einsum("pi,pij,pj->p", u, cov[:, 0] + cov[:, 1], u)
    n = len(cal.param_names)
    dL = np.zeros((len(L), n))
    for j in range(n):
        h = np.zeros(n)
        h[j] = 0.1 * cal.param_std[j]
        Lp = _check_bars(perturbed_rig(cal, h), obs, sigma_px)[2]
        Lm = _check_bars(perturbed_rig(cal, -h), obs, sigma_px)[2]
        dL[:, j] = (Lp - Lm) / (2 * h[j])
    var_cam = np.einsum("pi,ij,pj->p", dL, cal.cov_cameras, dL)
    return var_img, var_cam


def bench_calib(dataset: Dataset | None) -> list[Figure]:
    """Reference-bar calibration against the studio's true rig, and aniposelib beside it."""
    ds = dataset or default_dataset(progress=False)
    # aniposelib draws from NumPy's legacy generator: a RandomState of this
    # seed draws the same samples the published figures were measured with
    peer_rng = np.random.RandomState(0)
    meta = ds.load_meta()
    images = ds.load_frames(kind="calibration")
    bar = ds.load_arrays("truth/bar")
    true = StudioTruth.load(ds).rig
    P, C = images.shape[:2]
    focal = float(meta.extra.get("focal_guess", true[0].fx))
    figs = []

    # 1. the detector's own noise
    det = [[detect_targets(images[p, c]) for c in range(C)] for p in range(P)]
    errs = _detector_errors(det, bar)
    sigma_px = float(np.sqrt(np.mean(errs**2)))  # per coordinate
    figs.append(Figure("detector_centroid_rms_px", float(np.sqrt(np.mean(np.sum(errs**2, 1)))),
                       "px", note=f"2-D error of {len(errs)} visible targets vs true projections; "
                                  f"per coordinate {sigma_px:.4f} px is the a-priori sigma"))

    # 2. calibrate on 80 % of the positions, hold out every fifth
    check = np.arange(P) % 5 == 2
    train = ~check
    cfg = CalibrationConfig(sigma_px=sigma_px)
    t0 = time.perf_counter()
    out = calibrate_bar(images[train], meta.bar_length, meta.cameras, focal=focal, config=cfg)
    t_train = time.perf_counter() - t0
    cal = out.calibration
    figs.append(Figure("sigma0", cal.sigma0, "", "0.8-1.2",
                       note=f"a-priori sigma {sigma_px:.4f} px; {int(cal.rejected.sum())} "
                            "observations rejected by data snooping"))
    rms = cal.reprojection_rms()
    reprojection_rms = float(np.sqrt(np.mean(np.square(list(rms.values())))))
    figs.append(Figure("reprojection_rms_px", reprojection_rms, "px",
                       note=", ".join(f"{k} {v:.4f}" for k, v in rms.items())))

    # 3. interior orientation against the truth
    figs += _interior_figures(cal, true, meta.cameras)

    # 4. check positions: calibrated rig vs true rig on the same detections
    acc = [[d.accepted for d in det[p]] for p in np.nonzero(check)[0]]
    obs_c = bar_observations(acc, meta.bar_length, meta.cameras, rig=cal.rig)
    truth_X = bar["targets"][check]
    X_ours, _, L_ours = _check_bars(cal.rig, obs_c, sigma_px)
    # the true rig lives in world coordinates; same matching, same detections
    obs_t = bar_observations(acc, meta.bar_length, meta.cameras, rig=true)
    X_lim, _, L_lim = _check_bars(true, obs_t, sigma_px)
    ok = np.isfinite(L_ours)
    bar_rms = length_rms(L_ours, meta.bar_length)
    lim_rms = length_rms(L_lim, meta.bar_length)
    ours3d = 1000 * bar_aligned_rms(X_ours, truth_X)
    figs += [
        Figure("check_3d_rms_mm", ours3d, "mm",
               note=f"{ok.sum()} check positions after a similarity transform to the truth"),
        Figure("check_bar_length_rms_mm", 1000 * bar_rms, "mm"),
        Figure("check_wand_score", wand_score(L_ours), "%"),
        Figure("limit_check_3d_rms_mm", 1000 * bar_aligned_rms(X_lim, truth_X), "mm",
               note="same detections triangulated with the true rig"),
        Figure("limit_check_bar_length_rms_mm", 1000 * lim_rms, "mm"),
        Figure("check_bar_length_rms_over_limit", bar_rms / lim_rms, "x", "<= 1.2"),
    ]

    # 5. honest precision of the check bar lengths: image noise and camera covariance
    var_img, var_cam = _predicted_length_precision(cal, obs_c, sigma_px, X_ours, L_ours)
    predicted = np.sqrt(np.mean((var_img + var_cam)[ok]))
    figs.append(Figure("check_bar_length_empirical_over_predicted", bar_rms / predicted, "x",
                       "0.7-1.4", note=f"predicted {1000 * predicted:.3f} mm "
                                       f"(cameras {1000 * np.sqrt(np.mean(var_cam[ok])):.3f} mm), "
                                       f"empirical {1000 * bar_rms:.3f} mm"))

    # 6. the peer, from the same starting cameras on the same observations
    peer = anipose_bundle_adjust(out.initial, out.observations.xy, meta.bar_length, rng=peer_rng)
    if peer.rig is None:
        figs.append(Figure("peer_check_3d_rms_mm", None, "mm", note=peer.note))
    else:
        X_peer, _, L_peer = _check_bars(peer.rig, bar_observations(
            acc, meta.bar_length, meta.cameras, rig=peer.rig), sigma_px)
        peer3d = 1000 * bar_aligned_rms(X_peer, truth_X)
        res = intersect(peer.rig, out.observations.xy.reshape(C, -1, 2))
        peer_rep = float(np.sqrt(np.nanmean(np.sum(res.residuals**2, -1))))
        figs += [
            Figure("check_3d_rms_mm_vs_peer", ours3d, "mm", f"< {peer3d:.6g}",
                   peer={"name": "aniposelib bundle_adjust_iter", "value": peer3d},
                   note="ours beside aniposelib's, same detections and starting cameras"),
            Figure("reprojection_rms_px_vs_peer", reprojection_rms, "px", f"< {peer_rep:.6g}",
                   peer={"name": "aniposelib bundle_adjust_iter", "value": peer_rep}),
            Figure("peer_check_bar_length_rms_mm", 1000 * length_rms(L_peer, meta.bar_length),
                   "mm"),
        ]

    # 7. speed: all positions, detection to adjustment
    t0 = time.perf_counter()
    calibrate_bar(images, meta.bar_length, meta.cameras, focal=focal, config=cfg)
    figs.append(Figure("wall_time_s", time.perf_counter() - t0, "s", "<= 10",
                       note=f"{C} cameras x {P} positions, detection to adjustment "
                            f"(training run: {t_train:.2f} s)"))
    return figs
