"""Benchmark of the dense surface measurement (section 2.2) against the studio's true mesh.

Frame 0's processed triplet is measured from automatic seeds with the true
rig; its points are scored by their distance to the true mesh and by how
much of the body seen by every camera they cover, beside OpenCV's
semi-global block matching on the left-center pair.

Without a dataset it measures the default studio and, side by side, its
photographic variant (the ``photo`` preset: photo-textured clothing and skin
in front of a cluttered photographic backdrop), whose figures carry the
suffix ``_photo``.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from data_synth import StudioTruth
from data_synth.truth import ViewKey

from ..camera import default_template
from ..dataset import Dataset
from ..evaluate import (
    coverage,
    distance_summary,
    empirical_over_predicted,
    near_contour,
    normal_errors,
    on_mask,
)
from ..images import foreground_mask
from ..lsm import match
from ..surface import SurfaceConfig, auto_seeds, measure
from .data import default_dataset, photo_dataset, processed_view
from .figures import Figure
from .peers import sgbm_cloud

__all__ = ["bench_surface"]


def _seen_by_all(truth: StudioTruth, src: ViewKey) -> np.ndarray:
    """Body pixels (H, W) of the template view whose surface point every other camera sees."""
    body = truth.body_mask(src)
    ys, xs = np.nonzero(body)
    seen = np.ones(len(xs), bool)
    centre = truth.camera_index(src.camera)
    for c, name in enumerate(truth.meta.cameras):
        if c != centre:
            seen &= truth.correspond(src, np.stack([xs, ys], 1).astype(float),
                                     ViewKey(name, 0, src.parity)).visible
    out = np.zeros(body.shape, bool)
    out[ys[seen], xs[seen]] = True
    return out


def _mm(metres: float) -> float:
    return 1000 * metres


_REJECTIONS = {
    "unreached": "growth: masked grid points never tried (no matched neighbour)",
    "matcher": "growth: the matcher's last try did not converge",
    "ncc": "growth: the last try's NCC below SurfaceConfig.min_ncc",
    "precision": "growth: the last try's shift sigma above SurfaceConfig.max_std_px",
    "occlusion": "the occlusion pass's rematch with the own surface's pixels failed",
    "epipolar": "chi-square test of the distance from the epipolar line",
    "consistency": "chi-square test of the weighted intersection (the cameras disagree)",
    "depth_jump": "off the local surface by more than SurfaceConfig.max_jump_px of disparity",
}


def _rejections(rejected: dict) -> list[tuple[str, int, str]]:
    """(test, matches removed, what the test is) for the cloud's counts, in their order."""
    return [(k, int(v), _REJECTIONS.get(k, k)) for k, v in rejected.items()]


def bench_surface(dataset: Dataset | None) -> list[Figure]:
    """Dense surface of frame 0 (processed field) against the true mesh, and SGBM beside it.

    ``dataset`` None: the default studio's figures, then the photo variant's
    with the suffix ``_photo`` (its coverage goal is the one in front of a
    textured background, >= 0.85; the other goals are the same).
    """
    if dataset is not None:
        return _surface_figures(dataset)
    default = _surface_figures(default_dataset(progress=False))
    photo = [replace(f, name=f.name + "_photo", met=None,
                     goal=">= 0.85" if f.name == "coverage" else f.goal,
                     note=f"photo preset: {f.note}" if f.name == "points" else f.note)
             for f in _surface_figures(photo_dataset(progress=False))]
    return default + photo


def _surface_figures(ds: Dataset) -> list[Figure]:
    """The figures of one studio dataset."""
    truth = StudioTruth.load(ds)
    meta = truth.meta
    images = ds.load_field()
    rig = ds.load_field_rig(truth.rig)
    centre = default_template(len(rig))
    left = 0
    src = processed_view(meta, meta.cameras[centre])
    mesh_parity = meta.parity if meta.interlaced else 0
    fields = list(images[0])
    match(fields[centre], fields[centre], np.zeros((1, 2)) + 50, np.zeros((1, 2)) + 50)

    all3 = _seen_by_all(truth, src)
    cfg = SurfaceConfig()
    t0 = time.perf_counter()
    mask = foreground_mask(images[:, centre], 0)
    seeds = auto_seeds(fields, rig, mask, config=cfg)
    cloud = measure(fields, rig, mask=mask, seeds=seeds, config=cfg)
    seconds = time.perf_counter() - t0
    d = truth.distance_to_mesh(cloud.xyz, 0, mesh_parity)
    trim = measure(fields, rig, mask=mask, seeds=seeds, config=replace(cfg, occlusion_trim_px=1))
    d_trim = truth.distance_to_mesh(trim.xyz, 0, mesh_parity)

    sg = sgbm_cloud(rig, fields, left, centre)
    pc = rig[centre].project(sg)
    sg_on_body = on_mask(all3, pc)
    d_sg = truth.distance_to_mesh(sg[sg_on_body], 0, mesh_parity)

    ours, peer, trimmed = distance_summary(d), distance_summary(d_sg), distance_summary(d_trim)
    trip = cloud.n_views == 3
    triplets = distance_summary(d[trip])
    # where the errors are: template pixels within a patch half-width of the body's
    # silhouette or of a depth discontinuity (an occluding contour inside the body)
    edge_px = cfg.lsm.patch // 2
    at_edge = near_contour(truth.contour_distance(src), cloud.xy[centre], edge_px)
    interior = distance_summary(d[~at_edge])
    out = d > 0.01
    # honest 3-D precision: errors across the true surface against the propagated covariances
    ne = normal_errors(cloud.xyz, cloud.cov, truth.posed_vertices(0, mesh_parity), truth.faces)
    inner = ~at_edge & np.isfinite(ne.sigma)
    edge = at_edge & np.isfinite(ne.sigma)
    robust = float(np.median(ne.distance / ne.sigma) / 0.6745)  # half-normal median
    sgbm = "opencv_sgbm"
    note = (f"frame 0, center field, {len(seeds)} automatic seeds, background-"
            f"subtraction mask, the true rig; {int(all3.sum())} body pixels seen by all cameras")
    return [
        Figure("points", len(cloud), "", note=note),
        Figure("triplet_fraction", trip.mean(), ""),
        Figure("coverage", coverage(all3, cloud.xy[centre]), "", ">= 0.9",
               peer={"name": sgbm, "value": coverage(all3, pc[sg_on_body])},
               note="fraction of body pixels seen by every camera with a point there"),
        Figure("rms_to_truth_mm", _mm(ours.rms), "mm", "<= 1.5",
               peer={"name": sgbm, "value": _mm(peer.rms)}),
        Figure("p99_to_truth_mm", _mm(ours.p99), "mm", peer={"name": sgbm, "value": _mm(peer.p99)}),
        Figure("median_to_truth_mm", _mm(ours.median), "mm",
               peer={"name": sgbm, "value": _mm(peer.median)}),
        Figure("outliers_10mm_fraction", ours.outlier_fraction, "", "<= 0.005",
               peer={"name": sgbm, "value": peer.outlier_fraction}),
        Figure("triplets_rms_to_truth_mm", _mm(triplets.rms), "mm",
               note="triplets only (pairs are flagged in the cloud)"),
        Figure("triplets_outliers_10mm_fraction", triplets.outlier_fraction, ""),
        Figure("interior_rms_to_truth_mm", _mm(interior.rms), "mm",
               note=f"{int((~at_edge).sum())} points farther than {edge_px} px (half a patch) from "
                    "the silhouette and from occluding contours"),
        Figure("interior_outliers_10mm_fraction", interior.outlier_fraction, ""),
        Figure("outliers_near_edges_share", float(at_edge[out].mean()) if out.any() else 0.0, "",
               note=f"share of the >10 mm outliers within {edge_px} px of a silhouette or "
                    f"occluding contour ({int(at_edge.sum())} points are)"),
        Figure("trimmed_coverage", coverage(all3, trim.xy[centre]), "",
               note="SurfaceConfig(occlusion_trim_px=1): the occlusion pass also leaves out the "
                    "measured surface's outer pixel (accuracy before coverage)"),
        Figure("trimmed_rms_to_truth_mm", _mm(trimmed.rms), "mm"),
        Figure("trimmed_outliers_10mm_fraction", trimmed.outlier_fraction, ""),
        Figure("sigma_3d_empirical_over_predicted",
               empirical_over_predicted(ne.distance, ne.sigma), "x", "0.7-1.5",
               note="RMS distance to the true mesh over RMS predicted sigma along its normal, "
                    "all points"),
        Figure("sigma_3d_interior_empirical_over_predicted",
               empirical_over_predicted(ne.distance[inner], ne.sigma[inner]), "x", "0.7-1.5",
               note=f"points farther than {edge_px} px from contours"),
        Figure("sigma_3d_near_contours_empirical_over_predicted",
               empirical_over_predicted(ne.distance[edge], ne.sigma[edge]), "x", "0.7-1.5",
               note=f"points within {edge_px} px of contours"),
        Figure("sigma_3d_robust_empirical_over_predicted", robust, "x", "0.7-1.5",
               note="median of distance / predicted sigma over the half-normal median 0.6745"),
        Figure("sigma_3d_median_mm", _mm(float(np.median(ne.sigma))), "mm",
               note="median predicted standard deviation across the surface"),
        Figure("rms_over_sgbm", _mm(ours.rms) / _mm(peer.rms), "x", "<= 0.5",
               note="at no less coverage: see coverage and its peer"),
        *[Figure(f"rejected_{test}", n, "matches",
                 note=f"{what} (a template grid point in one search image)")
          for test, n, what in _rejections(cloud.rejected)],
        Figure("wall_time_s", seconds, "s", "<= 10",
               note=f"seeds, mask and matching of one triplet at a 1-pixel grid, {len(cloud)} "
                    "points, 2 threads"),
    ]
