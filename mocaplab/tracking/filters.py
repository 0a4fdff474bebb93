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

Two more tests read the field the same way, point by point against its
nearest neighbours, where the surface is sampled densely enough that a
neighbourhood moves as one:

- **born off its neighbours**: a point whose first position lies far from
  the robust centre (the component-wise median) of its nearest neighbours in
  the template image, farther than a few robust standard deviations of the
  neighbours' own distances from it (and than a floor), is an outlier of the
  surface it was measured on and is removed whole; a point lost and found
  again (``TrackingConfig.pause``) is tested the same way where it is found,
  and cut from there on;
- **a step off its neighbours' step**: in every frame the point's 3-D step
  from the previous frame is compared with the median step of its nearest
  neighbours (in 3-D, in the previous frame); the difference, normalised by
  the covariance of the step (the two positions' covariances) and by the
  frame's robust variance factor (so that sigmas that are too small or too
  large by a common factor do not decide), is a chi-square distance with
  three degrees of freedom; beyond ``jump_k_sigma`` (and a floor in metres)
  the point slipped and is truncated at that frame.

A filtered trajectory is truncated at the first frame that fails, and
removed whole when that frame is fewer than ``min_length`` rows after its
first (a gap of a point lost and found again counts).
:func:`filter_trajectories` returns the trajectories and a
:class:`FilterReport` that counts what each filter removed or truncated.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import ConfigError, check_fields
from .trajectories import (
    FILTER_ACCELERATION,
    FILTER_BORN,
    FILTER_DRIFT,
    FILTER_JUMP,
    FILTER_SPEED,
    FILTER_UNIFORMITY,
    Trajectories,
)

__all__ = ["FilterConfig", "FilterReport", "born_outliers", "drift_outliers", "filter_trajectories",
           "found_again_outliers", "jump_outliers", "nanpercentile_rows", "uniformity_outliers"]

#: Median of the chi distribution with three degrees of freedom: the median normalised
#: departure of a 3-D difference whose covariance is right.
_CHI3_MEDIAN = 1.5382


@dataclass(frozen=True)
class FilterConfig:
    max_speed: float = 6.0        # m/s: faster surface points are false (a swinging foot ~5)
    max_acceleration: float = 120.0  # m/s^2 (twice a swinging foot's peak in normal gait)
    voxel: float = 0.10           # metres: side of the uniformity filter's voxels
    time_window: int = 1          # frames on each side pooled with the frame
    min_neighbours: int = 8       # fewer trajectories in the neighbourhood: not tested
    k_sigma: float = 6.0          # departure, in robust standard deviations of the neighbourhood
    #                               (at 4, on the studio walk, it cut 2.5 true trajectories for
    #                               every false one; the filters below see slips more sharply)
    min_departure: float = 0.2    # m/s: departures below this always pass (a 2 cm slip
    #                               between frames at 25 fps departs by 0.25 m/s)
    min_length: int = 3           # trajectories cut fewer than this many rows after their first
    #                               row are removed (a found-again point's gap counts)
    uniformity: bool = True
    born: bool = True             # first positions (and those of points found again after a
    #                               gap) against their neighbours' in the template image
    born_neighbours: int = 12     # ... this many nearest points
    born_k_sigma: float = 5.0     # ... robust standard deviations of the neighbours' distances
    born_min_m: float = 0.008     # ... and departures below this always pass (metres)
    jump: bool = True             # every step against its neighbours' median step
    jump_neighbours: int = 12     # ... this many nearest points (3-D, previous frame)
    jump_k_sigma: float = 5.0     # ... departure in sigmas of the step, after the frame's
    #                               robust variance factor
    jump_min_m: float = 0.012     # ... and departures below this always pass (metres)
    drift: bool = True            # distances to the first frame's neighbours kept
    drift_neighbours: int = 16    # ... to this many points (every third of the nearest)
    drift_max_m: float = 0.014    # ... largest change of those distances (their upper
    #                               quartile, metres)

    def __post_init__(self):
        for name in ("max_speed", "max_acceleration", "voxel", "k_sigma", "min_departure",
                     "born_k_sigma", "born_min_m", "jump_k_sigma", "jump_min_m", "drift_max_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) \
                    or v <= 0:
                raise ConfigError(f"FilterConfig.{name}: expected a positive number, got {v!r}")
        for name, lo in (("time_window", 0), ("min_neighbours", 0), ("min_length", 0),
                         ("born_neighbours", 1), ("jump_neighbours", 1), ("drift_neighbours", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"FilterConfig.{name}: expected an integer >= {lo}, got {v!r}")
        check_fields(self, bool, ("uniformity", "born", "jump", "drift"))


@dataclass(frozen=True)
class FilterReport:
    """What each filter did: trajectories truncated (cut short, kept) and removed (whole)."""

    speed_truncated: int
    speed_removed: int
    acceleration_truncated: int
    acceleration_removed: int
    uniformity_truncated: int
    uniformity_removed: int
    born_truncated: int
    born_removed: int
    jump_truncated: int
    jump_removed: int
    drift_truncated: int
    drift_removed: int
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


def born_outliers(traj: Trajectories, config: FilterConfig = FilterConfig()) -> np.ndarray:
    """(N,) bool: trajectories whose first position lies off their neighbours' surface.

    Parameters
    ----------
    traj : Trajectories
    config : FilterConfig
        ``born_neighbours``, ``born_k_sigma``, ``born_min_m``.

    Returns
    -------
    ndarray of bool, shape (N,)

    Notes
    -----
    For the points that start in frame k, their neighbours are the
    ``born_neighbours`` nearest points tracked in frame k by their positions
    ``u`` in the template image.  Over the neighbourhood the surface is
    taken as an affine function of the image position, ``X(u) = a + B (u -
    u_0)``, fitted by least squares and refitted twice without the
    neighbours farther than three robust standard deviations from it; the
    point's departure is ``|X - a|``, the neighbourhood's spread 1.4826 times
    the median distance of the neighbours from the fit, and a departure
    beyond ``born_k_sigma`` spreads and ``born_min_m`` is an outlier.
    """
    out = np.zeros(len(traj), bool)
    first = traj.first
    for t in np.unique(first[first >= 0]):
        want = np.nonzero(first == t)[0]
        out[want] = _off_surface(traj, t, want, config)
    return out


def found_again_outliers(traj: Trajectories, config: FilterConfig = FilterConfig()) -> np.ndarray:
    """(T, N) bool: positions where a trajectory lost and found again (after a gap) lies off
    its neighbours' surface, tested as :func:`born_outliers` tests a first position; True at
    the row it is found in."""
    tr = traj.tracked
    T, N = tr.shape
    out = np.zeros((T, N), bool)
    seen = np.logical_or.accumulate(tr, axis=0)
    again = np.zeros((T, N), bool)
    again[1:] = tr[1:] & ~tr[:-1] & seen[:-1]
    for t in np.nonzero(again.any(1))[0]:
        want = np.nonzero(again[t])[0]
        out[t, want] = _off_surface(traj, t, want, config)
    return out


def _off_surface(traj: Trajectories, t: int, want: np.ndarray, config: FilterConfig) -> np.ndarray:
    """(M,) bool: the points ``want`` lie off the surface of their neighbours in row ``t`` (the
    test of :func:`born_outliers`)."""
    from scipy.spatial import cKDTree

    k = config.born_neighbours
    out = np.zeros(len(want), bool)
    uv = traj.xy[t, traj.template]
    have = traj.tracked[t] & np.all(np.isfinite(uv), axis=1)
    ok = have[want]
    pool = np.nonzero(have)[0]
    w_idx = want[ok]
    if len(pool) <= k or not len(w_idx):
        return out
    _, nb = cKDTree(uv[pool]).query(uv[w_idx], k=k + 1)
    nb = pool[nb[:, 1:]]                                 # (M, k) without the point itself
    A = np.concatenate([np.ones(nb.shape + (1,)), uv[nb] - uv[w_idx][:, None]], axis=-1)
    Y = traj.xyz[t][nb]                                  # (M, k, 3)
    w = np.ones(nb.shape)
    for _ in range(3):
        Aw = A * w[..., None]
        normal = np.einsum("mki,mkj->mij", Aw, A) + 1e-12 * np.eye(3)
        coef = np.linalg.solve(normal, np.einsum("mki,mkj->mij", Aw, Y))  # (M, 3, 3)
        r = np.linalg.norm(Y - np.einsum("mki,mij->mkj", A, coef), axis=-1)
        spread = 1.4826 * np.median(r, axis=1)
        w = (r <= 3.0 * np.maximum(spread, 1e-4)[:, None]).astype(np.float64)
    dev = np.linalg.norm(traj.xyz[t, w_idx] - coef[:, 0], axis=1)
    out[ok] = dev > np.maximum(config.born_k_sigma * spread, config.born_min_m)
    return out


def drift_outliers(traj: Trajectories, config: FilterConfig = FilterConfig()) -> np.ndarray:
    """(T, N) bool: points whose distances to their first neighbours have changed.

    Parameters
    ----------
    traj : Trajectories
    config : FilterConfig
        ``drift_neighbours``, ``drift_max_m``.

    Returns
    -------
    ndarray of bool, shape (T, N)

    Notes
    -----
    A patch of skin moves nearly rigidly with its body part, so the distances
    between a point and the points around it keep their lengths.  At a
    point's first frame its neighbours are every third of the ``3 *
    drift_neighbours`` nearest points in 3-D (a few centimetres around it);
    in every later frame the change of each distance is taken over the
    neighbours still tracked (at least four), and the point is an outlier
    where the upper quartile of the absolute changes exceeds
    ``drift_max_m``.  A point that slides by ``s`` changes the distance to a
    neighbour in direction ``e`` by about ``|e . s|``, whose upper quartile
    over neighbours spread around it in the surface is about 0.9 ``|s|``
    (the median would be 0.7 ``|s|`` and less where the neighbours lie
    mostly across the slide); a neighbour that slides itself changes one
    distance only and is outvoted; rotations and translations of the patch
    change none.
    """
    from scipy.spatial import cKDTree

    T, N = traj.xyz.shape[:2]
    out = np.zeros((T, N), bool)
    first = traj.first
    k = 3 * config.drift_neighbours
    tr = traj.tracked
    for t0 in np.unique(first[first >= 0]):
        pool = np.nonzero(tr[t0])[0]
        want = np.nonzero(first == t0)[0]
        if len(pool) <= k:
            continue
        _, nb = cKDTree(traj.xyz[t0, pool]).query(traj.xyz[t0, want], k=k + 1)
        nb = pool[nb[:, 1::3]]                               # (M, drift_neighbours)
        L0 = np.linalg.norm(traj.xyz[t0, want][:, None] - traj.xyz[t0][nb], axis=-1)
        for t in range(t0 + 1, T):
            live = tr[t, want]
            if not live.any():
                if not tr[t:, want].any():
                    break
                continue  # all of them lost for a while: some may be found again
            w, n = want[live], nb[live]
            change = np.abs(np.linalg.norm(traj.xyz[t, w][:, None] - traj.xyz[t][n], axis=-1)
                            - L0[live])
            enough = np.isfinite(change).sum(axis=1) >= 4
            upper = nanpercentile_rows(np.where(enough[:, None], change, 0.0), 75.0)
            out[t, w] = enough & (upper > config.drift_max_m)
    return out


def nanpercentile_rows(a: np.ndarray, q: float) -> np.ndarray:
    """(M,) the ``q``-th percentile of each row of ``a`` (M, K), NaNs left out.

    The same numbers as ``np.nanpercentile(a, q, axis=1)`` (its default linear
    interpolation between the order statistics, Hyndman & Fan 1996 type 7,
    and its rounding), NaN for a row without a number, but from one sort of
    the whole array: numpy takes the rows one at a time in Python, which made
    this filter 30 of the 35 seconds of filtering 11,600 trajectories.
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"a: expected a 2-D array, got shape {a.shape}")
    s = np.sort(a, axis=1)                      # NaNs last
    n = (~np.isnan(a)).sum(axis=1)
    quantile = q / 100.0
    virtual = (n - 1) * quantile                 # numpy's index of the linear method
    lo = np.floor(virtual)
    gamma = virtual - lo
    rows = np.arange(len(a))
    below = s[rows, np.clip(lo.astype(np.int64), 0, max(a.shape[1] - 1, 0))]
    above = s[rows, np.clip(lo.astype(np.int64) + 1, 0, np.maximum(n - 1, 0))]
    diff = above - below
    out = np.where(gamma >= 0.5, above - diff * (1.0 - gamma), below + diff * gamma)
    return np.where(n > 0, out, np.nan)


def jump_outliers(traj: Trajectories, config: FilterConfig = FilterConfig()) -> np.ndarray:
    """(T, N) bool: 3-D steps that depart from the median step of their neighbours.

    Parameters
    ----------
    traj : Trajectories
    config : FilterConfig
        ``jump_neighbours``, ``jump_k_sigma``, ``jump_min_m``.

    Returns
    -------
    ndarray of bool, shape (T, N)
        True at the frame a point's step arrives in.

    Notes
    -----
    For frame k and every point tracked in frames k-1 and k, the step is
    ``s = X_k - X_{k-1}`` with covariance ``S = Sigma_k + Sigma_{k-1}``; its
    neighbours are the ``jump_neighbours`` nearest such points by their
    positions in frame k-1, ``m`` their component-wise median step.  The
    normalised departure ``z = sqrt((s - m)^T S^-1 (s - m))`` of a point on
    a rigidly moving patch with honest covariances follows the chi
    distribution with three degrees of freedom; the frame's robust variance
    factor ``f = median(z) / 1.538`` (the chi median) absorbs a common
    misstatement of the covariances.  A step is an outlier where
    ``z > jump_k_sigma * f`` and ``|s - m| > jump_min_m``; a step whose ``S`` is singular
    (trajectories given without covariances: all zero) is not tested.
    """
    from scipy.spatial import cKDTree

    T, N = traj.xyz.shape[:2]
    out = np.zeros((T, N), bool)
    k = config.jump_neighbours
    tr = traj.tracked
    for t in range(1, T):
        idx = np.nonzero(tr[t] & tr[t - 1])[0]
        if len(idx) <= k:
            continue
        X0 = traj.xyz[t - 1, idx]
        step = traj.xyz[t, idx] - X0
        _, nb = cKDTree(X0).query(X0, k=k + 1)
        d = step - np.median(step[nb[:, 1:]], axis=1)
        S = traj.cov[t, idx] + traj.cov[t - 1, idx]
        with np.errstate(invalid="ignore"):
            z = np.sqrt(np.maximum(np.einsum("ni,ni->n", d, _solve_or_nan(S, d)), 0.0))
        fin = np.isfinite(z)
        if not fin.any():
            continue
        f = np.median(z[fin]) / _CHI3_MEDIAN
        with np.errstate(invalid="ignore"):
            out[t, idx] = (z > config.jump_k_sigma * f) & (np.linalg.norm(d, axis=1)
                                                           > config.jump_min_m)
    return out


def _solve_or_nan(S: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``S^-1 d`` for every point, (N, 3); NaN for a point whose ``S`` (N, 3, 3) is singular
    (trajectories given without covariances, all zero): its step is not tested."""
    try:
        return np.linalg.solve(S, d[..., None])[..., 0]
    except np.linalg.LinAlgError:
        out = np.full(d.shape, np.nan)
        ok = np.linalg.det(S) != 0
        out[ok] = np.linalg.solve(S[ok], d[ok][..., None])[..., 0]
        return out


def filter_trajectories(traj: Trajectories, config: FilterConfig = FilterConfig()
                        ) -> tuple[Trajectories, FilterReport]:
    """Remove false trajectories: born off their neighbours, speed, acceleration, local
    uniformity, then steps off their neighbours' steps.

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
    if not isinstance(config, FilterConfig):
        raise ConfigError(f"config: expected a FilterConfig, got {config!r}")
    counts = {}
    total = int(np.count_nonzero(traj.tracked.any(0)))

    def cut(t: Trajectories, bad: np.ndarray, reason: int, name: str) -> Trajectories:
        row = _first_true(bad)
        before = t.tracked.any(0)
        # the rows from the first position to the cut, a found-again point's gap included
        # (counting only the positions left removes a few more short ones: on the studio walk
        # 2.75 -> 2.73 % false kept, and it turned the demo's fit of the hidden arm, MPJPE
        # 11.4 -> 21.3 mm; see the README)
        short = (row >= 0) & (row - np.maximum(t.first, 0) < config.min_length)
        row = np.where(short, 0, row)
        out = t.truncate(row, reason)
        after = out.tracked.any(0)
        counts[f"{name}_removed"] = int(np.count_nonzero(before & ~after))
        counts[f"{name}_truncated"] = int(np.count_nonzero(before & after & (row >= 0)))
        return out

    out = traj
    if config.born:
        born = born_outliers(traj, config)
        out = cut(out, (born[None, :] & traj.tracked) | found_again_outliers(traj, config),
                  FILTER_BORN, "born")
    else:
        counts["born_removed"] = counts["born_truncated"] = 0
    v, _, a, _ = out.derivatives()
    with np.errstate(invalid="ignore"):
        out = cut(out, np.linalg.norm(v, axis=-1) > config.max_speed, FILTER_SPEED, "speed")
        v, _, a, _ = out.derivatives()
        out = cut(out, np.linalg.norm(a, axis=-1) > config.max_acceleration, FILTER_ACCELERATION,
                  "acceleration")
    if config.uniformity:
        v = out.velocity()
        out = cut(out, uniformity_outliers(out.xyz, v, config), FILTER_UNIFORMITY, "uniformity")
    else:
        counts["uniformity_removed"] = counts["uniformity_truncated"] = 0
    if config.jump:
        out = cut(out, jump_outliers(out, config), FILTER_JUMP, "jump")
    else:
        counts["jump_removed"] = counts["jump_truncated"] = 0
    if config.drift:
        out = cut(out, drift_outliers(out, config), FILTER_DRIFT, "drift")
    else:
        counts["drift_removed"] = counts["drift_truncated"] = 0
    kept = int(np.count_nonzero(out.tracked.any(0)))
    return out, FilterReport(**counts, kept=kept, total=total)
