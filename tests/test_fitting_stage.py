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
    # where the time went, step by step, within the whole
    steps = rep["seconds_by_step"]
    assert list(steps) == ["initial", "body", "attachment", "frame_after_frame", "keyframes",
                           "smoothing", "reacquisition"]
    assert min(steps.values()) >= 0 and steps["frame_after_frame"] > 0
    assert sum(steps.values()) <= rep["seconds"] + 0.05
    assert steps["body"] >= rep["body_fit"]["seconds"] - 0.05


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


def _dropped(fitted):
    """The small studio's fit in its own frame, with 300 tracked points dropped from frame 2 on:
    model, state, cameras, tracks, the dropped tracks, parts, local coordinates, the points."""
    from dataclasses import replace

    from mocaplab.fitting.sequence import attach
    from mocaplab.tracking import Trajectories

    twin, _, _ = fitted
    model = default_model()
    saved = twin.load_result("fitting", "motion")
    st = BodyState.from_arrays(saved)
    W = saved["world_from_fit"]                                  # fit frame -> world
    rig = twin.load_field_rig(twin.load_rig())
    cams = [cam.with_pose(cam.R @ W, cam.t) for cam in rig]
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
    return model, st, cams, traj, hidden, parts, local, drop


def test_reacquisition_finds_points_the_tracking_dropped(fitted, monkeypatch):
    """Points hidden from the tracker in the last two frames (dropped from its result) are
    found again by the matcher where the fitted model predicts them, at the tracker's
    positions; points whose prediction is moved 8 cm off are not taken."""
    from mocaplab.fitting.reacquire import ReacquireConfig, reacquire
    from mocaplab.stages import DatasetFrames, DatasetMasks

    twin = fitted[0]
    model, st, cams, traj, hidden, parts, local, drop = _dropped(fitted)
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
    # the matcher's position, not the model's prediction: nearer the true surface point
    from mocaplab.bench.data import processed_view
    from mocaplab.fitting.observations import Pose
    from mocaplab.fitting.reacquire import predicted_points

    truth = fitted[1]
    W = twin.load_result("fitting", "motion")["world_from_fit"]    # fit frame -> world
    meta = truth.meta
    k = right[back]
    tri, bary, _ = truth.surface_points(processed_view(meta, traj.template, int(traj.frames[0])),
                                        traj.xy[0, traj.template, k])
    true3 = truth.pose_surface_points(tri, bary, int(traj.frames[3]),
                                      meta.parity if meta.interlaced else 0) @ W
    on = np.isfinite(true3).all(axis=1)            # template pixels on the studio's mesh
    assert on.mean() > 0.9, on.mean()
    k, true3 = k[on], true3[on]
    err = np.linalg.norm(out.xyz[3, k] - true3, axis=1)
    pose = Pose(model, st.theta[3], st.scales, st.shape, st.radii)
    pred, _ = predicted_points(pose, parts[k], local[k])
    pred_err = np.linalg.norm(pred - true3, axis=1)
    # nearer the truth than the prediction (5.2 against 5.6 mm with the default tracks; 4.4
    # against 5.3 with the tracks without own_surface and model_error), and not a copy of it
    assert np.median(err) < np.median(pred_err), (np.median(err), np.median(pred_err))
    assert np.median(err) < 0.006, np.median(err)
    assert np.median(np.linalg.norm(out.xyz[3, k] - pred, axis=1)) > 0.001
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


def test_reacquisition_row_by_row_of_some_parts(fitted):
    """Re-acquisition one row at a time (as the frame-after-frame fit does it) restricted to the
    left side's parts finds those parts' dropped points only, each where the whole sequence's
    re-acquisition finds it; the rows must come outward from the attachment row."""
    from mocaplab.errors import ConfigError
    from mocaplab.fitting.reacquire import ReacquireConfig, Reacquisition, reacquire
    from mocaplab.stages import DatasetFrames, DatasetMasks

    twin = fitted[0]
    model, st, cams, _, hidden, parts, local, _ = _dropped(fitted)
    frames, masks = DatasetFrames(twin), DatasetMasks(twin)
    whole, found = reacquire(model, st, cams, hidden, parts, local, frames, row0=0, masks=masks,
                             config=ReacquireConfig())
    left = np.array([name.endswith("_l") for name in model.skeleton.part_names])
    work = Reacquisition(model, cams, hidden, parts, local, frames, row0=0, masks=masks,
                         config=ReacquireConfig())
    counts = [work.row(st, row, only=left) for row in range(1, len(hidden.frames))]
    out = work.trajectories()
    new = np.isfinite(out.xyz[..., 0]) & ~np.isfinite(hidden.xyz[..., 0])
    on_left = left[np.maximum(parts, 0)] & (parts >= 0)
    whole_new = np.isfinite(whole.xyz[..., 0]) & ~np.isfinite(hidden.xyz[..., 0])
    assert new.sum() > 20 and whole_new[:, ~on_left].sum() > 20, (new.sum(), whole_new.sum())
    assert not new[:, ~on_left].any()                      # the other parts' points untouched
    np.testing.assert_array_equal(new, whole_new & on_left[None])
    np.testing.assert_allclose(out.xyz[new], whole.xyz[new], rtol=0, atol=1e-12)
    assert counts == [int(n) for n in new.sum(axis=1)[1:]] and work.found.sum() == new.sum()
    assert found.sum() == whole_new.sum()
    # a row visited again finds nothing more; an inner row after an outer one is refused
    assert work.row(st, len(hidden.frames) - 1, only=left) == 0
    with pytest.raises(ConfigError, match="outward"):
        work.row(st, 1)
    # at most per_part of each part's candidates looked for: fewer found, each as before
    few = Reacquisition(model, cams, hidden, parts, local, frames, row0=0, masks=masks,
                        config=ReacquireConfig())
    for row in range(1, len(hidden.frames)):
        few.row(st, row, only=left, per_part=3)
    got = np.isfinite(few.xyz[..., 0]) & ~np.isfinite(hidden.xyz[..., 0])
    per_row_part = [np.bincount(parts[got[k]], minlength=len(left)) for k in range(len(got))]
    assert 0 < got.sum() < new.sum() and max(c.max() for c in per_row_part) <= 3
    np.testing.assert_allclose(few.xyz[got], whole.xyz[got], rtol=0, atol=1e-12)


def test_reacquisition_in_shares_of_the_points_is_the_same(fitted, small_dataset):
    """reacquire with an executor: the points in interleaved shares, one task each (in worker
    processes, the frames and masks read there from the dataset's folder) find the same points
    as one pass over all of them, at the same positions to rounding (a worker's kernels run
    one thread, and sum in another order)."""
    import pickle

    from mocaplab.dataset import Dataset
    from mocaplab.engine import open_executor
    from mocaplab.fitting.reacquire import ReacquireConfig, reacquire
    from mocaplab.fitting.sequence import _travels
    from mocaplab.stages import DatasetFrames, DatasetMasks

    model, st, cams, _, hidden, parts, local, _ = _dropped(fitted)
    assert isinstance(small_dataset, Dataset)
    frames, masks = DatasetFrames(small_dataset), DatasetMasks(small_dataset)
    assert _travels(frames) and _travels(masks) and _travels(None)
    assert not _travels(DatasetFrames(fitted[0]))          # a dataset in memory holds its frames
    assert len(pickle.dumps(frames)) < 10_000
    one, found = reacquire(model, st, cams, hidden, parts, local, frames, row0=0, masks=masks,
                           config=ReacquireConfig())
    assert found.sum() > 100
    with open_executor("processes", workers=2) as pool:
        shared, found3 = reacquire(model, st, cams, hidden, parts, local, frames, row0=0,
                                   masks=masks, config=ReacquireConfig(), executor=pool, tasks=3)
    np.testing.assert_array_equal(found3, found)
    for a, b, tol in ((shared.xyz, one.xyz, 1e-12), (shared.cov, one.cov, 1e-15),
                      (shared.xy, one.xy, 1e-9), (shared.sigma0, one.sigma0, 1e-9)):
        np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b))
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=tol)


def test_frame_after_frame_fit_reacquires_a_limb_whose_tracks_end(fitted, monkeypatch):
    """With every track on the left leg cut from frame 2 on, step 4 re-acquires the leg's
    points (the parts its tracks no longer hold) where each frame's start and fit put them and
    fits the frame again: the leg follows the truth, where without it the outline alone lets
    the shank and foot go by 15-20 cm."""
    from dataclasses import replace

    from mocaplab.fitting.initial import clicks_from_dict
    from mocaplab.fitting.reacquire import Reacquisition
    from mocaplab.fitting.sequence import SequenceConfig, fit_sequence
    from mocaplab.stages import DatasetFrames, DatasetMasks
    from mocaplab.tracking import Trajectories

    twin, truth, _ = fitted
    model, _, _, _, _, parts, _, _ = _dropped(fitted)
    names = model.skeleton.part_names
    leg = [names.index(n) for n in ("thigh_l", "shank_l", "foot_l")]
    world = Trajectories.from_arrays(twin.load_result("tracking", "filtered"))
    cut = np.isin(parts, leg)
    assert cut.sum() > 30
    xyz, xy = world.xyz.copy(), world.xy.copy()
    xyz[2:, cut] = np.nan
    xy[2:, :, cut] = np.nan
    world = replace(world, xyz=xyz, xy=xy)
    calls = []
    row = Reacquisition.row

    def recorded(self, state, r, only=None, per_part=None):
        n = row(self, state, r, only, per_part)
        calls.append((r, None if only is None else np.nonzero(only)[0], n))
        return n

    monkeypatch.setattr(Reacquisition, "row", recorded)
    rig = twin.load_field_rig(twin.load_rig())
    clicks = clicks_from_dict(twin.load_json("clicks.json"), list(rig.names))
    column = truth.time_index(twin.load_meta().parity)

    def worst(weak):
        seq = fit_sequence(model, list(rig), world, clicks, SequenceConfig(reacquire_weak=weak),
                           masks=DatasetMasks(twin), images=DatasetFrames(twin))
        n = len(seq.frames)
        err = joint_errors(model, seq.state.theta, seq.state.scales, truth.joints[:n, column],
                           names, seq.world_from_fit)
        return err[2:, leg].max()

    with_it = worst(0.2)
    step4 = [c for c in calls if c[1] is not None]           # step 6 takes every part
    assert step4 and all(set(leg) <= set(c[1]) for c in step4 if c[0] >= 2)
    assert sum(c[2] for c in step4 if c[0] >= 2) > 100
    calls.clear()
    without = worst(None)
    assert not [c for c in calls if c[1] is not None]
    assert with_it < 0.08 and with_it < 0.5 * without, (with_it, without)
