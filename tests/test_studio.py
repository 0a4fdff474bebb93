"""The synthetic studio: its images agree with its ground truth."""

import json

import numpy as np
import pytest

from data_synth import StudioTruth, load_config, preset, synthesize
from data_synth.truth import ViewKey
from mocaplab.dataset import read_rig
from mocaplab.errors import ConfigError
from mocaplab.images import ncc, sample_patches


def test_dataset_layout_and_truth(small_dataset):
    m = small_dataset.load_meta()
    assert m.cameras == ("left", "center", "right") and m.interlaced
    frames = small_dataset.load_frames()
    assert frames.shape == (m.frame_count, 3, 288, 384) and frames.dtype == np.uint8
    tr = StudioTruth.load(small_dataset)
    assert tr.states.shape == (m.frame_count, 2, 36)
    assert np.allclose(tr.times[:, 1] - tr.times[:, 0], 0.02)
    assert tr.joints.shape == (m.frame_count, 2, 36, 3)
    assert len(tr.part_names) >= 15
    mesh = small_dataset.load_arrays("truth/mesh")
    assert mesh["posed_vertices"].shape == (m.frame_count, len(mesh["rest_vertices"]), 3)
    assert read_rig(small_dataset.root / "truth" / "rig.json").names == list(m.cameras)
    # the posed mesh is the mesh the truth poses
    assert np.allclose(mesh["posed_vertices"][1], tr.posed_vertices(1, 0), atol=1e-6)


def test_same_seed_same_bytes_other_seed_other_images(small_dataset, tmp_path):
    cfg = preset("small").with_overrides({"motion": {"frames": 2}, "bar": {"positions": 60}})
    a = synthesize(tmp_path / "a", cfg, progress=False)
    b = synthesize(tmp_path / "b", cfg, progress=False)
    c = synthesize(tmp_path / "c", cfg.with_overrides({"seed": 1}), progress=False)
    for rel in ("frames/center/000001.png", "calibration/left/000007.png",
                "truth/maps/right/000001.npz"):
        assert (a.root / rel).read_bytes() == (b.root / rel).read_bytes()
    fa, fc = a.load_frames("center"), c.load_frames("center")
    assert np.mean(fa != fc) > 0.2


def test_true_correspondences_correlate(small_progressive):
    """At the true position in another camera the texture looks the same (progressive frames)."""
    tr = StudioTruth.load(small_progressive)
    imgs = small_progressive.load_frames()
    rng = np.random.default_rng(3)
    src = ViewKey("center", 0)
    ys, xs = np.nonzero(tr.body_mask(src))
    pick = rng.choice(len(xs), 1500, replace=False)
    xy = np.stack([xs[pick], ys[pick]], 1) + rng.uniform(-0.5, 0.5, (1500, 2))
    a_all = sample_patches(imgs[0, 1], xy, 5)
    for c, name in ((0, "left"), (2, "right")):
        co = tr.correspond(src, xy, ViewKey(name, 0))
        v = co.visible
        assert 0.75 < v.mean() < 0.999  # some points are hidden from the side cameras
        good = np.nanmedian(ncc(a_all[v], sample_patches(imgs[0, c], co.xy[v], 5)))
        wrong = np.nanmedian(ncc(a_all[v], sample_patches(imgs[0, c], co.xy[v] + [3.0, 0], 5)))
        assert good > 0.9
        assert wrong < 0.6  # the test would notice a wrong correspondence


def test_correspondences_are_consistent_across_frames_and_fields(small_dataset):
    tr = StudioTruth.load(small_dataset)
    src = ViewKey("center", 1, 0)
    ys, xs = np.nonzero(tr.body_mask(src))
    xy = np.stack([xs[::7], ys[::7]], 1).astype(float) + 0.3
    for dst in (ViewKey("left", 2, 0), ViewKey("center", 1, 1), ViewKey("right", 0, 1)):
        co = tr.correspond(src, xy, dst)
        v = co.visible
        assert v.mean() > 0.5
        back = tr.correspond(dst, co.xy[v], src)
        err = np.linalg.norm(back.xy[back.visible] - xy[v][back.visible], axis=1)
        assert np.percentile(err, 99) < 1e-3
    # the next field was exposed 20 ms later: the body moved by several pixels
    co = tr.correspond(src, xy, ViewKey("center", 1, 1))
    shift = np.median(np.abs(co.xy[co.visible, 0] - xy[co.visible, 0]))
    assert 2.0 < shift < 8.0


def test_pixels_without_body_have_no_correspondence(small_dataset):
    tr = StudioTruth.load(small_dataset)
    co = tr.correspond(ViewKey("center", 0, 0), [[2.0, 2.0]], ViewKey("left", 0, 0))
    assert not co.visible[0] and np.isnan(co.xy[0]).all()


def test_interlacing_is_real(small_dataset, tmp_path):
    def row_pairs(ds):
        tr = StudioTruth.load(ds)
        img = ds.load_frames("center")[1].astype(float)
        body = tr.maps("center", 1)["tri"] >= 0
        h = img.shape[0] // 2 * 2
        d = np.abs(img[0:h:2] - img[1:h:2])
        both_bg = ~body[0:h:2] & ~body[1:h:2]
        xor = body[0:h:2] ^ body[1:h:2]
        return d, both_bg, xor, body

    d, bg, xor, body = row_pairs(small_dataset)
    assert 1.0 < d[bg].mean() < 5.0  # static background: sensor noise only
    assert d[xor].mean() > 15.0  # moving edges: the saw pattern
    prog = synthesize(tmp_path / "p", preset("small").with_overrides(
        {"render": {"interlaced": False}, "motion": {"frames": 2}}), progress=False)
    _, _, xor_p, body_p = row_pairs(prog)
    assert xor.sum() / body.sum() > 3 * xor_p.sum() / body_p.sum()


def test_bar_targets_are_where_the_truth_says(small_dataset):
    bar = small_dataset.load_arrays("truth/bar")
    imgs = small_dataset.load_frames(kind="calibration")
    P = imgs.shape[0]
    errs, dark = [], []
    for c in range(3):
        for p in range(P):
            for k in range(2):
                x, y = bar["projections"][c, p, k]
                if bar["state"][c, p, k] == 3:
                    continue
                xi, yi = int(round(x)), int(round(y))
                win = imgs[p, c, yi - 5:yi + 6, xi - 5:xi + 6].astype(float)
                if bar["state"][c, p, k] == 1:
                    dark.append(win.max())
                elif bar["state"][c, p, k] == 0:
                    w = np.clip(win - 60, 0, None)
                    yy, xx = np.mgrid[-5:6, -5:6]
                    errs.append(np.hypot((w * xx).sum() / w.sum() + xi - x,
                                         (w * yy).sum() / w.sum() + yi - y))
    assert np.median(errs) < 0.1
    assert len(dark) > 0 and np.max(dark) < 100  # occluded targets are not drawn
    assert len(bar["strays"]) > 3
    assert (bar["state"] == 2).sum() > 0


def test_config_file_overrides(tmp_path):
    p = tmp_path / "studio.toml"
    p.write_text('seed = 4\n[cameras]\ncount = 4\nbaseline = 0.5\n[subject]\nheight = 1.6\n'
                 '[render]\nbackground = "textured"\n')
    cfg = load_config(p, preset("small"))
    assert cfg.seed == 4 and cfg.cameras.count == 4 and cfg.subject.height == 1.6
    assert cfg.render.background == "textured" and cfg.motion.frames == 4
    assert cfg.digest() != preset("small").digest()
    p.write_text("[cameras]\nlens = 3\n")
    with pytest.raises(ConfigError, match=r"studio.toml: \[cameras\]: unknown key 'lens'"):
        load_config(p)
    p.write_text('[motion]\nframes = "many"\n')
    with pytest.raises(ConfigError, match=r"\[motion\].frames: expected a value like 30"):
        load_config(p)


def test_other_studios_render(tmp_path):
    cfg = preset("small").with_overrides({
        "motion": {"frames": 1, "heading_deg": 30.0}, "cameras": {"count": 4, "baseline": 0.5},
        "render": {"background": "textured"}, "subject": {"height": 1.6, "girth": 1.1},
        "bar": {"positions": 60}})
    ds = synthesize(tmp_path / "x", cfg, progress=False)
    m = ds.load_meta()
    assert m.cameras == ("cam0", "cam1", "cam2", "cam3")
    img = ds.load_frames("cam1")[0]
    tr = StudioTruth.load(ds)
    body = tr.maps("cam1", 0)["tri"] >= 0
    assert body.mean() > 0.03
    assert img[~body].std() > 8  # the textured wall and floor
    info = json.loads((ds.root / "truth" / "studio.json").read_text())
    assert info["config"]["subject"]["height"] == 1.6


def test_contour_distance_sees_the_silhouette_and_the_arm_over_the_torso(small_dataset):
    from scipy import ndimage

    tr = StudioTruth.load(small_dataset)
    view = ViewKey("center", 0, 0)
    body = tr.body_mask(view)
    d = tr.contour_distance(view)
    assert d.shape == body.shape and np.all(d[~body] == 0)
    silhouette = ndimage.distance_transform_edt(body)
    assert np.mean(d[silhouette == 1] == 1) > 0.9  # the rim of the body, a pixel from outside
    # an occluding contour inside the body: some pixels far from the silhouette are near one
    inner = (silhouette > 6) & (d <= 2)
    assert inner.sum() > 20
    # the studio walks sideways past the cameras, so arm and torso overlap there
    part = np.array(tr.part_names)[tr.vertex_part[tr.faces[np.maximum(
        tr.maps("center", 0)["tri"][0::2], 0), 0]]]
    assert np.isin(part[inner], ["upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r", "hand_l",
                                 "hand_r", "chest", "abdomen", "pelvis", "thigh_l", "thigh_r",
                                 "shank_l", "shank_r"]).mean() > 0.9


def test_notebooks_work_on_a_copy_of_the_cached_dataset(small_dataset, monkeypatch, tmp_path):
    from data_synth import notebook_dataset

    monkeypatch.delenv("MOCAPLAB_DATASET", raising=False)
    ds = notebook_dataset(quick=True)
    assert ds.root != small_dataset.root and ds.load_meta() == small_dataset.load_meta()
    ds.save_json("results/reports/probe.json", {"written": True})
    assert not (small_dataset.root / "results" / "reports" / "probe.json").exists()
    assert notebook_dataset(quick=True).root == ds.root  # copied once, then reused
    monkeypatch.setenv("MOCAPLAB_DATASET", str(tmp_path / "mine"))
    assert notebook_dataset().root == tmp_path / "mine"


# -- the photographic studio ---------------------------------------------------------------

_CLOTH_PARTS = ("pelvis", "abdomen", "chest", "upper_arm_l", "upper_arm_r", "thigh_l", "thigh_r",
                "shank_l", "shank_r")


def _small_photo_config():
    return preset("small").with_overrides({
        "name": "walk-small-photo", "motion": {"frames": 2},
        "subject": {"cloth_texture": "photo", "skin_texture": "photo"},
        "render": {"background": "photo"}})


@pytest.fixture(scope="module")
def small_photo():
    """The small preset with photographic clothing, skin and backdrop, two frames."""
    from data_synth import cached_dataset

    return cached_dataset(_small_photo_config())


def _local_std(img, size=5):
    from scipy import ndimage

    img = img.astype(np.float64)
    m = ndimage.uniform_filter(img, size)
    return np.sqrt(np.maximum(ndimage.uniform_filter(img**2, size) - m**2, 0.0))


def test_bad_config_values_are_errors_naming_the_key_and_the_allowed_values(tmp_path):
    p = tmp_path / "studio.toml"
    p.write_text('[render]\nbackground = "blue"\n')
    with pytest.raises(ConfigError, match=r"studio.toml: \[render\].background: expected one of "
                                          r"\['plain', 'textured', 'photo'\], got 'blue'"):
        load_config(p)
    p.write_text('[subject]\ncloth_texture = "denim"\n')
    with pytest.raises(ConfigError, match=r"\[subject\].cloth_texture: expected one of "
                                          r"\['procedural', 'photo'\]"):
        load_config(p)
    for key, value in (("panels", -1), ("panels", 17), ("photo_texel_mm", 0.0)):
        with pytest.raises(ConfigError, match=rf"\[render\].{key}: expected a value in"):
            preset("small").with_overrides({"render": {key: value}})
    assert preset("small").with_overrides({"render": {"panels": 16}}).render.panels == 16
    # a config built directly is checked before anything is written
    import dataclasses

    cfg = preset("small")
    bad = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, background="blue"))
    with pytest.raises(ConfigError, match=r"\[render\].background: expected one of"):
        synthesize(tmp_path / "bad", bad, progress=False)
    assert not (tmp_path / "bad").exists()


def test_photo_preset_is_the_default_walk_with_photographs():
    a, b = preset("default"), preset("photo")
    assert (a.motion, a.cameras, a.bar) == (b.motion, b.cameras, b.bar)
    assert (b.subject.cloth_texture, b.subject.skin_texture, b.render.background) == (
        "photo", "photo", "photo")
    assert (a.subject.cloth_texture, a.subject.skin_texture, a.render.background) == (
        "procedural", "procedural", "plain")
    # the photographic keys at their defaults leave the cache keys of older configs alone
    assert (a.digest(), preset("small").digest()) == ("acfb1c43845a", "b629683e2866")
    assert a.with_overrides({"render": {"panels": 3}}).digest() != a.digest()


def test_default_studio_renders_as_before(small_dataset):
    """The small preset's images and texture, bit for bit, as rendered before the photographic
    options existed (a hash of the decoded pixels and of the albedo atlas)."""
    import hashlib

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(small_dataset.load_frames()).tobytes())
    h.update(small_dataset.load_arrays("truth/texture")["atlas"].tobytes())
    assert h.hexdigest()[:16] == "72bfa0605752f2b6"


def test_photo_studio_is_textured_where_the_truth_says(small_photo, small_dataset):
    from scipy import ndimage

    tr = StudioTruth.load(small_photo)
    img = small_photo.load_frames("center")[1]
    maps = tr.maps("center", 1)
    body = maps["tri"] >= 0
    part = np.array(tr.part_names)[tr.vertex_part[tr.faces[np.maximum(maps["tri"], 0), 0]]]
    interior = tr.contour_distance(ViewKey("center", 1)) > 3
    cloth = body & interior & np.isin(part, _CLOTH_PARTS)
    s = _local_std(img)
    assert cloth.sum() > 500
    assert 8.0 < np.median(s[cloth]) < 40.0  # sensor noise alone is 2 grey levels
    # the clothing is not the procedural texture
    plain = StudioTruth.load(small_dataset)
    assert not np.allclose(tr.dataset.load_arrays("truth/texture")["atlas"][:1000],
                           plain.dataset.load_arrays("truth/texture")["atlas"][:1000])
    # the backdrop: textured wall and floor, away from the body and from plane boundaries
    index = maps["backdrop"]
    assert np.all(index[body] == -1) and np.all(index[~body] >= 0)
    far = ndimage.distance_transform_edt(~body) > 5
    for k in (0, 1):
        inside = far & ndimage.binary_erosion(index == k, iterations=3)
        assert inside.sum() > 2000
        assert 5.0 < np.median(s[inside]) < 40.0
    # the plain studio's background is sensor noise only
    bg_plain = ~(plain.maps("center", 1)["tri"] >= 0)
    assert np.median(_local_std(small_dataset.load_frames("center")[1])[bg_plain]) < 3.0


def test_photo_backdrop_has_depth_and_its_depth_is_the_geometry(small_photo):
    tr = StudioTruth.load(small_photo)
    cam = tr.rig[tr.camera_index("center")]
    maps = tr.maps("center", 0)
    index, depth = maps["backdrop"], maps["depth"]
    assert np.all(np.isfinite(depth))  # every pixel sees the body or the backdrop

    def world(sel):
        ys, xs = np.nonzero(sel)
        xn = cam.pixel_to_normalized(np.stack([xs, ys], 1).astype(np.float64))
        z = depth[ys, xs].astype(np.float64)
        return np.concatenate([xn * z[:, None], z[:, None]], 1) @ cam.R + cam.centre

    # the wall 2.5 m behind the walking line (y = 2.5 for heading 0), the floor at z = 0
    assert np.abs(world(index == 0)[:, 1] - 2.5).max() < 1e-3
    assert np.abs(world(index == 1)[:, 2]).max() < 1e-3
    # panels at other depths: between the walking line and the wall
    panels = [k for k in np.unique(index) if k >= 2 and (index == k).sum() > 300]
    assert len(panels) >= 2
    wall_z = np.median(depth[index == 0])
    for k in panels:
        y = world(index == k)[:, 1]
        assert 0.5 < np.median(y) < 2.2
        assert np.median(depth[index == k]) < wall_z - 0.3
    levels = np.round([np.median(depth[index == k]) for k in panels], 1)
    assert len(set(levels)) >= 2  # several depths, not one plane
    # depth edges in the backdrop: neighbouring backdrop pixels more than 0.3 m apart
    bd = np.where(index >= 0, depth, np.nan)
    with np.errstate(invalid="ignore"):
        assert np.sum(np.abs(np.diff(bd, axis=1)) > 0.3) > 100


def test_photo_studio_same_seed_same_bytes_other_seed_other_backdrop(small_photo, tmp_path):
    cfg = _small_photo_config()
    again = synthesize(tmp_path / "a", cfg, progress=False)
    for rel in ("frames/center/000001.png", "truth/maps/right/000001.npz", "truth/texture.npz"):
        assert (again.root / rel).read_bytes() == (small_photo.root / rel).read_bytes()
    other = synthesize(tmp_path / "b", cfg.with_overrides({"seed": 1, "motion": {"frames": 1}}),
                       progress=False)
    a = StudioTruth.load(small_photo).maps("center", 0)["backdrop"]
    b = StudioTruth.load(other).maps("center", 0)["backdrop"]
    both = (a >= 0) & (b >= 0)
    assert np.mean(a[both] != b[both]) > 0.05  # other panels in other places


def test_command_line_offers_every_preset():
    from data_synth import PRESETS
    from mocaplab.cli import build_parser

    for name in PRESETS:
        assert build_parser().parse_args(["synth", "out", "--preset", name]).preset == name
    assert set(PRESETS) == {"default", "small", "photo"}


def test_the_proportions_variant_config_loads_and_changes_the_subject():
    """The bench's other subject (``data_synth/configs/proportions.toml``, quoted in the
    README) is a valid config whose bones differ from the default adult's."""
    from pathlib import Path

    from data_synth.config import StudioConfig, load_config

    path = Path(__file__).parents[1] / "data_synth" / "configs" / "proportions.toml"
    cfg = load_config(path)
    base = StudioConfig()
    assert cfg.name == "walk-proportions"
    assert cfg.subject.height < base.subject.height
    assert cfg.subject.leg_length > 1.0 > cfg.subject.arm_length
    assert cfg.motion == base.motion and cfg.cameras == base.cameras   # the same walk and rig
