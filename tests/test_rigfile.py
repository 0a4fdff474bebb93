import json

import numpy as np
import pytest

from mocaplab.camera import Rig
from mocaplab.errors import RigFileError
from mocaplab.rigfile import rig_from_dict, rig_from_toml, rig_to_dict, rig_to_toml
from mocaplab.testing import points_in_front, random_camera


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
