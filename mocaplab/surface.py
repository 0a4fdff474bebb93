"""Dense multi-image surface measurement from a few seed points (the paper, section 2.2).

One image, the template (the centre camera of the paper's three), is matched
into the others, the search images, by least squares matching
(:mod:`mocaplab.lsm`; Gruen 1985, D'Apuzzo 1998).  :func:`measure` is the
method as a list of steps, each a function of this module:

1. seeds: a few points matched in every image, clicked (:func:`refine_seeds`,
   :class:`mocaplab.widgets.SeedPicker`) or found (:func:`auto_seeds`);
2. the Voronoi regions of the seeds in the template image
   (:func:`voronoi_regions`);
3. region growing from the seeds into each search image independently
   (:func:`grow`): every new grid point starts from a matched neighbour's
   position and affine parameters, inside its seed's region; a point that
   fails is tried again with a bigger patch, and holes left at the end are
   closed from every direction around them, across region borders.  The
   growth runs as a wavefront over all regions at once, so the matcher works
   on large batches;
4. the matches merged by template position into triplets (pairs are kept and
   counted by ``Cloud.n_views``), optionally checked by matching back;
5. an occlusion pass: points whose patch reaches another surface, the
   background or its own surface far from its depth are matched again with
   per-pixel weights on only their own surface's pixels near their depth
   (from a window shifted onto that surface where the centred one fails),
   their covariance widened by a model-error term;
6. acceptance by statistics (:func:`_statistical_tests`): each match's
   distance from its epipolar line, and the agreement of the cameras in the
   weighted forward intersection (:func:`mocaplab.geometry.intersect`),
   chi-square tests against the matcher's covariances;
7. a consistency filter: a point must lie on the surface its grid
   neighbours describe, within a disparity step;
8. the :class:`Cloud`, with the count of matches each test removed.

Every threshold is in image terms or a significance, so a scene and rig
twice as large give the same cloud, twice as large.

Convention: images and cameras are those of the processed images (a field
of an interlaced frame, with ``Rig.field``); ``xy`` arrays are (C, N, 2) with
NaN where a camera has no match.  The template camera is
:func:`mocaplab.camera.default_template` unless one is named.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import cv2
import numba
import numpy as np
from scipy import ndimage

from .camera import Camera, Rig, default_template
from .errors import ConfigError, DatasetError, ShapeError, check_array
from .geometry import Intersection, epipolar_tangents, intersect
from .images import ncc as patch_ncc
from .lsm import LSMConfig, LSMResult, match, prefilter
from .progress import progress_bar

__all__ = [
    "Cloud",
    "Growth",
    "GrowthState",
    "OwnSurface",
    "SeedRefinement",
    "Seeds",
    "SurfaceConfig",
    "auto_seeds",
    "depth_segments",
    "farthest_points",
    "grow",
    "half_size_config",
    "measure",
    "refine_seeds",
    "search_cameras",
    "voronoi_regions",
]


@dataclass(frozen=True)
class SurfaceConfig:
    grid: int = 1                # spacing of the matching grid in the template image, pixels
    # the matcher's own defaults (second-order patches: on a curved body an affine patch is
    # biased, see mocaplab.lsm) but one way: the surface's own tests (the cameras' consistency,
    # the model-error rematch near contours below) keep its 3-D sigmas honest, and the round
    # trip's failures stop the growth (default studio coverage 0.911 -> 0.877, RMS 2.42 ->
    # 2.44 mm, outliers 1.20 -> 1.24 %; photo studio coverage 0.774 -> 0.672, RMS 3.67 ->
    # 2.62 mm, outliers 2.96 -> 0.90 %)
    lsm: LSMConfig = field(default_factory=lambda: LSMConfig(round_trip=False))
    retry_patch: int = 19        # adaptive step: a failed point is tried with this patch
    min_ncc: float = 0.85        # a match is good when its NCC and precision pass
    max_std_px: float = 0.3      # largest accepted shift standard deviation (the matcher's
    #                              honest one, residual correlation included)
    epipolar: bool = True        # constrain matches to the epipolar lines (needs a rig)
    significance: float = 1e-5   # false-rejection rate of each chi-square acceptance test of
    #                              a match against its own covariance (epipolar, consistency):
    #                              small, as the covariances are still optimistic at contours
    #                              (1e-3 with max_jump_px=0.25 on the default studio: RMS
    #                              2.35 mm and 1 % outliers, but coverage 0.85)
    max_residual_px: float = 1.0  # seeds: reject larger image residuals of their intersection
    min_image_sigma_px: float = 0.02  # floor under every image point's standard deviation in
    #                                   the weighted intersection: the calibration's precision
    #                                   across epipolar lines, where the constrained matcher
    #                                   estimates none (and the template point's own)
    mask_patches: bool = True    # match only the masked (person) part of each template patch
    #                              (per-pixel weights from the foreground mask during growth;
    #                              with the defaults below, photo studio coverage 0.733 ->
    #                              0.774, RMS 4.27 -> 3.67 mm; default studio RMS 2.66 ->
    #                              2.42 mm at coverage 0.911)
    patch_mask_erosion: int = 0  # with mask_patches: pixels trimmed off the mask's border for
    #                              the patches (a background-subtraction mask runs wide)
    back_check_px: float | None = None  # match back from each search image: reject points
    #                                     that do not return within this many pixels
    occlusion_pass: bool = True  # rematch points whose patch crosses a depth discontinuity or
    #                              the silhouette, with only their own surface's pixels
    occlusion_jump_px: float = 8.0  # depth step between neighbouring grid points that splits two
    #                                 surfaces, in footprints of a grid step (depth * grid / focal)
    occlusion_window_px: float | None = 6.0  # there, a patch weighs only the pixels whose
    #                                 measured depth is within this many footprints of a grid
    #                                 step (depth * grid / focal) of its centre's, besides being
    #                                 on its surface (per-point weights in the matcher), and
    #                                 where that fails the whole surface; None: the whole
    #                                 surface only (default studio, with model_error and
    #                                 without mask_patches: RMS 2.81 -> 2.66 mm at 10, 2.28 mm
    #                                 at 6 with max_model_std_px=1.2)
    occlusion_min_ncc: float = 0.5  # NCC accepted there (over fewer, often plainer pixels)
    occlusion_patch: int | None = None  # patch side there (None: lsm.patch; 9 on the default
    #                                     studio: RMS 2.4 mm, outliers 1.1 %, coverage 0.899)
    shifted_windows: bool = True  # there, a point whose rematch fails is tried once more from
    #                               a window shifted onto its own surface
    occlusion_trim_px: int = 0   # also leave out this many pixels along the measured surface's
    #                              border there, where a surface curving away from the camera
    #                              is seen at grazing angles (1: on the default studio RMS
    #                              2.8 -> 2.5 mm, outliers 1.8 -> 1.2 %, coverage 0.91 -> 0.905,
    #                              but 3.3 % fewer points: see the surface benchmark)
    model_error: bool = True     # there, add the model-error term of _model_error to the
    #                              covariance of each rematch whose patch reached another
    #                              surface or none: near contours the matcher's covariance
    #                              explains the noise, not the bias (with these defaults, 3-D
    #                              sigma ratio near contours / all / interior: default studio
    #                              1.37 / 1.24 / 0.72, photo studio 1.28 / 1.14 / 0.80; before
    #                              the term and these changes 3.15 / 2.60 / 1.23)
    max_model_std_px: float | None = 1.2  # with model_error: a rematch whose shift sigma, model
    #                                       error included, is above this loses the camera
    #                                       (default studio RMS 2.78 -> 2.42 mm, outliers 1.76
    #                                       -> 1.20 %, coverage 0.917 -> 0.911); None: no test
    max_jump_px: float | None = 0.5  # reject points whose depth along the template ray is
    #                                   this far from the median of their 5x5 grid neighbours,
    #                                   as a disparity: pixels in the search images (0.5 px is
    #                                   1 cm at the default studio's 3.5 m); None: no test
    n_seeds: int = 20            # automatic seeds
    # with more than three cameras: the template camera is matched against these cameras,
    # or by default against the n_search whose viewing directions are nearest its own
    search_cameras: tuple | None = None
    n_search: int = 2
    # (near, far) metres from the template camera, for the seed search; None: where the
    # template rays project inside the search images (from the rig)
    depth_range: tuple | None = None
    seed_min_ncc: float = 0.9
    max_waves: int = 10000

    def __post_init__(self):
        for name in ("grid", "retry_patch", "n_seeds", "n_search", "max_waves",
                     "patch_mask_erosion", "occlusion_trim_px"):
            v = getattr(self, name)
            low = 0 if name in ("patch_mask_erosion", "occlusion_trim_px") else 1
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < low:
                raise ConfigError(f"config.{name}: expected an integer >= {low}, got {v!r}")
        for name in ("min_ncc", "occlusion_min_ncc", "seed_min_ncc"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not -1.0 <= v <= 1.0:
                raise ConfigError(f"config.{name}: expected a correlation in [-1, 1], got {v!r}")
        for name in ("max_std_px", "max_residual_px", "min_image_sigma_px", "occlusion_jump_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) \
                    or v < 0:
                raise ConfigError(f"config.{name}: expected a finite number >= 0, got {v!r}")
        if not 0.0 < self.significance < 1.0:
            raise ConfigError(f"config.significance: expected a probability in (0, 1), got "
                              f"{self.significance!r}")
        if self.max_model_std_px is not None and not self.max_model_std_px > 0:
            raise ConfigError(f"config.max_model_std_px: expected a positive number of pixels "
                              f"or None, got {self.max_model_std_px!r}")
        if self.occlusion_window_px is not None and not self.occlusion_window_px > 0:
            raise ConfigError(f"config.occlusion_window_px: expected a positive number of "
                              f"footprints or None, got {self.occlusion_window_px!r}")
        if self.max_jump_px is not None and not self.max_jump_px > 0:
            raise ConfigError(f"config.max_jump_px: expected a positive number of pixels or "
                              f"None, got {self.max_jump_px!r}")
        if self.depth_range is not None:
            ok = len(self.depth_range) == 2 and all(np.isfinite(self.depth_range))
            if not ok or not 0 < self.depth_range[0] < self.depth_range[1]:
                raise ConfigError(f"config.depth_range: expected (near, far) in metres with "
                                  f"0 < near < far, or None, got {self.depth_range!r}")


def half_size_config(**changes) -> SurfaceConfig:
    """Matching settings for half-size images (fields about 384 pixels wide, the small studio).

    The body spans half as many pixels there, so 9-pixel second-order
    patches (retried at 15), a depth tolerance of half a pixel of disparity
    (2 cm at the small studio's 3.5 m), whole patches (no mask weights)
    and no occlusion pass:
    nearly every patch reaches a silhouette, and the pass, made for
    full-size fields, would leave too few pixels in them.  ``changes``
    override any field.
    """
    base = SurfaceConfig(lsm=LSMConfig(patch=9, round_trip=False), retry_patch=15,
                         max_jump_px=0.5, occlusion_pass=False, mask_patches=False)
    return replace(base, **changes)


def _template_index(template, n_cameras: int) -> int:
    """The template camera's index: ``template``, or :func:`default_template` when None."""
    if template is None:
        return default_template(n_cameras)
    if isinstance(template, bool) or not isinstance(template, int | np.integer) \
            or not 0 <= template < n_cameras:
        raise ConfigError(f"template: expected a camera index among 0..{n_cameras - 1}, "
                          f"got {template!r}")
    return int(template)


def _check_images(images, n_cameras: int | str = "C") -> np.ndarray:
    """The C images as one array (C, H, W) of their own dtype."""
    return check_array("images", images, (n_cameras, "H", "W"), dtype=None)


@dataclass(frozen=True)
class Seeds:
    """Seed points of the surface measurement, in every camera (the paper, section 2.2).

    Attributes
    ----------
    xy : ndarray, shape (C, K, 2)
        The K seeds' image positions in every camera, pixels: the template
        camera's row holds the template positions, every other row their
        matches (NaN in cameras that were not searched or did not match).
    template : int
        The template camera (default :func:`mocaplab.camera.default_template`).

    Examples
    --------
    >>> s = Seeds(np.array([[[10.0, 5.0]], [[12.0, 5.0]], [[14.0, 5.5]]]))
    >>> len(s), s.template, s.template_xy.tolist()
    (1, 1, [[12.0, 5.0]])
    >>> Seeds.empty(3).xy.shape
    (3, 0, 2)
    """

    xy: np.ndarray
    template: int | None = None

    def __post_init__(self):
        xy = check_array("xy", self.xy, ("C", "K", 2))
        template = _template_index(self.template, len(xy))
        if not np.isfinite(xy[template]).all():
            raise ShapeError(f"xy: expected finite template positions (row {template}), got NaN "
                             "or infinite values")
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "template", template)

    @classmethod
    def empty(cls, n_cameras: int, template: int | None = None) -> Seeds:
        """No seeds, in ``n_cameras`` cameras."""
        return cls(np.zeros((n_cameras, 0, 2)), template)

    def __len__(self) -> int:
        return self.xy.shape[1]

    @property
    def n_cameras(self) -> int:
        return len(self.xy)

    @property
    def template_xy(self) -> np.ndarray:
        """The template positions, shape (K, 2)."""
        return self.xy[self.template]

    def take(self, index) -> Seeds:
        """The seeds picked by ``index`` (a boolean mask or indices over K)."""
        return Seeds(self.xy[:, index], self.template)


class SeedRefinement(NamedTuple):
    """Result of :func:`refine_seeds`."""

    seeds: Seeds         # refined positions, NaN where a search camera did not match well
    good: np.ndarray     # bool (K,): matched well in every search camera


_CLOUD_FIELDS = ("xyz", "xy", "cov", "residual", "ncc", "grey", "n_views", "sigma0")


@dataclass(frozen=True)
class Cloud:
    """A measured surface.

    Attributes
    ----------
    xyz : ndarray, shape (N, 3)
        3-D points, world coordinates (metres).
    xy : ndarray, shape (C, N, 2)
        Image coordinates in every camera (NaN where unmatched).
    cov : ndarray, shape (N, 3, 3)
        Covariance of each point (metres squared), propagated from the
        matcher's precision of every image point by the weighted forward
        intersection (:attr:`std` is its diagonal's square root).
    residual : ndarray, shape (N,)
        Largest image residual of the intersection, pixels.
    ncc : ndarray, shape (N,)
        Smallest normalised cross-correlation over the point's matches.
    grey : ndarray, shape (N,)
        Grey value of the template image at the point.
    n_views : ndarray of int, shape (N,)
        3 for a triplet, 2 for a pair (with three cameras).
    sigma0 : ndarray, shape (N,)
        The intersection's standard deviation of unit weight: about 1 where
        the image precisions explain the rays' disagreement, larger where a
        match is worse than its matcher reported.
    rejected : dict of str to int
        How many matches (a template grid point in one search image) each
        acceptance test removed, in the order they ran: the growth's
        ("unreached": no matched neighbour to start from; "matcher": no
        convergence; "ncc"; "precision": the shift sigma above
        ``max_std_px``), then "back_check", "occlusion" (rematches at contours
        that failed), "epipolar" and "consistency" (the tests against the
        matches' covariances, see :func:`measure`) and "depth_jump".  Not
        part of :meth:`to_arrays` (empty after :meth:`from_arrays`).
    """

    xyz: np.ndarray
    xy: np.ndarray
    cov: np.ndarray
    residual: np.ndarray
    ncc: np.ndarray
    grey: np.ndarray
    n_views: np.ndarray
    sigma0: np.ndarray
    rejected: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def std(self) -> np.ndarray:
        """Standard deviations of the coordinates, shape (N, 3), metres."""
        return np.sqrt(np.diagonal(self.cov, axis1=-2, axis2=-1))

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in _CLOUD_FIELDS}

    @classmethod
    def from_arrays(cls, d) -> Cloud:
        missing = [k for k in _CLOUD_FIELDS if k not in d]
        if missing:
            raise DatasetError(f"cloud: missing arrays {missing} (written by another version?)")
        return cls(**{k: np.asarray(d[k]) for k in _CLOUD_FIELDS})


# -- step 1: seeds ----------------------------------------------------------------------------
def search_cameras(rig: Rig | None, template: int, *, config: SurfaceConfig = SurfaceConfig(),
                   n_cameras: int | None = None) -> list[int]:
    """The cameras the template camera is matched against, in camera order.

    ``config.search_cameras`` when given; otherwise the ``config.n_search``
    cameras with the smallest angle between their viewing direction and the
    template camera's (every other camera when there is no rig, or no more
    than ``n_search`` of them).
    """
    if rig is None and n_cameras is None:
        raise ConfigError("n_cameras: expected the number of cameras when there is no rig")
    C = len(rig) if rig is not None else n_cameras
    others = [c for c in range(C) if c != template]
    if config.search_cameras is not None:
        chosen = sorted(set(int(c) for c in config.search_cameras))
        if not chosen or any(c not in others for c in chosen):
            raise ConfigError(f"config.search_cameras: expected camera indices other than the "
                              f"template {template} among 0..{C - 1}, got {config.search_cameras}")
        return chosen
    if config.n_search < 1:
        raise ConfigError(f"config.n_search: expected at least 1 search camera, got {config.n_search}")
    if rig is None or len(others) <= config.n_search:
        return others
    axis = np.array([cam.R[2] for cam in rig])  # viewing directions (camera z in the world)
    angle = np.arccos(np.clip(axis[others] @ axis[template], -1.0, 1.0))
    return sorted(others[k] for k in np.argsort(angle, kind="stable")[:config.n_search])


# why a grid point is not matched in a search image: the test its last try failed
_UNREACHED, _MATCHER, _NCC, _PRECISION = 0, 1, 2, 3
_GROWTH_REASONS = {_UNREACHED: "unreached", _MATCHER: "matcher", _NCC: "ncc",
                   _PRECISION: "precision"}


def _verdict(r, cfg: SurfaceConfig) -> np.ndarray:
    """The first test each match (N,) fails: 0 none (a good match), else ``_MATCHER`` (no
    convergence, divergence, ... see :data:`mocaplab.lsm.REASONS`), ``_NCC`` (below
    ``cfg.min_ncc``) or ``_PRECISION`` (a shift standard deviation above ``cfg.max_std_px``)."""
    with np.errstate(invalid="ignore"):
        return np.select([~r.success, ~(r.ncc >= cfg.min_ncc),
                          ~(np.max(r.std_xy, axis=1) <= cfg.max_std_px)],
                         [_MATCHER, _NCC, _PRECISION], 0).astype(np.int8)


def _good(r, cfg: SurfaceConfig) -> np.ndarray:
    return _verdict(r, cfg) == 0


def refine_seeds(images, rig: Rig | None, approx, *, template: int | None = None,
                 config: SurfaceConfig = SurfaceConfig()) -> SeedRefinement:
    """Refine approximate seed positions (clicked or detected) by LSM (section 2.2's seeds).

    Parameters
    ----------
    images : array_like, shape (C, H, W)
        The C images (a sequence of equal-sized images will do).
    rig : Rig or None
        Cameras for the epipolar constraint (``config.epipolar``); None matches freely.
    approx : array_like, shape (C, K, 2)
        Approximate positions in every camera; the template camera's row is
        kept as it is, the search cameras' rows are the matching's start.
    template : int, optional
        The template camera (default :func:`mocaplab.camera.default_template`).

    Returns
    -------
    SeedRefinement
        ``seeds``: the refined positions, NaN for cameras that are not search
        cameras (:func:`search_cameras`) and where a match is not good;
        ``good`` (K,): the seeds matched well in every search camera.
    """
    images = _check_images(images)
    C = len(images)
    tpl = _template_index(template, C)
    approx = check_array("approx", approx, (C, "K", 2))
    t = approx[tpl]
    out = np.full_like(approx, np.nan)
    out[tpl] = t
    good = np.ones(len(t), bool)
    T = prefilter(images[tpl])
    for c in search_cameras(rig, tpl, config=config, n_cameras=C):
        lines = (epipolar_tangents(rig[tpl], rig[c], t, approx[c])
                 if config.epipolar and rig is not None else None)
        r = match(T, prefilter(images[c]), t, approx[c], epipolar=lines, prefiltered=True,
                  config=config.lsm)
        ok = _good(r, config) & (r.ncc >= config.seed_min_ncc)
        out[c] = np.where(ok[:, None], r.xy, np.nan)
        good &= ok
    return SeedRefinement(Seeds(out, tpl), good)


def auto_seeds(images, rig: Rig, mask=None, *, template: int | None = None,
               config: SurfaceConfig = SurfaceConfig(), rng=0) -> Seeds:
    """About ``n_seeds`` seeds spread over the masked template image, found without clicks.

    The paper clicks about twenty approximations by hand; here corners
    (Shi-Tomasi) of the template are searched along their epipolar curves in
    each search image (NCC over ``config.depth_range``), refined by
    constrained LSM (:func:`refine_seeds`), kept when every match is good and
    the rays intersect, and thinned by farthest-point sampling.

    Parameters
    ----------
    images : array_like, shape (C, H, W)
    rig : Rig
        C cameras in the images' coordinates.
    mask : array_like of bool, shape (H, W), optional
        Where to look in the template image.
    template : int, optional
        The template camera (default :func:`mocaplab.camera.default_template`).
    rng : int or numpy.random.Generator
        For the first point of the farthest-point sampling.

    Returns
    -------
    Seeds
    """
    images = _check_images(images, len(rig))
    C, H, W = images.shape
    tpl = _template_index(template, C)
    if mask is not None:
        mask = check_array("mask", mask, (H, W), dtype=bool)
    t = _corners(images[tpl], mask, config)
    if not len(t):
        return Seeds.empty(C, tpl)
    approx = np.full((C, len(t), 2), np.nan)
    approx[tpl] = t
    for c in search_cameras(rig, tpl, config=config):
        approx[c] = _best_along_epipolar(images[tpl], images[c], rig[tpl], rig[c], t, config)
    seeds, good = refine_seeds(images, rig, approx, template=tpl, config=config)
    if not good.any():
        return Seeds.empty(C, tpl)
    seeds = seeds.take(good)
    res = intersect(rig, seeds.xy)
    seeds = seeds.take(res.success & (np.nanmax(res.residual_norm, axis=0) < config.max_residual_px))
    return seeds.take(farthest_points(seeds.template_xy, config.n_seeds, rng))


def _corners(image: np.ndarray, mask, config: SurfaceConfig) -> np.ndarray:
    """Shi-Tomasi corners (M, 2) of the (masked) image, away from its border."""
    half = config.lsm.patch // 2
    m8 = None if mask is None else mask.astype(np.uint8) * 255
    corners = cv2.goodFeaturesToTrack(image.astype(np.uint8), maxCorners=40 * config.n_seeds,
                                      qualityLevel=0.01, minDistance=max(4, half),
                                      mask=m8, blockSize=7)
    if corners is None:
        return np.zeros((0, 2))
    t = corners.reshape(-1, 2).astype(np.float64)
    H, W = image.shape
    inside = ((t[:, 0] > 3 * half) & (t[:, 0] < W - 3 * half) & (t[:, 1] > 3 * half)
              & (t[:, 1] < H - 3 * half))
    return t[inside]


def _best_along_epipolar(template: np.ndarray, search: np.ndarray, cam_t: Camera,
                         cam_s: Camera, xy: np.ndarray, config: SurfaceConfig) -> np.ndarray:
    """For each template point (M, 2), the best-correlating search position (M, 2) on its
    epipolar curve over the depth range (NaN where none is inside the image)."""
    half = config.lsm.patch // 2
    H, W = template.shape
    xn = cam_t.pixel_to_normalized(xy)
    d = np.concatenate([xn, np.ones((len(xy), 1))], 1) @ cam_t.R
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmpl = _patches(template, xy, half)
    depths = _ray_depths(cam_t, cam_s, d, search.shape, half, config.depth_range)
    n_steps = len(depths)
    X = cam_t.centre + depths[None, :, None] * d[:, None, :]
    p = cam_s.project(X.reshape(-1, 3)).reshape(len(xy), n_steps, 2)
    best = np.full((len(xy), 2), np.nan)
    score = np.full(len(xy), -1.0)
    for k in range(n_steps):
        q = p[:, k]
        ok = np.isfinite(q).all(1) & (q[:, 0] > half + 2) & (q[:, 0] < W - half - 3) & \
            (q[:, 1] > half + 2) & (q[:, 1] < H - half - 3)
        if not ok.any():
            continue
        val = np.full(len(xy), -1.0)
        val[ok] = np.nan_to_num(patch_ncc(tmpl[ok], _patches(search, q[ok], half)), nan=-1.0)
        better = val > score
        score[better] = val[better]
        best[better] = q[better]
    return best


def _ray_depths(cam_t: Camera, cam_s: Camera, d: np.ndarray, shape, half: int,
                depth_range, step_px: float = 1.5, max_steps: int = 2000) -> np.ndarray:
    """Distances along the template rays (unit directions ``d``, (M, 3)) at which the seed
    search correlates: the rays' points about ``step_px`` apart in the search image.

    ``depth_range`` (near, far) in metres from the template camera, or None: derived from
    the rig, as the part of the rays whose projection lies inside the search image (a
    patch's half-width ``half`` from its border) in front of the search camera.  Depths are
    spaced evenly in inverse depth, as disparities are for parallel cameras.  Without the
    range the rays are scanned from a hundredth of the baseline to a million baselines,
    which nothing in a studio is nearer or farther than, so no setting depends on the
    scene's size.
    """
    H, W = shape
    if depth_range is not None:
        near, far = depth_range
    else:
        base = np.linalg.norm(cam_s.centre - cam_t.centre)
        inv = np.logspace(-6.0, 2.0, 4000) / base
        rays = d[np.linspace(0, len(d) - 1, min(len(d), 64)).astype(int)]
        p = cam_s.project(cam_t.centre + (1.0 / inv)[None, :, None] * rays[:, None, :])
        with np.errstate(invalid="ignore"):
            inside = (p[..., 0] >= half) & (p[..., 0] <= W - 1 - half) & (p[..., 1] >= half) \
                & (p[..., 1] <= H - 1 - half)
        hit = inside.any(0)
        if not hit.any():
            return np.zeros(0)
        k = np.nonzero(hit)[0]
        lo, hi = max(k[0] - 1, 0), min(k[-1] + 1, len(inv) - 1)
        near, far = 1.0 / inv[hi], 1.0 / inv[lo]
    # the longest projected path sets the number of samples
    probe = 1.0 / np.linspace(1.0 / far, 1.0 / near, 64)
    p = cam_s.project(cam_t.centre + probe[None, :, None] * d[:, None, :])
    with np.errstate(invalid="ignore"):
        length = np.nansum(np.linalg.norm(np.diff(p, axis=1), axis=-1), axis=1)
    n = int(np.clip(np.ceil(np.max(length, initial=0.0) / step_px), 2, max_steps))
    return 1.0 / np.linspace(1.0 / far, 1.0 / near, n)


def _patches(img, xy, half):
    xi = np.rint(xy).astype(int)
    d = np.arange(-half, half + 1)
    return np.asarray(img, np.float64)[xi[:, 1, None, None] + d[None, :, None],
                                        xi[:, 0, None, None] + d[None, None, :]]


def farthest_points(xy, k: int, rng) -> np.ndarray:
    """Indices of ``k`` of the points ``xy`` (N, D) spread by farthest-point sampling (all of
    them when N <= k), starting from a random one drawn from ``rng``: each next point is the
    one farthest from those chosen (the first of equals)."""
    n = len(xy)
    if n <= k:
        return np.arange(n)
    first = int(np.random.default_rng(rng).integers(n))
    return _farthest_kernel(np.ascontiguousarray(xy, dtype=np.float64), int(k), first)


@numba.njit(cache=True)
def _farthest_kernel(xy, k, first):
    """:func:`farthest_points`' loop: one pass per choice updates every point's squared
    distance to the nearest chosen one and finds the farthest (O(N k), no temporaries)."""
    n, dim = xy.shape
    chosen = np.empty(k, np.int64)
    dist = np.full(n, np.inf)
    j = first
    for m in range(k):
        chosen[m] = j
        best, nxt = -1.0, 0
        for i in range(n):
            d2 = 0.0
            for a in range(dim):
                d = xy[i, a] - xy[j, a]
                d2 += d * d
            if d2 < dist[i]:
                dist[i] = d2
            if dist[i] > best:
                best, nxt = dist[i], i
        j = nxt
    return chosen


# -- step 2: Voronoi regions --------------------------------------------------------------------
def voronoi_regions(shape, seeds_xy, mask=None) -> np.ndarray:
    """Label image of the nearest seed: the Voronoi tessellation of the template (section 2.2).

    Parameters
    ----------
    shape : (H, W)
    seeds_xy : array_like, shape (K, 2)
        Seed positions in the template image.
    mask : array_like of bool, shape (H, W), optional

    Returns
    -------
    ndarray of int, shape (H, W)
        The nearest seed (0..K-1), -1 outside the mask.
    """
    H, W = shape
    xy = check_array("seeds_xy", seeds_xy, ("K", 2))
    if mask is not None:
        mask = check_array("mask", mask, (H, W), dtype=bool)
    marker = np.ones((H, W), bool)
    xi = np.clip(np.rint(xy).astype(int), 0, [W - 1, H - 1])
    ids = np.full((H, W), -1)
    marker[xi[:, 1], xi[:, 0]] = False
    ids[xi[:, 1], xi[:, 0]] = np.arange(len(xi))
    _, (iy, ix) = ndimage.distance_transform_edt(marker, return_indices=True)
    labels = ids[iy, ix]
    if mask is not None:
        labels = np.where(mask, labels, -1)
    return labels


# -- step 3: region growing -------------------------------------------------------------------
_STEPS = ((0, 1), (0, -1), (1, 0), (-1, 0))  # (dy, dx) in grid units: horizontal first
_LINEAR = [1, 2, 4, 5]  # the linear part (a11, a12, a21, a22) of LSMResult.params' affine map


class Growth(NamedTuple):
    """Result of :func:`grow`: the template grid matched into one search image.

    Grid point (i, j) is template pixel (j * grid, i * grid).
    """

    xy: np.ndarray   # (Hg, Wg, 2) matched search positions, NaN where unmatched
    ncc: np.ndarray  # (Hg, Wg) normalised cross-correlation of each match
    cov: np.ndarray  # (Hg, Wg, 2, 2) the matcher's covariance of each position (pixels^2)
    sigma0: np.ndarray  # (Hg, Wg) the matcher's sigma0 of each match (grey levels)
    reason: np.ndarray  # (Hg, Wg) int8: where unmatched, the test its last try failed
    #                     (``_GROWTH_REASONS``; 0: never tried, no matched neighbour)


@dataclass
class GrowthState:
    """The template grid of one search image while the matcher grows over it.

    Attributes
    ----------
    regions : ndarray of int, shape (Hg, Wg)
        The seed region of every grid point (-1 outside the mask).
    xy : ndarray, shape (Hg, Wg, 2)
        Matched search positions, NaN until matched.
    linear : ndarray, shape (Hg, Wg, 4)
        The linear part (a11, a12, a21, a22) of each match's affine map: a
        neighbour grown from it starts there.
    ncc : ndarray, shape (Hg, Wg)
    cov : ndarray, shape (Hg, Wg, 2, 2)
        The matcher's covariance of each matched position (pixels squared).
    sigma0 : ndarray, shape (Hg, Wg)
        The matcher's standard deviation of unit weight of each match (grey levels).
    reason : ndarray of int8, shape (Hg, Wg)
        The test the last try of each point failed (:func:`_verdict`; 0 where it passed
        or was never tried).
    tried : ndarray of int8, shape (Hg, Wg)
        The last growth stage (1, 2, 3) that tried the point; 0 for none.
    """

    regions: np.ndarray
    xy: np.ndarray
    linear: np.ndarray
    ncc: np.ndarray
    cov: np.ndarray
    sigma0: np.ndarray
    reason: np.ndarray
    tried: np.ndarray

    @classmethod
    def start(cls, regions: np.ndarray) -> GrowthState:
        """Nothing matched yet on a grid whose points lie in ``regions`` (Hg, Wg)."""
        shape = regions.shape
        return cls(regions, np.full(shape + (2,), np.nan), np.zeros(shape + (4,)),
                   np.full(shape, np.nan), np.full(shape + (2, 2), np.nan),
                   np.full(shape, np.nan), np.zeros(shape, np.int8), np.zeros(shape, np.int8))

    @property
    def shape(self) -> tuple[int, int]:
        return self.regions.shape

    @property
    def matched(self) -> np.ndarray:
        return np.isfinite(self.xy[..., 0])


@dataclass(frozen=True)
class _ImagePair:
    """What every match of a growth shares: the prefiltered images, the epipolar geometry,
    the template's pixel weights and the grid spacing."""

    template: np.ndarray
    search: np.ndarray
    cameras: tuple[Camera, Camera] | None  # None: no epipolar constraint
    weights: np.ndarray | None
    grid: int

    def match(self, pts: np.ndarray, start: np.ndarray, linear: np.ndarray, lsm: LSMConfig):
        """LSM of grid points ``pts`` (M, 2) as (row, column), from ``start`` (M, 2)."""
        txy = pts[:, ::-1].astype(np.float64) * self.grid
        lines = epipolar_tangents(*self.cameras, txy, start) if self.cameras else None
        return match(self.template, self.search, txy, start, affine=linear, epipolar=lines,
                     template_mask=self.weights, config=lsm, prefiltered=True)


class _GrowthStage(NamedTuple):
    cross_regions: bool  # grow across the seed regions' borders
    lsm: LSMConfig
    level: int           # GrowthState.tried of the points this stage tries


def _growth_stages(config: SurfaceConfig) -> list[_GrowthStage]:
    """The paper's strategy: grow inside each seed's region; where the quality is not
    good, adapt (a bigger patch); at the end close holes from every direction around."""
    return [_GrowthStage(False, config.lsm, 1),
            _GrowthStage(False, replace(config.lsm, patch=config.retry_patch), 2),
            _GrowthStage(True, config.lsm, 3)]


def grow(template, search, seeds_t, seeds_s, regions, *, cameras=(None, None),
         config: SurfaceConfig = SurfaceConfig(), progress=False) -> Growth:
    """Match the template grid into one search image by region growing from the seeds.

    Section 2.2's matcher, in three stages: from each seed, shifts along the
    grid (horizontal first, then vertical) through the seed's Voronoi region,
    each new point starting from its matched neighbour's position and affine
    parameters; then the same with ``config.retry_patch`` for the points that
    failed (the adaptive step); at the end, holes are closed by growing from
    every direction around them, across region borders.

    Parameters
    ----------
    template, search : array_like, shape (H, W)
        The template and search images.
    seeds_t, seeds_s : array_like, shape (K, 2)
        The seeds in the template and in the search image (NaN rows are skipped).
    regions : array_like of int, shape (H, W)
        :func:`voronoi_regions` of the seeds (-1: not to be matched).
    cameras : (Camera, Camera), optional
        Template and search camera, for the epipolar constraint (``config.epipolar``).

    Returns
    -------
    Growth
        ``xy`` (Hg, Wg, 2) and ``ncc`` (Hg, Wg) on the template grid.
    """
    template = check_array("template", template, ("H", "W"), dtype=None)
    search = check_array("search", search, ("Hs", "Ws"), dtype=None)
    seeds_t = check_array("seeds_t", seeds_t, ("K", 2))
    seeds_s = check_array("seeds_s", seeds_s, ("K", 2))
    if len(seeds_s) != len(seeds_t):
        raise ShapeError(f"seeds_s: expected {len(seeds_t)} seeds as in seeds_t, got {len(seeds_s)}")
    regions = check_array("regions", regions, template.shape, dtype=None)
    pair = _image_pair(template, search, regions, cameras, config)
    state = GrowthState.start(regions[::config.grid, ::config.grid])
    _match_seeds(pair, state, seeds_t, seeds_s, config)
    bar = progress_bar(total=int((state.regions >= 0).sum()), desc="matching",
                       disable=not progress)
    for stage in _growth_stages(config):
        for _ in range(config.max_waves):
            n = _wave(pair, state, stage, config)
            bar.update(n)
            if n == 0:
                # untried points next to failures have no matched neighbour yet: done
                break
    bar.close()
    return Growth(state.xy, state.ncc, state.cov, state.sigma0, state.reason)


def _image_pair(template, search, regions, cameras, config: SurfaceConfig) -> _ImagePair:
    cam_t, cam_s = cameras
    weights = None
    if config.mask_patches:
        weights = regions >= 0
        if config.patch_mask_erosion > 0:
            weights = ndimage.binary_erosion(weights, iterations=config.patch_mask_erosion)
    use_epi = config.epipolar and cam_t is not None and cam_s is not None
    return _ImagePair(prefilter(template), prefilter(search), (cam_t, cam_s) if use_epi else None,
                      weights, config.grid)


def _match_seeds(pair: _ImagePair, state: GrowthState, seeds_t, seeds_s,
                 config: SurfaceConfig) -> None:
    """Match each seed at its grid point, from the seed's search position moved along."""
    g = pair.grid
    Hg, Wg = state.shape
    si = np.rint(seeds_t / g).astype(int)[:, ::-1]
    ok = np.isfinite(seeds_s).all(1) & (si[:, 0] >= 0) & (si[:, 0] < Hg) & (si[:, 1] >= 0) \
        & (si[:, 1] < Wg)
    si, ss = si[ok], seeds_s[ok] + (si[ok][:, ::-1] * g - seeds_t[ok])
    if not len(si):
        return
    r = pair.match(si, ss, np.tile([1.0, 0, 0, 1.0], (len(si), 1)), config.lsm)
    verdict = _verdict(r, config)
    good = verdict == 0
    state.reason[si[:, 0], si[:, 1]] = verdict
    cov = r.cov_xy
    for k, ((i, j), gd) in enumerate(zip(si, good, strict=True)):
        if gd:  # in seed order: of two seeds on one grid point the later one counts
            state.xy[i, j], state.linear[i, j], state.ncc[i, j] = r.xy[k], r.params[k, _LINEAR], r.ncc[k]
            state.cov[i, j], state.sigma0[i, j] = cov[k], r.sigma0[k]


def _wave(pair: _ImagePair, state: GrowthState, stage: _GrowthStage,
          config: SurfaceConfig) -> int:
    """One wavefront: every untried point next to a match, from that match.

    Returns the number of new matches.
    """
    cand = _wave_candidates(state, stage, pair.grid)
    if cand is None:
        return 0
    pts, start, linear = cand
    r = pair.match(pts, start, linear, stage.lsm)
    verdict = _verdict(r, config)
    good = verdict == 0
    if stage.cross_regions:
        # a hole point tried from several sides keeps its best match
        good &= _best_per_point(pts, np.where(good, r.ncc, -np.inf), state.shape[1])
    state.tried[pts[:, 0], pts[:, 1]] = stage.level
    state.reason[pts[:, 0], pts[:, 1]] = verdict
    state.reason[pts[good, 0], pts[good, 1]] = 0
    gi, gj = pts[good, 0], pts[good, 1]
    state.xy[gi, gj] = r.xy[good]
    state.linear[gi, gj] = r.params[good][:, _LINEAR]
    state.ncc[gi, gj] = r.ncc[good]
    state.cov[gi, gj] = r.cov_xy[good]
    state.sigma0[gi, gj] = r.sigma0[good]
    return int(good.sum())


def _wave_candidates(state: GrowthState, stage: _GrowthStage, g: int):
    """Grid points (M, 2) a wave tries, their start positions (M, 2) and affine parts (M, 4).

    Each neighbour direction of ``_STEPS`` in turn: an untried point next to a
    match starts from that match's position moved by its affine map.  Inside
    the regions a point is tried once, from the first direction that reaches
    it and only from its own region; across regions from every direction.
    None when there is nothing to try.
    """
    Hg, Wg = state.shape
    matched = state.matched
    inside = state.regions >= 0
    reg = state.regions
    cand_pts, cand_start, cand_lin = [], [], []
    taken = np.zeros((Hg, Wg), bool)
    for dy, dx in _STEPS:
        # parents at (i - dy, j - dx) of child (i, j)
        par = np.zeros((Hg, Wg), bool)
        ys = slice(max(dy, 0), Hg + min(dy, 0))
        xs = slice(max(dx, 0), Wg + min(dx, 0))
        ps = slice(max(-dy, 0), Hg + min(-dy, 0))
        pxs = slice(max(-dx, 0), Wg + min(-dx, 0))
        par[ys, xs] = matched[ps, pxs]
        same = np.zeros((Hg, Wg), bool)
        same[ys, xs] = reg[ys, xs] == reg[ps, pxs]
        child = par & ~matched & inside & (state.tried < stage.level)
        if not stage.cross_regions:
            child &= ~taken & same
        ci, cj = np.nonzero(child)
        if not len(ci):
            continue
        taken[ci, cj] = True
        pi, pj = ci - dy, cj - dx
        A = state.linear[pi, pj]
        off = np.stack([dx * g * A[:, 0] + dy * g * A[:, 1],
                        dx * g * A[:, 2] + dy * g * A[:, 3]], 1)
        cand_pts.append(np.stack([ci, cj], 1))
        cand_start.append(state.xy[pi, pj] + off)
        cand_lin.append(A)
    if not cand_pts:
        return None
    return np.concatenate(cand_pts), np.concatenate(cand_start), np.concatenate(cand_lin)


def _best_per_point(pts: np.ndarray, score: np.ndarray, width: int) -> np.ndarray:
    """Which of the tries (M,) is the best-scoring one of its grid point (ties: the first)."""
    key = pts[:, 0] * width + pts[:, 1]
    order = np.lexsort((-score, key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    best = np.zeros(len(pts), bool)
    best[order[first]] = True
    return best


# -- depth discontinuities --------------------------------------------------------------------
def depth_segments(z, jump) -> np.ndarray:
    """Label the surfaces of a depth grid: the connected pieces of small depth steps.

    Two 4-neighbours belong to one surface when their depths differ by at most
    ``jump``; a surface is a connected component of that relation.

    Parameters
    ----------
    z : array_like, shape (H, W)
        Depth along the template camera's axis (NaN where nothing was measured).
    jump : float or ndarray, shape (H, W)
        Depth difference between 4-neighbours that separates two surfaces (an
        occluding contour); an array gives each grid point its own (a step
        counts as small when it is within the threshold of either end).

    Returns
    -------
    labels : ndarray of int, shape (H, W)
        0, 1, ... per surface, -1 where ``z`` is NaN.  A point with a jump to
        every neighbour is a surface of its own.

    Examples
    --------
    >>> depth_segments([[1.0, 1.01, 2.0, np.nan]], 0.05).tolist()
    [[0, 0, 1, -1]]
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    z = check_array("z", z, ("H", "W"))
    H, W = z.shape
    lim = np.broadcast_to(np.asarray(jump, dtype=np.float64), z.shape)
    idx = np.arange(H * W).reshape(H, W)
    rows, cols = [], []
    for a, b, la, lb, ia, ib in ((z[:, :-1], z[:, 1:], lim[:, :-1], lim[:, 1:], idx[:, :-1],
                                  idx[:, 1:]),
                                 (z[:-1], z[1:], lim[:-1], lim[1:], idx[:-1], idx[1:])):
        with np.errstate(invalid="ignore"):
            near = np.abs(a - b) <= np.maximum(la, lb)  # False where either is NaN
        rows.append(ia[near])
        cols.append(ib[near])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), bool), (r, c)), shape=(H * W, H * W))
    _, comp = connected_components(graph, directed=False)
    valid = np.isfinite(z).ravel()
    labels = np.full(H * W, -1)
    _, labels[valid] = np.unique(comp[valid], return_inverse=True)
    return labels.reshape(H, W)


# -- steps 4 to 8: from the matched grids to the cloud ----------------------------------------
class _Matches(NamedTuple):
    """Template grid points matched in at least one search camera."""

    xy: np.ndarray   # (C, N, 2): the grid point in the template's row, NaN where unmatched
    ncc: np.ndarray  # (S, N): NCC per search camera, in the order of search_cameras
    ki: np.ndarray   # (N,) grid row
    kj: np.ndarray   # (N,) grid column
    cov: np.ndarray  # (C, N, 2, 2): the matcher's covariance of each image point (template: 0)
    sigma0: np.ndarray  # (S, N): the matcher's sigma0 per search camera (grey levels)

    def take(self, keep) -> _Matches:
        return _Matches(self.xy[:, keep], self.ncc[:, keep], self.ki[keep], self.kj[keep],
                        self.cov[:, keep], self.sigma0[:, keep])

    def with_two_views(self) -> _Matches:
        """The points still matched in at least two cameras (the template counts)."""
        return self.take(np.isfinite(self.xy[..., 0]).sum(0) >= 2)


class _Points(NamedTuple):
    """The matches' forward intersection."""

    res: Intersection
    residual: np.ndarray  # (N,) largest image residual, pixels
    ok: np.ndarray        # (N,) intersected


def measure(images, rig: Rig, *, mask=None, seeds: Seeds | None = None,
            template: int | None = None, config: SurfaceConfig = SurfaceConfig(),
            progress: bool = False) -> Cloud:
    """Dense surface of one multi-camera image set (the paper, section 2.2).

    The steps of the module docstring, one function each.

    Parameters
    ----------
    images : array_like, shape (C, H, W)
        The C images (fields, for interlaced video; a sequence of equal-sized
        images will do).
    rig : Rig
        C cameras in the images' coordinates (``Rig.field`` for fields).
    mask : array_like of bool, shape (H, W), optional
        Where to match in the template image (e.g. the person).
    seeds : Seeds, optional
        Default: :func:`auto_seeds`.  Their template camera is the template.
    template : int, optional
        The template camera (default the seeds' or
        :func:`mocaplab.camera.default_template`).  It is matched against
        :func:`search_cameras` (with three cameras, both others).

    Returns
    -------
    Cloud
        Image coordinates are NaN in cameras that were not searched.
    """
    images = _check_images(images, len(rig))
    C, H, W = images.shape
    tpl = _measure_template(template, seeds, C)
    mask = np.ones((H, W), bool) if mask is None else check_array("mask", mask, (H, W), dtype=bool)
    if seeds is None:
        seeds = auto_seeds(images, rig, mask, template=tpl, config=config)
    regions = voronoi_regions((H, W), seeds.template_xy, mask)
    cams = search_cameras(rig, tpl, config=config)
    grids = [grow(images[tpl], images[c], seeds.template_xy, seeds.xy[c], regions,
                  cameras=(rig[tpl], rig[c]), config=config, progress=progress) for c in cams]
    matches = _merge_grids(grids, regions, tpl, cams, C, config.grid)
    rejected = _growth_rejections(grids, regions[::config.grid, ::config.grid])
    if config.back_check_px is not None:
        matches = _count(rejected, "back_check", matches,
                         _back_check(images, tpl, cams, matches, config))
    grid_shape = grids[0].xy.shape[:2]
    if config.occlusion_pass:
        # the consistent points of the first pass split the template into surfaces; the
        # rematched points are tested afterwards with all the others
        first = _statistical_tests(rig, tpl, cams, matches, config)
        points = _forward_intersection(rig, first.matches, config, first.consistent)
        if points.ok.any():
            matches = _count(rejected, "occlusion", first.matches, _occlusion_pass(
                images, rig, tpl, cams, first.matches, points, grid_shape, config))
    tested = _statistical_tests(rig, tpl, cams, matches, config)
    rejected["epipolar"] = _n_matches(matches) - _n_matches(tested.matches)
    rejected["consistency"] = _n_matches(tested.matches, ~tested.consistent)
    points = _forward_intersection(rig, tested.matches, config, tested.consistent)
    matches = tested.matches
    ok = points.ok
    if config.max_jump_px is not None and ok.any():
        ok = ok & _on_local_surface(rig, tpl, cams, matches, points, grid_shape,
                                    config.max_jump_px)
        rejected["depth_jump"] = int(_n_matches(matches, points.ok & ~ok))
    return _cloud(images[tpl], cams, matches, points, ok, config.grid, rejected)


def _measure_template(template, seeds: Seeds | None, n_cameras: int) -> int:
    """The template camera of :func:`measure`: the seeds' unless one is named (they must agree)."""
    if seeds is None:
        return _template_index(template, n_cameras)
    if seeds.n_cameras != n_cameras:
        raise ShapeError(f"seeds: expected seeds in {n_cameras} cameras, got {seeds.n_cameras}")
    if template is not None and _template_index(template, n_cameras) != seeds.template:
        raise ConfigError(f"template: camera {template} is not the seeds' template camera "
                          f"{seeds.template}")
    return seeds.template


def _merge_grids(grids: list[Growth], regions: np.ndarray, tpl: int, cams: list[int],
                 n_cameras: int, g: int) -> _Matches:
    """Step 4: the search images' matches merged by template grid point into triplets (or
    pairs): every masked grid point matched in at least one search image."""
    Hg, Wg = grids[0].xy.shape[:2]
    ii, jj = np.mgrid[0:Hg, 0:Wg]
    matched = np.stack([np.isfinite(gr.xy[..., 0]) for gr in grids])
    keep = matched.any(axis=0) & (regions[::g, ::g] >= 0)
    ki, kj = ii[keep], jj[keep]
    xy = np.full((n_cameras, len(ki), 2), np.nan)
    xy[tpl] = np.stack([kj * g, ki * g], 1).astype(np.float64)
    cov = np.full((n_cameras, len(ki), 2, 2), np.nan)
    cov[tpl] = 0.0  # the template point is where the patch is defined: the matches carry its error
    for gr, c in zip(grids, cams, strict=True):
        xy[c] = gr.xy[ki, kj]
        cov[c] = gr.cov[ki, kj]
    return _Matches(xy, np.stack([gr.ncc[ki, kj] for gr in grids]), ki, kj, cov,
                    np.stack([gr.sigma0[ki, kj] for gr in grids]))


def _growth_rejections(grids: list[Growth], regions: np.ndarray) -> dict[str, int]:
    """The masked grid points each growth left unmatched (summed over the search images), by
    the test their last try failed (``_GROWTH_REASONS``; "unreached": never tried)."""
    inside = regions >= 0
    out = dict.fromkeys(_GROWTH_REASONS.values(), 0)
    for gr in grids:
        missing = inside & ~np.isfinite(gr.xy[..., 0])
        for code, name in _GROWTH_REASONS.items():
            out[name] += int(np.count_nonzero(missing & (gr.reason == code)))
    return out


def _n_matches(matches: _Matches, points=None) -> int:
    """How many search-image matches ``matches`` holds (of the ``points`` picked, by default all)."""
    seen = np.isfinite(matches.xy[..., 0]).sum(0) - 1  # the template's row is always finite
    return int(seen.sum() if points is None else seen[points].sum())


def _count(rejected: dict[str, int], test: str, before: _Matches, after: _Matches) -> _Matches:
    """``after``, with the matches it lost since ``before`` added to ``rejected[test]``."""
    rejected[test] = rejected.get(test, 0) + _n_matches(before) - _n_matches(after)
    return after


def _chi2_limit(dof, significance: float) -> np.ndarray:
    """The chi-square quantile a statistic of ``dof`` degrees of freedom exceeds with
    probability ``significance`` when the covariances are right."""
    from scipy.stats import chi2

    return chi2.isf(significance, np.maximum(dof, 1))


def _image_covariances(matches: _Matches, config: SurfaceConfig) -> np.ndarray:
    """(C, N, 2, 2): the matcher's covariance of every image point plus the floor
    ``config.min_image_sigma_px`` (the calibration's precision, and across the epipolar line
    where a constrained match has none), NaN where unmatched."""
    floor = config.min_image_sigma_px ** 2 * np.eye(2)
    return np.where(np.isfinite(matches.xy[..., :1, None]), matches.cov + floor, np.nan)


class _Tested(NamedTuple):
    """Matches after :func:`_statistical_tests`."""

    matches: _Matches      # without the search-camera matches that failed the epipolar test
    consistent: np.ndarray  # (N,) bool: passed the consistency test (or had none)


def _statistical_tests(rig: Rig, tpl: int, cams: list[int], matches: _Matches,
                       config: SurfaceConfig) -> _Tested:
    """Accept or reject the matches by tests against their own covariances.

    0. A match whose covariance is not positive definite (a negative variance from an
       ill-conditioned normal matrix) is removed (counted with the epipolar test).
    1. Epipolar: each search camera's match, at distance ``e`` from the
       template point's epipolar line (the local tangent of the curve,
       :func:`~mocaplab.geometry.epipolar_tangents`), is rejected when
       ``e^2 / (n^T Sigma n + 2 s_f^2)`` exceeds the chi-square quantile of one
       degree of freedom at ``config.significance`` (``n`` the line's normal,
       ``Sigma`` the match's covariance, ``s_f`` the floor
       ``config.min_image_sigma_px`` for the template point and the
       calibration).  A constrained match lies on its line and always passes;
       the test is for free matches and for the curvature of a distorted
       epipolar curve.
    2. Consistency across cameras: the weighted forward intersection's
       ``v^T W v = sigma0^2 (2n - 3)`` (n rays) against the chi-square quantile
       of its degrees of freedom: ``2n - 3`` for free matches, ``n - 2`` for
       epipolar-constrained ones (their residuals across the lines vanish, so
       only the depths along the template ray can disagree: with three
       cameras, the point of the template and camera A against that of the
       template and camera B).  It is the intersection's ``sigma0`` against
       its expectation 1.  A point that fails is removed whole: which camera
       is wrong cannot be told (on the studio, dropping the match of the
       larger matcher sigma0 keeps a wrong pair one time in four).  Pairs of
       constrained matches have no redundancy and are not tested.  Points
       whose intersection fails count as inconsistent.

    Notes
    -----
    The tests are Baarda's (1968, "A testing procedure for use in geodetic
    networks") global test of the adjustment and its one-dimensional form,
    with the covariances of :func:`mocaplab.lsm.match` (widened for the
    residuals' spatial correlation) as the a-priori precision: they reject
    about ``config.significance`` of the true matches when those covariances
    are honest, and more where they are not (near contours).
    """
    xy = matches.xy.copy()
    cov = _image_covariances(matches, config)
    # a match whose covariance is not positive definite (a negative variance from an
    # ill-conditioned normal matrix) carries no honest precision: it failed
    a, d = cov[..., 0, 0], cov[..., 1, 1]
    with np.errstate(invalid="ignore"):
        improper = np.isfinite(xy[..., 0]) & ~((a > 0) & (a * d - cov[..., 0, 1] ** 2 > 0))
    xy[improper] = np.nan
    limit1 = _chi2_limit(1, config.significance)
    floor2 = config.min_image_sigma_px ** 2
    for c in cams:
        seen = np.nonzero(np.isfinite(xy[c, :, 0]))[0]
        if not len(seen):
            continue
        lines = epipolar_tangents(rig[tpl], rig[c], xy[tpl, seen], xy[c, seen])
        e = np.einsum("nk,nk->n", lines[:, :2], xy[c, seen]) + lines[:, 2]
        var = np.einsum("nk,nkl,nl->n", lines[:, :2], cov[c, seen], lines[:, :2]) + 2 * floor2
        with np.errstate(invalid="ignore"):
            off = ~(e * e <= limit1 * var)  # NaN (a failed tangent) fails too
        xy[c, seen[off]] = np.nan
    tested = matches._replace(xy=xy).with_two_views()
    n = np.isfinite(tested.xy[..., 0]).sum(0)
    dof = n - 2 if config.epipolar else 2 * n - 3
    res = intersect(rig, tested.xy, cov=_image_covariances(tested, config))
    with np.errstate(invalid="ignore"):
        stat = res.sigma0 ** 2 * (2 * n - 3)
        fails = (dof >= 1) & ~(stat <= _chi2_limit(dof, config.significance))
    return _Tested(tested, res.success & ~fails)


def _back_check(images: np.ndarray, tpl: int, cams: list[int], matches: _Matches,
                config: SurfaceConfig) -> _Matches:
    """Step 4, optional: left-right consistency.  Each match, matched back into the
    template, must come home within ``config.back_check_px``; a camera whose match does
    not loses the point, and points left in fewer than two cameras are dropped."""
    back_cfg = replace(config.lsm, model="affine")
    xy = matches.xy.copy()
    for c in cams:
        seen = np.isfinite(xy[c, :, 0])
        if not seen.any():
            continue
        r = match(images[c], images[tpl], xy[c, seen], xy[tpl, seen], config=back_cfg)
        home = r.success & (np.linalg.norm(r.xy - xy[tpl, seen], axis=1)
                            <= config.back_check_px)
        idx = np.nonzero(seen)[0]
        xy[c, idx[~home]] = np.nan
    return matches._replace(xy=xy).with_two_views()


def _forward_intersection(rig: Rig, matches: _Matches, config: SurfaceConfig,
                          accepted: np.ndarray) -> _Points:
    """Step 5: forward intersection "using the orientation and calibration data of the
    cameras", weighted by the matcher's covariance of every image point (with a floor of
    ``config.min_image_sigma_px``), so each 3-D point carries the propagated precision of its
    matches.  ``accepted`` (N,): the points that passed :func:`_statistical_tests`."""
    res = intersect(rig, matches.xy, cov=_image_covariances(matches, config))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # failed points: all-NaN residuals
        resid = np.nanmax(res.residual_norm, axis=0)
    return _Points(res, resid, res.success & accepted)


def _depth_grid(cam: Camera, matches: _Matches, points: _Points, grid_shape) -> np.ndarray:
    """Depth (Hg, Wg) along the template camera's axis of the intersected points (NaN elsewhere)."""
    ok = points.ok
    z = np.full(grid_shape, np.nan)
    z[matches.ki[ok], matches.kj[ok]] = cam.world_to_camera(points.res.xyz[ok])[:, 2]
    return z


def _occlusion_pass(images: np.ndarray, rig: Rig, tpl: int, cams: list[int], matches: _Matches,
                    points: _Points, grid_shape, config: SurfaceConfig) -> _Matches:
    """Step 6: rematch the points whose template patch reaches another surface or the background.

    The first pass's depths split the template grid into surfaces
    (:func:`depth_segments`).  A point whose patch holds pixels of another
    surface, or of none, or of its own surface at a depth more than
    ``occlusion_window_px`` footprints from its own, is matched again from its
    first-pass position with per-pixel weights (:func:`mocaplab.lsm.match`'s
    ``weights``): 1 on the pixels of its own surface near its own depth, 0
    elsewhere, so an arm in front of the torso (even where the two touch and
    are one surface), the background beside a limb, or the far side of a
    surface curving away no longer pull the patch (optionally without the
    outermost ``occlusion_trim_px`` pixels of the measured surface, where a
    surface curving away from the camera is seen at grazing angles).  Points
    whose new match fails the quality tests (at ``occlusion_min_ncc``) lose
    that camera (except those whose patch reached only their own surface far
    from their depth: they keep their first match); points left in fewer than
    two cameras are dropped.  With
    ``model_error`` each rematch's covariance gains the model-error term of
    :func:`_model_error`, and a rematch whose shift sigma is then above
    ``max_model_std_px`` loses its camera too.
    """
    g = config.grid
    z = _depth_grid(rig[tpl], matches, points, grid_shape)
    footprint = z * g / rig[tpl].fx  # metres per grid step across the line of sight
    labels = depth_segments(z, config.occlusion_jump_px * footprint)
    own = labels[matches.ki, matches.kj]
    pixels, inside = _surface_pixels(labels, images.shape[1:], config)
    zpix = _pixel_depths(z, images.shape[1:], g)
    zc = z[matches.ki, matches.kj]
    limit = (np.inf if config.occlusion_window_px is None
             else config.occlusion_window_px * footprint[matches.ki, matches.kj])
    own_surface = OwnSurface(pixels, inside, zpix, own, zc, limit)
    windows = [own_surface] if config.occlusion_window_px is None else \
        [own_surface, own_surface._replace(limit=np.inf)]
    lsm = config.lsm if config.occlusion_patch is None else replace(config.lsm,
                                                                    patch=config.occlusion_patch)
    # which patches of the first pass reached another surface (or its own far from the centre)
    first = own_surface.weights(matches.xy[tpl], config.lsm.patch // 2, trimmed=False)
    redo = points.ok & (own >= 0) & ~first.all(axis=(1, 2))
    # of those, the patches that reached another surface or none (a contour)
    contour = ~windows[-1].weights(matches.xy[tpl], config.lsm.patch // 2,
                                   trimmed=False).all(axis=(1, 2))
    lenient = replace(config, min_ncc=config.occlusion_min_ncc, lsm=lsm)
    stages = [(w, lenient) for w in windows]
    xy, ncc, cov, s0 = matches.xy.copy(), matches.ncc.copy(), matches.cov.copy(), \
        matches.sigma0.copy()
    T = prefilter(images[tpl])
    for j, c in enumerate(cams):
        S = prefilter(images[c])
        idx = np.nonzero(redo & np.isfinite(matches.xy[c, :, 0]))[0]
        if not len(idx):
            continue
        txy, start = matches.xy[tpl, idx], matches.xy[c, idx]
        lines = epipolar_tangents(rig[tpl], rig[c], txy, start) if config.epipolar else None
        res, good = None, np.zeros(len(idx), bool)
        # the depth window first; where it fails, the whole surface (the window may leave too
        # few pixels); each centred, then from a window shifted onto the surface, then, with a
        # trimmed border, the same with the border's pixels
        tries = [(False, True)] + [(True, t) for t in (True, False)[
            :(1 + (config.occlusion_trim_px > 0)) * config.shifted_windows]]
        for surface, stage in stages:
            part = surface.take(idx)
            for shifted, trimmed in tries:
                again = np.nonzero(~good)[0]
                if not len(again):
                    break
                if shifted:
                    part_res = _shifted_match(T, S, rig[tpl], rig[c], txy[again], start[again],
                                              part.take(again), trimmed, stage)
                else:
                    part_res = match(T, S, txy[again], start[again],
                                     epipolar=None if lines is None else lines[again],
                                     weights=part.take(again).weights(txy[again],
                                                                      stage.lsm.patch // 2),
                                     config=stage.lsm, prefiltered=True)
                res = part_res if res is None else _merge_results(res, again, part_res)
                good = _good(res, lenient)
        honest = res.cov_xy
        if config.model_error:
            honest = honest + _model_error(T, S, txy, res.xy, res.cov_xy, good & contour[idx],
                                           lines, windows[-1].take(idx), lsm)
            if config.max_model_std_px is not None:
                with np.errstate(invalid="ignore"):
                    good &= np.sqrt(np.maximum(honest[:, 0, 0], honest[:, 1, 1])) \
                        <= config.max_model_std_px
        # a patch that reached no contour, only its own surface far from its depth, keeps its
        # first match where every rematch fails (nothing else pulled it)
        lost = ~good & ~contour[idx]
        good &= ~lost
        xy[c, idx[good]] = res.xy[good]
        cov[c, idx[good]] = honest[good]

        xy[c, idx[~good & ~lost]] = np.nan
        ncc[j, idx] = np.where(good, res.ncc, np.where(lost, ncc[j, idx], np.nan))
        s0[j, idx] = np.where(good, res.sigma0, np.where(lost, s0[j, idx], np.nan))
    return matches._replace(xy=xy, ncc=ncc, cov=cov, sigma0=s0).with_two_views()


_HAUSMAN_LIMIT = 3.84  # the chi-square quantile of one degree of freedom at 5 %


def _model_error(T, S, txy, xy, cov, good, lines, own: OwnSurface,
                 lsm: LSMConfig) -> np.ndarray:
    """(M, 2, 2) model-error covariance of the matches ``xy`` (M, 2) of template points ``txy``.

    Near a contour the matcher's covariance (Gruen 1985, ``sigma0^2 Q``
    widened for the residuals' correlation, :mod:`mocaplab.lsm.correlation`)
    explains the noise but not the bias of a geometric model that does not
    fit the patch: a surface seen at grazing angles, pixels of another
    surface left in by the segmentation, the second-order warp bent beyond
    its terms.  Such a bias depends on how far the patch reaches, so it shows
    as a move of the centre when the same point is matched again with a
    patch 4 pixels smaller (from the match, with the same weights and
    constraint).  Of the move ``delta`` (2,), the noise explains ``u^T
    (Sigma_s - Sigma) u`` along its direction ``u``: the smaller patch's
    estimate is the less efficient of two nested ones, and the variance of
    their difference is the difference of their variances (Hausman 1978,
    "Specification tests in econometrics", Econometrica 46, lemma 2.1), with
    ``Sigma`` the match's covariance ``cov`` (M, 2, 2) and ``Sigma_s`` the
    smaller patch's.  Where the move is significant (Hausman's test:
    ``|delta|^2`` above 3.84 times that variance, the chi-square quantile of
    one degree of freedom at 5 %), the rest, ``|delta|^2 - u^T (Sigma_s -
    Sigma) u``, is one sample of the squared difference of the two patches'
    biases.  The smaller patch is biased too: for a bias that grows with the
    patch's area, ``b ~ P^2``, the full patch's is that difference over ``1 -
    (P_s / P)^2`` (Richardson's extrapolation, 1911).  Its square is added as
    ``b^2 u u^T`` (mean squared error = variance + bias^2): along the
    epipolar line for constrained matches, zero where the smaller patch does
    not converge, where the move is not significant, or for the matches not
    ``good`` (M,).  A bias that does not grow with the area (a share of
    another surface's pixels) is overstated by up to that factor; the 3-D
    precision figures of the surface benchmark hold the result to the truth.
    """
    out = np.zeros((len(txy), 2, 2))
    k = np.nonzero(good)[0]
    if not len(k):
        return out
    small = replace(lsm, patch=max(5, lsm.patch - 4))
    half = small.patch // 2
    r = match(T, S, txy[k], xy[k], epipolar=None if lines is None else lines[k],
              weights=own.take(k).weights(txy[k], half), config=small, prefiltered=True)
    delta = np.where(r.success[:, None], r.xy - xy[k], 0.0)
    d2 = np.sum(delta * delta, axis=1)
    u = delta / np.sqrt(np.where(d2 > 0, d2, 1.0))[:, None]
    with np.errstate(invalid="ignore"):
        noise = np.einsum("nk,nkl,nl->n", u, np.nan_to_num(r.cov_xy - cov[k]), u)
    scale = 1.0 / (1.0 - (small.patch / lsm.patch) ** 2) ** 2
    noise = np.maximum(noise, 0.0)
    significant = d2 > _HAUSMAN_LIMIT * noise  # Hausman's test of the move, one degree of freedom
    bias2 = np.where(significant, scale * (d2 - noise), 0.0)
    out[k] = bias2[:, None, None] * u[:, :, None] * u[:, None, :]
    return out


class OwnSurface(NamedTuple):
    """What a patch weighs of a template image split into surfaces: the surface labels
    and depths per pixel, and per point (M,) its own surface, depth and depth window (the
    occlusion pass's, and the tracker's ``TrackingConfig.own_surface``)."""

    pixels: np.ndarray  # (H, W) surface label of every template pixel (-1: none)
    inside: np.ndarray  # (H, W) bool: pixels the patches may weigh (the trimmed surface)
    zpix: np.ndarray    # (H, W) measured depth of every template pixel (NaN: none)
    label: np.ndarray   # (M,) each point's own surface
    zc: np.ndarray      # (M,) each point's depth
    limit: np.ndarray | float  # (M,) or a scalar: the depth window about zc

    def take(self, idx) -> OwnSurface:
        lim = self.limit if np.isscalar(self.limit) else self.limit[idx]
        return self._replace(label=self.label[idx], zc=self.zc[idx], limit=lim)

    def weights(self, centres: np.ndarray, half: int, *, trimmed: bool = True,
                lin: np.ndarray | None = None) -> np.ndarray:
        """(M, P, P) 0/1 weights (:func:`mocaplab.lsm.match`'s ``weights``) of the patches
        around ``centres`` (M, 2) (at their nearest pixels): on the point's own surface,
        within its depth window, inside the trimmed surface when ``trimmed``; pixels beyond
        the image weigh 0.

        With ``lin`` (M, 2, 2), a patch of another image: its pixel at offset ``(u, v)`` is
        that of this one nearest ``centres + lin (u, v)`` (``lin`` the linear map from that
        patch's offsets to this image's, e.g. a tracked patch's warp back to its first frame).
        """
        H, W = self.pixels.shape
        d = np.arange(-half, half + 1)
        if lin is None:
            ci = np.rint(centres).astype(int)
            cx = ci[:, 0, None, None] + d[None, None, :]
            cy = ci[:, 1, None, None] + d[None, :, None]
        else:
            u, v = np.meshgrid(d.astype(np.float64), d.astype(np.float64))  # [r, c]: (c, r)
            with np.errstate(invalid="ignore"):
                x = centres[:, 0, None, None] + lin[:, 0, 0, None, None] * u \
                    + lin[:, 0, 1, None, None] * v
                y = centres[:, 1, None, None] + lin[:, 1, 0, None, None] * u \
                    + lin[:, 1, 1, None, None] * v
                ok = np.isfinite(x) & np.isfinite(y)
            cx = np.where(ok, np.rint(np.where(ok, x, -1.0)), -1).astype(int)
            cy = np.where(ok, np.rint(np.where(ok, y, -1.0)), -1).astype(int)
        within = (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)
        cx, cy = np.clip(cx, 0, W - 1), np.clip(cy, 0, H - 1)
        lim = np.asarray(self.limit, dtype=np.float64)
        lim = lim[:, None, None] if lim.ndim else lim
        with np.errstate(invalid="ignore"):
            w = within & (self.pixels[cy, cx] == self.label[:, None, None]) \
                & (np.abs(self.zpix[cy, cx] - self.zc[:, None, None]) <= lim)
        if trimmed:
            w &= self.inside[cy, cx]
        return w.astype(np.float64)


def _pixel_depths(z: np.ndarray, image_shape, g: int) -> np.ndarray:
    """The depth (H, W) of every template pixel: that of its nearest grid point of ``z``."""
    H, W = image_shape
    yy = np.minimum((np.arange(H) + g // 2) // g, z.shape[0] - 1)
    xx = np.minimum((np.arange(W) + g // 2) // g, z.shape[1] - 1)
    return z[yy[:, None], xx[None, :]]


def _merge_results(res: LSMResult, idx: np.ndarray, part: LSMResult) -> LSMResult:
    """``res`` with rows ``idx`` replaced by ``part``'s."""
    out = [a.copy() for a in res]
    for full, p in zip(out, part, strict=True):
        full[idx] = p
    return LSMResult(*out)


def _shifted_match(T: np.ndarray, S: np.ndarray, cam_t: Camera, cam_s: Camera, txy: np.ndarray,
                   start: np.ndarray, own: OwnSurface, trimmed: bool,
                   config: SurfaceConfig) -> LSMResult:
    """Match template points (M, 2) from windows shifted onto their own surface.

    A point next to an occluding contour or the silhouette has few of its own
    surface's pixels (``own``'s weights, trimmed or not) in its patch.  The
    patch is moved by the offset of those pixels' centroid (at most half a
    patch), so that more of it lies on the surface, matched there with only
    its own pixels, and the point is carried back through the patch's
    geometric model (affine and second-order terms, template pixels relative
    to the patch centre): its match is the model at ``-shift``, put on the
    point's own epipolar line when matches are constrained.  The shifted
    window's covariance is kept (the model's own uncertainty over the shift
    is not added).
    """
    half = config.lsm.patch // 2
    d = np.arange(-half, half + 1)
    w = own.weights(txy, half, trimmed=trimmed)                   # (M, P, P)
    n = np.maximum(w.sum((1, 2)), 1.0)
    centroid = np.stack([(w * d[None, None, :]).sum((1, 2)), (w * d[None, :, None]).sum((1, 2))],
                        1) / n[:, None]
    shift = np.clip(np.rint(centroid), -half, half)
    use_epi = config.epipolar
    lines = epipolar_tangents(cam_t, cam_s, txy + shift, start + shift) if use_epi else None
    r = match(T, S, txy + shift, start + shift, epipolar=lines,
              weights=own.weights(txy + shift, half, trimmed=trimmed), config=config.lsm,
              prefiltered=True)
    x, y = -shift[:, 0], -shift[:, 1]
    a, q = r.params, r.quadratic
    back = np.stack([a[:, 0] + a[:, 1] * x + a[:, 2] * y + q[:, 0] * x * x + q[:, 1] * x * y
                     + q[:, 2] * y * y,
                     a[:, 3] + a[:, 4] * x + a[:, 5] * y + q[:, 3] * x * x + q[:, 4] * x * y
                     + q[:, 5] * y * y], 1)
    if use_epi:
        ok = np.isfinite(back).all(1)
        line = np.full((len(txy), 3), np.nan)
        if ok.any():
            line[ok] = epipolar_tangents(cam_t, cam_s, txy[ok], back[ok])
        back = back - line[:, :2] * (np.einsum("nk,nk->n", line[:, :2], back) + line[:, 2])[:, None]
    return r._replace(xy=back)


def _surface_pixels(labels: np.ndarray, image_shape, config: SurfaceConfig):
    """The surface label of every template pixel (that of its nearest grid point), and where
    the patches may weigh pixels: inside the measured surface, less ``occlusion_trim_px``."""
    g = config.grid
    H, W = image_shape
    yy, xx = np.mgrid[0:H, 0:W]
    pixels = labels[np.minimum((yy + g // 2) // g, labels.shape[0] - 1),
                    np.minimum((xx + g // 2) // g, labels.shape[1] - 1)]
    inside = pixels >= 0
    if config.occlusion_trim_px > 0:
        inside = ndimage.binary_erosion(inside, iterations=config.occlusion_trim_px)
    return pixels, inside


def _on_local_surface(rig: Rig, tpl: int, cams: list[int], matches: _Matches, points: _Points,
                      grid_shape, max_jump_px: float) -> np.ndarray:
    """Step 7: local consistency.  Which points (N,) lie near the median depth of their 5x5
    grid neighbours (a lone point does): moved along its template ray to that depth, the point
    projects within ``max_jump_px`` of where it projects now, in every search camera that
    matched it.  A disparity, not a distance, so that the test does not depend on the
    scene's size (a scene and rig twice as large give the same images)."""
    ki, kj = matches.ki, matches.kj
    z = _depth_grid(rig[tpl], matches, points, grid_shape)
    zp = np.pad(z, 2, constant_values=np.nan)
    d = np.arange(-2, 3)
    nb = zp[(ki + 2)[:, None, None] + d[None, :, None], (kj + 2)[:, None, None] + d[None, None, :]]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # lone points: all-NaN windows
        med = np.nanmedian(nb.reshape(len(ki), -1), axis=1)
    X = points.res.xyz
    o = rig[tpl].centre
    moved = o + (X - o) * (med / z[ki, kj])[:, None]  # depth along the axis scales along a ray
    jump = np.zeros(len(ki))
    for c in cams:
        seen = np.isfinite(matches.xy[c, :, 0])
        with np.errstate(invalid="ignore"):
            step = np.linalg.norm(rig[c].project(moved) - rig[c].project(X), axis=1)
        jump = np.where(seen & (step > jump), step, jump)
    return ~(jump > max_jump_px)


def _cloud(template: np.ndarray, cams: list[int], matches: _Matches, points: _Points,
           ok: np.ndarray, g: int, rejected: dict[str, int]) -> Cloud:
    """Step 8: the accepted points with their precision, quality and template grey value."""
    seen = np.isfinite(matches.xy[cams, :, 0])
    ncc_min = np.nanmin(np.where(seen, matches.ncc, np.nan), axis=0)  # every point has a camera
    grey = template[matches.ki * g, matches.kj * g].astype(np.float64)
    n_views = np.isfinite(matches.xy[..., 0]).sum(0)
    return Cloud(points.res.xyz[ok], matches.xy[:, ok], points.res.cov[ok], points.residual[ok],
                 ncc_min[ok], grey[ok], n_views[ok], points.res.sigma0[ok], dict(rejected))
