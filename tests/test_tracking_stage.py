"""The tracking stage on the small studio: frames read as needed, truth, resume, exports."""

from __future__ import annotations

import pickle
from dataclasses import replace

import numpy as np
import pytest

from data_synth import StudioTruth
from data_synth.truth import ViewKey
from mocaplab.dataset import MemoryDataset
from mocaplab.errors import ConfigError, DatasetError
from mocaplab.stages import (
    DatasetFrames,
    SurfaceStageConfig,
    TrackingStageConfig,
    run_surface,
    run_tracking,
)
from mocaplab.surface import half_size_config
from mocaplab.tracking import Trajectories


@pytest.fixture(scope="module")
def tracked(small_dataset):
    twin = MemoryDataset.from_dataset(small_dataset)
    truth = StudioTruth.load(small_dataset)
    twin.save_rig(truth.rig)
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    rep = run_tracking(twin, TrackingStageConfig())
    return twin, truth, rep


def test_tracking_stage_follows_the_true_surface(tracked):
    twin, truth, rep = tracked
    meta = twin.load_meta()
    traj = Trajectories.from_arrays(twin.load_result("tracking", "filtered"))
    assert traj.n_frames == meta.frame_count and len(traj) == rep["points"] > 500
    tri, bary, _ = truth.surface_points(ViewKey(1, 0, meta.parity), traj.xy[0, 1])
    err = np.stack([np.linalg.norm(traj.xyz[k] - truth.pose_surface_points(tri, bary, k, meta.parity),
                                   axis=1) for k in range(traj.n_frames)])
    last = err[-1][np.isfinite(err[-1])]
    assert rep["survival_filtered"][-1] > 0.5
    assert len(last) > 0.5 * len(traj)
    # half-size images (8 mm pixels at 3.5 m): millimetres, not zero
    assert 0.5e-3 < np.median(last) < 8e-3
    assert sum(rep["ended"].values()) == len(traj)
    f = rep["filters"]
    assert f["total"] >= f["kept"] > 0.5 * f["total"]
    trc = twin.load_export("tracking/trajectories.trc").decode()
    assert trc.startswith("PathFileType\t4") and f"\t{meta.frame_count}\t" in trc.splitlines()[2]


def test_tracking_stage_resumes_and_recomputes_when_the_images_change(tracked):
    twin, _, rep = tracked
    again = run_tracking(twin, TrackingStageConfig())
    assert again == rep
    meta = twin.load_meta()
    imgs = twin.load_frames(meta.cameras[0])
    imgs[2] = 255 - imgs[2]
    twin.save_frames(meta.cameras[0], imgs)
    changed = run_tracking(twin, TrackingStageConfig(stop=3))
    assert changed["key"] != rep["key"] and changed["frames"] == [0, 3]


def test_tracking_stage_bad_input(small_dataset):
    twin = MemoryDataset.from_dataset(small_dataset)
    with pytest.raises(DatasetError, match="rig.json"):
        run_tracking(twin)
    twin.save_rig(StudioTruth.load(small_dataset).rig)
    with pytest.raises(DatasetError, match="surface stage"):
        run_tracking(twin)
    with pytest.raises(ConfigError, match="start, stop"):
        twin.save_result("surface", "frame000000", {"xyz": np.zeros((0, 3))})
        run_tracking(twin, replace(TrackingStageConfig(), stop=99))


def test_dataset_frames_reads_one_frame_and_pickles(small_dataset):
    frames = DatasetFrames(small_dataset)
    one = frames(1)
    meta = small_dataset.load_meta()
    assert len(one) == len(meta.cameras)
    assert np.array_equal(one[0], small_dataset.load_field(meta.cameras[0])[1])
    back = pickle.loads(pickle.dumps(frames))
    assert np.array_equal(back(1)[2], one[2])
