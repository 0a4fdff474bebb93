"""Target detection in the reference-bar images (section 2.1 of the paper).

The bar carries two retro-reflective targets; in every image they are bright
blobs measured by grey-value-weighted centroids.  Candidates that are too
small, too large, elongated, faint, ragged or cut by the image border are
kept with a reason code (stray reflections are the common case), so that a
person can see why a target was refused.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import check_array

__all__ = [
    "ACCEPTED",
    "BORDER",
    "ELONGATED",
    "FAINT",
    "LARGE",
    "RAGGED",
    "REASONS",
    "SMALL",
    "TargetConfig",
    "Targets",
    "detect_targets",
]


@dataclass(frozen=True)
class TargetConfig:
    """How bright blobs become target candidates and which are accepted."""

    k_sigma: float = 6.0          # threshold = local background + k_sigma * noise
    min_contrast: float = 40.0    # peak above background, grey levels
    min_area: int = 4             # pixels above the threshold
    max_area: int = 400
    min_roundness: float = 0.65   # sqrt(smaller / larger second moment); a disc is 1
    max_fill: float = 1.35        # area / (pi a b) of the moment ellipse; ragged blobs exceed it
    background_size: int = 31     # box size of the background estimate, pixels


# Reasons a candidate is rejected.
ACCEPTED, SMALL, LARGE, ELONGATED, FAINT, BORDER, RAGGED = range(7)
REASONS = ("accepted", "too small", "too large", "elongated", "faint", "on the border", "ragged")


@dataclass(frozen=True)
class Targets:
    """Target candidates of one image.

    Attributes
    ----------
    xy : ndarray, shape (K, 2)
        Grey-value-weighted centroids, pixels.
    area : ndarray, shape (K,)
        Pixels above the threshold.
    peak : ndarray, shape (K,)
        Grey level above the background.
    roundness : ndarray, shape (K,)
    reason : ndarray of int, shape (K,)
        0 (``ACCEPTED``) for accepted, else a code of ``REASONS``.
    """

    xy: np.ndarray
    area: np.ndarray
    peak: np.ndarray
    roundness: np.ndarray
    reason: np.ndarray

    @property
    def accepted(self) -> np.ndarray:
        """The accepted centroids, shape (K_accepted, 2)."""
        return self.xy[self.reason == ACCEPTED]


def detect_targets(image, config: TargetConfig = TargetConfig()) -> Targets:
    """Bright blobs with sub-pixel centroids, size and roundness checks.

    Parameters
    ----------
    image : ndarray of uint8, shape (H, W)
    config : TargetConfig

    Returns
    -------
    Targets

    Notes
    -----
    Over the pixels of a blob above the threshold ``t`` the centroid is
    ``x_c = sum((g - t) x) / sum(g - t)`` (a grey-value-weighted centroid,
    e.g. Luhmann et al., Close-Range Photogrammetry, section 5.4.2); the local
    background is a box median and the noise the median absolute deviation.

    Examples
    --------
    >>> import numpy as np
    >>> img = np.full((60, 80), 20, np.uint8)
    >>> yy, xx = np.mgrid[:60, :80]
    >>> img[(xx - 40.0) ** 2 + (yy - 25.0) ** 2 <= 9] = 220
    >>> detect_targets(img).accepted.round(3)
    array([[40., 25.]])
    """
    img = check_array("image", image, ("H", "W"), dtype=None)
    H, W = img.shape
    # Background from a quarter-size median; noise from its residuals (MAD).
    k = config.background_size | 1
    small = cv2.resize(img, (W // 4, H // 4), interpolation=cv2.INTER_AREA)
    bg_small = cv2.medianBlur(small, max(3, (k // 4) | 1)).astype(np.float32)
    resid = small.astype(np.float32) - bg_small
    # averaging 4x4 pixels divides the noise by 4
    sigma = 4.0 * 1.4826 * float(np.median(np.abs(resid - np.median(resid)))) + 0.5
    lift = max(config.k_sigma * sigma, 0.5 * config.min_contrast)
    bg = cv2.resize(bg_small, (W, H), interpolation=cv2.INTER_LINEAR)
    t = bg + lift
    g = img.astype(np.float32)
    mask = (g > t).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        e = np.zeros((0,))
        return Targets(np.zeros((0, 2)), e, e, e, e.astype(int))
    ys, xs = np.nonzero(labels)
    lab = labels[ys, xs]
    w = (g[ys, xs] - t[ys, xs]).astype(np.float64)
    s0 = np.bincount(lab, w, n)[1:]
    sx = np.bincount(lab, w * xs, n)[1:]
    sy = np.bincount(lab, w * ys, n)[1:]
    cx, cy = sx / s0, sy / s0
    dx = xs - cx[lab - 1]
    dy = ys - cy[lab - 1]
    mxx = np.bincount(lab, w * dx * dx, n)[1:] / s0
    myy = np.bincount(lab, w * dy * dy, n)[1:] / s0
    mxy = np.bincount(lab, w * dx * dy, n)[1:] / s0
    tr, det = mxx + myy, mxx * myy - mxy**2
    disc = np.sqrt(np.maximum(tr**2 / 4 - det, 0))
    l1, l2 = tr / 2 + disc, np.maximum(tr / 2 - disc, 0)
    roundness = np.sqrt(l2 / np.maximum(l1, 1e-12))
    peak = np.zeros(n)
    np.maximum.at(peak, lab, (g[ys, xs] - bg[ys, xs]).astype(np.float64))
    peak = peak[1:]
    area = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
    # unweighted moments for the fill ratio of ragged shapes
    fill = area / (np.pi * 4 * np.sqrt(np.maximum(l1 * l2, 1e-12)) + 1e-12)
    x0, y0 = stats[1:, cv2.CC_STAT_LEFT], stats[1:, cv2.CC_STAT_TOP]
    x1 = x0 + stats[1:, cv2.CC_STAT_WIDTH]
    y1 = y0 + stats[1:, cv2.CC_STAT_HEIGHT]
    reason = np.full(n - 1, ACCEPTED)
    reason[fill > config.max_fill * 4] = RAGGED
    reason[roundness < config.min_roundness] = ELONGATED
    reason[peak < config.min_contrast] = FAINT
    reason[area > config.max_area] = LARGE
    reason[area < config.min_area] = SMALL
    reason[(x0 <= 0) | (y0 <= 0) | (x1 >= W) | (y1 >= H)] = BORDER
    return Targets(np.stack([cx, cy], 1), area, peak, roundness, reason)
