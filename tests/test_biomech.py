"""C3D and TRC exports of the small studio's tracked points and fitted joints, read back by readers
we do not write: ezc3d and the pure-Python ``c3d`` package for C3D, pandas against the documented
TRC layout; and the fitted ``body.glb`` through the Khronos glTF validator."""

from __future__ import annotations

import io
import sys
import tempfile
import warnings
from pathlib import Path

import c3d as pyc3d
import ezc3d
import numpy as np
import pandas as pd
import pytest

from data_synth import StudioTruth
from mocaplab.biomech import (
    C3D_MAX_POINTS,
    c3d_bytes,
    fitting_exports,
    joint_markers,
    marker_sigma,
    write_c3d,
    write_trc,
)
from mocaplab.body.model import default_model
from mocaplab.dataset import MemoryDataset
from mocaplab.errors import ConfigError, ShapeError
from mocaplab.export import OPENSIM_FROM_ZUP, trc_text
from mocaplab.fitting import BodyState
from mocaplab.fitting.sequence import SequenceConfig
from mocaplab.fitting.solve import FitConfig
from mocaplab.stages import (
    FittingStageConfig,
    SurfaceStageConfig,
    TrackingStageConfig,
    run_fitting,
    run_surface,
    run_tracking,
)
from mocaplab.surface import half_size_config
from mocaplab.tracking import Trajectories

# a quick fit: these tests check the files against the fit, not the fit against the truth
QUICK = SequenceConfig(
    body=FitConfig(free=("motion", "lengths", "shape"), rounds=2, max_points=600, max_nfev=12),
    motion=FitConfig(free=("motion",), rounds=1, max_points=400, max_nfev=10, smooth_sigma=(0.2, 0.05)),
    smooth=False)


@pytest.fixture(scope="module")
def staged(small_dataset):
    """The small studio through surface (every second pixel), tracking and a quick fit."""
    twin = MemoryDataset.from_dataset(small_dataset)
    truth = StudioTruth.load(small_dataset)
    twin.save_rig(truth.rig)
    run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config(grid=2)))
    tracking = run_tracking(twin, TrackingStageConfig(new_every=None))
    fitting = run_fitting(twin, FittingStageConfig(sequence=QUICK))
    return twin, truth, tracking, fitting


@pytest.fixture(scope="module")
def kept(staged):
    return Trajectories.from_arrays(staged[0].load_result("tracking", "filtered"))


def ezc3d_read(data: bytes):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "file.c3d"
        path.write_bytes(data)
        return ezc3d.c3d(str(path))


def ezc3d_labels(c) -> list[str]:
    point, out, k = c["parameters"]["POINT"], [], 1
    while (name := "LABELS" if k == 1 else f"LABELS{k}") in point:
        out += point[name]["value"]
        k += 1
    return out


def pyc3d_frames(data: bytes):
    """(header, POINT:SCALE, points (T, M, 5)) with the ``c3d`` package: x y z residual cameras."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "no analog data found"
        reader = pyc3d.Reader(io.BytesIO(data))
        frames = [p.copy() for _, p, _ in reader.read_frames()]
    return reader.header, float(reader.point_scale), np.stack(frames)


def read_trc(text: str):
    """A TRC file by its documented layout: ``(header dict, names, frame, time, xyz (T, M, 3))``."""
    lines = text.split("\n")
    first = lines[0].split("\t")
    assert first[:3] == ["PathFileType", "4", "(X/Y/Z)"]
    head = dict(zip(lines[1].split("\t"), lines[2].split("\t"), strict=True))
    names_row = lines[3].split("\t")
    assert names_row[:2] == ["Frame#", "Time"]
    names = names_row[2::3]
    assert all(n == "" for i, n in enumerate(names_row[2:]) if i % 3), "two empty cells after a name"
    m = len(names)
    assert lines[4].split("\t") == ["", ""] + [f"{a}{i + 1}" for i in range(m) for a in "XYZ"]
    assert lines[5] == ""
    df = pd.read_csv(io.StringIO("\n".join(lines[6:])), sep="\t", header=None,
                     names=["frame", "time"] + [f"{a}{i}" for i in range(m) for a in "XYZ"])
    xyz = df.iloc[:, 2:].to_numpy(dtype=float).reshape(len(df), m, 3)
    return head, names, df["frame"].to_numpy(), df["time"].to_numpy(), xyz


# -- tracking ---------------------------------------------------------------------------------------
def test_tracking_stage_writes_both_files(staged):
    tracking = staged[2]
    assert tracking["exports"] == ["tracking/trajectories.trc", "tracking/trajectories.c3d"]
    assert not any("c3d" in w for w in tracking["warnings"])


def test_tracking_c3d_reads_back_with_ezc3d(staged, kept):
    twin = staged[0]
    meta = twin.load_meta()
    c = ezc3d_read(twin.load_export("tracking/trajectories.c3d"))
    alive = kept.tracked.any(0)
    assert 300 < alive.sum() <= len(kept)  # a real cloud, and more than one LABELS parameter
    assert ezc3d_labels(c) == [f"P{i}" for i in np.flatnonzero(alive)]
    point = c["parameters"]["POINT"]
    assert point["RATE"]["value"][0] == meta.fps and c["header"]["points"]["frame_rate"] == meta.fps
    assert point["UNITS"]["value"] == ["mm"]
    assert (point["X_SCREEN"]["value"], point["Y_SCREEN"]["value"]) == (["+X"], ["+Z"])
    assert c["header"]["points"]["first_frame"] == 0
    assert c["header"]["points"]["last_frame"] == meta.frame_count - 1
    xyz = c["data"]["points"][:3].transpose(2, 1, 0) / 1000.0  # (T, M, 3) metres
    want = kept.xyz[:, alive]
    lost = ~np.isfinite(want).all(-1)
    assert 0.02 < lost.mean() < 0.5  # some points are lost along the way: the missing ones matter
    assert np.array_equal(np.isnan(xyz).all(-1), lost)
    assert np.abs(xyz - want)[~lost].max() < 1e-6  # float32 millimetres of a 4 m studio


def test_tracking_c3d_residuals_follow_the_c3d_guide(staged, kept):
    """Read by the ``c3d`` package, which decodes the residual word as the C3D User Guide lays it
    out: the residual is each point's 3-D sigma, -1 where it is not seen; cameras are those that
    measured it."""
    data = staged[0].load_export("tracking/trajectories.c3d")
    header, scale, pts = pyc3d_frames(data)  # opens only when the header's scale is POINT:SCALE
    assert header.scale_factor == pytest.approx(scale) and scale < 0
    assert header.first_frame == 1 and header.frame_rate == staged[0].load_meta().fps
    alive = kept.tracked.any(0)
    sigma = 1000.0 * marker_sigma(kept.cov[:, alive])             # mm
    seen = np.isfinite(kept.xyz[:, alive]).all(-1)
    step = abs(scale)
    res = pts[..., 3]
    assert np.all(res[~seen] == -1) and np.all(res[seen] > 0)
    assert 0.3 < np.median(sigma[seen]) < 20  # millimetres of a real tracking, not zeros
    top = 255 * step
    clipped = sigma[seen] > top + step / 2
    assert clipped.mean() <= 0.015  # the 99th percentile sets the range
    assert np.all(res[seen][clipped] == pytest.approx(top))
    assert np.abs(res[seen] - sigma[seen])[~clipped].max() <= step / 2 + 1e-4
    assert step < 0.2 * np.median(sigma[seen])  # fine enough to tell points apart
    cams = np.isfinite(kept.xy[:, :, alive]).all(-1)              # (T, C, M)
    bits = sum(cams[:, c].astype(int) << c for c in range(cams.shape[1]))
    assert np.array_equal(pts[..., 4].astype(int)[seen], bits[seen])
    assert np.isin(bits[seen], [3, 5, 6, 7]).all() and (bits[seen] == 7).mean() > 0.5
    assert np.abs(pts[..., :3][seen] / 1000.0 - kept.xyz[:, alive][seen]).max() < 1e-6


def test_tracking_trc_reads_back_with_pandas(staged, kept):
    twin = staged[0]
    meta = twin.load_meta()
    head, names, frame, time, xyz = read_trc(twin.load_export("tracking/trajectories.trc").decode())
    alive = kept.tracked.any(0)
    assert names == [f"P{i}" for i in np.flatnonzero(alive)]
    assert head == {"DataRate": "25", "CameraRate": "25", "NumFrames": str(meta.frame_count),
                    "NumMarkers": str(alive.sum()), "Units": "mm", "OrigDataRate": "25",
                    "OrigDataStartFrame": "1", "OrigNumFrames": str(meta.frame_count)}
    assert meta.fps == 25
    assert frame.tolist() == list(range(1, meta.frame_count + 1))
    assert np.allclose(time, np.arange(meta.frame_count) / meta.fps, atol=1e-5)
    want = 1000.0 * kept.xyz[:, alive]
    lost = ~np.isfinite(want).all(-1)
    assert lost.any() and np.array_equal(np.isnan(xyz).all(-1), lost)  # empty cells
    assert np.isnan(xyz[lost]).all()
    assert np.abs(xyz - want)[~lost].max() <= 0.0005 + 1e-9  # 3 decimals of a millimetre


def test_trc_and_c3d_in_metres_and_in_opensims_frame(kept):
    xyz = kept.xyz[:, :50]
    lost = ~np.isfinite(xyz).all(-1)
    head, _, _, _, back = read_trc(trc_text(xyz, fps=kept.fps, units="m", up="y"))
    opensim = xyz @ np.asarray(OPENSIM_FROM_ZUP).T
    assert head["Units"] == "m"
    assert np.abs(back - opensim)[~lost].max() <= 0.5e-6 + 1e-12  # 6 decimals of a metre
    assert np.allclose(back[..., 1][~lost], xyz[..., 2][~lost], atol=1e-6)  # Y is up
    assert np.allclose(back[..., 2][~lost], -xyz[..., 1][~lost], atol=1e-6)  # Z right of forward x
    c = ezc3d_read(c3d_bytes(xyz, fps=kept.fps, units="m", up="y"))
    assert c["parameters"]["POINT"]["UNITS"]["value"] == ["m"]
    assert c["parameters"]["POINT"]["Y_SCREEN"]["value"] == ["+Y"]
    pts = c["data"]["points"][:3].transpose(2, 1, 0)
    assert np.abs(pts - opensim)[~lost].max() < 1e-6


def test_writers_put_the_files_on_disk(kept, tmp_path):
    xyz = kept.xyz[:, :20]
    write_trc(tmp_path / "walk.trc", xyz, fps=kept.fps)
    write_c3d(tmp_path / "walk.c3d", xyz, fps=kept.fps, residuals=marker_sigma(kept.cov[:, :20]))
    text = (tmp_path / "walk.trc").read_text()
    assert text.split("\n")[0] == "PathFileType\t4\t(X/Y/Z)\twalk.trc"
    assert np.allclose(read_trc(text)[4], 1000 * xyz, atol=6e-4, equal_nan=True)
    c = ezc3d.c3d(str(tmp_path / "walk.c3d"))
    assert np.allclose(c["data"]["points"][:3].transpose(2, 1, 0), 1000 * xyz, atol=1e-3, equal_nan=True)


# -- fitting ----------------------------------------------------------------------------------------
def fitted_joints(twin):
    """World joints (F, K, 3) from motion.npz by the skeleton's node transforms, as the fitting
    benchmark computes them, and their names."""
    sk = default_model().skeleton
    saved = twin.load_result("fitting", "motion")
    st = BodyState.from_arrays(saved)
    nodes = [p.node for p in sk.parts]
    J = sk.joint_positions(st.theta, st.scales)[:, nodes] @ saved["world_from_fit"].T
    parents = np.asarray(sk.part_parents)
    leaves = [j for j in range(len(sk.parts)) if not np.any(parents == j)]
    T = sk.part_transforms(st.theta, st.scales)[:, leaves]
    bones = np.array([sk.parts[j].bone for j in leaves]) * st.scales[leaves, None]
    tips = (np.einsum("fkij,kj->fki", T[..., :3, :3], bones) + T[..., :3, 3]) @ saved["world_from_fit"].T
    names = list(sk.part_names) + [f"{sk.part_names[j]}_end" for j in leaves]
    return np.concatenate([J, tips], axis=1), names


def test_fitting_stage_writes_the_joints(staged):
    twin, truth, _, fitting = staged
    assert {"fitting/joints.trc", "fitting/joints.c3d"} <= set(fitting["exports"])
    want, names = fitted_joints(twin)
    meta = twin.load_meta()
    c = ezc3d_read(twin.load_export("fitting/joints.c3d"))
    assert ezc3d_labels(c) == names and len(names) == 17 + 5
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == meta.fps
    assert c["parameters"]["POINT"]["DESCRIPTIONS"]["value"][names.index("thigh_l")] == \
        "joint at the proximal end of thigh_l"
    xyz = c["data"]["points"][:3].transpose(2, 1, 0) / 1000.0
    assert np.abs(xyz - want).max() < 1e-6
    _, _, pts = pyc3d_frames(twin.load_export("fitting/joints.c3d"))
    assert np.all(pts[..., 3] == 0) and np.all(pts[..., 4] == 0)  # computed, seen by no camera
    head, trc_names, frame, _, back = read_trc(twin.load_export("fitting/joints.trc").decode())
    assert trc_names == names and head["NumMarkers"] == str(len(names))
    assert frame.tolist() == list(range(1, meta.frame_count + 1))
    assert np.abs(back / 1000.0 - want).max() <= 0.5e-6 + 1e-9
    # where the studio's joints are: in the world frame, each name on its own joint
    column = truth.time_index(meta.parity)
    sk = default_model().skeleton
    true = truth.joints[: meta.frame_count, column][:, [p.node for p in sk.parts]]
    err = np.linalg.norm(xyz[:, :17] - true, axis=-1)
    assert 0.002 < np.median(err) < 0.06
    left, right = names.index("thigh_l"), names.index("thigh_r")
    assert np.median(np.linalg.norm(xyz[:, left] - true[:, right], axis=-1)) > 0.1


def test_joint_markers_name_every_part():
    sk = default_model().skeleton
    xyz, names, descriptions = joint_markers(sk, sk.rest_state()[None])
    assert xyz.shape == (1, len(names), 3) and len(descriptions) == len(names)
    rest = sk.joint_positions(sk.rest_state())
    assert np.allclose(xyz[0, :17], rest[[p.node for p in sk.parts]])
    assert names[names.index("foot_l_end")] and xyz[0, names.index("head_end"), 2] > \
        xyz[0, names.index("head"), 2]


# -- without ezc3d ----------------------------------------------------------------------------------
def test_without_ezc3d_the_stages_say_so_and_write_trc(staged, small_dataset, monkeypatch):
    twin, _, _, _ = staged
    monkeypatch.setitem(sys.modules, "ezc3d", None)  # import ezc3d now raises ImportError
    with pytest.raises(ImportError, match=r"ezc3d.*pip install -e \"\.\[biomech\]\""):
        c3d_bytes(np.zeros((1, 1, 3)), fps=25.0)
    other = MemoryDataset.from_dataset(small_dataset)
    other.save_rig(twin.load_rig())
    other.save_result("surface", "frame000000", twin.load_result("surface", "frame000000"))
    rep = run_tracking(other, TrackingStageConfig(new_every=None, stop=2))
    assert rep["exports"] == ["tracking/trajectories.trc"]
    assert any("trajectories.c3d not written" in w and "biomech" in w for w in rep["warnings"])
    assert not other.has_export("tracking/trajectories.c3d")
    assert other.has_export("tracking/trajectories.trc")
    st = BodyState.from_arrays(twin.load_result("fitting", "motion"))
    saved = twin.load_result("fitting", "motion")
    done, said = fitting_exports(other, default_model().skeleton, st, saved["world_from_fit"],
                                 saved["frames"], 25.0)
    assert done == ["fitting/joints.trc"] and len(said) == 1 and "joints.c3d" in said[0]


# -- bad input --------------------------------------------------------------------------------------
def test_c3d_says_what_is_wrong_with_its_input():
    ok = np.zeros((2, 3, 3))
    with pytest.raises(ShapeError, match=r"xyz: expected shape \(T, M, 3\)"):
        c3d_bytes(np.zeros((2, 3)), fps=25.0)
    with pytest.raises(ShapeError, match=f"xyz: a C3D file holds at most {C3D_MAX_POINTS}"):
        c3d_bytes(np.zeros((1, C3D_MAX_POINTS + 1, 3)), fps=25.0)
    with pytest.raises(ConfigError, match="fps: expected a finite number > 0"):
        c3d_bytes(ok, fps=0.0)
    with pytest.raises(ConfigError, match="units: expected 'mm' or 'm'"):
        c3d_bytes(ok, fps=25.0, units="cm")
    with pytest.raises(ConfigError, match="up: expected 'z'"):
        c3d_bytes(ok, fps=25.0, up="x")
    with pytest.raises(ConfigError, match="names: expected names without spaces"):
        c3d_bytes(ok, fps=25.0, names=["a", "b c", "d"])
    with pytest.raises(ConfigError, match="names: expected distinct names"):
        c3d_bytes(ok, fps=25.0, names=["a", "a", "d"])
    with pytest.raises(ShapeError, match="names: expected 3 marker names, got 2"):
        c3d_bytes(ok, fps=25.0, names=["a", "b"])
    with pytest.raises(ShapeError, match=r"residuals: expected shape \(2, 3\)"):
        c3d_bytes(ok, fps=25.0, residuals=np.zeros(3))
    with pytest.raises(ShapeError, match=r"cameras: expected shape \(2, 3, C\)"):
        c3d_bytes(ok, fps=25.0, cameras=np.zeros((2, 3)))
    with pytest.raises(ConfigError, match="first_frame: expected an integer >= 0"):
        c3d_bytes(ok, fps=25.0, first_frame=-1)
    with pytest.raises(ConfigError, match="up: expected 'z'"):
        trc_text(ok, fps=25.0, up="x")


# -- glTF -------------------------------------------------------------------------------------------
def test_the_fitted_body_passes_the_khronos_validator(staged, gltf_validator):
    twin, _, _, fitting = staged
    report = gltf_validator(twin.load_export("fitting/body.glb"))
    issues = report["issues"]
    print(f"glTF validator {report['validatorVersion']} on the fitted body.glb: "
          f"{issues['numErrors']} errors, {issues['numWarnings']} warnings, {issues['numInfos']} infos")
    assert issues["numErrors"] == 0, issues["messages"]
    assert issues["numWarnings"] == 0, issues["messages"]
    info = report["info"]
    assert info["animationCount"] == 1 and info["hasSkins"]
    assert info["totalVertexCount"] > 1000 and info["totalTriangleCount"] > 1000
    assert "fitting/body.glb" in fitting["exports"]
