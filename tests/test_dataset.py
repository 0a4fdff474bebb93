import json
import shutil
from dataclasses import replace

import cv2
import numpy as np
import pytest

from mocaplab.camera import Camera, Rig
from mocaplab.dataset import Dataset, DatasetMeta, FrameSource, MemoryDataset, read_frames, read_rig
from mocaplab.errors import DatasetError, FrameCountError, ImageError, RigError, RigFileError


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


# -- cameras of different sizes ----------------------------------------------------------------
SIZES = {"left": (32, 24), "center": (30, 24), "right": (32, 22)}


def mixed(ds, rng):
    m = meta(image_size=(32, 24), image_sizes=tuple(SIZES.values()))
    ds.save_meta(m)
    imgs = {c: rng.integers(1, 256, (3, h, w), dtype=np.uint8) for c, (w, h) in SIZES.items()}
    for c, x in imgs.items():
        ds.save_frames(c, x)
    return m, imgs


@pytest.mark.parametrize("kind", ["folder", "memory"])
def test_cameras_of_different_sizes(tmp_path, rng, kind):
    ds = Dataset(tmp_path / "d") if kind == "folder" else MemoryDataset()
    m, imgs = mixed(ds, rng)
    assert ds.load_meta() == m and m.size_of("center") == (30, 24)
    per = ds.frames_at(1)
    assert [p.shape for p in per] == [(24, 32), (24, 30), (22, 32)]
    assert all(np.array_equal(p, imgs[c][1]) for p, c in zip(per, m.cameras, strict=True))
    stack = ds.load_frames()  # padded at the right and bottom with zeros, nothing moved
    assert stack.shape == (3, 3, 24, 32)
    assert np.array_equal(stack[:, 1, :, :30], imgs["center"]) and not stack[:, 1, :, 30:].any()
    assert np.array_equal(stack[:, 2, :22], imgs["right"]) and not stack[:, 2, 22:].any()
    assert stack[:, 0].min() > 0  # the largest camera is not padded
    assert [f.shape for f in ds.fields_at(2)] == [(12, 32), (12, 30), (11, 32)]
    assert np.array_equal(ds.load_field()[:, 2, :11], imgs["right"][:, 0::2])
    assert ds.load_field("center").shape == (3, 12, 30)


def test_per_camera_sizes_in_dataset_json(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    mixed(ds, rng)
    d = json.loads((tmp_path / "d" / "dataset.json").read_text())
    assert d["image_size"] == {c: list(wh) for c, wh in SIZES.items()}
    assert "image_sizes" not in d
    ds.save_meta(meta())  # one size for all: the plain pair, as before
    assert json.loads((tmp_path / "d" / "dataset.json").read_text())["image_size"] == [32, 24]
    for bad in ({"left": [32, 24], "center": [30, 24]}, {**d["image_size"], "top": [1, 1]},
                {**d["image_size"], "left": [32.5, 24]}):
        (tmp_path / "d" / "dataset.json").write_text(json.dumps({**d, "image_size": bad}))
        with pytest.raises(DatasetError, match="field 'image_size': expected .* for exactly the "
                                               "cameras"):
            ds.load_meta()
    with pytest.raises(DatasetError, match="image_sizes: expected one"):
        meta(image_sizes=((32, 24),))
    with pytest.raises(DatasetError, match="image_size: expected the largest"):
        meta(image_size=(30, 24), image_sizes=tuple(SIZES.values()))


def test_a_camera_of_another_size_than_dataset_json_says(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    mixed(ds, rng)
    ds.save_frames("center", rng.integers(0, 256, (3, 24, 32), dtype=np.uint8))
    with pytest.raises(ImageError, match=r"frames/center: images are 32x24, dataset.json says "
                                         r"image_size 30x24 for camera 'center'"):
        ds.frames_at(0)


def test_the_rig_is_checked_against_the_dataset(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    _, rig = fill(ds, rng)
    cams = list(rig.cameras)
    both = r"rig.json against .*d/dataset.json: "
    ds.save_rig(Rig((cams[1], cams[0], cams[2])))
    with pytest.raises(RigError, match=both + r"the rig has cameras \['center', 'left', 'right'\]"
                                              r".*another order"):
        ds.load_rig()
    ds.save_rig(Rig((cams[0], cams[1], replace(cams[2], name="top"))))
    with pytest.raises(RigError, match=both + ".*other cameras"):
        ds.load_rig()
    ds.save_rig(Rig((cams[0], replace(cams[1], width=30), cams[2])))
    with pytest.raises(RigError, match=both + "camera 'center' is 30x24 in the rig, 32x24 in the "
                                              "dataset"):
        ds.load_rig()
    twin = MemoryDataset(ds.load_meta())
    twin.save_rig(Rig((cams[1], cams[0], cams[2])))
    with pytest.raises(RigError, match=r"<memory>/rig.json against <memory>/dataset.json"):
        twin.load_rig()


# -- streaming -------------------------------------------------------------------------------------
def write_video(path, frames, fourcc, fps=25.0, colour=True):
    h, w = frames.shape[1:]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h), isColor=colour)
    assert out.isOpened()
    for f in frames:
        out.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) if colour else f)
    out.release()


def textured(rng, n, h=48, w=64):
    """Frames that differ from each other (a moving bar over smooth texture)."""
    base = cv2.GaussianBlur(rng.integers(0, 256, (h, w), dtype=np.uint8), (0, 0), 2)
    frames = np.repeat(base[None], n, 0)
    for i in range(n):
        frames[i, :, (3 * i) % w] = 255
        frames[i, (2 * i) % h] = 0
    return frames


def decoded_by_opencv(path):
    """The slow, obviously correct reference: every frame in order, converted by cvtColor."""
    cap, out = cv2.VideoCapture(str(path)), []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    cap.release()
    return np.stack(out)


@pytest.mark.parametrize("fourcc, suffix", [("mp4v", ".mp4"), ("MJPG", ".avi")])
def test_frame_source_seeks_and_streams_as_opencv_decodes(tmp_path, rng, fourcc, suffix):
    path = tmp_path / f"cam{suffix}"
    write_video(path, textured(rng, 60), fourcc)
    ref = decoded_by_opencv(path)
    assert len(ref) == 60
    src = FrameSource(path, cache=3)
    assert (len(src), src.size, src.kind) == (60, (64, 48), "video") and src.fps == 25.0
    order = [0, 1, 2, 3, 40, 41, 10, 59, 58, 5, 5, 30, 22, 0, 33]  # cursor, skips and seeks
    for i in order:
        assert np.array_equal(src[i], ref[i]), i
        assert len(src._cache) <= 3
    assert np.array_equal(src[-1], ref[59])
    assert np.array_equal(src.read([7, 3, 7]), ref[[7, 3, 7]])
    with pytest.raises(ValueError, match="read-only"):
        src[3][0, 0] = 1
    with pytest.raises(FrameCountError, match="asked for frame 60, there are 60"):
        src[60]
    src.close()
    assert np.array_equal(src[12], ref[12])  # reopened when asked again


def test_frame_source_of_an_image_folder_reads_changed_files_again(tmp_path, rng):
    frames = rng.integers(0, 256, (4, 12, 16), dtype=np.uint8)
    folder = tmp_path / "cam"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    src = FrameSource(folder)
    assert np.array_equal(src[2], frames[2]) and src.fps is None
    cv2.imwrite(str(folder / "002.png"), 255 - frames[2])
    assert np.array_equal(src[2], 255 - frames[2])  # not the cached frame of the old file
    assert not src.changed()
    cv2.imwrite(str(folder / "004.png"), frames[0])
    assert src.changed()  # a new file: the dataset opens the folder again


def test_streamed_frames_of_a_dataset(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    imgs, _ = fill(ds, rng)
    for i in range(3):
        assert np.array_equal(ds.frame("center", i), imgs["center"][i])
        assert np.array_equal(ds.field("center", i), imgs["center"][i, 0::2])
    both = ds.fields_at(1)
    assert [f.shape for f in both] == [(12, 32)] * 3
    assert all(len(s._cache) <= ds.frame_cache for s in ds._sources().values())
    ds.save_frames("left", 255 - imgs["left"])  # the dataset's own writes are seen at once
    assert np.array_equal(ds.frame("left", 1), 255 - imgs["left"][1])
    with pytest.raises(FrameCountError, match="asked for frame 3, there are 3"):
        ds.frame("left", 3)
    import pickle  # datasets with open decoders travel to worker processes

    again = pickle.loads(pickle.dumps(ds))
    assert np.array_equal(again.frame("right", 2), imgs["right"][2])
    ds.close()
    assert not ds._sources()


def test_videos_of_other_frame_rates_are_an_error(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    ds.save_meta(meta(frame_count=5, image_size=(64, 48)))
    frames = textured(rng, 5)
    (tmp_path / "d" / "frames").mkdir()
    for c, fps in (("left", 25.0), ("center", 25.0), ("right", 30.0)):
        write_video(tmp_path / "d" / "frames" / f"{c}.avi", frames, "MJPG", fps)
    with pytest.raises(FrameCountError, match=r"right.avi: camera 'right' records 30 frames per "
                                              r"second, camera 'left' \(.*left.avi\) 25"):
        ds.fields_at(0)
    write_video(tmp_path / "d" / "frames" / "right.avi", frames[:4], "MJPG", 25.0)
    with pytest.raises(FrameCountError, match=r"right.avi: 4 images, dataset.json says 5"):
        ds.fields_at(0)


# -- the background model ------------------------------------------------------------------------
def walker(rng, n=9, h=40, w=60, still=False):
    """A textured scene and a bright square that walks across it (or stands in the middle)."""
    scene = cv2.GaussianBlur(rng.integers(0, 256, (h, w), dtype=np.uint8), (0, 0), 1.5)
    frames = np.repeat(scene[None], n, 0)
    for i in range(n):
        x = w // 2 - 8 if still else 2 + i * (w - 18) // (n - 1)
        frames[i, 12:28, x:x + 16] = np.clip(scene[12:28, x:x + 16].astype(int) + 60, 0, 255)
    return scene, frames


@pytest.mark.parametrize("kind", ["folder", "memory"])
def test_background_model_is_computed_once_and_kept(tmp_path, rng, kind):
    from mocaplab.images import foreground_mask

    ds = Dataset(tmp_path / "d") if kind == "folder" else MemoryDataset()
    _, frames = walker(rng)
    ds.save_meta(meta(frame_count=9, image_size=(60, 40), cameras=("a", "b")))
    for c in ("a", "b"):
        ds.save_frames(c, frames)
    fields = frames[:, 0::2]
    bg = ds.background("a")
    assert bg.dtype == np.float32 and np.array_equal(bg, np.median(fields, axis=0))
    assert ds.has_arrays("results/background/a")
    for k in (0, 4, 8):
        m = ds.foreground_mask("a", k, min_area=20)
        assert np.array_equal(m, foreground_mask(fields, k, min_area=20))
        assert 0.8 < m.sum() / (8 * 16) < 1.6  # the square's field (8 rows of 16), blurred
    again = Dataset(tmp_path / "d") if kind == "folder" else ds
    if kind == "folder":
        import mocaplab.images as images

        calls = []
        real = images.median_background
        images.median_background = lambda f: calls.append(1) or real(f)
        try:
            assert np.array_equal(again.background("a"), bg)  # read back, not recomputed
        finally:
            images.median_background = real
        assert not calls
    ds.save_frames("a", 255 - frames)  # other images: computed again
    assert np.array_equal(ds.background("a"), np.median(255 - fields, axis=0))


def test_background_from_an_empty_scene_recording(tmp_path, rng):
    ds = Dataset(tmp_path / "d")
    scene, frames = walker(rng, still=True)  # the subject stays in place: the median keeps it
    ds.save_meta(meta(frame_count=9, image_size=(60, 40), cameras=("a",), interlaced=False))
    ds.save_frames("a", frames)
    hole = ds.foreground_mask("a", 4, min_area=20)
    assert hole.sum() < 0.2 * 16 * 16
    ds.save_frames("a", scene[None].repeat(3, 0), kind="background")
    full = ds.foreground_mask("a", 4, min_area=20)
    assert 0.8 < full.sum() / (16 * 16) < 1.6
    assert str(ds.load_arrays("results/background/a")["source"]) == "background"
    p = tmp_path / "d" / "results" / "background" / "a.npz"
    p.write_bytes(p.read_bytes()[:50])
    fresh = Dataset(tmp_path / "d")
    with pytest.warns(UserWarning, match="a.npz: not a readable .npz file"):
        assert np.array_equal(fresh.background("a"), scene.astype(np.float32))


def test_surface_stage_on_cameras_of_different_sizes(tmp_path, small_dataset):
    """The right camera 8 columns narrower: the stage stacks padded and matches in each camera's
    own image only."""
    from mocaplab.stages import SurfaceStageConfig, run_surface
    from mocaplab.surface import Cloud, half_size_config

    meta0 = small_dataset.load_meta()
    W, H = meta0.image_size
    files = {"frames": {c: str(small_dataset.camera_path(c)) for c in meta0.cameras[:2]}}
    sizes = ((W, H), (W, H), (W - 8, H))
    ds = Dataset(tmp_path / "mixed")
    ds.save_meta(replace(meta0, image_sizes=sizes, files=files, calibration_count=0))
    ds.save_frames("right", np.ascontiguousarray(small_dataset.load_frames("right")[:, :, :W - 8]))
    truth = small_dataset.load_rig("truth/rig.json")
    ds.save_rig(Rig((truth[0], truth[1], replace(truth[2], width=W - 8))))
    same = Dataset(tmp_path / "same")
    same.save_meta(replace(meta0, files={"frames": {c: str(small_dataset.camera_path(c))
                                                    for c in meta0.cameras}},
                           calibration_count=0))
    same.save_rig(truth)
    cfg = SurfaceStageConfig(frames=(1,), matching=half_size_config(n_seeds=12), ply=False)
    rep, ref = run_surface(ds, cfg), run_surface(same, cfg)
    n, n_ref = rep["frames"][0]["points"], ref["frames"][0]["points"]
    assert n_ref > 1000 and 0.9 * n_ref <= n <= n_ref
    cloud = Cloud.from_arrays(ds.load_result("surface", "frame000001"))
    right = cloud.xy[2][np.isfinite(cloud.xy[2, :, 0])]
    assert len(right) > 0.5 * n and right[:, 0].max() <= W - 8 - 0.5


# -- 16-bit images -------------------------------------------------------------------------
def _write16(folder, images):
    folder.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(images):
        assert cv2.imwrite(str(folder / f"{i:06d}.png"), img.astype(np.uint16))


def _top8(values, bits):
    """The slow reference: each value's top 8 of ``bits`` bits, by integer division."""
    return np.array([[min(int(v) // 2 ** (bits - 8), 255) for v in row] for row in values],
                    np.uint8)


@pytest.mark.parametrize("bits", [10, 12, 14, 16])
def test_16_bit_images_keep_their_top_8_significant_bits(tmp_path, rng, bits):
    # a camera's 12-bit pixels stored as they come, 0..4095, are 0..15 in their top
    # 8 of 16 bits: 16 grey levels left of 4096; read at their depth they keep 256
    imgs = rng.integers(0, 2 ** bits, (3, 6, 7))
    imgs[1, 0, 0] = 2 ** bits - 1  # the middle image reaches the top of the range
    imgs[0] //= 3                  # a dark first image: not what decides the depth alone
    _write16(tmp_path / "cam", imgs)
    src = FrameSource(tmp_path / "cam", cache=0)
    got = src.read()
    assert src.bit_depth == bits
    for t in range(3):
        assert np.array_equal(got[t], _top8(imgs[t], bits))
    assert len(np.unique(got[1])) > 32  # not the 16 levels of reading 12 bits as 16
    assert np.array_equal(read_frames(tmp_path / "cam", frames=[0]), got[:1])
    # one image alone is read at its own depth; stated, at the depth given
    from mocaplab.dataset import read_image
    assert np.array_equal(read_image(tmp_path / "cam" / "000001.png"), got[1])
    assert np.array_equal(read_image(tmp_path / "cam" / "000001.png", bit_depth=16),
                          _top8(imgs[1], 16))
    if bits < 16:
        with pytest.raises(ImageError, match=r"000001.png: values up to .* above the "
                           rf"{bits - 2}-bit range"):
            read_image(tmp_path / "cam" / "000001.png", bit_depth=bits - 2)


def test_a_16_bit_folder_reads_every_frame_at_one_depth(tmp_path, rng):
    # first, middle and last images decide; a brighter one between is clipped, with a warning
    imgs = rng.integers(0, 1000, (5, 6, 7))
    imgs[1, 2, 3] = 4000
    _write16(tmp_path / "cam", imgs)
    src = FrameSource(tmp_path / "cam", cache=0)
    assert np.array_equal(src[3], _top8(imgs[3], 10))  # found from frames 0, 2 and 4
    assert src.bit_depth == 10
    with pytest.warns(UserWarning, match=r"000001.png: values up to 4000 lie above the "
                      "10-bit range .* clipped at 255; state bit_depth"):
        assert np.array_equal(src[1], _top8(imgs[1], 10))
    assert src[1][2, 3] == 255
    # stated in dataset.json: every frame at that depth, a value above it an error
    ds = Dataset(tmp_path / "d")
    ds.save_meta(DatasetMeta(name="t", cameras=("cam",), fps=25.0, frame_count=5,
                             image_size=(7, 6), bit_depth=12))
    _write16(tmp_path / "d" / "frames" / "cam", imgs)
    assert json.loads((tmp_path / "d" / "dataset.json").read_text())["bit_depth"] == 12
    assert Dataset(tmp_path / "d").load_meta().bit_depth == 12
    assert np.array_equal(ds.load_frames("cam"), np.stack([_top8(x, 12) for x in imgs]))
    before = ds.input_fingerprint()
    ds.save_meta(replace(ds.load_meta(), bit_depth=10))
    ds = Dataset(tmp_path / "d")
    assert ds.input_fingerprint() != before  # other grey levels: the stages compute again
    with pytest.raises(ImageError, match=r"frames/cam/000001.png: values up to 4000, above "
                       r"the 10-bit range \(0..1023\) given by bit_depth"):
        ds.load_frames("cam")
    # an 8-bit dataset's dataset.json and fingerprint are as before: no bit_depth field
    ds2 = Dataset(tmp_path / "d2")
    fill(ds2, rng)
    assert "bit_depth" not in json.loads((tmp_path / "d2" / "dataset.json").read_text())


@pytest.mark.parametrize("value", [11, 0, True, "12"])
def test_bit_depth_in_dataset_json_is_checked(tmp_path, rng, value):
    ds = dataset_with_meta(tmp_path, rng, bit_depth=value)
    with pytest.raises(DatasetError, match=r"dataset.json: field 'bit_depth': expected one of "
                       r"\[8, 10, 12, 14, 16\]"):
        ds.load_meta()
    with pytest.raises(DatasetError, match="bit_depth: expected one of"):
        FrameSource(tmp_path, bit_depth=value)
