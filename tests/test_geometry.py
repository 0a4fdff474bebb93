import numpy as np
import pytest

from mocaplab.camera import Camera, Rig
from mocaplab.errors import ShapeError
from mocaplab.geometry import fundamental_from_cameras, intersect


def ring_rig(n=3, radius=3.5, dist=(-0.1, 0.05, 1e-4, -2e-4, 0.0)):
    cams = []
    for i in range(n):
        a = np.deg2rad(-30 + 60 * i / max(n - 1, 1))
        c = np.array([radius * np.sin(a), -radius * np.cos(a), 1.0])
        f = -c / np.linalg.norm(c)
        r = np.cross(f, [0, 0, 1.0])
        r /= np.linalg.norm(r)
        d = np.cross(f, r)
        R = np.stack([r, d, f])
        cams.append(Camera.from_matrices(f"c{i}", (768, 576), [[900, 0, 384], [0, 900, 288],
                                                                [0, 0, 1]], dist, R, -R @ c))
    return Rig(tuple(cams))


def test_intersection_is_exact_for_perfect_rays(rng):
    rig = ring_rig(4)
    X = rng.uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 1.8], (300, 3))
    xy = rig.project(X)
    xy[0, :100] = np.nan  # seen by three cameras
    xy[1, 100:150] = np.nan
    xy[2, 100:150] = np.nan  # seen by two
    res = intersect(rig, xy)
    assert res.success.all()
    assert np.max(np.abs(res.xyz - X)) < 1e-9
    assert np.nanmax(np.abs(res.residuals)) < 1e-7
    assert np.array_equal(res.n_views[:100], np.full(100, 3))
    assert np.array_equal(res.n_views[100:150], np.full(50, 2))
    assert np.isnan(res.residuals[0, :100]).all()


def test_too_few_views_is_a_result_not_an_error(rng):
    rig = ring_rig(3)
    X = rng.uniform(-0.3, 0.3, (10, 3)) + [0, 0, 1]
    xy = rig.project(X)
    xy[1:, :4] = np.nan
    res = intersect(rig, xy)
    assert not res.success[:4].any() and res.success[4:].all()
    assert np.isnan(res.xyz[:4]).all()


def test_reported_precision_matches_scatter(rng):
    rig = ring_rig(3)
    X = np.array([0.1, -0.05, 1.1])
    sigma = 0.5
    truth = rig.project(X[None])  # (C, 1, 2)
    trials = 3000
    xy = np.repeat(truth, trials, axis=1) + rng.normal(0, sigma, (3, trials, 2))
    res = intersect(rig, xy, sigma_px=sigma)
    empirical = np.std(res.xyz - X, axis=0)
    predicted = np.sqrt(np.mean(res.std**2, axis=0))
    assert np.all(np.abs(predicted / empirical - 1) < 0.3)
    # the lower bound proves noise was there: mm-level scatter at 3.5 m
    assert np.all(empirical > 1e-4)
    # a-posteriori sigma0 estimates the injected noise
    assert 0.8 * sigma < np.sqrt(np.mean(res.sigma0**2)) < 1.2 * sigma


def test_intersection_checks_shapes():
    with pytest.raises(ShapeError, match=r"expected shape \(3, N, 2\)"):
        intersect(ring_rig(3), np.zeros((2, 5, 2)))


def test_fundamental_matrix_epipolar_constraint(rng):
    rig = ring_rig(2, dist=(0, 0, 0, 0, 0))
    X = rng.uniform(-0.5, 0.5, (50, 3)) + [0, 0, 1]
    a, b = rig.project(X)
    F = fundamental_from_cameras(rig[0], rig[1])
    ha = np.concatenate([a, np.ones((50, 1))], 1)
    hb = np.concatenate([b, np.ones((50, 1))], 1)
    lines = ha @ F.T
    dist = np.abs(np.sum(hb * lines, 1)) / np.linalg.norm(lines[:, :2], axis=1)
    assert dist.max() < 1e-6
