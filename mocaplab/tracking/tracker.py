"""Tracking surface points through a sequence by spatial and temporal least squares matching.

The paper, section 2.3 (and D'Apuzzo, Plänkers & Fua 2000): every point
measured on the surface of the first frame is followed from frame i to
frame i+1 in each camera independently, then checked across the cameras:

1. **prediction** of its position in frame i+1: constant velocity
   ``x_{i+1} = 2 x_i - x_{i-1}`` in the image, else the projection of the
   3-D constant-velocity prediction, else the median motion of its nearest
   neighbours in the image (found first by a sparse set of *leaders* searched
   coarse to fine over an image pyramid, Bouguet 2000);
2. **search box**: the best normalised cross-correlation between the point's
   patch of frame i and the candidates of frame i+1 around the prediction
   (:func:`~mocaplab.tracking.search.ncc_search`); a point whose box holds no
   good score is tried once more with a larger box around its neighbours'
   motion;
3. **temporal LSM** from frame i into frame i+1 starting at the best
   candidate (retried with simpler models where it fails) and, against
   drift, from the point's first frame with the warp found last time (kept
   where it agrees with the frame-to-frame match within their sigmas);
4. **spatial LSM** from the template camera into every other camera of frame
   i+1, starting at the temporal results, on the epipolar lines (retried
   with simpler models where it fails); with ``own_surface`` the template
   camera's patches, in the temporal and the spatial matches, weigh only
   the pixels of the point's own surface: the first frame's depths, from
   the points themselves, split the template image at occluding contours
   (:func:`first_surfaces`), a patch keeps the pixels of its surface within
   ``surface_window`` footprints of its depth (the surface measurement's
   occlusion window, :class:`mocaplab.surface.SurfaceConfig`), and later
   frames look them up through the anchored warp, so an arm sliding over
   the torso no longer drags the torso's points along;
5. **agreement**: a camera's position is kept when its spatial and temporal
   results agree within their honest sigmas (a Mahalanobis distance); the
   point goes on while the template camera and at least one other keep it;
   with ``model_error``, what the two matches of a kept position (spatial
   and temporal; anchored and frame to frame) differ by beyond their
   covariances is added to its covariance as a model error
   (:func:`_model_error`; the first frame's spatial matches are matched
   back instead, as :func:`mocaplab.lsm.match`'s round trip).  Both make
   the trajectories better (see :class:`TrackingConfig`) and are on by
   default.  A point whose temporal match fails in the template camera (or whose box
   holds no candidate) is retried once, in every camera, from where the
   motion of its neighbours tracked into this frame puts it
   (:meth:`_Chunk._retry_starts`: 0.3-0.7 px from the truth on the studio
   walk, against 1-4 px for the box search of the points that fail), and kept
   when every camera matched agrees and its 3-D step is its neighbours'
   (``retry_tracked``, off by default);
6. **forward intersection** with the matcher's covariances
   (:func:`mocaplab.geometry.intersect`), its sigma0 tested;
7. **lost and found again**: a point lost in a frame waits, carried by its
   nearest neighbours (as long as enough of them are tracked, or up to
   ``pause`` frames): their median 3-D step moves its position frame after
   frame, their scatter summed as the prediction's variance; with
   ``carry="rigid"`` the rigid motion that takes its nearest neighbours in
   the first frame from there to this frame (Horn 1987) moves its first
   position instead, with their residual scatter as the variance.  It is
   looked for there each frame: its first frame's patch matched in the
   template camera (as the anchored match), then spatially into the other
   cameras, each checked against its own match from the first frame (with
   ``resume_rays``, off by default, where three or more cameras see it the
   rays must meet within their sigmas instead).  Found within ``resume_k``
   standard deviations of the prediction, it goes on.  On the studio walk
   a point's last position before it is lost is already 3.6 mm off (median;
   p90 15 mm): the points lost are mostly those that drifted first, which is
   why the rigid prediction starts from the first frame, not from the last
   position (5.1 mm from the truth against 7.2 mm, for the points seen
   throughout; the neighbours themselves have drifted by 4 mm there).

:func:`track` runs it for all points, in spatially compact chunks that can go
through any ``concurrent.futures``-style executor; each chunk reads frames as
it needs them through the ``frames`` callable, so memory is bounded by two
frames per camera and the first frame (for the anchored matches).
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from ..camera import Rig
from ..engine import abandon
from ..errors import ConfigError, DatasetError, ShapeError, check_array, check_fields
from ..geometry import epipolar_tangents, intersect
from ..lsm import LSMConfig, match, prefilter
from ..progress import progress_bar
from .search import ncc_search
from .trajectories import (
    DISAGREE,
    NO_CORRELATION,
    NOT_STARTED,
    OUTSIDE,
    RESIDUAL,
    SPATIAL,
    TEMPORAL,
    TRACKED,
    Trajectories,
)

__all__ = ["SurfaceMaps", "TrackingConfig", "first_surfaces", "track"]


@dataclass(frozen=True)
class TrackingConfig:
    # The three matchers work one way (round_trip=False).  With the round trip the tracks are
    # better (default walk: 3-D error over predicted sigma 3.73 -> 1.76, RMS 6.65 -> 5.56 mm,
    # false after the filters 4.27 -> 3.32 %, survival 0.548 -> 0.556) but the body fitting,
    # whose weights were set with the one-way sigmas, gets worse (MPJPE 19.3 -> 20.7 mm, the
    # occluded arm 20.3 -> 26.8 mm): turn it on where the trajectories themselves are the
    # result.
    temporal: LSMConfig = field(default_factory=lambda: LSMConfig(round_trip=False))  # frame
    #                               to frame (and anchored) matching in one camera (second
    #                               order: half the drift of the affine model on the walk)
    check: LSMConfig = field(default_factory=lambda: LSMConfig(model="affine", round_trip=False))
    #                               temporal matching in the other cameras: a start for the
    #                               spatial match and a check of it (their positions are the
    #                               spatial matches', so their drift does not add up)
    spatial: LSMConfig = field(default_factory=lambda: LSMConfig(round_trip=False))  # template
    #                               camera to the others
    radius: int = 4               # search box half side around the prediction, pixels
    retry_radius: int = 12        # the box search's one retry, around the neighbours' motion
    retry_tracked: bool = False   # a point whose temporal match fails in the template camera
    #                               (or whose box holds no candidate) is matched once more, in
    #                               every camera, from where the motion of its neighbours
    #                               tracked into this frame puts it; kept when every camera
    #                               matched agrees and its 3-D step is its neighbours' (within
    #                               retry_k sigmas).  Studio walk (bench track): survival
    #                               0.764 -> 0.795, RMS 4.86 -> 4.85 mm, false after the
    #                               filters 2.75 -> 2.85 %, true ones cut 4.88 -> 4.91 %;
    #                               retrying the disagreements too: 0.801, 2.93 %, 5.21 % cut;
    #                               without the every-camera rule 0.804, 2.99 %, 5.28 %.  Off
    #                               by default: the body fitting from these tracks on the
    #                               demo's self-calibrated rig lost the hidden left arm (MPJPE
    #                               21.3 mm against 11.4 mm, the left hand up to 0.31 m off in
    #                               frames 8-20), although on the true rig it fits as well
    #                               (bench fit: MPJPE 11.1 mm against 11.05 mm)
    retry_k: float = 1.0          # ... its 3-D step no farther from its neighbours' than this
    #                               many standard deviations (their robust scatter and its own
    #                               covariances; as resume_k).  It drops a few good points too
    #                               (8 % on a moving plane); at 2 and 3 the studio walk keeps
    #                               0.798 of its points, false 2.90 %, cut 4.99 %
    leader_spacing: int = 8       # points with no history: leaders this far apart (pixels)
    leader_levels: int = 2        # ... searched on the image pyramid's level 2 (quarter size)
    leader_radius: int = 12       # ... over this box at that level (48 pixels at full size)
    neighbours: int = 8           # nearest tracked points whose median motion predicts a point
    min_ncc: float = 0.7          # matches: lowest correlation accepted
    box_ncc: float = 0.5          # box search: lowest correlation of a candidate worth matching
    agreement: float = 4.0        # spatial vs temporal: largest Mahalanobis distance (sigmas)
    agreement_calibrated: bool = True  # ... in sigmas scaled by the step's robust variance
    #                               factor (the matcher's sigmas understate the scatter of
    #                               matches near contours: 3.5x on the studio's body)
    min_calibration: int = 50     # ... estimated from at least this many points
    min_sigma_px: float = 0.05    # floor under every image sigma in the agreement tests
    min_image_sigma_px: float = 0.02  # ... and in the forward intersection (as the surface's)
    max_sigma0: float = 5.0       # forward intersection: largest a-posteriori sigma0
    #                               (dimensionless, ~1 when the image sigmas explain the rays)
    epipolar: bool = True         # spatial matches on the epipolar lines
    anchor: bool = True           # template camera: also match from the point's first frame
    # Two options make the trajectories better, and the body fitting from them too.  Studio
    # walk (dev runs of bench track's data): own_surface then model_error take the RMS 3-D
    # error 5.89 -> 4.99 -> 4.86 mm, the false trajectories after the filters 3.9 -> 2.8 ->
    # 2.7 %, survival 0.657 -> 0.680 -> 0.686, error over predicted sigma 3.10 -> 2.74 -> 1.51
    # (50 fps: 5.77 -> 5.68 mm, 3.1 -> 2.6 %, 0.750 -> 0.778, 3.34 -> 2.55).  bench fit from
    # them, since the fit's frame-after-frame pass re-acquires the parts its tracks hold
    # weakly (SequenceConfig.reacquire_weak): MPJPE 11.0 mm, limb lengths 3.4 mm (11.3 and
    # 3.6 mm from the tracks without them).  bench track: 55.5 s with them, 52.2 s without.
    model_error: bool = True      # the two matches of a position that agree (spatial and
    #                               temporal, anchored and frame to frame): what they differ
    #                               by beyond their sigmas added to its covariance as a model
    #                               error, and the first frame's spatial matches matched back
    #                               (limits drift; the other cameras follow it spatially)
    pause: int | None = None      # a lost point waits this many frames at most (the frame it
    #                               was lost in included) to be found again from its first frame
    #                               where its neighbours' motion puts it; None: as long as its
    #                               neighbours carry it; 0: it ends where it is lost.  Studio
    #                               walk (dev runs of bench track's tracking; 0 / 5 / 12 / None):
    #                               survival of the visible points 0.54 / 0.657 / 0.693 / 0.739,
    #                               false trajectories after the filters 3.4 / 3.89 / 3.94 /
    #                               4.00 %, RMS 5.75 / 5.89 / 5.89 / 5.91 mm (50 fps, 5 / None:
    #                               0.750 / 0.757, 3.1 / 3.1 %, 5.77 / 5.96 mm); of the points
    #                               found again 3.1 % are 2 cm off after 1-4 frames, 3.9 % after
    #                               10 or more: the gate, not the wait, keeps them right
    carry_acceleration: float = 120.0  # m/s^2: a carrier whose 3-D step changes faster no
    #                               longer carries (FilterConfig.max_acceleration's limit)
    resume_neighbours: int = 3    # ... while at least this many of its 3-D neighbours are
    #                               tracked to carry its predicted position
    resume_k: float = 1.0         # ... and found no farther from that prediction than this
    #                               many of its standard deviations
    carry: str = "step"           # the prediction of a waiting point: "rigid", its first
    #                               frame's position moved by the rigid motion of its carriers
    #                               (its nearest neighbours there) since the first frame, or by
    #                               their mean shift alone where that predicts it better (the
    #                               carriers too few or too close together for their rotation
    #                               to be known), the fit's residual scatter its variance;
    #                               "step", its last position moved by the carriers' median 3-D
    #                               step frame after frame, their scatter summed.  A point is
    #                               mostly lost after it drifted: on the studio walk the rigid
    #                               prediction lands 5.1 mm from the truth (median, points seen
    #                               throughout) against 7.2 mm, and its variance does not grow
    #                               with the wait.  bench track: survival 0.764 -> 0.794, RMS
    #                               4.86 -> 4.84 mm, false after the filters 2.75 -> 2.89 %,
    #                               true ones cut 4.88 -> 4.995 %.  "step" by default: as with
    #                               retry_tracked, the body fitting from the rigid tracks on
    #                               the demo's self-calibrated rig lost the hidden left arm
    #                               (MPJPE 19.3 mm against 11.4 mm, the left hand up to 0.30 m
    #                               off in frames 0-15)
    resume_rays: bool = False     # a waiting point found in the template camera and matched
    #                               spatially into two or more other cameras is checked by the
    #                               rays' agreement (the intersection's sigma0 at most
    #                               resume_sigma0) instead of each camera's match of its first
    #                               frame's patch, which fails where the patch has turned or
    #                               changed (it passes 28 % of the spatial matches on the walk).
    #                               Studio walk (dev runs of bench track's data, with
    #                               carry="rigid"): survival 0.794 -> 0.820, RMS 4.84 -> 4.89
    #                               mm, error over predicted sigma 1.51 -> 1.54, false after
    #                               the filters 2.89 -> 2.89 %, true ones cut 5.00 -> 5.53 %
    #                               (with "step": 0.764 -> 0.801, 4.88 mm, 2.93 %, 4.74 %).
    #                               Off by default: a rays check of a template camera that
    #                               slipped onto a look-alike patch
    #                               passes (three rays meet on the wrong point), and on the
    #                               small studio the new points measured in the holes it leaves
    #                               pass their first spatial check less often (43 of 80, 57 of
    #                               75 without it; both with carry="rigid")
    resume_sigma0: float = 1.0    # ... the rays' largest a-posteriori sigma0
    own_surface: bool = True      # the template camera's patches weigh only the pixels of
    #                               the point's own surface (the first frame's depths split the
    #                               template image at occluding contours), mapped into later
    #                               frames by the anchored warp
    surface_jump: float = 8.0     # ... a depth step between neighbouring pixels above this
    #                               many footprints of a pixel (depth / focal) splits surfaces
    surface_window: float = 6.0   # ... and of its own surface only the pixels within this many
    #                               footprints of the point's depth (the surface's occlusion
    #                               window: the measured depth ramps across a contour, which
    #                               leaves the studio body one surface; with model_error, 4:
    #                               RMS 6.8 mm, 6: 4.9, 8: 4.9, 10: 4.8 mm)
    min_own_share: float = 0.4    # ... a patch with less of its own surface weighs all pixels
    chunk: int = 3000             # points per task

    def __post_init__(self):
        for name in ("radius", "retry_radius", "leader_spacing", "leader_radius", "neighbours",
                     "chunk", "min_calibration", "resume_neighbours"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"TrackingConfig.{name}: expected an integer >= 1, got {v!r}")
        if self.pause is not None and (isinstance(self.pause, bool) or not isinstance(self.pause, int)
                                       or self.pause < 0):
            raise ConfigError(f"TrackingConfig.pause: expected None or an integer >= 0, got "
                              f"{self.pause!r}")
        if self.carry not in ("rigid", "step"):
            raise ConfigError(f"TrackingConfig.carry: expected 'rigid' or 'step', got "
                              f"{self.carry!r}")
        check_fields(self, bool, ("resume_rays", "retry_tracked", "agreement_calibrated",
                                  "epipolar", "anchor", "model_error", "own_surface"))
        check_fields(self, LSMConfig, ("temporal", "check", "spatial"))
        if self.resume_neighbours > self.neighbours:
            raise ConfigError(f"TrackingConfig.resume_neighbours: expected at most neighbours "
                              f"({self.neighbours}), got {self.resume_neighbours!r}")
        if isinstance(self.leader_levels, bool) or not isinstance(self.leader_levels, int) \
                or not 0 <= self.leader_levels <= 5:
            raise ConfigError(f"TrackingConfig.leader_levels: expected an integer in 0..5, got "
                              f"{self.leader_levels!r}")
        for name, lo, hi in (("min_ncc", -1.0, 1.0), ("box_ncc", -1.0, 1.0), ("agreement", 0.0, np.inf),
                             ("surface_jump", 0.0, np.inf), ("surface_window", 0.0, np.inf),
                             ("min_own_share", 0.0, 1.0), ("retry_k", 0.0, np.inf),
                             ("resume_k", 0.0, np.inf), ("carry_acceleration", 0.0, np.inf),
                             ("resume_sigma0", 0.0, np.inf),
                             ("min_sigma_px", 0.0, np.inf),
                             ("min_image_sigma_px", 0.0, np.inf), ("max_sigma0", 0.0, np.inf)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) \
                    or not lo <= v <= hi or (not name.endswith("ncc") and v <= 0):
                raise ConfigError(f"TrackingConfig.{name}: expected a finite number in "
                                  f"({lo}, {hi}], got {v!r}")


class _Frame:
    """One frame of every camera: the grey images, their spline coefficients and pyramids, and
    the person's masks (``None`` where there is none)."""

    def __init__(self, images, levels: int, masks=None, *, cameras: int | None = None,
                 index: int | None = None):
        self.images = _grey_images(images, cameras, index)
        self.splines = [prefilter(im) for im in self.images]
        if masks is None:
            masks = [None] * len(self.images)
        if len(masks) != len(self.images):
            raise ShapeError(f"masks: expected {len(self.images)} masks per frame (one per "
                             f"camera), got {len(masks)}")
        self.masks = [None if m is None else check_array("masks", m, im.shape, dtype=bool)
                      for m, im in zip(masks, self.images, strict=True)]
        self._levels = levels
        self._pyramids: list | None = None

    def level(self, c: int, level: int) -> np.ndarray:
        if self._pyramids is None:
            import cv2

            self._pyramids = []
            for im in self.images:
                # OpenCV's pyramids take 8- and 16-bit and float images, not 32- or 64-bit
                # integers
                p = [np.ascontiguousarray(im, dtype=im.dtype if im.dtype in _PYRAMID_TYPES
                                          else np.float32)]
                for _ in range(self._levels):
                    p.append(cv2.pyrDown(p[-1]))
                self._pyramids.append(p)
        return self._pyramids[c][level]


def _grey_images(images, cameras: int | None, index: int | None) -> list[np.ndarray]:
    """The images of one frame as arrays, or a :class:`ShapeError` that names the frame and the
    camera: ``cameras`` grey images (H, W) of finite numbers, one per camera (a camera's
    recording shorter than the others', a colour image, NaN where an undistortion left no
    pixel)."""
    where = "" if index is None else f" in frame {index}"
    try:
        out = [np.asarray(im) for im in images]
    except TypeError:
        raise ShapeError(f"frames: expected a sequence of images per frame, got "
                         f"{type(images).__name__}{where}") from None
    if cameras is not None and len(out) != cameras:
        raise ShapeError(f"frames: expected {cameras} images per frame (one per camera), got "
                         f"{len(out)}{where}")
    for c, im in enumerate(out):
        if im.ndim != 2 or im.dtype.kind not in "iuf":
            raise ShapeError(f"frames: expected grey images (H, W) of numbers, got "
                             f"{im.dtype} {im.shape} from camera {c}{where} (colour: "
                             "mocaplab.images.to_grey)")
        if im.dtype.kind == "f" and not np.isfinite(im).all():  # the spline prefilter would
            # spread one NaN over the whole image, and every match in it fail
            raise ShapeError(f"frames: expected finite grey levels, got "
                             f"{np.count_nonzero(~np.isfinite(im))} NaN or infinite pixel(s) "
                             f"from camera {c}{where}")
    return out


_PYRAMID_TYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.int16),
                  np.dtype(np.float32), np.dtype(np.float64))


def _spatial_order(xy: np.ndarray, tile: float = 32.0) -> np.ndarray:
    """An order of the points that keeps neighbours together: tiles row by row, points by x."""
    key_y = np.floor(np.nan_to_num(xy[:, 1]) / tile)
    key_x = np.floor(np.nan_to_num(xy[:, 0]) / tile)
    return np.lexsort((xy[:, 0], key_x, key_y))


def _neighbour_motion(xy_from: np.ndarray, have: np.ndarray, motion: np.ndarray,
                      want: np.ndarray, k: int) -> np.ndarray:
    """Median motion (M, 2) of the ``k`` nearest points with a motion (NaN when there is none)."""
    from scipy.spatial import cKDTree

    out = np.full((int(np.count_nonzero(want)), 2), np.nan)
    if not np.any(have) or not np.any(want):
        return out
    tree = cKDTree(xy_from[have])
    kk = min(k, int(np.count_nonzero(have)))
    _, idx = tree.query(xy_from[want], k=kk)
    idx = idx.reshape(len(out), kk)
    return np.median(motion[have][idx], axis=1)


def _robust_step(steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median (M, 3) of neighbours' 3-D steps (M, K, 3), NaN ignored, and its robust variance
    (M,): the squared 1.4826 MAD of each coordinate, summed."""
    med = np.nanmedian(steps, axis=1)
    mad = np.nanmedian(np.abs(steps - med[:, None]), axis=1)
    return med, np.sum((1.4826 * mad) ** 2, axis=1)


def _rigid_motion(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, ...]:
    """Least squares rigid motions (Horn 1987; Kabsch) of M sets of K points, NaN rows left
    out: rotations (M, 3, 3), the centroids (M, 3) of ``src`` and ``dst`` it maps between
    (``dst ~ R (src - a) + b``), and the mean squared residual (M,) (NaN where fewer than 3
    points are given)."""
    ok = np.all(np.isfinite(src), axis=-1) & np.all(np.isfinite(dst), axis=-1)
    w = ok.astype(np.float64)
    n = w.sum(1)
    nn = np.maximum(n, 1.0)[:, None]
    a = np.einsum("mk,mki->mi", w, np.where(ok[..., None], src, 0.0)) / nn
    b = np.einsum("mk,mki->mi", w, np.where(ok[..., None], dst, 0.0)) / nn
    P = np.where(ok[..., None], src - a[:, None], 0.0)
    Q = np.where(ok[..., None], dst - b[:, None], 0.0)
    H = np.einsum("mki,mkj->mij", P, Q)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("mji,mkj->mik", Vt, U)))  # no reflection
    D = np.tile(np.eye(3), (len(src), 1, 1))
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = np.einsum("mji,mjk,mlk->mil", Vt, D, U)
    r = Q - np.einsum("mij,mkj->mki", R, P)
    with np.errstate(invalid="ignore", divide="ignore"):
        mse = np.where(n >= 3, np.sum(w * np.sum(r * r, axis=-1), axis=1) / nn[:, 0], np.nan)
    return R, a, b, mse


def _leaders(xy: np.ndarray, candidates: np.ndarray, spacing: int) -> np.ndarray:
    """A sparse subset of ``candidates`` (indices): the first point of every spacing^2 cell."""
    idx = np.nonzero(candidates)[0]
    if not len(idx):
        return idx
    cells = np.floor(xy[idx] / spacing).astype(np.int64)
    _, first = np.unique(cells[:, 0] * 1_000_003 + cells[:, 1], return_index=True)
    return idx[np.sort(first)]


def _fallbacks(config: LSMConfig) -> list[LSMConfig]:
    """Simpler matchers tried, in turn, on the points a temporal match failed for: the affine
    model (fewer parameters, converges where the second-order one oscillates), then a smaller
    patch (less of it across an occluding contour)."""
    out = []
    if config.model != "affine":
        out.append(replace(config, model="affine"))
    if config.patch > 9:
        out.append(replace(config, model="affine", patch=9))
    return out


def _in_image(xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N,) whether the positions ``xy`` (N, 2) lie on an image's pixels (NaN: no)."""
    return (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] <= width - 1) & \
        (xy[:, 1] <= height - 1)


def _model_error(d: np.ndarray, cov: np.ndarray, line_cov: np.ndarray | None = None
                 ) -> np.ndarray:
    """(N, 2, 2) the model error that the differences ``d`` (N, 2) of two matches of the same
    positions show beyond their covariances' sum ``cov`` (N, 2, 2): along ``u = d / |d|``,
    ``max(0, |d|^2 - u^T cov u) u u^T``.

    With ``line_cov`` (N, 2, 2), the rank-one covariances of matches constrained to lines,
    only ``d``'s component along each line counts (the constrained match cannot err across
    it).  The difference of two matches with honest covariances has ``cov`` as its
    covariance, so only what exceeds it is evidence of a model error: a noisy check, whose
    covariance is large, adds nothing.  It is never more than the ``d d^T`` of the matcher's
    round trip; between two honest matches whose sum is isotropic, ``sigma^2 I``, it adds
    ``2 exp(-1/2) sigma^2 = 1.21 sigma^2`` on average (the part of a chi-square with two
    degrees of freedom above one), the price of a model error read from one sample.
    """
    if line_cov is not None:
        v = np.where((line_cov[:, 0, 0] >= line_cov[:, 1, 1])[:, None], line_cov[:, 0, :],
                     line_cov[:, 1, :])
        v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
        d = v * np.sum(d * v, axis=1, keepdims=True)
    n2 = np.sum(d * d, axis=1)
    u = d / np.sqrt(np.maximum(n2, 1e-300))[:, None]
    excess = np.maximum(n2 - np.einsum("ni,nij,nj->n", u, cov, u), 0.0)
    return excess[:, None, None] * u[:, :, None] * u[:, None, :]


def first_surfaces(rig: Rig, xy: np.ndarray, template: int, shape: tuple[int, int],
                   jump: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """The surfaces of the template image in the first frame, from the points themselves.

    The points' depths along the template camera's axis (their unweighted
    forward intersection), at their nearest pixels and spread to the pixels
    nearer to them than 1.5 times the points' median spacing, are split at
    depth steps between 4-neighbours above ``jump`` footprints of a pixel
    (depth over focal length) into connected surfaces
    (:func:`mocaplab.surface.depth_segments`): an arm in front of the torso, or
    the torso behind a hand, is a surface of its own.

    Parameters
    ----------
    rig : Rig
    xy : ndarray, shape (C, N, 2)
        The points in the first frame of every camera (NaN where unseen).
    template : int
    shape : (H, W)
        The template image's size.
    jump : float

    Returns
    -------
    labels : ndarray of int, shape (H, W)
        A surface label per pixel, -1 where no point is near.
    depth : ndarray, shape (H, W)
        The depth of every pixel (metres along the camera's axis; NaN where no point is near).
    """
    from scipy import ndimage
    from scipy.spatial import cKDTree

    from ..surface import depth_segments

    H, W = shape
    cam = rig[template]
    X = intersect(rig, xy).xyz
    ok = np.isfinite(X[:, 0]) & np.all(np.isfinite(xy[template]), axis=1)
    z = np.full((H, W), np.nan)
    if ok.sum() < 2:
        return np.full((H, W), -1, np.int64), z
    t = xy[template, ok]
    ij = np.rint(t[:, ::-1]).astype(int)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < H) & (ij[:, 1] >= 0) & (ij[:, 1] < W)
    z[ij[inside, 0], ij[inside, 1]] = cam.world_to_camera(X[ok][inside])[:, 2]
    spacing = float(np.median(cKDTree(t).query(t, k=2)[0][:, 1]))
    dist, (ii, jj) = ndimage.distance_transform_edt(np.isnan(z), return_indices=True)
    z = np.where(dist <= max(1.5 * spacing, 1.0), z[ii, jj], np.nan)
    return depth_segments(z, jump * z / cam.fx), z


def _own_weights(labels: np.ndarray, depth: np.ndarray, own: np.ndarray, zc: np.ndarray,
                 limit: np.ndarray, centre: np.ndarray, lin: np.ndarray, half: int,
                 min_share: float) -> np.ndarray:
    """(M, P, P) 0/1 template weights: :meth:`mocaplab.surface.OwnSurface.weights` of each
    point's own surface ``own`` (M,) in ``labels`` (H, W), the first frame's, within ``limit``
    (M,) of its depth ``zc`` (M,) in ``depth`` (H, W), looked up at ``centre + lin (u, v)``
    (``centre`` (M, 2) the first-frame positions, ``lin`` (M, 2, 2) the map from the patch's
    frame to the first).  Points without a surface, or with less than ``min_share`` of their
    patch on it, weigh every pixel.
    """
    from ..surface import OwnSurface

    w = OwnSurface(labels, labels >= 0, depth, own, zc, limit).weights(centre, half,
                                                                       trimmed=False, lin=lin)
    w[(own < 0) | (w.mean(axis=(1, 2)) < min_share)] = 1.0
    return w


def _inverse_2x2(aff: np.ndarray) -> np.ndarray:
    """(M, 2, 2) the inverses of the linear parts ``a1, a2, b1, b2`` (M, 4) of affine warps
    (the identity where one is singular)."""
    a, b, c, d = aff[:, 0], aff[:, 1], aff[:, 2], aff[:, 3]
    det = a * d - b * c
    good = np.abs(det) > 1e-12
    det = np.where(good, det, 1.0)
    out = np.stack([np.stack([d, -b], 1), np.stack([-c, a], 1)], 1) / det[:, None, None]
    out[~good] = np.eye(2)
    return out


def _mahalanobis(d: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """sqrt(d^T cov^-1 d) for (M, 2) and (M, 2, 2) (inf where cov is not positive definite)."""
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det = a * c - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        q = (c * d[:, 0] ** 2 - 2 * b * d[:, 0] * d[:, 1] + a * d[:, 1] ** 2) / det
        return np.where(det > 0, np.sqrt(np.maximum(q, 0.0)), np.inf)


class _Chunk:
    """The state of one chunk of points over the sequence."""

    def __init__(self, rig: Rig, xy0: np.ndarray, template: int, n_rows: int, fps: float,
                 config: TrackingConfig):
        C, N = xy0.shape[:2]
        self.rig, self.tpl, self.cfg = rig, template, config
        self.C, self.N = C, N
        self.xyz = np.full((n_rows, N, 3), np.nan)
        self.cov = np.full((n_rows, N, 3, 3), np.nan)
        self.xy = np.full((n_rows, C, N, 2), np.nan)
        self.sigma0 = np.full((n_rows, N), np.nan)
        self.status = np.full(N, TRACKED, np.int64)
        self.alive = np.ones(N, bool)
        self.first_xy = xy0.copy()
        self.anchor_aff = np.tile([1.0, 0.0, 0.0, 1.0], (C, N, 1))
        self.first: _Frame | None = None
        self.spatial_aff = np.tile([1.0, 0.0, 0.0, 1.0], (C, N, 1))
        self.fps = fps
        # lost points waiting to be found again (see _pause and _resume)
        self.paused = np.zeros(N, bool)
        self.pause_row = np.zeros(N, np.int64)
        self.pending = np.full(N, TRACKED, np.int64)   # why it ends if it is not found again
        self.pred_xyz = np.full((N, 3), np.nan)          # where its neighbours' motion puts it
        self.pred_var = np.zeros(N)                      # ... and that prediction's variance
        self.carriers = np.full((N, config.neighbours), -1, np.int64)  # those neighbours
        self.resumed = np.zeros(N, bool)                 # found again after a pause
        self.factor = np.ones(C)  # the last step's variance factor of each camera's agreement
        self.labels: np.ndarray | None = None  # the first frame's surfaces (first_surfaces)
        self.depth: np.ndarray | None = None   # ... and depths
        self.corner = np.zeros(2)                # ... of the window of them held, in the image
        self.own = np.full(N, -1, np.int64)      # each point's surface
        self.zc = np.full(N, np.nan)             # ... and depth there

    def set_surfaces(self, window: _SurfaceWindow | None) -> None:
        """The window of the first frame's :class:`SurfaceMaps` that this chunk's points look
        their weights up in (:meth:`SurfaceMaps.window`): the template camera's patches then
        weigh their own surface's pixels only; None: all pixels."""
        if window is None:
            self.labels = self.depth = None
            return
        labels, self.depth, corner = window.load()
        self.corner = np.asarray(corner, np.float64)
        self.labels = labels
        H, W = labels.shape
        t = self.first_xy[self.tpl] - self.corner
        ok = np.all(np.isfinite(t), axis=1)
        ij = np.where(ok[:, None], np.rint(t[:, ::-1]), -1).astype(np.int64)
        inside = ok & (ij[:, 0] >= 0) & (ij[:, 0] < H) & (ij[:, 1] >= 0) & (ij[:, 1] < W)
        self.own[:] = -1
        self.zc[:] = np.nan
        self.own[inside] = labels[ij[inside, 0], ij[inside, 1]]
        self.zc[inside] = self.depth[ij[inside, 0], ij[inside, 1]]

    def weights(self, idx: np.ndarray, half: int, *, anchored: bool = False):
        """Own-surface template weights (len(idx), P, P) of the template camera's patches of
        points ``idx`` (None without surfaces): in the first frame (``anchored``) or in a frame
        the anchored warp maps the first frame's patch into."""
        if self.labels is None:
            return None
        lin = np.tile(np.eye(2), (len(idx), 1, 1)) if anchored else \
            _inverse_2x2(self.anchor_aff[self.tpl, idx])
        limit = self.cfg.surface_window * self.zc[idx] / self.rig[self.tpl].fx
        return _own_weights(self.labels, self.depth, self.own[idx], self.zc[idx], limit,
                            self.first_xy[self.tpl, idx] - self.corner, lin, half,
                            self.cfg.min_own_share)

    def floor(self, cov: np.ndarray, sigma: float | None = None) -> np.ndarray:
        s = self.cfg.min_sigma_px if sigma is None else sigma
        return cov + s * s * np.eye(2)

    # -- the first row: the given image points, checked by spatial LSM -----------------------
    def start(self, frame: _Frame, xy0: np.ndarray) -> None:
        self.first = frame
        obs = xy0.copy()
        cov = np.zeros((self.C, self.N, 2, 2))
        # a point starts where the template camera and at least one other see it: a
        # position given (not NaN) within the camera's image; else NOT_STARTED
        given = np.stack([np.all(np.isfinite(xy0[c]), axis=1)
                          & np.all((xy0[c] >= -0.5)
                                   & (xy0[c] <= [self.rig[c].width - 0.5,
                                                 self.rig[c].height - 0.5]), axis=1)
                          for c in range(self.C)])
        ok_all = given[self.tpl] & np.delete(given, self.tpl, axis=0).any(axis=0)
        for s in range(self.C):
            if s == self.tpl:
                continue
            sel = ok_all & given[s]
            r = self._spatial(frame, s, xy0[self.tpl], xy0[s], sel,
                              round_trip=self.cfg.model_error)
            good = r[2]
            obs[s, ~good] = np.nan
            cov[s, good] = r[1][good]
        self._intersect(0, obs, cov, ok_all)
        self.status[self.alive & ~ok_all] = NOT_STARTED
        self.alive &= ok_all & np.isfinite(self.xyz[0, :, 0])

    def _spatial(self, frame: _Frame, s: int, txy: np.ndarray, start: np.ndarray,
                 sel: np.ndarray, *, round_trip: bool = False):
        """Spatial LSM of the template camera's points ``txy`` into camera ``s`` (rows ``sel``),
        retried with the simpler models of :func:`_fallbacks` where it fails; ``round_trip``:
        every model matched back, its miss in the covariance (see :func:`mocaplab.lsm.match`)."""
        cfg = self.cfg
        xy = np.full((self.N, 2), np.nan)
        cov = np.full((self.N, 2, 2), np.nan)
        good = np.zeros(self.N, bool)
        todo = np.nonzero(sel)[0]
        if not len(todo):
            return xy, cov, good
        lines = np.full((self.N, 3), np.nan)
        if cfg.epipolar:
            lines[todo] = epipolar_tangents(self.rig[self.tpl], self.rig[s], txy[todo],
                                            start[todo])
        for model in [cfg.spatial, *_fallbacks(cfg.spatial)]:
            if not len(todo):
                break
            if round_trip:
                model = replace(model, round_trip=True)
            r = match(frame.splines[self.tpl], frame.splines[s], txy[todo], start[todo],
                      affine=self.spatial_aff[s, todo], weights=self.weights(todo, model.patch // 2),
                      epipolar=lines[todo] if cfg.epipolar else None,
                      template_mask=frame.masks[self.tpl], config=model, prefiltered=True)
            g = r.success & (r.ncc >= cfg.min_ncc)
            k = todo[g]
            xy[k], cov[k], good[k] = r.xy[g], r.cov_xy[g], True
            self.spatial_aff[s, k] = r.params[g][:, [1, 2, 4, 5]]
            todo = todo[~g]
        return xy, cov, good

    def _intersect(self, row: int, obs: np.ndarray, cov: np.ndarray, sel: np.ndarray) -> None:
        idx = np.nonzero(sel)[0]
        if not len(idx):
            return
        res = intersect(self.rig, obs[:, idx],
                        cov=self.floor(cov[:, idx], self.cfg.min_image_sigma_px))
        ok = res.success & (np.isnan(res.sigma0) | (res.sigma0 <= self.cfg.max_sigma0))
        bad_res = res.success & ~ok
        j = idx[ok]
        self.xyz[row, j] = res.xyz[ok]
        self.cov[row, j] = res.cov[ok]
        self.sigma0[row, j] = res.sigma0[ok]
        self.xy[row][:, j] = obs[:, j]
        self.status[idx[bad_res]] = RESIDUAL
        self.status[idx[~res.success & ~bad_res]] = SPATIAL

    def _variance_factor(self, dist: np.ndarray) -> float:
        """How much the sigmas of a comparison understate its spread, from the distances
        themselves: the median Mahalanobis distance of two honest 2-D positions is the chi
        median with two degrees of freedom, sqrt(2 ln 2) = 1.1774; no less than one, and
        one when the comparison is not calibrated (``agreement_calibrated``) or has fewer
        than ``min_calibration`` points."""
        dist = dist[np.isfinite(dist)]
        if not self.cfg.agreement_calibrated or len(dist) < self.cfg.min_calibration:
            return 1.0
        return max(1.0, float(np.median(dist)) / 1.1774)

    # -- one step ---------------------------------------------------------------------------
    def _predict(self, row: int, c: int, prev_xy: np.ndarray) -> np.ndarray:
        """Prediction (N, 2) of every live point in camera ``c`` at ``row`` (NaN: none)."""
        pred = np.full((self.N, 2), np.nan)
        if row >= 2:
            x1, x2 = self.xy[row - 1, c], self.xy[row - 2, c]
            pred = 2 * x1 - x2
            miss = ~np.all(np.isfinite(pred), axis=1)
            if np.any(miss):
                X = 2 * self.xyz[row - 1, miss] - self.xyz[row - 2, miss]
                pred[miss] = self.rig[c].project(X)
        return pred

    def _temporal(self, row: int, prev: _Frame, cur: _Frame, c: int, prev_xy, start, sel):
        """Temporal LSM in camera ``c`` into frame ``row`` starting at ``start``.

        From the previous frame first (then, where that fails, with simpler models);
        in the template camera then, against drift, from the first frame with the warp
        found last time (the other cameras' positions come from the spatial matches): the
        anchored match replaces the frame-to-frame one where it converges and agrees
        with it within their sigmas (on the studio walk this halves the drift after
        five frames; an unchecked anchored match, or one re-anchored where it fails,
        drifts more).
        """
        cfg = self.cfg
        xy = np.full((self.N, 2), np.nan)
        cov = np.full((self.N, 2, 2), np.nan)
        ok = np.zeros(self.N, bool)
        todo = np.nonzero(sel)[0]
        lead = c == self.tpl
        first_model = cfg.temporal if lead else cfg.check
        for model in [first_model, *_fallbacks(first_model)]:
            if not len(todo):
                break
            r = match(prev.splines[c], cur.splines[c], prev_xy[todo], start[todo],
                      template_mask=prev.masks[c], config=model, prefiltered=True,
                      weights=self.weights(todo, model.patch // 2) if lead else None)
            g = r.success & (r.ncc >= cfg.min_ncc)
            k = todo[g]
            xy[k], cov[k], ok[k] = r.xy[g], r.cov_xy[g], True
            todo = todo[~g]
        j = np.nonzero(ok)[0]
        if cfg.anchor and lead and row > 1 and len(j):
            a = match(self.first.splines[c], cur.splines[c], self.first_xy[c, j], xy[j],
                      affine=self.anchor_aff[c, j], template_mask=self.first.masks[c],
                      config=cfg.temporal, prefiltered=True,
                      weights=self.weights(j, cfg.temporal.patch // 2, anchored=True))
            d = a.xy - xy[j]
            agree = a.success & (a.ncc >= cfg.min_ncc) & (
                _mahalanobis(d, self.floor(a.cov_xy) + self.floor(cov[j])) <= cfg.agreement)
            k = j[agree]
            extra = _model_error(d[agree], a.cov_xy[agree] + cov[k]) if cfg.model_error else 0.0
            xy[k], cov[k] = a.xy[agree], a.cov_xy[agree] + extra
            self.anchor_aff[c, k] = a.params[agree][:, [1, 2, 4, 5]]
        return xy, cov, ok

    def _find(self, prev: _Frame, cur: _Frame, c: int, prev_xy, pred, sel, radius: int):
        """Box search around ``pred``; (N, 2) best positions and (N,) bool found."""
        xy = np.full((self.N, 2), np.nan)
        idx = np.nonzero(sel & np.all(np.isfinite(pred), axis=1))[0]
        if not len(idx):
            return xy, np.zeros(self.N, bool)
        b = ncc_search(prev.images[c], cur.images[c], prev_xy[idx], pred[idx], radius=radius,
                       patch=self.cfg.temporal.patch, min_contrast=self.cfg.temporal.min_contrast)
        g = b.score >= self.cfg.box_ncc
        xy[idx[g]] = b.xy[g]
        found = np.zeros(self.N, bool)
        found[idx[g]] = True
        return xy, found

    def _find_leaders(self, prev: _Frame, cur: _Frame, c: int, prev_xy, idx, guess):
        """Coarse-to-fine box search for the leaders ``idx`` from ``guess`` (M, 2)."""
        cfg = self.cfg
        L = cfg.leader_levels
        f = 2.0 ** L
        xy = guess.copy()
        if L > 0:
            b = ncc_search(prev.level(c, L), cur.level(c, L), prev_xy[idx] / f, guess / f,
                           radius=cfg.leader_radius, patch=cfg.temporal.patch,
                           min_contrast=cfg.temporal.min_contrast)
            ok = b.score >= cfg.box_ncc
            xy = np.where(ok[:, None], b.xy * f, np.nan)
            radius = int(f)
        else:
            radius = cfg.leader_radius
        b = ncc_search(prev.images[c], cur.images[c], prev_xy[idx], xy, radius=radius,
                       patch=cfg.temporal.patch, min_contrast=cfg.temporal.min_contrast)
        return np.where((b.score >= cfg.box_ncc)[:, None], b.xy, np.nan)

    def _previous_xy(self, row: int, c: int, sel: np.ndarray) -> np.ndarray:
        """The points' positions (N, 2) in camera ``c`` at ``row - 1``; those of ``sel`` not
        measured there in that frame: where their 3-D position projects."""
        prev_xy = self.xy[row - 1, c].copy()
        lost = sel & ~np.all(np.isfinite(prev_xy), axis=1)
        if np.any(lost):
            prev_xy[lost] = self.rig[c].project(self.xyz[row - 1, lost])
        return prev_xy

    def _measure(self, row: int, prev: _Frame, cur: _Frame, live: np.ndarray,
                 starts: np.ndarray | None = None):
        """Temporal matches (steps 1-3) of the points ``live`` in every camera.

        From the prediction and its box search; with ``starts`` (C, N, 2), the
        retry's start in every camera, the temporal LSM starts there instead
        (NaN: the camera is not matched).  Returns positions, covariances and
        success (C, N, ...), per camera whether the box search found a candidate,
        and whether the point left the image (C, N): not matched, and its last
        position, its prediction or its candidate within half a patch of the
        border or beyond it.
        """
        C, N = self.C, self.N
        t_xy = np.full((C, N, 2), np.nan)
        t_cov = np.full((C, N, 2, 2), np.nan)
        t_ok = np.zeros((C, N), bool)
        found_any = np.zeros((C, N), bool)
        left = np.zeros((C, N), bool)
        for c in range(C):
            prev_xy = self._previous_xy(row, c, live)
            H, W = cur.images[c].shape
            inside = live & _in_image(prev_xy, W, H)
            if starts is not None:
                start = starts[c]
                found = inside & np.all(np.isfinite(start), axis=1)
            else:
                start, found, pred = self._search(row, prev, cur, c, prev_xy, inside)
            found_any[c] = found
            t_xy[c], t_cov[c], t_ok[c] = self._temporal(row, prev, cur, c, prev_xy, start,
                                                       found)
            if starts is None:  # lost within half a patch of the border or beyond it
                m = self.cfg.temporal.patch // 2
                edge = np.zeros(N, bool)
                for xy in (prev_xy, start, pred):
                    edge |= np.all(np.isfinite(xy), axis=1) & \
                        ~_in_image(xy - m, W - 2 * m, H - 2 * m)
                left[c] = live & ~t_ok[c] & edge
        return t_xy, t_cov, t_ok, found_any, left

    def _search(self, row: int, prev: _Frame, cur: _Frame, c: int, prev_xy, inside):
        """Steps 1-2 in camera ``c``: the prediction, its box search, and the one retry of
        the box with a larger box around the motion of the neighbours found.  Returns the
        start and whether one was found (N, ...), and the prediction (N, 2)."""
        cfg, N = self.cfg, self.N
        pred = self._predict(row, c, prev_xy)
        no_pred = inside & ~np.all(np.isfinite(pred), axis=1)
        if np.any(no_pred):
            pred[no_pred] = self._from_neighbours(prev, cur, c, prev_xy, pred, inside, no_pred)
        start, found = self._find(prev, cur, c, prev_xy, pred, inside, cfg.radius)
        again = inside & ~found
        if np.any(again):
            motion = start - prev_xy
            nb = _neighbour_motion(prev_xy, found, motion, again, cfg.neighbours)
            guess = np.full((N, 2), np.nan)
            guess[again] = prev_xy[again] + np.where(np.isfinite(nb), nb,
                                                     (pred - prev_xy)[again])
            s2, f2 = self._find(prev, cur, c, prev_xy, guess, again, cfg.retry_radius)
            start[f2], found[f2] = s2[f2], True
        return start, found, pred

    def _agree(self, cur: _Frame, t_xy, t_cov, t_ok, *, calibrate: bool):
        """Steps 4-5: spatial LSM into every other camera and its agreement with that
        camera's temporal match.  Returns the observations and covariances (C, N, ...) for
        the intersection, the number of views kept and whether some camera disagreed.
        ``calibrate``: the agreement's variance factors are estimated from these points
        (else the last ones are used: a retry's few hard points would loosen them)."""
        cfg, C, N, tpl = self.cfg, self.C, self.N, self.tpl
        obs = np.full((C, N, 2), np.nan)
        cov = np.zeros((C, N, 2, 2))
        obs[tpl], cov[tpl] = t_xy[tpl], t_cov[tpl]
        n_views = t_ok[tpl].astype(int)
        disagree = np.zeros(N, bool)
        for s in range(C):
            if s == tpl:
                continue
            sel = t_ok[tpl] & t_ok[s]
            sp_xy, sp_cov, sp_ok = self._spatial(cur, s, t_xy[tpl], t_xy[s], sel)
            dist = _mahalanobis(t_xy[s] - sp_xy, self.floor(t_cov[s]) + self.floor(sp_cov))
            if calibrate:
                # the factor of the points never lost: those found again are the harder
                # ones (near contours), and would loosen the test for all
                self.factor[s] = self._variance_factor(dist[sp_ok & ~self.resumed])
            agree = sp_ok & (dist <= cfg.agreement * self.factor[s])
            disagree |= sp_ok & ~agree
            obs[s, agree], cov[s, agree] = sp_xy[agree], sp_cov[agree]
            if cfg.model_error:
                cov[s, agree] += _model_error(t_xy[s, agree] - sp_xy[agree],
                                              t_cov[s, agree] + sp_cov[agree],
                                              sp_cov[agree] if cfg.epipolar else None)
            n_views += agree
        return obs, cov, n_views, disagree

    def _retry_starts(self, row: int, obs: np.ndarray, go: np.ndarray, again: np.ndarray
                      ) -> np.ndarray:
        """Where the points ``again`` are retried in every camera (C, N, 2): their last
        position moved by the median motion of their ``neighbours`` nearest points that
        this frame has tracked, in that camera.

        On the studio walk this lands 0.3-0.7 px from the truth (median) for the points the
        first pass loses, against 1-4 px for their box search and 1.5-7 px for their
        constant-velocity prediction: the neighbours' motion measured in this frame knows
        the limb's acceleration, the point's own history does not."""
        starts = np.full((self.C, self.N, 2), np.nan)
        for c in range(self.C):
            prev_xy = self._previous_xy(row, c, again)
            motion = obs[c] - prev_xy
            have = go & np.all(np.isfinite(motion), axis=1)
            if np.count_nonzero(have) < self.cfg.resume_neighbours:
                continue
            nb = _neighbour_motion(prev_xy, have, motion, again, self.cfg.neighbours)
            starts[c, again] = prev_xy[again] + nb
        return starts

    def _gate_retried(self, row: int, back: np.ndarray, go: np.ndarray) -> None:
        """Keep the retried points ``back`` whose 3-D position lies where the 3-D step of
        their nearest neighbours tracked by the first pass (``go``) puts them: within
        ``retry_k`` standard deviations of the steps' robust scatter and its own covariances
        (as the gate of a point found again, :meth:`_resume`)."""
        from scipy.spatial import cKDTree

        cfg = self.cfg
        idx = np.nonzero(back & np.isfinite(self.xyz[row, :, 0]))[0]
        carry = np.nonzero(go & np.isfinite(self.xyz[row, :, 0])
                           & np.isfinite(self.xyz[row - 1, :, 0]))[0]
        if not len(idx):
            return
        k = min(cfg.neighbours, len(carry))
        off = idx
        if k >= cfg.resume_neighbours:
            _, nb = cKDTree(self.xyz[row - 1, carry]).query(self.xyz[row - 1, idx], k=k)
            nb = carry[nb.reshape(len(idx), k)]
            med, spread2 = _robust_step(self.xyz[row, nb] - self.xyz[row - 1, nb])
            dev = np.linalg.norm(self.xyz[row, idx] - self.xyz[row - 1, idx] - med, axis=1)
            sig = np.sqrt(spread2 + np.trace(self.cov[row, idx], axis1=-2, axis2=-1)
                          + np.trace(self.cov[row - 1, idx], axis1=-2, axis2=-1))
            off = idx[dev > cfg.retry_k * sig]
        self.xyz[row, off] = np.nan
        self.cov[row, off] = np.nan
        self.sigma0[row, off] = np.nan
        self.xy[row][:, off] = np.nan

    def step(self, row: int, prev: _Frame, cur: _Frame) -> None:
        cfg, N, tpl = self.cfg, self.N, self.tpl
        live = self.alive & ~self.paused
        if not live.any():
            self._resume(row, cur)
            return
        warps = (self.anchor_aff.copy(), self.spatial_aff.copy()) if cfg.retry_tracked else None
        t_xy, t_cov, t_ok, found_any, left = self._measure(row, prev, cur, live)
        obs, cov, n_views, disagree = self._agree(cur, t_xy, t_cov, t_ok, calibrate=True)
        go = live & t_ok[tpl] & (n_views >= 2)
        # left the image: the template camera's, or every other camera's that it failed in
        others = np.delete(np.arange(self.C), tpl)
        gone = left[tpl] | (t_ok[tpl] & (n_views < 2) & np.all(left[others] | t_ok[others], 0)
                            & np.any(left[others], 0))
        reason = np.where(gone, OUTSIDE,
                          np.where(~found_any[tpl], NO_CORRELATION,
                                   np.where(~t_ok[tpl], TEMPORAL,
                                            np.where(disagree, DISAGREE, SPATIAL))))
        again = live & ~t_ok[tpl] if cfg.retry_tracked else np.zeros(N, bool)
        if np.any(again):
            # the one retry of a point that failed: from where this frame's tracked
            # neighbours' motion puts it, with the warps it came into this frame with
            self.anchor_aff[:, again], self.spatial_aff[:, again] = (warps[0][:, again],
                                                                     warps[1][:, again])
            starts = self._retry_starts(row, obs, go, again)
            r_xy, r_cov, r_ok, _, _ = self._measure(row, prev, cur, again, starts)
            r_obs, r_cov_obs, r_views, _ = self._agree(cur, r_xy, r_cov, r_ok,
                                                       calibrate=False)
            # stricter than the first pass: every camera matched must agree
            back = again & r_ok[tpl] & (r_views >= 2) & (r_views >= r_ok.sum(0))
            obs[:, back], cov[:, back] = r_obs[:, back], r_cov_obs[:, back]
        else:
            back = again
        self._intersect(row, obs, cov, go | back)
        if np.any(back):
            self._gate_retried(row, back, go)
        ended = live & ~np.isfinite(self.xyz[row, :, 0])
        fresh = ended & (self.status == TRACKED)
        self.status[fresh] = reason[fresh]
        if cfg.pause is None or cfg.pause > 0:
            self._pause(row, ended)
            self._resume(row, cur)
        else:
            self.alive &= ~ended

    # -- lost points: paused, carried by their neighbours, found again from the first frame --
    def _pause(self, row: int, lost: np.ndarray) -> None:
        """Points ``lost`` at ``row`` wait to be found again, carried by their nearest
        neighbours tracked into ``row`` (``carriers``; nearest in the first frame with
        ``carry="rigid"``, else in the last): their position is predicted by the carriers'
        rigid motion since the first frame, or by their median 3-D step frame after frame
        (:meth:`_resume`)."""
        from scipy.spatial import cKDTree

        idx = np.nonzero(lost)[0]
        if not len(idx):
            return
        ref = 0 if self.cfg.carry == "rigid" else row - 1  # where the nearest are chosen
        carry = np.nonzero(np.isfinite(self.xyz[row - 1, :, 0]) & np.isfinite(self.xyz[row, :, 0])
                           & np.isfinite(self.xyz[ref, :, 0]))[0]
        k = min(self.cfg.neighbours, len(carry))
        if k < self.cfg.resume_neighbours:
            self.alive[idx] = False
            return
        _, nb = cKDTree(self.xyz[ref, carry]).query(self.xyz[ref, idx], k=k)
        self.carriers[idx] = -1
        self.carriers[idx, :k] = carry[nb.reshape(len(idx), k)]
        self.pred_xyz[idx] = self.xyz[row - 1, idx]
        self.pred_var[idx] = np.trace(self.cov[row - 1, idx], axis1=-2, axis2=-1)
        self.pending[idx] = self.status[idx]
        self.status[idx] = TRACKED
        self.paused[idx] = True
        self.pause_row[idx] = row

    def _carrier_steps(self, row: int, idx: np.ndarray) -> np.ndarray:
        """The 3-D steps (M, K, 3) into ``row`` of the carriers of the paused points ``idx``.

        NaN where a carrier has none.  A carrier whose step changed faster than a body
        accelerates (``carry_acceleration``) was taken by another surface, such as a leg
        that passes in front of it, and moves with that one now: it carries no more, then
        or later.  On the 50 fps studio walk three such carriers took five points of a
        shank 0.55 m along with the other leg, where they were found again (RMS of all
        kept positions 8.8 mm with them, 6.0 mm without).
        """
        nb = self.carriers[idx]
        have = nb >= 0
        nbc = np.where(have, nb, 0)
        step = np.where(have[..., None], self.xyz[row, nbc] - self.xyz[row - 1, nbc], np.nan)
        if row >= 2:
            before = self.xyz[row - 1, nbc] - self.xyz[row - 2, nbc]
            with np.errstate(invalid="ignore"):
                jerk = have & (np.linalg.norm(step - before, axis=-1) * self.fps**2
                               > self.cfg.carry_acceleration)
            self.carriers[idx] = np.where(jerk, -1, nb)
            step[jerk] = np.nan
        return step

    def _rigid_prediction(self, row: int, idx: np.ndarray, step: np.ndarray,
                          carried: np.ndarray) -> None:
        """``carry="rigid"``: where the paused points ``idx`` are at ``row``, and its variance.

        The rigid motion (:func:`_rigid_motion`) that takes the carriers from the
        first frame to ``row`` moves the point's first position; carriers more than
        three times the median residual off the fit are left out of a second fit.  Its
        variance (the trace of the prediction's covariance) is the point's own in the
        first frame plus the residual scatter (corrected for the six parameters fitted,
        no less than the carriers' own variances) times ``1 + 1/n + L^2 / S``: the
        fit's error at the carriers' centroid, and its rotation's (the scatter over
        ``S``, the carriers' summed squared distances from their centroid) levered out
        to the point ``L`` from it.  The carriers' mean shift alone predicts it too,
        with its own residual scatter times ``1 + 1/n``; the one with the smaller
        variance is taken (the shift where a whole region is lost and its carriers sit
        on one side of it: on a moving plane whose centre is hidden, the rigid
        prediction alone finds 79 % of the points again in the first frame they are
        seen, with the choice 100 %, the step prediction 90 %).  Points with fewer
        than ``resume_neighbours`` carriers left are no longer ``carried`` (updated in
        place).
        """
        nb = self.carriers[idx]
        have = (nb >= 0) & np.isfinite(step[..., 0])
        nbc = np.where(have, nb, 0)
        src = np.where(have[..., None], self.xyz[0, nbc], np.nan)
        dst = np.where(have[..., None], self.xyz[row, nbc], np.nan)
        R, a, b, mse = _rigid_motion(src, dst)
        r = np.linalg.norm(dst - (np.einsum("mij,mkj->mki", R, src - a[:, None]) + b[:, None]),
                           axis=-1)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # rows without carriers
            out = r > 3.0 * np.nanmedian(r, axis=1, keepdims=True)
            own = np.where(have, np.trace(self.cov[row, nbc], axis1=-2, axis2=-1)
                           + np.trace(self.cov[0, nbc], axis1=-2, axis2=-1), np.nan)
            floor = np.nanmedian(own, axis=1)
        keep = have & ~out
        refit = out.any(1) & (keep.sum(1) >= 3)
        if refit.any():
            R[refit], a[refit], b[refit], mse[refit] = _rigid_motion(
                np.where(keep[refit, :, None], src[refit], np.nan), dst[refit])
            have[refit] = keep[refit]
        n = have.sum(1).astype(np.float64)
        X0 = self.xyz[0, idx]
        # the rigid motion's prediction and its variance: the residual scatter, the fit's
        # error at the centroid and its rotation's error levered out to the point
        P = np.where(have[..., None], src - a[:, None], 0.0)
        spread = np.maximum(np.sum(P * P, axis=(1, 2)), 1e-300)
        lever = np.sum((X0 - a) ** 2, axis=1)
        pred_r = np.einsum("mij,mj->mi", R, X0 - a) + b
        var_r = np.fmax(mse * n / np.maximum(n - 2.0, 1.0), floor) * \
            (1.0 + 1.0 / np.maximum(n, 1.0) + lever / spread)
        # ... and the translation's alone, for carriers too few or too close together for
        # their rotation to be known better than it matters
        shift = np.where(have[..., None], dst - src, np.nan)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean_shift = np.nanmean(shift, axis=1)
            mse_t = np.nanmean(np.sum((shift - mean_shift[:, None]) ** 2, axis=-1), axis=1)
        pred_t = X0 + mean_shift
        var_t = np.fmax(mse_t * n / np.maximum(n - 1.0, 1.0), floor) * (1.0 + 1.0 / np.maximum(n, 1.0))
        rigid = ~(var_t < var_r)
        pred = np.where(rigid[:, None], pred_r, pred_t)
        var = np.trace(self.cov[0, idx], axis1=-2, axis2=-1) + np.where(rigid, var_r, var_t)
        carried &= (n >= self.cfg.resume_neighbours) & np.isfinite(pred[:, 0]) & np.isfinite(var)
        self.pred_xyz[idx] = np.where(carried[:, None], pred, np.nan)
        self.pred_var[idx] = np.where(carried, var, 0.0)

    def _resume(self, row: int, cur: _Frame) -> None:
        """Look for the paused points in ``row`` where their carriers' step puts them.

        In the template camera the point's first-frame patch is matched (with the warp
        last found for it, as the anchored match) from the prediction's projection; into
        the other cameras spatially from there.  A point is found again when both
        converge within ``radius`` pixels of the prediction's projections, at least one
        other camera agrees, and the intersection passes its sigma0 test; the track then
        goes on from ``row`` (the frames it waited are NaN).  A point waits while
        ``resume_neighbours`` of its carriers are tracked (and ``pause`` frames at most).
        """
        cfg, tpl = self.cfg, self.tpl
        idx = np.nonzero(self.paused)[0]
        if not len(idx):
            return
        step = self._carrier_steps(row, idx)
        carried = np.sum(np.isfinite(step[..., 0]), axis=1) >= cfg.resume_neighbours
        if cfg.carry == "rigid":
            self._rigid_prediction(row, idx, step, carried)
        else:
            med = np.full((len(idx), 3), np.nan)
            spread2 = np.zeros(len(idx))
            if carried.any():
                # the carriers' steps scatter about their median as the patch bends and
                # turns: their robust spread, summed over the frames carried, is the
                # prediction's variance
                med[carried], spread2[carried] = _robust_step(step[carried])
            self.pred_xyz[idx] += med
            self.pred_var[idx] += spread2
        pred = self.pred_xyz[idx]
        ok = carried.copy()
        obs = np.full((self.C, self.N, 2), np.nan)
        cov = np.zeros((self.C, self.N, 2, 2))
        guess = np.full((self.C, len(idx), 2), np.nan)
        for c in range(self.C):
            H, W = cur.images[c].shape
            g = np.full((len(idx), 2), np.nan)
            g[ok] = self.rig[c].project(pred[ok])
            inside = np.all(np.isfinite(g), axis=1) & (g[:, 0] >= 0) & (g[:, 1] >= 0) & \
                (g[:, 0] <= W - 1) & (g[:, 1] <= H - 1)
            guess[c] = np.where(inside[:, None], g, np.nan)
        ok &= np.all(np.isfinite(guess[tpl]), axis=1)
        j = np.nonzero(ok)[0]
        if len(j):
            a = match(self.first.splines[tpl], cur.splines[tpl], self.first_xy[tpl, idx[j]],
                      guess[tpl, j], affine=self.anchor_aff[tpl, idx[j]],
                      template_mask=self.first.masks[tpl], config=cfg.temporal, prefiltered=True,
                      weights=self.weights(idx[j], cfg.temporal.patch // 2, anchored=True))
            near = np.linalg.norm(a.xy - guess[tpl, j], axis=1) <= cfg.radius
            g = a.success & (a.ncc >= cfg.min_ncc) & near
            ok[j[~g]] = False
            obs[tpl, idx[j[g]]] = a.xy[g]
            cov[tpl, idx[j[g]]] = a.cov_xy[g]
            aff_new = a.params[g][:, [1, 2, 4, 5]]
            found_tpl = idx[j[g]]
        # every other camera: the spatial match from the template camera's position
        spatial = {}
        for s in range(self.C):
            if s == tpl or not ok.any():
                continue
            sel = np.zeros(self.N, bool)
            sel[idx[ok]] = True
            start = np.full((self.N, 2), np.nan)
            start[idx] = guess[s]
            sel &= np.all(np.isfinite(start), axis=1)
            sp_xy, sp_cov, sp_ok = self._spatial(cur, s, obs[tpl], start, sel)
            with np.errstate(invalid="ignore"):
                sp_ok &= np.linalg.norm(sp_xy - start, axis=1) <= cfg.radius
            spatial[s] = sp_xy, sp_cov, sp_ok
        # checked by the rays' agreement where three or more cameras see it (resume_rays),
        # else, as a tracked point is, against each camera's own match from its first frame
        n_spatial = sum((r[2].astype(int) for r in spatial.values()), np.zeros(self.N, int))
        by_rays = (n_spatial >= 2) if cfg.resume_rays else np.zeros(self.N, bool)
        n_views = ok.astype(int)
        for s, (sp_xy, sp_cov, sp_ok) in spatial.items():
            keep = sp_ok & by_rays
            k = np.nonzero(sp_ok & ~by_rays)[0]
            if len(k):
                t = match(self.first.splines[s], cur.splines[s], self.first_xy[s, k], sp_xy[k],
                          template_mask=self.first.masks[s], config=cfg.check, prefiltered=True)
                dist = _mahalanobis(t.xy - sp_xy[k], self.floor(t.cov_xy) + self.floor(sp_cov[k]))
                with np.errstate(invalid="ignore"):
                    good = t.success & (t.ncc >= cfg.min_ncc) & \
                        (dist <= cfg.agreement * self.factor[s])
                keep[k[good]] = True
            obs[s, keep], cov[s, keep] = sp_xy[keep], sp_cov[keep]
            n_views += keep[idx]
        go = np.zeros(self.N, bool)
        go[idx[ok & (n_views >= 2)]] = True
        if go.any():
            status = self.status.copy()  # a failed attempt does not end the point
            self._intersect(row, obs, cov, go)
            self.status[:] = status
            # found where the carriers put it, within the prediction's spread and its own
            # sigma; checked by the rays: where they meet within their sigmas
            g = np.nonzero(go & np.isfinite(self.xyz[row, :, 0]))[0]
            dev = np.linalg.norm(self.xyz[row, g] - self.pred_xyz[g], axis=1)
            sig = np.sqrt(self.pred_var[g] + np.trace(self.cov[row, g], axis1=-2, axis2=-1))
            with np.errstate(invalid="ignore"):
                off = g[(dev > cfg.resume_k * sig)
                        | (by_rays[g] & ~(self.sigma0[row, g] <= cfg.resume_sigma0))]
            self.xyz[row, off] = np.nan
            self.cov[row, off] = np.nan
            self.sigma0[row, off] = np.nan
            self.xy[row][:, off] = np.nan
        back = go & np.isfinite(self.xyz[row, :, 0])
        if len(j) and back.any():
            keep = np.isin(found_tpl, np.nonzero(back)[0])
            self.anchor_aff[tpl, found_tpl[keep]] = aff_new[keep]
        self.paused[back] = False
        self.resumed |= back
        # those whose wait is over, or whose carriers are gone, end where they were lost
        waited = (np.zeros(len(idx), bool) if cfg.pause is None
                  else row - self.pause_row[idx] + 1 >= cfg.pause)
        over = idx[self.paused[idx] & (~carried | waited)]
        self.status[over] = self.pending[over]
        self.paused[over] = False
        self.alive[over] = False

    def _from_neighbours(self, prev: _Frame, cur: _Frame, c: int, prev_xy, pred, inside,
                         want) -> np.ndarray:
        """Predictions for the points ``want`` without history: leaders first, then their motion."""
        cfg = self.cfg
        have = inside & np.all(np.isfinite(pred), axis=1)
        motion = pred - prev_xy
        nb = _neighbour_motion(prev_xy, have, motion, want, cfg.neighbours)
        base = np.where(np.isfinite(nb), nb, 0.0)
        lead = _leaders(prev_xy, want, cfg.leader_spacing)
        guess = prev_xy[lead] + base[np.searchsorted(np.nonzero(want)[0], lead)]
        found = self._find_leaders(prev, cur, c, prev_xy, lead, guess)
        ok = np.all(np.isfinite(found), axis=1)
        lead_motion = np.full((self.N, 2), np.nan)
        lead_motion[lead[ok]] = found[ok] - prev_xy[lead[ok]]
        has = np.zeros(self.N, bool)
        has[lead[ok]] = True
        if np.any(have):  # the points with history also tell the neighbours' motion
            lead_motion[have] = motion[have]
            has |= have
        nb2 = _neighbour_motion(prev_xy, has, lead_motion, want, cfg.neighbours)
        out = prev_xy[want] + nb2
        return out

    def result(self, frames: np.ndarray, cameras: tuple) -> Trajectories:
        waiting = self.paused  # still waiting at the last frame: they ended where they were lost
        self.status[waiting] = self.pending[waiting]
        return Trajectories(self.xyz, self.cov, self.xy, self.sigma0, self.status,
                            np.asarray(frames), self.fps, self.tpl, cameras)


class SurfaceMaps:
    """The template image's surfaces and depths in one frame (:func:`first_surfaces`), held
    in memory or stored in a dataset.

    A chunk of points looks its own-surface weights up in a window of them
    (:meth:`window`): from maps in memory the task carries that window's
    pixels; from stored maps (:meth:`store`) only where they are and the
    window's corners, and the worker reads them, so that a cluster's task
    carries paths and points, not images.

    Parameters
    ----------
    labels : ndarray of int, shape (H, W)
        A surface label per pixel, -1 where no point is near.
    depth : ndarray, shape (H, W)
        Metres along the template camera's axis, NaN where no point is near.
    """

    def __init__(self, labels: np.ndarray, depth: np.ndarray, *, stored: tuple | None = None):
        labels, depth = np.asarray(labels), np.asarray(depth, np.float64)
        if labels.ndim != 2 or depth.shape != labels.shape:
            raise ShapeError(f"SurfaceMaps: expected labels and depth of one (H, W) shape, got "
                             f"{labels.shape} and {depth.shape}")
        self.labels, self.depth = labels, depth
        self.shape = labels.shape
        self._stored = stored  # (dataset, relpath) where store() saved them

    @classmethod
    def measure(cls, rig: Rig, xy: np.ndarray, template: int, shape: tuple[int, int],
                jump: float = 8.0) -> SurfaceMaps:
        """:func:`first_surfaces` of the points ``xy`` (C, M, 2)."""
        return cls(*first_surfaces(rig, xy, template, shape, jump))

    def store(self, dataset, relpath: str) -> SurfaceMaps:
        """These maps saved to ``<relpath>.npz`` in ``dataset`` (a folder
        :class:`~mocaplab.dataset.Dataset`): the windows of the returned maps
        pickle as the dataset's path, ``relpath`` and their corners."""
        dataset.save_arrays(relpath, {"labels": self.labels, "depth": self.depth})
        return SurfaceMaps(self.labels, self.depth, stored=(dataset, relpath))

    def window(self, xy: np.ndarray, config: TrackingConfig) -> _SurfaceWindow | None:
        """The part of the maps that points at first-frame positions ``xy`` (M, 2) look
        their weights up in: their bounding box and three patch sides around it (a patch's
        pixels are looked up through the inverse of its anchored warp, whose scale the
        matcher keeps within ``1 / LSMConfig.min_scale = 2``, so they lie within
        2 sqrt(2) half sides of its centre).  None when no point is in the image."""
        ok = np.all(np.isfinite(xy), axis=1)
        if not ok.any():
            return None
        H, W = self.shape
        m = 3 * max(config.temporal.patch, config.spatial.patch, config.check.patch)
        lo = np.maximum(np.floor(xy[ok].min(axis=0)).astype(int) - m, 0)
        hi = np.minimum(np.ceil(xy[ok].max(axis=0)).astype(int) + m + 1, (W, H))
        box = (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
        if self._stored is not None:
            return _SurfaceWindow(box, stored=self._stored)
        x0, y0, x1, y1 = box
        return _SurfaceWindow(box, labels=self.labels[y0:y1, x0:x1].copy(),
                              depth=self.depth[y0:y1, x0:x1].copy())


class _SurfaceWindow:
    """A window ``(x0, y0, x1, y1)`` of :class:`SurfaceMaps`: its pixels, or the dataset and
    path of the stored maps they are read from where the task runs (:meth:`load`)."""

    def __init__(self, box: tuple, *, labels=None, depth=None, stored: tuple | None = None):
        self.box, self.labels, self.depth, self.stored = box, labels, depth, stored

    def load(self) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
        """``(labels, depth, (x0, y0))`` for :meth:`_Chunk.set_surfaces`."""
        x0, y0, x1, y1 = self.box
        if self.labels is None:
            dataset, relpath = self.stored
            maps = dataset.load_arrays(relpath)  # a DatasetError names the file
            if "labels" not in maps or "depth" not in maps:
                raise DatasetError(f"{relpath}.npz: expected the tracking's surface maps "
                                   f"(labels, depth), got {sorted(maps)}")
            self.labels = maps["labels"][y0:y1, x0:x1].copy()
            self.depth = maps["depth"][y0:y1, x0:x1].copy()
        return self.labels, self.depth, (x0, y0)

    def __getstate__(self):
        state = dict(self.__dict__)
        if state["stored"] is not None:  # the worker reads them
            state["labels"] = state["depth"] = None
        return state


def _getter(source):
    """``source(k)`` or ``source[k]``; ``None`` for every frame when there is no source."""
    if source is None:
        return lambda k: None
    return source if callable(source) else source.__getitem__


def _track_chunk(frames, rig: Rig, xy0: np.ndarray, template: int, rows: np.ndarray,
                 fps: float, config: TrackingConfig, progress: Any = None,
                 masks=None, surfaces: _SurfaceWindow | None = None) -> Trajectories:
    """Track one chunk of points over the frames ``rows`` (a task of :func:`track`)."""
    get, get_mask = _getter(frames), _getter(masks)
    levels = config.leader_levels
    ch = _Chunk(rig, xy0, template, len(rows), fps, config)
    ch.set_surfaces(surfaces)
    C = len(rig)
    first = _Frame(get(int(rows[0])), levels, get_mask(int(rows[0])), cameras=C, index=int(rows[0]))
    ch.start(first, xy0)
    prev = first
    for k in range(1, len(rows)):
        cur = _Frame(get(int(rows[k])), levels, get_mask(int(rows[k])), cameras=C,
                     index=int(rows[k]))
        ch.step(k, prev, cur)
        prev = cur
        if progress is not None:
            progress.update(1)
        if not ch.alive.any():
            if progress is not None:
                progress.update(len(rows) - 1 - k)
            break
    return ch.result(rows, tuple(rig.names))


def _chunk_names(xy: np.ndarray, chunks: list, rows: np.ndarray, template: int, fps: float,
                 config: TrackingConfig, surfaces, masked: bool) -> list[str]:
    """The chunks' names in a checkpoint: digests of what their trajectories depend on
    within one run (see :func:`track`'s ``checkpoint``)."""
    run = hashlib.sha256()
    run.update(np.ascontiguousarray(rows, np.int64).tobytes())
    run.update(repr((template, fps, asdict(config), masked)).encode())
    if surfaces is not None:
        for a in (surfaces.labels, surfaces.depth):
            run.update(np.ascontiguousarray(a).tobytes())
    names = []
    for idx in chunks:
        h = run.copy()
        h.update(np.ascontiguousarray(xy[:, idx], np.float64).tobytes())
        names.append(f"chunk-{int(rows[0]):06d}-{h.hexdigest()[:24]}")
    return names


def track(frames, rig: Rig, xy, *, template: int, start: int = 0, stop: int | None = None,
          fps: float = 25.0, config: TrackingConfig = TrackingConfig(), masks=None,
          surface=None, executor=None, progress: bool = False,
          checkpoint=None) -> Trajectories:
    """Track N surface points through the frames ``start .. stop - 1``.

    Parameters
    ----------
    frames : callable or sequence
        ``frames(k)`` (or ``frames[k]``) gives frame ``k`` of every camera: a
        sequence of C grey images (each camera may have its own size), e.g. a
        (T, C, H, W) array.  With a process executor it must be picklable.
    rig : Rig
        The C cameras, in the images' coordinates (the field rig for interlaced video).
    xy : array_like, shape (C, N, 2)
        The points in frame ``start`` of every camera (NaN where unseen), e.g.
        ``Cloud.xy`` of the surface measured in that frame.
    template : int
        The camera the points were defined in (``Cloud``'s template): it
        leads the spatial matching.
    start, stop : int
        The frames tracked (``stop`` is required for a callable ``frames``).
    fps : float
        Frames per second (the time between the processed images).
    config : TrackingConfig
    masks : callable or sequence, optional
        ``masks(k)`` (or ``masks[k]``) gives the person's masks in frame ``k``:
        C bool images of the images' sizes (``None`` for a camera without
        one), e.g. :meth:`mocaplab.dataset.Dataset.foreground_mask`.  Every
        match then weighs its template pixels on the person only, so a patch
        that straddles the silhouette follows the person and not the
        background behind it.
    surface : array_like, shape (C, M, 2), or SurfaceMaps, optional
        With ``config.own_surface``: the points of frame ``start`` whose
        depths describe the template image's surfaces there
        (:func:`first_surfaces`); by default ``xy`` itself.  Points tracked
        apart from the surface they lie on (key points, new points among live
        tracks) are given that surface's points, so that their patches weigh
        the same pixels.  Or the maps themselves, measured from such points
        (:meth:`SurfaceMaps.measure`), e.g. stored in the dataset
        (:meth:`SurfaceMaps.store`) so that a task carries where they are and
        not their pixels.
    executor : concurrent.futures.Executor, optional
        Runs the chunks (e.g. a ``ProcessPoolExecutor`` or a Dask
        ``Client``); serial without one.  Results do not depend on it.
    progress : bool
        A progress bar over the frames of every chunk.
    checkpoint : object, optional
        Where finished chunks are kept, so that a run stopped mid-way resumes
        from them: ``checkpoint.load(name)`` gives a chunk's trajectories
        saved before (or None) and ``checkpoint.save(name, trajectories)``
        keeps one as soon as it is taken.  ``name`` is a digest of what the
        chunk's result depends on here (its points, frames, template, rate,
        config, surface maps, whether there are masks); the frames, rig and
        masks themselves are the store's to tell apart, e.g. by a key of the
        whole run (as ``run_tracking`` does).  Results do not depend on it.

    Returns
    -------
    Trajectories
        In the order of the input points; ``frames`` is ``start .. stop - 1``.

    Raises
    ------
    ShapeError
        ``xy`` not of shape (C, N, 2) for the rig's C cameras; a frame (any of them, when
        it is read) not C grey images (H, W).
    ConfigError
        A bad frame range or template; a rig of one camera.
    """
    if not isinstance(config, TrackingConfig):
        raise ConfigError(f"config: expected a TrackingConfig, got {config!r}")
    C = len(rig)
    if C < 2:
        raise ConfigError(f"rig: expected at least 2 cameras (a point is intersected from the "
                          f"template camera and another), got {C}")
    xy = check_array("xy", xy, (C, "N", 2))
    if isinstance(template, bool) or not isinstance(template, int | np.integer) \
            or not 0 <= template < C:
        raise ConfigError(f"template: expected a camera index in 0..{C - 1}, got {template!r}")
    for name, v in (("start", start), ("stop", stop)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | np.integer)):
            raise ConfigError(f"{name}: expected a frame number (an integer), got {v!r}")
    if stop is None:
        if callable(frames):
            raise ConfigError("stop: required when frames is a callable")
        stop = len(frames)
    if not 0 <= start < stop or (not callable(frames) and stop > len(frames)):
        raise ConfigError("start, stop: expected 0 <= start < stop"
                          + ("" if callable(frames) else f" <= {len(frames)} (the frames given)")
                          + f", got {start}, {stop}")
    if isinstance(fps, bool) or not isinstance(fps, int | float | np.number) \
            or not np.isfinite(fps) or fps <= 0:
        raise ConfigError(f"fps: expected a positive number, got {fps!r}")
    probe = _grey_images(frames(start) if callable(frames) else frames[start], C, start)
    spread = float(np.ptp(np.asarray(probe[template], dtype=np.float64)))
    if not spread >= 10 * config.temporal.min_contrast:
        raise ConfigError(
            f"frames: the template camera's image of frame {start} spans {spread:.3g} grey "
            f"levels, too few for patches of {config.temporal.min_contrast:g} grey levels' "
            "contrast (TrackingConfig.temporal.min_contrast): give images in grey levels "
            "(0..255 for 8 bits; float images in 0..1 times 255)")
    rows = np.arange(start, stop)
    N = xy.shape[1]
    surfaces = None
    if config.own_surface:
        shape = np.shape(probe[template])
        if isinstance(surface, SurfaceMaps):
            if surface.shape != shape:
                raise ShapeError(f"surface: expected maps of the template image's size {shape}, "
                                 f"got {surface.shape}")
            surfaces = surface
        else:
            src = xy if surface is None else check_array("surface", surface, (C, "M", 2))
            surfaces = SurfaceMaps.measure(rig, src, int(template), shape, config.surface_jump)
    windows = (lambda idx: None) if surfaces is None else \
        (lambda idx: surfaces.window(xy[template, idx], config))
    order = _spatial_order(xy[template])
    chunks = [order[i:i + config.chunk] for i in range(0, N, config.chunk)] or [order]
    if len(chunks) > 1 and len(chunks[-1]) < config.min_calibration:
        # a last chunk too small to estimate its agreement's variance factors goes with the one
        # before it
        chunks[-2:] = [np.concatenate(chunks[-2:])]
    total = len(chunks) * (len(rows) - 1)
    bar = progress_bar(total=total, desc="tracking", disable=not progress)
    parts: list[Trajectories | None] = [None] * len(chunks)
    names = [None] * len(chunks)
    if checkpoint is not None:
        names = _chunk_names(xy, chunks, rows, int(template), float(fps), config, surfaces,
                             masks is not None)
        for i, (idx, name) in enumerate(zip(chunks, names, strict=True)):
            kept = checkpoint.load(name)
            if kept is not None and kept.xyz.shape[:2] == (len(rows), len(idx)):
                parts[i] = kept
                bar.update(len(rows) - 1)
    todo = [i for i, part in enumerate(parts) if part is None]
    futures = []
    try:
        if executor is None:
            for i in todo:
                parts[i] = _track_chunk(frames, rig, xy[:, chunks[i]], int(template), rows,
                                        float(fps), config, bar, masks, windows(chunks[i]))
                if checkpoint is not None:
                    checkpoint.save(names[i], parts[i])
        else:
            futures = [executor.submit(_track_chunk, frames, rig, xy[:, chunks[i]],
                                       int(template), rows, float(fps), config, None, masks,
                                       windows(chunks[i]))
                       for i in todo]
            for i, f in zip(todo, futures, strict=True):  # in order: taken and kept one by one
                parts[i] = f.result()
                if checkpoint is not None:
                    checkpoint.save(names[i], parts[i])
                bar.update(len(rows) - 1)
    except BaseException:   # a chunk failed or the run was interrupted: nothing left behind
        abandon(futures)    # but the chunks kept in the checkpoint
        raise
    finally:
        bar.close()
    out = Trajectories.concatenate(parts)
    inverse = np.empty(N, np.int64)
    inverse[np.concatenate(chunks)] = np.arange(N)
    return out.take(inverse)
