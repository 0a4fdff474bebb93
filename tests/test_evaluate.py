"""Metrics against truth: each against a hand-computed or obviously correct value."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from mocaplab.camera import Camera
from mocaplab.errors import ShapeError
from mocaplab.evaluate import (
    aligned_rms,
    bar_aligned_rms,
    camera_error,
    coverage,
    distance_summary,
    distortion_difference_rms,
    empirical_over_predicted,
    length_rms,
    near_contour,
    on_mask,
    similarity_transform,
    wand_score,
)
from mocaplab.rotations import matrix_from_rotvec


def _similar(points, s=1.7, rotvec=(0.3, -0.2, 0.9), t=(0.5, -2.0, 3.0)):
    return s * np.asarray(points) @ matrix_from_rotvec(np.array(rotvec)).T + np.array(t)


# -- aligned RMS --------------------------------------------------------------------------------
def test_aligned_rms_is_zero_after_any_similarity():
    q = np.random.default_rng(0).normal(size=(30, 3))
    assert aligned_rms(_similar(q), q) < 1e-12


def test_aligned_rms_of_a_saddle_no_similarity_absorbs():
    # corners of a square lifted by +e, -e, +e, -e: the height pattern x*y is
    # orthogonal to everything a similarity can do to these corners
    q = np.array([[1.0, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]])
    e = 1e-3
    p = q + np.array([0, 0, 1.0]) * (e * q[:, 0] * q[:, 1])[:, None]
    assert aligned_rms(p, q) == pytest.approx(e, rel=1e-6)
    # and the figure is the truth's units whatever the points' datum
    assert aligned_rms(_similar(p), q) == pytest.approx(e, rel=1e-6)


def test_aligned_rms_leaves_out_rows_with_nan_and_matches_the_transform():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(20, 3))
    p = _similar(q) + rng.normal(0, 0.01, q.shape)
    s, R, t = similarity_transform(p, q)
    expected = np.sqrt(np.mean(np.sum((s * p @ R.T + t - q) ** 2, axis=1)))
    p_nan = np.vstack([p, [[np.nan, 0, 0]]])
    q_nan = np.vstack([q, [[0.0, 0, 0]]])
    assert aligned_rms(p_nan, q_nan) == pytest.approx(expected, rel=1e-12)


def test_aligned_rms_rejects_mismatched_shapes():
    with pytest.raises(ShapeError, match="truth"):
        aligned_rms(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ShapeError, match="points"):
        aligned_rms(np.zeros((4, 2)), np.zeros((4, 2)))


def test_bar_aligned_rms_chooses_each_bars_labelling():
    rng = np.random.default_rng(2)
    truth = rng.normal(size=(12, 2, 3))
    bars = _similar(truth.reshape(-1, 3)).reshape(-1, 2, 3)
    bars[::3] = bars[::3, ::-1]  # every third bar labelled the other way round
    bars[5] = np.nan  # not triangulated
    assert bar_aligned_rms(bars, truth) < 1e-12
    with pytest.raises(ShapeError, match="bars"):
        bar_aligned_rms(np.zeros((3, 3, 3)), truth[:3])


# -- bar lengths ----------------------------------------------------------------------------------
def test_length_rms_and_wand_score_by_hand():
    L = np.array([0.998, 1.002, 1.001, np.nan])
    assert length_rms(L, 1.0) == pytest.approx(np.sqrt((4 + 4 + 1) / 3) * 1e-3, rel=1e-9)
    # mean 1.0003333, sample std 0.0020817
    assert wand_score(L) == pytest.approx(100 * 0.0020816659994661 / 1.0003333333333, rel=1e-9)
    with pytest.raises(ShapeError, match="lengths"):
        length_rms(np.ones((2, 2)), 1.0)


# -- cameras -------------------------------------------------------------------------------------
def _camera(**kw):
    cam = Camera("c", 640, 480, 800.0, 790.0, 321.0, 243.0)
    return replace(cam, **kw)


def test_camera_error_by_hand():
    true = _camera(dist=(-0.1, 0.02, 0.0, 0.0, 0.0))
    est = _camera(fx=802.0, cx=320.5, cy=244.0, dist=(-0.09, 0.02, 1e-4, 0.0, 0.0))
    err = camera_error(est, true)
    assert err.focal_px == pytest.approx(2.0)
    assert err.focal_pct == pytest.approx(0.25)
    np.testing.assert_allclose(err.principal_point_px, [-0.5, 1.0])
    np.testing.assert_allclose(err.distortion, [0.01, 0.0, 1e-4, 0.0, 0.0], atol=1e-15)
    assert err.distortion_rms_px == distortion_difference_rms(est, true) > 0
    zero = camera_error(true, true)
    assert zero.focal_px == 0 and zero.distortion_rms_px == 0


def test_distortion_difference_against_opencv_undistortion():
    # against a distortion-free lens the difference is the lens's own
    # displacement, which OpenCV's undistortPoints computes independently
    lens = _camera(dist=(-0.2, 0.05, 1e-3, -5e-4, 0.0))
    ideal = _camera()
    x, y = np.meshgrid(np.linspace(0, 639, 24), np.linspace(0, 479, 18))
    px = np.stack([x.ravel(), y.ravel()], 1)
    K = np.array(lens.K)
    und = cv2.undistortPoints(px.reshape(-1, 1, 2), K, np.array(lens.dist), P=K,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
                              ).reshape(-1, 2)
    expected = np.sqrt(np.mean(np.sum((px - und) ** 2, axis=1)))
    assert distortion_difference_rms(lens, ideal) == pytest.approx(expected, rel=1e-4)
    assert distortion_difference_rms(ideal, ideal) == 0.0


# -- precision ------------------------------------------------------------------------------------
def test_empirical_over_predicted_by_hand():
    err = np.array([[0.3, -0.1], [0.1, 0.1]])  # mean square 0.03
    sig = np.full((2, 2), 0.1)  # mean square 0.01
    assert empirical_over_predicted(err, sig) == pytest.approx(np.sqrt(3))
    with pytest.raises(ShapeError, match="sigmas"):
        empirical_over_predicted(err, sig[:1])


# -- masks, coverage, contours ---------------------------------------------------------------------
def test_on_mask_and_coverage_by_hand():
    mask = np.zeros((3, 4), bool)
    mask[1, 1:3] = True
    mask[2, 0] = True  # three pixels to cover
    xy = np.array([[1.2, 0.8], [0.9, 1.3], [2.0, 1.0], [3.0, 2.0], [np.nan, 1.0], [-0.6, 2.0],
                   [7.0, 1.0]])
    np.testing.assert_array_equal(on_mask(mask, xy), [True, True, True, False, False, False, False])
    # pixel (1, 1) twice and (1, 2) once: two of the three mask pixels
    assert coverage(mask, xy) == pytest.approx(2 / 3)
    assert coverage(np.zeros((3, 4), bool), xy) == 0.0
    assert coverage(mask, np.zeros((0, 2))) == 0.0
    with pytest.raises(ShapeError, match="xy"):
        coverage(mask, np.zeros((3, 3)))


def test_near_contour_by_hand():
    dist = np.array([[0.0, 1.0, 2.0],
                     [1.0, 2.0, 3.0]])
    xy = np.array([[0.0, 0.0], [1.0, 1.0], [2.4, 1.4], [1.6, 0.2], [5.0, -3.0]])
    np.testing.assert_array_equal(near_contour(dist, xy, 2.0), [True, True, False, True, True])
    np.testing.assert_array_equal(near_contour(dist, xy, 0.5), [True, False, False, False, False])
    with pytest.raises(ShapeError, match="xy"):
        near_contour(dist, [[np.nan, 0.0]], 1.0)


# -- distance summaries ----------------------------------------------------------------------------
def test_distance_summary_by_hand():
    s = distance_summary([0.001, 0.002, 0.003, 0.014, np.nan])
    assert s.count == 4
    assert s.mean == pytest.approx(0.005)
    assert s.rms == pytest.approx(np.sqrt((1 + 4 + 9 + 196) / 4) * 1e-3)
    assert s.median == pytest.approx(0.0025)
    assert s.max == pytest.approx(0.014)
    assert s.p90 == pytest.approx(0.003 + 0.7 * 0.011)  # linear between the 3rd and 4th
    assert s.outlier_fraction == 0.25
    assert distance_summary([0.001, 0.002], outlier=0.0015).outlier_fraction == 0.5
    empty = distance_summary(np.zeros(0))
    assert empty.count == 0 and np.isnan(empty.rms) and np.isnan(empty.outlier_fraction)
    with pytest.raises(ShapeError, match="distances"):
        distance_summary(np.zeros((2, 2)))
