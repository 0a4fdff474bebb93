"""Real photographs as studio textures: scikit-image's sample images, tiled by mirroring.

The photographs are the grey (or grey-converted colour) sample images that
scikit-image ships inside its package, so nothing is downloaded.  A photograph
is laid on a surface at a physical size per photograph pixel
(``photo_texel_mm``) and repeated by mirroring (reflection at every edge), so
the texture is continuous everywhere; its grey levels are mapped linearly to a
material's mean albedo and contrast, measured over the whole photograph, so
plain regions of a photograph stay plain where they land.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy import ndimage

from mocaplab.errors import ConfigError

__all__ = ["PHOTOS", "mirror_index", "photo", "photo_map", "photo_tile"]

#: Sample photographs of ``skimage.data`` available without download, by name.
PHOTOS = ("astronaut", "brick", "camera", "cell", "chelsea", "clock", "coffee", "coins",
          "grass", "gravel", "moon", "page", "rocket", "text")


@functools.cache
def _load(name: str) -> np.ndarray:
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)(), dtype=np.float64)
    if img.ndim == 3:  # luma of ITU-R BT.601: the grey a monochrome camera would record
        img = img[..., :3] @ np.array([0.299, 0.587, 0.114])
    img = img / 255.0
    img.setflags(write=False)
    return img


def photo(name: str) -> np.ndarray:
    """One photograph as grey levels in [0, 1], shape (rows, cols) float64 (read-only)."""
    if name not in PHOTOS:
        raise ConfigError(f"photo: expected one of {list(PHOTOS)}, got {name!r}")
    return _load(name)


def mirror_index(x, n: int) -> np.ndarray:
    """Fold coordinates ``x`` (any real values) into [0, n - 1] by reflection at the edges.

    The mirrored tiling has period ``2 (n - 1)`` and is continuous: sample
    centres ``0 .. n - 1`` map to themselves, ``n`` to ``n - 2``, ``-1`` to ``1``.
    """
    period = 2.0 * (n - 1)
    t = np.mod(np.asarray(x, dtype=np.float64), period)
    return np.where(t > n - 1, period - t, t)


def _normalised(name: str, scale: float, mean: float, std: float) -> np.ndarray:
    """The photograph prefiltered for ``scale`` photograph pixels per output sample, with
    its grey levels mapped to ``mean`` and standard deviation ``std``.

    Shrinking by ``scale > 1`` first blurs with a Gaussian of sigma
    ``sqrt(scale**2 - 1) / 2`` photograph pixels (the output sample's half
    width, less the photograph pixel's own), which brings the content above
    the new Nyquist frequency down to under a third before resampling.
    """
    img = photo(name)
    if scale > 1.0:
        img = ndimage.gaussian_filter(img, np.sqrt(scale**2 - 1.0) / 2.0, mode="mirror")
    return mean + std * (img - img.mean()) / max(float(img.std()), 1e-6)


def photo_map(name: str, rows: np.ndarray, cols: np.ndarray, *, scale: float, mean: float,
              std: float) -> np.ndarray:
    """Sample a photograph, mirror-tiled, at photograph coordinates in units of output samples.

    Parameters
    ----------
    name : str
        One of :data:`PHOTOS`.
    rows, cols : ndarray, shape (...)
        Positions in output samples; photograph pixel ``(rows * scale, cols * scale)``
        is read (bilinear interpolation) after mirror folding.
    scale : float
        Photograph pixels per output sample (output texel / photograph texel).
    mean, std : float
        Albedo mean and standard deviation of the whole photograph after mapping.

    Returns
    -------
    albedo : ndarray, shape (...)
    """
    img = _normalised(name, scale, mean, std)
    y = mirror_index(np.asarray(rows, dtype=np.float64) * scale, img.shape[0])
    x = mirror_index(np.asarray(cols, dtype=np.float64) * scale, img.shape[1])
    y, x = np.broadcast_arrays(y, x)
    return ndimage.map_coordinates(img, [y, x], order=1, mode="nearest")


def photo_tile(name: str, *, mean: float, std: float, rng: np.random.Generator) -> np.ndarray:
    """One period of the mirror-tiled photograph, shape (2 (R - 1), 2 (C - 1)) float64, at a
    random phase: a periodic texture whose lookup wraps (for flat backdrop surfaces)."""
    img = photo(name)
    R, C = img.shape
    y0, x0 = int(rng.integers(2 * (R - 1))), int(rng.integers(2 * (C - 1)))  # whole pixels: no blur
    rr, cc = np.mgrid[0:2 * (R - 1), 0:2 * (C - 1)].astype(np.float64)
    return photo_map(name, rr + y0, cc + x0, scale=1.0, mean=mean, std=std)
