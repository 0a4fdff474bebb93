import json

import numpy as np

from mocaplab.cli import main


def test_synth_and_bench_commands(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[motion]\nframes = 2\n[bar]\npositions = 60\n")
    out = tmp_path / "ds"
    assert main(["synth", str(out), "--preset", "small", "--config", str(cfg), "--quiet"]) == 0
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["frame_count"] == 2 and meta["calibration_count"] == 60
    assert main(["synth", str(out), "--preset", "small", "--quiet"]) == 2  # exists already
    assert "already there" in capsys.readouterr().err
    assert main(["bench", "synth", "--dataset", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["bench"] == "synth" and res["machine"]["cores"] >= 1
    figs = {f["name"]: f for f in res["figures"]}
    assert figs["true_correspondence_ncc_median"]["value"] > 0.5
    assert figs["correspondence_roundtrip_px_p99"]["met"] is True
    assert main(["bench", "nothing", "--dataset", str(out)]) == 2


def test_bad_config_is_a_clear_error(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[studio]\nx = 1\n")
    assert main(["synth", str(tmp_path / "d"), "--preset", "small", "--config", str(cfg)]) == 2
    assert "unknown section or key 'studio'" in capsys.readouterr().err


def test_bench_body_measures_every_figure(small_dataset, capsys):
    assert main(["bench", "body", "--dataset", str(small_dataset.root), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    figs = {f["name"]: f for f in res["figures"]}
    assert all(f["value"] is not None for f in figs.values())
    assert figs["field_with_jacobian_s"]["value"] > 0 and figs["layered_skin_s"]["value"] > 0
    # the default model at the studio's true states is within centimetres of its body
    assert 2.0 < figs["model_to_studio_mean_distance_mm"]["value"] < 30.0


def _recording(tmp_path, rng, n=10, bar=12):
    """Three cameras as a user brings them: an mp4v video, an MJPG video (4 columns narrower)
    and an image folder, with a bar recording each."""
    import cv2

    def frames(k, h, w):
        base = cv2.GaussianBlur(rng.integers(0, 256, (h, w), dtype=np.uint8), (0, 0), 2)
        out = np.repeat(base[None], k, 0)
        for i in range(k):
            out[i, :, 2 * i] = 255
        return out

    def video(path, imgs, fourcc, fps=25.0):
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps,
                            imgs.shape[:0:-1], isColor=True)
        for f in imgs:
            w.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
        w.release()

    rec = tmp_path / "recording"
    (rec / "bar").mkdir(parents=True)
    video(rec / "left.mp4", frames(n, 48, 64), "mp4v")
    video(rec / "center.avi", frames(n, 48, 60), "MJPG")
    (rec / "right").mkdir()
    for i, f in enumerate(frames(n, 48, 64)):
        cv2.imwrite(str(rec / "right" / f"img{i:03d}.png"), f)
    video(rec / "bar" / "left.mp4", frames(bar, 48, 64), "mp4v")
    video(rec / "bar" / "center.avi", frames(bar, 48, 60), "MJPG")
    (rec / "bar" / "right").mkdir()
    for i, f in enumerate(frames(bar, 48, 64)):
        cv2.imwrite(str(rec / "bar" / "right" / f"{i:03d}.jpg"), f)
    return rec, video, frames


def test_new_dataset_from_videos_and_folders_of_mixed_sizes(tmp_path, capsys, rng):
    from mocaplab.camera import Camera, Rig
    from mocaplab.dataset import Dataset, write_rig

    rec, _, _ = _recording(tmp_path, rng)
    rig = Rig(tuple(Camera(c, w, 48, 80.0, 80.0, w / 2, 24.0, (0.01, 0, 0, 0, 0), (0, 0, 0),
                           (0.3 * i, 0, 0))
                    for i, (c, w) in enumerate((("left", 64), ("center", 60), ("right", 64)))))
    write_rig(rec / "calibration.toml", Rig((rig[2], rig[0], rig[1])))  # anipose, another order
    ds_dir = tmp_path / "mine"
    args = ["new", str(ds_dir), "--frames", str(rec / "left.mp4"), str(rec / "center.avi"),
            str(rec / "right"), "--calibration", str(rec / "bar" / "left.mp4"),
            str(rec / "bar" / "center.avi"), str(rec / "bar" / "right"),
            "--rig", str(rec / "calibration.toml"), "--interlaced", "1", "--bar-length", "0.8",
            "--focal", "900"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "left.mp4 (video FMP4, 25 fps): 10 frames of 64x48" in out
    assert "center.avi (video MJPG, 25 fps): 10 frames of 60x48" in out
    assert "right (image folder): 10 frames of 64x48" in out
    assert "cameras of different sizes: right 64x48, left 64x48, center 60x48" in out
    assert "referenced where it is" in out and "not copied" in out
    assert "calibration.toml written as" in out
    meta = json.loads((ds_dir / "dataset.json").read_text())
    assert meta["cameras"] == ["right", "left", "center"]  # the rig's order, matched by name
    assert meta["image_size"] == {"right": [64, 48], "left": [64, 48], "center": [60, 48]}
    assert (meta["frame_count"], meta["calibration_count"], meta["fps"]) == (10, 12, 25.0)
    assert meta["interlaced"] is True and meta["parity"] == 1 and meta["bar_length"] == 0.8
    assert meta["extra"] == {"focal_guess": 900.0}
    assert not (ds_dir / "frames").exists()  # nothing copied or linked
    ds = Dataset(ds_dir)
    assert ds.load_rig() == Rig((rig[2], rig[0], rig[1]))
    assert [f.shape for f in ds.fields_at(3)] == [(24, 64), (24, 64), (24, 60)]
    assert ds.load_frames(kind="calibration").shape == (12, 3, 48, 64)
    assert ds.background("center").shape == (24, 60)
    # an existing dataset.json is never replaced without --overwrite
    assert main(args) == 2
    assert "dataset.json: already there" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0


def test_new_dataset_copies_when_asked_and_checks_what_it_finds(tmp_path, capsys, rng):
    from mocaplab.camera import Camera, Rig
    from mocaplab.dataset import Dataset, write_rig

    rec, video, frames = _recording(tmp_path, rng)
    base = ["--frames", str(rec / "left.mp4"), str(rec / "center.avi"), str(rec / "right")]
    assert main(["new", str(tmp_path / "c"), *base, "--copy"]) == 0
    assert "copied to" in capsys.readouterr().out
    assert (tmp_path / "c" / "frames" / "left.mp4").is_file()
    assert len(list((tmp_path / "c" / "frames" / "right").iterdir())) == 10
    assert "files" not in json.loads((tmp_path / "c" / "dataset.json").read_text())
    assert Dataset(tmp_path / "c").load_frames().shape == (10, 3, 48, 64)

    def fails(argv, message):
        assert main(["new", str(tmp_path / "bad"), *argv]) == 2
        err = capsys.readouterr().err
        assert message in err, err
        assert not (tmp_path / "bad" / "dataset.json").exists()

    fails(["--frames", str(rec / "right")], "image folders carry no frame rate")
    video(rec / "short.avi", frames(9, 48, 60), "MJPG")
    fails(["--frames", str(rec / "left.mp4"), str(rec / "short.avi")],
          "short.avi: camera 'short' has 9 frames, camera 'left'")
    video(rec / "fast.avi", frames(10, 48, 60), "MJPG", fps=30.0)
    fails(["--frames", str(rec / "left.mp4"), str(rec / "fast.avi")],
          "fast.avi: camera 'fast' records 30 frames per second, camera 'left'")
    fails([*base, "--calibration", str(rec / "bar" / "left.mp4")],
          "calibration: expected one recording per camera (3")
    fails([*base, "--calibration", str(rec / "bar" / "center.avi"), str(rec / "bar" / "left.mp4"),
           str(rec / "bar" / "right")], "camera 'left''s calibration images are 60x48, its frames")
    fails(["--frames", str(rec / "left.mp4"), str(rec / "bar" / "left.mp4")],
          "expected unique camera names")
    fails([*base, "--fps", "nan"], "fps: expected a number > 0")
    two = Rig(tuple(Camera(c, 64, 48, 80.0, 80.0, 32.0, 24.0) for c in ("left", "right")))
    write_rig(rec / "two.json", two)
    fails([*base, "--rig", str(rec / "two.json")], "the rig has cameras ['left', 'right']")
    three = Rig(tuple(Camera(c, 64, 48, 80.0, 80.0, 32.0, 24.0) for c in ("left", "center",
                                                                       "right")))
    write_rig(rec / "three.toml", three)
    fails([*base, "--rig", str(rec / "three.toml")],
          "three.toml: camera 'center' is 64x48 in the rig, 60x48 in")
    (rec / "garbage.mp4").write_bytes(b"not a video")
    fails(["--frames", str(rec / "garbage.mp4"), str(rec / "left.mp4")], "garbage.mp4")
