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
    DatasetMasks,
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
    seen = np.isfinite(traj.xy[0, 1]).all(1)
    tri, bary, _ = truth.surface_points(ViewKey(1, 0, meta.parity), np.where(seen[:, None],
                                                                            traj.xy[0, 1], 0.0))
    tri[~seen] = -1
    err = np.stack([np.linalg.norm(traj.xyz[k] - truth.pose_surface_points(tri, bary, k, meta.parity),
                                   axis=1) for k in range(traj.n_frames)])
    last = err[-1][np.isfinite(err[-1])]
    assert rep["survival_filtered"][-1] > 0.5
    assert len(last) > 0.5 * len(traj)
    # half-size images (8 mm pixels at 3.5 m): millimetres, not zero
    assert 0.5e-3 < np.median(last) < 8e-3
    assert sum(rep["ended"].values()) == len(traj)
    assert 0 <= rep["found_again"] == np.count_nonzero(traj.gaps()) < len(traj)
    f = rep["filters"]
    assert f["total"] >= f["kept"] > 0.5 * f["total"]
    trc = twin.load_export("tracking/trajectories.trc").decode()
    assert trc.startswith("PathFileType\t4") and f"\t{meta.frame_count}\t" in trc.splitlines()[2]


def test_tracking_stage_resumes_and_recomputes_when_the_images_change(tracked):
    twin, _, rep = tracked
    again = run_tracking(twin, TrackingStageConfig())
    assert again == rep
    good = twin.load_result("tracking", "filtered")
    twin.save_result("tracking", "filtered", {"xyz": np.zeros(3)})  # does not read back
    with pytest.warns(UserWarning, match="tracking stage"):
        redone = run_tracking(twin, TrackingStageConfig())
    assert redone["key"] == rep["key"]
    assert np.array_equal(twin.load_result("tracking", "filtered")["xyz"], good["xyz"],
                          equal_nan=True)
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


def test_tracking_stage_adds_new_points_and_tracks_key_points(small_dataset):
    from mocaplab.stages import save_keypoints

    twin = MemoryDataset.from_dataset(small_dataset)
    truth = StudioTruth.load(small_dataset)
    twin.save_rig(truth.rig)
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    cloud = twin.load_result("surface", "frame000000")
    pick = np.nonzero(np.all(np.isfinite(cloud["xy"]), axis=(0, 2)))[0][[10, 500, 1000]]
    save_keypoints(twin, ["a", "b", "c"], cloud["xy"][:, pick])
    rep = run_tracking(twin, TrackingStageConfig(new_every=2, matching=half_size_config()))
    meta = twin.load_meta()
    assert rep["new_points"][0]["frame"] == 2 and rep["new_points"][0]["points"] > 20
    traj = Trajectories.from_arrays(twin.load_result("tracking", "trajectories"))
    added = np.arange(len(traj)) >= rep["start_points"]
    assert added.sum() == rep["new_points"][0]["points"] == rep["points"] - rep["start_points"]
    assert set(traj.first[added].tolist()) <= {2, -1}  # never before their frame
    new = added & (traj.first == 2)
    assert new.sum() > 0.7 * added.sum()  # most pass the spatial check of their first frame
    # the new points are surface points of frame 2, tracked to frame 3
    tri, bary, _ = truth.surface_points(ViewKey(1, 2, meta.parity), traj.xy[2, 1, new])  # finite
    true3 = truth.pose_surface_points(tri, bary, 3, meta.parity)
    err = np.linalg.norm(traj.xyz[3, new] - true3, axis=1)
    # they lie where tracks were lost (silhouettes, fast hands and feet): fewer go on
    assert np.nanmedian(err) < 0.01 and np.isfinite(err).mean() > 0.15
    keys = rep["keypoints"]
    assert list(keys) == ["a", "b", "c"] and len(keys["a"]) == meta.frame_count
    k = Trajectories.from_arrays(twin.load_result("tracking", "keypoints"))
    assert np.allclose(k.xyz[0], traj.xyz[0, pick], equal_nan=True)
    with pytest.raises(ConfigError, match="frame"):
        save_keypoints(twin, ["a"], cloud["xy"][:, pick[:1]], frame=99)


def test_stage_caches_recompute_what_does_not_read_back(small_dataset, tmp_path):
    """One cache rule (stages.saved_report): garbage rig.json, changed calibration images and a
    truncated tracking result are computed again; killed writers' temporary files go."""
    import os
    import shutil
    import subprocess
    import sys
    import warnings

    from mocaplab.dataset import Dataset
    from mocaplab.stages import run_calibration

    root = tmp_path / "ds"
    shutil.copytree(small_dataset.root, root)
    ds = Dataset(root)
    rep = run_calibration(ds)
    assert run_calibration(ds) == rep
    (root / "rig.json").write_text("garbage")
    with pytest.warns(UserWarning, match="calibration stage"):
        again = run_calibration(ds)
    assert again["key"] == rep["key"] and ds.load_rig()  # a rig again
    meta = ds.load_meta()
    cam = meta.cameras[0]
    first = sorted((root / "calibration" / cam).iterdir())[0]
    img = ds.frame(cam, 0, kind="calibration").copy()
    img[:10] = 0
    ds.save_image(cam, 0, img, kind="calibration")
    assert first.exists()
    changed = run_calibration(ds)
    assert changed["key"] != rep["key"]
    # a temporary file of a writer that died is removed; a live writer's is kept
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    stale = root / "results" / f".rig.json.{dead}.abcd_123.tmp"   # as mkstemp names them
    live = root / "results" / f".rig.json.{os.getpid()}.abcd_123.tmp"
    # the user's own files that look alike are not the stage's to remove
    theirs = [root / "frames" / meta.cameras[0] / ".take.2024.v1.tmp",
              root / "results" / f".notes.{dead}.draft.tmp"]
    for p in (stale, live, *theirs):
        p.write_text("x")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run_calibration(ds)
    assert not stale.exists() and live.exists() and all(p.exists() for p in theirs)


def test_tracking_progressive_frames(small_progressive):
    """Progressive frames (no fields): the frames themselves and the frame rig."""
    from mocaplab.surface import auto_seeds, measure
    from mocaplab.tracking import track

    truth = StudioTruth.load(small_progressive)
    meta = small_progressive.load_meta()
    assert not meta.interlaced
    rig = small_progressive.load_field_rig(truth.rig)  # the frame rig itself
    frames = DatasetFrames(small_progressive)
    images = np.stack(frames(0))
    cfg = replace(half_size_config(), grid=4)
    cloud = measure(images, rig, seeds=auto_seeds(images, rig, config=cfg), config=cfg)
    traj = track(frames, rig, cloud.xy, template=1, stop=meta.frame_count, fps=meta.fps)
    seen = np.isfinite(traj.xy[0, 1]).all(1)
    tri, bary, _ = truth.surface_points(ViewKey(1, 0), np.where(seen[:, None], traj.xy[0, 1], 0.0))
    tri[~seen] = -1
    err = np.linalg.norm(traj.xyz[1] - truth.pose_surface_points(tri, bary, 1), axis=1)
    assert np.isfinite(err).mean() > 0.8
    assert 0.2e-3 < np.nanmedian(err) < 2e-3  # full-size frames at 3.5 m: under a millimetre


def test_dataset_masks_are_the_person_in_every_camera(tracked):
    twin, truth, _ = tracked
    meta = twin.load_meta()
    masks = pickle.loads(pickle.dumps(DatasetMasks(twin, threshold=12.0)))
    got = masks(1)
    assert len(got) == len(meta.cameras)
    for cam, m in zip(meta.cameras, got, strict=True):
        assert np.array_equal(m, twin.foreground_mask(cam, 1, threshold=12.0))
    # the person: the true silhouette's pixels, give or take its edge
    body = truth.body_mask(ViewKey(meta.cameras[1], 1, meta.parity if meta.interlaced else None))
    assert (got[1] & body).sum() > 0.9 * body.sum()
    assert (got[1] & ~body).sum() < 0.25 * body.sum()  # a pixel or so around the edge
    # the frames last asked for are kept (read-only) up to cache_bytes, and never pickled
    calls = []

    class Counted:
        def __init__(self, ds):
            self.ds = ds

        def load_meta(self):
            return self.ds.load_meta()

        def foreground_mask(self, cam, k, threshold):
            calls.append(k)
            return self.ds.foreground_mask(cam, k, threshold=threshold)

    one_frame = sum(m.nbytes for m in got)
    masks = DatasetMasks(Counted(twin), cache_bytes=2 * one_frame)
    first = masks(1)
    assert masks(1) is first and len(calls) == len(meta.cameras)
    assert not first[0].flags.writeable
    masks(2), masks(3)                          # frame 1 is the least recently used: out
    assert masks(3) is not None and len(calls) == 3 * len(meta.cameras)
    masks(1)
    assert len(calls) == 4 * len(meta.cameras)
    for a, b in zip(masks(1), got, strict=True):
        assert np.array_equal(a, b)
    kept = DatasetMasks(twin)
    kept(1)
    assert len(kept._cache) == 1 and pickle.loads(pickle.dumps(kept))._cache == {}


def test_new_points_cover_a_surface_that_no_live_track_reaches(small_dataset):
    """The measurement of new points grows from the live tracks and, where the person's mask holds
    none, from seeds of its own: a part of the person cut off from every live track (here by a
    band taken out of the mask) is measured only from those, and as well as the rest."""
    from mocaplab.camera import default_template
    from mocaplab.geometry import intersect
    from mocaplab.images import stack_padded
    from mocaplab.tracking import uncovered_points

    twin = MemoryDataset.from_dataset(small_dataset)
    truth = StudioTruth.load(small_dataset)
    twin.save_rig(truth.rig)
    meta = twin.load_meta()
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    xy = twin.load_result("surface", "frame000000")["xy"]
    rig = twin.load_field_rig(truth.rig)
    tpl = default_template(len(rig))
    images = stack_padded(DatasetFrames(twin)(0))
    mask = twin.foreground_mask(meta.cameras[tpl], 0)
    xs = np.nonzero(mask)[1]
    cut = int(np.median(xs))
    mask[:, cut - 2:cut + 3] = False                     # the two halves apart
    live = xy[:, xy[tpl, :, 0] < cut - 2]                # live tracks on the left half only

    def right_half(points):
        return points[:, points[tpl, :, 0] > cut + 2]

    alone = right_half(uncovered_points(images, rig, live, template=tpl, mask=mask,
                                        seed_gap=None, config=half_size_config()))
    new = right_half(uncovered_points(images, rig, live, template=tpl, mask=mask,
                                      config=half_size_config()))
    whole = right_half(xy)
    assert alone.shape[1] < 0.05 * whole.shape[1]     # the growth does not cross the band
    assert new.shape[1] > 0.5 * whole.shape[1]
    def to_mesh(points):
        X = intersect(rig, points).xyz
        return truth.distance_to_mesh(X[np.isfinite(X[:, 0])], 0, meta.parity)

    d, d_whole = to_mesh(new), to_mesh(whole)
    # as close to the true surface as the stage's own measurement of the same half (small
    # studio, half-size matching: medians 3.8 and 4.2 mm)
    assert 0.0002 < np.median(d) < 1.2 * np.median(d_whole)
    assert np.percentile(d, 90) < 1.2 * np.percentile(d_whole, 90)
    with pytest.raises(ConfigError, match="seed_gap"):
        uncovered_points(images, rig, live, template=tpl, mask=mask, seed_gap=0.0)


def test_tracking_stage_with_a_template_camera_smaller_than_the_others(small_dataset):
    # a real rig's cameras need not share one image size; the template camera's own mask
    # is laid on the padded stack of the frames when new points are measured
    twin = MemoryDataset.from_dataset(small_dataset)
    truth = StudioTruth.load(small_dataset)
    meta = twin.load_meta()
    centre = meta.cameras[1]
    frames = twin.load_frames(centre)
    W, H = meta.image_size
    crop = 24
    sizes = tuple((W - crop, H) if c == centre else (W, H) for c in meta.cameras)
    twin.save_meta(replace(meta, image_sizes=sizes))
    twin.save_frames(centre, np.ascontiguousarray(frames[:, :, :W - crop]))
    twin.save_rig(type(truth.rig)(tuple(replace(cam, width=cam.width - crop) if cam.name == centre
                                        else cam for cam in truth.rig), truth.rig.meta))
    assert twin.frames_at(0)[1].shape == (H, W - crop)
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    rep = run_tracking(twin, TrackingStageConfig(new_every=2, matching=half_size_config()))
    assert rep["new_points"][0]["frame"] == 2 and rep["new_points"][0]["points"] > 20
    traj = Trajectories.from_arrays(twin.load_result("tracking", "filtered"))
    assert np.nanmax(traj.xy[:, 1, :, 0]) < W - crop   # nothing beyond the smaller image
    assert traj.survival()[-1] > 0.3


def test_tracking_stage_cache_follows_the_frame_rate_and_writes_exports_asked_for_later(
        small_dataset):
    twin = MemoryDataset.from_dataset(small_dataset)
    twin.save_rig(StudioTruth.load(small_dataset).rig)
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    rep = run_tracking(twin, TrackingStageConfig(stop=3, new_every=None, trc=False, c3d=False))
    assert rep["exports"] == [] and not twin.has_export("tracking/trajectories.trc")
    # the same run with an export asked for: written from the saved trajectories, not tracked again
    again = run_tracking(twin, TrackingStageConfig(stop=3, new_every=None, trc=True, c3d=False))
    assert again["key"] == rep["key"] and again["seconds"] == rep["seconds"]
    assert again["exports"] == ["tracking/trajectories.trc"]
    assert twin.has_export("tracking/trajectories.trc")
    # a corrected frame rate changes every velocity: tracked again, at the new rate
    meta = twin.load_meta()
    twin.save_meta(replace(meta, fps=2 * meta.fps))
    faster = run_tracking(twin, TrackingStageConfig(stop=3, new_every=None, trc=True, c3d=False))
    assert faster["key"] != rep["key"]
    assert Trajectories.from_arrays(twin.load_result("tracking", "trajectories")).fps == 2 * meta.fps


def test_a_few_key_points_are_tracked_with_companions_that_calibrate_the_agreement(
        small_dataset, monkeypatch):
    from mocaplab.stages import save_keypoints
    from mocaplab.tracking import tracker

    twin = MemoryDataset.from_dataset(small_dataset)
    twin.save_rig(StudioTruth.load(small_dataset).rig)
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    cloud = twin.load_result("surface", "frame000000")
    pick = np.nonzero(np.all(np.isfinite(cloud["xy"]), axis=(0, 2)))[0][::97][:30]
    save_keypoints(twin, [f"k{i}" for i in range(len(pick))], cloud["xy"][:, pick])
    sizes = []
    factor = tracker._Chunk._variance_factor

    def recorded(self, dist):
        sizes.append(self.N)
        return factor(self, dist)

    monkeypatch.setattr(tracker._Chunk, "_variance_factor", recorded)
    cfg = TrackingStageConfig(new_every=None)
    run_tracking(twin, cfg)
    # the main pass, then the 30 key points with 100 live tracks beside them: no step of
    # either estimated its variance factor from fewer points than it needs
    need = cfg.tracking.min_calibration
    assert min(sizes) == len(pick) + 2 * need
    keys = Trajectories.from_arrays(twin.load_result("tracking", "keypoints"))
    main = Trajectories.from_arrays(twin.load_result("tracking", "trajectories"))
    assert len(keys) == len(pick)
    # so they are tracked as the same points are in the main pass (alone, on this studio:
    # 12 of its 15 at the last frame, 58 % of the positions the same)
    same = np.all(np.isclose(keys.xyz, main.xyz[:, pick], atol=1e-4)
                  | (np.isnan(keys.xyz) & np.isnan(main.xyz[:, pick])), axis=-1)
    assert same[-1].mean() > 0.75
    assert keys.tracked[-1].sum() >= main.tracked[-1, pick].sum()


def test_tracking_stage_config_names_the_bad_value_and_what_was_expected():
    from mocaplab.tracking import FilterConfig

    for kw, what in ((dict(start="0"), "start: expected a frame number"),
                     (dict(start=-1), "start: expected a frame number"),
                     (dict(stop=3.0), "stop: expected None or a frame number"),
                     (dict(new_every=1.5), "new_every: expected None or a whole number"),
                     (dict(new_every=-1), "new_every: expected None or a whole number"),
                     (dict(mask_threshold="12"), "mask_threshold: expected None or grey levels"),
                     (dict(tracking={"radius": 4}), "tracking: expected a TrackingConfig"),
                     (dict(filters=None), "filters: expected a FilterConfig"),
                     (dict(trc="no"), "trc: expected True or False")):
        with pytest.raises(ConfigError, match=f"TrackingStageConfig.{what}"):
            TrackingStageConfig(**kw)
    # numpy integers are frame numbers too, and key and report the same as ints
    cfg = TrackingStageConfig(start=np.int64(1), stop=np.int64(3), new_every=np.int64(2),
                              filters=FilterConfig())
    assert (type(cfg.start), type(cfg.stop), type(cfg.new_every)) == (int, int, int)
    assert cfg == TrackingStageConfig(start=1, stop=3, new_every=2)


def test_an_export_asked_for_on_a_rerun_is_this_runs_not_another_runs_left_there(small_dataset):
    twin = MemoryDataset.from_dataset(small_dataset)
    twin.save_rig(StudioTruth.load(small_dataset).rig)
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    run_tracking(twin, TrackingStageConfig(stop=2, new_every=None, c3d=False))
    other = twin.load_export("tracking/trajectories.trc")       # of two frames
    cfg = TrackingStageConfig(stop=3, new_every=None, trc=False, c3d=False)
    rep = run_tracking(twin, cfg)                                # three frames, no export
    assert rep["exports"] == [] and twin.load_export("tracking/trajectories.trc") == other
    again = run_tracking(twin, replace(cfg, trc=True))           # from the saved trajectories
    assert again["key"] == rep["key"] and again["exports"] == ["tracking/trajectories.trc"]
    trc = twin.load_export("tracking/trajectories.trc").decode()
    assert trc.splitlines()[2].split("\t")[2] == "3"           # NumFrames: this run's
    del twin._exports["tracking/trajectories.trc"]              # removed by hand: written again
    assert run_tracking(twin, replace(cfg, trc=True)) == again
    assert twin.load_export("tracking/trajectories.trc").decode() == trc


def test_a_key_points_file_for_a_frame_not_tracked_is_said_before_the_tracking(small_dataset,
                                                                               monkeypatch):
    import mocaplab.stages as stages
    from mocaplab.stages import save_keypoints

    twin = MemoryDataset.from_dataset(small_dataset)
    twin.save_rig(StudioTruth.load(small_dataset).rig)
    twin.save_result("surface", "frame000001", {   # an empty cloud: the run is quick
        "xy": np.zeros((3, 0, 2)), "xyz": np.zeros((0, 3)), "cov": np.zeros((0, 3, 3)),
        **{k: np.zeros(0) for k in ("residual", "ncc", "grey", "n_views", "sigma0")}})
    save_keypoints(twin, ["a"], np.full((3, 1, 2), 50.0), frame=0)    # before the start frame
    tracked = []
    monkeypatch.setattr(stages, "track", lambda *a, **k: tracked.append(1) or 1 / 0)
    with pytest.raises(ConfigError, match=r"keypoints.json: frame 0: expected one of the tracked "
                                          r"frames 1\.\.2"):
        run_tracking(twin, TrackingStageConfig(start=1, new_every=None))
    assert tracked == []   # not after a whole run's tracking, lost
    twin.save_json("keypoints.json", {"frame": 1, "names": ["a"], "xy": [[[1, 2]]]})  # one camera
    with pytest.raises(DatasetError, match="keypoints.json: expected frame, names and xy"):
        run_tracking(twin, TrackingStageConfig(start=1, new_every=None))
    assert tracked == []


def test_a_run_stopped_before_its_report_leaves_no_results_that_pass_for_the_run_before(
        small_dataset, monkeypatch):
    twin = MemoryDataset.from_dataset(small_dataset)
    twin.save_rig(StudioTruth.load(small_dataset).rig)
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    a = TrackingStageConfig(stop=2, new_every=None, trc=False, c3d=False)
    rep = run_tracking(twin, a)
    want = twin.load_result("tracking", "filtered")
    save_report = twin.save_report

    def killed(*args):  # the run is stopped after saving its results, before its report
        raise KeyboardInterrupt

    monkeypatch.setattr(twin, "save_report", killed)
    with pytest.raises(KeyboardInterrupt):
        run_tracking(twin, replace(a, stop=3))
    monkeypatch.setattr(twin, "save_report", save_report)
    # the report is still the first run's; its results are not: computed again, not returned
    with pytest.warns(UserWarning, match=r"tracking/trajectories.npz: written by another run"):
        again = run_tracking(twin, a)
    assert again["key"] == rep["key"]
    got = twin.load_result("tracking", "filtered")
    assert got["xyz"].shape == want["xyz"].shape
    assert np.array_equal(got["xyz"], want["xyz"], equal_nan=True)


def test_a_tracking_run_stopped_mid_way_resumes_from_its_finished_chunks(small_dataset,
                                                                          monkeypatch):
    import mocaplab.tracking.tracker as tracker
    from mocaplab.tracking import FilterConfig, TrackingConfig

    twin = MemoryDataset.from_dataset(small_dataset)
    twin.save_rig(StudioTruth.load(small_dataset).rig)
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    cfg = TrackingStageConfig(stop=4, new_every=2, trc=False, c3d=False,
                              matching=half_size_config(),
                              tracking=TrackingConfig(chunk=250, min_calibration=50))
    chunk = tracker._track_chunk
    calls, stop_at = [], [None]

    def counted(*args):
        calls.append(args[2].shape[1])
        if len(calls) == stop_at[0]:
            raise KeyboardInterrupt  # Ctrl-C in the middle of a chunk
        return chunk(*args)

    def chunks_kept():
        return [p for p in twin._arrays if p.startswith("results/tracking/chunks/")]

    def run(config, stop=None):
        calls.clear()
        stop_at[0] = stop
        twin._json.pop("results/reports/tracking.json", None)  # no run of it has ended
        if stop is None:
            return run_tracking(twin, config)
        with pytest.raises(KeyboardInterrupt):
            run_tracking(twin, config)
        return None

    monkeypatch.setattr(tracker, "_track_chunk", counted)
    whole = run(cfg)
    n = len(calls)
    want = {k: twin.load_result("tracking", k) for k in ("trajectories", "filtered")}
    assert whole["resumed_chunks"] == 0 and n >= 4  # the first frame's chunks, the new points'
    assert chunks_kept() == []  # a run that ends removes its chunks
    run(cfg, stop=3)
    assert len(chunks_kept()) == 2  # the two chunks finished before it
    again = run(cfg)
    # only the chunks not finished are tracked again, and the result is the whole run's
    assert again["resumed_chunks"] == 2 and len(calls) == n - 2
    for name, arrays in want.items():
        got = twin.load_result("tracking", name)
        for k in ("xyz", "cov", "xy", "sigma0", "status"):
            assert np.array_equal(got[k], arrays[k], equal_nan=True), (name, k)
    assert again["survival"] == whole["survival"] and again["ended"] == whole["ended"]
    assert chunks_kept() == []
    # chunks of another run (other filters: the same chunks, another key) are not taken
    run(replace(cfg, filters=FilterConfig(max_speed=9.0)), stop=3)
    assert len(chunks_kept()) == 2
    assert run(cfg)["resumed_chunks"] == 0 and len(calls) == n
    # and a forced run computes every chunk
    run(cfg, stop=3)
    assert run(replace(cfg, force=True))["resumed_chunks"] == 0 and len(calls) == n
    assert chunks_kept() == []


def test_tracking_checkpoint_of_a_folder_dataset_keeps_its_chunks_and_only_removes_them(
        tmp_path):
    from mocaplab.dataset import Dataset
    from mocaplab.stages import _Checkpoint

    ds = Dataset(tmp_path / "d")
    rng = np.random.default_rng(0)
    T, N, C = 3, 4, 2
    traj = Trajectories(rng.normal(size=(T, N, 3)), np.tile(np.eye(3), (T, N, 1, 1)),
                        rng.normal(size=(T, C, N, 2)), np.ones((T, N)), np.zeros(N, np.int64),
                        np.arange(T), 25.0, 0, ("a", "b"))
    a = _Checkpoint(ds, "key-a")
    a.save("chunk-000000-x", traj)
    assert a.load("chunk-000000-y") is None
    back = _Checkpoint(ds, "key-a").load("chunk-000000-x")
    assert np.array_equal(back.xyz, traj.xyz) and np.array_equal(back.xy, traj.xy)
    assert _Checkpoint(ds, "key-b").load("chunk-000000-x") is None  # another run's
    assert _Checkpoint(ds, "key-a", resume=False).load("chunk-000000-x") is None
    folder = tmp_path / "d" / "results" / "tracking" / "chunks"
    (folder / "chunk-000000-x.npz").with_name("chunk-000002-z.npz").write_bytes(b"cut sh")
    assert _Checkpoint(ds, "key-a").load("chunk-000002-z") is None  # unreadable: again
    mine = folder / "notes.txt"
    mine.write_text("kept")
    _Checkpoint(ds, "key-b").clear()
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"]
    mine.unlink()
    _Checkpoint(ds, "key-a").clear()
    assert not folder.exists()


def test_a_last_frame_that_does_not_read_is_said_before_the_tracking(small_dataset, tmp_path,
                                                                     monkeypatch):
    import shutil

    import mocaplab.tracking.tracker as tracker
    from mocaplab.dataset import Dataset
    from mocaplab.errors import ImageError

    root = tmp_path / "ds"
    shutil.copytree(small_dataset.root, root, ignore=shutil.ignore_patterns("results"))
    ds = Dataset(root)
    ds.save_rig(StudioTruth.load(small_dataset).rig)
    run_surface(ds, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    cam = ds.load_meta().cameras[2]
    last = sorted((root / "frames" / cam).iterdir())[-1]
    last.write_bytes(last.read_bytes()[:100])  # a copy cut short
    calls = []
    monkeypatch.setattr(tracker, "_track_chunk", lambda *a: calls.append(1))
    with pytest.raises(ImageError, match=rf"frames/{cam}/{last.name}: not a readable image"):
        run_tracking(ds, TrackingStageConfig(trc=False, c3d=False))
    assert calls == []  # said before any point was tracked
