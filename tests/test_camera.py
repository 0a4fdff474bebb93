import json

import cv2
import numpy as np
import pytest

from mocaplab.camera import (
    Camera,
    Rig,
    distort,
    rig_from_dict,
    rig_from_toml,
    rig_to_dict,
    rig_to_toml,
    undistort,
)
from mocaplab.errors import RigFileError, ShapeError
from mocaplab.geometry import matrix_from_rotvec


def random_camera(rng, name="cam", w=768, h=576):
    f = rng.uniform(500, 1500)
    dist = (rng.uniform(-0.3, 0.1), rng.uniform(-0.1, 0.2), rng.uniform(-2e-3, 2e-3),
            rng.uniform(-2e-3, 2e-3), rng.uniform(-0.05, 0.05))
    return Camera(name, w, h, f, f * rng.uniform(0.98, 1.02), w / 2 + rng.uniform(-20, 20),
                  h / 2 + rng.uniform(-20, 20), dist, tuple(rng.normal(0, 0.6, 3)),
                  tuple(rng.normal(0, 1.0, 3)))


def points_in_front(cam, rng, n=500):
    # points in the camera's field of view, 1-8 m away
    xn = rng.uniform(-0.35, 0.35, (n, 2))
    z = rng.uniform(1.0, 8.0, n)
    Xc = np.concatenate([xn * z[:, None], z[:, None]], 1)
    return (Xc - cam.t) @ cam.R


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


def make_rig(rng, n=3):
    return Rig(tuple(random_camera(rng, f"c{i}") for i in range(n)), {"note": "test"})


def test_rig_dict_round_trip_is_exact(rng):
    rig = make_rig(rng)
    again = rig_from_dict(json.loads(json.dumps(rig_to_dict(rig))))
    assert again == rig
    assert again.names == ["c0", "c1", "c2"]
    assert again["c1"] is again[1]


def test_rig_toml_round_trip_is_exact(rng):
    rig = make_rig(rng)
    text = rig_to_toml(rig)
    assert "[cam_0]" in text and "distortions" in text
    again = rig_from_toml(text)
    for a, b in zip(rig, again, strict=True):
        assert a == b


def test_toml_reads_short_distortion_lists():
    text = """
[cam_0]
name = "a"
size = [640, 480]
matrix = [[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]]
distortions = [-0.1, 0.01, 0.001, 0.002]
rotation = [0.0, 0.0, 0.0]
translation = [0.0, 0.0, 0.0]
"""
    cam = rig_from_toml(text)[0]
    assert cam.dist == (-0.1, 0.01, 0.001, 0.002, 0.0)


def test_toml_is_readable_by_aniposelib(rng, tmp_path):
    aniposelib = pytest.importorskip("aniposelib.cameras")
    rig = make_rig(rng)
    path = tmp_path / "calibration.toml"
    path.write_text(rig_to_toml(rig))
    group = aniposelib.CameraGroup.load(str(path))
    X = points_in_front(rig[0], rng, 20)
    theirs = group.project(X)  # (C, N, 2)
    ours = rig.project(X)
    # compare where a camera really sees the point (aniposelib projects all)
    seen = np.stack([c.in_image(np.nan_to_num(p, nan=-1e9)) for c, p in zip(rig, ours)])
    assert seen[0].all()
    assert np.max(np.abs(theirs[seen] - ours[seen])) < 1e-6


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("cameras"), "missing field 'cameras'"),
    (lambda d: d["cameras"][1].update(dist=[0.0] * 4), r"cameras\[1\].dist: expected a list of 5"),
    (lambda d: d["cameras"][0].update(fx="900"), r"cameras\[0\].fx: expected a finite number"),
    (lambda d: d["cameras"][2].update(fy=-1.0), "positive focal"),
    (lambda d: d["cameras"][0].pop("rotvec"), r"cameras\[0\]: missing field 'rotvec'"),
    (lambda d: d["cameras"][1].update(name="c0"), "unique"),
    (lambda d: d.update(format="other"), "field 'format'"),
])
def test_malformed_rig_names_the_field(rng, mutate, message):
    d = rig_to_dict(make_rig(rng))
    mutate(d)
    with pytest.raises(RigFileError, match=message):
        rig_from_dict(d, source="rig.json")


def test_malformed_toml_names_the_section():
    with pytest.raises(RigFileError, match=r"\[cam_0\].matrix"):
        rig_from_toml('[cam_0]\nsize = [1, 1]\nmatrix = [1]\ndistortions = [0.0]\n'
                      'rotation = [0.0, 0.0, 0.0]\ntranslation = [0.0, 0.0, 0.0]\n')
    with pytest.raises(RigFileError, match="not valid TOML"):
        rig_from_toml("[cam_0")
    with pytest.raises(RigFileError, match="fisheye"):
        rig_from_toml('[cam_0]\nfisheye = true\n')
