"""The reference-bar sequence (Maas 1998): two bright targets a known distance apart.

The bar is moved through the walking volume; at each position every camera
takes one image.  Images are dark (the targets are retro-reflective and lit
by lamps beside the lenses) with the targets as bright discs, the bar itself
faint, and what makes real sequences hard: targets occluded in some cameras,
targets half covered (their centroid would be biased), targets outside an
image, and stray reflections (elongated glints, large blobs, small specks).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mocaplab.camera import Rig

from .config import BarConfig

__all__ = ["BarSequence", "bar_positions", "render_bar_image"]

VISIBLE, OCCLUDED, PARTIAL, OUTSIDE = 0, 1, 2, 3


@dataclass(frozen=True)
class BarSequence:
    """Ground truth of the bar sequence.

    Attributes
    ----------
    targets : ndarray, shape (P, 2, 3)
        World positions of the two targets per bar position.
    state : ndarray of int8, shape (C, P, 2)
        0 visible, 1 occluded, 2 half covered, 3 outside the image.
    projections : ndarray, shape (C, P, 2, 2)
        True image positions of the target centres (pixels), NaN behind the camera.
    strays : ndarray, shape (K, 4)
        Stray reflections: camera, position, x, y.
    """

    targets: np.ndarray
    state: np.ndarray
    projections: np.ndarray
    strays: np.ndarray


def bar_positions(cfg: BarConfig, rig: Rig, rng: np.random.Generator) -> np.ndarray:
    """Target positions (P, 2, 3): centres fill the volume, orientations vary.

    Orientations are drawn uniformly on the sphere but kept away from the
    mean viewing direction (a bar pointing at the cameras shows both targets
    on top of each other).
    """
    lo = np.array([v[0] for v in cfg.volume])
    hi = np.array([v[1] for v in cfg.volume])
    view = np.mean([c.viewing_direction for c in rig], axis=0)
    view /= np.linalg.norm(view)
    out = []
    while len(out) < cfg.positions:
        c = lo + (hi - lo) * rng.uniform(size=3)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        if abs(u @ view) > 0.75:
            continue
        a, b = c - 0.5 * cfg.length * u, c + 0.5 * cfg.length * u
        if min(a[2], b[2]) < 0.05:
            continue
        out.append((a, b))
    return np.array(out)


def _disc(img, cam, centre, radius, peak, rng, cover=None, S=4):
    """Add a lit sphere of ``radius`` at world ``centre``, sampled S x S per pixel."""
    p = cam.project(centre[None])[0]
    dist = np.linalg.norm(cam.world_to_camera(centre[None])[0])
    r_px = radius * cam.fx / dist
    half = int(np.ceil(r_px + 3))
    x0, y0 = int(np.floor(p[0])) - half, int(np.floor(p[1])) - half
    n = 2 * half + 2
    xs = x0 + np.arange(n)
    ys = y0 + np.arange(n)
    off = (np.arange(S) + 0.5) / S - 0.5
    sx = (xs[:, None] + off[None, :]).ravel()
    sy = (ys[:, None] + off[None, :]).ravel()
    SX, SY = np.meshgrid(sx, sy)
    xn = cam.pixel_to_normalized(np.stack([SX, SY], -1))
    rays = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], -1) @ cam.R
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    v = centre - cam.centre
    along = rays @ v
    perp2 = np.maximum(v @ v - along**2, 0.0)
    inside = perp2 < radius**2
    # Retro-reflection is bright over the disc with a soft limb.
    val = np.where(inside, 0.8 + 0.2 * np.sqrt(np.clip(1 - perp2 / radius**2, 0, 1)), 0.0)
    if cover is not None:
        # A straight occluding edge through the disc hides one side.
        n_dir, d0 = cover
        val = np.where((SX - p[0]) * n_dir[0] + (SY - p[1]) * n_dir[1] > d0 * r_px, 0.0, val)
    pix = val.reshape(n, S, n, S).mean(axis=(1, 3)) * peak
    H, W = img.shape
    ya, yb = max(y0, 0), min(y0 + n, H)
    xa, xb = max(x0, 0), min(x0 + n, W)
    if ya < yb and xa < xb:
        img[ya:yb, xa:xb] += pix[ya - y0:yb - y0, xa - x0:xb - x0]


def _rod(img, cam, a, b, width, level):
    """A faint bar between the targets."""
    pa, pb = cam.project(np.stack([a, b]))
    if not np.all(np.isfinite([pa, pb])):
        return
    H, W = img.shape
    lo = np.floor(np.minimum(pa, pb) - 5).astype(int)
    hi = np.ceil(np.maximum(pa, pb) + 5).astype(int)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [W - 1, H - 1])
    if np.any(lo >= hi):
        return
    X, Y = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    d = pb - pa
    t = np.clip(((X - pa[0]) * d[0] + (Y - pa[1]) * d[1]) / max(d @ d, 1e-9), 0.08, 0.92)
    dist = np.hypot(X - (pa[0] + t * d[0]), Y - (pa[1] + t * d[1]))
    img[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1] += level * np.clip(1.0 - dist / width, 0, 1)


def _stray(img, rng):
    """A glint that is not a target: elongated, large, or a small speck."""
    H, W = img.shape
    kind = rng.integers(3)
    cx, cy = rng.uniform(20, W - 20), rng.uniform(20, H - 20)
    if kind == 0:
        a, b = rng.uniform(6, 14), rng.uniform(0.8, 1.6)  # streak
    elif kind == 1:
        a = b = rng.uniform(9, 16)  # large blob
    else:
        a = b = rng.uniform(0.5, 0.9)  # speck
    ang = rng.uniform(0, np.pi)
    half = int(np.ceil(max(a, b) + 3))
    X, Y = np.meshgrid(np.arange(-half, half + 1) + int(cx), np.arange(-half, half + 1) + int(cy))
    u = (X - cx) * np.cos(ang) + (Y - cy) * np.sin(ang)
    v = -(X - cx) * np.sin(ang) + (Y - cy) * np.cos(ang)
    val = rng.uniform(150, 230) * np.exp(-0.5 * ((u / a) ** 2 + (v / b) ** 2) ** 2)
    ya, yb = max(int(cy) - half, 0), min(int(cy) + half + 1, H)
    xa, xb = max(int(cx) - half, 0), min(int(cx) + half + 1, W)
    img[ya:yb, xa:xb] += val[ya - (int(cy) - half):yb - (int(cy) - half),
                             xa - (int(cx) - half):xb - (int(cx) - half)]
    return cx, cy


def render_bar_image(cfg: BarConfig, rig: Rig, c: int, targets, states, gain, offset,
                     rng: np.random.Generator):
    """One camera's image of one bar position; returns (uint8 image, stray xy list)."""
    cam = rig[c]
    H, W = cam.height, cam.width
    yy, xx = np.mgrid[0:H, 0:W]
    img = (18.0 + 6.0 * (xx / W) + 4.0 * (yy / H)).astype(np.float64)
    a, b = targets
    rod_width = 0.006 * cam.fx / max(np.linalg.norm(cam.world_to_camera(0.5 * (a + b))), 1e-3)
    _rod(img, cam, a, b, max(rod_width, 0.8), 9.0)  # a dark, matt bar
    for k in range(2):
        if states[k] in (OCCLUDED, OUTSIDE):
            continue
        cover = None
        if states[k] == PARTIAL:
            ang = rng.uniform(0, 2 * np.pi)
            cover = (np.array([np.cos(ang), np.sin(ang)]), rng.uniform(-0.3, 0.2))
        _disc(img, cam, targets[k], cfg.target_radius, 215.0, rng, cover)
    strays = []
    if rng.uniform() < cfg.stray_rate:
        for _ in range(rng.integers(1, 3)):
            strays.append(_stray(img, rng))
    if cfg.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), cfg.blur)
    img = gain * img + offset + rng.normal(0.0, cfg.noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), strays


def bar_truth(cfg: BarConfig, rig: Rig, rng: np.random.Generator) -> BarSequence:
    """Positions, per-camera target states and true projections of a bar sequence."""
    targets = bar_positions(cfg, rig, rng)
    C, P = len(rig), len(targets)
    proj = np.stack([cam.project(targets.reshape(-1, 3)).reshape(P, 2, 2) for cam in rig])
    state = np.zeros((C, P, 2), np.int8)
    for c, cam in enumerate(rig):
        inside = cam.in_image(proj[c], margin=8.0) & np.all(np.isfinite(proj[c]), axis=-1)
        state[c][~inside] = OUTSIDE
        u = rng.uniform(size=(P, 2))
        state[c][inside & (u < cfg.occlusion_rate)] = OCCLUDED
        state[c][inside & (u >= cfg.occlusion_rate)
                 & (u < cfg.occlusion_rate + cfg.partial_rate)] = PARTIAL
    return BarSequence(targets, state, proj, np.zeros((0, 4)))
