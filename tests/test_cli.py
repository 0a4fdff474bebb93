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


def _help(argv, capsys) -> str:
    import pytest

    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0
    return capsys.readouterr().out


def test_help_is_plain_words_and_lists_the_commands_and_benchmarks(capsys):
    from mocaplab.cli import BENCH_STAGES, RUN_STAGES

    top = _help(["--help"], capsys)
    for cmd in ("new", "synth", "run", "demo", "bench"):
        assert f"  {cmd} " in top
    pages = {cmd: _help([cmd, "--help"], capsys) for cmd in ("new", "synth", "run", "demo", "bench")}
    for text in [top, *pages.values()]:
        for markup in ("``", ":func:", ":class:", ":mod:", ":data:", ".. "):
            assert markup not in text
    assert all(s in pages["bench"] for s in BENCH_STAGES)
    assert all(s in pages["run"] for s in RUN_STAGES)
    assert "--overwrite" in pages["new"] and "--quiet" in pages["synth"]
    assert "--timeout" in pages["demo"] and "--scheduler" in pages["run"]


def test_every_flag_is_in_the_readme():
    import argparse
    from pathlib import Path

    from mocaplab.cli import build_parser

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    section = readme[readme.index("## Commands"):readme.index("## Benchmarks")]
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    missing = [f"{name} {opt}" for name, p in sub.choices.items() for a in p._actions
               for opt in a.option_strings if opt.startswith("--") and opt != "--help"
               and f"`{opt}" not in section]
    assert missing == []


def test_already_there_names_the_flag(tmp_path, capsys):
    from mocaplab.cli import cli_words

    out = tmp_path / "ds"
    assert main(["synth", str(out), "--preset", "small", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["synth", str(out), "--preset", "small", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "already there" in err and "--overwrite" in err and "overwrite=True" not in err
    assert cli_words("x: already there (overwrite=True, or --overwrite, replaces it)") == \
        "x: already there (--overwrite replaces it)"


def test_bench_json_gives_every_figure_every_key():
    from mocaplab.bench.figures import Figure
    from mocaplab.cli import FIGURE_KEYS, json_form

    result = {"bench": "x", "figures": [
        Figure("a", 1.0, "mm", "<= 2").to_dict(),
        Figure("b", 2.0, "").to_dict(),
        Figure("c", float("nan"), "px", ">= 1", peer={"name": "p", "value": 3.0}).to_dict()]}
    figs = json_form(result)["figures"]
    assert [tuple(f)[:6] for f in figs] == [FIGURE_KEYS] * 3
    assert figs[0]["met"] is True and figs[0]["note"] is None
    assert figs[1]["goal"] is None and figs[1]["met"] is None and "peer" not in figs[1]
    assert figs[2]["value"] is None and figs[2]["met"] is False and figs[2]["note"]
    assert figs[2]["peer"] == {"name": "p", "value": 3.0}


def test_schedulers():
    import importlib.util
    from concurrent.futures import Executor

    import pytest

    from mocaplab.cli import open_scheduler
    from mocaplab.errors import ConfigError

    with open_scheduler("serial") as ex:
        assert ex is None
    with open_scheduler("processes") as ex:
        assert isinstance(ex, Executor) and ex.submit(abs, -3).result() == 3
    if importlib.util.find_spec("mocaplab.engine") is None:
        with pytest.raises(ConfigError, match="--scheduler"):
            open_scheduler("tcp://127.0.0.1:1")


def test_run_stops_with_words_when_a_stage_measures_nothing(small_dataset, tmp_path, capsys,
                                                            monkeypatch):
    import mocaplab.stages as stages

    def no_points(dataset, config, executor=None, progress=False):
        return {"stage": "surface", "frames": [{"frame": 0, "points": 0, "seeds": 0,
                                                "warnings": ["no seeds matched"]}],
                "warnings": []}

    def never(*a, **k):
        raise AssertionError("tracking must not run after an empty surface")

    monkeypatch.setattr(stages, "run_surface", no_points)
    monkeypatch.setattr(stages, "run_tracking", never)
    rc = main(["run", str(small_dataset.root), "--stages", "surface", "tracking",
               "--out", str(tmp_path / "report"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "surface: no points measured in frame 0 (no seeds matched)" in err
    assert (tmp_path / "report" / "index.html").is_file()


def test_run_calibrates_and_measures_a_dataset_and_reports(small_dataset, tmp_path, capsys):
    import shutil

    ds = tmp_path / "rec"
    shutil.copytree(small_dataset.root, ds)
    shutil.rmtree(ds / "truth")                      # as a recording: no truth
    assert main(["run", str(ds), "--stages", "surface", "calibration", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert out.index("calibration ...") < out.index("surface ...")
    index = (ds / "report" / "index.html").read_text()
    for figure in ("sigma0", "reprojection_rms_px_max", "frame0_points", "frame0_mask_coverage"):
        assert figure in index
    assert "figures/surface.png" in index and (ds / "report" / "figures" / "surface.png").is_file()
    assert "surface/frame000000.ply" in index        # the exports are linked
    sigma0 = json.loads((ds / "results" / "reports" / "calibration.json").read_text())["sigma0"]
    assert 0.5 < sigma0 < 2.0
    # a rerun resumes: the saved stages are not computed again
    assert main(["run", str(ds), "--stages", "calibration", "surface", "--quiet"]) == 0
    assert "frame 0:" in capsys.readouterr().out


def test_new_dataset_of_12_bit_images(tmp_path, capsys, rng):
    import cv2

    rec = tmp_path / "rec"
    for c in ("left", "right"):
        (rec / c).mkdir(parents=True)
        for i in range(4):
            cv2.imwrite(str(rec / c / f"{i:04d}.tif"),
                        rng.integers(0, 4096, (24, 32)).astype(np.uint16))
    args = ["new", str(tmp_path / "mine"), "--frames", str(rec / "left"), str(rec / "right"),
            "--fps", "60"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "left (image folder, 16-bit files holding 12-bit values): 4 frames of 32x24" in out
    assert "16-bit images: read as 12-bit values" in out and "--bit-depth" in out
    assert "bit_depth" not in json.loads((tmp_path / "mine" / "dataset.json").read_text())
    assert main([*args, "--overwrite", "--bit-depth", "14"]) == 0
    assert "16-bit images: read as" not in capsys.readouterr().out
    assert json.loads((tmp_path / "mine" / "dataset.json").read_text())["bit_depth"] == 14
