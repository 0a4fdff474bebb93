"""The LSM kernel (affine model) against truth and a slow, plain Gauss-Newton reference (Gruen 1985)."""

import numpy as np
import pytest

from mocaplab.lsm import FLAT, OUTSIDE, SCALE, LSMConfig, LSMResult
from mocaplab.lsm import match as lsm_match
from mocaplab.testing import warped_pair

pair = warped_pair


AFFINE = LSMConfig(model="affine")


def match(*args, config=AFFINE, **kwargs):
    """:func:`mocaplab.lsm.match` with the paper's affine model, which these tests hold to truth."""
    return lsm_match(*args, config=config, **kwargs)


def bspline(t):
    t = np.abs(t)
    return np.where(t <= 1, 2 / 3 - t**2 + t**3 / 2, np.where(t < 2, (2 - t) ** 3 / 6, 0.0))


def sample(img, x, y):
    """Cubic spline interpolation, written plainly: the B-spline over 4x4 coefficients."""
    from scipy.ndimage import spline_filter

    coef = spline_filter(img, order=3, mode="mirror")
    ix, iy = np.floor(x).astype(int), np.floor(y).astype(int)
    out = np.zeros_like(x)
    for j in range(-1, 3):
        for i in range(-1, 3):
            out += coef[iy + j, ix + i] * bspline(x - (ix + i)) * bspline(y - (iy + j))
    return out


def reference_lsm(T, S, t, s0, half=6, iters=50):
    """Gruen's forward-additive Gauss-Newton with 8 parameters, numerical gradients."""
    d = np.arange(-half, half + 1, dtype=float)
    py, px = np.meshgrid(d, d, indexing="ij")
    px, py = px.ravel(), py.ravel()
    gT = sample(T, t[0] + px, t[1] + py)
    p = np.array([s0[0], 1.0, 0.0, s0[1], 0.0, 1.0, 0.0, 1.0])
    h = 1e-4
    for _ in range(iters):
        X = p[0] + p[1] * px + p[2] * py
        Y = p[3] + p[4] * px + p[5] * py
        g = sample(S, X, Y)
        gx = (sample(S, X + h, Y) - sample(S, X - h, Y)) / (2 * h)
        gy = (sample(S, X, Y + h) - sample(S, X, Y - h)) / (2 * h)
        r1 = p[7]
        A = np.stack([r1 * gx, r1 * gx * px, r1 * gx * py, r1 * gy, r1 * gy * px, r1 * gy * py,
                      np.ones_like(g), g], 1)
        v = gT - (p[6] + r1 * g)
        dp = np.linalg.lstsq(A, v, rcond=None)[0]
        p += dp
        if np.hypot(dp[0], dp[3]) < 1e-7:
            break
    return p


A0 = np.array([[1.06, 0.05], [-0.04, 0.95]])
C0 = np.array([2.3, -1.4])


def test_kernel_agrees_with_the_plain_reference(rng):
    T, S = pair(rng, A0, C0, gain=0.9, offset=12.0)
    t = np.stack([rng.uniform(30, 110, 25), rng.uniform(30, 90, 25)], 1)
    truth = t @ A0.T + C0
    start = truth + rng.uniform(-1, 1, truth.shape)
    fast = match(T, S, t, start, config=LSMConfig(model="affine", tol=1e-6, max_iter=100))
    assert fast.success.all()
    for i in range(len(t)):
        ref = reference_lsm(T, S, t[i], start[i])
        assert np.allclose(fast.params[i, [0, 3]], ref[[0, 3]], atol=2e-4)
        assert np.allclose(fast.params[i, [1, 2, 4, 5]], ref[[1, 2, 4, 5]], atol=2e-4)
        assert np.allclose(fast.params[i, 6:], ref[6:], rtol=2e-3, atol=0.05)


def test_separable_resampling_equals_the_general_one(rng):
    """A start without rotation or shear takes the separable path; a hair of shear does not."""
    T, S = pair(rng, A0, C0, gain=0.9, offset=12.0, noise=1.0)
    t = np.stack([rng.uniform(30, 110, 40), rng.uniform(30, 90, 40)], 1)
    start = t @ A0.T + C0 + rng.uniform(-1, 1, t.shape)
    diag = np.tile([1.05, 0.0, 0.0, 0.93], (len(t), 1))
    sheared = diag + [0.0, 1e-13, 0.0, 0.0]
    a = match(T, S, t, start, affine=diag)
    b = match(T, S, t, start, affine=sheared)
    assert a.success.mean() > 0.9
    assert np.array_equal(a.reason, b.reason) and np.array_equal(a.iterations, b.iterations)
    assert np.allclose(a.params, b.params, atol=1e-9, rtol=0)
    assert np.allclose(a.sigma0, b.sigma0, rtol=1e-9)


def test_recovers_affine_and_radiometry_without_noise(rng):
    T, S = pair(rng, A0, C0, gain=1.15, offset=-9.0)
    t = np.stack([rng.uniform(30, 110, 200), rng.uniform(30, 90, 200)], 1)
    truth = t @ A0.T + C0
    r = match(T, S, t, truth + rng.uniform(-1.5, 1.5, truth.shape),
              config=LSMConfig(model="affine", tol=1e-4))
    assert r.success.mean() > 0.98
    ok = r.success
    assert np.max(np.abs(r.xy[ok] - truth[ok])) < 5e-3
    assert np.median(np.abs(r.xy[ok] - truth[ok])) < 1.5e-3  # cubic-spline interpolation error
    aff = np.abs(r.params[ok][:, [1, 2, 4, 5]] - A0.ravel())
    assert np.median(aff) < 3e-4 and aff.max() < 5e-3
    # T = r0 + r1 S: the inverse of the search image's gain and offset
    assert np.allclose(r.params[ok, 7], 1 / 1.15, atol=2e-3)
    assert np.allclose(r.params[ok, 6], 9.0 / 1.15, atol=0.5)
    assert np.all(r.ncc[ok] > 0.999)


def test_precision_and_honest_standard_deviations(rng):
    sigma = 2.0
    T, S = pair(rng, A0, C0, noise=sigma, size=(400, 400))
    t = np.stack([rng.uniform(20, 380, 2000), rng.uniform(20, 380, 2000)], 1)
    t = t[np.all((t @ A0.T + C0 > 20) & (t @ A0.T + C0 < 380), axis=1)]
    truth = t @ A0.T + C0
    r = match(T, S, t, truth + rng.uniform(-1, 1, truth.shape))
    ok = r.success
    assert ok.mean() > 0.98
    err = r.xy[ok] - truth[ok]
    emp = np.sqrt(np.mean(err**2))
    pred = np.sqrt(np.mean(r.std_xy[ok] ** 2))
    assert 0.005 < emp < 0.05  # noise was there; LSM is sub-pixel precise
    assert 0.7 < emp / pred < 1.5  # the reported precision is honest
    # sigma0 estimates the noise of the difference (template and search both noisy)
    assert 0.8 * sigma * np.sqrt(2) < np.median(r.sigma0[ok]) < 1.25 * sigma * np.sqrt(2)


def test_failures_are_reasons_not_exceptions(rng):
    T, S = pair(rng, A0, C0)
    flat = np.full_like(T, 100.0)
    pts = np.array([[60.0, 60.0], [2.0, 3.0], [60.0, 60.0], [np.nan, 5.0]])
    r = match(np.stack([T, flat])[[0, 0, 1, 0]][0], S, pts, pts)
    assert r.reason[1] == OUTSIDE and r.reason[3] == OUTSIDE
    r = match(flat, S, pts[:1], pts[:1])
    assert r.reason[0] == FLAT and not r.success[0]
    # a search area of a very different scale drives the affine out of range or off the texture
    big = pair(rng, 3.0 * np.eye(2), np.zeros(2))[1]
    r = match(T, big, pts[:1], pts[:1] * 3.0, config=LSMConfig(model="affine", max_scale=1.5))
    assert not r.success[0]
    assert r.reason[0] in (SCALE, OUTSIDE, 1, 3)


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="patch"):
        match(np.zeros((30, 30)), np.zeros((30, 30)), [[15, 15]], [[15, 15]],
              config=LSMConfig(patch=12))
    with pytest.raises(ValueError, match="equal shapes"):
        match(np.zeros((30, 30)), np.zeros((30, 30)), [[15, 15]], [[15, 15], [3, 3]])


def test_epipolar_constraint_keeps_matches_on_the_line(rng):
    from mocaplab.lsm import OK

    T, S = pair(rng, A0, C0, noise=1.0, size=(200, 200))
    t = np.stack([rng.uniform(40, 160, 300), rng.uniform(40, 160, 300)], 1)
    truth = t @ A0.T + C0
    ang = rng.uniform(0, np.pi, len(t))
    n = np.stack([-np.sin(ang), np.cos(ang)], 1)  # line normals; lines through the truth
    lines = np.concatenate([n, -np.sum(n * truth, 1, keepdims=True)], 1)
    start = truth + rng.uniform(-1, 1, truth.shape)
    free = match(T, S, t, start)
    con = match(T, S, t, start, epipolar=lines)
    ok = con.reason == OK
    assert ok.mean() > 0.95
    dist = np.abs(np.sum(con.xy[ok] * lines[ok, :2], 1) + lines[ok, 2])
    assert dist.max() < 1e-9  # exactly on the line
    e_con = np.linalg.norm(con.xy[ok] - truth[ok], axis=1)
    e_free = np.linalg.norm(free.xy[ok] - truth[ok], axis=1)
    assert np.median(e_con) < np.median(e_free)  # one unknown less, less error
    # the reported precision is along the line only: (|t_x|, |t_y|) times one sigma
    tx, ty = np.abs(lines[ok, 1]), np.abs(lines[ok, 0])
    assert np.allclose(con.std_xy[ok, 0] * ty, con.std_xy[ok, 1] * tx, rtol=1e-6, atol=1e-12)
    assert np.all(con.std_xy[ok] > 0)


def test_epipolar_tangents_from_cameras(rng):
    from mocaplab.camera import Camera
    from mocaplab.geometry import epipolar_tangents
    from mocaplab.rotations import matrix_from_rotvec

    a = Camera("a", 640, 480, 800, 800, 320, 240, (-0.1, 0.05, 0, 0, 0))
    R = matrix_from_rotvec([0, -0.15, 0])
    b = Camera.from_matrices("b", (640, 480), a.K, (-0.08, 0.04, 1e-4, 0, 0), R, [-0.6, 0, 0.05])
    X = rng.uniform([-0.5, -0.4, 2.5], [0.5, 0.4, 4.0], (50, 3))
    pa, pb = a.project(X), b.project(X)
    lines = epipolar_tangents(a, b, pa, pb + rng.normal(0, 0.5, pb.shape))
    d = np.abs(np.sum(lines[:, :2] * pb, 1) + lines[:, 2])
    assert d.max() < 0.05  # the true match lies on the local tangent of the epipolar curve
    assert np.allclose(np.hypot(lines[:, 0], lines[:, 1]), 1.0)


def test_template_mask_keeps_the_patch_on_the_object(rng):
    from mocaplab.testing import wave_texture

    f, g = wave_texture(rng), wave_texture(rng)
    y, x = np.mgrid[0:100, 0:120].astype(float)
    edge = 60.0
    T = np.where(x < edge, f(x, y), g(x, y))  # an object (f) in front of a background (g)
    S = np.where(x < edge + 2, f(x - 2.0, y), g(x, y))  # the object moved by 2 px, not the rest
    t = np.stack([np.full(30, 55.0), np.linspace(20, 80, 30)], 1)  # patches straddle the edge
    truth = t + [2.0, 0.0]
    mask = x < edge
    plain = match(T, S, t, truth + 0.5)
    masked = match(T, S, t, truth + 0.5, template_mask=mask)
    ok = masked.success
    assert ok.mean() > 0.9
    e_masked = np.linalg.norm(masked.xy[ok] - truth[ok], axis=1)
    e_plain = np.linalg.norm(plain.xy - truth, axis=1)[plain.success]
    assert np.median(e_masked) < 0.02
    assert len(e_plain) == 0 or np.median(e_plain) > 5 * np.median(e_masked)
    # a patch almost entirely outside the mask is refused
    far = match(T, S, [[75.0, 50.0]], [[75.0, 50.0]], template_mask=mask)
    assert far.reason[0] == FLAT


def test_arguments_are_named_not_reshaped():
    from mocaplab.errors import ConfigError, ShapeError

    img = np.zeros((30, 30))
    with pytest.raises(ShapeError, match="template_xy"):
        match(img, img, [15.0, 15.0], [[15.0, 15.0]])  # one point is (1, 2), not (2,)
    with pytest.raises(ShapeError, match="search_xy"):
        match(img, img, [[15.0, 15.0]], [[15.0, 15.0, 0.0]])
    with pytest.raises(ShapeError, match="affine"):
        match(img, img, [[15.0, 15.0]], [[15.0, 15.0]], affine=[1.0, 0.0, 0.0, 1.0])
    with pytest.raises(ShapeError, match="epipolar"):
        match(img, img, [[15.0, 15.0]], [[15.0, 15.0]], epipolar=[[0.0, 1.0]])
    with pytest.raises(ShapeError, match="template_mask"):
        match(img, img, [[15.0, 15.0]], [[15.0, 15.0]], template_mask=np.ones((30, 31), bool))
    with pytest.raises(ShapeError, match="search"):
        match(img, np.zeros((2, 30, 30)), [[15.0, 15.0]], [[15.0, 15.0]])
    with pytest.raises(ConfigError, match="model"):
        match(img, img, [[15.0, 15.0]], [[15.0, 15.0]], config=LSMConfig(model="cubic"))


def _same_results(a, b, atol=1e-9):
    assert np.array_equal(a.reason, b.reason) and np.array_equal(a.iterations, b.iterations)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(np.isnan(x), np.isnan(y))
        assert np.allclose(x, y, atol=atol, rtol=0, equal_nan=True)


@pytest.mark.parametrize("model", ["affine", "quadratic"])
def test_region_prefilter_gives_the_whole_images_results(rng, model):
    """Images prefiltered over the region the points need match as whole ones, to rounding."""
    from mocaplab.lsm import prefilter, prefilter_region, search_region, template_region

    T, S = pair(rng, A0, C0, gain=0.9, offset=12.0, noise=1.0, size=(300, 400))
    t = np.stack([rng.uniform(150, 230, 60), rng.uniform(100, 160, 60)], 1)
    truth = t @ A0.T + C0
    start = truth + rng.uniform(-1.5, 1.5, truth.shape)
    start[:3] += [[4.0, 3.0], [-6.5, 0.0], [40.0, 0.0]]  # some fail: out of the search radius
    ang = rng.uniform(0, np.pi, len(t))
    n = np.stack([-np.sin(ang), np.cos(ang)], 1)
    lines = np.concatenate([n, -np.sum(n * truth, 1, keepdims=True)], 1)
    mask = np.ones(T.shape, bool)
    mask[:, 190:] = False
    cfg = LSMConfig(model=model)
    whole_T, whole_S = prefilter(T), prefilter(S)
    for kw in ({}, {"epipolar": lines}, {"template_mask": mask}):
        whole = match(whole_T, whole_S, t, start, config=cfg, prefiltered=True, **kw)
        part = match(T, S, t, start, config=cfg, **kw)
        assert whole.success.mean() > 0.5  # most match (the mask leaves some flat)
        _same_results(whole, part)
    # prefiltered once over the region of all points, reused by batches of a few points
    PT = prefilter_region(T, template_region(t, config=cfg))
    PS = prefilter_region(S, search_region(start, config=cfg))
    assert PS.coef.size < 0.5 * S.size
    whole = match(whole_T, whole_S, t, start, config=cfg, prefiltered=True)
    for i in range(0, len(t), 7):
        _same_results(LSMResult(*(a[i:i + 7] for a in whole)),
                      match(PT, PS, t[i:i + 7], start[i:i + 7], config=cfg))


def test_patches_that_leave_the_valid_region_are_outside(rng):
    from mocaplab.lsm import OK, prefilter_region

    T, S = pair(rng, A0, C0, size=(200, 200))
    t = np.array([[100.0, 100.0], [60.0, 100.0]])
    truth = t @ A0.T + C0
    PS = prefilter_region(S, (80, 60, 140, 140))  # holds the first match, not the second
    r = match(T, PS, t, truth + 0.3)
    assert r.reason.tolist() == [OK, OUTSIDE]
    assert np.allclose(r.xy[0], truth[0], atol=0.01)
    PT = prefilter_region(T, (0, 0, 80, 200))  # holds the second template patch only
    assert match(PT, S, t, truth + 0.3).reason.tolist() == [OUTSIDE, OK]


@pytest.mark.parametrize("model", ["affine", "quadratic"])
def test_results_are_bit_identical_run_to_run_and_batch_to_batch(rng, model):
    """No state of one point reaches another: the scratch space a thread reuses is rewritten."""
    from mocaplab.lsm import prefilter_region

    T, S = pair(rng, A0, C0, gain=0.9, offset=12.0, noise=1.0, size=(200, 200))
    t = np.stack([rng.uniform(30, 170, 90), rng.uniform(30, 170, 90)], 1)
    t[::2] = np.round(t[::2])  # whole pixels take the template's separable path
    truth = t @ A0.T + C0
    start = truth + rng.uniform(-1, 1, truth.shape)
    start[::9] += 8.0  # some fail
    mask = np.ones(T.shape, bool)
    mask[:, 120:] = False
    PT, PS = prefilter_region(T), prefilter_region(S)
    cfg = LSMConfig(model=model)
    first = match(PT, PS, t, start, template_mask=mask, config=cfg)
    assert 0.3 < first.success.mean() < 0.95
    again = match(PT, PS, t, start, template_mask=mask, config=cfg)
    rev = np.arange(len(t))[::-1]
    reversed_ = match(PT, PS, t[rev], start[rev], template_mask=mask, config=cfg)
    small = [match(PT, PS, t[i:i + 4], start[i:i + 4], template_mask=mask, config=cfg)
             for i in range(0, len(t), 4)]
    for k, field in enumerate(first):
        assert np.array_equal(field, again[k], equal_nan=field.dtype.kind == "f")
        assert np.array_equal(field, reversed_[k][rev], equal_nan=field.dtype.kind == "f")
        assert np.array_equal(field, np.concatenate([b[k] for b in small]),
                              equal_nan=field.dtype.kind == "f")


def reference_weighted_lsm(T, S, t, s0, w, half=6, iters=60):
    """Gruen's Gauss-Newton with per-pixel weights ``w`` (P, P), written plainly: the 8
    parameters of the weighted observation equations, numerical gradients; returns the
    parameters and ``sigma0 = sqrt(v^T P v / (n - 8))``, n the pixels of positive weight."""
    d = np.arange(-half, half + 1, dtype=float)
    py, px = np.meshgrid(d, d, indexing="ij")
    px, py, wv = px.ravel(), py.ravel(), w.ravel()
    gT = sample(T, t[0] + px, t[1] + py)
    p = np.array([s0[0], 1.0, 0.0, s0[1], 0.0, 1.0, 0.0, 1.0])
    h = 1e-4
    sw = np.sqrt(wv)
    for _ in range(iters):
        X = p[0] + p[1] * px + p[2] * py
        Y = p[3] + p[4] * px + p[5] * py
        g = sample(S, X, Y)
        gx = (sample(S, X + h, Y) - sample(S, X - h, Y)) / (2 * h)
        gy = (sample(S, X, Y + h) - sample(S, X, Y - h)) / (2 * h)
        r1 = p[7]
        A = np.stack([r1 * gx, r1 * gx * px, r1 * gx * py, r1 * gy, r1 * gy * px, r1 * gy * py,
                      np.ones_like(g), g], 1)
        v = gT - (p[6] + r1 * g)
        dp = np.linalg.lstsq(A * sw[:, None], v * sw, rcond=None)[0]
        p += dp
        if np.hypot(dp[0], dp[3]) < 1e-8:
            break
    X = p[0] + p[1] * px + p[2] * py
    Y = p[3] + p[4] * px + p[5] * py
    v = gT - (p[6] + p[7] * sample(S, X, Y))
    return p, np.sqrt(np.sum(wv * v * v) / (np.count_nonzero(wv) - 8))


def _patch_weights(rng, n, P=13):
    """Per-point weights: a random straight edge through each patch cuts off one side (0),
    the rest 1 or a taper in (0, 1]."""
    d = np.arange(P) - P // 2
    yy, xx = np.meshgrid(d, d, indexing="ij")
    ang = rng.uniform(0, 2 * np.pi, n)
    off = rng.uniform(0.0, 3.0, n)
    side = np.cos(ang)[:, None, None] * xx + np.sin(ang)[:, None, None] * yy
    w = (side < off[:, None, None]).astype(float)
    taper = rng.uniform(0.3, 1.0, (n, P, P))
    return w, np.where(w > 0, taper, 0.0)


def test_per_point_weights_agree_with_the_plain_weighted_reference(rng):
    """The same minimum as the plain weighted Gauss-Newton (noise-free, where the inverse
    compositional and forward solutions coincide), and the same sigma0 with noise."""
    t = np.stack([rng.uniform(30, 110, 12), rng.uniform(30, 90, 12)], 1)
    truth = t @ A0.T + C0
    start = truth + rng.uniform(-1, 1, truth.shape)
    cfg = LSMConfig(model="affine", tol=1e-7, max_iter=200)
    binary, tapered = _patch_weights(rng, len(t))
    for noise in (0.0, 2.0):
        T, S = pair(rng, A0, C0, gain=0.9, offset=12.0, noise=noise)
        for w in (binary, tapered):
            fast = match(T, S, t, start, weights=w, config=cfg)
            assert fast.success.all()
            for i in range(len(t)):
                ref, s0 = reference_weighted_lsm(T, S, t[i], start[i], w[i])
                if noise == 0.0:
                    assert np.allclose(fast.params[i, [0, 3]], ref[[0, 3]], atol=2e-4)
                    assert np.allclose(fast.params[i, [1, 2, 4, 5]], ref[[1, 2, 4, 5]], atol=5e-4)
                else:
                    assert np.allclose(fast.params[i, [0, 3]], ref[[0, 3]], atol=0.03)
                    assert np.isclose(fast.sigma0[i], s0, rtol=0.01)
    T, S = pair(rng, A0, C0, gain=0.9, offset=12.0, noise=1.0)
    # all-ones weights are no weights
    ones = match(T, S, t, start, weights=np.ones((len(t), 13, 13)), config=cfg)
    plain = match(T, S, t, start, config=cfg)
    assert np.array_equal(ones.params, plain.params) and np.array_equal(ones.cov_xy, plain.cov_xy)


def test_weights_and_template_mask_are_the_same_weighting(rng):
    """A 0/1 template mask and the same pixels as per-point weights give one result; both
    multiply where both are given."""
    T, S = pair(rng, A0, C0, noise=1.0)
    t = np.stack([rng.integers(30, 110, 30), rng.integers(30, 90, 30)], 1).astype(float)
    start = t @ A0.T + C0 + rng.uniform(-1, 1, t.shape)
    mask = np.ones(T.shape, bool)
    mask[:, 70:] = False
    d = np.arange(-6, 7)
    w = mask[t[:, 1, None, None].astype(int) + d[None, :, None],
             t[:, 0, None, None].astype(int) + d[None, None, :]].astype(float)
    a = match(T, S, t, start, template_mask=mask)
    b = match(T, S, t, start, weights=w)
    c = match(T, S, t, start, template_mask=mask, weights=w)
    assert a.success.mean() > 0.5
    for other in (b, c):
        assert np.array_equal(a.reason, other.reason)
        ok = a.success
        assert np.allclose(a.params[ok], other.params[ok], atol=1e-12)
        assert np.allclose(a.cov_xy[ok], other.cov_xy[ok], rtol=1e-9, atol=0)


def test_weighted_precision_counts_only_the_pixels_used(rng):
    """With half of every patch weighted out the shift sigma grows and stays honest: the
    covariance and sigma0 count only the observations that took part."""
    sigma = 2.0
    T, S = pair(rng, A0, C0, noise=sigma, size=(400, 400))
    t = np.stack([rng.uniform(20, 380, 1500), rng.uniform(20, 380, 1500)], 1)
    t = t[np.all((t @ A0.T + C0 > 20) & (t @ A0.T + C0 < 380), axis=1)]
    truth = t @ A0.T + C0
    start = truth + rng.uniform(-1, 1, truth.shape)
    w = np.ones((len(t), 13, 13))
    w[:, :, 7:] = 0.0  # the right 6 columns out: 91 of 169 pixels left
    full = match(T, S, t, start)
    half = match(T, S, t, start, weights=w)
    ok = half.success & full.success
    assert ok.mean() > 0.95
    err = half.xy[ok] - truth[ok]
    emp = np.sqrt(np.mean(err ** 2))
    pred = np.sqrt(np.mean(half.std_xy[ok] ** 2))
    assert 0.7 < emp / pred < 1.5
    # fewer observations, and the centre at the border of those used (the affine shift is
    # extrapolated there): the predicted sigma grows by more than sqrt(169 / 91)
    growth = np.median(half.std_xy[ok] / full.std_xy[ok])
    assert 1.3 < growth < 4.0
    assert 0.8 * sigma * np.sqrt(2) < np.median(half.sigma0[ok]) < 1.25 * sigma * np.sqrt(2)


def test_weights_are_checked():
    from mocaplab.errors import ShapeError

    img = np.zeros((30, 30))
    with pytest.raises(ShapeError, match="weights"):
        match(img, img, [[15.0, 15.0]], [[15.0, 15.0]], weights=np.ones((1, 11, 11)))
    with pytest.raises(ShapeError, match="weights"):
        match(img, img, [[15.0, 15.0]], [[15.0, 15.0]], weights=np.full((1, 13, 13), 2.0))
    with pytest.raises(ShapeError, match="weights"):
        match(img, img, [[15.0, 15.0]], [[15.0, 15.0]], weights=np.full((1, 13, 13), np.nan))


# -- the round trip: the match back and its model-error term -------------------------------------
def _back_weights_by_hand(t, a, mask, pw, half):
    """The weights of a match back, pixel by pixel: each search-patch pixel (u, v) maps to the
    template offset A^-1 (u, v); its weight is the mask's at the template pixel nearest it,
    times the point's own weight at the patch pixel nearest the offset (clamped to the patch)."""
    A = np.array([[a[0], a[1]], [a[2], a[3]]])
    Ai = np.linalg.inv(A)
    P = 2 * half + 1
    out = np.ones((P, P))
    for r, v in enumerate(range(-half, half + 1)):
        for c, u in enumerate(range(-half, half + 1)):
            ox, oy = Ai @ [u, v]
            if mask is not None:
                col, row = int(np.floor(t[0] + ox + 0.5)), int(np.floor(t[1] + oy + 0.5))
                inside = 0 <= row < mask.shape[0] and 0 <= col < mask.shape[1]
                out[r, c] = float(mask[row, col]) if inside else 0.0
            if pw is not None:
                pr = min(max(int(np.floor(oy + 0.5)) + half, 0), P - 1)
                pc = min(max(int(np.floor(ox + 0.5)) + half, 0), P - 1)
                out[r, c] *= pw[pr, pc]
    return out


@pytest.mark.parametrize("model", ["affine", "quadratic"])
def test_round_trip_agrees_with_matching_back_by_hand(rng, model):
    """``round_trip`` is a one-way match, the match back from the search patch to the template
    point (inverse linear part, the template's weights carried over), and the miss mapped into
    the search image added to the covariance as ``d d^T``; a failed match back is ROUND_TRIP."""
    from mocaplab.lsm import OK, ROUND_TRIP, prefilter_region

    T, S = pair(rng, A0, C0, gain=0.9, offset=12.0, noise=2.0, size=(160, 160))
    t = np.stack([rng.uniform(30, 130, 30), rng.uniform(30, 130, 30)], 1)
    truth = t @ A0.T + C0
    start = truth + rng.uniform(-1, 1, truth.shape)
    start[::7] += 3.0  # some go astray
    mask = np.ones(T.shape, bool)
    mask[:, 110:] = False  # patches across the mask's edge carry weights over
    _, taper = _patch_weights(rng, len(t))
    T, S = prefilter_region(T), prefilter_region(S)  # the same coefficients both ways
    one_way = LSMConfig(model=model, round_trip=False)
    fwd = lsm_match(T, S, t, start, template_mask=mask, weights=taper, config=one_way)
    both = lsm_match(T, S, t, start, template_mask=mask, weights=taper,
                     config=LSMConfig(model=model))
    assert np.array_equal(both.xy, fwd.xy, equal_nan=True)
    assert np.array_equal(both.params, fwd.params, equal_nan=True)
    n_back = 0
    for i in np.nonzero(fwd.success)[0]:
        p = fwd.params[i]
        a = np.array([p[1], p[2], p[4], p[5]])
        A = a.reshape(2, 2)
        inv = np.linalg.inv(A).ravel()
        bw = _back_weights_by_hand(t[i], a, mask, taper[i], 6)
        back = lsm_match(S, T, fwd.xy[i:i + 1], t[i:i + 1], affine=inv[None],
                         weights=bw[None], config=one_way)
        if not back.success[0]:
            assert both.reason[i] == ROUND_TRIP
            continue
        n_back += 1
        d = A @ (t[i] - back.xy[0])
        assert both.reason[i] == OK
        assert np.allclose(both.cov_xy[i], fwd.cov_xy[i] + np.outer(d, d), rtol=1e-9, atol=1e-14)
        assert np.allclose(both.std_xy[i], np.sqrt(np.diag(both.cov_xy[i])), rtol=1e-12)
    assert n_back >= 15
    assert np.array_equal(both.reason[~fwd.success], fwd.reason[~fwd.success])
    # one point alone carries its weights over as in a batch
    i = int(np.nonzero(both.success)[0][0])
    alone = lsm_match(T, S, t[i:i + 1], start[i:i + 1], template_mask=mask,
                      weights=taper[i:i + 1], config=LSMConfig(model=model))
    assert np.array_equal(alone.cov_xy[0], both.cov_xy[i])


def test_round_trip_makes_matches_at_a_depth_edge_honest(rng):
    """Patches across a depth edge (a strip in front of a background) match off the truth,
    and their residuals do not show it: one way the reported sigma claims far too much
    (empirical over predicted > 3); with the round trip it is honest (0.7-1.5) and the
    accepted matches are the more accurate."""
    from mocaplab.evaluate import empirical_over_predicted
    from mocaplab.testing import occlusion_pair

    T, S, labels = occlusion_pair(rng, size=(300, 160))  # strip 60-100, disparities 2 and 6
    t = np.stack([np.concatenate([rng.uniform(52, 68, 300), rng.uniform(92, 108, 300)]),
                  rng.uniform(15, 285, 600)], 1)
    front = labels[np.round(t[:, 1]).astype(int), np.round(t[:, 0]).astype(int)] == 1
    gt = t + np.stack([np.where(front, 6.0, 2.0), np.zeros(len(t))], 1)
    seen = front | (gt[:, 0] < 66) | (gt[:, 0] >= 106)  # background the strip hides has no truth
    t, gt = t[seen], gt[seen]
    start = gt + rng.uniform(-1, 1, gt.shape)
    out = {}
    for rt in (False, True):
        r = match(T, S, t, start, config=LSMConfig(model="affine", round_trip=rt))
        ok = r.success
        assert ok.mean() > 0.75
        err = (r.xy - gt)[ok]
        out[rt] = (empirical_over_predicted(err, r.std_xy[ok]), np.sqrt(np.mean(err ** 2)))
    assert out[False][0] > 3.0
    assert 0.7 < out[True][0] < 1.5
    assert out[True][1] < out[False][1]


def test_round_trip_changes_little_where_the_model_holds(rng):
    """White noise on an affine pair: the matches back miss by about what the noise explains,
    the widened sigma stays honest and no match is lost."""
    T, S = pair(rng, A0, C0, noise=2.0, size=(300, 300))
    t = np.stack([rng.uniform(20, 280, 800), rng.uniform(20, 280, 800)], 1)
    t = t[np.all((t @ A0.T + C0 > 20) & (t @ A0.T + C0 < 280), axis=1)]
    truth = t @ A0.T + C0
    start = truth + rng.uniform(-1, 1, truth.shape)
    one = match(T, S, t, start, config=LSMConfig(model="affine", round_trip=False))
    both = match(T, S, t, start)
    assert both.success.sum() >= one.success.sum() - 2
    ok = both.success
    grow = np.sqrt(np.mean(both.std_xy[ok] ** 2)) / np.sqrt(np.mean(one.std_xy[ok] ** 2))
    assert 1.0 < grow < 1.5
    emp = np.sqrt(np.mean((both.xy - truth)[ok] ** 2))
    assert 0.7 < emp / np.sqrt(np.mean(both.std_xy[ok] ** 2)) < 1.5


def test_round_trip_config_is_checked():
    from mocaplab.errors import ConfigError

    with pytest.raises(ConfigError, match="round_trip"):
        LSMConfig(round_trip="yes")
