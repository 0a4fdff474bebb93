import json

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
