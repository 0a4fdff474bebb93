"""Cameras and rigs: projection with Brown distortion and rig file formats.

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

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np

from .errors import RigFileError, ShapeError
from .geometry import matrix_from_rotvec, rotvec_from_matrix

__all__ = [
    "Camera",
    "Rig",
    "distort",
    "rig_from_dict",
    "rig_from_toml",
    "rig_to_dict",
    "rig_to_toml",
    "undistort",
]

RIG_FORMAT = "mocaplab-rig"
RIG_VERSION = 1


def _points(name: str, a, last: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != last:
        raise ShapeError(f"{name}: expected shape (..., {last}), got {a.shape}")
    return a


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
    return _distort(_points("xn", xn, 2), np.asarray(dist, dtype=np.float64))[0]


def _distort(xn, dist, jacobian: bool = False):
    k1, k2, p1, p2, k3 = dist
    x = xn[..., 0]
    y = xn[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    out = np.stack([xd, yd], axis=-1)
    if not jacobian:
        return out, None
    g = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    J = np.empty(xn.shape[:-1] + (2, 2))
    J[..., 0, 0] = radial + 2.0 * x * x * g + 2.0 * p1 * y + 6.0 * p2 * x
    J[..., 0, 1] = 2.0 * x * y * g + 2.0 * p1 * x + 2.0 * p2 * y
    J[..., 1, 0] = J[..., 0, 1]
    J[..., 1, 1] = radial + 2.0 * y * y * g + 6.0 * p1 * y + 2.0 * p2 * x
    return out, J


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
    xd = _points("xd", xd, 2)
    dist = np.asarray(dist, dtype=np.float64)
    if not np.any(dist):
        return xd.copy()
    xn = xd.copy()
    for _ in range(max_iter):
        f, J = _distort(xn, dist, jacobian=True)
        r = f - xd
        det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
        dx = (J[..., 1, 1] * r[..., 0] - J[..., 0, 1] * r[..., 1]) / det
        dy = (-J[..., 1, 0] * r[..., 0] + J[..., 0, 0] * r[..., 1]) / det
        xn[..., 0] -= dx
        xn[..., 1] -= dy
        if np.nanmax(np.abs(r), initial=0.0) < tol:
            break
    resid = np.abs(_distort(xn, dist)[0] - xd).max(axis=-1)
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
            v = tuple(float(x) for x in np.asarray(getattr(self, attr), dtype=np.float64).ravel())
            if len(v) != n:
                raise ShapeError(f"Camera.{attr}: expected {n} numbers, got {len(v)}")
            object.__setattr__(self, attr, v)
        for attr in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, attr, float(getattr(self, attr)))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # -- construction ----------------------------------------------------
    @classmethod
    def from_matrices(cls, name: str, size: tuple[int, int], K, dist, R, t) -> Camera:
        """Build a camera from ``K`` (3, 3), ``dist`` (5,), ``R`` (3, 3) and ``t`` (3,)."""
        K = np.asarray(K, dtype=np.float64)
        dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
        return cls(name, size[0], size[1], K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                   tuple(dist), tuple(rotvec_from_matrix(R)), tuple(np.ravel(t)))

    def with_pose(self, R, t) -> Camera:
        """The same camera at another pose (world2cam ``R``, ``t``)."""
        return replace(self, rotvec=tuple(rotvec_from_matrix(R)), tvec=tuple(np.ravel(t)))

    def field(self, parity: int) -> Camera:
        """This camera in the coordinates of field ``frame[parity::2]``.

        A frame row ``y`` is field row ``(y - parity) / 2``: ``fy`` and ``cy``
        are halved (``cy`` after shifting by the parity) and the height is the
        number of rows in the field.
        """
        if parity not in (0, 1):
            raise ValueError(f"parity: expected 0 or 1, got {parity!r}")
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
        X = _points("X", X, 3)
        return X @ self.R.T + self.t

    def normalized_to_pixel(self, xn) -> np.ndarray:
        """Distort normalised coordinates and apply K, (..., 2) -> (..., 2)."""
        xd = distort(xn, self.dist_array)
        return np.stack([self.fx * xd[..., 0] + self.cx, self.fy * xd[..., 1] + self.cy], -1)

    def pixel_to_normalized(self, xy) -> np.ndarray:
        """Undistorted normalised coordinates of pixels, (..., 2) -> (..., 2)."""
        xy = _points("xy", xy, 2)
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
        xd, Jd = _distort(xn, self.dist_array, jacobian=True)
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
        xy = _points("xy", xy, 2)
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
            raise ValueError("Rig: expected at least one camera")
        names = [c.name for c in cams]
        if len(set(names)) != len(names):
            raise ValueError(f"Rig: camera names must be unique, got {names}")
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

    def replace_camera(self, name: str, camera: Camera) -> Rig:
        cams = list(self.cameras)
        cams[self.index(name)] = camera
        return Rig(tuple(cams), self.meta)


# -- the project's own JSON form --------------------------------------------
def rig_to_dict(rig: Rig) -> dict:
    """The rig as a JSON-ready dictionary (the ``rig.json`` format)."""
    return {
        "format": RIG_FORMAT,
        "version": RIG_VERSION,
        "units": "metres, pixels; x_cam = R(rotvec) @ X_world + t",
        "cameras": [
            {
                "name": c.name,
                "size": [c.width, c.height],
                "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                "dist": list(c.dist),
                "rotvec": list(c.rotvec),
                "t": list(c.tvec),
            }
            for c in rig
        ],
        "meta": dict(rig.meta),
    }


def _number(where: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise RigFileError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _numbers(where: str, v, n: int | Sequence[int]) -> list[float]:
    allowed = (n,) if isinstance(n, int) else tuple(n)
    if not isinstance(v, list | tuple) or len(v) not in allowed:
        want = " or ".join(str(a) for a in allowed)
        got = f"{len(v)} values" if isinstance(v, list | tuple) else repr(v)
        raise RigFileError(f"{where}: expected a list of {want} numbers, got {got}")
    return [_number(f"{where}[{i}]", x) for i, x in enumerate(v)]


def _field(where: str, d: Mapping, key: str):
    if key not in d:
        raise RigFileError(f"{where}: missing field {key!r}")
    return d[key]


def _check_camera(where: str, cam: Camera) -> Camera:
    if cam.width <= 0 or cam.height <= 0:
        raise RigFileError(f"{where}.size: expected positive width and height, got {cam.size}")
    if cam.fx <= 0 or cam.fy <= 0:
        raise RigFileError(f"{where}: expected positive focal lengths, got fx={cam.fx}, fy={cam.fy}")
    return cam


def rig_from_dict(d: Mapping, *, source: str = "rig") -> Rig:
    """Validate and read a rig dictionary (the ``rig.json`` format).

    Raises
    ------
    RigFileError
        Naming ``source`` and the offending field, e.g.
        ``rig.json: cameras[1].dist: expected a list of 5 numbers, got 4 values``.
    """
    if not isinstance(d, Mapping):
        raise RigFileError(f"{source}: expected a JSON object, got {type(d).__name__}")
    fmt = d.get("format")
    if fmt != RIG_FORMAT:
        raise RigFileError(f"{source}: field 'format': expected {RIG_FORMAT!r}, got {fmt!r}")
    version = d.get("version")
    if version != RIG_VERSION:
        raise RigFileError(f"{source}: field 'version': expected {RIG_VERSION}, got {version!r}")
    cams_in = _field(source, d, "cameras")
    if not isinstance(cams_in, list) or not cams_in:
        raise RigFileError(f"{source}: field 'cameras': expected a non-empty list, got {cams_in!r}")
    cams = []
    for i, cd in enumerate(cams_in):
        where = f"{source}: cameras[{i}]"
        if not isinstance(cd, Mapping):
            raise RigFileError(f"{where}: expected an object, got {cd!r}")
        name = _field(where, cd, "name")
        if not isinstance(name, str) or not name:
            raise RigFileError(f"{where}.name: expected a non-empty string, got {name!r}")
        size = _numbers(f"{where}.size", _field(where, cd, "size"), 2)
        if any(s != int(s) for s in size):
            raise RigFileError(f"{where}.size: expected whole numbers, got {size}")
        vals = {k: _number(f"{where}.{k}", _field(where, cd, k)) for k in ("fx", "fy", "cx", "cy")}
        dist = _numbers(f"{where}.dist", _field(where, cd, "dist"), 5)
        rv = _numbers(f"{where}.rotvec", _field(where, cd, "rotvec"), 3)
        t = _numbers(f"{where}.t", _field(where, cd, "t"), 3)
        cam = Camera(name, int(size[0]), int(size[1]), dist=tuple(dist), rotvec=tuple(rv),
                     tvec=tuple(t), **vals)
        cams.append(_check_camera(where, cam))
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        raise RigFileError(f"{source}: camera names must be unique, got {names}")
    meta = d.get("meta", {})
    if not isinstance(meta, Mapping):
        raise RigFileError(f"{source}: field 'meta': expected an object, got {meta!r}")
    return Rig(tuple(cams), meta)


# -- anipose / Pose2Sim calibration.toml --------------------------------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else
                                                    ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def rig_to_toml(rig: Rig) -> str:
    """The rig in the anipose / Pose2Sim ``calibration.toml`` format.

    Sections ``[cam_0]``, ``[cam_1]``, ... hold ``name``, ``size`` (width,
    height), ``matrix`` (K), ``distortions`` (k1, k2, p1, p2, k3),
    ``rotation`` (world2cam rotation vector) and ``translation`` (metres),
    plus ``fisheye = false``; a ``[metadata]`` section follows.
    """
    lines = []
    for i, c in enumerate(rig):
        K = [[float(x) for x in row] for row in c.K]
        lines += [
            f"[cam_{i}]",
            f"name = {_toml_value(c.name)}",
            f"size = {_toml_value([c.width, c.height])}",
            f"matrix = {_toml_value(K)}",
            f"distortions = {_toml_value(list(c.dist))}",
            f"rotation = {_toml_value(list(c.rotvec))}",
            f"translation = {_toml_value(list(c.tvec))}",
            "fisheye = false",
            "",
        ]
    meta = {k: v for k, v in rig.meta.items() if isinstance(v, bool | int | float | str)}
    meta.setdefault("adjusted", False)
    meta.setdefault("error", 0.0)
    lines.append("[metadata]")
    lines += [f"{k} = {_toml_value(v)}" for k, v in meta.items()]
    return "\n".join(lines) + "\n"


def rig_from_toml(text: str, *, source: str = "calibration.toml") -> Rig:
    """Read an anipose / Pose2Sim ``calibration.toml`` (see :func:`rig_to_toml`).

    ``distortions`` may have 1, 2, 4 or 5 entries, a prefix of OpenCV's
    ``(k1, k2, p1, p2, k3)``; fisheye cameras are rejected.
    """
    import tomllib

    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RigFileError(f"{source}: not valid TOML ({e})") from None
    sections = sorted((k for k in d if k.startswith("cam_")), key=lambda k: (len(k), k))
    if not sections:
        raise RigFileError(f"{source}: expected [cam_0], [cam_1], ... sections, found {list(d)}")
    cams = []
    for key in sections:
        where = f"{source}: [{key}]"
        cd = d[key]
        if not isinstance(cd, Mapping):
            raise RigFileError(f"{where}: expected a table")
        if cd.get("fisheye", False):
            raise RigFileError(f"{where}: fisheye cameras are not supported (expected fisheye = false)")
        name = str(cd.get("name", key))
        size = _numbers(f"{where}.size", _field(where, cd, "size"), 2)
        K = _field(where, cd, "matrix")
        if not isinstance(K, list) or len(K) != 3:
            raise RigFileError(f"{where}.matrix: expected a 3x3 list of lists, got {K!r}")
        K = np.array([_numbers(f"{where}.matrix[{r}]", row, 3) for r, row in enumerate(K)])
        dist = _numbers(f"{where}.distortions", _field(where, cd, "distortions"), (1, 2, 4, 5))
        dist = dist + [0.0] * (5 - len(dist))
        rv = _numbers(f"{where}.rotation", _field(where, cd, "rotation"), 3)
        t = _numbers(f"{where}.translation", _field(where, cd, "translation"), 3)
        if abs(K[0, 1]) > 1e-12:
            raise RigFileError(f"{where}.matrix: a skewed camera matrix is not supported "
                               f"(expected matrix[0][1] = 0, got {K[0, 1]})")
        cam = Camera(name, int(size[0]), int(size[1]), K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                     tuple(dist), tuple(rv), tuple(t))
        cams.append(_check_camera(where, cam))
    meta = d.get("metadata", {})
    return Rig(tuple(cams), dict(meta) if isinstance(meta, Mapping) else {})
