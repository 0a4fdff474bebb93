"""Image arrays: grey conversion, interlaced fields, gradients, background subtraction.

Convention: images are ``uint8`` arrays indexed ``image[row, col]``; a stack of
one camera's frames is (T, H, W) and of several cameras (T, C, H, W).  Pixel
(x, y) = (col, row) with the centre of ``image[0, 0]`` at (0.0, 0.0).
"""

from __future__ import annotations

import numpy as np

from .errors import ConfigError, ShapeError, check_array

__all__ = [
    "field",
    "foreground_mask",
    "gradients",
    "median_background",
    "ncc",
    "pad_mask",
    "sample_patches",
    "stack_padded",
    "subtract_background",
    "to_grey",
]


def to_grey(image, *, order: str = "rgb") -> np.ndarray:
    """Convert an image to 8-bit grey, shape (H, W).

    Parameters
    ----------
    image : ndarray, shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)
        uint8 (or float in [0, 255], rounded).
    order : {"rgb", "bgr"}
        Channel order of colour input (OpenCV reads BGR).

    Notes
    -----
    ITU-R BT.601 luma weights (0.299, 0.587, 0.114), as video cameras use,
    computed by OpenCV's ``cvtColor`` in 8-bit fixed point (within one grey
    level of the rounded floating-point sum) without a floating-point copy of
    the image.
    """
    import cv2

    if order not in ("rgb", "bgr"):
        raise ConfigError(f"order: expected 'rgb' or 'bgr', got {order!r}")
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2 and not (a.ndim == 3 and a.shape[2] in (3, 4)):
        raise ShapeError(f"image: expected shape (H, W) or (H, W, 3|4), got {a.shape}")
    if a.dtype != np.uint8:
        if a.dtype.kind not in "biuf":
            raise ShapeError(f"image: expected numbers, got dtype {a.dtype}")
        a = np.clip(np.rint(a), 0, 255).astype(np.uint8)
    if a.ndim == 2:
        return np.ascontiguousarray(a)
    code = {("rgb", 3): cv2.COLOR_RGB2GRAY, ("bgr", 3): cv2.COLOR_BGR2GRAY,
            ("rgb", 4): cv2.COLOR_RGBA2GRAY, ("bgr", 4): cv2.COLOR_BGRA2GRAY}[order, a.shape[2]]
    return cv2.cvtColor(np.ascontiguousarray(a), code)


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


def stack_padded(images) -> np.ndarray:
    """Images of different sizes as one array (C, H, W): each at the top left, zeros around.

    H and W are the largest height and width.  Pixel coordinates stay those
    of each image (nothing moves), so a camera model of each image's own
    size still applies; pixels beyond an image's own size are 0 and carry no
    texture.  Images of one size are simply stacked.

    Parameters
    ----------
    images : sequence of ndarray, each (H_c, W_c)

    Returns
    -------
    stack : ndarray, shape (C, max H_c, max W_c), the images' dtype
    """
    arrs = [np.asarray(a) for a in images]
    if not arrs:
        raise ShapeError("images: expected at least one image, got none")
    for c, a in enumerate(arrs):
        if a.ndim != 2:
            raise ShapeError(f"images[{c}]: expected shape (H, W), got {a.shape}")
        if a.dtype != arrs[0].dtype:
            raise ShapeError(f"images[{c}]: expected dtype {arrs[0].dtype} (as images[0]), got "
                             f"{a.dtype}")
    H, W = max(a.shape[0] for a in arrs), max(a.shape[1] for a in arrs)
    out = np.zeros((len(arrs), H, W), arrs[0].dtype)
    for c, a in enumerate(arrs):
        out[c, :a.shape[0], :a.shape[1]] = a
    return out


def pad_mask(mask, shape) -> np.ndarray:
    """One camera's mask (H_c, W_c) on a :func:`stack_padded` stack's image size ``shape``
    (H, W): at the top left, False beyond the camera's own pixels (unchanged when the sizes
    match)."""
    m = np.asarray(mask, dtype=bool)
    if m.shape == tuple(shape):
        return m
    if m.ndim != 2 or m.shape[0] > shape[0] or m.shape[1] > shape[1]:
        raise ShapeError(f"mask: expected shape (H, W) within {tuple(shape)}, got {m.shape}")
    out = np.zeros(shape, bool)
    out[:m.shape[0], :m.shape[1]] = m
    return out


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


def median_background(frames) -> np.ndarray:
    """The background model of a sequence: the temporal median of every pixel.

    A person who walks across the view leaves every background pixel free in
    most images, so the median is the empty scene.  For a subject who stays
    in place, record the empty scene instead and take its median.

    Parameters
    ----------
    frames : ndarray of uint8, shape (T, H, W)
        One camera's images (fields, for interlaced video).

    Returns
    -------
    background : ndarray of float32, shape (H, W)
        Grey levels; a median of an even count is the mean of the two middle
        values (exact in float32).
    """
    f = check_array("frames", frames, ("T", "H", "W"), dtype=None)
    if f.dtype != np.uint8:
        raise ShapeError(f"frames: expected uint8 images, got dtype {f.dtype}")
    if len(f) == 0:
        raise ShapeError("frames: expected at least one image, got none")
    out = np.empty(f.shape[1:], np.float32)
    band = max(1, (1 << 22) // max(1, f.shape[0] * f.shape[2]))  # about 4 MB of pixels at a time
    for r in range(0, f.shape[1], band):
        out[r:r + band] = np.median(f[:, r:r + band], axis=0)
    return out


def subtract_background(image, background, *, threshold: float = 12.0, min_area: int = 200
                        ) -> np.ndarray:
    """The foreground of one image: where it differs from the background model.

    Pixels that differ from ``background`` by more than ``threshold`` grey
    levels (after a Gaussian blur of one pixel), cleaned by a morphological
    opening and closing, with holes filled and specks smaller than
    ``min_area`` pixels dropped.

    Parameters
    ----------
    image : ndarray, shape (H, W)
    background : ndarray, shape (H, W)
        E.g. :func:`median_background` of the sequence.

    Returns
    -------
    mask : ndarray of bool, shape (H, W)
    """
    import cv2
    from scipy import ndimage

    img = check_array("image", image, ("H", "W"), dtype=None)
    bg = check_array("background", background, img.shape, dtype=np.float64, finite=True)
    if not np.isfinite(threshold) or threshold < 0:
        raise ConfigError(f"threshold: expected grey levels >= 0, got {threshold!r}")
    diff = np.abs(img.astype(np.float64) - bg)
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


def foreground_mask(frames, index: int, *, threshold: float = 12.0, min_area: int = 200
                    ) -> np.ndarray:
    """The moving person in one image of a sequence, by background subtraction.

    :func:`subtract_background` of image ``index`` from the sequence's
    :func:`median_background`.  The median is computed on every call: a
    dataset computes it once per camera and keeps it
    (:meth:`mocaplab.dataset.Dataset.foreground_mask`).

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
    f = check_array("frames", frames, ("T", "H", "W"), dtype=None)
    if not -len(f) <= index < len(f):
        raise ShapeError(f"index: expected an image of the sequence (0..{len(f) - 1}), got {index}")
    bg = median_background(f) if f.dtype == np.uint8 else np.median(f, axis=0)
    return subtract_background(f[index], bg, threshold=threshold, min_area=min_area)
