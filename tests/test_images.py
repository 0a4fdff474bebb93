import numpy as np
import pytest

from mocaplab.errors import ConfigError, ShapeError
from mocaplab.images import (
    field,
    foreground_mask,
    gradients,
    median_background,
    ncc,
    sample_patches,
    stack_padded,
    subtract_background,
    to_grey,
)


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


def grey_reference(image, order="rgb"):
    """BT.601 luma in floating point, rounded: the slow reference of ``to_grey``."""
    c = image[..., :3].astype(np.float64)
    c = c[..., ::-1] if order == "bgr" else c
    return np.clip(np.rint(c @ np.array([0.299, 0.587, 0.114])), 0, 255)


def test_to_grey_is_opencv_fixed_point_within_one_level(rng):
    img = rng.integers(0, 256, (120, 90, 3), dtype=np.uint8)
    for order in ("rgb", "bgr"):
        d = to_grey(img, order=order).astype(int) - grey_reference(img, order)
        assert np.abs(d).max() <= 1 and np.mean(d == 0) > 0.9
    rgba = np.concatenate([img, np.full((120, 90, 1), 7, np.uint8)], axis=2)
    assert np.array_equal(to_grey(rgba), to_grey(img))
    assert to_grey(img).dtype == np.uint8 and to_grey(img[..., :1]).shape == (120, 90)
    assert np.array_equal(to_grey(img.astype(np.float64)), to_grey(img))
    with pytest.raises(ConfigError, match="order"):
        to_grey(img, order="yuv")


def test_stack_padded_keeps_pixel_coordinates():
    a, b = np.full((4, 6), 3, np.uint8), np.full((3, 5), 9, np.uint8)
    s = stack_padded([a, b])
    assert s.shape == (2, 4, 6) and np.array_equal(s[1, :3, :5], b)
    assert not s[1, 3:].any() and not s[1, :, 5:].any() and np.array_equal(s[0], a)
    with pytest.raises(ShapeError, match=r"images\[1\]: expected dtype uint8"):
        stack_padded([a, b.astype(float)])
    with pytest.raises(ShapeError, match="at least one"):
        stack_padded([])


def _old_foreground_mask(frames, index, threshold=12.0, min_area=200):
    """The mask as it was computed before the background was kept: everything in one go."""
    import cv2
    from scipy import ndimage

    diff = np.abs(frames[index].astype(np.float64) - np.median(frames, axis=0))
    m = (cv2.GaussianBlur(diff, (0, 0), 1.0) > threshold).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    lab, _ = ndimage.label(ndimage.binary_fill_holes(m))
    keep = np.bincount(lab.ravel()) >= min_area
    keep[0] = False
    return keep[lab]


def test_background_median_and_mask_match_the_plain_computation(rng):
    scene = rng.integers(60, 200, (70, 90), dtype=np.uint8)
    frames = np.repeat(scene[None], 8, 0) + rng.integers(0, 3, (8, 70, 90), dtype=np.uint8)
    for i in range(8):
        frames[i, 20:50, 5 + 10 * i:25 + 10 * i] = 250
    bg = median_background(frames)
    assert bg.dtype == np.float32 and np.array_equal(bg, np.median(frames, axis=0))
    for k in (0, 3, 7):
        m = subtract_background(frames[k], bg)
        assert np.array_equal(m, _old_foreground_mask(frames, k))
        assert np.array_equal(m, foreground_mask(frames, k))
        assert 0.75 < m.sum() / (30 * 20) < 1.4
    with pytest.raises(ShapeError, match="background: expected shape"):
        subtract_background(frames[0], bg[:-1])
    with pytest.raises(ShapeError, match="expected uint8"):
        median_background(frames.astype(float))
