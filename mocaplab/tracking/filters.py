"""Filters that remove false trajectories: the paper, section 2.3.

A false trajectory is one that slipped off its surface point (onto the
background, another body part or a neighbouring texture detail).  The paper
checks the field of trajectories for consistency twice:

- **thresholds** on speed and acceleration: a person's surface does not move
  faster than a few metres per second or accelerate beyond a few tens of
  m/s^2 (the foot in swing peaks near 5 m/s and 60 m/s^2 in normal gait,
  Winter, "Biomechanics and motor control of human movement"), so a jump of a
  few centimetres between frames betrays a slip;
- **local uniformity** in space and time: the volume is divided into voxels,
  and in every frame each trajectory's velocity is compared with the robust
  mean (the median) of the velocities of the trajectories in its voxel and
  the adjacent ones, over the frame and its neighbours; a trajectory that
  departs from it by more than a few robust standard deviations (and more
  than a floor) is truncated at that frame.

A filtered trajectory is truncated at the first frame that fails, and
removed whole when fewer than ``min_length`` frames are left.
:func:`filter_trajectories` returns the trajectories and a
:class:`FilterReport` that counts what each filter removed or truncated.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import ConfigError
from .trajectories import FILTER_ACCELERATION, FILTER_SPEED, FILTER_UNIFORMITY, Trajectories

__all__ = ["FilterConfig", "FilterReport", "filter_trajectories", "uniformity_outliers"]


@dataclass(frozen=True)
class FilterConfig:
    max_speed: float = 6.0        # m/s: faster surface points are false (a swinging foot ~5)
    max_acceleration: float = 120.0  # m/s^2 (twice a swinging foot's peak in normal gait)
    voxel: float = 0.10           # metres: side of the uniformity filter's voxels
    time_window: int = 1          # frames on each side pooled with the frame
    min_neighbours: int = 8       # fewer trajectories in the neighbourhood: not tested
    k_sigma: float = 4.0          # departure, in robust standard deviations of the neighbourhood
    min_departure: float = 0.2    # m/s: departures below this always pass (a 2 cm slip
    #                               between frames at 25 fps departs by 0.25 m/s)
    min_length: int = 3           # trajectories shorter than this after truncation are removed
    uniformity: bool = True

    def __post_init__(self):
        for name in ("max_speed", "max_acceleration", "voxel", "k_sigma", "min_departure"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) \
                    or v <= 0:
                raise ConfigError(f"FilterConfig.{name}: expected a positive number, got {v!r}")
        for name in ("time_window", "min_neighbours", "min_length"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"FilterConfig.{name}: expected an integer >= 0, got {v!r}")


@dataclass(frozen=True)
class FilterReport:
    """What each filter did: trajectories truncated (cut short, kept) and removed (whole)."""

    speed_truncated: int
    speed_removed: int
    acceleration_truncated: int
    acceleration_removed: int
    uniformity_truncated: int
    uniformity_removed: int
    kept: int
    total: int

    def to_dict(self) -> dict:
        return asdict(self)


def _first_true(bad: np.ndarray) -> np.ndarray:
    """(N,) first row where ``bad`` (T, N) is true, -1 where it never is."""
    return np.where(bad.any(0), bad.argmax(0), -1)


def uniformity_outliers(xyz: np.ndarray, velocity: np.ndarray, config: FilterConfig) -> np.ndarray:
    """(T, N) bool: velocities that depart from their space-time neighbourhood's.

    Parameters
    ----------
    xyz, velocity : ndarray, shape (T, N, 3)
        Positions (metres) and velocities (m/s), NaN where not tracked.
    config : FilterConfig

    Returns
    -------
    ndarray of bool, shape (T, N)

    Notes
    -----
    For frame k the neighbourhood of a trajectory is every trajectory whose
    position in frames ``k - w .. k + w`` lies in its voxel or one of the 26
    adjacent ones (voxels of side ``config.voxel``); its robust mean is the
    component-wise median of their velocities and its spread the median
    absolute deviation scaled by 1.4826 (the standard deviation of normal
    data), pooled over the three components.
    """
    T, N = xyz.shape[:2]
    out = np.zeros((T, N), bool)
    w = config.time_window
    offsets = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)])
    for t in range(T):
        ok_t = np.isfinite(velocity[t, :, 0]) & np.isfinite(xyz[t, :, 0])
        if not ok_t.any():
            continue
        rows = range(max(0, t - w), min(T, t + w + 1))
        pool_v, pool_key = [], []
        for r in rows:
            ok = np.isfinite(velocity[r, :, 0]) & np.isfinite(xyz[r, :, 0])
            vox = np.floor(xyz[r, ok] / config.voxel).astype(np.int64)
            pool_v.append(velocity[r, ok])
            pool_key.append(vox)
        V = np.concatenate(pool_v)
        K = np.concatenate(pool_key)
        # Group the pool by voxel: sort by a key, then look up each neighbour voxel's run.
        base = K.min(0) - 1
        dims = K.max(0) - base + 2
        lin = ((K[:, 0] - base[0]) * dims[1] + (K[:, 1] - base[1])) * dims[2] + (K[:, 2] - base[2])
        order = np.argsort(lin, kind="stable")
        lin_s = lin[order]
        V_s = V[order]
        idx_t = np.nonzero(ok_t)[0]
        vox_t = np.floor(xyz[t, idx_t] / config.voxel).astype(np.int64)
        cells, which = np.unique(vox_t, axis=0, return_inverse=True)
        which = which.ravel()
        med = np.full((len(cells), 3), np.nan)
        spread = np.full(len(cells), np.nan)
        for i, v0 in enumerate(cells):  # one neighbourhood per occupied voxel
            nb = v0 + offsets - base
            keys = (nb[:, 0] * dims[1] + nb[:, 1]) * dims[2] + nb[:, 2]
            lo = np.searchsorted(lin_s, keys, "left")
            hi = np.searchsorted(lin_s, keys, "right")
            sel = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi, strict=True)])
            if len(sel) < config.min_neighbours:
                continue
            vn = V_s[sel]
            med[i] = np.median(vn, axis=0)
            spread[i] = 1.4826 * np.median(np.abs(vn - med[i]))
        dev = np.linalg.norm(velocity[t, idx_t] - med[which], axis=1)
        limit = np.maximum(config.k_sigma * spread[which] * np.sqrt(3.0), config.min_departure)
        with np.errstate(invalid="ignore"):
            out[t, idx_t] = dev > limit
    return out


def filter_trajectories(traj: Trajectories, config: FilterConfig = FilterConfig()
                        ) -> tuple[Trajectories, FilterReport]:
    """Remove false trajectories: speed, acceleration, then local uniformity.

    Parameters
    ----------
    traj : Trajectories
    config : FilterConfig

    Returns
    -------
    Trajectories
        The kept trajectories (truncated ones end at the frame before the
        failure; removed ones are all NaN), statuses set to the filter that cut them.
    FilterReport
    """
    counts = {}
    total = int(np.count_nonzero(traj.tracked.any(0)))

    def cut(t: Trajectories, bad: np.ndarray, reason: int, name: str) -> Trajectories:
        row = _first_true(bad)
        before = t.tracked.any(0)
        first = t.first
        short = (row >= 0) & (row - np.maximum(first, 0) < config.min_length)
        row = np.where(short, 0, row)
        out = t.truncate(row, reason)
        after = out.tracked.any(0)
        counts[f"{name}_removed"] = int(np.count_nonzero(before & ~after))
        counts[f"{name}_truncated"] = int(np.count_nonzero(before & after & (row >= 0)))
        return out

    v, _, a, _ = traj.derivatives()
    with np.errstate(invalid="ignore"):
        out = cut(traj, np.linalg.norm(v, axis=-1) > config.max_speed, FILTER_SPEED, "speed")
        v, _, a, _ = out.derivatives()
        out = cut(out, np.linalg.norm(a, axis=-1) > config.max_acceleration, FILTER_ACCELERATION,
                  "acceleration")
    if config.uniformity:
        v = out.velocity()
        out = cut(out, uniformity_outliers(out.xyz, v, config), FILTER_UNIFORMITY, "uniformity")
    else:
        counts["uniformity_removed"] = counts["uniformity_truncated"] = 0
    kept = int(np.count_nonzero(out.tracked.any(0)))
    return out, FilterReport(**counts, kept=kept, total=total)
