"""Tracking (section 2.3): the box search, the tracking step, trajectories and filters."""

from __future__ import annotations

import pickle
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from mocaplab.errors import ConfigError, DatasetError, ShapeError
from mocaplab.lsm import LSMConfig
from mocaplab.testing import moving_plane
from mocaplab.tracking import (
    STATUS,
    FilterConfig,
    TrackingConfig,
    Trajectories,
    born_outliers,
    drift_outliers,
    filter_trajectories,
    finite_differences,
    found_again_outliers,
    jump_outliers,
    ncc_search,
    track,
    uniformity_outliers,
)
from mocaplab.tracking.trajectories import (
    FILTER_BORN,
    FILTER_DRIFT,
    FILTER_JUMP,
    FILTER_SPEED,
    FILTER_UNIFORMITY,
    NOT_STARTED,
    OUTSIDE,
)


# -- the box search ---------------------------------------------------------------------------
def _reference_search(T, S, txy, pxy, radius, half):
    """Plain numpy: every candidate's Pearson correlation, the best integer one."""
    tx, ty = np.rint(txy).astype(int)
    sx, sy = np.rint(pxy).astype(int)
    t = T[ty - half:ty + half + 1, tx - half:tx + half + 1].ravel().astype(float)
    best, where = -np.inf, None
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            cy, cx = sy + dy, sx + dx
            if cy - half < 0 or cx - half < 0 or cy + half >= S.shape[0] or cx + half >= S.shape[1]:
                continue
            s = S[cy - half:cy + half + 1, cx - half:cx + half + 1].ravel().astype(float)
            r = np.corrcoef(t, s)[0, 1]
            if r > best:
                best, where = r, (cx, cy)
    return best, where


def _texture(rng, shape=(90, 110), blur=1.3):
    return gaussian_filter(rng.normal(128, 45, shape), blur)


def test_ncc_search_matches_a_plain_reference():
    rng = np.random.default_rng(0)
    T = _texture(rng)
    S = np.roll(T, (3, -4), axis=(0, 1)) + rng.normal(0, 4, T.shape)
    txy = rng.uniform(20, 70, (25, 2))
    pxy = txy + rng.uniform(-3, 3, (25, 2))
    r = ncc_search(T, S, txy, pxy, radius=5, patch=11)
    for k in range(len(txy)):
        best, (cx, cy) = _reference_search(T, S, txy[k], pxy[k], 5, 5)
        assert r.score[k] == pytest.approx(best, abs=1e-9)
        # the integer candidate plus the template's sub-pixel offset, within the parabola's half pixel
        frac = txy[k] - np.rint(txy[k])
        assert np.all(np.abs(r.xy[k] - (np.array([cx, cy]) + frac)) <= 0.5 + 1e-9)


def test_ncc_search_scores_as_opencv_match_template():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(1)
    T = _texture(rng).astype(np.float32)
    S = _texture(rng).astype(np.float32)
    r = ncc_search(T, S, [[40.0, 30.0]], [[50.0, 45.0]], radius=6, patch=13)
    res = cv2.matchTemplate(S[45 - 12:45 + 13, 50 - 12:50 + 13], T[24:37, 34:47],
                            cv2.TM_CCOEFF_NORMED)
    assert r.score[0] == pytest.approx(float(res.max()), abs=1e-5)


def test_ncc_search_finds_a_shift_to_sub_pixel():
    rng = np.random.default_rng(2)
    from scipy.ndimage import shift

    T = _texture(rng, blur=2.0)
    S = shift(T, (1.3, -2.6), order=3, mode="nearest")  # content moves by (-2.6, +1.3)
    txy = rng.uniform(25, 65, (40, 2))
    r = ncc_search(T, S, txy, txy, radius=4)
    err = r.xy - (txy + [-2.6, 1.3])
    assert np.all(r.score > 0.95)  # the best integer candidate is up to half a pixel off
    assert 0.01 < np.sqrt(np.mean(err**2)) < 0.25  # a parabola's bias, not zero: LSM refines


def test_ncc_search_bad_points_and_bad_arguments():
    rng = np.random.default_rng(3)
    T = _texture(rng)
    flat = np.full_like(T, 100.0)
    r = ncc_search(T, T, [[np.nan, 5.0], [2.0, 2.0], [50.0, 40.0]], [[5.0, 5.0]] * 3, radius=3)
    assert np.isnan(r.score[:2]).all()  # NaN input; patch leaves the image
    assert np.isfinite(r.score[2])
    assert np.isnan(ncc_search(flat, T, [[50.0, 40.0]], [[50.0, 40.0]], radius=2).score[0])
    with pytest.raises(ConfigError, match="radius"):
        ncc_search(T, T, [[50.0, 40.0]], [[50.0, 40.0]], radius=0)
    with pytest.raises(ConfigError, match="patch"):
        ncc_search(T, T, [[50.0, 40.0]], [[50.0, 40.0]], radius=2, patch=8)
    with pytest.raises(ShapeError, match="predicted_xy"):
        ncc_search(T, T, [[50.0, 40.0]], [[50.0, 40.0], [1.0, 1.0]], radius=2)


# -- trajectories ---------------------------------------------------------------------------
def _trajectories(rng, T=8, N=50, fps=25.0):
    X = rng.normal(0, 0.3, (1, N, 3)) + np.arange(T)[:, None, None] * np.array([0.04, 0, 0.01])
    cov = np.tile(np.eye(3) * 1e-6, (T, N, 1, 1))
    xy = rng.normal(100, 10, (T, 3, N, 2))
    return Trajectories(X, cov, xy, np.ones((T, N)), np.zeros(N, np.int64), np.arange(T), fps, 1,
                        ("a", "b", "c"))


def test_finite_differences_and_their_covariances():
    dt = 0.02
    t = np.arange(6)[:, None, None] * dt
    X = np.concatenate([2.0 * t, -t, 3.0 * t**2], axis=2)
    S = np.tile(np.diag([1e-6, 2e-6, 4e-6]), (6, 1, 1, 1))
    v, vc, a, ac = finite_differences(X, S, dt)
    assert np.allclose(v[:, 0], np.stack([2.0 + 0 * t[:, 0, 0], -1.0 + 0 * t[:, 0, 0],
                                          6.0 * t[:, 0, 0]], 1)[:, :], atol=0.07)
    assert np.allclose(v[2, 0], [2.0, -1.0, 6.0 * 2 * dt])
    assert np.allclose(a[1:-1, 0, 2], 6.0)
    assert np.isnan(a[0]).all() and np.isnan(a[-1]).all()
    assert np.allclose(vc[2, 0], 2 * S[0, 0] / (4 * dt * dt))
    assert np.allclose(ac[2, 0], 6 * S[0, 0] / dt**4)
    # ends and gaps: one-sided velocities
    X[4:, 0] = np.nan
    v, _, _, _ = finite_differences(X, S, dt)
    assert np.allclose(v[3, 0], (X[3, 0] - X[2, 0]) / dt)
    assert np.isnan(v[4:, 0]).all()


def test_trajectories_round_trip_and_reshape():
    rng = np.random.default_rng(4)
    tr = _trajectories(rng)
    back = Trajectories.from_arrays(tr.to_arrays())
    for a, b in zip(tr.to_arrays().values(), back.to_arrays().values(), strict=True):
        assert np.array_equal(a, b)
    assert back.cameras == ("a", "b", "c") and back.dt == pytest.approx(0.04)
    cut = tr.truncate(np.where(np.arange(len(tr)) < 10, 5, -1), FILTER_SPEED)
    assert cut.last[:10].tolist() == [4] * 10 and (cut.last[10:] == 7).all()
    assert (cut.status[:10] == FILTER_SPEED).all() and (cut.status[10:] == 0).all()
    assert cut.survival()[-1] == pytest.approx(0.8)
    assert not cut.gaps().any()
    # a point lost in rows 2-3 and found again counts from row 4 on, and has a gap of 2
    gap = replace(tr, xyz=tr.xyz.copy())
    gap.xyz[2:4, :5] = np.nan
    assert gap.survival()[[1, 2, 4]] == pytest.approx([1.0, 0.9, 1.0])
    assert gap.gaps()[:5].tolist() == [2] * 5 and not gap.gaps()[5:].any()
    assert gap.tracked[-1, :5].all() and (gap.last[:5] == 7).all()
    both = Trajectories.concatenate([tr.take(slice(0, 20)), tr.take(slice(20, None))])
    assert np.array_equal(both.xyz, tr.xyz, equal_nan=True)
    d = tr.to_arrays()
    del d["xy"]
    with pytest.raises(DatasetError, match="xy"):
        Trajectories.from_arrays(d)
    with pytest.raises(ShapeError, match="cov"):
        Trajectories(tr.xyz, tr.cov[:, :3], tr.xy, tr.sigma0, tr.status, tr.frames, 25.0, 1)


# -- tracking on a moving plane with known motion ---------------------------------------------
def plane_sequence(seed: int, **kw):
    """A moving plane (:func:`moving_plane`, 240 x 140, noise 4) with grid points of the middle
    camera, their true matches in the others at frame 0, and their true positions per frame."""
    images, rig, motion = moving_plane(np.random.default_rng(seed), size=(240, 140), noise=4.0,
                                       **kw)
    ys, xs = np.mgrid[30:110:4, 40:150:4]
    txy = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    cam = rig[1]
    X0 = np.concatenate([(txy - [cam.cx, cam.cy]) / cam.fx * 2.0, np.full((len(txy), 1), 2.0)], 1)
    X0 -= np.asarray(cam.tvec)
    xy0 = np.stack([c.project(X0) for c in rig])
    truth = np.stack([X0 + motion(k) for k in range(len(images))])
    return images, rig, xy0, truth


@pytest.fixture(scope="module")
def plane():
    return plane_sequence(5, frames=6)


def test_track_follows_a_moving_plane(plane):
    images, rig, xy0, truth = plane
    # first step 8.5 px: beyond the 4 px search box, found through the leaders' motion
    tr = track(images, rig, xy0, template=1, fps=50.0)
    seen = np.stack([np.stack([c.project(X) for c in rig]) for X in truth])  # (T, C, N, 2)
    inside = np.all((seen > 10) & (seen < [230, 130]), axis=(0, 1, 3))  # far from the borders
    assert inside.sum() > 100
    assert tr.tracked[-1, inside].mean() > 0.97
    err = np.linalg.norm(tr.xyz - truth, axis=-1)
    e = err[:, inside][np.isfinite(err[:, inside])]
    # depth dominates: 1 px of disparity over the 0.2 m baseline at 2 m is 67 mm
    disparity_px = 2.0**2 / (300.0 * 0.2)
    assert 0.002 * disparity_px < np.sqrt(np.mean(e**2)) < 0.05 * disparity_px  # noise: not zero
    # the precision it reports explains the errors it makes
    sig = np.sqrt(np.trace(tr.cov, axis1=-2, axis2=-1))[:, inside]
    ratio = np.sqrt(np.mean(e**2)) / np.sqrt(np.nanmean(sig[np.isfinite(err[:, inside])] ** 2))
    assert 0.3 < ratio < 3.0
    ended = inside & ~tr.tracked[-1]
    assert np.all(tr.status[ended] > 0) and np.all(tr.status[inside & tr.tracked[-1]] == 0)
    v, vc, _, _ = tr.derivatives()
    v_true = np.gradient(truth, 1 / 50.0, axis=0)  # exact for the quadratic motion
    ve = np.linalg.norm(v - v_true, axis=-1)[1:-1, inside]
    vs = np.sqrt(np.trace(vc, axis1=-2, axis2=-1))[1:-1, inside]
    fin = np.isfinite(ve)
    assert np.sqrt(np.mean(ve[fin] ** 2)) < 3 * np.sqrt(np.mean(vs[fin] ** 2))
    assert np.median(ve[fin]) < 0.1  # m/s, for a plane moving at about 0.9 m/s


def test_points_that_leave_the_image_are_said_to_have_left_it():
    images, rig, xy0, truth = plane_sequence(5, frames=6, velocity=(20.0, 0.0),
                                             acceleration=(0.0, 0.0))
    tr = track(images, rig, xy0, template=1, fps=50.0, config=TrackingConfig(pause=0))
    seen = np.stack([rig[1].project(X) for X in truth])           # (T, N, 2), template camera
    out = seen[..., 0] > rig[1].width - 1
    leaves = out[-1] & ~out[0]
    assert leaves.sum() > 20
    # lost where they leave (a patch's half-width before, at the latest), and said so
    gone = leaves & ~tr.tracked[-1]
    assert gone.mean() > 0.9 * leaves.mean()
    assert np.mean(tr.status[gone] == OUTSIDE) > 0.9, [STATUS[s] for s in tr.status[gone]]
    stay = ~out.any(0) & (seen[..., 0].max(0) < rig[1].width - 20)
    assert np.mean(tr.status[stay] == OUTSIDE) == 0 and tr.tracked[-1, stay].mean() > 0.9


def test_points_without_a_start_are_said_not_to_have_started(plane):
    # a point needs the template camera and one other at the start; NaN or a position off
    # the image said "left the image" or "spatial matching failed" before
    images, rig, xy0, _ = plane
    xy = xy0.copy()
    xy[:, 0] = np.nan                 # given in no camera
    xy[1, 1] = np.nan                 # not in the template camera
    xy[[0, 2], 2] = np.nan            # in the template camera alone
    xy[:, 3] = -50.0                  # off every image
    xy[1, 4] = [1000.0, 20.0]         # off the template camera's image
    xy[0, 5] = np.nan                 # missing in one search camera: starts from the other
    xy[2, 6] = [-30.0, 10.0]          # off one search camera's image: starts from the other
    tr = track(images[:3], rig, xy, template=1, fps=50.0)
    assert [STATUS[s] for s in tr.status[:5]] == [STATUS[NOT_STARTED]] * 5
    assert np.all(np.isnan(tr.xyz[:, :5])) and np.all(np.isnan(tr.xy[:, :, :5]))
    assert tr.tracked[-1, 5:7].all() and np.all(tr.status[5:7] == 0)
    assert np.isnan(tr.xy[0, 0, 5, 0]) and np.isnan(tr.xy[0, 2, 6, 0])
    assert tr.tracked[-1, 7:].mean() > 0.9  # the others as ever
    # and the filters leave such points as they are
    kept, _ = filter_trajectories(tr)
    assert np.all(kept.status[:5] == NOT_STARTED)


def test_track_results_do_not_depend_on_chunks_or_executor(plane):
    images, rig, xy0, _ = plane
    cfg = TrackingConfig(chunk=1000)
    a = track(images[:4], rig, xy0, template=1, config=cfg)
    small = TrackingConfig(chunk=1000, leader_spacing=8)
    with ThreadPoolExecutor(2) as ex:
        b = track(images[:4], rig, xy0, template=1, config=small, executor=ex)
    assert np.array_equal(a.xyz, b.xyz, equal_nan=True)
    assert np.array_equal(a.status, b.status)


def test_track_stops_points_that_leave_with_a_reason(plane):
    images, rig, xy0, _ = plane
    seq = images.copy()
    seq[3:, :, :, 120:] = 128.0  # the right half goes blank from frame 3 on
    tr = track(seq, rig, xy0, template=1)
    right = xy0[1, :, 0] > 100
    assert np.isnan(tr.xyz[-1, right, 0]).mean() > 0.9
    lost = tr.status[right & ~np.isfinite(tr.xyz[-1, :, 0])]
    assert lost.size and np.all(lost > 0)
    assert {STATUS[s].split(":")[0] for s in lost} == {"lost"}
    assert np.all(tr.last[right & (tr.status > 0)] == 2) or np.all(tr.last[right] <= 3)


@pytest.mark.parametrize("carry", ["step", "rigid"])
def test_track_finds_lost_points_again_after_a_gap(plane, carry):
    images, rig, xy0, truth = plane
    seq = images.copy()
    y0, y1, x0, x1 = 50, 95, 70, 120
    seq[2, 1, y0:y1, x0:x1] = 128.0  # a patch of the template camera is blank in frame 2 only
    at2 = rig[1].project(truth[2])
    hit = (at2[:, 0] > x0 + 7) & (at2[:, 0] < x1 - 7) & (at2[:, 1] > y0 + 7) & (at2[:, 1] < y1 - 7)
    assert hit.sum() >= 20
    tr = track(seq, rig, xy0, template=1, fps=50.0, config=TrackingConfig(carry=carry))
    ended = track(seq, rig, xy0, template=1, fps=50.0, config=TrackingConfig(pause=0, carry=carry))
    assert not tr.tracked[2, hit].any() and not ended.tracked[2, hit].any()  # lost in frame 2
    assert not ended.tracked[3:, hit].any()  # without the pause they end there
    assert np.all(ended.status[hit] > 0)
    back = hit & tr.tracked[-1]
    assert back.sum() >= 0.9 * hit.sum()  # found again and tracked to the end,
    assert tr.tracked[3, hit].mean() > 0.8  # most of them in frame 3, the first they are seen
    assert np.all(tr.status[back] == 0) and np.all(tr.gaps()[back] >= 1)
    # found again where they are: as accurate as the points that were never lost
    err = np.linalg.norm(tr.xyz - truth, axis=-1)
    rest = ~hit & tr.tracked.all(0)
    e_back, e_rest = err[3:, back], err[3:, rest]
    e_back = e_back[np.isfinite(e_back)]
    assert np.sqrt(np.mean(e_back**2)) < 2.0 * np.sqrt(np.mean(e_rest**2))


def test_a_point_seen_by_three_cameras_is_found_again_where_the_rays_meet(plane):
    """resume_rays: a point found again in the template camera and two others is checked by
    the rays' sigma0, not by the other cameras' first-frame patches."""
    images, rig, xy0, truth = plane
    seq = images.copy()
    y0, y1, x0, x1 = 50, 95, 70, 120
    seq[2, 1, y0:y1, x0:x1] = 128.0
    at2 = rig[1].project(truth[2])
    hit = (at2[:, 0] > x0 + 7) & (at2[:, 0] < x1 - 7) & (at2[:, 1] > y0 + 7) & (at2[:, 1] < y1 - 7)
    found = {}
    for name, cfg in {"rays": TrackingConfig(resume_rays=True, carry="rigid"),
                      "patches": TrackingConfig(carry="rigid"),
                      "strict": TrackingConfig(resume_rays=True, resume_sigma0=1e-6)}.items():
        tr = track(seq, rig, xy0, template=1, fps=50.0, config=cfg)
        assert not tr.tracked[2, hit].any()
        found[name] = hit & tr.tracked[-1]
        if name == "rays":
            err = np.linalg.norm(tr.xyz[3:] - truth[3:], axis=-1)
            rest = ~hit & tr.tracked.all(0)
            e_back = err[:, found[name]][np.isfinite(err[:, found[name]])]
            assert np.sqrt(np.mean(e_back**2)) < 2.0 * np.sqrt(np.nanmean(err[:, rest] ** 2))
    assert found["rays"].sum() >= 0.9 * hit.sum() and found["patches"].sum() >= 0.9 * hit.sum()
    assert found["strict"].sum() <= 0.1 * hit.sum()  # the rays never meet within 1e-6 sigmas


def test_a_point_hidden_longer_than_the_pause_waits_as_long_as_its_neighbours_carry_it():
    v, a = np.array([3.0, 1.0]), np.array([0.5, -0.2])      # image motion, px per frame (^2)
    images, rig, xy0, truth = plane_sequence(7, frames=10, velocity=v, acceleration=a)
    seq = images.copy()
    x0, y0 = 70, 50                              # a 50 x 45 box of the texture, in frame 2
    for k in range(2, 8):                        # blank in the template camera for six frames,
        dx, dy = np.round(v * (k - 2) + 0.5 * a * (k * k - 4)).astype(int)   # moving with it
        seq[k, 1, y0 + dy:y0 + dy + 45, x0 + dx:x0 + dx + 50] = 128.0
    at2 = rig[1].project(truth[2])
    hit = (at2[:, 0] > x0 + 8) & (at2[:, 0] < x0 + 42) & (at2[:, 1] > y0 + 8) & (at2[:, 1] < y0 + 37)
    assert hit.sum() >= 20
    waits = track(seq, rig, xy0, template=1, fps=50.0)
    five = track(seq, rig, xy0, template=1, fps=50.0, config=TrackingConfig(pause=5))
    assert not waits.tracked[2:8, hit].any() and not five.tracked[2:8, hit].any()
    assert not five.tracked[8:, hit].any()  # five frames' wait is over before they show again
    back = hit & waits.tracked[-1]
    assert back.sum() >= 0.8 * hit.sum()  # found again in frame 8 or 9, and right
    assert np.all(waits.gaps()[back] >= 1)
    err = np.linalg.norm(waits.xyz[8:, back] - truth[8:, back], axis=-1)
    rest = ~hit & waits.tracked.all(0)
    e_rest = np.linalg.norm(waits.xyz[8:, rest] - truth[8:, rest], axis=-1)
    assert np.sqrt(np.nanmean(err**2)) < 2.0 * np.sqrt(np.nanmean(e_rest**2))


def test_a_point_whose_match_fails_is_retried_from_its_neighbours_motion(plane, monkeypatch):
    """A wrong box-search result (as a wrong correlation peak gives): the first pass's
    temporal match fails; the retry, from the motion the neighbours were tracked with in
    that frame, finds the point where it is, as accurately as its neighbours."""
    from mocaplab.tracking import tracker

    images, rig, xy0, truth = plane

    def chosen(xy):  # one grid point in seven, wherever the chunk holds it
        k = np.rint(xy[:, 0] / 4).astype(int) + 3 * np.rint(xy[:, 1] / 4).astype(int)
        return k % 7 == 0

    bad = chosen(xy0[1])
    search = tracker._Chunk._search

    def wrong_peak(self, row, prev, cur, c, prev_xy, inside):
        start, found, pred = search(self, row, prev, cur, c, prev_xy, inside)
        if row == 3 and c == self.tpl:  # one frame, the template camera: 25 px off,
            hit = np.nonzero(chosen(self.first_xy[self.tpl]))[0]
            start, found = start.copy(), found.copy()
            start[hit] += [25.0, -10.0]
            found[hit[::2]] = False     # half of them with no candidate at all
        return start, found, pred

    monkeypatch.setattr(tracker._Chunk, "_search", wrong_peak)
    cfg = TrackingConfig(pause=0, retry_tracked=True)  # a lost point ends: the first pass shows
    retried = track(images, rig, xy0, template=1, fps=50.0, config=cfg)
    once = track(images, rig, xy0, template=1, fps=50.0,
                 config=replace(cfg, retry_tracked=False))
    seen = np.stack([np.stack([c.project(X) for c in rig]) for X in truth])
    inside = np.all((seen > 10) & (seen < [230, 130]), axis=(0, 1, 3))  # far from the borders
    picked, bad = bad, bad & inside
    assert bad.sum() > 60
    assert not once.tracked[3, bad].any()  # the first pass loses them all, in frame 3:
    failed = np.isin(once.status, [STATUS.index("lost: no good correlation in the search box"),
                                   STATUS.index("lost: temporal matching failed")])
    assert (bad & failed).sum() > 0.9 * bad.sum()  # most of them in the template camera
    retry = bad & failed
    # the retry keeps them to the end (the 3-D gate at 1 sigma drops a few good ones)
    assert retried.tracked[-1, retry].mean() > 0.85
    assert not retried.tracked[3:, bad & ~failed].any()  # the others are not retried
    err = np.linalg.norm(retried.xyz - truth, axis=-1)
    rest = ~bad & inside & retried.tracked.all(0)
    e_bad = err[3:, retry][np.isfinite(err[3:, retry])]
    assert np.sqrt(np.mean(e_bad**2)) < 1.5 * np.sqrt(np.mean(err[3:, rest] ** 2))
    # the others are as they were without the retry
    assert np.array_equal(retried.xyz[:, ~picked], once.xyz[:, ~picked], equal_nan=True)
    loose = track(images, rig, xy0, template=1, fps=50.0, config=replace(cfg, retry_k=3.0))
    assert loose.tracked[-1, retry].mean() > retried.tracked[-1, retry].mean()


def test_a_retried_point_is_kept_where_its_neighbours_step_puts_it():
    """The retry's 3-D gate against a plain loop: within retry_k standard deviations of the
    neighbours' median step (their robust scatter plus its covariances), else dropped."""
    from scipy.spatial import cKDTree

    from mocaplab.tracking.tracker import _Chunk

    g = np.random.default_rng(4)
    ch = _Chunk.__new__(_Chunk)
    ch.cfg = TrackingConfig()
    N = 300
    ch.xyz = np.full((3, N, 3), np.nan)
    ch.xyz[1] = g.uniform(0, 0.5, (N, 3))
    ch.xyz[2] = ch.xyz[1] + [0.02, 0.0, -0.01] + g.normal(0, 0.001, (N, 3))
    ch.cov = np.tile(np.eye(3) * 1e-6, (3, N, 1, 1))
    ch.sigma0 = np.ones((3, N))
    ch.xy = np.zeros((3, 2, N, 2))
    back = np.zeros(N, bool)
    back[:60] = True
    ch.xyz[2, :30] += g.normal(0, 0.004, (30, 3)) * [1, 1, 1]   # some of them off their step
    before = ch.xyz[2].copy()
    ch._gate_retried(2, back, ~back)
    carry = np.nonzero(~back)[0]
    tree = cKDTree(ch.xyz[1, carry])
    for i in range(N):
        if not back[i]:
            assert np.array_equal(ch.xyz[2, i], before[i])
            continue
        _, nb = tree.query(ch.xyz[1, i], k=ch.cfg.neighbours)
        steps = before[carry[nb]] - ch.xyz[1, carry[nb]]
        med = np.median(steps, axis=0)
        spread2 = sum((1.4826 * np.median(np.abs(steps[:, j] - med[j]))) ** 2 for j in range(3))
        sig = np.sqrt(spread2 + 3e-6 + 3e-6)
        keep = np.linalg.norm(before[i] - ch.xyz[1, i] - med) <= ch.cfg.retry_k * sig
        assert np.isfinite(ch.xyz[2, i, 0]) == keep
        assert np.isfinite(ch.xy[2, :, i]).all() == keep
    kept = np.isfinite(ch.xyz[2, :60, 0])
    assert 0 < kept[:30].sum() < 30 and kept[30:].mean() > 0.3   # it tells them apart


def test_track_reads_frames_through_a_callable(plane):
    images, rig, xy0, _ = plane
    asked = []

    def frames(k):
        asked.append(k)
        return list(images[k])

    a = track(frames, rig, xy0, template=1, start=1, stop=4)
    assert sorted(set(asked)) == [1, 2, 3] and a.frames.tolist() == [1, 2, 3]
    with pytest.raises(ConfigError, match="stop"):
        track(frames, rig, xy0, template=1)


def test_track_takes_any_integer_or_float_images(plane):
    images, rig, xy0, truth = plane
    want = track(images[:3].astype(np.float32), rig, xy0, template=1, fps=50.0)
    for dtype in (np.int32, np.int64):   # OpenCV's pyramids take neither
        got = track(np.rint(images[:3]).astype(dtype), rig, xy0, template=1, fps=50.0)
        ok = got.tracked[-1] & want.tracked[-1]
        assert ok.mean() > 0.8
        err = np.linalg.norm(got.xyz[-1, ok] - truth[2, ok], axis=-1)
        assert np.median(err) < 0.01


def test_a_last_chunk_too_small_to_calibrate_goes_with_the_one_before(plane, monkeypatch):
    from mocaplab.tracking import tracker

    images, rig, xy0, _ = plane
    sizes = []
    run = tracker._track_chunk

    def recorded(frames, rig, xy, *args):
        sizes.append(xy.shape[1])
        return run(frames, rig, xy, *args)

    monkeypatch.setattr(tracker, "_track_chunk", recorded)
    N = xy0.shape[1]
    cfg = TrackingConfig(chunk=(N - 20) // 4)          # four chunks and 20 points left over
    track(images[:2], rig, xy0, template=1, config=cfg)
    assert sizes == [cfg.chunk] * 3 + [cfg.chunk + 20]
    sizes.clear()
    track(images[:2], rig, xy0, template=1, config=replace(cfg, min_calibration=20))
    assert sizes == [cfg.chunk] * 4 + [20]


def test_a_run_that_fails_leaves_no_task_results_in_the_dataset(plane, tmp_path, monkeypatch):
    from mocaplab.dataset import Dataset
    from mocaplab.engine import results_in
    from mocaplab.tracking import tracker

    images, rig, xy0, _ = plane
    ds = Dataset(tmp_path / "d")
    run = tracker._track_chunk

    top = np.nanmin(xy0[1, :, 1])

    def one_fails(frames, rig, xy, *args):
        if np.nanmin(xy[1, :, 1]) == top:    # the first chunk: the others go on and end
            raise RuntimeError("a chunk failed")
        return run(frames, rig, xy, *args)

    monkeypatch.setattr(tracker, "_track_chunk", one_fails)
    cfg = TrackingConfig(chunk=60)
    with ThreadPoolExecutor(2) as pool:
        ex = results_in(ds, pool, "results/tracking/tasks", Trajectories)
        with pytest.raises(RuntimeError, match="a chunk failed"):
            track(images[:3], rig, xy0, template=1, fps=50.0, config=cfg, executor=ex)
    folder = tmp_path / "d" / "results" / "tracking" / "tasks"
    assert not folder.is_dir() or not any(folder.iterdir())
    # the same run without the failure leaves nothing either, and gives the serial result
    monkeypatch.setattr(tracker, "_track_chunk", run)
    with ThreadPoolExecutor(2) as pool:
        got = track(images[:3], rig, xy0, template=1, fps=50.0, config=cfg,
                    executor=results_in(ds, pool, "results/tracking/tasks", Trajectories))
    assert not any(folder.iterdir())
    want = track(images[:3], rig, xy0, template=1, fps=50.0, config=cfg)
    assert np.array_equal(got.xyz, want.xyz, equal_nan=True)


def test_track_bad_arguments(plane):
    images, rig, xy0, _ = plane
    with pytest.raises(ShapeError, match="xy"):
        track(images, rig, xy0[:2], template=1)
    with pytest.raises(ConfigError, match="template"):
        track(images, rig, xy0, template=3)
    with pytest.raises(ConfigError, match="rig: expected at least 2 cameras"):  # not all lost
        track(images[:, 1:2], type(rig)((rig[1],)), xy0[1:2], template=0)
    with pytest.raises(ConfigError, match="start, stop"):
        track(images, rig, xy0, template=1, start=6)
    with pytest.raises(ConfigError, match=r"start, stop: .* <= 6 \(the frames given\)"):
        track(images, rig, xy0, template=1, stop=8)   # before any frame is tracked
    for bad in ("25", True, 0.0):
        with pytest.raises(ConfigError, match="fps"):
            track(images, rig, xy0, template=1, fps=bad)
    # float images in 0..1 would fail every point for want of contrast: said, not lost
    with pytest.raises(ConfigError, match="frames: .* grey levels"):
        track(images / 255.0, rig, xy0, template=1)
    with pytest.raises(ConfigError, match="radius"):
        TrackingConfig(radius=0)
    with pytest.raises(ConfigError, match="agreement"):
        TrackingConfig(agreement=float("nan"))
    with pytest.raises(ConfigError, match="pause"):
        TrackingConfig(pause=-1)
    with pytest.raises(ConfigError, match="resume_neighbours"):
        TrackingConfig(resume_neighbours=9)
    for bad in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ConfigError, match="retry_k"):
            TrackingConfig(retry_k=bad)
    assert pickle.loads(pickle.dumps(TrackingConfig())) == TrackingConfig()



def test_track_names_the_frame_and_camera_of_colour_missing_or_nan_images(plane):
    images, rig, xy0, _ = plane
    colour = np.repeat(images[:3, ..., None], 3, axis=-1)   # (T, C, H, W, 3)
    with pytest.raises(ShapeError, match=r"grey images .* \(140, 240, 3\) from camera 0 in frame 0"):
        track(colour, rig, xy0, template=1)

    def short(k):  # the third camera's recording ends after frame 1
        return list(images[k]) if k < 2 else list(images[k, :2])

    with pytest.raises(ShapeError, match="expected 3 images per frame .* got 2 in frame 2"):
        track(short, rig, xy0, template=1, stop=4)
    holed = images[:4].copy()
    holed[2, 1, 0, 0] = np.nan     # one pixel: the prefilter spread it over the whole image
    with pytest.raises(ShapeError, match="finite grey levels, got 1 NaN .* camera 1 in frame 2"):
        track(holed, rig, xy0, template=1)
    for name, kw in (("start", {"start": 1.0}), ("stop", {"stop": 3.0})):
        with pytest.raises(ConfigError, match=f"{name}: expected a frame number"):
            track(images, rig, xy0, template=1, **kw)



def test_tracking_and_filter_configs_name_a_flag_or_setting_of_the_wrong_type(plane):
    images, rig, xy0, _ = plane
    for name in ("own_surface", "model_error", "epipolar", "anchor", "retry_tracked",
                 "agreement_calibrated"):
        with pytest.raises(ConfigError, match=f"TrackingConfig.{name}: expected True or False"):
            TrackingConfig(**{name: "no"})     # a string is true: it would be silently on
    with pytest.raises(ConfigError, match="TrackingConfig.temporal: expected an LSMConfig"):
        TrackingConfig(temporal={"patch": 13})
    with pytest.raises(ConfigError, match="config: expected a TrackingConfig"):
        track(images[:2], rig, xy0, template=1, config={"radius": 4})
    for name in ("uniformity", "born", "jump", "drift"):
        with pytest.raises(ConfigError, match=f"FilterConfig.{name}: expected True or False"):
            FilterConfig(**{name: "no"})
    # zero neighbours leave nothing to compare with: said, not an IndexError in the filter
    for name in ("born_neighbours", "jump_neighbours", "drift_neighbours"):
        with pytest.raises(ConfigError, match=f"FilterConfig.{name}: expected an integer >= 1"):
            FilterConfig(**{name: 0})
    assert FilterConfig(min_neighbours=0, min_length=0, time_window=0).min_length == 0
    with pytest.raises(ConfigError, match="config: expected a FilterConfig"):
        filter_trajectories(_trajectories(np.random.default_rng(0)), {"max_speed": 6.0})


# -- filters ----------------------------------------------------------------------------------
def _field_with_slips(rng, T=12, N=400, jump=0.03):
    """Points on a body moving at 1.4 m/s; a few slip off by ``jump`` metres at a known frame."""
    X0 = rng.uniform([-0.3, -0.2, 0.5], [0.3, 0.2, 1.5], (N, 3))
    t = np.arange(T)[:, None, None] / 25.0
    X = X0[None] + t * np.array([1.4, 0.0, 0.0])
    X += rng.normal(0, 0.0005, X.shape)
    slip = rng.choice(N, 12, replace=False)
    at = rng.integers(4, T - 2, 12)
    for n, k in zip(slip, at, strict=True):
        X[k:, n] += [0.0, jump, 0.0]
    cov = np.tile(np.eye(3) * 2.5e-7, (T, N, 1, 1))
    tr = Trajectories(X, cov, np.zeros((T, 2, N, 2)), np.ones((T, N)), np.zeros(N, np.int64),
                      np.arange(T), 25.0, 0)
    return tr, slip, at


def test_uniformity_filter_truncates_slips_and_keeps_the_rest():
    rng = np.random.default_rng(6)
    tr, slip, at = _field_with_slips(rng)
    out, rep = filter_trajectories(tr, FilterConfig(max_speed=10.0, max_acceleration=1e4))
    good = np.setdiff1d(np.arange(len(tr)), slip)
    assert rep.uniformity_truncated + rep.uniformity_removed == len(slip)
    assert (out.status[slip] == FILTER_UNIFORMITY).all()
    # cut at or just before the slip (a central difference sees it one frame early)
    assert np.all((out.last[slip] >= at - 3) & (out.last[slip] <= at - 1))
    assert np.array_equal(out.xyz[:, good], tr.xyz[:, good])
    assert rep.kept == len(tr) - rep.uniformity_removed


def test_speed_and_acceleration_thresholds():
    rng = np.random.default_rng(7)
    tr, slip, _ = _field_with_slips(rng, jump=0.05)
    out, rep = filter_trajectories(tr, FilterConfig(max_speed=1.47, uniformity=False))
    assert (out.status[slip] == FILTER_SPEED).all()
    # 5 cm in a central difference over 80 ms is 0.63 m/s across: 1.53 m/s in all
    assert rep.speed_truncated + rep.speed_removed == len(slip)
    _, rep = filter_trajectories(tr, FilterConfig(max_acceleration=30.0, uniformity=False))
    assert rep.acceleration_truncated + rep.acceleration_removed == len(slip)
    assert rep.speed_truncated == 0
    with pytest.raises(ConfigError, match="max_speed"):
        FilterConfig(max_speed=-1.0)


def test_a_trajectory_cut_within_min_length_rows_of_its_first_is_removed():
    rng = np.random.default_rng(3)
    tr = _trajectories(rng, T=10, N=3)
    # points 0 and 1 lost for rows 2-4 and found again at 5; a slip of 0.5 m from row 8 on
    # (point 0: cut at row 7), from row 6 on (point 1: cut at row 5, 5 rows after its first
    # though only 2 positions are left: the rows count, the gap included) and from row 3 on
    # (point 2, never lost: cut at row 2, removed)
    xyz = tr.xyz.copy()
    xyz[2:5, :2] = np.nan
    xyz[8:, 0] += 0.5
    xyz[6:, 1] += 0.5
    xyz[3:, 2] += 0.5
    tr = replace(tr, xyz=xyz, xy=np.where(np.isnan(xyz[:, None, :, :1]), np.nan, tr.xy))
    out, rep = filter_trajectories(tr, FilterConfig(max_speed=5.0, max_acceleration=1e6,
                                                    uniformity=False, born=False, jump=False,
                                                    drift=False, min_length=3))
    assert out.tracked.sum(0).tolist() == [4, 2, 0]
    assert out.last.tolist() == [6, 1, -1]
    assert (rep.speed_truncated, rep.speed_removed) == (2, 1)
    assert (out.status == FILTER_SPEED).all()


def test_uniformity_outliers_match_a_brute_force_reference():
    rng = np.random.default_rng(8)
    tr, _, _ = _field_with_slips(rng, T=8, N=150)
    cfg = FilterConfig(voxel=0.15, min_neighbours=4)
    v = tr.velocity()
    got = uniformity_outliers(tr.xyz, v, cfg)
    want = np.zeros_like(got)
    T, N = got.shape
    for t in range(T):
        for n in range(N):
            vox = np.floor(tr.xyz[t, n] / cfg.voxel)
            pool = []
            for r in range(max(0, t - 1), min(T, t + 2)):
                near = np.all(np.abs(np.floor(tr.xyz[r] / cfg.voxel) - vox) <= 1, axis=1)
                pool.append(v[r, near])
            pool = np.concatenate(pool)
            if len(pool) < cfg.min_neighbours:
                continue
            med = np.median(pool, 0)
            spread = 1.4826 * np.median(np.abs(pool - med))
            dev = np.linalg.norm(v[t, n] - med)
            want[t, n] = dev > max(cfg.k_sigma * spread * np.sqrt(3), cfg.min_departure)
    assert np.array_equal(got, want)
    assert want.any()


# -- the person's masks -------------------------------------------------------------------------
def test_masks_keep_patches_that_straddle_the_silhouette_on_the_person(plane):
    """The plane seen through a static band at the top (a background that looks like the plane
    in frame 0): points within half a patch of the band follow the plane with the masks; without
    them, matched one way, they are dragged by the band or lost, and the matcher's round trip
    catches some of the dragged ones (lost rather than followed wrongly); a lost point found
    again from its first frame (``TrackingConfig.pause``) is followed again."""
    images, rig, xy0, truth = plane
    seq = images.copy()
    edge = 40
    seq[:, :, :edge] = images[0, :, :edge][None]          # the band does not move
    masks = np.zeros(seq.shape, bool)
    masks[:, :, edge:] = True
    near = (xy0[1, :, 1] >= edge + 2) & (xy0[1, :, 1] <= edge + 6)
    assert near.sum() >= 20
    sel = np.nonzero(near)[0]
    seen = np.stack([rig[1].project(X) for X in truth[:, sel]])  # (T, M, 2) template camera
    both_ways = TrackingConfig(temporal=LSMConfig(), check=LSMConfig(model="affine"),
                               spatial=LSMConfig(), pause=0)
    errs = {}
    for name, m, cfg in (("with", masks, TrackingConfig()), ("without", None, TrackingConfig(pause=0)),
                         ("without, round trip", None, both_ways),
                         ("without, found again", None, TrackingConfig())):
        tr = track(seq, rig, xy0[:, sel], template=1, fps=50.0, masks=m, config=cfg)
        e = np.linalg.norm(tr.xy[:, 1] - seen, axis=-1)
        errs[name] = (tr.tracked[-1].mean(), np.nanmedian(np.where(np.isfinite(e), e, 99.0)[-1]))
    assert errs["with"][0] > 0.9
    assert errs["with"][1] < 0.1                              # px, on the moving plane
    # without the masks the band's pixels pull the patches (or lose the points)
    assert errs["without"][1] > 3 * errs["with"][1] or errs["without"][0] < errs["with"][0] - 0.1
    # the round trip drops points the band pulls: fewer survive than with the masks
    assert errs["without, round trip"][0] < errs["with"][0]
    # lost and found again from the first frame, where the band did not differ yet
    again = errs["without, found again"]
    assert again[0] >= errs["without"][0] and again[1] < 0.1
    with pytest.raises(ShapeError, match="masks"):
        track(seq, rig, xy0[:, sel], template=1, masks=masks[:, :, :-1, :])


def test_agreement_variance_factor_from_the_distances():
    cfg = TrackingConfig()
    from mocaplab.tracking.tracker import _Chunk

    rng = np.random.default_rng(21)
    ch = _Chunk.__new__(_Chunk)
    ch.cfg = cfg
    d = np.linalg.norm(rng.normal(0, 1, (4000, 2)), axis=1)       # honest: chi with 2 dof
    assert 0.97 < max(1.0, np.median(d) / 1.1774) < 1.04
    assert ch._variance_factor(d) == pytest.approx(1.0, abs=0.04)
    assert 2.8 < ch._variance_factor(3.0 * d) < 3.2                # sigmas 3x too small
    assert ch._variance_factor(0.5 * d) == 1.0                     # never tightened
    assert ch._variance_factor(3.0 * d[:10]) == 1.0                # too few to calibrate
    ch.cfg = TrackingConfig(agreement_calibrated=False)
    assert ch._variance_factor(3.0 * d) == 1.0


def test_rigid_motion_matches_a_plain_reference():
    from scipy.spatial.transform import Rotation

    from mocaplab.tracking.tracker import _rigid_motion

    g = np.random.default_rng(11)
    M, K = 40, 8
    src = g.normal(0, 0.05, (M, K, 3))
    R_true = Rotation.random(M, random_state=2).as_matrix()
    dst = np.einsum("mij,mkj->mki", R_true, src) + g.normal(0, 1, (M, 1, 3))
    dst += g.normal(0, 0.002, dst.shape)                       # not exactly rigid
    src[0, 3] = np.nan
    dst[1, :2] = np.nan
    src[2, 3:] = np.nan                                        # 3 points left
    dst[3, 2:] = np.nan                                        # 2: no fit
    R, a, b, mse = _rigid_motion(src, dst)
    for m in range(M):
        ok = np.all(np.isfinite(src[m]), 1) & np.all(np.isfinite(dst[m]), 1)
        if ok.sum() < 3:
            assert np.isnan(mse[m])
            continue
        p, q = src[m, ok], dst[m, ok]
        rot, _ = Rotation.align_vectors(q - q.mean(0), p - p.mean(0))
        assert np.allclose(R[m], rot.as_matrix(), atol=1e-9)
        assert np.allclose(a[m], p.mean(0)) and np.allclose(b[m], q.mean(0))
        res = q - q.mean(0) - (p - p.mean(0)) @ rot.as_matrix().T
        assert mse[m] == pytest.approx(np.mean(np.sum(res**2, 1)), rel=1e-9)
        assert np.linalg.det(R[m]) == pytest.approx(1.0)
    assert 1e-6 < np.nanmedian(mse) < 3 * 3 * 0.002**2          # the noise, not zero


def _turning_patch(rows=9, N=13, turn=0.12, seed=4):
    """A patch of N points 5 cm across turning by ``turn`` rad per frame about a vertical axis
    10 cm away, and walking 1 cm per frame; (rows, N, 3) true positions."""
    from scipy.spatial.transform import Rotation

    g = np.random.default_rng(seed)
    P = np.c_[g.uniform(-0.025, 0.025, (N, 2)), np.zeros(N)] + [0.1, 0.0, 2.0]
    P[0, :2] = [0.1, 0.0]                                    # the paused point, in the middle
    axis = np.array([0.0, 0.0, 2.0])
    return np.stack([Rotation.from_rotvec([0, turn * k, 0]).apply(P - axis) + axis
                     + [0.01 * k, 0, 0] for k in range(rows)])


def test_a_paused_point_is_predicted_by_its_carriers_rigid_motion():
    """carry="rigid": the first position moved by the carriers' rigid motion, not the last
    (already drifted) position moved by their steps; an honest variance that does not grow
    with the wait; a carrier that slid off the patch is left out."""
    from mocaplab.tracking.tracker import _Chunk

    truth = _turning_patch()
    rows, N = truth.shape[:2]
    sigma = 0.0005
    pred, var = {}, {}
    for carry in ("rigid", "step"):
        ch = _Chunk.__new__(_Chunk)
        ch.cfg, ch.fps = TrackingConfig(carry=carry), 50.0
        ch.xyz = truth + np.random.default_rng(6).normal(0, sigma, truth.shape)
        ch.cov = np.broadcast_to(sigma**2 * np.eye(3), (rows, N, 3, 3)).copy()
        ch.xyz[1, 0] += [0.0, 0.005, 0.0]                   # drifted 5 mm before it is lost
        ch.xyz[2:, 0] = np.nan                               # lost in frame 2
        ch.xyz[4:, 5] += [0.0, 0.004, 0.0]                  # a carrier slides 4 mm off, slowly
        ch.xyz[4:, 5] += np.arange(rows - 4)[:, None] * [0.0, 0.002, 0.0]
        ch.carriers = np.full((N, 8), -1)
        ch.pred_xyz = np.full((N, 3), np.nan)
        ch.pred_var = np.zeros(N)
        ch.status = np.zeros(N, np.int64)
        ch.pending = np.zeros(N, np.int64)
        ch.paused = np.zeros(N, bool)
        ch.pause_row = np.zeros(N, np.int64)
        ch.alive = np.ones(N, bool)
        lost = np.zeros(N, bool)
        lost[0] = True
        ch._pause(2, lost)
        assert (ch.carriers[0] > 0).sum() == 8 and ch.paused[0]
        idx = np.array([0])
        for row in range(2, rows):
            step = ch._carrier_steps(row, idx)
            carried = np.sum(np.isfinite(step[..., 0]), axis=1) >= 3
            if carry == "rigid":
                ch._rigid_prediction(row, idx, step, carried)
            else:
                from mocaplab.tracking.tracker import _robust_step
                med, spread2 = _robust_step(step)
                ch.pred_xyz[idx] += med
                ch.pred_var[idx] += spread2
            pred[carry, row], var[carry, row] = ch.pred_xyz[0].copy(), ch.pred_var[0]
    err = {k: np.linalg.norm(pred[k] - truth[k[1], 0]) for k in pred}
    for row in (3, rows - 1):
        assert err["rigid", row] < 0.0025                        # the noise of a few points
        assert err["step", row] > 0.004                          # its drift carried on
        assert err["rigid", row] < 3 * np.sqrt(var["rigid", row])  # honest
        assert np.sqrt(var["rigid", row]) > sigma                # ... and not the noise alone
    assert err["rigid", 3] > 1e-5                                # noise: not exact
    assert var["rigid", rows - 1] < 2.0 * var["rigid", 3]       # does not grow with the wait
    with pytest.raises(ConfigError, match="carry"):
        TrackingConfig(carry="median")
    for bad in (0.0, -1.0, np.inf, True):
        with pytest.raises(ConfigError, match="resume_sigma0"):
            TrackingConfig(resume_sigma0=bad)
    with pytest.raises(ConfigError, match="resume_rays"):
        TrackingConfig(resume_rays=1)


def test_a_carrier_taken_by_another_surface_carries_no_more():
    """Carriers whose step jumps beyond a body's acceleration are dropped for good."""
    from mocaplab.tracking.tracker import _Chunk

    ch = _Chunk.__new__(_Chunk)
    ch.cfg, ch.fps = TrackingConfig(), 50.0
    rows, N = 5, 9
    g = np.random.default_rng(3)
    walk = np.array([0.01, 0.0, 0.0])                       # 0.5 m/s, steady
    ch.xyz = np.cumsum(np.broadcast_to(walk, (rows, N, 3)), axis=0) + g.normal(0, 0.01, (1, N, 3))
    ch.xyz[:, 0] = np.nan                                   # point 0: paused, carried by 1..8
    ch.xyz[3:, [1, 2]] += np.array([0.07, 0.0, 0.0]) * np.arange(1, 3)[:, None, None]  # dragged
    ch.carriers = np.full((N, 8), -1)
    ch.carriers[0] = np.arange(1, 9)
    step = ch._carrier_steps(3, np.array([0]))
    # 1 and 2 jumped by 7 cm in one step at 50 fps: 175 m/s^2, beyond 120
    assert np.isnan(step[0, :2]).all() and np.allclose(step[0, 2:], walk)
    assert list(ch.carriers[0]) == [-1, -1, 3, 4, 5, 6, 7, 8]
    step = ch._carrier_steps(4, np.array([0]))              # and they stay out
    assert np.isnan(step[0, :2]).all() and np.allclose(step[0, 2:], walk)
    ch.cfg = TrackingConfig(carry_acceleration=1000.0)      # a looser limit keeps them
    ch.carriers[0] = np.arange(1, 9)
    assert np.isfinite(ch._carrier_steps(3, np.array([0]))).all()
    with pytest.raises(ConfigError, match="carry_acceleration"):
        TrackingConfig(carry_acceleration=0.0)


def _model_error_reference(d, cov, line_cov=None):
    out = np.zeros((len(d), 2, 2))
    for n in range(len(d)):
        dn = d[n]
        if line_cov is not None:
            w, V = np.linalg.eigh(line_cov[n])
            v = V[:, np.argmax(w)]
            dn = v * (dn @ v)
        length = np.linalg.norm(dn)
        if length == 0:
            continue
        u = dn / length
        out[n] = max(0.0, length**2 - u @ cov[n] @ u) * np.outer(u, u)
    return out


def test_model_error_is_what_two_matches_differ_by_beyond_their_sigmas():
    from mocaplab.tracking.tracker import _model_error

    rng = np.random.default_rng(8)
    N, s = 20000, 0.1
    cov = np.tile(np.eye(2) * s**2, (N, 1, 1))
    honest = rng.normal(0, s, (N, 2))
    line = np.array([np.cos(0.3), np.sin(0.3)])
    line_cov = np.tile(np.outer(line, line) * s**2, (N, 1, 1))
    for d, lc in ((honest, None), (honest + [0.5, 0.0], None), (honest, line_cov)):
        assert np.allclose(_model_error(d, cov, lc), _model_error_reference(d, cov, lc),
                           rtol=1e-10, atol=1e-15)
    # honest differences: only their tail, E[(chi2_2 - 1)+] = 2 exp(-1/2) = 1.213 of the variance
    added = np.trace(_model_error(honest, cov), axis1=1, axis2=2)
    assert 1.15 < added.mean() / s**2 < 1.28 and np.mean(added == 0) > 0.3
    # a model error of 0.5 px between them shows as its square, along its direction
    m = _model_error(honest + [0.5, 0.0], cov).mean(0)
    assert 0.24 < m[0, 0] < 0.28 and abs(m[0, 1]) < 0.005 and m[1, 1] < 1.2 * s**2
    # a check as noisy as the difference adds nothing; across a constrained match's line nothing
    assert not _model_error(honest + [0.5, 0.0], np.tile(np.eye(2) * 4.0, (N, 1, 1))).any()
    normal = np.array([-line[1], line[0]])
    across = _model_error(np.outer(np.full(N, 0.5), normal) + 0.0 * honest, cov, line_cov)
    assert np.abs(across).max() < 1e-12


def _own_weights_reference(labels, depth, own, zc, limit, centre, lin, half, min_share):
    H, W = labels.shape
    P = 2 * half + 1
    out = np.zeros((len(own), P, P))
    for n in range(len(own)):
        for r in range(P):
            for c in range(P):
                u, v = c - half, r - half
                x = centre[n, 0] + lin[n, 0, 0] * u + lin[n, 0, 1] * v
                y = centre[n, 1] + lin[n, 1, 0] * u + lin[n, 1, 1] * v
                xi, yi = int(np.rint(x)), int(np.rint(y))
                if 0 <= xi < W and 0 <= yi < H and labels[yi, xi] == own[n] \
                        and abs(depth[yi, xi] - zc[n]) <= limit[n]:
                    out[n, r, c] = 1.0
        if own[n] < 0 or out[n].mean() < min_share:
            out[n] = 1.0
    return out


def test_own_surface_weights_match_a_plain_reference():
    from mocaplab.tracking.tracker import _own_weights

    rng = np.random.default_rng(4)
    H, W = 40, 50
    labels = np.kron(rng.integers(-1, 3, (H // 5, W // 5)), np.ones((5, 5), int))  # blocks
    depth = np.where(labels >= 0, 2.0 + 0.01 * rng.normal(size=(H, W)), np.nan)
    M = 60
    centre = rng.uniform([-3, -3], [W + 3, H + 3], (M, 2))
    lin = np.eye(2) + rng.normal(0, 0.3, (M, 2, 2))
    own = rng.integers(-1, 3, M)
    zc = 2.0 + 0.01 * rng.normal(size=M)
    limit = rng.uniform(0.002, 0.03, M)
    for share in (0.3, 0.0):
        got = _own_weights(labels, depth, own, zc, limit, centre, lin, 3, share)
        assert np.array_equal(got, _own_weights_reference(labels, depth, own, zc, limit, centre,
                                                          lin, 3, share))
    assert 0.1 < got.mean() < 0.9  # both kinds of pixel


def test_first_surfaces_split_an_arm_from_the_torso_behind_it():
    from mocaplab.camera import Camera, Rig
    from mocaplab.geometry import intersect
    from mocaplab.tracking import first_surfaces
    from mocaplab.tracking.tracker import _own_weights

    # a torso plane at 3 m and an arm (a band 12 px wide) 0.2 m in front of it, on a 1-px grid
    W, H, f = 120, 90, 900.0
    rig = Rig([Camera(f"c{i}", W, H, f, f, (W - 1) / 2, (H - 1) / 2, tvec=(-0.3 * (i - 1), 0, 0))
               for i in range(3)])
    ys, xs = np.mgrid[5:85, 5:115]
    txy = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    arm = np.abs(txy[:, 0] - 60) < 6
    z = np.where(arm, 2.8, 3.0)
    X = np.concatenate([(txy - [rig[1].cx, rig[1].cy]) / f * z[:, None], z[:, None]], 1) \
        - np.asarray(rig[1].tvec)
    xy = np.stack([c.project(X) for c in rig])
    labels, depth = first_surfaces(rig, xy, 1, (H, W))
    assert np.allclose(intersect(rig, xy).xyz, X, atol=1e-9)
    lab = labels[ys.ravel(), xs.ravel()]
    left, right = ~arm & (txy[:, 0] < 60), ~arm & (txy[:, 0] > 60)  # the arm parts the torso
    assert [len(np.unique(lab[m])) for m in (arm, left, right)] == [1, 1, 1]
    assert len({lab[arm][0], lab[left][0], lab[right][0]}) == 3
    assert (labels[:4] == -1).all() and (labels[4, 5:115] >= 0).all()  # spread 1.5 spacings
    assert np.allclose(depth[ys.ravel(), xs.ravel()], z)
    # a torso point beside the arm weighs the torso only; an arm point the arm only
    pts = np.array([[52.0, 40.0], [60.0, 40.0]])
    own = labels[40, [52, 60]]
    w = _own_weights(labels, depth, own, np.array([3.0, 2.8]), np.full(2, 6 * 3.0 / f), pts,
                     np.tile(np.eye(2), (2, 1, 1)), 6, 0.4)
    cols = np.arange(-6, 7) + pts[:, :1]
    assert np.array_equal(w[0].all(axis=0), np.abs(cols[0] - 60) >= 6)
    assert np.array_equal(w[1].all(axis=0), np.abs(cols[1] - 60) < 6)


def _band_over_a_wall(rng, frames=5, W=200, H=120, f=300.0, noise=2.0):
    """A static textured wall at 2 m and, 0.25 m in front of it, a textured vertical band
    10 cm wide (an arm before the torso) sliding left by 12 mm (2 px) a frame; three cameras
    0.2 m apart.  Returns the images, the rig, the band's centre (world x) in every frame, its
    half width, its depth and the wall's."""
    from mocaplab.camera import Camera, Rig
    from mocaplab.testing import wave_texture

    wall, front, half_w = 2.0, 1.75, 0.05
    cams = [Camera(f"c{i}", W, H, f, f, (W - 1) / 2, (H - 1) / 2, tvec=(-(i - 1) * 0.2, 0, 0))
            for i in range(3)]
    tw, tb = wave_texture(rng, fmax=0.2), wave_texture(rng, fmax=0.2)
    centre = [0.02 - 0.012 * k for k in range(frames)]  # the band's centre, world x
    ys, xs = np.mgrid[0:H, 0:W].astype(float)
    images = np.empty((frames, 3, H, W))
    for k in range(frames):
        for c, cam in enumerate(cams):
            xf = (xs - cam.cx) / f * front - cam.tvec[0]
            on = np.abs(xf - centre[k]) < half_w
            xw = (xs - cam.cx) / f * wall - cam.tvec[0]
            y_f, y_w = (ys - cam.cy) / f * front, (ys - cam.cy) / f * wall
            images[k, c] = np.where(on, tb((xf - centre[k]) / (front / f), y_f / (front / f)),
                                    tw(xw / (wall / f), y_w / (wall / f)))
    images += rng.normal(0, noise, images.shape)
    return images, Rig(tuple(cams)), np.array(centre), half_w, front, wall


def test_own_surface_tracks_a_wall_beside_an_arm_sliding_over_it():
    rng = np.random.default_rng(12)
    images, rig, centre, half_w, front, wall = _band_over_a_wall(rng)
    cam, f = rig[1], rig[1].fx
    ys, xs = np.mgrid[20:100:2, 30:170:2]
    txy = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    xf = (txy[:, 0] - cam.cx) / f * front
    on = np.abs(xf - centre[0]) < half_w
    z = np.where(on, front, wall)
    X = np.concatenate([(txy - [cam.cx, cam.cy]) / f * z[:, None], z[:, None]], 1)
    xy0 = np.stack([c.project(X) for c in rig])
    truth = np.repeat(X[None], len(images), axis=0)
    truth[:, on, 0] += (centre - centre[0])[:, None]
    # wall points whose patch (13 px) reaches the band in the template image, never covered
    xw = (txy[:, 0] - cam.cx) / f * wall
    gap = (np.abs(xw - centre[0] * wall / front) - half_w * wall / front) * f / wall  # px
    near = ~on & (gap > 0.5) & (gap < 6) & (txy[:, 0] > cam.cx)  # to the right: uncovered
    assert near.sum() > 60
    errs = {}
    for own in (True, False):
        tr = track(images, rig, xy0, template=1, fps=25.0,
                   config=TrackingConfig(own_surface=own, pause=0))
        e = np.linalg.norm(tr.xyz - truth, axis=-1)[1:, near]
        errs[own] = (np.sqrt(np.nanmean(e**2)), np.isfinite(e).mean())
    (rms_on, kept_on), (rms_off, kept_off) = errs[True], errs[False]
    # 1 px of disparity over 0.2 m at 2 m is 67 mm of depth; without the weights the band
    # drags the patches (measured: 2.5 mm and 94 % kept with them, 11.8 mm and 41 % without)
    assert 0.0005 < rms_on < 0.005 and rms_on < 0.4 * rms_off, errs
    assert kept_on > 0.85 and kept_on > kept_off + 0.3, errs


def test_surface_maps_stored_in_a_dataset_travel_as_their_path(tmp_path):
    """A chunk's task carries a window of the maps: their pixels from maps in memory, the
    dataset and path of stored maps (read where the task runs), with the same trajectories."""
    import pickle

    from mocaplab.dataset import Dataset
    from mocaplab.errors import DatasetError, ShapeError
    from mocaplab.tracking import SurfaceMaps

    rng = np.random.default_rng(12)
    images, rig, centre, half_w, front, wall = _band_over_a_wall(rng, frames=3)
    cam, f = rig[1], rig[1].fx
    ys, xs = np.mgrid[20:100:2, 30:170:2]
    txy = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    z = np.where(np.abs((txy[:, 0] - cam.cx) / f * front - centre[0]) < half_w, front, wall)
    X = np.concatenate([(txy - [cam.cx, cam.cy]) / f * z[:, None], z[:, None]], 1)
    xy0 = np.stack([c.project(X) for c in rig])
    config = TrackingConfig(chunk=700)
    assert config.own_surface
    maps = SurfaceMaps.measure(rig, xy0, 1, images.shape[2:])
    ds = Dataset(tmp_path / "ds")
    stored = maps.store(ds, "results/tracking/surfaces/frame-00000")
    some = xy0[1, :700]
    here, there = maps.window(some, config), stored.window(some, config)
    assert len(pickle.dumps(there)) < 2_000 < 20_000 < len(pickle.dumps(here))
    a, b = here.load(), pickle.loads(pickle.dumps(there)).load()
    assert a[2] == b[2] and np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1],
                                                                          equal_nan=True)
    assert a[0].size < 0.7 * maps.labels.size  # a window, not the whole image
    runs = [track(images, rig, xy0, template=1, fps=25.0, config=config, surface=m)
            for m in (None, maps, stored)]
    for other in runs[1:]:
        assert np.array_equal(runs[0].xyz, other.xyz, equal_nan=True)
    assert runs[0].tracked[-1].mean() > 0.8
    with pytest.raises(ShapeError, match="template image's size"):
        track(images[:, :, :60], rig, xy0, template=1, config=config, surface=maps)
    ds.remove_arrays("results/tracking/surfaces/frame-00000")
    with pytest.raises(DatasetError, match="frame-00000.npz"):
        pickle.loads(pickle.dumps(there)).load()


# -- filters against the neighbours ---------------------------------------------------------------
def _surface_field(rng, T=12, shape=(30, 40), noise=0.0005):
    """A curved patch of skin sampled on a template-image grid (4 mm across, 8 mm down a
    pixel, as the studio's fields) moving rigidly: translating at 1.2 m/s and turning at
    2 rad/s about a vertical axis; positions with ``noise`` metres of scatter and honest
    covariances."""
    H, W = shape
    v, u = np.mgrid[0:H, 0:W].astype(float)
    uv = np.stack([u.ravel() + 200, v.ravel() + 100], 1)
    X0 = np.stack([u.ravel() * 0.004, v.ravel() * 0.008,
                   3.0 + 0.05 * np.sin(u.ravel() / 9.0) + 0.03 * np.cos(v.ravel() / 7.0)], 1)
    X0 -= X0.mean(0)
    N = len(X0)
    dt = 1 / 25.0
    X = np.empty((T, N, 3))
    for k in range(T):
        a = 2.0 * k * dt
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        X[k] = X0 @ R.T + [1.2 * k * dt, 0.0, 0.0]
    X += rng.normal(0, noise, X.shape)
    cov = np.tile(np.eye(3) * noise**2, (T, N, 1, 1))
    xy = np.full((T, 2, N, 2), np.nan)
    xy[:, 0] = uv
    return Trajectories(X, cov, xy, np.ones((T, N)), np.zeros(N, np.int64), np.arange(T), 25.0,
                        0)


def _planted(tr, idx, rows, offset):
    X = tr.xyz.copy()
    for n, k in zip(idx, rows, strict=True):
        X[k:, n] += offset
    return replace(tr, xyz=X)


def test_born_filter_removes_points_measured_off_the_surface():
    rng = np.random.default_rng(22)
    tr = _surface_field(rng)
    bad = rng.choice(len(tr), 15, replace=False)
    planted = _planted(tr, bad, np.zeros(15, int), [0.0, 0.0, 0.025])  # 25 mm in depth, born so
    flagged = born_outliers(planted)
    assert set(np.nonzero(flagged)[0]) == set(bad.tolist())
    out, rep = filter_trajectories(planted)
    assert rep.born_removed == 15 and (out.status[bad] == FILTER_BORN).all()
    assert not out.tracked[:, bad].any()
    # 6 mm off passes: below the floor, within the noise of a neighbourhood
    assert not born_outliers(_planted(tr, bad, np.zeros(15, int), [0.0, 0.0, 0.006])).any()


def test_points_found_again_off_the_surface_are_cut_where_they_are_found():
    rng = np.random.default_rng(23)
    tr = _surface_field(rng)
    # points on a coarse lattice of the 30 x 40 grid, so that no two share a neighbourhood
    v, u = np.mgrid[3:30:5, 3:40:5]
    lost = rng.permutation((v * 40 + u).ravel())
    wrong, right = lost[:15], lost[15:]
    X = tr.xyz.copy()
    X[4:6, lost] = np.nan                        # lost in rows 4-5, found again in row 6
    X[6:, wrong] += [0.0, 0.0, 0.04]             # ... 40 mm off in depth, or where they are
    gapped = replace(tr, xyz=X)
    flagged = found_again_outliers(gapped)
    assert set(np.nonzero(flagged.any(0))[0]) == set(wrong.tolist())
    assert np.all(np.nonzero(flagged)[0] == 6)
    assert not born_outliers(gapped).any()       # their first positions are fine
    out, rep = filter_trajectories(gapped)
    assert (out.status[wrong] == FILTER_BORN).all() and rep.born_truncated >= 15
    assert out.tracked[:4, wrong].all() and not out.tracked[6:, wrong].any()
    assert out.tracked[6:, right].all()
    near = X.copy()
    near[6:, wrong] += [0.0, 0.0, 0.006 - 0.04]  # 6 mm off passes, below the floor
    assert not found_again_outliers(replace(tr, xyz=near)).any()
    # the drift filter looks past a gap: a point that slides after it is found again is cut
    slide = replace(tr, xyz=tr.xyz.copy())
    slide.xyz[4:6, lost] = np.nan
    slide.xyz[6:, lost] += np.arange(1, tr.n_frames - 5)[:, None, None] * [0.008, 0.0, 0.0]
    cut = drift_outliers(slide)
    assert cut[6:, lost].any(0).mean() > 0.9


@pytest.mark.parametrize("q", [0.0, 10.0, 25.0, 50.0, 75.0, 99.5, 100.0])
def test_row_percentiles_are_numpys_nanpercentile_bit_for_bit(q):
    import warnings

    from mocaplab.tracking.filters import nanpercentile_rows

    rng = np.random.default_rng(int(q * 10))
    for k in (1, 2, 3, 4, 7, 12):
        a = rng.normal(size=(500, k)) * rng.choice([1e-3, 1.0, 1e3], size=(500, 1))
        a[rng.random(a.shape) < 0.35] = np.nan   # rows with no number, one, or several
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the all-NaN rows
            ref = np.array([np.nanpercentile(row, q) for row in a])  # one row at a time
        got = nanpercentile_rows(a, q)
        empty = np.isnan(a).all(1)
        assert np.array_equal(np.isnan(got), empty) and (empty.any() or k > 2)
        assert np.array_equal(got, ref, equal_nan=True), (k, q)
    with pytest.raises(ValueError, match="a: expected a 2-D array"):
        nanpercentile_rows(np.zeros(3), q)


def test_jump_filter_truncates_a_step_off_the_neighbours_step():
    rng = np.random.default_rng(23)
    tr = _surface_field(rng)
    bad = rng.choice(len(tr), 20, replace=False)
    at = rng.integers(3, 10, 20)
    planted = _planted(tr, bad, at, [0.0, 0.018, 0.0])     # the median slip of the studio
    got = jump_outliers(planted)
    rows, cols = np.nonzero(got)
    assert set(cols.tolist()) == set(bad.tolist())
    first = {n: r for r, n in sorted(zip(rows.tolist(), cols.tolist(), strict=True), reverse=True)}
    assert all(first[n] == k for n, k in zip(bad, at, strict=True))
    out, rep = filter_trajectories(planted, FilterConfig(uniformity=False, drift=False))
    assert rep.jump_truncated + rep.jump_removed == 20
    assert np.all(out.last[bad] == at - 1) and (out.status[bad] == FILTER_JUMP).all()
    good = np.setdiff1d(np.arange(len(tr)), bad)
    assert np.array_equal(out.xyz[:, good], planted.xyz[:, good])
    # covariances ten times too small: the frame's variance factor absorbs it
    from dataclasses import replace

    assert np.array_equal(jump_outliers(replace(planted, cov=planted.cov / 100.0)), got)
    # without the floor, a tight test flags the noise and the turn's spread of steps (they
    # were there); the default floor and k flag none of the unplanted points
    loose = jump_outliers(tr, FilterConfig(jump_min_m=1e-6, jump_k_sigma=2.0))
    assert 0.05 < loose.mean() < 0.5
    assert not jump_outliers(tr).any()



def test_trajectories_without_covariances_are_filtered_without_the_jump_test():
    # positions from elsewhere (another tracker, truth) carry zero covariances: the jump
    # filter's chi test cannot be taken (np.linalg.solve raised "Singular matrix"), the rest can
    tr, _, _ = _field_with_slips(np.random.default_rng(3), jump=0.05)
    bare = replace(tr, cov=np.zeros_like(tr.cov))
    assert not jump_outliers(bare).any()
    got, rep = filter_trajectories(bare)
    want, want_rep = filter_trajectories(bare, FilterConfig(jump=False))
    assert np.array_equal(got.xyz, want.xyz, equal_nan=True) and rep == want_rep
    assert got.tracked.sum() < bare.tracked.sum()      # the slips are still cut


def _jump_reference(tr, cfg):
    """Plain loops: every point's step against the median step of its nearest neighbours."""
    T, N = tr.xyz.shape[:2]
    out = np.zeros((T, N), bool)
    for t in range(1, T):
        idx = [n for n in range(N) if tr.tracked[t, n] and tr.tracked[t - 1, n]]
        z, d_norm = {}, {}
        for n in idx:
            dist = [np.linalg.norm(tr.xyz[t - 1, j] - tr.xyz[t - 1, n]) for j in idx]
            near = [idx[j] for j in np.argsort(dist, kind="stable")[1:cfg.jump_neighbours + 1]]
            med = np.median([tr.xyz[t, j] - tr.xyz[t - 1, j] for j in near], axis=0)
            d = tr.xyz[t, n] - tr.xyz[t - 1, n] - med
            S = tr.cov[t, n] + tr.cov[t - 1, n]
            z[n] = np.sqrt(d @ np.linalg.inv(S) @ d)
            d_norm[n] = np.linalg.norm(d)
        f = np.median(list(z.values())) / 1.5382
        for n in idx:
            out[t, n] = z[n] > cfg.jump_k_sigma * f and d_norm[n] > cfg.jump_min_m
    return out


def test_jump_outliers_match_a_plain_reference():
    rng = np.random.default_rng(24)
    tr = _surface_field(rng, T=5, shape=(8, 10))
    planted = _planted(tr, [3, 17, 40], [2, 3, 4], [0.02, 0.0, 0.01])
    cfg = FilterConfig(jump_neighbours=6)
    got = jump_outliers(planted, cfg)
    assert np.array_equal(got, _jump_reference(planted, cfg))
    assert got[2, 3] and got[3, 17] and got[4, 40]


def test_drift_filter_truncates_a_point_sliding_over_the_surface():
    rng = np.random.default_rng(25)
    tr = _surface_field(rng, T=16)
    bad = rng.choice(len(tr), 12, replace=False)
    X = tr.xyz.copy()
    slide = 0.003 * np.maximum(np.arange(16) - 2, 0)            # 3 mm a frame from frame 3 on
    X[:, bad] += slide[:, None, None] * np.array([0.0, 1.0, 0.0])
    from dataclasses import replace

    planted = replace(tr, xyz=X)
    out, rep = filter_trajectories(planted, FilterConfig(uniformity=False, jump=False))
    assert rep.drift_truncated + rep.drift_removed == 12
    assert (out.status[bad] == FILTER_DRIFT).all()
    # cut once the upper quartile of the distances' changes (about 0.9 of the slide) passes
    # the limit
    reached = slide[out.last[bad] + 1]
    limit = FilterConfig().drift_max_m
    assert np.all((reached > limit) & (reached < 2.4 * limit))
    assert np.median(reached) < 1.8 * limit
    good = np.setdiff1d(np.arange(len(tr)), bad)
    assert np.array_equal(out.xyz[:, good], planted.xyz[:, good])
