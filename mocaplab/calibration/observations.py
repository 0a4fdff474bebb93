"""Bar observations across cameras (section 2.1 of the paper).

The two targets of every bar position are paired in each image and matched
across the cameras, so that target 0 of a position is the same physical
target everywhere: first by an image-direction heuristic (no cameras known
yet), then along epipolar lines of approximate cameras, which also drops
stray reflections.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..camera import Rig, default_template
from ..errors import MocaplabError, ShapeError, check_array
from ..geometry import fundamental_from_cameras

__all__ = ["BarObservations", "CalibrationError", "bar_observations"]


class CalibrationError(MocaplabError):
    """The bar sequence cannot give a rig (too few positions, degenerate geometry, ...)."""


@dataclass(frozen=True)
class BarObservations:
    """Image coordinates of both targets of every bar position in every camera.

    Attributes
    ----------
    xy : ndarray, shape (C, P, 2, 2)
        ``xy[c, p, k]`` is target k of position p in camera c; NaN where not
        observed.  Within a position, target 0 is the same physical target in
        every camera.
    length : float
        The known bar length, metres.
    names : tuple of str, length C
        Camera names.
    """

    xy: np.ndarray
    length: float
    names: tuple[str, ...]

    def __post_init__(self):
        names = tuple(self.names)
        object.__setattr__(self, "xy", check_array("xy", self.xy, (len(names), "P", 2, 2)))
        object.__setattr__(self, "length", float(self.length))
        object.__setattr__(self, "names", names)

    @property
    def seen(self) -> np.ndarray:
        """Which targets are observed, shape (C, P, 2) of bool."""
        return np.all(np.isfinite(self.xy), axis=-1)

    def subset(self, positions) -> BarObservations:
        """The observations of some positions (an index array or a boolean mask over P)."""
        return replace(self, xy=self.xy[:, positions])


def _order(pair: np.ndarray) -> np.ndarray:
    """Order two points by x when the bar runs more across than down the image, else by y."""
    d = pair[1] - pair[0]
    key = 0 if abs(d[0]) >= abs(d[1]) else 1
    return pair if pair[0, key] <= pair[1, key] else pair[::-1]


def _epi_dist(F, a, b):
    """Distance of points b (N, 2) to the epipolar lines of a (N, 2) under F (pixels)."""
    ha = np.concatenate([a, np.ones((len(a), 1))], 1)
    hb = np.concatenate([b, np.ones((len(b), 1))], 1)
    lines = ha @ F.T
    return np.abs(np.sum(hb * lines, 1)) / np.linalg.norm(lines[:, :2], axis=1)


def bar_observations(detections, length: float, names, *, rig: Rig | None = None,
                     reference: int | None = None, max_epipolar_px: float = 4.0
                     ) -> BarObservations:
    """Pair the two targets in each image and match them across cameras.

    Parameters
    ----------
    detections : sequence over P positions of sequences over C cameras of (K, 2) arrays
        Accepted target candidates (``Targets.accepted``).
    length : float
        Bar length, metres.
    names : sequence of str, length C
        Camera names.
    rig : Rig, optional
        Approximate cameras.  Without them only images with exactly two
        candidates are used, ordered by an image-direction heuristic; with
        them every camera's candidates are matched to the reference camera's
        targets along epipolar lines, which settles the order and rejects
        stray reflections.
    reference : int, optional
        The camera whose ordering defines target 0 (default:
        :func:`~mocaplab.camera.default_template`, the middle one).
    max_epipolar_px : float
        Largest distance of a candidate from the epipolar line of a
        reference target, pixels.

    Returns
    -------
    BarObservations
    """
    C = len(names)
    cand = []
    for p, per_cam in enumerate(detections):
        if len(per_cam) != C:
            raise ShapeError(f"detections[{p}]: expected one array per camera ({C}), "
                             f"got {len(per_cam)}")
        cand.append([check_array(f"detections[{p}][{c}]", d, ("K", 2))
                     for c, d in enumerate(per_cam)])
    P = len(cand)
    ref = default_template(C) if reference is None else reference
    xy = np.full((C, P, 2, 2), np.nan)
    if rig is None:
        for p, per_cam in enumerate(cand):
            for c, d in enumerate(per_cam):
                if len(d) == 2:
                    xy[c, p] = _order(d)
        return BarObservations(xy, float(length), tuple(names))
    # undistorted pixel coordinates make epipolar lines straight
    und = [[rig[c].undistort_pixels(d) for c, d in enumerate(per)] for per in cand]
    Fs = {(r, c): fundamental_from_cameras(rig[r], rig[c]) for r in range(C) for c in range(C)
          if r != c}
    for p in range(P):
        here = cand[p]
        # a reference camera that shows both targets, preferably without strays
        order = sorted(range(C), key=lambda c: (len(here[c]) != 2, len(here[c]) < 2, c != ref))
        r = order[0]
        if len(here[r]) < 2:
            continue
        best = None
        pairs = [(i, j) for i in range(len(here[r])) for j in range(len(here[r])) if i != j]
        for i, j in pairs:
            total, assign = 0.0, {r: (i, j)}
            for c in range(C):
                if c == r or len(here[c]) == 0:
                    continue
                F = Fs[(r, c)]
                d0 = _epi_dist(F, np.repeat(und[p][r][[i]], len(here[c]), 0), und[p][c])
                d1 = _epi_dist(F, np.repeat(und[p][r][[j]], len(here[c]), 0), und[p][c])
                a = int(np.argmin(d0))
                b = int(np.argmin(np.where(np.arange(len(d1)) == a, np.inf, d1))) \
                    if len(d1) > 1 else -1
                ok0 = d0[a] < max_epipolar_px
                ok1 = b >= 0 and d1[b] < max_epipolar_px
                # a single target is kept only when it is unambiguous
                assign[c] = (a if ok0 else -1, b if ok1 else -1)
                total += (d0[a] if ok0 else max_epipolar_px) + (d1[b] if ok1 else max_epipolar_px)
            if best is None or total < best[0]:
                best = (total, assign)
        if best is None:
            continue
        for c, (a, b) in best[1].items():
            if a >= 0:
                xy[c, p, 0] = here[c][a]
            if b >= 0:
                xy[c, p, 1] = here[c][b]
        # each target must be in two cameras at least
        for k in range(2):
            if np.sum(np.isfinite(xy[:, p, k, 0])) < 2:
                xy[:, p, k] = np.nan
    return BarObservations(xy, float(length), tuple(names))
