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


@pytest.mark.parametrize("region", [(100, 120, 180, 200), (0, 0, 60, 50), (450, 10, 500, 400),
                                    (-5, 390, 30, 420), None])
def test_region_prefilter_equals_the_whole_images(rng, region):
    """Inside its valid region the coefficients are the whole image's to 1e-11 grey levels."""
    from mocaplab.lsm import MARGIN, prefilter_region

    img = rng.integers(0, 256, (400, 500)).astype(np.uint8)
    full = prefilter(img)
    p = prefilter_region(img, region)
    (ox, oy), (x0, y0, x1, y1) = p.origin, p.valid
    h, w = p.coef.shape
    assert p.shape == (400, 500) and p.coef.flags.c_contiguous
    # the region was clipped to the image, and only MARGIN pixels around it were filtered
    assert 0 <= x0 < x1 <= 500 and 0 <= y0 < y1 <= 400
    assert ox == max(x0 - MARGIN, 0) and oy == max(y0 - MARGIN, 0)
    assert ox + w == min(x1 + MARGIN, 500) and oy + h == min(y1 + MARGIN, 400)
    err = np.abs(p.coef[y0 - oy:y1 - oy, x0 - ox:x1 - ox] - full[y0:y1, x0:x1])
    assert err.max() < 1e-11
    if ox > 0 or oy > 0 or ox + w < 500 or oy + h < 400:
        # the margin's own coefficients are not the whole image's: the boundary effect was real
        assert np.abs(p.coef - full[oy:oy + h, ox:ox + w]).max() > 1e-3


def test_region_prefilter_checks_its_arguments():
    from mocaplab.errors import ConfigError
    from mocaplab.lsm import prefilter_region

    img = np.zeros((40, 50))
    with pytest.raises(ShapeError, match="image"):
        prefilter_region(np.zeros(5), (0, 0, 3, 3))
    with pytest.raises(ConfigError, match="region"):
        prefilter_region(img, (60, 0, 70, 10))  # beside the image
    with pytest.raises(ConfigError, match="region"):
        prefilter_region(img, (10, 10, 5, 20))  # empty
    with pytest.raises(ConfigError, match="region"):
        prefilter_region(img, (0, 0, 10))
