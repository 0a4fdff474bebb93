import numpy as np
import pytest

from mocaplab.errors import ShapeError
from mocaplab.images import field, gradients, ncc, sample_patches, to_grey


def test_to_grey_orders_and_types():
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[..., 0] = 255
    assert to_grey(rgb)[0, 0] == round(0.299 * 255)
    assert to_grey(rgb[..., ::-1], order="bgr")[0, 0] == round(0.299 * 255)
    g = np.arange(6, dtype=np.uint8).reshape(2, 3)
    assert to_grey(g) is not None and np.array_equal(to_grey(g), g)
    with pytest.raises(ShapeError):
        to_grey(np.zeros((2, 3, 5)))


def test_field_takes_rows_of_one_parity():
    frames = np.arange(2 * 6 * 4).reshape(2, 6, 4)
    f1 = field(frames, 1)
    assert f1.shape == (2, 3, 4)
    assert np.array_equal(f1[:, 0], frames[:, 1]) and np.array_equal(f1[:, 2], frames[:, 5])
    with pytest.raises(ValueError, match="parity"):
        field(frames, 2)


def test_gradients_of_a_ramp():
    y, x = np.mgrid[0:20, 0:30]
    gx, gy = gradients(3.0 * x - 2.0 * y)
    assert np.allclose(gx, 3.0) and np.allclose(gy, -2.0)


def test_patches_and_ncc(rng):
    y, x = np.mgrid[0:64, 0:64]
    img = np.sin(x / 3.0) * np.cos(y / 4.0) * 100 + 120
    p = sample_patches(img, [[20.0, 30.0], [20.5, 30.25]], 3)
    assert p.shape == (2, 7, 7)
    assert np.isclose(p[0, 3, 3], img[30, 20])
    exact = np.sin(20.5 / 3.0) * np.cos(30.25 / 4.0) * 100 + 120
    assert abs(p[1, 3, 3] - exact) < 0.5
    assert np.allclose(ncc(p[:1], 2 * p[:1] + 7), 1.0)
    assert np.isnan(ncc(np.ones((1, 3, 3)), p[:1, :3, :3]))[0]
