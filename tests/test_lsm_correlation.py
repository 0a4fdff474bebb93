"""Honest shift covariance of LSM under spatially correlated residuals, against plain references."""

import numpy as np
import pytest
from scipy.ndimage import map_coordinates, spline_filter

from mocaplab.lsm import LSMConfig, match
from mocaplab.lsm.correlation import LAGS, MAX_R, correlated_products, lag_one
from mocaplab.testing import correlated_noise, correlated_pair, warped_pair

A0 = np.array([[1.06, 0.05], [-0.04, 0.95]])
C0 = np.array([2.3, -1.4])


def reference_lag_one(v, wk, P):
    """Neighbour correlations along x and y, written plainly on the (P, P) patch."""
    V, M = v.reshape(P, P), wk.reshape(P, P) > 0
    out = []
    for a, b, ma, mb in ((V[:, :-1], V[:, 1:], M[:, :-1], M[:, 1:]),
                         (V[:-1], V[1:], M[:-1], M[1:])):
        both = ma & mb
        den = 0.5 * np.sum(a[both] ** 2 + b[both] ** 2)
        r = np.sum(a[both] * b[both]) / den if den > 0 else 0.0
        out.append(min(max(r, 0.0), MAX_R))
    return tuple(out)


def reference_correlation_matrix(P, rx, ry):
    """The (n, n) correlation matrix ``rx^(dx^2) ry^(dy^2)`` of the patch pixels, |dx|, |dy| <= LAGS."""
    y, x = np.divmod(np.arange(P * P), P)
    dx = np.abs(x[:, None] - x[None, :])
    dy = np.abs(y[:, None] - y[None, :])
    R = np.power(rx, dx**2) * np.power(ry, dy**2)
    return np.where((dx <= LAGS) & (dy <= LAGS), R, 0.0)


def test_lag_one_agrees_with_the_plain_reference(rng):
    P = 13
    for blur in (0.0, 0.8, 2.0):
        v = correlated_noise(rng, (P, P), sigma=3.0, blur=blur).ravel()
        wk = (rng.uniform(size=P * P) > 0.2).astype(float)
        assert np.allclose(lag_one(v, wk, P), reference_lag_one(v, wk, P), atol=1e-12)
    ramp = np.tile(np.arange(P, dtype=float), P)  # perfectly smooth: capped at MAX_R
    assert lag_one(ramp - ramp.mean(), np.ones(P * P), P)[0] == MAX_R
    alternating = (-1.0) ** np.arange(P * P)  # negative correlations count as none
    assert lag_one(alternating, np.ones(P * P), P) == (0.0, 0.0)


def test_correlated_products_agree_with_the_explicit_matrix(rng):
    P = 11
    for rx, ry in ((0.0, 0.0), (0.78, 0.3), (0.95, 0.9)):
        cw = np.zeros((4, P * P))
        cw[:2] = rng.normal(size=(2, P * P))
        C = cw[:2].copy()
        R = reference_correlation_matrix(P, rx, ry)
        m = correlated_products(cw, P, rx, ry)
        ref = C @ R @ C.T
        assert np.allclose(m, (ref[0, 0], ref[0, 1], ref[1, 1]), rtol=1e-12)


def reference_covariance(T, S, t, p, half=6):
    """Gruen's shift covariance at the solution ``p`` of one point, written plainly.

    The forward design matrix (8 columns, central-difference search
    gradients) of the patch, the residuals and sigma0 (n - 8 degrees of
    freedom), the shift rows ``C`` of ``(A^T A)^-1 A^T``; returns the white
    ``sigma0^2 C C^T`` and the correlated ``sigma0^2 C R C^T`` (2, 2).
    """
    cT, cS = spline_filter(T, order=3, mode="mirror"), spline_filter(S, order=3, mode="mirror")

    def sample(coef, x, y):
        return map_coordinates(coef, [y, x], order=3, prefilter=False, mode="mirror")

    P = 2 * half + 1
    d = np.arange(-half, half + 1, dtype=float)
    py, px = np.meshgrid(d, d, indexing="ij")
    px, py = px.ravel(), py.ravel()
    gT = sample(cT, t[0] + px, t[1] + py)
    X, Y = p[0] + p[1] * px + p[2] * py, p[3] + p[4] * px + p[5] * py
    h = 1e-4
    g = sample(cS, X, Y)
    gx = (sample(cS, X + h, Y) - sample(cS, X - h, Y)) / (2 * h)
    gy = (sample(cS, X, Y + h) - sample(cS, X, Y - h)) / (2 * h)
    r1 = p[7]
    A = np.stack([r1 * gx, r1 * gx * px, r1 * gx * py, r1 * gy, r1 * gy * px, r1 * gy * py,
                  np.ones_like(g), g], 1)
    v = gT - (p[6] + r1 * g)
    s2 = v @ v / (len(v) - 8)
    C = np.linalg.solve(A.T @ A, A.T)[[0, 3]]
    rx, ry = reference_lag_one(v, np.ones_like(v), P)
    return s2 * C @ C.T, s2 * C @ reference_correlation_matrix(P, rx, ry) @ C.T


def _points(rng, n, size=400):
    t = np.stack([rng.uniform(20, size - 20, n), rng.uniform(20, size - 20, n)], 1)
    gt = t @ A0.T + C0
    keep = np.all((gt > 20) & (gt < size - 20), axis=1)
    return t[keep], gt[keep]


def test_covariance_agrees_with_the_plain_reference(rng):
    """The kernel's covariance (inverse compositional, template gradients) is Gruen's
    forward one with the correlation, up to the gradients being taken in the other image
    (without the round trip's model-error term, which tests/test_lsm.py checks)."""
    T, S = correlated_pair(rng, A0, C0, gain=0.9, offset=12.0, noise=2.0, blur=1.0, size=(160, 160))
    t, gt = _points(rng, 40, 160)
    r = match(T, S, t, gt + rng.uniform(-1, 1, gt.shape),
              config=LSMConfig(model="affine", tol=1e-5, round_trip=False))
    assert r.success.all()
    ratios = []
    for i in range(len(t)):
        white, corr = reference_covariance(T, S, t[i], r.params[i])
        assert np.all(np.linalg.eigvalsh(r.cov_xy[i]) > 0)
        assert np.allclose(r.cov_xy[i], corr, rtol=0.2, atol=0.1 * np.sqrt(corr[0, 0] * corr[1, 1]))
        ratios.append(np.trace(corr) / np.trace(white))
    assert np.median(ratios) > 2.0  # the correlation was there and widened the covariance


@pytest.mark.parametrize("model", ["affine", "quadratic"])
def test_cov_xy_is_consistent_with_std_xy(rng, model):
    T, S = warped_pair(rng, A0, C0, noise=2.0, size=(200, 200))
    t, gt = _points(rng, 200, 200)
    lines = np.tile([0.6, 0.8, 0.0], (len(t), 1))
    lines[:, 2] = -(gt @ [0.6, 0.8])
    for epi in (None, lines):
        r = match(T, S, t, gt + 0.3, epipolar=epi, config=LSMConfig(model=model))
        ok = r.success
        assert ok.mean() > 0.95
        cov = r.cov_xy[ok]
        assert np.allclose(np.sqrt(np.diagonal(cov, axis1=1, axis2=2)), r.std_xy[ok], rtol=1e-12)
        assert np.allclose(cov, np.swapaxes(cov, 1, 2))
        assert np.all(np.linalg.det(cov) >= -1e-12 * np.trace(cov, axis1=1, axis2=2) ** 2)
    # constrained: rank one, along the line (direction (0.8, -0.6))
    con = r.cov_xy[r.success]
    assert np.allclose(con @ [0.6, 0.8], 0.0, atol=1e-12)


@pytest.mark.parametrize("model", ["affine", "quadratic"])
@pytest.mark.parametrize("blur", [0.0, 1.0, 1.5])
def test_reported_precision_is_honest_under_correlated_noise(rng, model, blur):
    """Empirical RMS over predicted RMS within 0.7-1.5 for white and correlated noise; the
    uncorrected sigma (Gruen's, white residuals assumed) claims too much when they are correlated."""
    T, S = correlated_pair(rng, A0, C0, gain=0.9, offset=12.0, noise=2.0, blur=blur,
                           size=(400, 400))
    t, gt = _points(rng, 2500)
    r = match(T, S, t, gt + rng.uniform(-1, 1, gt.shape), config=LSMConfig(model=model))
    ok = r.success
    assert ok.mean() > 0.98
    err = r.xy[ok] - gt[ok]
    emp = np.sqrt(np.mean(err**2))
    assert 0.7 < emp / np.sqrt(np.mean(r.std_xy[ok] ** 2)) < 1.5
    if blur > 0:
        idx = np.nonzero(ok)[0][:150]
        white = np.array([reference_covariance(T, S, t[i], r.params[i])[0] for i in idx])
        old = np.sqrt(np.mean(np.diagonal(white, axis1=1, axis2=2)))
        assert np.sqrt(np.mean(err[:150] ** 2)) / old > 1.6
