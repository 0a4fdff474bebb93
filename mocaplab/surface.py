"""Dense multi-image surface measurement from a few seed points (the paper, section 2.2).

The center (template) image is divided into the Voronoi regions of the seed
points.  From each seed the matcher grows through its region: every new grid
point starts from a matched neighbour's position and affine parameters
(D'Apuzzo 1998), and least squares matching (:mod:`mocaplab.lsm`) refines
it.  The growth runs as a wavefront over all regions at once, so the kernel
works on large batches; a point only grows from a neighbour of its own seed's
region.  A point that fails is tried again with a bigger patch, and holes
left at the end are closed by growing from every direction around them,
across region borders.  Each search image is matched independently; the
matches are merged by template position into triplets (pairs are kept and
flagged) and turned into 3-D points by forward intersection.

Convention: images and cameras are those of the processed images (a field
of an interlaced frame, with ``Rig.field``); ``xy`` arrays are (C, N, 2) with
NaN where a camera has no match.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy import ndimage

from .camera import Rig
from .errors import ConfigError, ShapeError
from .geometry import epipolar_tangents, intersect
from .images import ncc as patch_ncc
from .lsm import LSMConfig, match, prefilter
from .progress import progress_bar

__all__ = ["Cloud", "Seeds", "SurfaceConfig", "auto_seeds", "grow", "measure",
           "refine_seeds", "voronoi_regions"]


@dataclass(frozen=True)
class SurfaceConfig:
    grid: int = 1                # spacing of the matching grid in the template image, pixels
    # second-order patches: on a curved body an affine patch is biased (see mocaplab.lsm)
    lsm: LSMConfig = field(default_factory=lambda: LSMConfig(model="quadratic"))
    retry_patch: int = 19        # adaptive step: a failed point is tried with this patch
    min_ncc: float = 0.85        # a match is good when its NCC and precision pass
    max_std_px: float = 0.25     # largest accepted shift standard deviation
    epipolar: bool = True        # constrain matches to the epipolar lines (needs a rig)
    max_residual_px: float = 1.0  # forward intersection: reject larger image residuals
    mask_patches: bool = False   # match only the masked (person) part of each template patch
    patch_mask_erosion: int = 0  # with mask_patches: pixels trimmed off the mask's border for
    #                              the patches (a background-subtraction mask runs wide)
    back_check_px: float | None = None  # match back from each search image: reject points
    #                                     that do not return within this many pixels
    occlusion_pass: bool = True  # rematch points whose patch crosses a depth discontinuity or
    #                              the silhouette, with only their own surface's pixels
    occlusion_jump_px: float = 8.0  # depth step between neighbouring grid points that splits two
    #                                 surfaces, in footprints of a grid step (depth * grid / focal)
    occlusion_min_ncc: float = 0.5  # NCC accepted there (over fewer, often plainer pixels)
    occlusion_trim_px: int = 0   # also leave out this many pixels along the measured surface's
    #                              border there: fewer points at the silhouette, far fewer
    #                              outliers (see the README's surface benchmark)
    max_depth_jump: float = 0.005  # reject points this far (metres, along the template ray)
    #                                from the median depth of their 5x5 grid neighbours
    n_seeds: int = 20            # automatic seeds
    # with more than three cameras: the template camera is matched against these cameras,
    # or by default against the n_search whose viewing directions are nearest its own
    search_cameras: tuple | None = None
    n_search: int = 2
    depth_range: tuple = (1.5, 7.0)  # metres from the template camera, for the seed search
    seed_min_ncc: float = 0.9
    max_waves: int = 10000


@dataclass(frozen=True)
class Seeds:
    """Seed points: template positions (K, 2) and their matches (C - 1, K, 2) in every other
    camera, in camera order without the template (NaN in cameras not searched)."""

    template: np.ndarray
    search: np.ndarray


@dataclass(frozen=True)
class Cloud:
    """A measured surface.

    Attributes
    ----------
    xyz : ndarray, shape (N, 3)
        3-D points, world coordinates (metres).
    xy : ndarray, shape (C, N, 2)
        Image coordinates in every camera (NaN where unmatched).
    std : ndarray, shape (N, 3)
        Propagated standard deviations of the coordinates (metres).
    residual : ndarray, shape (N,)
        Largest image residual of the intersection, pixels.
    ncc : ndarray, shape (N,)
        Smallest normalised cross-correlation over the point's matches.
    grey : ndarray, shape (N,)
        Grey value of the template image at the point.
    n_views : ndarray of int, shape (N,)
        3 for a triplet, 2 for a pair (with three cameras).
    """

    xyz: np.ndarray
    xy: np.ndarray
    std: np.ndarray
    residual: np.ndarray
    ncc: np.ndarray
    grey: np.ndarray
    n_views: np.ndarray

    def __len__(self) -> int:
        return len(self.xyz)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ("xyz", "xy", "std", "residual", "ncc", "grey",
                                              "n_views")}

    @classmethod
    def from_arrays(cls, d) -> Cloud:
        return cls(**{k: np.asarray(d[k]) for k in ("xyz", "xy", "std", "residual", "ncc",
                                                     "grey", "n_views")})


# -- seeds ------------------------------------------------------------------------------------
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


def _good(r, cfg: SurfaceConfig) -> np.ndarray:
    return r.success & (r.ncc >= cfg.min_ncc) & (np.max(r.std_xy, axis=1) <= cfg.max_std_px)


def refine_seeds(images, rig: Rig | None, template_xy, search_xy, *, template: int | None = None,
                 config: SurfaceConfig = SurfaceConfig()) -> tuple[Seeds, np.ndarray]:
    """Refine approximate seed positions (clicked or detected) by LSM.

    Parameters
    ----------
    images : sequence of C images (H, W)
    rig : Rig or None
        Cameras for the epipolar constraint (``config.epipolar``); None matches freely.
    template_xy : array_like, shape (K, 2)
    search_xy : array_like, shape (C - 1, K, 2)
        Approximations in the other cameras, in camera order without the template.

    Returns
    -------
    seeds : Seeds
        Refined positions (the template positions are kept); NaN for cameras
        that are not search cameras (:func:`search_cameras`).
    good : ndarray of bool, shape (K,)
        Seeds matched well in every search camera.
    """
    C = len(images)
    tpl = C // 2 if template is None else template
    others = [c for c in range(C) if c != tpl]
    t = np.asarray(template_xy, dtype=np.float64).reshape(-1, 2)
    s = np.asarray(search_xy, dtype=np.float64).reshape(len(others), -1, 2)
    out = np.full_like(s, np.nan)
    good = np.ones(len(t), bool)
    T = prefilter(images[tpl])
    for c in search_cameras(rig, tpl, config=config, n_cameras=C):
        j = others.index(c)
        lines = (epipolar_tangents(rig[tpl], rig[c], t, s[j])
                 if config.epipolar and rig is not None else None)
        r = match(T, prefilter(images[c]), t, s[j], epipolar=lines, prefiltered=True,
                  config=config.lsm)
        ok = _good(r, config) & (r.ncc >= config.seed_min_ncc)
        out[j] = np.where(ok[:, None], r.xy, np.nan)
        good &= ok
    return Seeds(t, out), good


def auto_seeds(images, rig: Rig, mask=None, *, template: int | None = None,
               config: SurfaceConfig = SurfaceConfig(), rng=0) -> Seeds:
    """About ``n_seeds`` seeds spread over the masked template image, found without clicks.

    Corners (Shi-Tomasi) in the template are searched along their epipolar
    curves in each search image (NCC over the depth range), refined by
    constrained LSM, kept when both matches are good and the triplet
    intersects, and thinned by farthest-point sampling.
    """
    C = len(images)
    tpl = C // 2 if template is None else template
    others = [c for c in range(C) if c != tpl]
    img = np.asarray(images[tpl])
    m8 = None if mask is None else np.asarray(mask, np.uint8) * 255
    half = config.lsm.patch // 2
    corners = cv2.goodFeaturesToTrack(img.astype(np.uint8), maxCorners=40 * config.n_seeds,
                                      qualityLevel=0.01, minDistance=max(4, half),
                                      mask=m8, blockSize=7)
    if corners is None:
        return Seeds(np.zeros((0, 2)), np.zeros((len(others), 0, 2)))
    t = corners.reshape(-1, 2).astype(np.float64)
    H, W = img.shape
    inside = ((t[:, 0] > 3 * half) & (t[:, 0] < W - 3 * half) & (t[:, 1] > 3 * half)
              & (t[:, 1] < H - 3 * half))
    t = t[inside]
    cam = rig[tpl]
    xn = cam.pixel_to_normalized(t)
    d = np.concatenate([xn, np.ones((len(t), 1))], 1) @ cam.R
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmpl = _patches(img, t, half)
    chosen = search_cameras(rig, tpl, config=config)
    approx = np.full((len(others), len(t), 2), np.nan)
    for c in chosen:
        # candidate positions along the epipolar curve, about one pixel apart
        dmin, dmax = config.depth_range
        n_steps = 400
        depths = dmin * (dmax / dmin) ** np.linspace(0, 1, n_steps)
        X = cam.centre + depths[None, :, None] * d[:, None, :]
        p = rig[c].project(X.reshape(-1, 3)).reshape(len(t), n_steps, 2)
        best = np.full((len(t), 2), np.nan)
        score = np.full(len(t), -1.0)
        sc = np.asarray(images[c])
        for k in range(0, n_steps, 2):
            q = p[:, k]
            ok = np.isfinite(q).all(1) & (q[:, 0] > half + 2) & (q[:, 0] < W - half - 3) & \
                (q[:, 1] > half + 2) & (q[:, 1] < H - half - 3)
            if not ok.any():
                continue
            val = np.full(len(t), -1.0)
            val[ok] = np.nan_to_num(patch_ncc(tmpl[ok], _patches(sc, q[ok], half)), nan=-1.0)
            better = val > score
            score[better] = val[better]
            best[better] = q[better]
        approx[others.index(c)] = best
    seeds, good = refine_seeds(images, rig, t, approx, template=tpl, config=config)
    if good.sum() == 0:
        return Seeds(np.zeros((0, 2)), np.zeros((len(others), 0, 2)))
    xy = np.full((C, good.sum(), 2), np.nan)
    xy[tpl] = seeds.template[good]
    for j, c in enumerate(others):
        xy[c] = seeds.search[j, good]
    res = intersect(rig, xy)
    ok = res.success & (np.nanmax(res.residual_norm, axis=0) < config.max_residual_px)
    tk, sk = seeds.template[good][ok], seeds.search[:, good][:, ok]
    pick = _farthest(tk, config.n_seeds, rng)
    return Seeds(tk[pick], sk[:, pick])


def _patches(img, xy, half):
    xi = np.rint(xy).astype(int)
    d = np.arange(-half, half + 1)
    return np.asarray(img, np.float64)[xi[:, 1, None, None] + d[None, :, None],
                                        xi[:, 0, None, None] + d[None, None, :]]


def _farthest(xy, k, rng):
    """Indices of k points spread by farthest-point sampling."""
    n = len(xy)
    if n <= k:
        return np.arange(n)
    g = np.random.default_rng(rng)
    chosen = [int(g.integers(n))]
    dist = np.linalg.norm(xy - xy[chosen[0]], axis=1)
    for _ in range(k - 1):
        j = int(np.argmax(dist))
        chosen.append(j)
        dist = np.minimum(dist, np.linalg.norm(xy - xy[j], axis=1))
    return np.array(chosen)


# -- regions and growth --------------------------------------------------------------------------
def voronoi_regions(shape, seeds_xy, mask=None) -> np.ndarray:
    """Label image (H, W) of the nearest seed (0..K-1), -1 outside the mask."""
    H, W = shape
    marker = np.ones((H, W), bool)
    xi = np.clip(np.rint(np.asarray(seeds_xy)).astype(int), 0, [W - 1, H - 1])
    ids = np.full((H, W), -1)
    marker[xi[:, 1], xi[:, 0]] = False
    ids[xi[:, 1], xi[:, 0]] = np.arange(len(xi))
    _, (iy, ix) = ndimage.distance_transform_edt(marker, return_indices=True)
    labels = ids[iy, ix]
    if mask is not None:
        labels = np.where(mask, labels, -1)
    return labels


_STEPS = ((0, 1), (0, -1), (1, 0), (-1, 0))  # (dy, dx) in grid units: horizontal first


def grow(template, search, seeds_t, seeds_s, regions, *, cameras=(None, None),
         config: SurfaceConfig = SurfaceConfig(), progress=False):
    """Match the template grid into one search image by region growing from the seeds.

    Returns
    -------
    xy : ndarray, shape (Hg, Wg, 2)
        Matched search positions on the template grid (NaN where unmatched);
        grid point (i, j) is template pixel (j * grid, i * grid).
    ncc : ndarray, shape (Hg, Wg)
    """
    g = config.grid
    T = prefilter(template)
    S = prefilter(search)
    H, W = np.asarray(template).shape
    Hg, Wg = (H + g - 1) // g, (W + g - 1) // g
    reg = regions[::g, ::g]
    xy = np.full((Hg, Wg, 2), np.nan)
    aff = np.zeros((Hg, Wg, 4))
    ncc = np.full((Hg, Wg), np.nan)
    tried = np.zeros((Hg, Wg), np.int8)
    cam_t, cam_s = cameras
    use_epi = config.epipolar and cam_t is not None and cam_s is not None

    weights = None
    if config.mask_patches:
        weights = regions >= 0
        if config.patch_mask_erosion > 0:
            weights = ndimage.binary_erosion(weights, iterations=config.patch_mask_erosion)

    def run(pts, start, a, cfg):
        txy = pts[:, ::-1].astype(np.float64) * g
        lines = epipolar_tangents(cam_t, cam_s, txy, start) if use_epi else None
        return match(T, S, txy, start, affine=a, epipolar=lines, template_mask=weights,
                     config=cfg, prefiltered=True)

    # seeds: match at their grid point from the seed's search position
    si = np.rint(np.asarray(seeds_t) / g).astype(int)[:, ::-1]
    ok = np.isfinite(seeds_s).all(1) & (si[:, 0] >= 0) & (si[:, 0] < Hg) & (si[:, 1] >= 0) \
        & (si[:, 1] < Wg)
    si, ss = si[ok], np.asarray(seeds_s)[ok] + (si[ok][:, ::-1] * g - np.asarray(seeds_t)[ok])
    if len(si):
        r = run(si, ss, np.tile([1.0, 0, 0, 1.0], (len(si), 1)), config.lsm)
        good = _good(r, config)
        for (i, j), p, a, n, gd in zip(si, r.xy, r.params[:, [1, 2, 4, 5]], r.ncc, good,
                                       strict=True):
            if gd:
                xy[i, j], aff[i, j], ncc[i, j] = p, a, n
    inside = reg >= 0

    def wave(cross_regions: bool, cfg: LSMConfig, level: int) -> int:
        """One wavefront: every untried point next to a match, from that match."""
        matched = np.isfinite(xy[..., 0])
        cand_pts, cand_start, cand_aff = [], [], []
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
            child = par & ~matched & inside & (tried < level)
            if not cross_regions:
                child &= ~taken
            if not cross_regions:
                child &= same
            ci, cj = np.nonzero(child)
            if not len(ci):
                continue
            taken[ci, cj] = True
            pi, pj = ci - dy, cj - dx
            A = aff[pi, pj]
            off = np.stack([dx * g * A[:, 0] + dy * g * A[:, 1],
                            dx * g * A[:, 2] + dy * g * A[:, 3]], 1)
            cand_pts.append(np.stack([ci, cj], 1))
            cand_start.append(xy[pi, pj] + off)
            cand_aff.append(A)
        if not cand_pts:
            return 0
        pts = np.concatenate(cand_pts)
        r = run(pts, np.concatenate(cand_start), np.concatenate(cand_aff), cfg)
        good = _good(r, config)
        if cross_regions:
            # a hole point tried from several sides keeps its best match
            key = pts[:, 0] * Wg + pts[:, 1]
            score = np.where(good, r.ncc, -np.inf)
            order = np.lexsort((-score, key))
            first = np.ones(len(order), bool)
            first[1:] = key[order][1:] != key[order][:-1]
            best = np.zeros(len(pts), bool)
            best[order[first]] = True
            good &= best
        tried[pts[:, 0], pts[:, 1]] = level
        gi, gj = pts[good, 0], pts[good, 1]
        xy[gi, gj] = r.xy[good]
        aff[gi, gj] = r.params[good][:, [1, 2, 4, 5]]
        ncc[gi, gj] = r.ncc[good]
        return int(good.sum())

    bar = progress_bar(total=int(inside.sum()), desc="matching", disable=not progress)
    stages = [(False, config.lsm, 1),  # inside the seed regions
              (False, replace(config.lsm, patch=config.retry_patch), 2),  # adapt: bigger patch
              (True, config.lsm, 3)]   # holes: from every direction, across regions
    for cross, cfg, level in stages:
        for _ in range(config.max_waves):
            n = wave(cross, cfg, level)
            bar.update(n)
            if n == 0:
                # untried points next to failures have no matched neighbour yet: done
                break
    bar.close()
    return xy, ncc




def depth_segments(z: np.ndarray, jump) -> np.ndarray:
    """Label the surfaces of a depth grid: the connected pieces of small depth steps.

    Two 4-neighbours belong to one surface when their depths differ by at most
    ``jump``; a surface is a connected component of that relation.

    Parameters
    ----------
    z : ndarray, shape (H, W)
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
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    z = np.asarray(z, dtype=np.float64)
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


def _occlusion_pass(images, rig, tpl, others, xy_all, ncc_pts, grid_ij, xyz, ok, grid_shape, *,
                    config):
    """Rematch the points whose template patch reaches another surface or the background.

    The first pass's depths split the template grid into surfaces
    (:func:`depth_segments`); a point whose patch holds grid points of another
    surface, or none, is matched again from its first-pass position with only
    its own surface's pixels weighted, so an arm in front of the torso or the
    background beside a limb no longer pulls the patch (optionally without the
    outermost ``occlusion_trim_px`` pixels of the measured surface, where a
    surface curving away from the camera is seen at grazing angles).  Points
    whose new match fails the quality tests lose that camera.  Returns the new
    image coordinates (C, N, 2) and NCCs (search cameras, N).
    """
    ki, kj = grid_ij
    g = config.grid
    z = np.full(grid_shape, np.nan)
    z[ki[ok], kj[ok]] = rig[tpl].world_to_camera(xyz[ok])[:, 2]
    footprint = z * g / rig[tpl].fx  # metres per grid step across the line of sight
    labels = depth_segments(z, config.occlusion_jump_px * footprint)
    r = max(config.lsm.patch // 2 // g, 1)
    size = 2 * r + 1
    mixed = ndimage.maximum_filter(labels, size) != ndimage.minimum_filter(labels, size)
    own = labels[ki, kj]
    redo = ok & mixed[ki, kj] & (own >= 0)
    H, W = np.asarray(images[tpl]).shape
    yy, xx = np.mgrid[0:H, 0:W]
    full = labels[np.minimum((yy + g // 2) // g, grid_shape[0] - 1),
                  np.minimum((xx + g // 2) // g, grid_shape[1] - 1)]  # nearest grid point
    inside = full >= 0
    if config.occlusion_trim_px > 0:
        inside = ndimage.binary_erosion(inside, iterations=config.occlusion_trim_px)
    out, ncc_out = xy_all.copy(), ncc_pts.copy()
    T = prefilter(images[tpl])
    for j, c in enumerate(others):
        S = prefilter(images[c])
        for lab in np.unique(own[redo]):
            idx = np.nonzero(redo & (own == lab) & np.isfinite(xy_all[c, :, 0]))[0]
            if not len(idx):
                continue
            txy, start = xy_all[tpl, idx], xy_all[c, idx]
            lines = epipolar_tangents(rig[tpl], rig[c], txy, start) if config.epipolar else None
            res = match(T, S, txy, start, epipolar=lines, template_mask=(full == lab) & inside,
                        config=config.lsm, prefiltered=True)
            good = _good(res, replace(config, min_ncc=config.occlusion_min_ncc))
            out[c, idx[good]] = res.xy[good]
            out[c, idx[~good]] = np.nan
            ncc_out[j, idx] = np.where(good, res.ncc, np.nan)
    return out, ncc_out


def measure(images, rig: Rig, *, mask=None, seeds: Seeds | None = None,
            template: int | None = None, config: SurfaceConfig = SurfaceConfig(),
            progress: bool = False) -> Cloud:
    """Dense surface of one multi-camera image set.

    Parameters
    ----------
    images : sequence of C images (H, W) (fields, for interlaced video)
    rig : Rig
        Cameras in the images' coordinates (``Rig.field`` for fields).
    mask : ndarray of bool, shape (H, W), optional
        Where to match in the template image (e.g. the person).
    seeds : Seeds, optional
        Default: :func:`auto_seeds`.
    template : int, optional
        The template camera (default the middle one).  It is matched against
        :func:`search_cameras` (with three cameras, both others).

    Returns
    -------
    Cloud
        Image coordinates are NaN in cameras that were not searched.
    """
    C = len(images)
    if C != len(rig):
        raise ShapeError(f"images: expected {len(rig)} images for the rig, got {C}")
    tpl = C // 2 if template is None else template
    others = [c for c in range(C) if c != tpl]
    H, W = np.asarray(images[tpl]).shape
    if mask is None:
        mask = np.ones((H, W), bool)
    if seeds is None:
        seeds = auto_seeds(images, rig, mask, template=tpl, config=config)
    regions = voronoi_regions((H, W), seeds.template, mask)
    g = config.grid
    grids = []
    nccs = []
    every = others
    others = search_cameras(rig, tpl, config=config)
    for c in others:
        xy, ncc = grow(images[tpl], images[c], seeds.template, seeds.search[every.index(c)],
                       regions, cameras=(rig[tpl], rig[c]), config=config, progress=progress)
        grids.append(xy)
        nccs.append(ncc)
    Hg, Wg = grids[0].shape[:2]
    ii, jj = np.mgrid[0:Hg, 0:Wg]
    matched = np.stack([np.isfinite(x[..., 0]) for x in grids])
    keep = matched.any(axis=0) & (regions[::g, ::g] >= 0)
    ki, kj = ii[keep], jj[keep]
    N = len(ki)
    xy_all = np.full((C, N, 2), np.nan)
    xy_all[tpl] = np.stack([kj * g, ki * g], 1).astype(np.float64)
    for j, c in enumerate(others):
        xy_all[c] = grids[j][ki, kj]
    if config.back_check_px is not None:
        # left-right consistency: the match, matched back into the template, must come home
        back_cfg = replace(config.lsm, model="affine")
        for c in others:
            seen = np.isfinite(xy_all[c, :, 0])
            if not seen.any():
                continue
            r = match(images[c], images[tpl], xy_all[c, seen], xy_all[tpl, seen],
                      config=back_cfg)
            home = r.success & (np.linalg.norm(r.xy - xy_all[tpl, seen], axis=1)
                                <= config.back_check_px)
            idx = np.nonzero(seen)[0]
            xy_all[c, idx[~home]] = np.nan
        two = np.isfinite(xy_all[..., 0]).sum(0) >= 2
        xy_all, ki, kj = xy_all[:, two], ki[two], kj[two]
    ncc_pts = np.stack([n[ki, kj] for n in nccs])  # (search cameras, N)
    res = intersect(rig, xy_all)
    resid = np.nanmax(res.residual_norm, axis=0)
    ok = res.success & (resid <= config.max_residual_px)
    if config.occlusion_pass and ok.any():
        xy_all, ncc_pts = _occlusion_pass(images, rig, tpl, others, xy_all, ncc_pts, (ki, kj),
                                          res.xyz, ok, (Hg, Wg), config=config)
        two = np.isfinite(xy_all[..., 0]).sum(0) >= 2
        xy_all, ncc_pts, ki, kj = xy_all[:, two], ncc_pts[:, two], ki[two], kj[two]
        res = intersect(rig, xy_all)
        resid = np.nanmax(res.residual_norm, axis=0)
        ok = res.success & (resid <= config.max_residual_px)
    if config.max_depth_jump is not None and ok.any():
        # local consistency: a point must sit on the surface its neighbours describe
        z = np.full((Hg, Wg), np.nan)
        z[ki[ok], kj[ok]] = rig[tpl].world_to_camera(res.xyz[ok])[:, 2]
        zp = np.pad(z, 2, constant_values=np.nan)
        d = np.arange(-2, 3)
        nb = zp[(ki + 2)[:, None, None] + d[None, :, None], (kj + 2)[:, None, None] + d[None, None, :]]
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # lone points: all-NaN windows
            med = np.nanmedian(nb.reshape(len(ki), -1), axis=1)
        ok &= ~(np.abs(z[ki, kj] - med) > config.max_depth_jump)
    seen = np.isfinite(xy_all[others, :, 0])
    ncc_min = np.nanmin(np.where(seen, ncc_pts, np.nan), axis=0)  # every point has a camera
    grey = np.asarray(images[tpl])[ki * g, kj * g].astype(np.float64)
    n_views = np.isfinite(xy_all[..., 0]).sum(0)
    return Cloud(res.xyz[ok], xy_all[:, ok], res.std[ok], resid[ok], ncc_min[ok], grey[ok],
                 n_views[ok])
