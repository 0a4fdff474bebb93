"""3-D trajectories of tracked surface points, with their precision and why each one stopped.

The product of the paper's tracking (section 2.3): for every surface point its
position in every frame, and from the positions its velocity and
acceleration, "a vector field of trajectories" that the fitting reads.
:class:`Trajectories` holds them as arrays over frames, with NaN where a point
is not tracked, and round-trips through a dataset's npz files
(:meth:`Trajectories.to_arrays`, :meth:`Trajectories.from_arrays`).

Convention: frame ``k`` of the arrays is frame ``frames[k]`` of the sequence,
exposed at ``frames[k] / fps`` seconds; positions in metres in the world frame;
image coordinates in the processed images (the field of interlaced video).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import DatasetError, ShapeError, check_array

__all__ = ["FILTERED", "STATUS", "TRACKED", "Trajectories", "finite_differences"]

#: Why a trajectory ended (``Trajectories.status``); 0: tracked to the last frame.
STATUS = (
    "tracked to the end",
    "lost: no good correlation in the search box",
    "lost: temporal matching failed",
    "lost: spatial matching failed in every search camera",
    "lost: spatial and temporal matching disagree",
    "lost: left the image",
    "lost: intersection residual",
    "filtered: speed",
    "filtered: acceleration",
    "filtered: local uniformity",
    "filtered: born off its neighbours",
    "filtered: a step off its neighbours' step",
    "filtered: drifted from its neighbours",
    "not started: no position in the template camera's image and another's",
)
(TRACKED, NO_CORRELATION, TEMPORAL, SPATIAL, DISAGREE, OUTSIDE, RESIDUAL,
 FILTER_SPEED, FILTER_ACCELERATION, FILTER_UNIFORMITY, FILTER_BORN,
 FILTER_JUMP, FILTER_DRIFT, NOT_STARTED) = range(len(STATUS))
#: The statuses the false-trajectory filters give (:func:`~mocaplab.tracking.filter_trajectories`).
FILTERED = (FILTER_SPEED, FILTER_ACCELERATION, FILTER_UNIFORMITY, FILTER_BORN, FILTER_JUMP,
            FILTER_DRIFT)


def finite_differences(xyz, cov, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Velocity and acceleration by central differences, with their covariances.

    Parameters
    ----------
    xyz : ndarray, shape (T, N, 3)
        Positions (NaN where not tracked).
    cov : ndarray, shape (T, N, 3, 3)
        Their covariances, taken as independent between frames.
    dt : float
        Time between frames, seconds.

    Returns
    -------
    velocity, velocity_cov, acceleration, acceleration_cov
        Shapes (T, N, 3) and (T, N, 3, 3): ``v_k = (X_{k+1} - X_{k-1}) / (2 dt)`` with
        covariance ``(S_{k+1} + S_{k-1}) / (4 dt^2)``, ``a_k = (X_{k+1} - 2 X_k + X_{k-1})
        / dt^2`` with ``(S_{k+1} + 4 S_k + S_{k-1}) / dt^4``; at the first and last tracked
        frame the one-sided difference for the velocity and NaN for the acceleration.

    Examples
    --------
    >>> t = np.arange(5)[:, None, None] * 0.04
    >>> xyz = np.concatenate([1.5 * t, 0 * t, 0.5 * 9.81 * t**2], axis=2)  # (5, 1, 3)
    >>> v, _, a, _ = finite_differences(xyz, np.zeros((5, 1, 3, 3)), 0.04)
    >>> np.round(v[2, 0], 3).tolist(), np.round(a[2, 0], 2).tolist()
    ([1.5, 0.0, 0.785], [0.0, 0.0, 9.81])
    """
    X = check_array("xyz", xyz, ("T", "N", 3))
    S = check_array("cov", cov, (X.shape[0], X.shape[1], 3, 3))
    T = len(X)
    v = np.full_like(X, np.nan)
    vc = np.full_like(S, np.nan)
    a = np.full_like(X, np.nan)
    ac = np.full_like(S, np.nan)
    if T < 2:
        return v, vc, a, ac
    if T >= 3:
        v[1:-1] = (X[2:] - X[:-2]) / (2 * dt)
        vc[1:-1] = (S[2:] + S[:-2]) / (4 * dt * dt)
        a[1:-1] = (X[2:] - 2 * X[1:-1] + X[:-2]) / dt**2
        ac[1:-1] = (S[2:] + 4 * S[1:-1] + S[:-2]) / dt**4
    # One-sided velocities where a neighbour is missing (trajectory ends).
    fwd = (X[1:] - X[:-1]) / dt
    fwd_c = (S[1:] + S[:-1]) / (dt * dt)
    miss = ~np.isfinite(v[..., 0])
    first = miss[:-1] & np.isfinite(fwd[..., 0])   # k: use k -> k+1
    k, n = np.nonzero(first)
    v[k, n], vc[k, n] = fwd[k, n], fwd_c[k, n]
    miss = ~np.isfinite(v[..., 0])
    last = miss[1:] & np.isfinite(fwd[..., 0])     # k+1: use k -> k+1
    k, n = np.nonzero(last)
    v[k + 1, n], vc[k + 1, n] = fwd[k, n], fwd_c[k, n]
    return v, vc, a, ac


@dataclass(frozen=True)
class Trajectories:
    """Trajectories of N points over T frames seen by C cameras.

    Attributes
    ----------
    xyz : ndarray, shape (T, N, 3)
        World positions, metres; NaN where a point is not tracked.
    cov : ndarray, shape (T, N, 3, 3)
        Their covariances (the matcher's image covariances propagated by the
        weighted forward intersection), metres squared.
    xy : ndarray, shape (T, C, N, 2)
        Image positions in the processed images; NaN where a camera did not
        measure the point.
    sigma0 : ndarray, shape (T, N)
        The intersection's a-posteriori standard deviation of unit weight
        (dimensionless: about 1 when the image covariances explain the rays).
    status : ndarray of int, shape (N,)
        Why each trajectory ended: an index into :data:`STATUS` (0 when it
        reaches the last frame).
    frames : ndarray of int, shape (T,)
        Sequence frame of each row.
    fps : float
        Frames per second of the sequence (the time between rows is
        ``diff(frames) / fps``).
    template : int
        The camera whose image positions the points were defined in.
    cameras : tuple of str
        Camera names, in the order of ``xy``'s second axis.
    """

    xyz: np.ndarray
    cov: np.ndarray
    xy: np.ndarray
    sigma0: np.ndarray
    status: np.ndarray
    frames: np.ndarray
    fps: float
    template: int
    cameras: tuple = field(default=())

    def __post_init__(self):
        T, N = self.xyz.shape[:2]
        check_array("xyz", self.xyz, ("T", "N", 3))
        check_array("cov", self.cov, (T, N, 3, 3))
        check_array("xy", self.xy, (T, "C", N, 2))
        check_array("sigma0", self.sigma0, (T, N))
        check_array("status", self.status, (N,), dtype=None)
        check_array("frames", self.frames, (T,), dtype=None)
        if self.cameras and len(self.cameras) != self.xy.shape[1]:
            raise ShapeError(f"cameras: expected {self.xy.shape[1]} names, got {len(self.cameras)}")
        if not np.isfinite(self.fps) or self.fps <= 0:
            raise ShapeError(f"fps: expected a positive number, got {self.fps!r}")

    def __len__(self) -> int:
        return self.xyz.shape[1]

    @property
    def n_frames(self) -> int:
        return self.xyz.shape[0]

    @property
    def tracked(self) -> np.ndarray:
        """(T, N) bool: the point has a position in that frame."""
        return np.isfinite(self.xyz[..., 0])

    @property
    def first(self) -> np.ndarray:
        """(N,) the first row with a position (-1 for a point never tracked)."""
        tr = self.tracked
        return np.where(tr.any(0), tr.argmax(0), -1)

    @property
    def last(self) -> np.ndarray:
        """(N,) the last row with a position (-1 for a point never tracked)."""
        tr = self.tracked[::-1]
        return np.where(tr.any(0), self.n_frames - 1 - tr.argmax(0), -1)

    @property
    def times(self) -> np.ndarray:
        """(T,) seconds of each row."""
        return np.asarray(self.frames, dtype=np.float64) / self.fps

    @property
    def dt(self) -> float:
        """Seconds between consecutive rows (the rows must be evenly spaced)."""
        if self.n_frames < 2:
            return 1.0 / self.fps
        steps = np.diff(self.frames)
        if not np.all(steps == steps[0]):
            raise ShapeError(f"frames: expected evenly spaced frames, got {self.frames.tolist()}")
        return float(steps[0]) / self.fps

    def survival(self) -> np.ndarray:
        """(T,) the share of the first row's points tracked in each row (a point lost and
        found again, see :class:`mocaplab.tracking.TrackingConfig`'s ``pause``, counts again
        from the row it is found in)."""
        tr = self.tracked
        start = tr[0]
        if not start.any():
            return np.zeros(self.n_frames)
        return tr[:, start].mean(axis=1)

    def gaps(self) -> np.ndarray:
        """(N,) the rows each trajectory was lost for between its first and its last row."""
        tr = self.tracked
        inside = (np.arange(self.n_frames)[:, None] >= self.first[None]) & \
            (np.arange(self.n_frames)[:, None] <= self.last[None])
        return np.count_nonzero(inside & ~tr, axis=0)

    def derivatives(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Velocity (m/s) and acceleration (m/s^2) with covariances: see :func:`finite_differences`."""
        return finite_differences(self.xyz, self.cov, self.dt)

    def velocity(self) -> np.ndarray:
        """(T, N, 3) velocities, m/s."""
        return self.derivatives()[0]

    def speed(self) -> np.ndarray:
        """(T, N) speeds, m/s."""
        return np.linalg.norm(self.velocity(), axis=-1)

    def truncate(self, row: np.ndarray, reason: int) -> Trajectories:
        """Trajectories ended at ``row`` (N,) (no position from that row on; -1 keeps the point
        whole), the ended ones with status ``reason``."""
        row = check_array("row", row, (len(self),), dtype=np.int64)
        cut = row >= 0
        keep = np.arange(self.n_frames)[:, None] < np.where(cut, row, self.n_frames)[None, :]
        xyz = np.where(keep[..., None], self.xyz, np.nan)
        cov = np.where(keep[..., None, None], self.cov, np.nan)
        xy = np.where(keep[:, None, :, None], self.xy, np.nan)
        s0 = np.where(keep, self.sigma0, np.nan)
        status = np.where(cut, reason, self.status)
        return replace(self, xyz=xyz, cov=cov, xy=xy, sigma0=s0, status=status)

    def take(self, index) -> Trajectories:
        """A subset of the points (an index or a boolean mask over N)."""
        return replace(self, xyz=self.xyz[:, index], cov=self.cov[:, index],
                       xy=self.xy[:, :, index], sigma0=self.sigma0[:, index],
                       status=self.status[index])

    @classmethod
    def concatenate(cls, parts: list[Trajectories]) -> Trajectories:
        """The points of several results over the same frames, in order."""
        if not parts:
            raise ShapeError("parts: expected at least one Trajectories")
        p0 = parts[0]
        for p in parts[1:]:
            if not np.array_equal(p.frames, p0.frames) or p.xy.shape[1] != p0.xy.shape[1]:
                raise ShapeError("parts: expected trajectories over the same frames and cameras")
        return replace(p0, xyz=np.concatenate([p.xyz for p in parts], 1),
                       cov=np.concatenate([p.cov for p in parts], 1),
                       xy=np.concatenate([p.xy for p in parts], 2),
                       sigma0=np.concatenate([p.sigma0 for p in parts], 1),
                       status=np.concatenate([p.status for p in parts]))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Arrays for :meth:`mocaplab.dataset.Dataset.save_result` (no pickles)."""
        return {"xyz": self.xyz, "cov": self.cov, "xy": self.xy, "sigma0": self.sigma0,
                "status": np.asarray(self.status, np.int16), "frames": np.asarray(self.frames),
                "fps": np.array(self.fps), "template": np.array(self.template),
                "cameras": np.array(self.cameras, dtype=str)}

    @classmethod
    def from_arrays(cls, d) -> Trajectories:
        """The inverse of :meth:`to_arrays`; a :class:`DatasetError` when a field is missing."""
        need = ("xyz", "cov", "xy", "sigma0", "status", "frames", "fps", "template")
        missing = [k for k in need if k not in d]
        if missing:
            raise DatasetError(f"trajectories: missing arrays {missing}")
        try:
            return cls(np.asarray(d["xyz"], float), np.asarray(d["cov"], float),
                       np.asarray(d["xy"], float), np.asarray(d["sigma0"], float),
                       np.asarray(d["status"], np.int64), np.asarray(d["frames"], np.int64),
                       float(d["fps"]), int(d["template"]),
                       tuple(str(c) for c in np.atleast_1d(d.get("cameras", np.array([])))))
        except ShapeError as e:
            raise DatasetError(f"trajectories: {e}") from None
