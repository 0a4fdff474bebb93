"""``mocaplab bench``: figures of each stage against ground truth and peers.

A benchmark is a function ``bench_<stage>(dataset: Dataset | None) -> list[Figure]``
registered in :data:`BENCHES`.  Without a dataset it uses (and, the first
time, synthesizes) the default studio dataset; ``--dataset DIR`` runs it on
any studio dataset.  The JSON form (``--json``) is one object::

    {"bench": "synth", "dataset": "<name>", "machine": {"cores": 2},
     "figures": [{"name": ..., "value": ..., "unit": ..., "goal": "<= 120",
                  "met": true, "peer": {"name": ..., "value": ...}, "note": ...}]}

Figure names are snake_case and stable once published.  A figure that could
not be measured has ``"value": null, "met": false`` and a note.
"""

from __future__ import annotations

import os
import platform
import re
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np

from .dataset import Dataset
from .errors import ConfigError

__all__ = ["BENCHES", "Figure", "format_table", "goal_met", "run_bench"]


@dataclass
class Figure:
    """One measured figure, with its goal (``"<= 1.5"``, ``">= 0.9"``, ``"0.8-1.2"``)."""

    name: str
    value: float | None
    unit: str = ""
    goal: str | None = None
    met: bool | None = None
    peer: dict | None = None
    note: str | None = None

    def __post_init__(self):
        if self.value is not None:
            self.value = float(self.value)
            if not np.isfinite(self.value):
                self.note = (self.note + "; " if self.note else "") + f"not finite ({self.value})"
                self.value = None
        if self.goal is not None:
            self.met = False if self.value is None else goal_met(self.value, self.goal)

    def to_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None or k in ("value",)}


_GOAL = re.compile(r"^\s*(<=|>=|<|>)\s*([-+0-9.eE]+)\s*$")
_RANGE = re.compile(r"^\s*([-+0-9.eE]+)\s*-\s*([-+0-9.eE]+)\s*$")


def goal_met(value: float, goal: str) -> bool:
    """Whether ``value`` meets a goal written ``<= x``, ``>= x``, ``< x``, ``> x`` or ``a-b``."""
    m = _GOAL.match(goal)
    if m:
        op, x = m.group(1), float(m.group(2))
        return {"<=": value <= x, ">=": value >= x, "<": value < x, ">": value > x}[op]
    m = _RANGE.match(goal)
    if m:
        return float(m.group(1)) <= value <= float(m.group(2))
    raise ValueError(f"goal: expected '<= x', '>= x' or 'a-b', got {goal!r}")


def default_dataset(progress: bool = True) -> Dataset:
    """The default studio dataset (synthesized into the cache the first time)."""
    from data_synth import cached_dataset

    return cached_dataset("default", progress=progress)


# -- synth ------------------------------------------------------------------------------
def bench_synth(dataset: Dataset | None) -> list[Figure]:
    """The studio: synthesis time and size, and how true its correspondences are."""
    from data_synth import StudioTruth, preset, synthesize
    from data_synth.truth import ViewKey

    from .images import ncc, sample_patches

    figs = []
    if dataset is None:
        with tempfile.TemporaryDirectory(prefix="mocaplab-bench-") as tmp:
            t0 = time.perf_counter()
            ds = synthesize(Path(tmp) / "default", preset("default"), progress=False)
            seconds = time.perf_counter() - t0
            size = ds.size_on_disk()
        dataset = default_dataset(progress=False)
        figs.append(Figure("synthesis_time_s", seconds, "s", "<= 120",
                           note="default preset, fresh, 2 threads"))
    else:
        info = dataset.load_json("truth/studio.json")
        size = dataset.size_on_disk()
        figs.append(Figure("synthesis_time_s", info.get("seconds"), "s", "<= 120",
                           note="as recorded when the dataset was synthesized"))
    figs.append(Figure("dataset_size_mb", size / 1e6, "MB"))

    truth = StudioTruth.load(dataset)
    meta = truth.meta
    parity = meta.parity if meta.interlaced else None
    src = ViewKey("center" if "center" in meta.cameras else meta.cameras[0], 0, parity)
    imgs = dataset.load_field() if meta.interlaced else dataset.load_frames()
    mask = truth.body_mask(src)
    ys, xs = np.nonzero(mask)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(xs), min(4000, len(xs)), replace=False)
    xy = np.stack([xs[pick], ys[pick]], 1) + rng.uniform(-0.5, 0.5, (len(pick), 2))
    ci = truth.camera_index(src.camera)
    nccs, loops = [], []
    for c, name in enumerate(meta.cameras):
        if c == ci:
            continue
        dst = ViewKey(name, 0, parity)
        co = truth.correspond(src, xy, dst)
        v = co.visible
        a = sample_patches(imgs[0, ci], xy[v], 5)
        b = sample_patches(imgs[0, c], co.xy[v], 5)
        nccs.append(ncc(a, b))
        back = truth.correspond(dst, co.xy[v], src)
        loops.append(np.linalg.norm(back.xy - xy[v], axis=1)[back.visible])
    nccs = np.concatenate(nccs)
    loops = np.concatenate(loops)
    figs.append(Figure("true_correspondence_ncc_median", np.nanmedian(nccs), "", ">= 0.9",
                       note=f"11x11 patches at true positions, {len(nccs)} points, field of "
                            "frame 0 (motion between fields does not enter: same exposure)"))
    figs.append(Figure("correspondence_roundtrip_px_p99", np.percentile(loops, 99), "px",
                       "<= 0.005", note="center -> other camera -> center"))
    figs.append(Figure("correspondence_roundtrip_px_max", loops.max(), "px"))
    return figs


# -- calib ------------------------------------------------------------------------------
def _check_bars(rig, obs, sigma_px):
    """Triangulated check targets (P, 2, 3), their covariances and bar lengths."""
    from .geometry import intersect

    C = len(rig)
    res = intersect(rig, obs.xy.reshape(C, -1, 2), sigma_px=sigma_px)
    X = res.xyz.reshape(-1, 2, 3)
    cov = res.cov.reshape(-1, 2, 3, 3)
    L = np.linalg.norm(X[:, 0] - X[:, 1], axis=1)
    return X, cov, L


def _similarity_rms(X, truth) -> float:
    """3-D RMS of bar targets (P, 2, 3) after a similarity transform to the truth.

    Which target of a bar is "0" is a free choice of the matcher, so each bar's
    labelling is fitted too: first a similarity of the bar centres (they do
    not depend on it), then the nearer labelling per bar, then all targets.
    """
    from .evaluate import similarity_transform

    ok = np.isfinite(X).all(axis=(1, 2)) & np.isfinite(truth).all(axis=(1, 2))
    a, b = X[ok], truth[ok]
    s, R, t = similarity_transform(a.mean(1), b.mean(1))
    moved = s * a @ R.T + t
    keep = np.linalg.norm(moved - b, axis=2).sum(1)
    swap = np.linalg.norm(moved[:, ::-1] - b, axis=2).sum(1)
    a = np.where((swap < keep)[:, None, None], a[:, ::-1], a)
    s, R, t = similarity_transform(a.reshape(-1, 3), b.reshape(-1, 3))
    d = s * a.reshape(-1, 3) @ R.T + t - b.reshape(-1, 3)
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def _distortion_rms(est, true) -> float:
    """RMS over an image grid of the difference between two lenses' distortion displacements."""
    x, y = np.meshgrid(np.linspace(0, true.width - 1, 24), np.linspace(0, true.height - 1, 18))
    px = np.stack([x.ravel(), y.ravel()], 1)

    def shift(cam):
        return px - cam.undistort_pixels(px)

    d = shift(est) - shift(true)
    return float(np.sqrt(np.mean(np.sum(d**2, 1))))


def _anipose_peer(initial, obs, length):
    """aniposelib's iterative bundle adjustment from the same start, scaled by the bar."""
    try:
        from aniposelib.cameras import Camera as ACamera
        from aniposelib.cameras import CameraGroup
    except ImportError as e:
        return None, f"aniposelib not importable ({e}); pip install --no-deps aniposelib"
    from .camera import Camera, Rig
    from .rotations import matrix_from_rotvec

    cams = [ACamera(matrix=np.array(c.K), dist=np.zeros(5), size=c.size,
                    rvec=np.array(c.rotvec), tvec=np.array(c.tvec), name=c.name) for c in initial]
    group = CameraGroup(cams)
    C = len(initial)
    p2d = obs.xy.reshape(C, -1, 2).copy()
    np.random.seed(0)  # noqa: NPY002 (aniposelib samples points with numpy's global generator)
    err = group.bundle_adjust_iter(p2d, verbose=False)
    p3 = group.triangulate(p2d).reshape(-1, 2, 3)
    L = np.linalg.norm(p3[:, 0] - p3[:, 1], axis=1)
    scale = length / np.nanmean(L)
    rig = Rig(tuple(Camera.from_matrices(c.get_name(), initial[i].size, c.get_camera_matrix(),
                                         np.asarray(c.get_distortions(), float).ravel()[:5],
                                         matrix_from_rotvec(np.ravel(c.get_rotation())),
                                         np.asarray(c.get_translation(), float) * scale)
                    for i, c in enumerate(group.cameras)))
    return rig, float(err)


def bench_calib(dataset: Dataset | None) -> list[Figure]:
    """Reference-bar calibration against the studio's true rig, and aniposelib beside it."""
    from .calibration import (
        CalibrationConfig,
        bar_observations,
        calibrate_bar,
        detect_targets,
        perturbed_rig,
    )
    from .dataset import read_rig

    ds = dataset or default_dataset(progress=False)
    meta = ds.load_meta()
    images = ds.load_frames(kind="calibration")
    bar = ds.load_arrays("truth/bar")
    true = read_rig(ds.root / "truth" / "rig.json")
    P, C = images.shape[:2]
    focal = float(meta.extra.get("focal_guess", true[0].fx))
    figs = []

    # 1. the detector's own noise
    det = [[detect_targets(images[p, c]) for c in range(C)] for p in range(P)]
    errs = []
    for p in range(P):
        for c in range(C):
            acc = det[p][c].accepted
            for k in range(2):
                if bar["state"][c, p, k] == 0 and len(acc):
                    d = acc - bar["projections"][c, p, k]
                    j = np.argmin(np.hypot(*d.T))
                    if np.hypot(*d[j]) < 1.5:
                        errs.append(d[j])
    errs = np.array(errs)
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
    figs.append(Figure("reprojection_rms_px", float(np.sqrt(np.mean(np.square(list(rms.values()))))),
                       "px", note=", ".join(f"{k} {v:.4f}" for k, v in rms.items())))

    # 3. interior orientation against the truth
    f_pct, f_ratio, pp, pp_ratio, dist_rms, dist_ratio = [], [], [], [], [], []
    for name in meta.cameras:
        est, tru = cal.rig[name], true[name]
        ef = est.fx - tru.fx
        f_pct.append(abs(ef) / tru.fx * 100)
        f_ratio.append(abs(ef) / cal.std_of(name, "f"))
        for q in ("cx", "cy"):
            e = getattr(est, q) - getattr(tru, q)
            pp.append(abs(e))
            pp_ratio.append(abs(e) / cal.std_of(name, q))
        dist_rms.append(_distortion_rms(est, tru))
        for i, q in enumerate(("k1", "k2", "p1", "p2")):
            if f"{name}.{q}" in cal.param_names:
                dist_ratio.append(abs(est.dist[i] - tru.dist[i]) / cal.std_of(name, q))
    figs += [
        Figure("focal_error_pct_max", max(f_pct), "%", "<= 0.1"),
        Figure("focal_error_over_sigma_max", max(f_ratio), "sigma", "<= 3"),
        Figure("principal_point_error_px_max", max(pp), "px", "<= 0.5"),
        Figure("principal_point_error_over_sigma_max", max(pp_ratio), "sigma", "<= 3"),
        Figure("distortion_difference_rms_px_max", max(dist_rms), "px", "<= 0.1",
               note="difference of the distortion displacement over a 24x18 grid, worst camera"),
        Figure("distortion_error_over_sigma_max", max(dist_ratio), "sigma", "<= 3",
               note="k1, k2, p1, p2 of every camera"),
    ]

    # 4. check positions: calibrated rig vs true rig on the same detections
    acc = [[d.accepted for d in det[p]] for p in np.nonzero(check)[0]]
    obs_c = bar_observations(acc, meta.bar_length, meta.cameras, rig=cal.rig)
    truth_X = bar["targets"][check]
    X_ours, _, L_ours = _check_bars(cal.rig, obs_c, sigma_px)
    # the true rig lives in world coordinates; same matching, same detections
    obs_t = bar_observations(acc, meta.bar_length, meta.cameras, rig=true)
    X_lim, _, L_lim = _check_bars(true, obs_t, sigma_px)
    ok = np.isfinite(L_ours)
    okl = np.isfinite(L_lim)
    bar_rms = float(np.sqrt(np.mean((L_ours[ok] - meta.bar_length) ** 2)))
    lim_rms = float(np.sqrt(np.mean((L_lim[okl] - meta.bar_length) ** 2)))
    figs += [
        Figure("check_3d_rms_mm", 1000 * _similarity_rms(X_ours, truth_X), "mm",
               note=f"{ok.sum()} check positions after a similarity transform to the truth"),
        Figure("check_bar_length_rms_mm", 1000 * bar_rms, "mm"),
        Figure("check_wand_score", 100 * np.std(L_ours[ok], ddof=1) / np.mean(L_ours[ok]), "%"),
        Figure("limit_check_3d_rms_mm", 1000 * _similarity_rms(X_lim, truth_X), "mm",
               note="same detections triangulated with the true rig"),
        Figure("limit_check_bar_length_rms_mm", 1000 * lim_rms, "mm"),
        Figure("check_bar_length_rms_over_limit", bar_rms / lim_rms, "x", "<= 1.2"),
    ]

    # 5. honest precision of the check bar lengths: image noise and camera covariance
    _, cov, _ = _check_bars(cal.rig, obs_c, sigma_px)
    u = (X_ours[:, 0] - X_ours[:, 1]) / L_ours[:, None]
    var_img = np.einsum("pi,pij,pj->p", u, cov[:, 0] + cov[:, 1], u)
    n = len(cal.param_names)
    dL = np.zeros((len(L_ours), n))
    for j in range(n):
        h = np.zeros(n)
        h[j] = 0.1 * cal.param_std[j]
        Lp = _check_bars(perturbed_rig(cal, h), obs_c, sigma_px)[2]
        Lm = _check_bars(perturbed_rig(cal, -h), obs_c, sigma_px)[2]
        dL[:, j] = (Lp - Lm) / (2 * h[j])
    var_cam = np.einsum("pi,ij,pj->p", dL, cal.cov_cameras, dL)
    predicted = np.sqrt(np.mean((var_img + var_cam)[ok]))
    empirical = float(np.sqrt(np.mean((L_ours[ok] - meta.bar_length) ** 2)))
    figs.append(Figure("check_bar_length_empirical_over_predicted", empirical / predicted, "x",
                       "0.7-1.4", note=f"predicted {1000 * predicted:.3f} mm "
                                       f"(cameras {1000 * np.sqrt(np.mean(var_cam[ok])):.3f} mm), "
                                       f"empirical {1000 * empirical:.3f} mm"))

    # 6. the peer, from the same starting cameras on the same observations
    peer_rig, peer_err = _anipose_peer(out.initial, out.observations, meta.bar_length)
    if peer_rig is None:
        figs.append(Figure("peer_check_3d_rms_mm", None, "mm", note=peer_err))
    else:
        X_peer, _, L_peer = _check_bars(peer_rig, bar_observations(
            acc, meta.bar_length, meta.cameras, rig=peer_rig), sigma_px)
        peer3d = 1000 * _similarity_rms(X_peer, truth_X)
        ours3d = figs[[f.name for f in figs].index("check_3d_rms_mm")].value
        from .geometry import intersect

        res = intersect(peer_rig, out.observations.xy.reshape(C, -1, 2))
        peer_rep = float(np.sqrt(np.nanmean(np.sum(res.residuals**2, -1))))
        figs.append(Figure("check_3d_rms_mm_vs_peer", ours3d, "mm", f"< {peer3d:.6g}",
                           peer={"name": "aniposelib bundle_adjust_iter", "value": peer3d},
                           note="ours beside aniposelib's, same detections and starting cameras"))
        figs.append(Figure("reprojection_rms_px_vs_peer",
                           figs[[f.name for f in figs].index("reprojection_rms_px")].value, "px",
                           f"< {peer_rep:.6g}",
                           peer={"name": "aniposelib bundle_adjust_iter", "value": peer_rep}))
        Lp = L_peer[np.isfinite(L_peer)]
        figs.append(Figure("peer_check_bar_length_rms_mm",
                           1000 * np.sqrt(np.mean((Lp - meta.bar_length) ** 2)), "mm"))

    # 7. speed: all positions, detection to adjustment
    t0 = time.perf_counter()
    calibrate_bar(images, meta.bar_length, meta.cameras, focal=focal, config=cfg)
    figs.append(Figure("wall_time_s", time.perf_counter() - t0, "s", "<= 10",
                       note=f"{C} cameras x {P} positions, detection to adjustment "
                            f"(training run: {t_train:.2f} s)"))
    return figs


# -- lsm --------------------------------------------------------------------------------
def _lk(T, S, txy, start, max_level):
    """OpenCV's pyramidal Lucas-Kanade, 13x13, translation only, from the same starts."""
    import cv2

    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(
        T, S, txy.astype(np.float32).reshape(-1, 1, 2), start.astype(np.float32).reshape(-1, 1, 2),
        winSize=(13, 13), maxLevel=max_level, criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    return p1.reshape(-1, 2).astype(np.float64), st.ravel() == 1


def _best_time(fn, *args, repeat: int = 3, settle: bool = False, warm_up: bool = False):
    """Shortest wall time of ``repeat`` calls ``fn(*args)``, and the last call's result.

    ``settle`` pauses before each call so that the compiled kernels' worker
    threads, which spin for a while after a parallel region, have gone to
    sleep and do not take CPU from the function timed (OpenCV's own threads);
    ``warm_up`` makes one untimed call first.
    """
    out = fn(*args) if warm_up else None
    best = np.inf
    for _ in range(repeat):
        if settle:
            time.sleep(0.5)
        t0 = time.perf_counter()
        out = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best, out


def _prefiltered_match(T8, S8, template_xy, start, config, epipolar):
    """LSM as a caller does it: the spline prefilter of both images, then the kernel."""
    from .lsm import match, prefilter

    return match(prefilter(T8), prefilter(S8), template_xy, start, prefiltered=True,
                 config=config, epipolar=epipolar)


def bench_lsm(dataset: Dataset | None) -> list[Figure]:
    """LSM on true correspondences (center field to left and right), on synthetic patches,
    and its speed beside OpenCV's Lucas-Kanade on the same points and starts."""
    from data_synth import StudioTruth
    from data_synth.truth import ViewKey

    from .lsm import LSMConfig, match
    from .testing import warped_pair

    ds = dataset or default_dataset(progress=False)
    truth = StudioTruth.load(ds)
    meta = truth.meta
    parity = meta.parity if meta.interlaced else None
    fields = (ds.load_field() if meta.interlaced else ds.load_frames())[0]
    rng = np.random.default_rng(0)
    centre = meta.cameras.index("center") if "center" in meta.cameras else len(meta.cameras) // 2
    src = ViewKey(meta.cameras[centre], 0, parity)
    ys, xs = np.nonzero(truth.body_mask(src))
    pick = rng.choice(len(xs), min(6000, len(xs)), replace=False)
    txy = np.stack([xs[pick], ys[pick]], 1).astype(np.float64)
    cfg = LSMConfig()
    T8 = fields[centre]
    match(T8, T8, txy[:4], txy[:4])  # compile outside the timing
    match(T8, T8, txy[:4], txy[:4], config=LSMConfig(model="quadratic"))
    runs = {m: {"err": [], "ok": [], "emp": [], "pred": [], "inner": [], "t": 0.0} for m in
            ("affine", "quadratic", "epipolar")}
    near = truth.contour_distance(src) <= LSMConfig().patch // 2
    interior = ~near[ys[pick], xs[pick]]
    from .geometry import epipolar_tangents

    frig = truth.rig.field(meta.parity) if meta.interlaced else truth.rig
    t_lk0 = t_lk3 = 0.0
    lk_err, n_pts = [], 0
    for c, name in enumerate(meta.cameras):
        if c == centre:
            continue
        co = truth.correspond(src, txy, ViewKey(name, 0, parity))
        v = co.visible
        t, gt = txy[v], co.xy[v]
        start = gt + rng.uniform(-1.0, 1.0, gt.shape)
        S8 = fields[c]
        lines = epipolar_tangents(frig[centre], frig[c], t, start)
        for model, acc in runs.items():
            cfg_m = LSMConfig(model="quadratic" if model == "quadratic" else "affine")
            seconds, r = _best_time(_prefiltered_match, T8, S8, t, start, cfg_m,
                                    lines if model == "epipolar" else None)
            acc["t"] += seconds
            acc["err"].append(np.linalg.norm(r.xy - gt, axis=1))
            acc["ok"].append(r.success)
            acc["emp"].append((r.xy - gt)[r.success])
            acc["pred"].append(r.std_xy[r.success])
            acc["inner"].append(interior[v])
        seconds, (p_lk, ok_lk) = _best_time(_lk, T8, S8, t, start, 0, settle=True)
        t_lk0 += seconds
        t_lk3 += _best_time(_lk, T8, S8, t, start, 3, settle=True)[0]
        lk_err.append(np.linalg.norm(p_lk - gt, axis=1)[ok_lk])
        n_pts += len(t)
    lk_err = np.concatenate(lk_err)
    note = (f"{n_pts} body points of the center field, frame 0, to left and right; starts "
            "within +-1 px of the truth; 13x13")
    figs = []
    for model, acc in runs.items():
        e = np.concatenate(acc["err"])
        ok = np.concatenate(acc["ok"])
        emp = np.concatenate(acc["emp"])
        pred = np.concatenate(acc["pred"])
        pre = "true" if model == "affine" else f"{model}_true"
        goals = model == "affine"
        what = {"affine": " (the paper's affine model)",
                "quadratic": " (second-order geometric model)",
                "epipolar": " (affine, constrained to the true rig's epipolar lines)"}[model]
        inner = np.concatenate(acc["inner"])
        ei, oki = e[inner], ok[inner]
        emp_i = (emp if len(emp) else np.zeros((0, 2)))[inner[ok]]
        pred_i = pred[inner[ok]]
        figs += [
            Figure(f"{pre}_median_px", np.median(e[ok]), "px", "<= 0.03" if goals else None,
                   note=note + what),
            Figure(f"{pre}_p90_px", np.percentile(e[ok], 90), "px", "<= 0.10" if goals else None),
            Figure(f"{pre}_converged_fraction", ok.mean(), ""),
            Figure(f"{pre}_empirical_over_predicted",
                   np.sqrt(np.mean(emp**2)) / np.sqrt(np.mean(pred**2)), "x",
                   "0.7-1.5" if goals else None,
                   note="RMS position error over RMS of the reported shift sigmas"),
        ]
        if model != "epipolar":
            figs += [
                Figure(f"{pre}_interior_median_px", np.median(ei[oki]), "px",
                       note=f"the {int(inner.sum())} of these points farther than half a patch "
                            "from the silhouette and from occluding contours"),
                Figure(f"{pre}_interior_p90_px", np.percentile(ei[oki], 90), "px"),
                Figure(f"{pre}_interior_empirical_over_predicted",
                       np.sqrt(np.mean(emp_i**2)) / np.sqrt(np.mean(pred_i**2)), "x"),
            ]
    t_ours = runs["affine"]["t"]
    t_quad = runs["quadratic"]["t"]
    # synthetic patches: known affine and radiometric distortion, noise 2 grey levels
    A = np.array([[1.06, 0.05], [-0.04, 0.95]])
    cvec = np.array([2.3, -1.4])
    Ts, Ss = warped_pair(rng, A, cvec, gain=0.9, offset=12.0, noise=2.0, size=(400, 400))
    ts = np.stack([rng.uniform(20, 370, 4000), rng.uniform(20, 370, 4000)], 1)
    gt = ts @ A.T + cvec
    keep = np.all((gt > 20) & (gt < 380), axis=1)
    ts, gt = ts[keep], gt[keep]
    r = match(Ts, Ss, ts, gt + rng.uniform(-1, 1, gt.shape), config=cfg)
    es = np.linalg.norm(r.xy - gt, axis=1)[r.success]
    d = (r.xy - gt)[r.success]
    figs += [
        Figure("synthetic_median_px", np.median(es), "px",
               note=f"band-limited texture, affine 6 %, gain 0.9, offset 12, noise 2, {len(ts)} points"),
        Figure("synthetic_p90_px", np.percentile(es, 90), "px"),
        Figure("synthetic_converged_fraction", r.success.mean(), ""),
        Figure("synthetic_empirical_over_predicted",
               np.sqrt(np.mean(d**2)) / np.sqrt(np.mean(r.std_xy[r.success] ** 2)), "x", "0.7-1.5"),
    ]
    us = 1e6 * t_ours / n_pts
    lk0 = 1e6 * t_lk0 / n_pts
    lk3 = 1e6 * t_lk3 / n_pts
    figs += [
        Figure("time_per_point_us", us, "us", f"<= {4 * lk0:.4g}",
               peer={"name": "cv2.calcOpticalFlowPyrLK maxLevel=0", "value": lk0},
               note="goal: at most 4x OpenCV's time; best of 3 each, OpenCV timed after our "
                    "threads went idle; ours includes the spline prefilter of both images, "
                    "8-parameter affine+radiometric LSM with precision; 2 threads"),
        Figure("time_ratio_to_lk_level0", us / lk0, "x", "<= 4"),
        Figure("time_ratio_to_lk_default_pyramid", us / lk3, "x",
               peer={"name": "cv2.calcOpticalFlowPyrLK maxLevel=3", "value": lk3}),
        Figure("quadratic_time_per_point_us", 1e6 * t_quad / n_pts, "us"),
        Figure("lk_true_median_px", np.median(lk_err), "px",
               note="OpenCV LK on the same points and starts (its precision)"),
        Figure("lk_true_p90_px", np.percentile(lk_err, 90), "px"),
    ]
    return figs


# -- surface ------------------------------------------------------------------------------
def _sgbm_cloud(rig, images, left: int, centre: int):
    """OpenCV StereoSGBM on the rectified left-center pair, as world points (N, 3)."""
    import cv2

    cl, cc = rig[left], rig[centre]
    R = cc.R @ cl.R.T  # left camera -> center camera
    T = cc.t - R @ cl.t
    size = (cl.width, cl.height)
    # fields have pixels twice as tall as wide: rectify to square pixels of the
    # horizontal resolution (the frame's size), as one would for SGBM
    out_size = (cl.width, int(round(cl.height * cl.fx / cl.fy)))
    K1, K2 = np.array(cl.K), np.array(cc.K)
    D1, D2 = np.array(cl.dist).reshape(1, 5), np.array(cc.dist).reshape(1, 5)
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, D1, K2, D2, size, np.array(R),
                                                np.array(T).reshape(3, 1), alpha=0,
                                                newImageSize=out_size)
    m1 = cv2.initUndistortRectifyMap(K1, D1, R1, P1, out_size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(K2, D2, R2, P2, out_size, cv2.CV_32FC1)
    a = cv2.remap(images[left], *m1, cv2.INTER_LINEAR)
    b = cv2.remap(images[centre], *m2, cv2.INTER_LINEAR)
    # disparities of the walking volume: f B / Z for Z in 2..6 m
    f = P1[0, 0]
    B = np.linalg.norm(T)
    dmin = int(np.floor(f * B / 6.0 / 16)) * 16
    num = int(np.ceil((f * B / 2.0 - dmin) / 16)) * 16
    block = 5
    sgbm = cv2.StereoSGBM_create(minDisparity=dmin, numDisparities=num, blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 disp12MaxDiff=1, mode=cv2.STEREO_SGBM_MODE_HH)
    # SGBM leaves a left border of min + num disparities unmatched: pad it away
    pad = dmin + num
    a = cv2.copyMakeBorder(a, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    b = cv2.copyMakeBorder(b, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    disp = sgbm.compute(a, b).astype(np.float32)[:, pad:] / 16.0
    pts = cv2.reprojectImageTo3D(disp, Q)
    valid = disp > dmin
    Xr = pts[valid].astype(np.float64)  # rectified left-camera frame
    Xl = Xr @ R1  # R1^T applied to row vectors: back to the left camera frame
    return (Xl - cl.t) @ cl.R  # R^T (X - t): world


def bench_surface(dataset: Dataset | None) -> list[Figure]:
    """Dense surface of frame 0 (processed field) against the true mesh, and SGBM beside it."""
    from data_synth import StudioTruth
    from data_synth.truth import ViewKey

    from .images import foreground_mask
    from .lsm import match
    from .surface import SurfaceConfig, auto_seeds, measure

    ds = dataset or default_dataset(progress=False)
    truth = StudioTruth.load(ds)
    meta = truth.meta
    parity = meta.parity if meta.interlaced else None
    images = ds.load_field() if meta.interlaced else ds.load_frames()
    rig = truth.rig.field(meta.parity) if meta.interlaced else truth.rig
    C = len(rig)
    centre = C // 2
    left = 0
    src = ViewKey(meta.cameras[centre], 0, parity)
    fields = list(images[0])
    match(fields[centre], fields[centre], np.zeros((1, 2)) + 50, np.zeros((1, 2)) + 50)

    # ground truth: center-field body pixels seen by every camera
    body = truth.body_mask(src)
    ys, xs = np.nonzero(body)
    seen = np.ones(len(xs), bool)
    for c, name in enumerate(meta.cameras):
        if c != centre:
            seen &= truth.correspond(src, np.stack([xs, ys], 1).astype(float),
                                     ViewKey(name, 0, parity)).visible
    H, W = body.shape
    all3 = np.zeros((H, W), bool)
    all3[ys[seen], xs[seen]] = True

    def coverage(points_xy):
        hit = np.zeros((H, W), bool)
        p = np.rint(points_xy[np.isfinite(points_xy).all(1)]).astype(int)
        p = p[(p[:, 0] >= 0) & (p[:, 0] < W) & (p[:, 1] >= 0) & (p[:, 1] < H)]
        hit[p[:, 1], p[:, 0]] = True
        return float((hit & all3).sum() / max(all3.sum(), 1))

    tpl_parity = meta.parity if meta.interlaced else 0
    cfg = SurfaceConfig()
    t0 = time.perf_counter()
    mask = foreground_mask(images[:, centre], 0)
    seeds = auto_seeds(fields, rig, mask, config=cfg)
    cloud = measure(fields, rig, mask=mask, seeds=seeds, config=cfg)
    seconds = time.perf_counter() - t0
    d = truth.distance_to_mesh(cloud.xyz, 0, tpl_parity)
    cov = coverage(cloud.xy[centre])
    trim = measure(fields, rig, mask=mask, seeds=seeds, config=replace(cfg, occlusion_trim_px=2))
    d_trim = truth.distance_to_mesh(trim.xyz, 0, tpl_parity)

    sg = _sgbm_cloud(rig, fields, left, centre)
    pc = rig[centre].project(sg)
    ins = np.isfinite(pc).all(1)
    pi = np.rint(pc[ins]).astype(int)
    okp = (pi[:, 0] >= 0) & (pi[:, 0] < W) & (pi[:, 1] >= 0) & (pi[:, 1] < H)
    idx = np.nonzero(ins)[0][okp]
    on_body = all3[pi[okp, 1], pi[okp, 0]]
    sg_body = sg[idx[on_body]]
    d_sg = truth.distance_to_mesh(sg_body, 0, tpl_parity)
    cov_sg = coverage(pc[idx[on_body]])

    def rms(x):
        return float(np.sqrt(np.mean(x**2))) * 1000

    trip = cloud.n_views == 3
    # where the errors are: template pixels within a patch half-width of the body's
    # silhouette or of a depth discontinuity (an occluding contour inside the body)
    edge_px = cfg.lsm.patch // 2
    near = truth.contour_distance(src) <= edge_px
    p = np.clip(np.rint(cloud.xy[centre]).astype(int), 0, [W - 1, H - 1])
    at_edge = near[p[:, 1], p[:, 0]]
    out = d > 0.01
    note = (f"frame 0, center field, {len(seeds.template)} automatic seeds, background-"
            f"subtraction mask, the true rig; {int(all3.sum())} body pixels seen by all cameras")
    return [
        Figure("points", len(cloud), "", note=note),
        Figure("triplet_fraction", trip.mean(), ""),
        Figure("coverage", cov, "", ">= 0.9", peer={"name": "opencv_sgbm", "value": cov_sg},
               note="fraction of body pixels seen by every camera with a point there"),
        Figure("rms_to_truth_mm", rms(d), "mm", "<= 1.5", peer={"name": "opencv_sgbm",
                                                                "value": rms(d_sg)}),
        Figure("p99_to_truth_mm", 1000 * np.percentile(d, 99), "mm",
               peer={"name": "opencv_sgbm", "value": 1000 * np.percentile(d_sg, 99)}),
        Figure("median_to_truth_mm", 1000 * np.median(d), "mm",
               peer={"name": "opencv_sgbm", "value": 1000 * np.median(d_sg)}),
        Figure("outliers_10mm_fraction", np.mean(d > 0.01), "", "<= 0.005",
               peer={"name": "opencv_sgbm", "value": float(np.mean(d_sg > 0.01))}),
        Figure("triplets_rms_to_truth_mm", rms(d[trip]), "mm",
               note="triplets only (pairs are flagged in the cloud)"),
        Figure("triplets_outliers_10mm_fraction", np.mean(d[trip] > 0.01), ""),
        Figure("interior_rms_to_truth_mm", rms(d[~at_edge]), "mm",
               note=f"{int((~at_edge).sum())} points farther than {edge_px} px (half a patch) from "
                    "the silhouette and from occluding contours"),
        Figure("interior_outliers_10mm_fraction", float(np.mean(out[~at_edge])), ""),
        Figure("outliers_near_edges_share", float(at_edge[out].mean()) if out.any() else 0.0, "",
               note=f"share of the >10 mm outliers within {edge_px} px of a silhouette or "
                    f"occluding contour ({int(at_edge.sum())} points are)"),
        Figure("trimmed_coverage", coverage(trim.xy[centre]), "",
               note="SurfaceConfig(occlusion_trim_px=2): the occlusion pass also leaves out the "
                    "measured surface's outer 2 px (accuracy before coverage)"),
        Figure("trimmed_rms_to_truth_mm", rms(d_trim), "mm"),
        Figure("trimmed_outliers_10mm_fraction", float(np.mean(d_trim > 0.01)), ""),
        Figure("rms_over_sgbm", rms(d) / rms(d_sg), "x", "<= 0.5",
               note="at no less coverage: see coverage and its peer"),
        Figure("wall_time_s", seconds, "s", "<= 10",
               note=f"seeds, mask and matching of one triplet at a 1-pixel grid, {len(cloud)} "
                    "points, 2 threads"),
    ]


# -- body ---------------------------------------------------------------------------------
def bench_body(dataset: Dataset | None) -> list[Figure]:
    """The body model's kernels and surfaces, and its fidelity to the studio's body."""
    from data_synth import StudioTruth

    from .body.mesh import isosurface
    from .body.model import default_model
    from .body.skin import chains, layered_skin
    from .evaluate import point_mesh_distance

    model = default_model()
    sk = model.skeleton
    ds = dataset or default_dataset(progress=False)
    truth = StudioTruth.load(ds)
    theta, scales = truth.states[0, 0], truth.scales
    balls, T = model.metaballs(scales), model.part_transforms(theta, scales)
    rng = np.random.default_rng(0)
    lo, hi = T[:, :3, 3].min(axis=0) - 0.15, T[:, :3, 3].max(axis=0) + 0.15
    X = rng.uniform(lo, hi, (100_000, 3))
    t_field, _ = _best_time(model.field, X, theta, scales, warm_up=True)
    t_jac, _ = _best_time(model.field_jacobian, X, theta, scales, warm_up=True)
    per_part = [[p] for p in range(len(sk.parts))]
    t_iso, iso = _best_time(isosurface, balls, T, model.threshold, warm_up=True)
    t_iso_part, iso_part = _best_time(partial(isosurface, groups=per_part), balls, T,
                                        model.threshold, warm_up=True)
    t_skin, skin = _best_time(layered_skin, model, theta, scales, warm_up=True)
    studio = truth.posed_vertices(0, 0)

    def both_ways(V, F):
        a = point_mesh_distance(studio, V, F)
        b = truth.distance_to_mesh(V, 0, 0)
        return 1000 * np.mean(a), 1000 * np.mean(b), 1000 * np.percentile(np.concatenate([a, b]), 90)

    fid = {name: both_ways(m.vertices, m.faces) for name, m in
           (("part", iso_part), ("global", iso), ("skin", skin))}
    note_fid = ("frame 0 of the studio walk, the default model at the true states and limb "
                "lengths, no fitting; mean of studio-to-model and model-to-studio distances")
    n_chain = len(chains(sk))
    return [
        Figure("field_s", t_field, "s", note=f"100,000 points, {len(model)} primitives, "
               f"{os.cpu_count()} threads"),
        Figure("field_with_jacobian_s", t_jac, "s", "<= 0.2",
               note=f"field, pose Jacobian (N x {sk.n_dofs}) and radius derivatives (N x "
                    f"{len(model)} x 3)"),
        Figure("isosurface_5mm_s", t_iso, "s", "<= 1",
               note=f"global field (eq. 4), {len(iso.vertices)} vertices"),
        Figure("isosurface_parts_5mm_s", t_iso_part, "s", "<= 1",
               note=f"union of the {len(sk.parts)} per-part surfaces (the fitting's eq. 15), "
                    f"{len(iso_part.vertices)} vertices"),
        Figure("layered_skin_s", t_skin, "s", "<= 2",
               note=f"{skin.n_vertices} vertices, {len(skin.faces)} triangles, {n_chain} chains"),
        Figure("model_to_studio_mean_distance_mm", float(np.mean(fid["part"][:2])), "mm",
               note=note_fid + f"; per-part surfaces: studio-to-model {fid['part'][0]:.1f}, "
                    f"model-to-studio {fid['part'][1]:.1f}, p90 {fid['part'][2]:.1f}"),
        Figure("global_isosurface_to_studio_mean_distance_mm", float(np.mean(fid["global"][:2])),
               "mm", note=f"studio-to-model {fid['global'][0]:.1f}, model-to-studio "
                          f"{fid['global'][1]:.1f}, p90 {fid['global'][2]:.1f}"),
        Figure("skin_to_studio_mean_distance_mm", float(np.mean(fid["skin"][:2])), "mm",
               note=f"studio-to-skin {fid['skin'][0]:.1f}, skin-to-studio {fid['skin'][1]:.1f} "
                    f"(a limb's cap inside the trunk counts), p90 {fid['skin'][2]:.1f}"),
    ]


BENCHES: dict[str, Callable[[Dataset | None], list[Figure]]] = {
    "synth": bench_synth,
    "calib": bench_calib,
    "lsm": bench_lsm,
    "surface": bench_surface,
    "body": bench_body,
}


def run_bench(stage: str, dataset: str | Path | Dataset | None = None) -> list[dict]:
    """Run one benchmark (or ``"all"``) and return its JSON-ready result objects."""
    stages = list(BENCHES) if stage == "all" else [stage]
    unknown = [s for s in stages if s not in BENCHES]
    if unknown:
        raise ConfigError(f"stage: expected one of {[*BENCHES, 'all']}, got {stage!r}")
    ds = Dataset(dataset) if isinstance(dataset, str | Path) else dataset
    out = []
    for s in stages:
        t0 = time.perf_counter()
        figs = BENCHES[s](ds)
        name = ds.load_meta().name if ds is not None else (
            default_dataset(progress=False).load_meta().name)
        out.append({"bench": s, "dataset": name,
                    "machine": {"cores": os.cpu_count(), "python": platform.python_version()},
                    "seconds": round(time.perf_counter() - t0, 2),
                    "figures": [f.to_dict() for f in figs]})
    return out


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if v == 0 or 1e-3 <= abs(v) < 1e5:
            return f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)


def format_table(results: list[dict]) -> str:
    """Markdown table of benchmark results (the README's table is made from this)."""
    lines = ["| bench | figure | value | unit | goal | met | peer | note |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for f in r["figures"]:
            peer = f.get("peer")
            peer_s = f"{peer['name']}: {_fmt(peer.get('value'))}" if peer else ""
            met = f.get("met")
            lines.append(f"| {r['bench']} | {f['name']} | {_fmt(f.get('value'))} | "
                         f"{f.get('unit', '')} | {f.get('goal') or ''} | "
                         f"{'' if met is None else ('yes' if met else '**no**')} | {peer_s} | "
                         f"{f.get('note') or ''} |")
    return "\n".join(lines)
