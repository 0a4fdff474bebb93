"""Rig files: the project's own JSON form (``rig.json``) and anipose / Pose2Sim TOML.

Both readers validate everything they read and raise
:class:`~mocaplab.errors.RigFileError` naming the file and the field; both
writers give files the readers take back unchanged.  Opening and writing the
files themselves is :mod:`mocaplab.dataset`'s work (``read_rig`` /
``write_rig``); this module turns rigs into text and dictionaries and back.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from .camera import Camera, Rig
from .errors import RigFileError

__all__ = ["RIG_FORMAT", "RIG_VERSION", "rig_from_dict", "rig_from_toml", "rig_to_dict", "rig_to_toml"]

RIG_FORMAT = "mocaplab-rig"
RIG_VERSION = 1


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
