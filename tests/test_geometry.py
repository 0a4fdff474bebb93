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


def random_covariances(rng, shape, smin, smax):
    """Random anisotropic 2x2 covariances (shape + (2, 2)) with axis sigmas in [smin, smax]."""
    ang = rng.uniform(0, np.pi, shape)
    s = rng.uniform(smin, smax, shape + (2,))
    R = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)],
                 -2)
    return R @ (s[..., :, None] ** 2 * np.eye(2)) @ np.swapaxes(R, -1, -2)


def test_weighted_intersection_propagates_image_covariances(rng):
    rig = ring_rig(3)
    X = np.array([0.1, -0.05, 1.1])
    trials = 4000
    cov = random_covariances(rng, (3,), 0.05, 0.8)  # one anisotropic covariance per camera
    L = np.linalg.cholesky(cov)
    noise = np.einsum("cij,cnj->cni", L, rng.normal(size=(3, trials, 2)))
    xy = np.repeat(rig.project(X[None]), trials, axis=1) + noise
    covs = np.broadcast_to(cov[:, None], (3, trials, 2, 2))
    res = intersect(rig, xy, cov=covs)
    err = res.xyz - X
    empirical = np.cov(err.T)
    predicted = res.cov.mean(axis=0)
    # the propagated covariance explains the scatter, axis by axis and in its correlations
    assert np.all(np.abs(np.sqrt(np.diag(predicted) / np.diag(empirical)) - 1) < 0.1)
    # weighting beats the unweighted intersection of the same rays
    plain = intersect(rig, xy).xyz - X
    assert np.trace(empirical) < 0.9 * np.trace(np.cov(plain.T))
    # sigma0 of unit weight is about 1 when the covariances are right (chi-square, 3 dof)
    assert 0.9 < np.sqrt(np.mean(res.sigma0**2)) < 1.1
    assert np.all(empirical.diagonal() > 1e-8)  # the noise was there


def test_two_rays_that_meet_still_report_their_image_precision():
    rig = ring_rig(3)
    X = np.array([[0.1, -0.05, 1.1]])
    xy = rig.project(X)
    xy[2] = np.nan  # two rays, exactly consistent: no residual to estimate sigma0 from
    plain = intersect(rig, xy)
    assert np.allclose(plain.std, 0.0, atol=1e-9)  # the a-posteriori estimate collapses
    cov = np.broadcast_to(0.1**2 * np.eye(2), (3, 1, 2, 2))
    res = intersect(rig, xy, cov=cov)
    assert np.all(res.std > 1e-5) and np.allclose(res.std, intersect(rig, xy, sigma_px=0.1).std)


def test_weighted_intersection_against_a_general_solver(rng):
    from scipy.optimize import least_squares

    rig = ring_rig(4)
    X = rng.uniform([-0.4, -0.4, 0.3], [0.4, 0.4, 1.6], (20, 3))
    cov = random_covariances(rng, (4, 20), 0.1, 1.0)
    xy = rig.project(X) + rng.normal(0, 0.5, (4, 20, 2))
    xy[0, :5] = np.nan
    res = intersect(rig, xy, cov=cov)
    for n in range(20):
        seen = np.isfinite(xy[:, n, 0])
        Ls = [np.linalg.cholesky(np.linalg.inv(cov[c, n])) for c in np.nonzero(seen)[0]]

        def whitened(p, n=n, seen=seen, Ls=Ls):
            r = [L.T @ (xy[c, n] - rig[c].project(p[None])[0])
                 for L, c in zip(Ls, np.nonzero(seen)[0], strict=True)]
            return np.concatenate(r)

        ref = least_squares(whitened, X[n], xtol=1e-14, ftol=1e-14, gtol=1e-14)
        J = ref.jac
        assert np.allclose(res.xyz[n], ref.x, atol=1e-9)
        assert np.allclose(res.cov[n], np.linalg.inv(J.T @ J), rtol=1e-4, atol=1e-14)


def test_covariances_are_checked():
    rig = ring_rig(3)
    xy = rig.project(np.array([[0.0, 0.0, 1.0]]))
    with pytest.raises(ShapeError, match=r"cov: expected shape \(3, 1, 2, 2\)"):
        intersect(rig, xy, cov=np.ones((3, 1, 2)))
    with pytest.raises(ShapeError, match="positive definite"):
        intersect(rig, xy, cov=np.broadcast_to(-np.eye(2), (3, 1, 2, 2)))
    with pytest.raises(ShapeError, match="finite"):
        intersect(rig, xy, cov=np.full((3, 1, 2, 2), np.nan))
