"""Benchmark of least squares matching (section 2.2) on true correspondences and synthetic patches.

Center-field body points are matched to the left and right fields from
starts within a pixel of the truth with the paper's affine model, the
second-order model and the epipolar-constrained model, and timed beside
OpenCV's Lucas-Kanade on the same points and starts.  A 1920 x 1080 pair
with 100 points times the case of few points in a large image, where the
spline prefilter of the region the points need decides.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from data_synth import StudioTruth
from data_synth.truth import ViewKey

from ..camera import default_template
from ..dataset import Dataset
from ..evaluate import empirical_over_predicted, near_contour
from ..geometry import epipolar_tangents
from ..lsm import LSMConfig, match, prefilter
from ..testing import correlated_pair, warped_pair
from .data import default_dataset, photo_dataset, processed_view
from .figures import Figure
from .peers import lucas_kanade
from .timing import best_time

__all__ = ["bench_lsm"]

_DATASET_FREE = ("synthetic_", "time_1080p_", "prefilter_1080p_")  # figures of synthetic images

_MODELS = {"affine": " (the paper's affine model)",
           "quadratic": " (second-order geometric model)",
           "epipolar": " (affine, constrained to the true rig's epipolar lines)"}


def _image_match(T8, S8, template_xy, start, config, epipolar):
    """LSM as a caller does it from images: the spline prefilter of the region the points need
    in both, then the kernel."""
    return match(T8, S8, template_xy, start, config=config, epipolar=epipolar)


def _large_image_figures(rng: np.random.Generator) -> list[Figure]:
    """100 points of a person-sized box of a 1920 x 1080 pair: match's time from the images,
    and the whole image's prefilter for scale."""
    A = np.array([[1.02, 0.01], [-0.01, 0.99]])
    cvec = np.array([2.3, -1.4])
    T, S = warped_pair(rng, A, cvec, noise=1.0, size=(1080, 1920))
    T8, S8 = (np.clip(np.round(im), 0, 255).astype(np.uint8) for im in (T, S))
    t = rng.uniform((760.0, 100.0), (1160.0, 980.0), (100, 2))
    gt = t @ A.T + cvec
    start = gt + rng.uniform(-1.0, 1.0, gt.shape)
    cfg = LSMConfig(model="affine")
    seconds, r = best_time(_image_match, T8, S8, t, start, cfg, None, repeat=5)
    whole = best_time(prefilter, S8, repeat=5)[0]
    return [
        Figure("time_1080p_100_points_ms", 1e3 * seconds, "ms",
               note="1920x1080 uint8 pair, 100 points in a 400x880 box, affine model with the "
                    "round trip, from the images (prefilter of the region they need included); "
                    f"{r.success.mean():.2f} accepted; best of 5"),
        Figure("prefilter_1080p_ms", 1e3 * whole, "ms",
               note="the spline prefilter of one whole 1920x1080 image, for scale"),
    ]


def _model_figures(model: str, acc: dict, note: str) -> list[Figure]:
    """Precision figures of one model over both camera pairs (all points and interior ones)."""
    e = np.concatenate(acc["err"])
    ok = np.concatenate(acc["ok"])
    emp = np.concatenate(acc["emp"])
    pred = np.concatenate(acc["pred"])
    pre = "true" if model == "affine" else f"{model}_true"
    goals = model == "affine"
    inner = np.concatenate(acc["inner"])
    ei, oki = e[inner], ok[inner]
    emp = emp if len(emp) else np.zeros((0, 2))
    emp_i, pred_i = emp[inner[ok]], pred[inner[ok]]
    emp_n, pred_n = emp[~inner[ok]], pred[~inner[ok]]
    figs = [
        Figure(f"{pre}_median_px", np.median(e[ok]), "px", "<= 0.03" if goals else None,
               note=note + _MODELS[model]),
        Figure(f"{pre}_p90_px", np.percentile(e[ok], 90), "px", "<= 0.10" if goals else None),
        Figure(f"{pre}_converged_fraction", ok.mean(), "",
               note="converged, and matched back when round_trip is on (the default)"),
        Figure(f"{pre}_empirical_over_predicted", empirical_over_predicted(emp, pred), "x",
               "0.7-1.5", note="RMS position error over RMS of the reported shift sigmas"),
    ]
    if model != "epipolar":
        figs += [
            Figure(f"{pre}_interior_median_px", np.median(ei[oki]), "px",
                   note=f"the {int(inner.sum())} of these points farther than half a patch "
                        "from the silhouette and from occluding contours"),
            Figure(f"{pre}_interior_p90_px", np.percentile(ei[oki], 90), "px"),
            Figure(f"{pre}_interior_empirical_over_predicted",
                   empirical_over_predicted(emp_i, pred_i), "x", "0.7-1.5"),
            Figure(f"{pre}_near_contour_empirical_over_predicted",
                   empirical_over_predicted(emp_n, pred_n), "x", "0.7-1.5",
                   note=f"the {int((~inner).sum())} points within half a patch of a contour"),
        ]
    return figs


def _synthetic_figures(rng: np.random.Generator, cfg: LSMConfig) -> list[Figure]:
    """Synthetic patches: known affine and radiometric distortion, noise 2 grey levels."""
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
    return [
        Figure("synthetic_median_px", np.median(es), "px",
               note=f"band-limited texture, affine 6 %, gain 0.9, offset 12, noise 2, {len(ts)} points"),
        Figure("synthetic_p90_px", np.percentile(es, 90), "px"),
        Figure("synthetic_converged_fraction", r.success.mean(), ""),
        Figure("synthetic_empirical_over_predicted",
               empirical_over_predicted(d, r.std_xy[r.success]), "x", "0.7-1.5"),
    ]


def _correlated_figures(rng: np.random.Generator) -> list[Figure]:
    """Synthetic patches as :func:`_synthetic_figures` with noise correlated over 1 px, both models."""
    A = np.array([[1.06, 0.05], [-0.04, 0.95]])
    cvec = np.array([2.3, -1.4])
    Ts, Ss = correlated_pair(rng, A, cvec, gain=0.9, offset=12.0, noise=2.0, blur=1.0,
                             size=(400, 400))
    ts = np.stack([rng.uniform(20, 370, 4000), rng.uniform(20, 370, 4000)], 1)
    gt = ts @ A.T + cvec
    keep = np.all((gt > 20) & (gt < 380), axis=1)
    ts, gt = ts[keep], gt[keep]
    start = gt + rng.uniform(-1, 1, gt.shape)
    figs = []
    for model in ("affine", "quadratic"):
        r = match(Ts, Ss, ts, start, config=LSMConfig(model=model))
        ok = r.success
        pre = "synthetic_correlated" if model == "affine" else "synthetic_correlated_quadratic"
        figs.append(Figure(f"{pre}_empirical_over_predicted",
                           empirical_over_predicted((r.xy - gt)[ok], r.std_xy[ok]), "x", "0.7-1.5",
                           note=("noise 2 grey levels blurred by a Gaussian of 1 px (lag-one "
                                 f"correlation 0.78), {len(ts)} points" if model == "affine"
                                 else "the second-order model on the same patches")))
    return figs


def bench_lsm(dataset: Dataset | None) -> list[Figure]:
    """LSM on true correspondences (center field to left and right), on synthetic patches,
    and its speed beside OpenCV's Lucas-Kanade on the same points and starts.

    ``dataset`` None: the default studio's figures, then the photo variant's with the suffix
    ``_photo`` (the synthetic patches and the large pair do not depend on the dataset and are
    not repeated).
    """
    if dataset is not None:
        return _lsm_figures(dataset)
    default = _lsm_figures(default_dataset(progress=False))
    photo = [replace(f, name=f.name + "_photo", met=None)
             for f in _lsm_figures(photo_dataset(progress=False))
             if not f.name.startswith(_DATASET_FREE)]
    return default + photo


def _lsm_figures(ds: Dataset) -> list[Figure]:
    """The figures of one studio dataset."""
    rng = np.random.default_rng(0)
    truth = StudioTruth.load(ds)
    meta = truth.meta
    fields = ds.load_field()[0]
    centre = (meta.cameras.index("center") if "center" in meta.cameras
              else default_template(len(meta.cameras)))
    src = processed_view(meta, meta.cameras[centre])
    ys, xs = np.nonzero(truth.body_mask(src))
    pick = rng.choice(len(xs), min(6000, len(xs)), replace=False)
    txy = np.stack([xs[pick], ys[pick]], 1).astype(np.float64)
    cfg = LSMConfig(model="affine")
    T8 = fields[centre]
    match(T8, T8, txy[:4], txy[:4], config=cfg)  # compile outside the timing
    match(T8, T8, txy[:4], txy[:4], config=LSMConfig(model="quadratic"))
    runs = {m: {"err": [], "ok": [], "emp": [], "pred": [], "inner": [], "t": 0.0, "t_one_way": 0.0}
            for m in _MODELS}
    interior = ~near_contour(truth.contour_distance(src), txy, LSMConfig().patch // 2)
    frig = ds.load_field_rig(truth.rig)
    t_lk0 = t_lk3 = 0.0
    lk_err, n_pts = [], 0
    for c, name in enumerate(meta.cameras):
        if c == centre:
            continue
        co = truth.correspond(src, txy, ViewKey(name, 0, src.parity))
        v = co.visible
        t, gt = txy[v], co.xy[v]
        start = gt + rng.uniform(-1.0, 1.0, gt.shape)
        S8 = fields[c]
        lines = epipolar_tangents(frig[centre], frig[c], t, start)
        for model, acc in runs.items():
            cfg_m = LSMConfig(model="quadratic" if model == "quadratic" else "affine")
            seconds, r = best_time(_image_match, T8, S8, t, start, cfg_m,
                                   lines if model == "epipolar" else None)
            acc["t"] += seconds
            acc["err"].append(np.linalg.norm(r.xy - gt, axis=1))
            acc["ok"].append(r.success)
            acc["emp"].append((r.xy - gt)[r.success])
            acc["pred"].append(r.std_xy[r.success])
            acc["inner"].append(interior[v])
            if model == "affine":  # the matcher's own speed: one way, as LK measures
                acc["t_one_way"] += best_time(_image_match, T8, S8, t, start,
                                              replace(cfg_m, round_trip=False), None)[0]
        seconds, (p_lk, ok_lk) = best_time(lucas_kanade, T8, S8, t, start, 0, settle=True)
        t_lk0 += seconds
        t_lk3 += best_time(lucas_kanade, T8, S8, t, start, 3, settle=True)[0]
        lk_err.append(np.linalg.norm(p_lk - gt, axis=1)[ok_lk])
        n_pts += len(t)
    lk_err = np.concatenate(lk_err)
    note = (f"{n_pts} body points of the center field, frame 0, to left and right; starts "
            "within +-1 px of the truth; 13x13")
    figs = []
    for model, acc in runs.items():
        figs += _model_figures(model, acc, note)
    figs += _synthetic_figures(rng, cfg)
    figs += _correlated_figures(rng)
    figs += _large_image_figures(rng)
    us = 1e6 * runs["affine"]["t_one_way"] / n_pts
    lk0 = 1e6 * t_lk0 / n_pts
    lk3 = 1e6 * t_lk3 / n_pts
    return figs + [
        Figure("time_per_point_us", us, "us", f"<= {4 * lk0:.4g}",
               peer={"name": "cv2.calcOpticalFlowPyrLK maxLevel=0", "value": lk0},
               note="goal: at most 4x OpenCV's time; best of 3 each, OpenCV timed after our "
                    "threads went idle; ours includes the spline prefilter of the region the "
                    "points need in both images, 8-parameter affine+radiometric LSM with "
                    "precision, one way (round_trip=False); 2 threads"),
        Figure("round_trip_time_per_point_us", 1e6 * runs["affine"]["t"] / n_pts, "us",
               note="the same with the default round trip (the match back that makes the "
                    "covariance honest)"),
        Figure("points_per_second", 1e6 / us, "1/s", note="affine, from the images, as above"),
        Figure("time_ratio_to_lk_level0", us / lk0, "x", "<= 4"),
        Figure("time_ratio_to_lk_default_pyramid", us / lk3, "x",
               peer={"name": "cv2.calcOpticalFlowPyrLK maxLevel=3", "value": lk3}),
        Figure("quadratic_time_per_point_us", 1e6 * runs["quadratic"]["t"] / n_pts, "us",
               note="the default matcher: second order, round trip"),
        Figure("lk_true_median_px", np.median(lk_err), "px",
               note="OpenCV LK on the same points and starts (its precision)"),
        Figure("lk_true_p90_px", np.percentile(lk_err, 90), "px"),
    ]
