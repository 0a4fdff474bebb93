"""Helpers shared by the tests and the benchmarks: synthetic data with known truth."""

from __future__ import annotations

import numpy as np

from .camera import Camera

__all__ = ["correlated_noise", "correlated_pair", "curved_pair", "moving_plane", "points_in_front",
           "random_camera",
           "warped_pair", "wave_texture"]


def random_camera(rng: np.random.Generator, name: str = "cam", w: int = 768, h: int = 576) -> Camera:
    """A camera with random focal length, principal point, distortion and pose (for tests)."""
    f = rng.uniform(500, 1500)
    dist = (rng.uniform(-0.3, 0.1), rng.uniform(-0.1, 0.2), rng.uniform(-2e-3, 2e-3),
            rng.uniform(-2e-3, 2e-3), rng.uniform(-0.05, 0.05))
    return Camera(name, w, h, f, f * rng.uniform(0.98, 1.02), w / 2 + rng.uniform(-20, 20),
                  h / 2 + rng.uniform(-20, 20), dist, tuple(rng.normal(0, 0.6, 3)),
                  tuple(rng.normal(0, 1.0, 3)))


def points_in_front(cam: Camera, rng: np.random.Generator, n: int = 500) -> np.ndarray:
    """``n`` world points (n, 3) in ``cam``'s field of view, 1-8 m in front of it."""
    xn = rng.uniform(-0.35, 0.35, (n, 2))
    z = rng.uniform(1.0, 8.0, n)
    Xc = np.concatenate([xn * z[:, None], z[:, None]], 1)
    return (Xc - cam.t) @ cam.R


def wave_texture(rng: np.random.Generator, *, waves: int = 40, fmax: float = 0.22,
                 mean: float = 128.0):
    """A band-limited random texture ``f(x, y)``: a sum of plane waves below ``fmax`` cycles/px.

    Being a closed-form function, it can be sampled exactly at warped
    coordinates, so a warped copy has no interpolation error in it.
    """
    f = rng.uniform(0.02, fmax, waves)
    th = rng.uniform(0, np.pi, waves)
    ph = rng.uniform(0, 2 * np.pi, waves)
    amp = rng.uniform(5, 15, waves)

    def tex(x, y):
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        arg = 2 * np.pi * f * (np.cos(th) * x[..., None] + np.sin(th) * y[..., None]) + ph
        return mean + np.sum(amp * np.cos(arg), axis=-1)

    return tex


def warped_pair(rng: np.random.Generator, A, c, *, gain: float = 1.0, offset: float = 0.0,
                noise: float = 0.0, size=(120, 140)):
    """Template ``T(x) = f(x)`` and search ``S(x') = gain f(A^-1 (x' - c)) + offset``, plus noise.

    A template point ``x`` corresponds to ``A x + c`` in the search image.
    Returns float64 images ``(T, S)`` of shape ``size``.
    """
    tex = wave_texture(rng)
    A = np.asarray(A, dtype=np.float64)
    H, W = size
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    Ai = np.linalg.inv(A)
    u = Ai[0, 0] * (x - c[0]) + Ai[0, 1] * (y - c[1])
    v = Ai[1, 0] * (x - c[0]) + Ai[1, 1] * (y - c[1])
    T = tex(x, y) + rng.normal(0, noise, (H, W))
    S = gain * tex(u, v) + offset + rng.normal(0, noise, (H, W))
    return T, S


def correlated_noise(rng: np.random.Generator, shape, *, sigma: float, blur: float) -> np.ndarray:
    """Gaussian noise of standard deviation ``sigma``, spatially correlated over ``blur`` pixels.

    White noise blurred by a Gaussian of standard deviation ``blur`` pixels
    (none for 0) and rescaled to ``sigma``: its correlation between pixels
    ``d`` apart is ``exp(-d^2 / (4 blur^2))``, the way optical blur,
    interpolation and demosaicing correlate the errors of real images.
    Returns a float64 array of ``shape``.
    """
    from scipy.ndimage import gaussian_filter

    z = rng.normal(0.0, 1.0, shape)
    if blur > 0:
        z = gaussian_filter(z, blur, mode="wrap")
        z /= np.sum(_gaussian_taps(blur) ** 2)  # the separable filter's gain on the deviation
    return sigma * z


def _gaussian_taps(blur: float) -> np.ndarray:
    """The normalised 1-D Gaussian taps ``scipy.ndimage.gaussian_filter`` uses (radius 4 sigma)."""
    r = int(4.0 * blur + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / blur) ** 2)
    return k / k.sum()


def correlated_pair(rng: np.random.Generator, A, c, *, blur: float, noise: float,
                    gain: float = 1.0, offset: float = 0.0, size=(120, 140)):
    """:func:`warped_pair` with :func:`correlated_noise` of ``noise`` grey levels over ``blur`` px.

    The two images get independent noise.  Returns float64 images ``(T, S)``
    of shape ``size``; a template point ``x`` corresponds to ``A x + c``.
    """
    T, S = warped_pair(rng, A, c, gain=gain, offset=offset, size=size)
    T = T + correlated_noise(rng, T.shape, sigma=noise, blur=blur)
    S = S + correlated_noise(rng, S.shape, sigma=noise, blur=blur)
    return T, S


def curved_pair(rng: np.random.Generator, *, bend: float = 0.004, noise: float = 0.0,
                size=(200, 200)):
    """A search image bent by a second-order mapping, as a curved surface seen from two views.

    ``S(x', y') = f(x' - bend x'^2 + ..., y')`` about the image centre; returns
    ``(T, S, correspond)`` where ``correspond(xy)`` gives the exact search
    position (N, 2) of template points (Newton's method on the mapping).
    """
    tex = wave_texture(rng)
    H, W = size
    cx, cy = (W - 1) / 2, (H - 1) / 2
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)

    def inverse(xs, ys):  # search -> template
        u = xs - cx
        return xs - bend * u * u, ys + 0.5 * bend * u * (ys - cy) * 0.2

    u, v = inverse(x, y)
    T = tex(x, y) + rng.normal(0, noise, (H, W))
    S = tex(u, v) + rng.normal(0, noise, (H, W))

    def correspond(xy):
        xy = np.asarray(xy, dtype=np.float64)
        p = xy.copy()
        for _ in range(50):
            gu, gv = inverse(p[:, 0], p[:, 1])
            r = np.stack([gu, gv], 1) - xy
            h = 1e-6
            ju = (np.stack(inverse(p[:, 0] + h, p[:, 1]), 1) - np.stack([gu, gv], 1)) / h
            jv = (np.stack(inverse(p[:, 0], p[:, 1] + h), 1) - np.stack([gu, gv], 1)) / h
            J = np.stack([ju, jv], 2)
            p = p - np.linalg.solve(J, r[..., None])[..., 0]
        return p

    return T, S, correspond


def occlusion_pair(rng: np.random.Generator, *, front=(60, 100), shifts=(2.0, 6.0),
                   size=(120, 160)):
    """A textured strip in front of a textured background, seen from two views.

    In the template, columns ``front[0] <= x < front[1]`` show the front
    surface; the search view sees the background shifted by ``shifts[0]`` and
    the strip by ``shifts[1]`` pixels along x (the strip, being nearer, has
    the larger disparity and hides a band of the background).  Returns
    ``(T, S, labels)``: float64 images and the template's surface label per
    pixel (0 background, 1 front).
    """
    back, strip = wave_texture(rng), wave_texture(rng)
    H, W = size
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    a, b = front
    T = np.where((x >= a) & (x < b), strip(x, y), back(x, y))
    inside = (x - shifts[1] >= a) & (x - shifts[1] < b)
    S = np.where(inside, strip(x - shifts[1], y), back(x - shifts[0], y))
    labels = ((x >= a) & (x < b)).astype(int)
    return T, S, labels


def moving_plane(rng: np.random.Generator, *, frames: int = 6, cameras: int = 3,
                 size=(160, 120), focal: float = 300.0, depth: float = 2.0,
                 baseline: float = 0.2, velocity=(8.0, 2.0), acceleration=(1.0, -0.5),
                 noise: float = 0.0):
    """A textured fronto-parallel plane moving in its own plane, seen by a row of cameras.

    The cameras look down +Z (world2cam ``R = I``), ``baseline`` apart along x; the
    plane ``Z = depth`` carries a band-limited texture (:func:`wave_texture`, sampled
    exactly) that translates by ``velocity`` pixels per frame (in the image, at
    frame 0) plus ``acceleration`` pixels per frame squared.

    Returns
    -------
    images : ndarray, shape (frames, cameras, H, W), float64
    rig : Rig
    motion : callable
        ``motion(k)`` gives the plane's displacement (3,) in metres at frame ``k``
        (world points of the plane at frame 0 plus this are their positions then).
    """
    from .camera import Rig

    W, H = size
    tex = wave_texture(rng, fmax=0.2)
    pix = depth / focal  # metres per pixel on the plane
    cams = [Camera(f"c{i}", W, H, focal, focal, (W - 1) / 2, (H - 1) / 2,
                   tvec=(-(i - (cameras - 1) / 2) * baseline, 0.0, 0.0)) for i in range(cameras)]
    v = np.asarray(velocity, float)
    a = np.asarray(acceleration, float)

    def motion(k: int) -> np.ndarray:
        d = (v * k + 0.5 * a * k * k) * pix
        return np.array([d[0], d[1], 0.0])

    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    images = np.empty((frames, cameras, H, W))
    for k in range(frames):
        m = motion(k)
        for c, cam in enumerate(cams):
            X = (xs - cam.cx) / focal * depth - cam.tvec[0]
            Y = (ys - cam.cy) / focal * depth
            images[k, c] = tex((X - m[0]) / pix, (Y - m[1]) / pix)
    if noise:
        images += rng.normal(0.0, noise, images.shape)
    return images, Rig(tuple(cams)), motion
