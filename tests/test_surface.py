from dataclasses import replace

import cv2
import numpy as np
import pytest

from data_synth import StudioTruth
from data_synth.truth import ViewKey
from mocaplab.evaluate import point_triangle_distance
from mocaplab.lsm import match
from mocaplab.surface import (
    Cloud,
    SurfaceConfig,
    auto_seeds,
    depth_segments,
    farthest_points,
    half_size_config,
    measure,
    voronoi_regions,
)
from mocaplab.testing import occlusion_pair


def _farthest_reference(xy, k, rng):
    """Farthest-point sampling with a full distance array per choice: the slow reference."""
    g = np.random.default_rng(rng)
    chosen = [int(g.integers(len(xy)))]
    dist = np.sum((xy - xy[chosen[0]]) ** 2, axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.sum((xy - xy[chosen[-1]]) ** 2, axis=1))
    return np.array(chosen)


@pytest.mark.parametrize("dim", [2, 3])
def test_farthest_points_match_the_reference_and_spread_out(dim):
    rng = np.random.default_rng(dim)
    xy = rng.normal(size=(3000, dim))
    pick = farthest_points(xy, 200, 7)
    assert np.array_equal(pick, _farthest_reference(xy, 200, 7))
    assert len(np.unique(pick)) == 200
    # spread: the chosen points are farther apart than 200 random ones
    def closest(p):
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        return np.min(d + np.eye(len(p)) * 1e9, axis=1).mean()
    assert closest(xy[pick]) > 1.5 * closest(xy[rng.choice(3000, 200, replace=False)])
    grid = np.round(rng.uniform(0, 20, (2000, dim)))            # ties: the first of equals
    assert np.array_equal(farthest_points(grid, 150, 1), _farthest_reference(grid, 150, 1))
    assert np.array_equal(farthest_points(xy[:50], 80, 0), np.arange(50))


def test_point_mesh_distance_passes_nan_through():
    from mocaplab.evaluate import point_mesh_distance

    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    d = point_mesh_distance([[0.2, 0.2, 0.5], [np.nan, 0, 0]], V, [[0, 1, 2]])
    assert d[0] == pytest.approx(0.5) and np.isnan(d[1])


def test_point_triangle_distance_against_sampling(rng):
    tri = rng.normal(size=(50, 3, 3))
    p = rng.normal(size=(50, 3)) * 2
    d = point_triangle_distance(p, tri)
    # slow reference: dense barycentric sampling of each triangle
    u, v = np.meshgrid(np.linspace(0, 1, 301), np.linspace(0, 1, 301))
    keep = u + v <= 1
    u, v = u[keep], v[keep]
    for i in range(50):
        a, b, c = tri[i]
        pts = a + np.outer(u, b - a) + np.outer(v, c - a)
        ref = np.min(np.linalg.norm(pts - p[i], axis=1))
        # sampling can only overestimate, by less than its spacing
        assert d[i] <= ref + 1e-12
        assert ref - d[i] < 0.01 * np.linalg.norm(tri[i, 1] - tri[i, 0]) + 0.01


def test_distance_to_the_posed_mesh(small_dataset, rng):
    tr = StudioTruth.load(small_dataset)
    V = tr.posed_vertices(1, 0)
    tri = V[tr.faces]
    on = tri[:300].mean(axis=1)  # centroids lie on the surface
    assert np.max(tr.distance_to_mesh(on, 1, 0)) < 1e-9
    n = np.cross(tri[:300, 1] - tri[:300, 0], tri[:300, 2] - tri[:300, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    off = on + 0.002 * n
    d = tr.distance_to_mesh(off, 1, 0)
    assert np.all(d <= 0.002 + 1e-9) and np.median(d) > 0.0015


def test_voronoi_regions_are_nearest_seed(rng):
    seeds = rng.uniform([0, 0], [44, 29], (7, 2))
    lab = voronoi_regions((30, 45), seeds)
    y, x = np.mgrid[0:30, 0:45]
    s = np.rint(seeds)
    d = (x[..., None] - s[:, 0]) ** 2 + (y[..., None] - s[:, 1]) ** 2
    ref = np.argmin(d, axis=-1)
    assert np.mean(lab == ref) > 0.97  # ties may go either way
    mask = x < 20
    assert (voronoi_regions((30, 45), seeds, mask)[~mask] == -1).all()


@pytest.fixture(scope="module")
def small_cloud(small_dataset):
    tr = StudioTruth.load(small_dataset)
    fields = small_dataset.load_field()[0]
    rig = tr.rig.field(0)
    mask = tr.body_mask(ViewKey("center", 0, 0))
    # half-size images: a 9x9 patch covers what 13x13 does at full size, roughly
    # and the depth noise is larger: the consistency filter gets a wider band; nearly
    # every patch reaches a silhouette there, and the occlusion pass (made for full-size
    # fields) would leave too few pixels in them
    cfg = half_size_config(n_seeds=12)
    seeds = auto_seeds(list(fields), rig, mask, config=cfg)
    return tr, mask, seeds, measure(list(fields), rig, mask=mask, seeds=seeds, config=cfg)


def test_automatic_seeds_are_true_matches(small_cloud):
    tr, _, seeds, _ = small_cloud
    assert len(seeds) >= 8 and seeds.template == 1
    for c, name in ((0, "left"), (2, "right")):
        co = tr.correspond(ViewKey("center", 0, 0), seeds.template_xy, ViewKey(name, 0, 0))
        err = np.linalg.norm(seeds.xy[c] - co.xy, axis=1)[co.visible]
        assert np.median(err) < 0.5


def test_dense_surface_of_the_small_studio(small_cloud):
    tr, mask, _, cloud = small_cloud
    assert len(cloud) > 0.7 * mask.sum()
    assert (cloud.n_views == 3).mean() > 0.6
    d = tr.distance_to_mesh(cloud.xyz, 0, 0)
    trip = cloud.n_views == 3
    assert 0.5e-3 < np.median(d[trip]) < 8e-3  # half-size images: a few millimetres
    assert np.mean(d[trip] > 0.03) < 0.05
    again = Cloud.from_arrays(cloud.to_arrays())
    assert np.array_equal(again.xyz, cloud.xyz)


def test_surface_stage_resumes(small_dataset, tmp_path):
    import shutil

    from mocaplab.dataset import Dataset
    from mocaplab.stages import (
        CalibrationStageConfig,
        SurfaceStageConfig,
        run_calibration,
        run_surface,
    )

    # a copy: the stage writes results and exports into the dataset
    shutil.copytree(small_dataset.root, tmp_path / "small")
    small_dataset = Dataset(tmp_path / "small")
    run_calibration(small_dataset, CalibrationStageConfig())
    cfg = SurfaceStageConfig(frames=(0, 1), matching=half_size_config(n_seeds=12, occlusion_pass=True))
    rep = run_surface(small_dataset, replace(cfg, force=True))
    assert [f["frame"] for f in rep["frames"]] == [0, 1]
    assert all(f["points"] > 1000 and not f.get("cached") for f in rep["frames"])
    # what each acceptance test removed, per frame
    assert all(set(f["rejected"]) >= {"ncc", "occlusion", "consistency", "depth_jump"}
               and f["rejected"]["ncc"] > 0 for f in rep["frames"])
    ply = small_dataset.root / "exports" / "surface" / "frame000001.ply"
    assert ply.stat().st_size > 1000 * 20  # every point with its quality, for point-cloud tools
    ply.unlink()
    again = run_surface(small_dataset, cfg)
    assert all(f.get("cached") for f in again["frames"])
    assert ply.exists()  # a cached frame writes its missing export again
    cloud = Cloud.from_arrays(small_dataset.load_result("surface", "frame000001"))
    assert len(cloud) == again["frames"][1]["points"]
    # the calibrated rig's world frame is the center camera's: z is the depth, 3.5 m away
    assert np.all(np.isfinite(cloud.xyz)) and 3.0 < np.median(cloud.xyz[:, 2]) < 4.2
    assert again["frames"][1]["seeds"] == rep["frames"][1]["seeds"]  # the whole entry is kept

    # a cache that cannot lie: a truncated result, a result copied over another frame's, or a
    # changed image is measured again
    results = small_dataset.root / "results" / "surface"
    data = (results / "frame000000.npz").read_bytes()
    (results / "frame000000.npz").write_bytes(data[: len(data) // 2])
    with pytest.warns(UserWarning, match="frame000000.npz: not a readable .npz file"):
        third = run_surface(small_dataset, cfg)
    assert not third["frames"][0].get("cached") and third["frames"][1].get("cached")
    shutil.copy(results / "frame000001.npz", results / "frame000000.npz")
    fourth = run_surface(small_dataset, cfg)
    assert not fourth["frames"][0].get("cached")
    n0 = rep["frames"][0]["points"]
    assert abs(fourth["frames"][0]["points"] - n0) <= 0.01 * n0
    img = small_dataset.root / "frames" / "center" / "000001.png"
    cv2.imwrite(str(img), 255 - cv2.imread(str(img), cv2.IMREAD_GRAYSCALE))
    fifth = run_surface(small_dataset, cfg)
    assert fifth["frames"][0].get("cached") and not fifth["frames"][1].get("cached")


def test_depth_segments_split_at_occluding_contours():
    x = np.mgrid[0:40, 0:60][1].astype(float)
    z = 3.0 + 0.004 * x              # a slanted surface: small steps, one surface
    z[10:30, 20:35] = 2.7            # an arm in front of it: a 30 cm step
    z[:, 50:] = np.nan               # nothing measured
    lab = depth_segments(z, 0.03)
    assert set(np.unique(lab)) == {-1, 0, 1}
    assert np.all(lab[:, 50:] == -1)
    assert len(np.unique(lab[10:30, 20:35])) == 1 and lab[20, 25] != lab[5, 5]
    assert len(np.unique(lab[np.isfinite(z) & (lab != lab[20, 25])])) == 1
    # thin things in front are surfaces of their own, down to a single point
    z = np.full((12, 12), 3.0)
    z[4, 4] = 2.5
    z[:, 8] = 2.5
    z[:, 10:12] = 2.5
    lab = depth_segments(z, 0.03)
    assert lab[4, 4] != lab[0, 0] and lab[4, 4] not in lab[:, 8]
    assert len(np.unique(lab[:, 8])) == 1 and lab[0, 8] != lab[0, 0]
    assert len(np.unique(lab[:, 10:12])) == 1 and lab[0, 10] not in (lab[0, 0], lab[0, 8])
    # a per-point threshold: a steep but continuous surface stays in one piece
    steep = 3.0 + 0.05 * x
    assert len(np.unique(depth_segments(steep, 0.03))) > 1
    assert len(np.unique(depth_segments(steep, np.full(steep.shape, 0.06)))) == 1


def test_own_surface_pixels_remove_the_occlusion_bias(rng):
    """Next to an occluding contour a whole patch is pulled; its own surface's pixels are not."""
    T, S, labels = occlusion_pair(rng)
    ys = np.arange(20, 100, 4.0)
    near = np.concatenate([np.stack([np.full_like(ys, x), ys], 1) for x in (55.0, 57.0)])
    true = near + [2.0, 0.0]             # background points, disparity 2
    start = near + [2.0, 0.0] + rng.normal(0, 0.3, near.shape)
    whole = match(T, S, near, start)
    own = match(T, S, near, start, template_mask=labels == 0)
    err_whole = np.linalg.norm(whole.xy - true, axis=1)
    err_own = np.linalg.norm(own.xy - true, axis=1)
    assert np.median(err_whole[whole.success]) > 0.2   # the strip's parallax drags the patch
    assert own.success.mean() > 0.9 and np.median(err_own[own.success]) < 0.05


def test_search_cameras_are_the_nearest_in_viewing_direction():
    from data_synth.cameras import studio_rig
    from data_synth.config import CameraConfig
    from mocaplab.errors import ConfigError
    from mocaplab.surface import search_cameras

    rig, _, _ = studio_rig(CameraConfig(count=5, baseline=0.8), np.random.default_rng(0))
    assert search_cameras(rig, 2) == [1, 3]
    assert search_cameras(rig, 0) == [1, 2]                      # from the end of the line
    assert search_cameras(rig, 2, config=SurfaceConfig(n_search=3)) in ([0, 1, 3], [1, 3, 4])
    assert search_cameras(rig, 2, config=SurfaceConfig(search_cameras=(4, 0))) == [0, 4]
    assert search_cameras(None, 1, n_cameras=3) == [0, 2]        # no rig: every other camera
    with pytest.raises(ConfigError, match="search_cameras"):
        search_cameras(rig, 2, config=SurfaceConfig(search_cameras=(2,)))
    with pytest.raises(ConfigError, match="n_search"):
        search_cameras(rig, 2, config=SurfaceConfig(n_search=0))
    with pytest.raises(ConfigError, match="n_cameras"):
        search_cameras(None, 1)


@pytest.fixture(scope="module")
def four_cameras():
    from data_synth import cached_dataset, preset

    cfg = preset("small").with_overrides({
        "name": "walk-small-four", "motion": {"frames": 1}, "bar": {"positions": 60},
        "cameras": {"count": 4, "baseline": 0.55}})
    return cached_dataset(cfg)


def test_four_cameras_match_the_template_against_its_neighbours(four_cameras):
    tr = StudioTruth.load(four_cameras)
    fields = list(four_cameras.load_field()[0])
    rig = tr.rig.field(0)
    names = tr.meta.cameras
    mask = tr.body_mask(ViewKey(names[2], 0, 0))
    cfg = half_size_config(n_seeds=12)
    cloud = measure(fields, rig, mask=mask, config=cfg)  # template: camera 4 // 2 = 2
    assert len(cloud) > 0.5 * mask.sum()
    assert np.isnan(cloud.xy[0]).all()                    # the farthest camera is not searched
    assert np.isfinite(cloud.xy[[1, 3]]).any(axis=2).mean() > 0.7
    assert np.all(cloud.n_views <= 3) and (cloud.n_views == 3).mean() > 0.5
    d = tr.distance_to_mesh(cloud.xyz, 0, 0)
    assert 0.5e-3 < np.median(d[cloud.n_views == 3]) < 8e-3


@pytest.fixture(scope="module")
def default_field():
    """Frame 0 of the default studio (full-size interlaced fields), its mask and seeds."""
    from data_synth import cached_dataset

    ds = cached_dataset("default")
    tr = StudioTruth.load(ds)
    seq = ds.load_field()
    rig = tr.rig.field(tr.meta.parity)
    fields = list(seq[0])
    from mocaplab.images import foreground_mask

    mask = foreground_mask(seq[:, 1], 0)
    seeds = auto_seeds(fields, rig, mask)
    return tr, fields, rig, mask, seeds


def test_occlusion_pass_removes_outliers_at_contours(default_field):
    tr, fields, rig, mask, seeds = default_field
    view = ViewKey(tr.meta.cameras[1], 0, tr.meta.parity)
    near = tr.contour_distance(view) <= SurfaceConfig().lsm.patch // 2
    out = {}
    for on in (False, True):
        cloud = measure(fields, rig, mask=mask, seeds=seeds,
                        config=SurfaceConfig(occlusion_pass=on))
        d = tr.distance_to_mesh(cloud.xyz, 0, tr.meta.parity)
        p = np.rint(cloud.xy[1]).astype(int)
        out[on] = dict(n=len(cloud), bad=np.mean(d > 0.01), rms=np.sqrt(np.mean(d**2)),
                       edge=near[p[:, 1], p[:, 0]], d=d, ncc=cloud.ncc)
    off, on = out[False], out[True]
    assert off["bad"] > 0.025                      # the contours really do spoil points
    assert on["bad"] < 0.75 * off["bad"] and on["rms"] < 0.85 * off["rms"]
    assert on["n"] > 0.97 * off["n"]               # at about the same number of points
    # nearly all that is left lies at contours; away from them the surface is accurate
    assert np.mean(on["d"][~on["edge"]] > 0.01) < 0.003
    assert 0.5e-3 < np.sqrt(np.mean(on["d"][~on["edge"]] ** 2)) < 1.8e-3
    # rematched points report the NCC of their new match (over their own surface)
    assert np.all(on["ncc"] >= SurfaceConfig().occlusion_min_ncc)
    assert np.any(on["ncc"] < SurfaceConfig().min_ncc)


def test_seeds_hold_every_camera_and_the_template():
    from mocaplab.errors import ConfigError, ShapeError
    from mocaplab.surface import Seeds

    xy = np.arange(3 * 4 * 2, dtype=float).reshape(3, 4, 2)
    xy[0, 1] = np.nan                                    # not matched in camera 0
    s = Seeds(xy)
    assert s.template == 1 and len(s) == 4 and s.n_cameras == 3
    assert np.array_equal(s.template_xy, xy[1])
    part = s.take([0, 2])
    assert part.template == 1 and np.array_equal(part.xy, xy[:, [0, 2]])
    assert Seeds(xy, template=0 + 2).template == 2
    assert Seeds.empty(4).template == 2 and Seeds.empty(4).xy.shape == (4, 0, 2)
    with pytest.raises(ShapeError, match="xy"):
        Seeds(xy[1])                                     # (K, 2): not every camera
    with pytest.raises(ConfigError, match="template"):
        Seeds(xy, template=3)
    with pytest.raises(ShapeError, match="template positions"):
        Seeds(xy, template=0)                            # the template row must be finite


def test_public_entries_check_their_arrays():
    from data_synth.cameras import studio_rig
    from data_synth.config import CameraConfig
    from mocaplab.errors import ConfigError, ShapeError
    from mocaplab.surface import Seeds, grow, refine_seeds

    rig, _, _ = studio_rig(CameraConfig(count=3), np.random.default_rng(0))
    images = np.zeros((3, 40, 60), np.uint8)
    with pytest.raises(ShapeError, match="images"):
        measure(images[:2], rig)
    with pytest.raises(ShapeError, match="mask"):
        measure(images, rig, mask=np.ones((40, 61), bool))
    with pytest.raises(ShapeError, match="seeds"):
        measure(images, rig, seeds=Seeds.empty(4))
    with pytest.raises(ConfigError, match="template"):
        measure(images, rig, seeds=Seeds.empty(3), template=0)
    with pytest.raises(ShapeError, match="approx"):
        refine_seeds(images, rig, np.zeros((2, 5, 2)))
    with pytest.raises(ShapeError, match="seeds_xy"):
        voronoi_regions((40, 60), np.zeros((5, 3)))
    with pytest.raises(ShapeError, match="regions"):
        grow(images[1], images[0], np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((40, 59), int))
    with pytest.raises(ShapeError, match="seeds_s"):
        grow(images[1], images[0], np.zeros((2, 2)), np.zeros((1, 2)), np.zeros((40, 60), int))
    with pytest.raises(ShapeError, match="z"):
        depth_segments(np.zeros(5), 0.1)


def test_cloud_warnings_say_why_a_cloud_is_empty(rng):
    from mocaplab.stages import cloud_warnings

    img = rng.integers(0, 255, (40, 50)).astype(np.uint8)
    mask = np.zeros((40, 50), bool)
    mask[10:30, 10:40] = True
    assert cloud_warnings(img, mask, 20, 500) == []
    blank = cloud_warnings(np.zeros((40, 50), np.uint8), np.zeros((40, 50), bool), 0, 0)
    assert [w.split(":")[0].split(" ")[1] for w in blank] == ["template", "foreground", "seeds"]
    nothing = cloud_warnings(img, mask, 0, 0)
    assert len(nothing) == 2 and nothing[1].startswith("nearly empty cloud: 0 points")
    few = cloud_warnings(img, mask, 20, 10)
    assert len(few) == 1 and few[0].startswith("nearly empty cloud: 10 points for 600 grid points")
    assert cloud_warnings(img, mask, 20, 10, grid=4) == []  # 37 grid points: 10 is plenty


def test_surface_stage_says_when_frames_are_blank(small_dataset):
    from data_synth import StudioTruth
    from mocaplab.dataset import MemoryDataset
    from mocaplab.stages import SurfaceStageConfig, run_surface

    twin = MemoryDataset.from_dataset(small_dataset)
    twin.save_rig(StudioTruth.load(small_dataset).rig)
    meta = twin.load_meta()
    for cam in meta.cameras:
        twin.save_frames(cam, np.zeros((meta.frame_count, meta.image_size[1], meta.image_size[0]),
                                       np.uint8))
    rep = run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    assert rep["frames"][0]["points"] == 0
    assert any("blank" in w for w in rep["warnings"]) and any("seeds" in w for w in rep["warnings"])
    again = run_surface(twin, SurfaceStageConfig(frames=(0,), matching=half_size_config()))
    assert again["frames"][0]["cached"] and again["frames"][0]["warnings"] == rep["frames"][0]["warnings"]


# -- acceptance by statistics ---------------------------------------------------------------------
def _planted_matches(rng, n=3000, sigma=0.1):
    """Studio-like triplets of true matches with noise of a known covariance along the
    epipolar lines (as constrained matches have), and the private _Matches holding them."""
    from data_synth.cameras import studio_rig
    from data_synth.config import CameraConfig
    from mocaplab.geometry import epipolar_tangents
    from mocaplab.surface import _Matches

    rig, _, _ = studio_rig(CameraConfig(count=3), np.random.default_rng(0))
    cam = rig[1]
    txy = np.stack([rng.uniform(0.25, 0.75, n) * cam.width, rng.uniform(0.25, 0.75, n) * cam.height], 1)
    d = np.concatenate([cam.pixel_to_normalized(txy), np.ones((n, 1))], 1) @ cam.R
    X = cam.centre + d * (rng.uniform(3.2, 3.8, n) / np.linalg.norm(d, axis=1))[:, None]
    xy = rig.project(X)
    cov = np.zeros((3, n, 2, 2))
    for c in (0, 2):
        lines = epipolar_tangents(rig[1], rig[c], xy[1], xy[c])
        t = np.stack([-lines[:, 1], lines[:, 0]], 1)       # along the line
        xy[c] += t * rng.normal(0, sigma, (n, 1))
        cov[c] = sigma**2 * t[:, :, None] * t[:, None, :]
    m = _Matches(xy, np.ones((2, n)), np.arange(n), np.zeros(n, int), cov, np.ones((2, n)))
    return rig, m


def test_true_matches_pass_the_tests_at_their_significance(rng):
    from mocaplab.surface import _statistical_tests

    rig, m = _planted_matches(rng)
    cfg = SurfaceConfig(significance=0.01, min_image_sigma_px=1e-4)
    out = _statistical_tests(rig, 1, [0, 2], m, cfg)
    assert len(out.matches.ki) == len(m.ki)                 # on their lines: none off
    rate = 1 - out.consistent.mean()
    assert 0.005 < rate < 0.016                             # about 1 %: a chi-square of 1 dof
    assert 0.0005 < 1 - _statistical_tests(rig, 1, [0, 2], m, replace(
        cfg, significance=0.002)).consistent.mean() < 0.005


def test_planted_false_matches_are_rejected_by_their_tests(rng):
    from mocaplab.geometry import epipolar_tangents
    from mocaplab.surface import _statistical_tests

    rig, m = _planted_matches(rng, n=400)
    cfg = SurfaceConfig(significance=1e-5, min_image_sigma_px=0.02)
    xy = m.xy.copy()
    lines = epipolar_tangents(rig[1], rig[0], xy[1], xy[0])
    along = np.stack([-lines[:, 1], lines[:, 0]], 1)
    slid, off = np.arange(0, 100), np.arange(100, 200)
    xy[0, slid] += 2.0 * along[slid]          # a false match on the line: 20 sigma along it
    xy[0, off] += 0.3 * lines[off, :2]        # a match 0.3 px off its epipolar line
    pair = np.arange(200, 300)
    xy[2, pair] = np.nan                      # pairs
    xy[0, pair] += 1.0 * along[pair]          # ... with a false match: untestable
    out = _statistical_tests(rig, 1, [0, 2], m._replace(xy=xy), cfg)
    kept0 = np.isfinite(out.matches.xy[0, :, 0])
    assert not kept0[off].any() and kept0[slid].all()      # off the line: that camera goes
    assert not out.consistent[slid].any()                  # inconsistent triplets go whole
    assert out.consistent[pair].all()                      # constrained pairs: no redundancy
    rest = np.arange(300, 400)
    assert out.consistent[rest].mean() > 0.98 and kept0[rest].all()


def test_a_match_with_an_improper_covariance_is_dropped_not_an_error(rng):
    """The matcher can return a negative variance (an ill-conditioned normal matrix, seen at a
    contour of the default studio's frame 1): that camera's match goes, the rest is tested."""
    from mocaplab.surface import _statistical_tests

    rig, m = _planted_matches(rng, n=50)
    cov = m.cov.copy()
    cov[2, 7] = [[-0.05, -0.001], [-0.001, 0.0004]]
    cov[0, 9] = [[0.01, 0.02], [0.02, 0.01]]  # positive diagonal, negative determinant
    out = _statistical_tests(rig, 1, [0, 2], m._replace(cov=cov),
                             SurfaceConfig(min_image_sigma_px=0.002))
    seen = np.isfinite(out.matches.xy[..., 0])
    assert not seen[2, 7] and not seen[0, 9]
    assert seen[0, 7] and seen[2, 9] and seen[:, :7].all()


def test_measure_reports_what_each_test_removed(small_cloud):
    cloud = small_cloud[3]
    rej = cloud.rejected
    assert list(rej) == ["unreached", "matcher", "ncc", "precision", "epipolar", "consistency",
                         "depth_jump"]
    assert all(isinstance(v, int) and v >= 0 for v in rej.values())
    assert rej["ncc"] > 0 and rej["consistency"] > 0 and rej["epipolar"] == 0  # constrained
    assert Cloud.from_arrays(cloud.to_arrays()).rejected == {}


def test_density_does_not_depend_on_the_scene_size(small_dataset):
    """The same images with a rig twice as large are a scene twice as large: the same cloud,
    scaled, since no setting is a distance (a depth range given in metres loses it)."""
    from mocaplab.camera import Rig

    tr = StudioTruth.load(small_dataset)
    fields = list(small_dataset.load_field()[0])
    rig = tr.rig.field(0)
    big = Rig(tuple(replace(c, tvec=tuple(2.0 * np.array(c.tvec))) for c in rig), rig.meta)
    mask = tr.body_mask(ViewKey("center", 0, 0))
    cfg = half_size_config(n_seeds=12)
    small = measure(fields, rig, mask=mask, config=cfg)
    large = measure(fields, big, mask=mask, config=cfg)
    assert len(small) > 0.6 * mask.sum()
    assert abs(len(large) - len(small)) <= 0.01 * len(small)
    d = tr.distance_to_mesh(large.xyz / 2.0, 0, 0)
    assert 0.5e-3 < np.median(d) < 8e-3
    fixed = measure(fields, big, mask=mask, config=replace(cfg, depth_range=(1.5, 5.0)))
    assert len(fixed) < 0.1 * len(small)                 # the body is 7 m away: no seeds


def test_surface_config_says_what_it_expected():
    from mocaplab.errors import ConfigError

    with pytest.raises(ConfigError, match="significance"):
        SurfaceConfig(significance=0.0)
    with pytest.raises(ConfigError, match="max_jump_px"):
        SurfaceConfig(max_jump_px=-1.0)
    with pytest.raises(ConfigError, match="depth_range"):
        SurfaceConfig(depth_range=(3.0, 1.0))
    assert SurfaceConfig(max_jump_px=None, depth_range=(0.5, 9.0)).depth_range == (0.5, 9.0)


def test_a_window_shifted_onto_its_own_surface_carries_the_match_back(rng):
    """A point at the edge of its surface, matched from a window moved onto the surface and
    carried back through the patch's affine map, lands where the true map puts it."""
    from mocaplab.lsm import prefilter
    from mocaplab.surface import _shifted_match
    from mocaplab.testing import warped_pair

    A = np.array([[1.08, 0.06], [-0.04, 0.95]])
    T, S = warped_pair(rng, A, (3.0, -2.0), size=(120, 160))
    own = np.zeros(T.shape, bool)
    own[:, :80] = True                        # the point's surface ends at x = 79.5
    txy = np.stack([np.full(20, 78.0), np.linspace(30, 90, 20)], 1)
    true = txy @ A.T + [3.0, -2.0]
    start = true + rng.normal(0, 0.3, true.shape)
    cfg = SurfaceConfig(epipolar=False, lsm=replace(SurfaceConfig().lsm, model="affine"))
    r = _shifted_match(prefilter(T), prefilter(S), None, None, txy, start, _whole(own, len(txy)),
                       True, cfg)
    assert r.success.all()
    err = np.linalg.norm(r.xy - true, axis=1)
    assert np.median(err) < 0.02 and err.max() < 0.05
    # the window really moved: the centred one, on the same pixels, is the reference
    centred = match(T, S, txy, start, template_mask=own, config=cfg.lsm)
    assert np.median(np.linalg.norm(centred.xy - true, axis=1)) < 0.02
    assert not np.allclose(r.params[:, [0, 3]], centred.xy, atol=0.5)


def _whole(own, n):
    """Weights of ``n`` points on the one surface ``own`` (H, W) bool, at any depth."""
    from mocaplab.surface import OwnSurface

    return OwnSurface(np.where(own, 0, -1), np.ones(own.shape, bool), np.zeros(own.shape),
                       np.zeros(n, int), np.zeros(n), np.inf)


def test_own_surface_weights_keep_the_surface_near_the_centre_depth():
    from mocaplab.surface import OwnSurface, _pixel_depths

    H, W = 40, 50
    x = np.mgrid[0:H, 0:W][1].astype(float)
    labels = np.where(x < 30, 0, 1)                 # two surfaces, split at x = 30
    labels[:, :3] = -1                              # and nothing measured at the left border
    z = 2.0 + 0.01 * x                              # surface 0 slopes away along x
    zpix = _pixel_depths(z, (H, W), 1)
    assert np.array_equal(zpix, z)
    inside = np.ones((H, W), bool)
    inside[:, 27:30] = False                        # a trimmed border
    centres = np.array([[20.0, 20.0], [28.0, 10.0], [4.0, 38.0]])
    own = OwnSurface(labels, inside, zpix, np.array([0, 0, 0]), z[[20, 10, 38], [20, 28, 4]],
                      np.array([0.035, np.inf, np.inf]))
    w = own.weights(centres, 6)
    assert w.shape == (3, 13, 13) and set(np.unique(w)) <= {0.0, 1.0}
    # point 0: own surface within 3.5 cm of depth = columns 17..23 (0.01 m per column)
    assert np.array_equal(w[0].any(0), np.isin(np.arange(14, 27), np.arange(17, 24)))
    # point 1: the other surface (x >= 30) and the trimmed border weigh 0
    assert np.array_equal(w[1].any(0), np.arange(22, 35) < 27)
    assert w[1, :, :5].all()
    # point 2: unmeasured pixels and rows beyond the image (y > 39) weigh 0
    assert not w[2][:, :5].any() and not w[2][8:].any() and w[2][:8, 5:].all()  # x < 3, y > 39
    untrimmed = own.weights(centres, 6, trimmed=False)
    assert np.array_equal(untrimmed[1].any(0), np.arange(22, 35) < 30)


def test_model_error_explains_the_bias_next_to_an_occluding_contour(rng):
    """Patches that reach across a contour are biased beyond their covariance; the move of
    the centre with a smaller patch, as a model-error term, accounts for it, and is zero for
    most points where the patch sees one surface (a few significant moves at 5 % remain)."""
    from mocaplab.lsm import prefilter
    from mocaplab.surface import _model_error

    T, S, _ = occlusion_pair(rng)
    T = T + rng.normal(0, 1.0, T.shape)
    S = S + rng.normal(0, 1.0, S.shape)
    PT, PS = prefilter(T), prefilter(S)
    ys = np.arange(16, 104, 2.0)
    lsm = SurfaceConfig().lsm
    whole = np.ones(T.shape, bool)
    out = {}
    for name, x in (("contour", (53.0, 55.0, 57.0)), ("interior", (25.0, 30.0, 35.0))):
        txy = np.concatenate([np.stack([np.full_like(ys, v), ys], 1) for v in x])
        true = txy + [2.0, 0.0]
        r = match(PT, PS, txy, true + rng.normal(0, 0.3, txy.shape), config=lsm,
                  prefiltered=True)
        ok = r.success
        me = _model_error(PT, PS, txy, r.xy, r.cov_xy, ok, None, _whole(whole, len(txy)), lsm)
        e2 = np.sum((r.xy - true) ** 2, axis=1)[ok]
        v = np.trace(r.cov_xy, axis1=1, axis2=2)[ok]
        m = np.trace(me, axis1=1, axis2=2)[ok]
        out[name] = dict(plain=np.sqrt(e2.mean() / v.mean()),
                         honest=np.sqrt(e2.mean() / (v + m).mean()),
                         share=np.median(m / v), ok=ok.mean(), err=np.sqrt(e2.mean()))
    c, i = out["contour"], out["interior"]
    assert c["ok"] > 0.9 and i["ok"] > 0.9
    assert c["err"] > 0.3 and c["plain"] > 1.5          # the contour's bias is not in sigma0 Q
    # the model-error term explains it (within a factor of two: this bias, a share of another
    # surface's pixels, does not grow with the patch's area as the extrapolation assumes)
    assert 0.5 < c["honest"] < 1.5
    assert i["err"] < 0.05 and 0.7 < i["plain"] < 1.5   # one surface: honest already
    assert i["share"] < 0.1 and i["honest"] > 0.5       # the term is zero for most points there
