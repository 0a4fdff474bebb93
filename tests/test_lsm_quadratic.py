"""The second-order geometric model of LSM against truth and a plain Gauss-Newton reference."""

import numpy as np
from scipy.ndimage import map_coordinates, spline_filter

from mocaplab.lsm import LSMConfig, match
from mocaplab.testing import curved_pair


def reference_second_order(T, S, t, start, half=6, iters=60):
    """Gruen's forward-additive Gauss-Newton on the 14 parameters, written plainly.

    ``x' = a0 + a1 x + a2 y + a3 x^2 + a4 x y + a5 y^2`` (likewise y') and ``T =
    r0 + r1 S(x', y')``, from the identity at ``start``; scipy's cubic spline for
    the values, central differences for the gradients.  Returns the parameters
    ``a0..a5, b0..b5, r0, r1`` and whether the shift update fell below 1e-10 px.
    """
    coef_t = spline_filter(T, order=3, mode="mirror")
    coef_s = spline_filter(S, order=3, mode="mirror")

    def sample(coef, x, y):
        return map_coordinates(coef, [y, x], order=3, prefilter=False, mode="mirror")

    d = np.arange(-half, half + 1, dtype=float)
    py, px = np.meshgrid(d, d, indexing="ij")
    px, py = px.ravel(), py.ravel()
    mono = np.stack([np.ones_like(px), px, py, px * px, px * py, py * py], 1)
    g_t = sample(coef_t, t[0] + px, t[1] + py)
    p = np.zeros(14)
    p[[0, 1, 6, 8, 13]] = start[0], 1.0, start[1], 1.0, 1.0
    h = 1e-4
    for _ in range(iters):
        X, Y = mono @ p[:6], mono @ p[6:12]
        g = sample(coef_s, X, Y)
        gx = (sample(coef_s, X + h, Y) - sample(coef_s, X - h, Y)) / (2 * h)
        gy = (sample(coef_s, X, Y + h) - sample(coef_s, X, Y - h)) / (2 * h)
        r1 = p[13]
        A = np.concatenate([r1 * gx[:, None] * mono, r1 * gy[:, None] * mono,
                            np.ones((len(g), 1)), g[:, None]], 1)
        dp = np.linalg.lstsq(A, g_t - (p[12] + r1 * g), rcond=None)[0]
        p += dp
        if np.hypot(dp[0], dp[6]) < 1e-10:
            return p, True
    return p, False


def test_second_order_agrees_with_the_plain_reference(rng):
    T, S, correspond = curved_pair(rng, bend=0.002, noise=0.5)
    t = np.stack([rng.uniform(40, 160, 40), rng.uniform(40, 160, 40)], 1)
    truth = correspond(t)
    start = truth + rng.uniform(-1, 1, truth.shape)
    ref = [reference_second_order(T, S, t[i], start[i]) for i in range(len(t))]
    p = np.array([r[0] for r in ref])
    converged = np.array([r[1] for r in ref])
    tight = match(T, S, t, start, config=LSMConfig(model="quadratic", tol=1e-4))
    default = match(T, S, t, start, config=LSMConfig(model="quadratic"))
    ok = tight.success & default.success & converged
    assert ok.mean() > 0.95
    # the same minimum: the kernel's a0..a2, b0..b2, r0, r1 and a3..a5, b3..b5
    assert np.allclose(tight.params[ok][:, [0, 1, 2, 3, 4, 5]], p[ok][:, [0, 1, 2, 6, 7, 8]],
                       rtol=0, atol=1e-6)
    assert np.allclose(tight.quadratic[ok], p[ok][:, [3, 4, 5, 9, 10, 11]], rtol=0, atol=1e-7)
    assert np.allclose(tight.params[ok, 6], p[ok, 12], rtol=0, atol=1e-4)
    assert np.allclose(tight.params[ok, 7], p[ok, 13], rtol=0, atol=1e-6)
    # the default tolerance (0.01 px for the affine, 0.001 px for the second-order steps)
    assert np.allclose(default.xy[ok], p[ok][:, [0, 6]], rtol=0, atol=1e-4)
    # and both recover the truth
    for xy in (tight.xy[ok], p[ok][:, [0, 6]]):
        assert np.median(np.linalg.norm(xy - truth[ok], axis=1)) < 0.01
    assert np.allclose(np.median(p[ok, 3]), 0.002, atol=3e-4)


def test_quadratic_model_removes_the_curvature_bias(rng):
    T, S, correspond = curved_pair(rng, bend=0.002, noise=0.5)
    t = np.stack([rng.uniform(40, 160, 400), rng.uniform(40, 160, 400)], 1)
    truth = correspond(t)
    start = truth + rng.uniform(-1, 1, truth.shape)
    aff = match(T, S, t, start, config=LSMConfig(model="affine"))
    quad = match(T, S, t, start, config=LSMConfig(model="quadratic"))
    ea = np.linalg.norm(aff.xy - truth, axis=1)[aff.success]
    eq = np.linalg.norm(quad.xy - truth, axis=1)[quad.success]
    assert quad.success.mean() > 0.95
    # an affine 13x13 patch is biased on the bend by about bend * E[x^2] = 0.002 * 14 px
    assert 0.015 < np.median(ea) < 0.05
    assert np.median(eq) < 0.01  # the second-order terms take the bend up
    assert np.allclose(np.median(quad.quadratic[quad.success, 0]), 0.002, atol=3e-4)
    assert np.all(aff.quadratic == 0)
    d = (quad.xy - truth)[quad.success]
    assert 0.6 < np.sqrt(np.mean(d**2)) / np.sqrt(np.mean(quad.std_xy[quad.success] ** 2)) < 1.6

