"""Silhouette observations: outline rays grazing the model's surface (mocaplab.fitting.silhouettes)."""

import cv2
import numpy as np
import pytest

from data_synth.cameras import look_at
from mocaplab.body.mesh import isosurface
from mocaplab.body.model import default_model
from mocaplab.camera import Camera
from mocaplab.errors import ShapeError
from mocaplab.fitting import BodyState, FitConfig, FrameObservations, body_parameters, fit
from mocaplab.fitting.observations import Pose
from mocaplab.fitting.silhouettes import (
    NEWTON,
    Silhouettes,
    _newton_maxima,
    mask_distances,
    outline_points,
    ray_maxima,
    segment_rays,
    silhouettes_from_masks,
)
from mocaplab.fitting.solve import _Problem


@pytest.fixture(scope="module")
def model():
    return default_model()


def camera(name, centre, target, f=300.0, size=(320, 240)):
    w, h = size
    return Camera.from_matrices(name, size, [[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]],
                                np.zeros(5), *look_at(centre, target))


def rig():
    target = [0.0, 0.0, 1.0]
    return [camera(n, np.array(c, float), target) for n, c in
            (("front", [3.5, 0.0, 1.2]), ("left", [0.3, 3.5, 1.3]), ("back", [-3.4, -0.6, 1.1]),
             ("right", [0.5, -3.5, 1.0]))]


def standing(model):
    sk = model.skeleton
    theta = np.zeros(sk.n_dofs)
    theta[:3] = [0.0, 0.0, 1.0]
    for name, v in (("shoulder_l_abd", 0.8), ("shoulder_r_abd", 0.7), ("elbow_r_flex", 0.5),
                    ("hip_l_flex", 0.3), ("knee_l_flex", 0.4)):
        theta[sk.dof_index(name)] = v
    return theta


def masks_of(model, theta, cams):
    """The model's silhouette in each camera: the union of its parts' isosurfaces (the
    surface the fit takes the body for), their triangles filled."""
    T = model.part_transforms(theta)
    iso = isosurface(model.metaballs(), T, model.threshold, voxel=0.008,
                     groups=[[p] for p in range(len(model.skeleton.parts))])
    out = []
    for cam in cams:
        xy = cam.project(iso.vertices)
        m = np.zeros((cam.height, cam.width), np.uint8)
        tri = np.round(xy[iso.faces] * 16).astype(np.int32)      # 4 fractional bits
        cv2.fillPoly(m, list(tri), 1, lineType=cv2.LINE_8, shift=4)
        out.append(m.astype(bool))
    return out


def test_outline_points_follow_a_discs_edge_and_skip_the_image_border():
    H, W = 200, 300
    y, x = np.mgrid[:H, :W]
    disc = (x - 150.2) ** 2 + (y - 100.7) ** 2 <= 40.3**2
    xy = outline_points(disc, spacing_px=8.0)
    r = np.hypot(xy[:, 0] - 150.2, xy[:, 1] - 100.7)
    assert abs(r.mean() - 40.3) < 0.5 and r.std() < 0.4
    assert abs(len(xy) - 2 * np.pi * 40.3 / 8) <= 2
    cut = (x - 10) ** 2 + (y - 100) ** 2 <= 40**2          # a disc cut by the left border
    xy = outline_points(cut)
    assert len(xy) and xy[:, 0].min() >= 3.0
    assert len(outline_points(np.zeros((50, 50), bool))) == 0
    with pytest.raises(ShapeError, match="mask"):
        outline_points(np.zeros(5))


def test_ray_maxima_find_the_parts_largest_field_against_a_dense_scan(model):
    """The closed-form Newton maximum against 6000 samples along every ray (the slow
    reference), for the outline of the true pose and of another one."""
    theta = standing(model)
    cams = rig()
    sil = silhouettes_from_masks(cams, masks_of(model, theta, cams), spacing_px=12.0)
    other = theta.copy()
    other[model.skeleton.dof_index("elbow_r_flex")] += 0.4
    ts = np.linspace(0.5, 6.0, 6000)
    for th in (theta, other):
        pose = Pose(model, th, np.ones(len(model.skeleton.parts)), model.unit_shape(),
                    np.ones((len(model), 3)))
        part = np.random.default_rng(0).integers(0, len(model.skeleton.parts), len(sil))
        part[::2], _, _, _ = segment_rays(pose, sil.subset(np.arange(0, len(sil), 2)),
                                          outlier=1.0)
        part = np.maximum(part, 0)
        t, X, lnF = ray_maxima(pose, sil, part)
        F, g = pose.part_fields(X, part)
        assert np.allclose(X, sil.origin + t[:, None] * sil.direction)
        tiny = F < 1e-250                                        # underflows in the kernel
        assert np.allclose(lnF[~tiny], np.log(F[~tiny])) and (lnF[tiny] < -570).all()
        live = F > 1e-8                                          # d ln F / dt vanishes
        along = np.einsum("ij,ij->i", g, sil.direction)[live] / F[live]
        assert np.abs(along).max() < 1e-6
        for i in range(0, len(sil), 7):
            P = sil.origin[i] + ts[:, None] * sil.direction[i]
            ref = pose.part_fields(P, np.full(len(ts), part[i]))[0].max()
            assert F[i] >= ref * (1 - 1e-6), (i, F[i], ref)
    # at the true pose every outline ray grazes the model's surface to within the
    # rasterised mask's precision (in pixels at the ray's depth)
    pose = Pose(model, theta, np.ones(len(model.skeleton.parts)), model.unit_shape(),
                np.ones((len(model), 3)))
    _, d, _, t = segment_rays(pose, sil, outlier=0.1)
    px = np.abs(d) / (t * sil.scale)
    assert np.median(px) < 0.7 and np.quantile(px, 0.9) < 1.2


def _newton_reference(A, B, C, logw, iters):
    """The array form of the Newton search (N, K, K temporaries): the slow reference."""
    def log_field(t):
        q = A[:, None] * t[..., None] ** 2 + B[:, None] * t[..., None] + C[:, None]
        dq = 2.0 * A[:, None] * t[..., None] + B[:, None]
        e = -2.0 * q + logw[:, None]
        top = e.max(axis=-1, keepdims=True)
        w = np.exp(e - top)
        F = w.sum(-1)
        g1 = (w * (-2.0 * dq)).sum(-1) / F
        return np.log(F) + top[..., 0], g1, (w * (4.0 * dq * dq - 4.0 * A[:, None])).sum(-1) / F - g1**2

    t = -B / (2.0 * A)
    for _ in range(iters):
        _, g1, g2 = log_field(t)
        step = np.where(g2 < 0, -g1 / np.where(g2 < 0, g2, -1.0), 0.0)
        t = t + np.clip(step, -0.05, 0.05)
    return t, log_field(t)[0]


def test_the_newton_kernel_matches_its_array_form():
    """Random rays of 1-6 overlapping primitives (padding: log weight -inf), so the maxima
    are away from every start and the clipped steps and saddles are exercised."""
    rng = np.random.default_rng(3)
    N, K = 400, 6
    A = rng.uniform(2.0, 60.0, (N, K))
    peak = rng.uniform(1.0, 1.8, (N, K))
    B = -2.0 * A * peak
    C = A * peak**2 + rng.uniform(0.0, 2.0, (N, K))
    logw = rng.normal(0.0, 1.0, (N, K))
    logw[np.arange(K)[None] >= rng.integers(1, K + 1, N)[:, None]] = -np.inf
    with np.errstate(invalid="ignore"):
        t_ref, v_ref = _newton_reference(A, B, C, logw, NEWTON)
    t, v = _newton_maxima(A, B, C, logw, NEWTON)
    live = np.isfinite(logw)
    assert np.abs(t - t_ref)[live].max() < 1e-9
    assert np.abs(v - v_ref)[live].max() < 1e-9
    moved = np.abs(t - (-B / (2 * A)))[live]
    assert (moved > 0.01).mean() > 0.2          # the starts were not already the maxima


def test_a_ray_belongs_to_the_part_it_passes_deepest_into(model):
    """Outline rays of one pose against a model moved off it: each ray's part and signed
    distance against a dense scan of every part's field along it (the slow reference), and
    a ray through a part goes to that part even where another grazes it more closely."""
    theta = standing(model)
    cams = rig()
    sil = silhouettes_from_masks(cams, masks_of(model, theta, cams), spacing_px=10.0)
    moved = theta.copy()
    moved[model.skeleton.dof_index("shoulder_r_abd")] -= 0.25   # the right arm into the rays
    moved[model.skeleton.dof_index("root_ty")] += 0.02
    pose = Pose(model, moved, np.ones(len(model.skeleton.parts)), model.unit_shape(),
                np.ones((len(model), 3)))
    part, d, _, _ = segment_rays(pose, sil, outlier=1.0)
    T = model.threshold
    ts = np.linspace(0.5, 6.0, 4000)
    P = len(model.skeleton.parts)
    through = 0
    for i in range(0, len(sil), 3):
        X = sil.origin[i] + ts[:, None] * sil.direction[i]
        signed = np.empty(P)
        for p in range(P):
            F, _ = pose.part_fields(X, np.full(len(ts), p))
            t0 = ts[int(np.argmax(F))]
            # then 1 um steps around the coarse peak: 5 cm from a part, the first-order
            # distance's denominator changes by a millimetre within one coarse step
            fine = np.linspace(t0 - 0.003, t0 + 0.003, 6001)
            F, g = pose.part_fields(sil.origin[i] + fine[:, None] * sil.direction[i],
                                    np.full(len(fine), p))
            k = int(np.argmax(F))
            Fk = max(F[k], 1e-300)           # far parts underflow: floored as the fit does
            signed[p] = np.log(T / Fk) / max(np.linalg.norm(g[k]) / Fk, 5.0)
        if part[i] < 0:
            continue
        assert part[i] == np.argmin(signed), i
        assert d[i] == pytest.approx(signed.min(), rel=1e-3, abs=2e-5)
        if d[i] < -0.005 and np.sort(np.abs(signed))[0] < -d[i]:
            through += 1          # another part was nearer in absolute terms: the old rule
    assert (d < -0.005).sum() > 10 and through >= 1


def test_silhouette_jacobian_matches_central_differences(model):
    sk = model.skeleton
    g = np.random.default_rng(4)
    theta = standing(model) + np.r_[np.zeros(6), g.normal(0, 0.05, sk.n_dofs - 6)]
    state = BodyState(theta[None], g.uniform(0.95, 1.05, len(sk.parts)),
                      g.uniform(0.95, 1.05, model.n_shape),
                      g.uniform(0.95, 1.05, (len(model), 3)))
    cams = rig()
    masks = masks_of(model, standing(model), cams)
    sil = silhouettes_from_masks(cams, masks, spacing_px=20.0)
    inside = mask_distances(cams, [np.roll(m, 40, axis=1) if i == 1 else m
                                   for i, m in enumerate(masks)])   # camera 1: shifted
    pose = Pose(model, theta, state.scales, state.shape, state.radii)
    part, _, gn, depth = segment_rays(pose, sil, outlier=0.1)
    sil = sil.with_parts(part, gn, depth)
    assert (part >= 0).sum() > 50
    ps = body_parameters(model, state, ["motion", "lengths", "shape", "radii"])
    prob = _Problem(model, [FrameObservations(silhouettes=sil, inside=inside)], ps,
                    FitConfig(limit_sigma=None, smooth_sigma=None, shape_sigma=None,
                              radius_sigma=None, length_sigma=None), state.scales)
    x = ps.pack()
    r, J, types = prob.evaluate(x)
    assert [t[0] for t in types[:2]] == ["silhouettes", "inside"]
    n_rows = types[0][2] + types[1][2]
    J = (J.toarray() if hasattr(J, "toarray") else J)[:n_rows]  # one frame: dense
    assert (r[types[0][2]:n_rows] > 0).sum() > 40          # centres outside the shifted mask
    num = np.zeros_like(J)
    h = 1e-6
    cols = np.r_[:sk.n_dofs + len(sk.parts) + model.n_shape,
                 g.choice(np.arange(sk.n_dofs + len(sk.parts) + model.n_shape, len(x)), 24,
                          replace=False)]
    cols = cols[cols < len(x)]
    J = J[:, cols]
    # the bilinear distance's gradient jumps at pixel edges: differences of a step
    # smaller than a pixel's share of the motion (1e-6 rad moves a centre ~1e-4 px)
    num = num[:, cols]
    for k, i in enumerate(cols):
        e = np.zeros(len(x))
        e[i] = h
        prob._memo = None
        rp = prob.evaluate(x + e)[0][:len(J)]
        prob._memo = None
        rm = prob.evaluate(x - e)[0][:len(J)]
        num[:, k] = (rp - rm) / (2 * h)
    top = types[0][2]
    for block in (slice(0, top), slice(top, n_rows)):
        assert np.abs(num[block]).max() > 1.0
        assert np.allclose(J[block], num[block], atol=1e-4 * np.abs(num[block]).max())


def test_silhouettes_alone_pull_a_misplaced_arm_and_leg_back(model):
    """From a start 0.25 rad off in four DoFs, the outlines of four views (no 3-D points)
    bring most joints back.  Outlines are incomplete information (a straight arm's twist
    does not change them), so the joints' positions are checked, not every angle."""
    sk = model.skeleton
    true = standing(model)
    cams = rig()
    sil = silhouettes_from_masks(cams, masks_of(model, true, cams), spacing_px=6.0)
    idx = [sk.dof_index(n) for n in ("shoulder_l_abd", "elbow_r_flex", "hip_l_flex",
                                     "knee_l_flex")]
    start = true.copy()
    start[idx] += np.array([0.25, -0.25, 0.25, -0.25])
    start[:3] += [0.02, -0.02, 0.01]
    state = BodyState(start[None], np.ones(len(sk.parts)), model.unit_shape(),
                      np.ones((len(model), 3)))
    res = fit(model, [FrameObservations(silhouettes=sil)], state,
              FitConfig(free=("motion",), rounds=4, max_nfev=40, smooth_sigma=None,
                        model_sigma=0.002, outlier=0.15))

    def joint_error(theta):
        return np.linalg.norm(model.part_transforms(theta)[:, :3, 3]
                              - model.part_transforms(true)[:, :3, 3], axis=1)

    before, after = joint_error(start), joint_error(res.state.theta[0])
    knee = sk.part_index("shank_l")
    assert before.mean() > 0.05 and before[knee] > 0.1               # the start was off
    assert after.mean() < 0.45 * before.mean(), np.round(1000 * after)
    assert after[knee] < 0.02 and np.median(after) < 0.01, np.round(1000 * after)
    assert res.residuals["silhouettes"]["count"] > 200


def test_a_limb_outside_every_mask_is_pulled_back_inside(model):
    """The hidden-limb case: no outline ray sees the left arm (it is behind the body in
    every view), but a start that carries it outside the silhouettes is pulled back."""
    sk = model.skeleton
    true = standing(model)
    true[sk.dof_index("shoulder_l_abd")] = 0.1                 # the arm along the body
    cams = rig()
    masks = masks_of(model, true, cams)
    start = true.copy()
    start[sk.dof_index("shoulder_l_abd")] = 1.4                # raised out sideways
    state = BodyState(start[None], np.ones(len(sk.parts)), model.unit_shape(),
                      np.ones((len(model), 3)))
    cfg = FitConfig(free=("motion",), rounds=1, max_nfev=30, smooth_sigma=None)
    hand = sk.part_index("hand_l")

    def hand_error(theta):
        return np.linalg.norm(model.part_transforms(theta)[hand, :3, 3]
                              - model.part_transforms(true)[hand, :3, 3])

    res = fit(model, [FrameObservations(inside=mask_distances(cams, masks))], state, cfg)
    assert hand_error(start) > 0.4
    assert hand_error(res.state.theta[0]) < 0.15
    assert res.residuals["inside"]["rms_sigma"] < 0.5


def test_bad_silhouettes_are_named(model):
    cams = rig()
    with pytest.raises(ShapeError, match="masks"):
        silhouettes_from_masks(cams, [np.zeros((240, 320), bool)])
    with pytest.raises(ShapeError, match=r"masks\[1\]"):
        silhouettes_from_masks(cams[:2], [np.zeros((240, 320), bool), np.zeros((10, 10), bool)])
    with pytest.raises(ShapeError, match="direction"):
        Silhouettes(np.zeros((2, 3)), np.ones((2, 3)), np.ones(2), np.zeros(2, int))
