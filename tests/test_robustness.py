"""Bad input, row by row: each gets a ``mocaplab.errors`` error naming the file, field or argument.

The table of cases below is the README's "Robustness" table: one row per bad
input, the error type it must raise (or the documented warning it must give)
and a pattern its message must contain, the name of what was wrong.  The
property-based tests at the end feed random bytes and random JSON-like
structures to the readers of ``dataset.json``, rig files and result files:
only ``mocaplab.errors`` types may come out.
"""

from __future__ import annotations

import json
import math
import warnings
from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from data_synth import preset, synthesize
from data_synth.config import check_config, load_config
from mocaplab.body.model import default_model
from mocaplab.camera import Camera, Rig
from mocaplab.dataset import Dataset, DatasetMeta, MemoryDataset, read_rig
from mocaplab.errors import (
    ConfigError,
    DatasetError,
    FrameCountError,
    ImageError,
    MocaplabError,
    RigError,
    RigFileError,
    ShapeError,
)
from mocaplab.fitting import BodyState, FitConfig, FrameObservations, fit
from mocaplab.fitting.initial import clicks_from_dict
from mocaplab.fitting.sequence import SequenceConfig
from mocaplab.images import field, foreground_mask, to_grey
from mocaplab.lsm import LSMConfig, match
from mocaplab.rigfile import rig_from_dict, rig_from_toml, rig_to_dict, rig_to_toml
from mocaplab.rotations import check_rotation
from mocaplab.stages import (
    CalibrationStageConfig,
    SurfaceStageConfig,
    TrackingStageConfig,
    cloud_warnings,
    run_calibration,
    run_surface,
    run_tracking,
)
from mocaplab.surface import SurfaceConfig, measure
from mocaplab.tracking import FilterConfig, TrackingConfig

CAMERAS = ("left", "center", "right")
W, H, T = 48, 36, 2


def tiny_rig(names=CAMERAS, size=(W, H)) -> Rig:
    return Rig(
        tuple(
            Camera(n, size[0], size[1], 40.0, 40.0, size[0] / 2, size[1] / 2, tvec=(0.3 * (1 - i), 0.0, 3.0))
            for i, n in enumerate(names)
        )
    )


def tiny_meta(**changes) -> dict:
    d = DatasetMeta(
        name="tiny",
        cameras=CAMERAS,
        fps=25.0,
        frame_count=T,
        image_size=(W, H),
        bar_length=1.0,
        extra={"focal_guess": 40.0},
    ).to_dict()
    d.update(changes)
    return d


@pytest.fixture
def folder(tmp_path):
    """A tiny, valid dataset folder: 3 cameras, 2 textured frames each, a rig."""
    rng = np.random.default_rng(7)
    root = tmp_path / "ds"
    ds = Dataset(root)
    ds.save_meta(DatasetMeta.from_dict(tiny_meta()))
    for cam in CAMERAS:
        ds.save_frames(cam, rng.integers(0, 256, (T, H, W), dtype=np.uint8))
    ds.save_rig(tiny_rig())
    return root


def write_json(path, obj):
    path.write_text(json.dumps(obj))


def edit_meta(root, **changes):
    write_json(root / "dataset.json", tiny_meta(**changes))


def drop_meta(root, key):
    d = tiny_meta()
    del d[key]
    write_json(root / "dataset.json", d)


def edit_rig(root, change):
    d = rig_to_dict(tiny_rig())
    change(d)
    write_json(root / "rig.json", d)


def cam0(**kv):
    return lambda d: d["cameras"][0].update(kv)


def load_meta(root):
    return Dataset(root).load_meta()


def load_rig(root):
    return Dataset(root).load_rig()


def surface(root, **kw):
    return run_surface(Dataset(root), SurfaceStageConfig(ply=False, **kw))


TOML = rig_to_toml(tiny_rig())


def toml_rig(root, text):
    (root / "calibration.toml").write_text(text)
    return read_rig(root / "calibration.toml")


def textured(seed=0, shape=(40, 40)):
    return np.random.default_rng(seed).integers(0, 256, shape).astype(np.float64)


def lsm(template=None, xy=((20.0, 20.0),), guess=None, **kw):
    template = textured() if template is None else template
    guess = xy if guess is None else guess
    return match(template, textured(), xy, guess, **kw)


def nan_pixel(image):
    image[20, 21] = np.nan
    return image


def studio(overrides):
    return preset("small").with_overrides(overrides)


class Case(NamedTuple):
    id: str
    what: str  # the bad input, in words (the README's row)
    error: type  # what it gets
    pattern: str  # what the message names (a regular expression)
    prepare: object = None  # folder -> None: spoil the dataset folder
    act: object = None  # folder -> anything: the call that must fail
    xfail: str = ""  # the behaviour the issue asks for is not there yet: why


def meta_case(id, what, pattern, prepare, error=DatasetError, xfail=""):
    return Case(id, what, error, pattern, prepare, load_meta, xfail)


def rig_case(id, what, pattern, prepare, error=RigFileError):
    return Case(id, what, error, pattern, prepare, load_rig)


def call(id, what, error, pattern, act, xfail=""):
    return Case(id, what, error, pattern, None, lambda root: act(), xfail)


CASES = [
    # -- dataset.json ---------------------------------------------------------------------
    meta_case(
        "meta-garbage-bytes",
        "dataset.json of random bytes (not UTF-8)",
        r"dataset\.json",
        lambda r: (r / "dataset.json").write_bytes(bytes(range(256)) * 4),
    ),
    meta_case(
        "meta-truncated",
        "dataset.json cut in half",
        r"dataset\.json: not valid JSON",
        lambda r: (r / "dataset.json").write_text(json.dumps(tiny_meta())[:60]),
    ),
    meta_case(
        "meta-empty",
        "an empty dataset.json",
        r"dataset\.json: not valid JSON",
        lambda r: (r / "dataset.json").write_text(""),
    ),
    meta_case(
        "meta-array",
        "dataset.json holds a list, not an object",
        r"dataset\.json: expected a JSON object",
        lambda r: (r / "dataset.json").write_text("[1, 2]"),
    ),
    meta_case(
        "meta-missing",
        "no dataset.json in the folder",
        r"dataset\.json: missing",
        lambda r: (r / "dataset.json").unlink(),
    ),
    Case(
        "meta-no-folder",
        "a dataset folder that does not exist",
        DatasetError,
        "dataset folder not found",
        None,
        lambda r: load_meta(r.parent / "nowhere"),
    ),
    meta_case(
        "meta-no-cameras",
        "dataset.json without 'cameras'",
        r"missing field 'cameras'",
        lambda r: drop_meta(r, "cameras"),
    ),
    meta_case(
        "meta-interlaced-string",
        '"interlaced": "false" (a string)',
        r"field 'interlaced'.*true or false",
        lambda r: edit_meta(r, interlaced="false"),
    ),
    meta_case("meta-fps-nan", "fps NaN", r"field 'fps'", lambda r: edit_meta(r, fps=math.nan)),
    meta_case("meta-fps-zero", "fps 0", r"field 'fps'.*> 0", lambda r: edit_meta(r, fps=0)),
    meta_case("meta-fps-string", 'fps "25" (a string)', r"field 'fps'", lambda r: edit_meta(r, fps="25")),
    meta_case(
        "meta-frame-count-negative",
        "frame_count -1",
        r"field 'frame_count'",
        lambda r: edit_meta(r, frame_count=-1),
    ),
    meta_case(
        "meta-frame-count-fraction",
        "frame_count 2.5",
        r"field 'frame_count'",
        lambda r: edit_meta(r, frame_count=2.5),
    ),
    meta_case(
        "meta-image-size-short",
        "image_size [48] (one number)",
        r"field 'image_size'",
        lambda r: edit_meta(r, image_size=[48]),
    ),
    meta_case(
        "meta-image-size-negative",
        "image_size [-48, 36]",
        r"field 'image_size'",
        lambda r: edit_meta(r, image_size=[-48, 36]),
    ),
    meta_case(
        "meta-cameras-duplicate",
        "the same camera name twice",
        r"field 'cameras'.*unique",
        lambda r: edit_meta(r, cameras=["left", "left", "right"]),
    ),
    meta_case(
        "meta-cameras-empty", "an empty camera list", r"field 'cameras'", lambda r: edit_meta(r, cameras=[])
    ),
    meta_case("meta-parity", "parity 2", r"field 'parity'.*0 or 1", lambda r: edit_meta(r, parity=2)),
    meta_case(
        "meta-bar-negative", "bar_length -1", r"field 'bar_length'", lambda r: edit_meta(r, bar_length=-1.0)
    ),
    meta_case("meta-bar-zero", "bar_length 0", r"field 'bar_length'", lambda r: edit_meta(r, bar_length=0)),
    meta_case(
        "meta-field-delay", "field_delay 0", r"field 'field_delay'", lambda r: edit_meta(r, field_delay=0)
    ),
    meta_case(
        "meta-format",
        '"format": "something-else"',
        r"field 'format'",
        lambda r: edit_meta(r, format="something-else"),
    ),
    meta_case(
        "meta-extra", '"extra": [] (not an object)', r"field 'extra'", lambda r: edit_meta(r, extra=[])
    ),
    meta_case(
        "meta-unknown-key",
        "an unknown key ('fsp' for 'fps'): a warning, the rest is read",
        r"unknown field\(s\) \['fsp'\]",
        lambda r: edit_meta(r, fsp=30),
        error=UserWarning,
    ),
    # -- rig.json -------------------------------------------------------------------------
    rig_case(
        "rig-garbage-bytes",
        "rig.json of random bytes",
        r"rig\.json: cannot read",
        lambda r: (r / "rig.json").write_bytes(bytes(range(256)) * 4),
    ),
    rig_case(
        "rig-truncated",
        "rig.json cut in half",
        r"rig\.json: not valid JSON",
        lambda r: (r / "rig.json").write_text((r / "rig.json").read_text()[:100]),
    ),
    rig_case(
        "rig-missing", "no rig.json", r"rig\.json: rig file not found", lambda r: (r / "rig.json").unlink()
    ),
    rig_case(
        "rig-format",
        "another program's JSON (no 'format')",
        r"rig\.json: field 'format'",
        lambda r: write_json(r / "rig.json", {"cameras": []}),
    ),
    rig_case(
        "rig-version", "version 2", r"field 'version'", lambda r: edit_rig(r, lambda d: d.update(version=2))
    ),
    rig_case(
        "rig-focal-negative",
        "fx = -450",
        r"cameras\[0\].*positive focal",
        lambda r: edit_rig(r, cam0(fx=-450.0)),
    ),
    rig_case(
        "rig-focal-nan",
        "fy NaN",
        r"cameras\[0\]\.fy: expected a finite number",
        lambda r: edit_rig(r, cam0(fy=math.nan)),
    ),
    rig_case(
        "rig-focal-string", 'fx "450" (a string)', r"cameras\[0\]\.fx", lambda r: edit_rig(r, cam0(fx="450"))
    ),
    rig_case(
        "rig-dist-short",
        "4 distortion coefficients",
        r"cameras\[0\]\.dist: expected a list of 5",
        lambda r: edit_rig(r, cam0(dist=[0.0] * 4)),
    ),
    rig_case(
        "rig-size-zero", "size [0, 36]", r"cameras\[0\]\.size", lambda r: edit_rig(r, cam0(size=[0, 36]))
    ),
    rig_case(
        "rig-size-fraction",
        "size [48.5, 36]",
        r"cameras\[0\]\.size: expected whole",
        lambda r: edit_rig(r, cam0(size=[48.5, 36])),
    ),
    rig_case(
        "rig-no-rotvec",
        "a camera without 'rotvec'",
        r"cameras\[0\]: missing field 'rotvec'",
        lambda r: edit_rig(r, lambda d: d["cameras"][0].pop("rotvec")),
    ),
    rig_case(
        "rig-duplicate-names",
        "two cameras named 'left'",
        r"rig\.json: camera names must be unique",
        lambda r: edit_rig(r, lambda d: d["cameras"][1].update(name="left")),
    ),
    rig_case(
        "rig-no-cameras",
        "a rig with an empty camera list",
        r"field 'cameras'",
        lambda r: edit_rig(r, lambda d: d.update(cameras=[])),
    ),
    # -- calibration.toml (anipose / Pose2Sim) --------------------------------------------
    Case(
        "toml-invalid",
        "calibration.toml that is not TOML",
        RigFileError,
        r"calibration\.toml: not valid TOML",
        None,
        lambda r: toml_rig(r, "[cam_0\nname = "),
    ),
    Case(
        "toml-no-cameras",
        "TOML without [cam_N] sections",
        RigFileError,
        r"calibration\.toml: expected \[cam_0\]",
        None,
        lambda r: toml_rig(r, "[metadata]\nerror = 0.0\n"),
    ),
    Case(
        "toml-fisheye",
        "a fisheye camera",
        RigFileError,
        r"\[cam_0\]: fisheye",
        None,
        lambda r: toml_rig(r, TOML.replace("fisheye = false", "fisheye = true", 1)),
    ),
    Case(
        "toml-matrix-2x3",
        "a 2-row camera matrix",
        RigFileError,
        r"\[cam_0\]\.matrix",
        None,
        lambda r: toml_rig(r, TOML.replace(", [0.0, 0.0, 1.0]]", "]", 1)),
    ),
    Case(
        "toml-focal-negative",
        "a negative focal length in the matrix",
        RigFileError,
        r"\[cam_0\].*positive focal",
        None,
        lambda r: toml_rig(r, TOML.replace("matrix = [[40.0", "matrix = [[-40.0", 1)),
    ),
    # -- the rig against the dataset ------------------------------------------------------
    Case(
        "rig-swapped",
        "a rig whose cameras are swapped (right, center, left)",
        RigError,
        r"left.*right",
        lambda r: Dataset(r).save_rig(tiny_rig(CAMERAS[::-1])),
        surface,
    ),
    Case(
        "rig-renamed",
        "a rig whose cameras have other names",
        RigError,
        r"cam0",
        lambda r: Dataset(r).save_rig(tiny_rig(("cam0", "cam1", "cam2"))),
        surface,
    ),
    Case(
        "rig-other-size",
        "a rig of another image size (64x48 for 48x36 images)",
        RigError,
        r"64.*48",
        lambda r: Dataset(r).save_rig(tiny_rig(size=(64, 48))),
        surface,
    ),
    # -- images -----------------------------------------------------------------------------
    Case(
        "image-other-size",
        "one camera's images of another size",
        ImageError,
        r"frames/center.*dataset\.json",
        lambda r: Dataset(r).save_frames("center", np.zeros((T, H + 2, W), np.uint8)),
        lambda r: Dataset(r).load_frames(),
    ),
    Case(
        "image-missing-frame",
        "a camera with a frame missing",
        FrameCountError,
        r"frames/right: 1 images",
        lambda r: (r / "frames" / "right" / "000001.png").unlink(),
        lambda r: Dataset(r).load_frames(),
    ),
    Case(
        "image-missing-camera",
        "a camera folder missing",
        DatasetError,
        r"frames/left: missing camera folder",
        lambda r: [p.unlink() for p in (r / "frames" / "left").iterdir()] and (r / "frames" / "left").rmdir(),
        lambda r: Dataset(r).load_frames(),
    ),
    Case(
        "image-garbage",
        "a PNG file of random bytes",
        ImageError,
        r"000000\.png: not a readable image",
        lambda r: (r / "frames" / "left" / "000000.png").write_bytes(bytes(range(200))),
        lambda r: Dataset(r).load_frames("left"),
    ),
    Case(
        "image-unknown-camera",
        "asking for a camera dataset.json does not have",
        DatasetError,
        r"'top'",
        None,
        lambda r: Dataset(r).load_frames("top"),
    ),
    call(
        "image-save-float",
        "saving float images",
        ImageError,
        r"images: expected uint8",
        lambda: MemoryDataset().save_frames("left", np.zeros((1, 4, 4))),
    ),
    call(
        "image-grey-order",
        'to_grey(order="xyz")',
        ConfigError,
        r"order",
        lambda: to_grey(np.zeros((4, 4, 3), np.uint8), order="xyz"),
    ),
    call(
        "image-field-parity",
        "field(frames, parity=2)",
        ConfigError,
        r"parity",
        lambda: field(np.zeros((4, 4)), 2),
    ),
    call(
        "image-mask-frame",
        "foreground_mask of a frame not in the sequence",
        MocaplabError,
        r"index",
        lambda: foreground_mask(np.zeros((2, 8, 8), np.uint8), 5),
    ),
    # -- result files ---------------------------------------------------------------------
    Case(
        "result-truncated",
        "a result .npz cut in half",
        DatasetError,
        r"frame000000\.npz: not a readable \.npz",
        lambda r: (
            Dataset(r).save_result("surface", "frame000000", {"xyz": np.ones((50, 3))}),
            (r / "results/surface/frame000000.npz").write_bytes(
                (r / "results/surface/frame000000.npz").read_bytes()[:300]
            ),
        ),
        lambda r: Dataset(r).load_result("surface", "frame000000"),
    ),
    Case(
        "result-garbage",
        "a result .npz of random bytes",
        DatasetError,
        r"frame000000\.npz: not a readable",
        lambda r: (
            (r / "results" / "surface").mkdir(parents=True)
            or (r / "results/surface/frame000000.npz").write_bytes(bytes(range(256)))
        ),
        lambda r: Dataset(r).load_result("surface", "frame000000"),
    ),
    Case(
        "result-empty",
        "an empty result file",
        DatasetError,
        r"frame000000\.npz",
        lambda r: (
            (r / "results" / "surface").mkdir(parents=True)
            or (r / "results/surface/frame000000.npz").write_bytes(b"")
        ),
        lambda r: Dataset(r).load_result("surface", "frame000000"),
    ),
    Case(
        "result-missing",
        "a result that was never written",
        DatasetError,
        r"frame000007\.npz: file not found",
        None,
        lambda r: Dataset(r).load_result("surface", "frame000007"),
    ),
    Case(
        "report-garbage",
        "a stage report that is not JSON",
        DatasetError,
        r"surface\.json: not valid JSON",
        lambda r: (
            (r / "results" / "reports").mkdir(parents=True)
            or (r / "results/reports/surface.json").write_text("{oops")
        ),
        lambda r: Dataset(r).load_report("surface"),
    ),
    # -- arrays at public entries ---------------------------------------------------------
    call(
        "lsm-nan-pixel",
        "one NaN pixel in lsm.match's template",
        ShapeError,
        r"template",
        lambda: lsm(template=nan_pixel(textured())),
    ),
    call(
        "lsm-points-3",
        "(N, 3) template points into lsm.match",
        ShapeError,
        r"template_xy.*\(N, 2\)",
        lambda: lsm(xy=np.full((2, 3), 20.0), guess=np.full((2, 2), 20.0)),
    ),
    call(
        "lsm-guess-1d",
        "a flat guess array into lsm.match",
        ShapeError,
        r"search_xy",
        lambda: lsm(guess=np.array([20.0, 20.0])),
    ),
    call(
        "lsm-tol-nan",
        "LSMConfig(tol=nan)",
        ConfigError,
        r"tol",
        lambda: lsm(config=LSMConfig(tol=math.nan)),
    ),
    call(
        "lsm-patch-even",
        "LSMConfig(patch=8)",
        ConfigError,
        r"config\.patch",
        lambda: lsm(config=LSMConfig(patch=8)),
    ),
    call(
        "lsm-model",
        'LSMConfig(model="cubic")',
        ConfigError,
        r"config\.model",
        lambda: lsm(config=LSMConfig(model="cubic")),
    ),
    call(
        "camera-points-2",
        "(N, 2) world points into Camera.world_to_camera",
        ShapeError,
        r"X: expected shape",
        lambda: tiny_rig()[0].world_to_camera(np.zeros((4, 2))),
    ),
    call(
        "camera-pixels-3",
        "(N, 3) pixels into Camera.pixel_to_normalized",
        ShapeError,
        r"xy: expected shape",
        lambda: tiny_rig()[0].pixel_to_normalized(np.zeros((4, 3))),
    ),
    call(
        "rotation-not-orthonormal",
        "a non-orthonormal rotation matrix",
        ShapeError,
        r"R: expected rotation",
        lambda: check_rotation("R", np.diag([1.0, 2.0, 1.0])),
    ),
    call(
        "rotation-reflection",
        "a reflection (det -1)",
        ShapeError,
        r"R: expected rotation",
        lambda: check_rotation("R", np.diag([1.0, 1.0, -1.0])),
    ),
    call(
        "rig-from-matrices",
        "Camera.from_matrices with a scaled R",
        ShapeError,
        r"R",
        lambda: Camera.from_matrices("c", (48, 36), np.eye(3), np.zeros(5), 1.1 * np.eye(3), np.zeros(3)),
    ),
    call(
        "rig-dict-not-object",
        "rig_from_dict of a list",
        RigFileError,
        r"rig: expected a JSON object",
        lambda: rig_from_dict([]),
    ),
    call("rig-empty", "a Rig of no cameras", RigError, r"at least one camera", lambda: Rig(())),
    # -- stage and algorithm configs ------------------------------------------------------
    call(
        "surface-grid-zero",
        "SurfaceConfig(grid=0)",
        ConfigError,
        r"grid",
        lambda: measure(np.zeros((1, 3, 36, 48), np.uint8)[0], tiny_rig(), config=SurfaceConfig(grid=0)),
    ),
    call(
        "surface-min-ncc",
        "SurfaceConfig(min_ncc=2)",
        ConfigError,
        r"min_ncc",
        lambda: SurfaceConfig(min_ncc=2.0),
    ),
    Case(
        "surface-frame",
        "run_surface on a frame the dataset does not have",
        ConfigError,
        r"frames: frame 9",
        None,
        lambda r: surface(r, frames=(9,)),
    ),
    Case(
        "surface-no-rig",
        "run_surface before calibration (no rig)",
        DatasetError,
        r"rig\.json not found",
        lambda r: (r / "rig.json").unlink(),
        surface,
    ),
    Case(
        "tracking-no-surface",
        "run_tracking before run_surface",
        DatasetError,
        r"frame000000\.npz not found",
        None,
        lambda r: run_tracking(Dataset(r), TrackingStageConfig(trc=False)),
    ),
    call(
        "tracking-radius",
        "TrackingConfig(radius=0)",
        ConfigError,
        r"TrackingConfig\.radius",
        lambda: TrackingConfig(radius=0),
    ),
    call(
        "tracking-ncc-nan",
        "TrackingConfig(min_ncc=nan)",
        ConfigError,
        r"TrackingConfig\.min_ncc",
        lambda: TrackingConfig(min_ncc=math.nan),
    ),
    call(
        "tracking-levels",
        "TrackingConfig(leader_levels=9)",
        ConfigError,
        r"leader_levels",
        lambda: TrackingConfig(leader_levels=9),
    ),
    call(
        "filter-speed",
        "FilterConfig(max_speed=-1)",
        ConfigError,
        r"FilterConfig\.max_speed",
        lambda: FilterConfig(max_speed=-1.0),
    ),
    call(
        "filter-length",
        "FilterConfig(min_length=1.5)",
        ConfigError,
        r"FilterConfig\.min_length",
        lambda: FilterConfig(min_length=1.5),
    ),
    Case(
        "calibration-focal-negative",
        "CalibrationStageConfig(focal=-450)",
        ConfigError,
        r"focal",
        None,
        lambda r: run_calibration(Dataset(r), CalibrationStageConfig(focal=-450.0)),
    ),
    Case(
        "calibration-bar-zero",
        "CalibrationStageConfig(bar_length=0)",
        ConfigError,
        r"bar_length",
        None,
        lambda r: run_calibration(Dataset(r), CalibrationStageConfig(bar_length=0.0)),
    ),
    Case(
        "calibration-bar-nan",
        "CalibrationStageConfig(bar_length=nan)",
        ConfigError,
        r"bar_length",
        None,
        lambda r: run_calibration(Dataset(r), CalibrationStageConfig(bar_length=math.nan)),
    ),
    # -- studio configs ---------------------------------------------------------------------
    call(
        "studio-frames-zero",
        "studio motion.frames = 0",
        ConfigError,
        r"frames",
        lambda: check_config(studio({"motion": {"frames": 0}})),
    ),
    call(
        "studio-background",
        'studio render.background = "blue"',
        ConfigError,
        r"background.*'blue'",
        lambda: studio({"render": {"background": "blue"}}),
    ),
    call(
        "studio-unknown-key",
        "studio [render] key 'nosie'",
        ConfigError,
        r"\[render\]: unknown key 'nosie'",
        lambda: studio({"render": {"nosie": 2.0}}),
    ),
    call(
        "studio-unknown-section",
        "studio section [camera] (for [cameras])",
        ConfigError,
        r"'camera'",
        lambda: studio({"camera": {"count": 2}}),
    ),
    call(
        "studio-type",
        'studio cameras.focal = "900"',
        ConfigError,
        r"\[cameras\]\.focal",
        lambda: studio({"cameras": {"focal": "900"}}),
    ),
    call(
        "studio-int",
        "studio cameras.count = 2.5",
        ConfigError,
        r"\[cameras\]\.count",
        lambda: studio({"cameras": {"count": 2.5}}),
    ),
    # -- fitting ---------------------------------------------------------------------------
    call(
        "clicks-no-joints",
        "clicks.json without its joints",
        DatasetError,
        r"clicks\.json: expected \{frame, joints",
        lambda: clicks_from_dict({"frame": 0}, ["left", "right"]),
    ),
    call(
        "clicks-unknown-camera",
        "clicks.json naming a camera the rig does not have",
        DatasetError,
        r"clicks\.json: joints\.pelvis: no camera 'top'",
        lambda: clicks_from_dict({"frame": 0, "joints": {"pelvis": {"top": [1, 2]}}},
                                 ["left", "right"]),
    ),
    call(
        "clicks-bad-point",
        "a click that is not two numbers",
        DatasetError,
        r"clicks\.json: expected",
        lambda: clicks_from_dict({"frame": 0, "joints": {"pelvis": {"left": ["x"]}}},
                                 ["left", "right"]),
    ),
    call(
        "fit-rounds",
        "FitConfig(rounds=0)",
        ConfigError,
        r"FitConfig\.rounds",
        lambda: FitConfig(rounds=0),
    ),
    call(
        "fit-unknown-name",
        "a fixed parameter name the model does not have",
        ConfigError,
        r"unknown parameter 'kne_l_flex'",
        lambda: fit(default_model(), [FrameObservations()],
                    BodyState.initial(default_model(), default_model().skeleton.rest_state()),
                    FitConfig(fixed=("kne_l_flex",))),
    ),
    call(
        "sequence-attach-sigma",
        "SequenceConfig(attach_sigma=-1)",
        ConfigError,
        r"SequenceConfig\.attach_sigma",
        lambda: SequenceConfig(attach_sigma=-1.0),
    ),
    Case(
        "studio-toml",
        "a studio config file that is not TOML",
        ConfigError,
        r"studio\.toml: not valid TOML",
        lambda r: (r / "studio.toml").write_text("[motion\nframes = 2"),
        lambda r: load_config(r / "studio.toml"),
    ),
    Case(
        "studio-not-a-dataset",
        "synth into a folder that is not a synthetic dataset",
        DatasetError,
        r"not a mocaplab synthetic dataset",
        None,
        lambda r: synthesize(r, studio({"motion": {"frames": 1}}), progress=False, overwrite=True),
    ),
]


def _params():
    out = []
    for c in CASES:
        marks = [pytest.mark.xfail(strict=True, reason=c.xfail)] if c.xfail else []
        out.append(pytest.param(c, id=c.id, marks=marks))
    return out


def test_the_table_is_long_and_its_rows_distinct():
    assert len(CASES) >= 40
    assert len({c.id for c in CASES}) == len(CASES)
    assert len({c.what for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", _params())
def test_bad_input(case, folder):
    if case.prepare is not None:
        case.prepare(folder)
    if issubclass(case.error, Warning):
        with pytest.warns(case.error, match=case.pattern):
            case.act(folder)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(case.error, match=case.pattern) as info:
            case.act(folder)
    assert isinstance(info.value, MocaplabError), f"{type(info.value).__name__} is not a mocaplab error"


def test_the_valid_folder_itself_loads(folder):
    """The cases spoil a folder that is valid: the errors come from what they change."""
    ds = Dataset(folder)
    assert ds.load_meta().cameras == CAMERAS
    assert ds.load_frames().shape == (T, 3, H, W)
    assert ds.load_rig().names == list(CAMERAS)
    assert rig_from_toml(TOML).names == list(CAMERAS)


def test_a_blank_frame_gives_warnings_not_an_empty_silence():
    """All-black frames: the surface stage's report says so in words (no error: a result)."""
    said = cloud_warnings(np.zeros((36, 48), np.uint8), np.zeros((36, 48), bool), 0, 0)
    assert any("blank" in w for w in said)
    assert any("mask is empty" in w for w in said)
    assert any("no seeds" in w for w in said)
    assert cloud_warnings(textured(shape=(36, 48)), np.ones((36, 48), bool), 20, 36 * 48) == []


# -- property-based: random input never escapes as anything but a mocaplab error -----------
JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(allow_nan=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)

META_KEYS = sorted(tiny_meta())
RIG_CAMERA_KEYS = ("name", "size", "fx", "fy", "cx", "cy", "dist", "rotvec", "t")
FEW = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def only_mocaplab_errors(fn, *args, **kw):
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return fn(*args, **kw)
    except MocaplabError:
        return None


@FEW
@given(st.dictionaries(st.sampled_from(META_KEYS), JSON, max_size=8), st.data())
def test_random_dataset_json_structures(changes, data):
    d = tiny_meta()
    d.update(changes)
    if data.draw(st.booleans()):
        d = data.draw(JSON)
    meta = only_mocaplab_errors(DatasetMeta.from_dict, d)
    if meta is not None:  # what is accepted is what a dataset.json means
        assert isinstance(meta.interlaced, bool) and math.isfinite(meta.fps) and meta.fps > 0
        assert all(isinstance(c, str) for c in meta.cameras) and len(meta.image_size) == 2


@FEW
@given(st.text(max_size=200) | JSON.map(json.dumps).map(lambda t: t[: len(t) // 2 + 1]))
def test_random_text_as_dataset_json(tmp_path_factory, text):
    root = tmp_path_factory.mktemp("meta")
    (root / "dataset.json").write_text(text)
    only_mocaplab_errors(Dataset(root).load_meta)


@FEW
@given(st.binary(max_size=300))
def test_random_bytes_as_dataset_json(tmp_path_factory, data):
    root = tmp_path_factory.mktemp("meta")
    (root / "dataset.json").write_bytes(data)
    only_mocaplab_errors(Dataset(root).load_meta)


@FEW
@given(st.dictionaries(st.sampled_from(RIG_CAMERA_KEYS), JSON, max_size=4), st.integers(0, 2), st.data())
def test_random_rig_dicts(changes, which, data):
    d = rig_to_dict(tiny_rig())
    d["cameras"][which].update(changes)
    if data.draw(st.booleans()):
        d = data.draw(JSON)
    rig = only_mocaplab_errors(rig_from_dict, d)
    if rig is not None:
        assert all(c.fx > 0 and c.fy > 0 and c.width > 0 and c.height > 0 for c in rig)


@FEW
@given(st.binary(max_size=300), st.sampled_from(["rig.json", "calibration.toml"]))
def test_random_bytes_as_rig_files(tmp_path_factory, data, name):
    root = tmp_path_factory.mktemp("rig")
    (root / name).write_bytes(data)
    only_mocaplab_errors(read_rig, root / name)


@FEW
@given(st.integers(0, len(TOML)), st.text(max_size=12), st.integers(0, 40))
def test_mutated_toml_rigs(at, insert, cut):
    """A valid calibration.toml with a random insertion and a random cut."""
    text = TOML[:at] + insert + TOML[at + cut :]
    rig = only_mocaplab_errors(rig_from_toml, text)
    if rig is not None:
        assert all(c.fx > 0 and c.fy > 0 and all(map(math.isfinite, c.dist)) for c in rig)


def valid_npz() -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, xyz=np.arange(30.0).reshape(10, 3), key=np.array("abc"))
    return buf.getvalue()


@FEW
@given(
    st.binary(max_size=400)
    | st.builds(lambda n, b: valid_npz()[:n] + b, st.integers(0, 600), st.binary(max_size=20))
)
def test_random_bytes_as_result_files(tmp_path_factory, data):
    root = tmp_path_factory.mktemp("res")
    (root / "results" / "surface").mkdir(parents=True)
    (root / "results" / "surface" / "frame000000.npz").write_bytes(data)
    only_mocaplab_errors(Dataset(root).load_result, "surface", "frame000000")
