"""The fitting stage on the small studio: from the simulated clicks to the motion and its exports."""

from __future__ import annotations

import numpy as np
import pytest

from data_synth import StudioTruth
from mocaplab.bench.fit import joint_errors
from mocaplab.body.model import default_model
from mocaplab.dataset import MemoryDataset
from mocaplab.errors import DatasetError
from mocaplab.fitting import BodyState
from mocaplab.stages import (
    FittingStageConfig,
    SurfaceStageConfig,
    TrackingStageConfig,
    run_fitting,
    run_surface,
    run_tracking,
)
from mocaplab.surface import half_size_config


@pytest.fixture(scope="module")
def fitted(small_dataset):
    twin = MemoryDataset.from_dataset(small_dataset)
    truth = StudioTruth.load(small_dataset)
    twin.save_rig(truth.rig)
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    run_tracking(twin, TrackingStageConfig(new_every=None))
    rep = run_fitting(twin, FittingStageConfig())
    return twin, truth, rep


def test_fitting_stage_follows_the_true_skeleton(fitted):
    twin, truth, rep = fitted
    model = default_model()
    st = BodyState.from_arrays(twin.load_result("fitting", "motion"))
    n = twin.load_meta().frame_count
    assert st.theta.shape == (n, model.skeleton.n_dofs)
    column = truth.time_index(twin.load_meta().parity)
    saved = twin.load_result("fitting", "motion")
    R = saved["world_from_fit"]
    err = joint_errors(model, st.theta, st.scales, truth.joints[:n, column],
                       model.skeleton.part_names, R)
    init = joint_errors(model, saved["initial_theta"], st.scales, truth.joints[:1, column],
                        model.skeleton.part_names, R)
    # half-size images and 3 cm clicks: centimetres, better than the clicks, never exact
    assert 0.002 < np.median(err) < 0.04
    assert np.median(err[0]) < np.median(init)
    lengths = np.array(list(rep["lengths_m"].values()))
    true = model.skeleton.bone_lengths(truth.scales)
    assert np.median(np.abs(lengths - true)) < 0.03
    assert rep["body_fit"]["cost"][-1] < rep["body_fit"]["cost"][0]
    assert len(rep["per_frame"]) == n


def test_fitting_stage_exports_and_resumes(fitted):
    twin, _, rep = fitted
    bvh = twin.load_export("fitting/motion.bvh").decode()
    assert bvh.startswith("HIERARCHY") and f"Frames: {twin.load_meta().frame_count}" in bvh
    assert twin.load_export("fitting/body.glb")[:4] == b"glTF"
    ply = twin.load_export("fitting/meshes/frame000000.ply")
    assert ply.startswith(b"ply") and b"element face" in ply
    assert run_fitting(twin, FittingStageConfig()) == rep


def test_fitting_stage_does_not_depend_on_the_executor(fitted):
    """The frames' fits and meshes run as tasks through an executor: the same motion and the
    same exports, byte for byte, as the serial run."""
    from concurrent.futures import ThreadPoolExecutor
    from dataclasses import replace

    twin, _, rep = fitted
    n = twin.load_meta().frame_count
    names = ["fitting/motion.bvh", "fitting/body.glb",
             *(f"fitting/meshes/frame{k:06d}.ply" for k in range(n))]
    before = {name: twin.load_export(name) for name in names}
    theta = twin.load_result("fitting", "motion")["theta"]
    with ThreadPoolExecutor(2) as pool:
        again = run_fitting(twin, replace(FittingStageConfig(), force=True), executor=pool)
    assert again["lengths_m"] == rep["lengths_m"]
    np.testing.assert_array_equal(twin.load_result("fitting", "motion")["theta"], theta)
    for name in names:
        assert twin.load_export(name) == before[name], name


def test_fitting_stage_names_what_is_missing(small_dataset):
    twin = MemoryDataset.from_dataset(small_dataset, inputs=())
    truth = StudioTruth.load(small_dataset)
    with pytest.raises(DatasetError, match="rig.json"):
        run_fitting(twin)
    twin.save_rig(truth.rig)
    with pytest.raises(DatasetError, match="run the tracking stage"):
        run_fitting(twin)
    twin.save_result("tracking", "filtered", {"xyz": np.zeros((1, 1, 3))})
    with pytest.raises(DatasetError, match="clicks.json not found"):
        run_fitting(twin)
    twin.save_json("clicks.json", {"frame": 0, "joints": {"pelvis": {"nowhere": [1, 2]}}})
    with pytest.raises(DatasetError, match="no camera 'nowhere'"):
        run_fitting(twin)


def test_reacquisition_finds_points_the_tracking_dropped(fitted, monkeypatch):
    """Points hidden from the tracker in the last two frames (dropped from its result) are
    found again by the matcher where the fitted model predicts them, at the tracker's
    positions; points whose prediction is moved 8 cm off are not taken."""
    from dataclasses import replace

    from mocaplab.fitting.reacquire import ReacquireConfig, reacquire
    from mocaplab.fitting.sequence import attach
    from mocaplab.stages import DatasetFrames, DatasetMasks

    twin, _, _ = fitted
    model = default_model()
    saved = twin.load_result("fitting", "motion")
    st = BodyState.from_arrays(saved)
    W = saved["world_from_fit"]                                  # fit frame -> world
    rig = twin.load_field_rig(twin.load_rig())
    cams = [cam.with_pose(cam.R @ W, cam.t) for cam in rig]
    from mocaplab.tracking import Trajectories

    traj = Trajectories.from_arrays(twin.load_result("tracking", "filtered"))
    traj = replace(traj, xyz=traj.xyz @ W, cov=W.T @ traj.cov @ W)
    parts, local = attach(model, st.with_theta(st.theta[:1]), np.nan_to_num(traj.xyz[0], nan=1e6),
                          outlier=0.03)
    g = np.random.default_rng(0)
    both = np.isfinite(traj.xyz[2:4, :, 0]).all(axis=0) & (parts >= 0)
    drop = np.nonzero(both)[0]
    drop = g.choice(drop, min(300, len(drop)), replace=False)
    hidden = replace(traj, xyz=traj.xyz.copy(), xy=traj.xy.copy())
    hidden.xyz[2:, drop] = np.nan
    hidden.xy[2:, :, drop] = np.nan
    wrong = local.copy()
    off = drop[::2]
    wrong[off] += [0.0, 0.0, 0.08]
    from collections import Counter

    from mocaplab.fitting.reacquire import CACHE_BYTES

    reads = Counter()
    frames = DatasetFrames(twin)

    def counted(k):
        reads[k] += 1
        return frames(k)

    out, found = reacquire(model, st, cams, hidden, parts, wrong, counted, row0=0,
                           masks=DatasetMasks(twin), config=ReacquireConfig())
    # a sequence this short stays in the frame cache: every frame is decoded once
    size = sum(np.asarray(im).nbytes + 8 * np.asarray(im).size for im in frames(0))  # + coefficients
    assert len(traj.frames) * size <= CACHE_BYTES and max(reads.values()) == 1, reads
    right = np.setdiff1d(drop, off)
    back = np.isfinite(out.xyz[3, right, 0])
    assert found[0] == 0 and found[2:].sum() > 100               # row 0 is the reference
    assert back.mean() > 0.3, back.mean()
    err = np.linalg.norm(out.xyz[3, right[back]] - traj.xyz[3, right[back]], axis=1)
    # the matcher's position, not the model's prediction: nearer the tracker's (the model was
    # fitted to these very points, so its prediction is already within about 6 mm)
    from mocaplab.fitting.observations import Pose
    from mocaplab.fitting.reacquire import predicted_points

    pose = Pose(model, st.theta[3], st.scales, st.shape, st.radii)
    pred, _ = predicted_points(pose, parts[right[back]], local[right[back]])
    pred_err = np.linalg.norm(pred - traj.xyz[3, right[back]], axis=1)
    assert np.median(err) < 0.8 * np.median(pred_err), (np.median(err), np.median(pred_err))
    assert np.median(err) < 0.006, np.median(err)
    assert np.isfinite(out.xyz[3, off, 0]).mean() < 0.5 * back.mean()
    # what the tracking measured is never overwritten (only gaps are filled)
    had = np.isfinite(hidden.xyz[..., 0])
    assert np.array_equal(out.xyz[had], hidden.xyz[had])
    # a cache of two frames reads them again and again, and finds the same
    import mocaplab.fitting.reacquire as module

    reads.clear()
    monkeypatch.setattr(module, "CACHE_BYTES", 2 * size)
    out2, found2 = reacquire(model, st, cams, hidden, parts, wrong, counted, row0=0,
                             masks=DatasetMasks(twin), config=ReacquireConfig())
    assert max(reads.values()) > 1
    np.testing.assert_array_equal(found2, found)
    np.testing.assert_array_equal(out2.xyz, out.xyz)
