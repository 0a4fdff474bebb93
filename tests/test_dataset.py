import json
import shutil

import cv2
import numpy as np
import pytest

from mocaplab.camera import Camera, Rig
from mocaplab.dataset import Dataset, DatasetMeta, MemoryDataset, read_frames, read_rig
from mocaplab.errors import DatasetError, FrameCountError, ImageError, RigFileError


def meta(**kw):
    d = dict(name="t", cameras=("left", "center", "right"), fps=25.0, frame_count=3,
             image_size=(32, 24), interlaced=True, parity=0, bar_length=1.0)
    d.update(kw)
    return DatasetMeta(**d)


def fill(ds, rng, m=None):
    m = m or meta()
    ds.save_meta(m)
    imgs = {c: rng.integers(0, 256, (m.frame_count, 24, 32), dtype=np.uint8) for c in m.cameras}
    for c, x in imgs.items():
        ds.save_frames(c, x)
    rig = Rig(tuple(Camera(c, 32, 24, 30.0, 30.0, 16, 12, (0.1, 0, 0, 0, 0), (0, 0.1 * i, 0),
                           (i, 0, 0)) for i, c in enumerate(m.cameras)))
    ds.save_rig(rig)
    ds.save_arrays("results/surface/frame000000", {"xyz": rng.normal(size=(5, 3))})
    return imgs, rig


@pytest.mark.parametrize("kind", ["folder", "memory"])
def test_round_trip_is_bitwise(tmp_path, rng, kind):
    ds = Dataset(tmp_path / "d") if kind == "folder" else MemoryDataset()
    imgs, rig = fill(ds, rng)
    all_ = ds.load_frames()
    assert all_.shape == (3, 3, 24, 32) and all_.dtype == np.uint8
    for i, c in enumerate(("left", "center", "right")):
        assert np.array_equal(all_[:, i], imgs[c])
    assert np.array_equal(ds.load_frames("center", frames=[2]), imgs["center"][[2]])
    assert ds.load_rig() == rig
    assert ds.load_meta() == meta()
    a = ds.load_result("surface", "frame000000")["xyz"]
    assert a.shape == (5, 3)
    f = ds.load_field("left")
    assert np.array_equal(f, imgs["left"][:, 0::2])
    assert ds.load_field_rig()[0].fy == 15.0


def test_writes_leave_no_temporary_files(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    fill(ds, rng)
    assert not [p for p in (tmp_path / "d").rglob("*") if p.name.endswith(".tmp")]


def test_anipose_rig_file(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    _, rig = fill(ds, rng)
    ds.save_rig(rig, "calibration.toml")
    assert read_rig(tmp_path / "d" / "calibration.toml") == Rig(rig.cameras)


def test_missing_camera_folder(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    fill(ds, rng)
    shutil.rmtree(tmp_path / "d" / "frames" / "right")
    with pytest.raises(DatasetError, match=r"frames/right: missing camera folder .*'right'"):
        ds.load_frames()


def test_frame_counts_that_disagree(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    fill(ds, rng)
    (tmp_path / "d" / "frames" / "center" / "000002.png").unlink()
    with pytest.raises(FrameCountError, match=r"frames/center: 2 images, dataset.json says 3"):
        ds.load_frames()
    ds.save_meta(meta(frame_count=0))  # unknown count: cameras must still agree
    with pytest.raises(FrameCountError, match="cameras disagree"):
        ds.load_frames()


def test_mismatched_sizes_across_cameras(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    fill(ds, rng)
    ds.save_frames("left", rng.integers(0, 256, (3, 24, 30), dtype=np.uint8))
    with pytest.raises(ImageError, match=r"frames/left: images are 30x24, dataset.json says "
                                         r"image_size 32x24"):
        ds.load_frames()


def test_size_change_within_a_camera(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    fill(ds, rng)
    cv2.imwrite(str(tmp_path / "d" / "frames" / "left" / "000001.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(ImageError, match=r"000001.png: image size"):
        ds.load_frames("left")


def test_unreadable_file(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    fill(ds, rng)
    (tmp_path / "d" / "frames" / "left" / "000001.png").write_bytes(b"not a png")
    with pytest.raises(ImageError, match=r"000001.png: not a readable image"):
        ds.load_frames()


def test_malformed_rig_file(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    fill(ds, rng)
    path = tmp_path / "d" / "rig.json"
    d = json.loads(path.read_text())
    d["cameras"][1]["t"] = [0, 0]
    path.write_text(json.dumps(d))
    with pytest.raises(RigFileError, match=r"rig.json: cameras\[1\].t: expected a list of 3"):
        ds.load_rig()
    path.write_text("{ not json")
    with pytest.raises(RigFileError, match="rig.json: not valid JSON"):
        ds.load_rig()
    path.unlink()
    with pytest.raises(RigFileError, match="rig file not found"):
        ds.load_rig()


def test_malformed_dataset_json(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    fill(ds, rng)
    p = tmp_path / "d" / "dataset.json"
    d = json.loads(p.read_text())
    d["fps"] = "fast"
    p.write_text(json.dumps(d))
    with pytest.raises(DatasetError, match="dataset.json: field 'fps': expected frames per second"):
        ds.load_meta()
    p.unlink()
    with pytest.raises(DatasetError, match="dataset.json: missing"):
        ds.load_meta()
    with pytest.raises(DatasetError, match="dataset folder not found"):
        Dataset(tmp_path / "nowhere").load_meta()


def test_unknown_camera(tmp_path, rng):
    ds = MemoryDataset()
    fill(ds, rng)
    with pytest.raises(DatasetError, match="camera 'top' is not in dataset.json"):
        ds.load_frames("top")


def test_video_file_source(tmp_path, rng):
    frames = rng.integers(0, 256, (5, 48, 64), dtype=np.uint8)
    frames = cv2.GaussianBlur(frames.transpose(1, 2, 0), (0, 0), 3).transpose(2, 0, 1)
    path = tmp_path / "cam.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (64, 48), isColor=False)
    assert w.isOpened()
    for f in frames:
        w.write(f)
    w.release()
    got = read_frames(path)
    assert got.shape == frames.shape
    assert np.abs(got.astype(int) - frames).mean() < 4  # MJPG is lossy
    assert read_frames(path, frames=[1, 3]).shape == (2, 48, 64)
    with pytest.raises(FrameCountError):
        read_frames(path, frames=[7])
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"garbage")
    with pytest.raises(ImageError, match="bad.avi"):
        read_frames(bad)


def dataset_with_meta(tmp_path, rng, **changes):
    """A filled folder dataset whose dataset.json has ``changes`` written into it."""
    ds = Dataset(tmp_path / "d")
    fill(ds, rng)
    p = tmp_path / "d" / "dataset.json"
    p.write_text(json.dumps({**json.loads(p.read_text()), **changes}))
    return ds


@pytest.mark.parametrize("key, value, message", [
    ("interlaced", "false", "'interlaced': expected true or false, got 'false'"),
    ("interlaced", 1, "'interlaced': expected true or false"),
    ("fps", float("nan"), "'fps': expected frames per second > 0, got nan"),
    ("fps", 0, "'fps': expected frames per second > 0"),
    ("fps", True, "'fps': expected frames per second"),
    ("frame_count", 2.5, "'frame_count': expected a whole number"),
    ("frame_count", -1, "'frame_count': expected a whole number >= 0"),
    ("image_size", [32.0, 24], "'image_size': expected \\[width, height\\]"),
    ("image_size", [True, 24], "'image_size'"),
    ("parity", True, "'parity': expected 0 or 1"),
    ("first_field", 2, "'first_field': expected 0 or 1"),
    ("field_delay", -0.02, "'field_delay': expected seconds > 0"),
    ("bar_length", 0, "'bar_length': expected metres > 0"),
    ("bar_length", "1 m", "'bar_length': expected metres > 0"),
    ("calibration_count", "10", "'calibration_count'"),
    ("source", 3, "'source': expected a string"),
    ("extra", [], "'extra': expected an object"),
    ("name", None, "'name': expected a string"),
    ("cameras", ["a", "a"], "'cameras': expected a list of unique"),
    ("format", "other", "'format'"),
])
def test_dataset_json_types_are_strict(tmp_path, rng, key, value, message):
    ds = dataset_with_meta(tmp_path, rng, **{key: value})
    with pytest.raises(DatasetError, match="dataset.json: field " + message):
        ds.load_meta()


def test_unknown_dataset_json_keys_are_a_warning(tmp_path, rng):
    ds = dataset_with_meta(tmp_path, rng, frame_rate=60)
    with pytest.warns(UserWarning, match=r"unknown field\(s\) \['frame_rate'\]"):
        meta = ds.load_meta()
    assert meta.fps == 25.0


def test_memory_twin_of_a_folder_dataset(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    _, rig = fill(ds, rng)
    true = Rig(tuple(Camera(c, 32, 24, 31.0, 31.0, 16.0, 12.0) for c in rig.names))
    ds.save_rig(true, "truth/rig.json")
    twin = MemoryDataset.from_dataset(ds, rigs=("rig.json", "truth/rig.json"))
    assert twin.load_meta() == ds.load_meta()
    assert np.array_equal(twin.load_frames(), ds.load_frames())
    assert twin.load_rig() == rig and twin.load_rig("truth/rig.json") == true
    assert not twin.has_arrays("results/surface/frame000000")  # results are not copied
    twin.save_json("results/reports/x.json", {"a": 1})
    assert not (tmp_path / "d" / "results" / "reports").exists()  # the twin writes nothing to disk


@pytest.mark.parametrize("kind", ["folder", "memory"])
def test_exports_round_trip(tmp_path, kind):
    ds = Dataset(tmp_path / "d") if kind == "folder" else MemoryDataset()
    assert not ds.has_export("surface/frame000000.ply")
    ds.save_export("surface/frame000000.ply", b"ply\nend_header\n")
    assert ds.has_export("surface/frame000000.ply")
    assert ds.load_export("surface/frame000000.ply") == b"ply\nend_header\n"
    if kind == "folder":
        assert (tmp_path / "d" / "exports" / "surface" / "frame000000.ply").is_file()
    with pytest.raises(DatasetError):
        ds.load_export("surface/missing.ply")
