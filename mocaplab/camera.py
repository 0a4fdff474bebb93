"""Cameras and rigs: projection with Brown distortion, undistortion, field cameras.

Convention
----------
* ``x_cam = R @ X_world + t`` (world2cam); the camera looks down +Z with
  x to the right and y down; units are metres.
* Pixel coordinates are (x, y) with x the column; the centre of pixel
  ``image[0, 0]`` is (0.0, 0.0), as in OpenCV.
* Distortion ``(k1, k2, p1, p2, k3)`` has OpenCV's order and meaning
  (Brown 1971): in normalised coordinates (x, y) with ``r^2 = x^2 + y^2``::

      x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
      y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y

  so :meth:`Camera.project` gives the pixels of ``cv2.projectPoints``.
* Interlaced video is processed one field at a time (``frame[parity::2]``);
  :meth:`Camera.field` returns the same camera in field coordinates, where
  ``y_field = (y_frame - parity) / 2`` and so ``fy`` is halved.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np

from .errors import ConfigError, RigError, check_array
from .rotations import matrix_from_rotvec, rotvec_from_matrix

__all__ = [
    "Camera",
    "Rig",
    "default_template",
    "distort",
    "distort_with_jacobian",
    "undistort",
]

def distort(xn, dist) -> np.ndarray:
    """Apply Brown distortion to normalised coordinates.

    Parameters
    ----------
    xn : array_like, shape (..., 2)
        Undistorted normalised coordinates ``(X/Z, Y/Z)``.
    dist : array_like, shape (5,)
        ``(k1, k2, p1, p2, k3)``.

    Returns
    -------
    xd : ndarray, shape (..., 2)
    """
    return _distort(check_array("xn", xn, (..., 2)), check_array("dist", dist, (5,)))


def _distort_parts(xn, dist):
    k1, k2, p1, p2, k3 = dist
    x = xn[..., 0]
    y = xn[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1), x, y, r2, radial


def _distort(xn, dist):
    return _distort_parts(xn, dist)[0]


def _distort_jacobian(xn, dist):
    k1, k2, p1, p2, k3 = dist
    out, x, y, r2, radial = _distort_parts(xn, dist)
    g = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    J = np.empty(xn.shape[:-1] + (2, 2))
    J[..., 0, 0] = radial + 2.0 * x * x * g + 2.0 * p1 * y + 6.0 * p2 * x
    J[..., 0, 1] = 2.0 * x * y * g + 2.0 * p1 * x + 2.0 * p2 * y
    J[..., 1, 0] = J[..., 0, 1]
    J[..., 1, 1] = radial + 2.0 * y * y * g + 6.0 * p1 * y + 2.0 * p2 * x
    return out, J


def distort_with_jacobian(xn, dist) -> tuple[np.ndarray, np.ndarray]:
    """:func:`distort` and its Jacobian with respect to ``xn``.

    Returns
    -------
    xd : ndarray, shape (..., 2)
    J : ndarray, shape (..., 2, 2)
        ``d xd / d xn``.
    """
    return _distort_jacobian(check_array("xn", xn, (..., 2)), check_array("dist", dist, (5,)))


def undistort(xd, dist, *, tol: float = 1e-15, max_iter: int = 20) -> np.ndarray:
    """Invert :func:`distort` by Newton's method (to about 1e-15 in normalised units).

    Parameters
    ----------
    xd : array_like, shape (..., 2)
        Distorted normalised coordinates.
    dist : array_like, shape (5,)

    Returns
    -------
    xn : ndarray, shape (..., 2)
        NaN where Newton's method does not converge (far outside the lens's
        valid field, where the polynomial folds back).
    """
    xd = check_array("xd", xd, (..., 2))
    dist = check_array("dist", dist, (5,))
    if not np.any(dist):
        return xd.copy()
    xn = xd.copy()
    for _ in range(max_iter):
        f, J = _distort_jacobian(xn, dist)
        r = f - xd
        det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
        dx = (J[..., 1, 1] * r[..., 0] - J[..., 0, 1] * r[..., 1]) / det
        dy = (-J[..., 1, 0] * r[..., 0] + J[..., 0, 0] * r[..., 1]) / det
        xn[..., 0] -= dx
        xn[..., 1] -= dy
        if np.nanmax(np.abs(r), initial=0.0) < tol:
            break
    resid = np.abs(_distort(xn, dist) - xd).max(axis=-1)
    xn[~(resid < 1e-9)] = np.nan
    return xn


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with Brown distortion (see the module's Convention).

    Attributes
    ----------
    name : str
    width, height : int
        Image size in pixels.
    fx, fy, cx, cy : float
        Focal lengths and principal point in pixels.
    dist : tuple of 5 floats
        ``(k1, k2, p1, p2, k3)``, OpenCV order.
    rotvec : tuple of 3 floats
        World2cam rotation as a rotation vector (radians).
    t : tuple of 3 floats
        World2cam translation (metres).
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    rotvec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tvec: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        for attr, n in (("dist", 5), ("rotvec", 3), ("tvec", 3)):
            v = check_array(f"Camera.{attr}", getattr(self, attr), (n,))
            object.__setattr__(self, attr, tuple(float(x) for x in v))
        for attr in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, attr, float(getattr(self, attr)))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # -- construction ----------------------------------------------------
    @classmethod
    def from_matrices(cls, name: str, size: tuple[int, int], K, dist, R, t) -> Camera:
        """Build a camera from ``K`` (3, 3), ``dist`` (5,), ``R`` (3, 3) and ``t`` (3,)."""
        K = check_array("K", K, (3, 3), finite=True)
        dist = np.zeros(5) if dist is None else check_array("dist", dist, (5,), finite=True)
        t = check_array("t", t, (3,), finite=True)
        return cls(name, size[0], size[1], K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                   tuple(dist), tuple(rotvec_from_matrix(R)), tuple(t))

    def with_pose(self, R, t) -> Camera:
        """The same camera at another pose (world2cam ``R``, ``t``)."""
        t = check_array("t", t, (3,), finite=True)
        return replace(self, rotvec=tuple(rotvec_from_matrix(R)), tvec=tuple(t))

    def field(self, parity: int) -> Camera:
        """This camera in the coordinates of field ``frame[parity::2]``.

        A frame row ``y`` is field row ``(y - parity) / 2``: ``fy`` and ``cy``
        are halved (``cy`` after shifting by the parity) and the height is the
        number of rows in the field.
        """
        if parity not in (0, 1):
            raise ConfigError(f"parity: expected 0 or 1, got {parity!r}")
        rows = (self.height - parity + 1) // 2
        return replace(self, height=rows, fy=self.fy / 2.0, cy=(self.cy - parity) / 2.0)

    # -- matrices ----------------------------------------------------------
    @cached_property
    def R(self) -> np.ndarray:
        """World2cam rotation matrix, shape (3, 3)."""
        R = matrix_from_rotvec(self.rotvec)
        R.setflags(write=False)
        return R

    @cached_property
    def t(self) -> np.ndarray:
        """World2cam translation, shape (3,)."""
        t = np.array(self.tvec)
        t.setflags(write=False)
        return t

    @cached_property
    def K(self) -> np.ndarray:
        """Camera matrix, shape (3, 3)."""
        K = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
        K.setflags(write=False)
        return K

    @cached_property
    def dist_array(self) -> np.ndarray:
        d = np.array(self.dist)
        d.setflags(write=False)
        return d

    @property
    def centre(self) -> np.ndarray:
        """Projection centre in world coordinates, shape (3,)."""
        return -self.R.T @ self.t

    @property
    def viewing_direction(self) -> np.ndarray:
        """Unit optical axis in world coordinates, shape (3,)."""
        return self.R[2].copy()

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)``."""
        return (self.width, self.height)

    # -- mappings ----------------------------------------------------------
    def world_to_camera(self, X) -> np.ndarray:
        """Camera coordinates of world points, (..., 3) -> (..., 3)."""
        X = check_array("X", X, (..., 3))
        return X @ self.R.T + self.t

    def normalized_to_pixel(self, xn) -> np.ndarray:
        """Distort normalised coordinates and apply K, (..., 2) -> (..., 2)."""
        xd = distort(xn, self.dist_array)
        return np.stack([self.fx * xd[..., 0] + self.cx, self.fy * xd[..., 1] + self.cy], -1)

    def pixel_to_normalized(self, xy) -> np.ndarray:
        """Undistorted normalised coordinates of pixels, (..., 2) -> (..., 2)."""
        xy = check_array("xy", xy, (..., 2))
        xd = np.stack([(xy[..., 0] - self.cx) / self.fx, (xy[..., 1] - self.cy) / self.fy], -1)
        return undistort(xd, self.dist_array)

    def undistort_pixels(self, xy) -> np.ndarray:
        """Pixels of an ideal (distortion-free) camera with the same K, (..., 2) -> (..., 2)."""
        xn = self.pixel_to_normalized(xy)
        return np.stack([self.fx * xn[..., 0] + self.cx, self.fy * xn[..., 1] + self.cy], -1)

    def project(self, X) -> np.ndarray:
        """Project world points to pixels.

        Parameters
        ----------
        X : array_like, shape (..., 3)

        Returns
        -------
        xy : ndarray, shape (..., 2)
            NaN for points on or behind the camera plane (Z <= 0).
        """
        Xc = self.world_to_camera(X)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = Xc[..., :2] / np.where(z > 0, z, np.nan)[..., None]
        return self.normalized_to_pixel(xn)

    def project_with_jacobian(self, X):
        """Project world points and return the Jacobian of the pixels wrt X.

        Returns
        -------
        xy : ndarray, shape (N, 2)
        J : ndarray, shape (N, 2, 3)
            ``d xy / d X``.
        """
        Xc = self.world_to_camera(X)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            iz = 1.0 / np.where(z > 0, z, np.nan)
        xn = Xc[..., :2] * iz[..., None]
        xd, Jd = _distort_jacobian(xn, self.dist_array)
        xy = np.stack([self.fx * xd[..., 0] + self.cx, self.fy * xd[..., 1] + self.cy], -1)
        Jp = np.zeros(Xc.shape[:-1] + (2, 3))
        Jp[..., 0, 0] = iz
        Jp[..., 1, 1] = iz
        Jp[..., 0, 2] = -xn[..., 0] * iz
        Jp[..., 1, 2] = -xn[..., 1] * iz
        F = np.array([self.fx, self.fy])[:, None]
        J = (F * Jd) @ Jp @ self.R
        return xy, J

    def in_image(self, xy, margin: float = 0.0) -> np.ndarray:
        """True where pixel coordinates lie inside the image (less ``margin``), (..., 2) -> (...)."""
        xy = check_array("xy", xy, (..., 2))
        lo = -0.5 + margin
        return (
            (xy[..., 0] >= lo) & (xy[..., 0] <= self.width - 0.5 - margin)
            & (xy[..., 1] >= lo) & (xy[..., 1] <= self.height - 0.5 - margin)
        )


@dataclass(frozen=True)
class Rig:
    """An ordered set of cameras (e.g. left, center, right).

    Indexing takes a position or a camera name.
    """

    cameras: tuple[Camera, ...]
    meta: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self):
        cams = tuple(self.cameras)
        if not cams:
            raise RigError("Rig: expected at least one camera")
        names = [c.name for c in cams]
        if len(set(names)) != len(names):
            raise RigError(f"Rig: camera names must be unique, got {names}")
        object.__setattr__(self, "cameras", cams)
        object.__setattr__(self, "meta", dict(self.meta))

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras)

    def __getitem__(self, key: int | str) -> Camera:
        if isinstance(key, str):
            return self.cameras[self.index(key)]
        return self.cameras[key]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no camera named {name!r}; the rig has {self.names}") from None

    def project(self, X) -> np.ndarray:
        """Project world points (N, 3) into every camera: (C, N, 2)."""
        return np.stack([c.project(X) for c in self.cameras])

    def field(self, parity: int) -> Rig:
        """Every camera in field coordinates (see :meth:`Camera.field`)."""
        return Rig(tuple(c.field(parity) for c in self.cameras), self.meta)


def default_template(n_cameras: int) -> int:
    """The template camera when none is named: the middle one, index ``n_cameras // 2``.

    Every stage that matches a template image against the others (seeds,
    surfaces, the seed picker) and the calibration's reference camera take
    this default, so a rig is read the same way everywhere.  For the paper's
    line of three (left, centre, right) it is the centre camera, which sees
    the other two at the smallest angles; with two cameras it is the second
    (index 1); with an even count, the right one of the middle pair.
    """
    n = int(n_cameras)
    if n < 1:
        raise ConfigError(f"n_cameras: expected at least one camera, got {n_cameras!r}")
    return n // 2
