
import cv2
import numpy as np
import pytest

from mocaplab.camera import Camera, Rig, default_template, distort, undistort
from mocaplab.errors import ConfigError, RigError, ShapeError
from mocaplab.rotations import matrix_from_rotvec
from mocaplab.testing import points_in_front, random_camera


def test_projection_equals_opencv(rng):
    for _ in range(20):
        cam = random_camera(rng)
        X = points_in_front(cam, rng)
        ours = cam.project(X)
        cv, _ = cv2.projectPoints(X, np.array(cam.rotvec), np.array(cam.tvec), cam.K,
                                  np.array(cam.dist))
        assert np.max(np.abs(ours - cv[:, 0])) < 1e-6


def test_points_behind_camera_are_nan(rng):
    cam = random_camera(rng)
    X = points_in_front(cam, rng, 10)
    Xb = cam.centre - (X - cam.centre)
    assert np.all(np.isnan(cam.project(Xb)))


def test_distort_undistort_round_trip(rng):
    for _ in range(20):
        cam = random_camera(rng)
        xy = np.stack([rng.uniform(0, cam.width - 1, 2000), rng.uniform(0, cam.height - 1, 2000)], 1)
        xn = cam.pixel_to_normalized(xy)
        back = cam.normalized_to_pixel(xn)
        assert np.max(np.abs(back - xy)) < 1e-6
        xd = distort(xn, cam.dist)
        assert np.max(np.abs(undistort(xd, cam.dist) - xn)) * cam.fx < 1e-6


def test_undistort_flags_points_outside_the_lens():
    # beyond its fold the polynomial cannot be inverted: no silent garbage
    xn = undistort(np.array([[3.0, 3.0]]), (-0.4, 0.0, 0.0, 0.0, 0.0))
    assert np.all(np.isnan(xn))


def test_jacobian_matches_finite_differences(rng):
    cam = random_camera(rng)
    X = points_in_front(cam, rng, 50)
    _, J = cam.project_with_jacobian(X)
    h = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        num = (cam.project(X + d) - cam.project(X - d)) / (2 * h)
        assert np.allclose(J[:, :, k], num, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("parity", [0, 1])
def test_field_camera_is_frame_camera_in_field_rows(rng, parity):
    cam = random_camera(rng)
    X = points_in_front(cam, rng, 100)
    frame = cam.project(X)
    fld = cam.field(parity).project(X)
    assert np.allclose(fld[:, 0], frame[:, 0], atol=1e-9)
    assert np.allclose(fld[:, 1], (frame[:, 1] - parity) / 2, atol=1e-9)
    assert cam.field(parity).height == 288


def test_camera_rejects_wrong_lengths():
    with pytest.raises(ShapeError, match="dist"):
        Camera("c", 10, 10, 1, 1, 5, 5, dist=(0.1, 0.2))


def test_from_matrices_round_trip(rng):
    cam = random_camera(rng)
    again = Camera.from_matrices(cam.name, cam.size, cam.K, cam.dist, cam.R, cam.t)
    assert np.allclose(again.R, cam.R, atol=1e-12)
    assert np.allclose(again.K, cam.K)
    assert np.allclose(matrix_from_rotvec(again.rotvec), cam.R, atol=1e-12)


def test_default_template_is_the_middle_camera():
    assert [default_template(n) for n in (1, 2, 3, 4, 5)] == [0, 1, 1, 2, 2]
    with pytest.raises(ConfigError, match="n_cameras"):
        default_template(0)


def test_rig_rejects_duplicate_names_and_no_cameras(rng):
    cam = random_camera(rng)
    with pytest.raises(RigError, match="unique"):
        Rig((cam, cam))
    with pytest.raises(RigError, match="at least one"):
        Rig(())


def test_with_pose_rejects_a_matrix_that_is_not_a_rotation(rng):
    cam = random_camera(rng)
    with pytest.raises(ShapeError, match="orthonormal"):
        cam.with_pose(np.diag([1.0, 1.0, 1.1]), np.zeros(3))
    with pytest.raises(ShapeError, match="det"):
        cam.with_pose(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
