"""Peers the benchmarks run beside ours on the same data in the same process.

OpenCV's pyramidal Lucas-Kanade (beside least squares matching, section
2.2), OpenCV's semi-global block matching on a rectified pair (beside the
dense surface, section 2.2) and aniposelib's bundle adjustment (beside the
reference-bar calibration, section 2.1).  The peers are optional: they are
imported where used (the ``bench`` extra installs them).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import NamedTuple

import numpy as np

from ..camera import Camera, Rig
from ..errors import check_array
from ..rotations import matrix_from_rotvec

__all__ = ["AniposeResult", "anipose_bundle_adjust", "lucas_kanade", "sgbm_cloud"]


def lucas_kanade(template, search, template_xy, start, max_level: int):
    """OpenCV's pyramidal Lucas-Kanade, 13x13, translation only, from given starts.

    Parameters
    ----------
    template, search : ndarray of uint8, shape (H, W)
    template_xy, start : ndarray, shape (N, 2)
        Points in ``template`` and their starting positions in ``search``.
    max_level : int
        Pyramid levels above the image (0: no pyramid).

    Returns
    -------
    xy : ndarray, shape (N, 2)
    ok : ndarray of bool, shape (N,)
        OpenCV's status flag.
    """
    import cv2

    txy = check_array("template_xy", template_xy, ("N", 2))
    start = check_array("start", start, (len(txy), 2))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(
        template, search, txy.astype(np.float32).reshape(-1, 1, 2),
        start.astype(np.float32).reshape(-1, 1, 2), winSize=(13, 13), maxLevel=max_level,
        criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    return p1.reshape(-1, 2).astype(np.float64), st.ravel() == 1


def sgbm_cloud(rig: Rig, images, left: int, centre: int) -> np.ndarray:
    """OpenCV StereoSGBM on the rectified pair of two cameras, as world points.

    Parameters
    ----------
    rig : Rig
        In the images' coordinates (fields: pixels twice as tall as wide).
    images : sequence of ndarray of uint8, shape (H, W)
        One image per camera of ``rig``.
    left, centre : int
        The pair: ``left`` is SGBM's left image.

    Returns
    -------
    ndarray, shape (N, 3)
        World points of the valid disparities (metres).
    """
    import cv2

    cl, cc = rig[left], rig[centre]
    R = cc.R @ cl.R.T  # left camera -> center camera
    T = cc.t - R @ cl.t
    size = (cl.width, cl.height)
    # fields have pixels twice as tall as wide: rectify to square pixels of the
    # horizontal resolution (the frame's size), as one would for SGBM
    out_size = (cl.width, int(round(cl.height * cl.fx / cl.fy)))
    K1, K2 = np.array(cl.K), np.array(cc.K)
    D1, D2 = np.array(cl.dist).reshape(1, 5), np.array(cc.dist).reshape(1, 5)
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, D1, K2, D2, size, np.array(R),
                                                np.array(T).reshape(3, 1), alpha=0,
                                                newImageSize=out_size)
    m1 = cv2.initUndistortRectifyMap(K1, D1, R1, P1, out_size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(K2, D2, R2, P2, out_size, cv2.CV_32FC1)
    a = cv2.remap(images[left], *m1, cv2.INTER_LINEAR)
    b = cv2.remap(images[centre], *m2, cv2.INTER_LINEAR)
    # disparities of the walking volume: f B / Z for Z in 2..6 m
    f = P1[0, 0]
    B = np.linalg.norm(T)
    dmin = int(np.floor(f * B / 6.0 / 16)) * 16
    num = int(np.ceil((f * B / 2.0 - dmin) / 16)) * 16
    block = 5
    sgbm = cv2.StereoSGBM_create(minDisparity=dmin, numDisparities=num, blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 disp12MaxDiff=1, mode=cv2.STEREO_SGBM_MODE_HH)
    # SGBM leaves a left border of min + num disparities unmatched: pad it away
    pad = dmin + num
    a = cv2.copyMakeBorder(a, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    b = cv2.copyMakeBorder(b, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    disp = sgbm.compute(a, b).astype(np.float32)[:, pad:] / 16.0
    pts = cv2.reprojectImageTo3D(disp, Q)
    valid = disp > dmin
    Xr = pts[valid].astype(np.float64)  # rectified left-camera frame
    Xl = Xr @ R1  # R1^T applied to row vectors: back to the left camera frame
    return (Xl - cl.t) @ cl.R  # R^T (X - t): world


class AniposeResult(NamedTuple):
    """aniposelib's calibration (:func:`anipose_bundle_adjust`).

    rig : Rig or None
        Scaled to the bar length; ``None`` when aniposelib is not importable.
    error : float or None
        Its final reprojection error as it reports it.
    note : str or None
        Why there is no rig.
    """

    rig: Rig | None
    error: float | None
    note: str | None


@contextmanager
def _as_numpy_global_stream(rng: np.random.RandomState) -> Iterator[None]:
    """Run a block that draws from NumPy's legacy global generator on ``rng``'s stream.

    aniposelib samples with ``np.random.random`` and ``np.random.choice`` and
    takes no generator: the global generator is given ``rng``'s state for the
    block, ``rng`` takes the state the block left, and the caller's global
    state is put back, so nothing outside the block sees a change.
    """
    saved = np.random.get_state()  # noqa: NPY002
    np.random.set_state(rng.get_state())  # noqa: NPY002
    try:
        yield
    finally:
        rng.set_state(np.random.get_state())  # noqa: NPY002
        np.random.set_state(saved)  # noqa: NPY002


def anipose_bundle_adjust(initial: Rig, xy, length: float, *,
                          rng: np.random.RandomState) -> AniposeResult:
    """aniposelib's iterative bundle adjustment from given cameras, scaled by the bar.

    Parameters
    ----------
    initial : Rig
        Starting cameras (their distortion is started at zero).
    xy : ndarray, shape (C, P, 2, 2)
        Both bar targets of P positions in every camera, NaN where unseen
        (``BarObservations.xy``).
    length : float
        Bar length: the adjusted rig is scaled so that the mean
        triangulated bar has this length.
    rng : numpy.random.RandomState
        The stream aniposelib's point sampling draws from (a legacy
        ``RandomState``, since aniposelib draws from NumPy's global one).

    Returns
    -------
    AniposeResult
    """
    try:
        from aniposelib.cameras import Camera as ACamera
        from aniposelib.cameras import CameraGroup
    except ImportError as e:
        return AniposeResult(None, None,
                             f"aniposelib not importable ({e}); pip install --no-deps aniposelib")
    C = len(initial)
    obs = check_array("xy", xy, (C, "P", 2, 2))
    cams = [ACamera(matrix=np.array(c.K), dist=np.zeros(5), size=c.size,
                    rvec=np.array(c.rotvec), tvec=np.array(c.tvec), name=c.name) for c in initial]
    group = CameraGroup(cams)
    p2d = obs.reshape(C, -1, 2).copy()  # both targets of a position as two points
    with _as_numpy_global_stream(rng):
        err = group.bundle_adjust_iter(p2d, verbose=False)
    p3 = group.triangulate(p2d).reshape(-1, 2, 3)
    L = np.linalg.norm(p3[:, 0] - p3[:, 1], axis=1)
    scale = length / np.nanmean(L)
    rig = Rig(tuple(Camera.from_matrices(c.get_name(), initial[i].size, c.get_camera_matrix(),
                                         np.asarray(c.get_distortions(), float).ravel()[:5],
                                         matrix_from_rotvec(np.ravel(c.get_rotation())),
                                         np.asarray(c.get_translation(), float) * scale)
                    for i, c in enumerate(group.cameras)))
    return AniposeResult(rig, float(err), None)
