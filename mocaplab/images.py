"""Image arrays: grey conversion, interlaced fields, gradients.

Convention: images are ``uint8`` arrays indexed ``image[row, col]``; a stack of
one camera's frames is (T, H, W) and of several cameras (T, C, H, W).  Pixel
(x, y) = (col, row) with the centre of ``image[0, 0]`` at (0.0, 0.0).
"""

from __future__ import annotations

import numpy as np

from .errors import ConfigError, ShapeError, check_array

__all__ = ["field", "foreground_mask", "gradients", "ncc", "sample_patches", "to_grey"]


def to_grey(image, *, order: str = "rgb") -> np.ndarray:
    """Convert an image to 8-bit grey, shape (H, W).

    Parameters
    ----------
    image : ndarray, shape (H, W), (H, W, 3) or (H, W, 4)
        uint8 (or float in [0, 255], rounded).
    order : {"rgb", "bgr"}
        Channel order of colour input (OpenCV reads BGR).

    Notes
    -----
    ITU-R BT.601 luma weights (0.299, 0.587, 0.114), as video cameras use.
    """
    a = np.asarray(image)
    if a.ndim == 2:
        g = a
    elif a.ndim == 3 and a.shape[2] in (3, 4):
        c = a[..., :3].astype(np.float64)
        if order == "bgr":
            c = c[..., ::-1]
        elif order != "rgb":
            raise ConfigError(f"order: expected 'rgb' or 'bgr', got {order!r}")
        g = c @ np.array([0.299, 0.587, 0.114])
    elif a.ndim == 3 and a.shape[2] == 1:
        g = a[..., 0]
    else:
        raise ShapeError(f"image: expected shape (H, W) or (H, W, 3|4), got {a.shape}")
    if g.dtype == np.uint8:
        return np.ascontiguousarray(g)
    return np.clip(np.rint(g), 0, 255).astype(np.uint8)


def field(frames, parity: int) -> np.ndarray:
    """One field of interlaced frames: rows ``parity, parity + 2, ...``.

    Works on (H, W), (T, H, W) or (T, C, H, W): the rows are the second-to-last
    axis.  Use the rig's :meth:`~mocaplab.camera.Rig.field` for the matching
    camera model.
    """
    if parity not in (0, 1):
        raise ConfigError(f"parity: expected 0 or 1, got {parity!r}")
    a = np.asarray(frames)
    if a.ndim < 2:
        raise ShapeError(f"frames: expected at least 2 dimensions, got {a.shape}")
    return np.ascontiguousarray(a[..., parity::2, :])


def gradients(image) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradients ``(g_x, g_y)`` in grey levels per pixel, float64 (H, W).

    One-sided differences on the border.
    """
    a = check_array("image", image, ("H", "W"))
    gy, gx = np.gradient(a)
    return gx, gy


def sample_patches(image, xy, half: int, *, order: int = 3) -> np.ndarray:
    """Square patches centred on sub-pixel positions, resampled by splines.

    Parameters
    ----------
    image : ndarray, shape (H, W)
    xy : array_like, shape (N, 2)
        Patch centres (x, y) in pixels.
    half : int
        Patches are (2 half + 1) x (2 half + 1).
    order : int
        Spline order of the resampling (3 = cubic, 1 = bilinear).

    Returns
    -------
    patches : ndarray, shape (N, 2 half + 1, 2 half + 1), float64
    """
    from scipy.ndimage import map_coordinates

    xy = check_array("xy", xy, ("N", 2))
    image = check_array("image", image, ("H", "W"))
    d = np.arange(-half, half + 1, dtype=np.float64)
    ys = xy[:, 1, None, None] + d[None, :, None]
    xs = xy[:, 0, None, None] + d[None, None, :]
    ys, xs = np.broadcast_arrays(ys, xs)
    return map_coordinates(image, [ys, xs], order=order,
                           mode="nearest")


def ncc(a, b) -> np.ndarray:
    """Normalised cross-correlation of patch stacks (N, h, w) -> (N,); NaN for flat patches."""
    a = check_array("a", a, (..., "h", "w"))
    b = check_array("b", b, a.shape)
    a = a - a.mean(axis=(-2, -1), keepdims=True)
    b = b - b.mean(axis=(-2, -1), keepdims=True)
    den = np.sqrt((a * a).sum(axis=(-2, -1)) * (b * b).sum(axis=(-2, -1)))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (a * b).sum(axis=(-2, -1)) / den, np.nan)


def foreground_mask(frames, index: int, *, threshold: float = 12.0, min_area: int = 200
                    ) -> np.ndarray:
    """The moving person in one image of a sequence, by background subtraction.

    The background is the temporal median of the sequence (the person walks
    across, so every background pixel is free in most frames); pixels that
    differ from it by more than ``threshold`` grey levels, cleaned by a
    morphological opening and closing, with holes filled and specks smaller
    than ``min_area`` dropped.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
        One camera's images (fields, for interlaced video).
    index : int
        Which image to segment.

    Returns
    -------
    mask : ndarray of bool, shape (H, W)
    """
    import cv2
    from scipy import ndimage

    f = check_array("frames", frames, ("T", "H", "W"), dtype=None)
    bg = np.median(f, axis=0)
    diff = np.abs(f[index].astype(np.float64) - bg)
    m = (cv2.GaussianBlur(diff, (0, 0), 1.0) > threshold).astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    m = ndimage.binary_fill_holes(m)
    lab, n = ndimage.label(m)
    if n:
        area = np.bincount(lab.ravel())
        keep = area >= min_area
        keep[0] = False
        m = keep[lab]
    return m
