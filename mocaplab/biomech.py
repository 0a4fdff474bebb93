"""Biomechanics exports: tracked surface points and fitted joints as C3D and TRC marker files.

C3D (the biomechanics standard binary, read by Vicon Nexus, Mokka, Visual3D,
OpenSim's C3DFileAdapter) is written through ezc3d (the ``biomech`` extra);
TRC (OpenSim's and Motion Analysis's tab-separated text) by
:func:`mocaplab.export.trc_text`.  :func:`tracking_exports` and
:func:`fitting_exports` are what ``run_tracking`` and ``run_fitting`` call.

Convention
----------
Positions are mocaplab's world frame (the rig's: metres, right-handed, Z up)
written in millimetres unless ``units="m"``; ``up="y"`` writes OpenSim's
frame instead, ``(x, y, z) -> (x, z, -y)`` (:data:`mocaplab.export.OPENSIM_FROM_ZUP`).
A C3D point's residual is the point's 3-D standard deviation, the length of
its standard deviation vector ``sqrt(trace(cov))``, in the file's units; 0
marks a computed point (the fitted joints: no measurement of their own) and
-1 a point not seen in that frame (C3D User Guide, "3D Data - Floating-point
Format" and "Notes for programmers - Integer 3D Data", c3d.org).

The residual word
-----------------
A float C3D stores the residual and the camera mask in a fourth float per
point, to be read as a signed 16-bit integer: cameras 1-7 in bits 8-14 (the
high byte), the residual in units of ``|POINT:SCALE|`` in the low byte, a
negative word for an invalid point; ``POINT:SCALE`` is also copied to the
header (words 7-8).  ezc3d 1.7.2 puts the residual in the high byte and the
camera mask in the low byte, and leaves the header's scale at -1: a reader
that follows the guide (the ``c3d`` package in the tests) refuses such a
file for its inconsistent scale, and would read the camera mask as the
residual and any point whose residual exceeds 127 steps as invalid.  So
ezc3d writes the file and :func:`c3d_bytes` then sets those words and the
header's scale itself, from the same arrays, as the guide lays them out.
"""

from __future__ import annotations

import struct
import tempfile
from pathlib import Path

import numpy as np

from .dataset import atomic_write_bytes
from .errors import ConfigError, ShapeError, check_array
from .export import OPENSIM_FROM_ZUP, trc_text

__all__ = ["C3D_MAX_POINTS", "c3d_bytes", "fitting_exports", "joint_markers", "marker_sigma",
           "tracking_exports", "write_c3d", "write_trc"]

C3D_MAX_POINTS = 32767
"""The most points a C3D file holds (the header's and ``POINT:USED``'s 16-bit count)."""

_MISSING = ("the C3D export needs ezc3d; install it with pip install -e \".[biomech]\"")


def _ezc3d():
    try:
        import ezc3d
    except ImportError:
        raise ImportError(_MISSING) from None
    return ezc3d


def _frame(up: str) -> np.ndarray:
    if up == "z":
        return np.eye(3)
    if up == "y":
        return np.asarray(OPENSIM_FROM_ZUP)
    raise ConfigError(f"up: expected 'z' (mocaplab's world, Z up) or 'y' (OpenSim's frame, Y up), "
                      f"got {up!r}")


def _check_names(names, M: int, what: str = "names") -> list[str]:
    out = [str(n) for n in names]
    if len(out) != M:
        raise ShapeError(f"{what}: expected {M} marker names, got {len(out)}")
    bad = [n for n in out if not n or any(c.isspace() for c in n)]
    if bad:
        raise ConfigError(f"{what}: expected names without spaces, got {bad[:5]}")
    if len(set(out)) != len(out):
        raise ConfigError(f"{what}: expected distinct names, {len(out) - len(set(out))} repeat")
    return out


def marker_sigma(cov) -> np.ndarray:
    """The 3-D standard deviation of positions: ``sqrt(trace(cov))``, (..., 3, 3) -> (...)."""
    C = np.asarray(cov, dtype=np.float64)
    if C.shape[-2:] != (3, 3):
        raise ShapeError(f"cov: expected shape (..., 3, 3), got {C.shape}")
    return np.sqrt(np.clip(np.trace(C, axis1=-2, axis2=-1), 0.0, None))


def _residual_scale(xyz: np.ndarray, residual: np.ndarray) -> float:
    """``|POINT:SCALE|``: the larger of what the guide asks for coordinates (the largest
    over 32000) and the residuals' 99th percentile over 255 (the residual byte's range)."""
    seen = np.isfinite(xyz).all(-1)
    coord = float(np.abs(xyz[seen]).max()) / 32000.0 if seen.any() else 0.0
    r = residual[seen & (residual > 0)]
    res = float(np.percentile(r, 99)) / 255.0 if r.size else 0.0
    return max(coord, res, 1e-6)


def c3d_bytes(xyz, *, fps: float, names=None, residuals=None, cameras=None, descriptions=None,
              units: str = "mm", up: str = "z", first_frame: int = 0) -> bytes:
    """Marker trajectories as a C3D file (float format), written through ezc3d.

    Parameters
    ----------
    xyz : array_like, shape (T, M, 3)
        Positions in metres (mocaplab's world), NaN where a marker is not
        seen: those are written as invalid (residual -1).
    fps : float
        Frames per second (``POINT:RATE`` and the header's rate).
    names : sequence of str, length M, optional
        ``POINT:LABELS`` (default ``P0``, ``P1``, ...); more than 255 go on
        into ``LABELS2``, ``LABELS3``, ... as ezc3d writes them.
    residuals : array_like, shape (T, M), optional
        Each seen point's residual in metres (e.g. :func:`marker_sigma`);
        NaN or 0 where it has none (written 0: a computed point).  Default:
        0 everywhere.
    cameras : array_like of bool, shape (T, M, C), optional
        Which cameras measured each point: the camera mask (cameras 1-7;
        a mask of more cameras keeps its first seven).
    descriptions : sequence of str, length M, optional
        ``POINT:DESCRIPTIONS``.
    units : {"mm", "m"}
    up : {"z", "y"}
        ``"z"``: the world frame (``POINT:X_SCREEN`` ``+X``, ``Y_SCREEN`` ``+Z``);
        ``"y"``: OpenSim's frame (``+X``, ``+Y``).
    first_frame : int
        The sequence frame of the first row, counted from 0 (C3D's header
        counts from 1: it holds ``first_frame + 1``).

    Returns
    -------
    data : bytes

    Notes
    -----
    Residuals are bytes in units of ``|POINT:SCALE|``, chosen by the file:
    the larger of the largest coordinate over 32000 (the guide's rule, so
    that the file converts to the integer format) and the residuals' 99th
    percentile over 255; a larger residual is written as 255 steps, a
    measured one never below 1 step.  Written by ezc3d, then the residual
    words and the header's scale set as the C3D User Guide lays them out
    (the module's notes say why).

    Examples
    --------
    >>> data = c3d_bytes(np.full((2, 1, 3), 0.5), fps=50.0, names=["knee_l"])
    >>> data[1], len(data) % 512  # the C3D key byte; whole 512-byte blocks
    (80, 0)
    """
    X = check_array("xyz", xyz, ("T", "M", 3))
    T, M = X.shape[:2]
    fps = float(fps)
    if not np.isfinite(fps) or fps <= 0:
        raise ConfigError(f"fps: expected a finite number > 0, got {fps!r}")
    if units not in ("mm", "m"):
        raise ConfigError(f"units: expected 'mm' or 'm', got {units!r}")
    if M > C3D_MAX_POINTS:
        raise ShapeError(f"xyz: a C3D file holds at most {C3D_MAX_POINTS} points, got {M}")
    if not isinstance(first_frame, int | np.integer) or first_frame < 0:
        raise ConfigError(f"first_frame: expected an integer >= 0, got {first_frame!r}")
    names = _check_names([f"P{i}" for i in range(M)] if names is None else names, M)
    R = _frame(up)
    unit = 1000.0 if units == "mm" else 1.0
    P = (X @ R.T) * unit
    seen = np.isfinite(P).all(-1)
    res = np.zeros((T, M)) if residuals is None else check_array("residuals", residuals, (T, M))
    res = np.where(seen & np.isfinite(res) & (res > 0), res * unit, 0.0)
    mask = np.zeros((T, M), dtype=np.int64)
    if cameras is not None:
        cam = np.asarray(cameras, dtype=bool)
        if cam.ndim != 3 or cam.shape[:2] != (T, M):
            raise ShapeError(f"cameras: expected shape ({T}, {M}, C), got {cam.shape}")
        for c in range(min(cam.shape[2], 7)):
            mask |= cam[:, :, c].astype(np.int64) << c
    scale = _residual_scale(P, res)

    ezc3d = _ezc3d()
    c = ezc3d.c3d()
    point = c["parameters"]["POINT"]
    point["RATE"]["value"] = [fps]
    point["LABELS"]["value"] = names
    point["SCALE"]["value"] = [-scale]
    if descriptions is not None:
        point["DESCRIPTIONS"]["value"] = [str(d) for d in descriptions]
        if len(point["DESCRIPTIONS"]["value"]) != M:
            raise ShapeError(f"descriptions: expected {M}, got {len(point['DESCRIPTIONS']['value'])}")
    c.add_parameter("POINT", "UNITS", units)
    c.add_parameter("POINT", "X_SCREEN", "+X")
    c.add_parameter("POINT", "Y_SCREEN", "+Z" if up == "z" else "+Y")
    c.add_parameter("MANUFACTURER", "SOFTWARE", "mocaplab")
    c["header"]["points"]["first_frame"] = int(first_frame)
    pts = np.ones((4, M, T))
    pts[:3] = np.where(seen[..., None], P, 0.0).transpose(2, 1, 0)
    c["data"]["points"] = pts
    c["data"]["meta_points"]["residuals"] = np.where(seen, 0.0, -1.0).T[None]  # (1, M, T)
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "points.c3d")
        c.write(path)
        data = bytearray(Path(path).read_bytes())
    steps = np.where(res > 0, np.clip(np.rint(res / scale), 1, 255), 0).astype(np.int64)
    word = np.where(seen, (mask << 8) | steps, -1).astype(np.float32)
    _set_residual_words(data, P.astype(np.float32), seen, word, -scale)
    return bytes(data)


def _set_residual_words(data: bytearray, P: np.ndarray, seen: np.ndarray, word: np.ndarray,
                        scale: float) -> None:
    """Write the residual words (T, M) and the header's scale into a float, Intel-ordered
    C3D without analog data (as ezc3d writes it), after checking that layout."""
    T, M = word.shape
    head = np.frombuffer(bytes(data[:512]), "<i2")
    param = 512 * (int(data[0]) - 1)
    if (data[1] != 0x50 or data[param + 3] != 84 or int(head[1]) != M or int(head[2]) != 0
            or int(head[4]) - int(head[3]) + 1 != T):
        raise RuntimeError("ezc3d wrote a C3D of another layout than the Intel float points "
                           "this export corrects; please report the ezc3d version")
    start = 512 * (int(head[8]) - 1)
    block = np.frombuffer(bytes(data[start:start + 16 * T * M]), "<f4").reshape(T, M, 4).copy()
    if block.shape != (T, M, 4) or not np.array_equal(block[..., :3][seen], P[seen]):
        raise RuntimeError("the C3D written by ezc3d does not hold the points where expected; "
                           "please report the ezc3d version")
    block[..., :3][~seen] = 0.0  # the guide: an invalid point's coordinates are ignored
    block[..., 3] = word
    data[start:start + 16 * T * M] = block.astype("<f4").tobytes()
    data[12:16] = struct.pack("<f", scale)


def write_c3d(path: str | Path, xyz, **kwargs) -> None:
    """Write :func:`c3d_bytes` atomically to ``path`` (the keywords are its own)."""
    atomic_write_bytes(path, c3d_bytes(xyz, **kwargs))


def write_trc(path: str | Path, xyz, **kwargs) -> None:
    """Write :func:`mocaplab.export.trc_text` atomically to ``path`` (the keywords are its own)."""
    from .dataset import atomic_write_text

    kwargs.setdefault("file_name", Path(path).name)
    atomic_write_text(path, trc_text(xyz, **kwargs))


def joint_markers(skeleton, theta, scales=None, world_from_fit=None):
    """The fitted joints of every frame as markers: ``(xyz (F, K, 3), names, descriptions)``.

    Every part's proximal joint, named by the part (``thigh_l`` is the left
    hip, as in ``clicks.json``), then the distal end of every part without
    children (``foot_l_end``, ``hand_l_end``, ``head_end``); in the world
    when ``world_from_fit`` (3, 3), the fit frame's rotation to the world, is
    given (``results/fitting/motion.npz``'s ``world_from_fit``).
    """
    th = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    if th.ndim != 2 or th.shape[1] != skeleton.n_dofs:
        raise ShapeError(f"theta: expected shape (F, {skeleton.n_dofs}), got {np.shape(theta)}")
    ends = skeleton.part_ends(th, scales)                       # (F, P, 2, 3)
    parents = np.asarray(skeleton.part_parents)
    leaves = [j for j in range(len(skeleton.parts)) if not np.any(parents == j)]
    xyz = np.concatenate([ends[:, :, 0], ends[:, leaves, 1]], axis=1)
    if world_from_fit is not None:
        xyz = xyz @ check_array("world_from_fit", world_from_fit, (3, 3)).T
    parts = skeleton.part_names
    names = list(parts) + [f"{parts[j]}_end" for j in leaves]
    descriptions = ([f"joint at the proximal end of {p}" for p in parts]
                    + [f"distal end of {parts[j]}" for j in leaves])
    return xyz, names, descriptions


def _c3d_or_warning(dataset, relpath: str, xyz, **kwargs) -> str | None:
    """Save a C3D export; the warning to report instead when it cannot be written."""
    if xyz.shape[1] > C3D_MAX_POINTS:
        return (f"exports/{relpath} not written: {xyz.shape[1]} points, a C3D file holds at most "
                f"{C3D_MAX_POINTS} (the TRC file has them all)")
    try:
        dataset.save_export(relpath, c3d_bytes(xyz, **kwargs))
    except ImportError:
        return f"exports/{relpath} not written: {_MISSING}"
    return None


def tracking_exports(dataset, traj, *, trc: bool = True, c3d: bool = True) -> tuple[list, list]:
    """Write ``exports/tracking/trajectories.trc`` and ``.c3d`` from the kept trajectories.

    Markers are the trajectories tracked in at least one frame, named ``P<i>``
    by their index in ``traj`` (``results/tracking/filtered.npz``); each C3D
    point's residual is its 3-D sigma, its camera mask the cameras that
    measured it.  Returns ``(exports written, warnings)``: without ezc3d the
    C3D file is left out with a warning.
    """
    alive = traj.tracked.any(0)
    xyz = traj.xyz[:, alive]
    names = [f"P{i}" for i in np.nonzero(alive)[0]]
    first = int(traj.frames[0])
    done, said = [], []
    if trc:
        dataset.save_export("tracking/trajectories.trc", trc_text(
            xyz, fps=traj.fps, names=names, start_frame=first + 1).encode())
        done.append("tracking/trajectories.trc")
    if c3d:
        seen = np.isfinite(traj.xy[:, :, alive]).all(-1).transpose(0, 2, 1)   # (T, M, C)
        sigma = marker_sigma(np.nan_to_num(traj.cov[:, alive], nan=0.0))
        w = _c3d_or_warning(dataset, "tracking/trajectories.c3d", xyz, fps=traj.fps, names=names,
                            residuals=sigma, cameras=seen, first_frame=first)
        said += [w] if w else []
        done += [] if w else ["tracking/trajectories.c3d"]
    return done, said


def fitting_exports(dataset, skeleton, state, world_from_fit, frames, fps: float) -> tuple[list, list]:
    """Write ``exports/fitting/joints.trc`` and ``.c3d``: the fitted joints of every frame
    (:func:`joint_markers`, residual 0: computed, not measured).  Returns
    ``(exports written, warnings)``, as :func:`tracking_exports`."""
    xyz, names, descriptions = joint_markers(skeleton, state.theta, state.scales, world_from_fit)
    first = int(np.asarray(frames)[0])
    dataset.save_export("fitting/joints.trc", trc_text(
        xyz, fps=fps, names=names, start_frame=first + 1, file_name="joints.trc").encode())
    done, said = ["fitting/joints.trc"], []
    w = _c3d_or_warning(dataset, "fitting/joints.c3d", xyz, fps=fps, names=names,
                        descriptions=descriptions, first_frame=first)
    said += [w] if w else []
    done += [] if w else ["fitting/joints.c3d"]
    return done, said
