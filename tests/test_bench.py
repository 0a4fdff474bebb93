"""The benchmarks' figure type, goals, table, timing helper, registry and OpenCV peer."""

import dataclasses

import numpy as np
import pytest

from mocaplab import MemoryDataset
from mocaplab.bench import BENCHES, Figure, format_table, goal_met, parse_goal, run_bench
from mocaplab.bench import timing as timing_module
from mocaplab.bench.peers import lucas_kanade
from mocaplab.bench.timing import best_time
from mocaplab.errors import ConfigError, ShapeError
from mocaplab.testing import warped_pair


# -- goals ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("goal, parsed", [
    ("<= 1.5", ("<=", None, 1.5)),
    (" >=0.9 ", (">=", 0.9, None)),
    ("< 1e-3", ("<", None, 1e-3)),
    ("> -2", (">", -2.0, None)),
    ("0.8-1.2", ("range", 0.8, 1.2)),
    ("0.7 - 1.5", ("range", 0.7, 1.5)),
])
def test_parse_goal(goal, parsed):
    assert tuple(parse_goal(goal)) == parsed


@pytest.mark.parametrize("value, goal, met", [
    (1.5, "<= 1.5", True), (1.5, "< 1.5", False), (1.6, "<= 1.5", False),
    (0.9, ">= 0.9", True), (0.9, "> 0.9", False), (1.0, "> 0.9", True),
    (0.8, "0.8-1.2", True), (1.2, "0.8-1.2", True), (1.21, "0.8-1.2", False), (0.5, "0.8-1.2", False),
])
def test_goal_met_at_the_edges(value, goal, met):
    assert goal_met(value, goal) is met


@pytest.mark.parametrize("goal", ["about 1", "== 1", "1.2.3-4", "<= ", ""])
def test_a_goal_that_does_not_parse_is_a_config_error(goal):
    with pytest.raises(ConfigError, match="goal: expected"):
        parse_goal(goal)
    with pytest.raises(ValueError):
        Figure("x", 1.0, goal=goal)


# -- figures -------------------------------------------------------------------------------------
def test_figure_sets_met_from_its_goal_and_converts_its_value():
    f = Figure("rms_mm", np.float32(1.25), "mm", "<= 1.5", peer={"name": "p", "value": 3.0})
    assert type(f.value) is float and f.met is True
    assert f.to_dict() == {"name": "rms_mm", "value": 1.25, "unit": "mm", "goal": "<= 1.5",
                           "met": True, "peer": {"name": "p", "value": 3.0}}
    assert Figure("n", 3).to_dict() == {"name": "n", "value": 3.0, "unit": ""}
    assert Figure("n", 3).met is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.value = 2.0


def test_a_figure_not_measured_has_a_null_value_fails_its_goal_and_says_why():
    f = Figure("rms_mm", float("inf"), "mm", "<= 1.5", note="triplets")
    assert f.value is None and f.met is False and f.note == "triplets; not finite (inf)"
    d = Figure("peer_rms_mm", None, "mm", note="peer not installed").to_dict()
    assert d == {"name": "peer_rms_mm", "value": None, "unit": "mm", "note": "peer not installed"}


# -- table ---------------------------------------------------------------------------------------
def test_format_table_rows():
    results = [{"bench": "surface", "figures": [
        Figure("rms_to_truth_mm", 1.21, "mm", "<= 1.5",
               peer={"name": "opencv_sgbm", "value": 3.4}).to_dict(),
        Figure("outliers", 2.5e-5, "", "<= 1e-6", note="few").to_dict(),
        Figure("points", 123456, "").to_dict(),
        Figure("missing", None, "mm").to_dict(),
    ]}]
    lines = format_table(results).splitlines()
    assert lines[0] == "| bench | figure | value | unit | goal | met | peer | note |"
    assert lines[2] == "| surface | rms_to_truth_mm | 1.21 | mm | <= 1.5 | yes | opencv_sgbm: 3.4 |  |"
    assert lines[3] == "| surface | outliers | 2.500e-05 |  | <= 1e-6 | **no** |  | few |"
    assert lines[4] == "| surface | points | 1.235e+05 |  |  |  |  |  |"
    assert lines[5] == "| surface | missing | n/a | mm |  |  |  |  |"
    assert len(lines) == 6


# -- timing --------------------------------------------------------------------------------------
def test_best_time_is_the_shortest_of_three_calls(monkeypatch):
    clock = iter([0.0, 5.0, 10.0, 12.0, 20.0, 23.0])  # calls of 5, 2 and 3 seconds
    monkeypatch.setattr(timing_module.time, "perf_counter", lambda: next(clock))
    sleeps = []
    monkeypatch.setattr(timing_module.time, "sleep", sleeps.append)
    calls = []
    seconds, out = best_time(lambda x: calls.append(x) or len(calls), "a", settle=True)
    assert seconds == 2.0 and out == 3 and calls == ["a"] * 3
    assert sleeps == [0.5] * 3


def test_best_time_warm_up_is_one_untimed_call_first():
    calls = []
    seconds, out = best_time(lambda: calls.append(1) or len(calls), warm_up=True)
    assert len(calls) == 4 and out == 4 and seconds >= 0


# -- registry and JSON form ------------------------------------------------------------------------
def test_run_bench_gives_the_json_form(monkeypatch):
    from mocaplab.dataset import DatasetMeta

    ds = MemoryDataset()
    ds.save_meta(DatasetMeta("tiny", ("a", "b"), 25.0, 1, (64, 48)))
    monkeypatch.setitem(BENCHES, "fake", lambda dataset: [Figure("x", 1.0, "s", "<= 2")])
    (res,) = run_bench("fake", ds)
    assert res["bench"] == "fake" and res["dataset"] == "tiny"
    assert res["machine"]["cores"] >= 1 and res["seconds"] >= 0
    assert res["figures"] == [{"name": "x", "value": 1.0, "unit": "s", "goal": "<= 2", "met": True}]


def test_run_bench_names_the_stages_it_knows():
    assert list(BENCHES) == ["synth", "calib", "lsm", "surface", "track", "body", "fit", "loading",
                             "engine"]
    from mocaplab.cli import BENCH_STAGES

    assert list(BENCH_STAGES) == list(BENCHES)  # what `mocaplab bench --help` lists
    with pytest.raises(ConfigError, match="stage: expected one of .*'calib'.*'all'.*got 'nope'"):
        run_bench("nope")


# -- the OpenCV peer -------------------------------------------------------------------------------
def test_lucas_kanade_recovers_a_shift():
    rng = np.random.default_rng(3)
    shift = np.array([1.3, -0.7])
    T, S = warped_pair(rng, np.eye(2), shift, size=(120, 140))
    T8, S8 = (np.clip(np.rint(x), 0, 255).astype(np.uint8) for x in (T, S))
    txy = np.stack([rng.uniform(30, 110, 50), rng.uniform(30, 90, 50)], 1)
    xy, ok = lucas_kanade(T8, S8, txy, txy + shift + rng.uniform(-0.5, 0.5, txy.shape), 0)
    assert ok.mean() > 0.9
    assert np.median(np.linalg.norm(xy[ok] - (txy[ok] + shift), axis=1)) < 0.1
    with pytest.raises(ShapeError, match="start"):
        lucas_kanade(T8, S8, txy, txy[:3], 0)


# -- loading -------------------------------------------------------------------------------------
def test_bench_loading_measures_memory_and_decoding(tmp_path, rng):
    from mocaplab.bench.loading import bench_loading
    from mocaplab.dataset import Dataset, DatasetMeta

    ds = Dataset(tmp_path / "d")
    ds.save_meta(DatasetMeta("tiny", ("a", "b"), 25.0, 6, (160, 120)))
    for c in ("a", "b"):
        ds.save_frames(c, rng.integers(0, 256, (6, 120, 160), dtype=np.uint8))
    figs = {f.name: f for f in bench_loading(ds)}
    assert figs["one_frame_all_cameras_pixels_mb"].value == 2 * 160 * 120 / 1e6
    assert figs["whole_sequence_pixels_mb"].value == 6 * 2 * 160 * 120 / 1e6
    assert figs["whole_sequence_peak_mb"].value >= 0 and figs["one_frame_all_cameras_s"].value > 0
    assert 0.2 < figs["decode_grey_speed_vs_opencv"].value < 5
    assert figs["decode_grey_fps"].peer["name"] == "opencv_read_cvtcolor"
    assert figs["background_model_s"].value > 0 and figs["foreground_mask_kept_model_s"].value > 0
    assert "surface_one_frame_s" not in figs  # no true rig: no surface stage


def test_peak_memory_counts_the_workers_and_forgets_what_came_before():
    """The bench's memory meter: a worker holding 150 MB is counted; 400 MB this process held
    and freed before the block is not (``ru_maxrss`` would report it, and a child's would
    count the parent's size at the fork)."""
    import subprocess
    import sys

    from mocaplab.bench.memory import PeakMemory, high_water_bytes, reset_high_water, tree_bytes

    if not reset_high_water():
        pytest.skip("needs Linux /proc")
    base = tree_bytes()
    before = np.ones(400_000_000 // 8)                  # 400 MB, touched, then freed
    del before
    assert high_water_bytes() > base + 390e6            # what ru_maxrss would go on reporting
    hold = "import numpy as np, time; a = np.ones(150_000_000 // 8); time.sleep(1.0)"
    with PeakMemory(interval=0.05) as m:
        subprocess.run([sys.executable, "-c", hold], check=True)
    # the worker's 150 MB and its interpreter; not the 400 MB of before
    assert base + 150e6 < m.peak < base + 330e6, (base / 1e6, m.peak / 1e6)
    with PeakMemory() as idle:
        pass
    assert idle.peak < base + 50e6, (base / 1e6, idle.peak / 1e6)
