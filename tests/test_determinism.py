"""Same input, same output, bit for bit: the studio and the stages depend on nothing but their input.

Timings are the one thing allowed to differ; they are left out of the
compared files and reports (``seconds`` fields).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from data_synth import synthesize
from mocaplab.dataset import MemoryDataset
from mocaplab.stages import CalibrationStageConfig, SurfaceStageConfig, run_calibration, run_surface
from mocaplab.surface import half_size_config

from .test_interrupts import files, tiny


def without_seconds(obj):
    """A report (or any JSON value) with every ``seconds`` field removed, at any depth."""
    if isinstance(obj, dict):
        return {k: without_seconds(v) for k, v in obj.items() if k != "seconds"}
    if isinstance(obj, list):
        return [without_seconds(v) for v in obj]
    return obj


def saved_arrays(ds: MemoryDataset) -> dict:
    """Every array a stage saved, the embedded report JSON without timings."""
    out = {}
    for path, arrays in ds._arrays.items():
        for key, a in arrays.items():
            if key == "report":
                a = np.array(json.dumps(without_seconds(json.loads(str(a))), sort_keys=True))
            out[f"{path}:{key}"] = a
    return out


def assert_identical(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert x.tobytes() == y.tobytes(), f"{k} differs"


@pytest.mark.slow
def test_two_syntheses_of_one_config_are_byte_identical(tmp_path):
    one = files(synthesize(tmp_path / "one", tiny(), progress=False).root)
    two = files(synthesize(tmp_path / "two", tiny(), progress=False).root)
    assert len(one) > 50
    assert sorted(one) == sorted(two)
    assert [k for k in one if one[k] != two[k]] == []


def test_two_surface_runs_give_identical_arrays(small_dataset):
    config = SurfaceStageConfig(frames=(0,), matching=half_size_config(grid=4),
                                rig="truth/rig.json")
    runs = []
    for _ in range(2):
        ds = MemoryDataset.from_dataset(small_dataset, rigs=("truth/rig.json",))
        report = run_surface(ds, config)
        runs.append((saved_arrays(ds), without_seconds(report), ds._exports))
    (a, ra, ea), (b, rb, eb) = runs
    assert ra["frames"][0]["points"] > 50  # a real cloud, not two empty ones
    assert_identical(a, b)
    assert ra == rb and ea == eb


@pytest.mark.slow
def test_two_calibration_runs_give_identical_rigs_and_arrays(small_dataset):
    runs = []
    for _ in range(2):
        ds = MemoryDataset.from_dataset(small_dataset, rigs=())
        report = run_calibration(ds, CalibrationStageConfig())
        runs.append((saved_arrays(ds), without_seconds(report), ds.load_rig()))
    (a, ra, rig_a), (b, rb, rig_b) = runs
    assert ra["success"]
    assert_identical(a, b)
    assert ra == rb and rig_a == rig_b
