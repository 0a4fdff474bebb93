"""The cubic B-spline prefilter and sampling of mocaplab.lsm.spline against scipy."""

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from mocaplab.errors import ShapeError
from mocaplab.lsm import prefilter
from mocaplab.lsm.spline import spline_weights, taps_grad


def test_prefilter_equals_scipy_spline_filter(rng):
    from scipy.ndimage import spline_filter

    a = rng.normal(100, 30, (57, 83))
    assert np.allclose(prefilter(a), spline_filter(a, order=3, mode="mirror"), atol=1e-8)
    assert np.allclose(prefilter(a[:1]), spline_filter(a[:1], order=3, mode="mirror"), atol=1e-8)


def test_prefilter_leaves_its_input_and_checks_the_shape(rng):
    a = rng.integers(0, 255, (20, 30)).astype(np.uint8)
    before = a.copy()
    c = prefilter(a)
    assert c.dtype == np.float64 and c.flags.c_contiguous and np.array_equal(a, before)
    with pytest.raises(ShapeError, match="image"):
        prefilter(np.zeros((2, 3, 4)))


def test_spline_value_and_gradient_from_the_taps(rng):
    """The weights and taps give scipy's cubic spline and its derivative (by central differences)."""
    img = rng.normal(100, 30, (30, 40))
    coef = prefilter(img)
    xy = rng.uniform(2, 25, (50, 2))
    wts, idx = np.empty((16, len(xy))), np.empty(len(xy))
    got = np.empty((len(xy), 3))
    for k, (x, y) in enumerate(xy):
        spline_weights(coef.shape[1], x, y, wts, idx, k)
        got[k] = taps_grad(coef.ravel(), coef.shape[1], wts, idx, k)

    def sample(x, y):
        return map_coordinates(coef, [y, x], order=3, prefilter=False, mode="mirror")

    h = 1e-5
    x, y = xy[:, 0], xy[:, 1]
    assert np.allclose(got[:, 0], sample(x, y), atol=1e-9)
    assert np.allclose(got[:, 1], (sample(x + h, y) - sample(x - h, y)) / (2 * h), atol=1e-5)
    assert np.allclose(got[:, 2], (sample(x, y + h) - sample(x, y - h)) / (2 * h), atol=1e-5)
