"""The body-model fitting (section 4): Jacobians, segmentation, the fit against known states."""

import numpy as np
import pytest

from mocaplab.body.mesh import isosurface
from mocaplab.body.model import default_model
from mocaplab.camera import Camera
from mocaplab.errors import ConfigError, DatasetError, ShapeError
from mocaplab.fitting import (
    Attached,
    Attractors,
    BodyState,
    FitConfig,
    FrameObservations,
    Joints2D,
    Joints3D,
    body_parameters,
    fit,
    segment,
)
from mocaplab.fitting.initial import (
    CLICK_JOINTS,
    Clicks,
    clicks_from_dict,
    clicks_to_dict,
    initial_posture,
)
from mocaplab.fitting.layout import mirror_name
from mocaplab.fitting.observations import Pose, prior_residuals
from mocaplab.fitting.solve import _Problem


@pytest.fixture(scope="module")
def model():
    return default_model()


def pose_of(model, seed=0):
    """A walking-like pose of the default model, standing 1 m above the floor at (0.2, 0.1)."""
    sk = model.skeleton
    g = np.random.default_rng(seed)
    theta = np.zeros(sk.n_dofs)
    theta[:3] = [0.2, 0.1, 1.0]
    for name, v in (("knee_l_flex", 0.5), ("hip_r_flex", 0.4), ("elbow_l_flex", 0.6),
                    ("shoulder_r_flex", -0.3), ("root_rz", 0.7)):
        theta[sk.dof_index(name)] = v
    return theta + np.r_[np.zeros(6), g.normal(0, 0.03, sk.n_dofs - 6)]


@pytest.fixture(scope="module")
def scene(model):
    """Points on the model's own per-part surfaces at a known state, with 2 mm of noise."""
    sk = model.skeleton
    theta = pose_of(model)
    s = np.full(len(sk.parts), 1.04)
    T = model.part_transforms(theta, s)
    iso = isosurface(model.metaballs(s), T, model.threshold, voxel=0.01,
                     groups=[[p] for p in range(len(sk.parts))])
    g = np.random.default_rng(1)
    X = iso.vertices + g.normal(0, 0.002, iso.vertices.shape)
    return theta, s, X


def camera(name, centre, target, f=800.0):
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return Camera.from_matrices(name, (768, 576), [[f, 0, 383.5], [0, f, 287.5], [0, 0, 1]],
                                np.zeros(5), R, -R @ np.asarray(centre, float))


def test_every_observation_type_has_the_jacobian_of_its_residuals(model):
    """Analytic Jacobians of all types, over every group of unknowns, against central differences."""
    sk = model.skeleton
    g = np.random.default_rng(3)
    theta = g.normal(0, 0.3, sk.n_dofs)
    theta[:3] = [0.2, 0.1, 1.0]
    state = BodyState(theta[None], g.uniform(0.9, 1.1, len(sk.parts)),
                      g.uniform(0.9, 1.1, model.n_shape), g.uniform(0.9, 1.1, (len(model), 3)))
    T = model.part_transforms(theta, state.scales)
    part = g.integers(0, len(sk.parts), 200)
    X = T[part, :3, 3] + g.normal(0, 0.06, (200, 3))
    cams = (camera("a", [3.0, -2.0, 1.2], [0.2, 0.1, 1.0]), camera("b", [3.0, 2.0, 1.2],
                                                                    [0.2, 0.1, 1.0]))
    obs = FrameObservations(
        attractors=Attractors(X, 0.003, part, np.full(200, 7.0)),
        attached=Attached(g.normal(0, 0.05, (30, 3)), g.integers(0, 17, 30),
                          g.normal(0, 0.5, (30, 3)), 0.01),
        joints=Joints3D(["thigh_l", "hand_r"], g.normal(0, 0.5, (2, 3)),  # one direction free
                        weight=np.array([[[50, 0, 0], [0, 0, 0], [0, 10, 40]], np.eye(3) * 50])),
        clicks=Joints2D(cams, ["shank_l", "forearm_r"], g.uniform(200, 500, (2, 2, 2)), 4.0),
        reference=theta + 0.1)
    ps = body_parameters(model, state, ["motion", "lengths", "shape", "radii"])
    cfg = FitConfig(limit_sigma=0.02, stiffness=(("lumbar_flex", 0.1), ("thorax_flex", 0.05)))
    prob = _Problem(model, [obs], ps, cfg, state.scales)
    x = ps.pack()
    _, J, types = prob.evaluate(x)
    J = J.toarray() if hasattr(J, "toarray") else J  # one frame: dense
    num = np.zeros_like(J)
    h = 1e-6
    for i in range(len(x)):
        e = np.zeros(len(x))
        e[i] = h
        prob._memo = None
        rp = prob.evaluate(x + e)[0]
        prob._memo = None
        rm = prob.evaluate(x - e)[0]
        num[:, i] = (rp - rm) / (2 * h)
    at = 0
    for name, _, n in types:
        block, ref = J[at:at + n], num[at:at + n]
        assert np.abs(ref).max() > 1.0, name  # the rows feel the unknowns
        assert np.allclose(block, ref, atol=2e-6 * np.abs(ref).max()), name
        at += n
    assert {t[0] for t in types} == {"attractors", "attached", "joints", "clicks", "priors"}


def test_segmentation_assigns_points_to_the_part_they_lie_on(model):
    sk = model.skeleton
    theta = pose_of(model)
    T = model.part_transforms(theta)
    balls = model.metaballs()
    pose = Pose(model, theta, sk.unit_scales(), model.unit_shape(), np.ones((len(model), 3)))
    labels, points = [], []
    for p in range(len(sk.parts)):
        iso = isosurface(balls, T, model.threshold, voxel=0.01, groups=[[p]])
        points.append(iso.vertices)
        labels.append(np.full(len(iso.vertices), p))
    X, lab = np.concatenate(points), np.concatenate(labels)
    part, dist, _ = segment(model, pose, X, outlier=0.05)
    assert np.mean(part == lab) > 0.85  # parts overlap where they blend, at the joints
    assert np.median(dist) < 0.002
    far = X.mean(0) + [0.0, 0.0, 3.0]
    part_far, dist_far, _ = segment(model, pose, far[None], outlier=0.05)
    assert part_far[0] == -1 and dist_far[0] > 0.5


def test_fit_recovers_pose_and_lengths_from_the_models_own_surface(model, scene):
    """Dense points of the true surface (2 mm noise) from a perturbed posture and default lengths."""
    sk = model.skeleton
    theta, s, X = scene
    g = np.random.default_rng(4)
    start = theta + np.r_[[0.03, -0.02, 0.02], g.normal(0, 0.08, sk.n_dofs - 3)]
    res = fit(model, [FrameObservations(attractors=Attractors(X, 0.002))],
              BodyState.initial(model, start), FitConfig(max_points=1500))
    nodes = [p.node for p in sk.parts]
    err = np.linalg.norm(sk.joint_positions(res.state.theta[0], res.state.scales)[nodes]
                         - sk.joint_positions(theta, s)[nodes], axis=1)
    err0 = np.linalg.norm(sk.joint_positions(start)[nodes] - sk.joint_positions(theta, s)[nodes],
                          axis=1)
    assert err0.mean() > 0.05  # the start was well off
    assert 0.0005 < err.mean() < 0.012
    assert np.median(err) < 0.008
    legs = [sk.part_index(n) for n in ("thigh_l", "shank_l", "thigh_r", "shank_r")]
    assert np.abs(res.state.scales[legs].mean() - 1.04) < 0.03  # from 1.00
    assert res.cost[-1] < 0.1 * res.cost[0]
    assert res.residuals["attractors"]["rms_sigma"] < 1.5
    assert res.outliers < 0.05 * min(len(X), 1500)


def test_a_part_without_points_keeps_the_bodys_proportions(model):
    """The proportion prior: the hands, seen by no point, scale with the rest of the body."""
    sk = model.skeleton
    theta = pose_of(model)
    s = np.full(len(sk.parts), 1.06)
    groups = [[p] for p in range(len(sk.parts)) if not sk.parts[p].name.startswith("hand")]
    iso = isosurface(model.metaballs(s), model.part_transforms(theta, s), model.threshold,
                     voxel=0.01, groups=groups)
    X = iso.vertices + np.random.default_rng(2).normal(0, 0.002, iso.vertices.shape)
    hands = [sk.part_index("hand_l"), sk.part_index("hand_r")]
    got = {}
    for sigma in (None, 0.05):
        res = fit(model, [FrameObservations(attractors=Attractors(X, 0.002))],
                  BodyState.initial(model, theta), FitConfig(max_points=1500,
                                                             proportion_sigma=sigma))
        got[sigma] = res.state.scales
    others = np.delete(np.arange(len(sk.parts)), hands)
    assert np.all(np.abs(got[None][others].mean() - 1.06) < 0.02)  # the rest found either way
    assert np.all(np.abs(got[None][hands] - 1.0) < 0.01)           # the hands stay at the start
    assert np.all(got[0.05][hands] > 1.03)                          # ... or follow the body
    with pytest.raises(ConfigError, match="proportion_sigma"):
        FitConfig(proportion_sigma=0.0)


def test_fit_down_weights_and_reports_points_far_from_every_part(model, scene):
    sk = model.skeleton
    theta, s, X = scene
    g = np.random.default_rng(5)
    junk = X.mean(0) + g.uniform(-1.0, 1.0, (150, 3)) * [1.5, 1.5, 0.2] + [0, 0, 1.3]
    att = Attractors(np.concatenate([X[::8], junk]), 0.002)
    res = fit(model, [FrameObservations(attractors=att)], BodyState.initial(model, theta, s),
              FitConfig(free=("motion",), rounds=2, max_points=None))
    assert res.outliers >= 140
    nodes = [p.node for p in sk.parts]
    err = np.linalg.norm(sk.joint_positions(res.state.theta[0], s)[nodes]
                         - sk.joint_positions(theta, s)[nodes], axis=1)
    assert err.mean() < 0.006


def test_robust_types_choose_the_rows_the_soft_l1_loss_weighs(model, scene):
    """The loss is soft-L1 (scipy's formula) on the robust types' rows and linear on the others."""
    theta, s, X = scene
    obs = FrameObservations(attractors=Attractors(X[::40], 0.002),
                            joints=Joints3D(["thigh_r"], [[0.3, 0.1, 0.9]], 0.01))
    state = BodyState.initial(model, theta, s)
    ps = body_parameters(model, state, ["motion"])
    for robust_types, joints_robust in ((FitConfig().robust_types, False),
                                        (("attractors", "joints", "priors"), True)):
        prob = _Problem(model, [obs], ps, FitConfig(robust_types=robust_types),
                        np.array(state.scales))
        _, _, types = prob.evaluate(ps.pack())
        names = np.concatenate([[name] * n for name, _, n in types])
        z = np.linspace(0.0, 30.0, len(names))
        rho, d1, d2 = prob.loss(z)
        soft = 2 * (np.sqrt(1 + z) - 1)
        eps = 1e-6  # the derivatives against central differences of the formula
        d_soft = (2 * (np.sqrt(1 + z + eps) - 1) - 2 * (np.sqrt(1 + z - eps) - 1)) / (2 * eps)
        joint = names == "joints"
        assert joint.sum() == 3
        for rows, robust in ((joint, joints_robust), (names == "attractors", True)):
            np.testing.assert_allclose(rho[rows], soft[rows] if robust else z[rows], rtol=1e-12)
            np.testing.assert_allclose(d1[rows], d_soft[rows] if robust else 1.0, rtol=1e-6)
            assert np.all(d2[rows] < 0) if robust else np.all(d2[rows] == 0)


def test_a_plain_joint_centre_outweighs_attractors_a_robust_one_does_not(model, scene):
    """A hip centre 4 cm (20 sigma) from the surface's: held by the loss of its type."""
    sk = model.skeleton
    theta, s, X = scene
    hip = sk.parts[sk.part_index("thigh_r")].node
    true_hip = sk.joint_positions(theta, s)[hip]
    shifted = true_hip + [0.0, 0.0, 0.04]
    obs = FrameObservations(attractors=Attractors(X[::30], 0.002),
                            joints=Joints3D(["thigh_r"], [shifted], 0.002))
    moved = {}
    for name, robust_types in (("plain", FitConfig().robust_types),
                               ("robust", FitConfig().robust_types + ("joints",))):
        res = fit(model, [obs], BodyState.initial(model, theta, s),
                  FitConfig(free=("motion",), rounds=1, max_points=None,
                            robust_types=robust_types))
        moved[name] = sk.joint_positions(res.state.theta[0], s)[hip][2] - true_hip[2]
    # the robust joint pulls with a bounded force (2 sigmas' worth): the 870 attractors hold
    # the hip near the surface's (1.8 mm up); the plain one moves it a good part of the
    # way (15.7 mm), and not all of it
    assert 0.0 <= moved["robust"] < 0.004
    assert moved["plain"] > moved["robust"] + 0.008
    assert moved["plain"] < 0.03


def test_stiffness_holds_the_named_dofs_near_rest(model, scene):
    """The stiffness prior: (theta - rest) / sigma of its DoFs, one row each, beside the others."""
    sk = model.skeleton
    theta, s, _ = scene
    state = BodyState.initial(model, theta, s)
    ps = body_parameters(model, state, ["motion"])
    stiff = (("lumbar_flex", 0.1), ("thorax_flex", 0.05))
    plain = _Problem(model, [FrameObservations()], ps, FitConfig(), state.scales)
    prob = _Problem(model, [FrameObservations()], ps, FitConfig(stiffness=stiff), state.scales)
    r0, r1 = plain.evaluate(ps.pack())[0], prob.evaluate(ps.pack())[0]
    assert len(r1) == len(r0) + 2
    pose = Pose(model, theta, s, model.unit_shape(), np.ones((len(model), 3)))
    only, J = prior_residuals(pose, limits=sk.limits, limit_sigma=None, shape_sigma=None,
                              length_sigma=None, radius_sigma=None, stiffness=prob.stiffness)
    expect = [theta[sk.dof_index("lumbar_flex")] / 0.1, theta[sk.dof_index("thorax_flex")] / 0.05]
    np.testing.assert_allclose(only, expect, rtol=1e-12)
    assert np.abs(only).min() > 0.01  # the scene's spine is bent
    assert np.isin(only, r1).all() and not np.isin(only, r0).any()
    assert J[0, sk.dof_index("lumbar_flex")] == 10.0 and J[1, sk.dof_index("thorax_flex")] == 20.0
    assert np.count_nonzero(J) == 2
    with pytest.raises(ConfigError, match="no DoF 'spine_flex'"):
        _Problem(model, [FrameObservations()], ps, FitConfig(stiffness=(("spine_flex", 0.1),)),
                 state.scales)


def test_initial_posture_from_noisy_joints(model):
    sk = model.skeleton
    theta = pose_of(model)
    s = np.full(len(sk.parts), 1.04)
    W = sk.forward(theta, s)
    g = np.random.default_rng(6)
    X = np.array([W[sk.parts[sk.part_index(p)].node, :3, 3] for p in CLICK_JOINTS])
    noisy = X + g.normal(0, 0.03, X.shape)
    state = initial_posture(model, Joints3D(CLICK_JOINTS, noisy, 0.03))
    got = sk.forward(state.theta[0], state.scales)
    Y = np.array([got[sk.parts[sk.part_index(p)].node, :3, 3] for p in CLICK_JOINTS])
    err = np.linalg.norm(Y - X, axis=1)
    assert err.mean() < 0.06  # about the clicks' own error
    assert np.abs(np.rad2deg(state.theta[0, sk.dof_index("root_rz")] - 0.7)) < 15
    with pytest.raises(ShapeError, match="at least 3 joints"):
        initial_posture(model, Joints3D(("pelvis", "neck"), noisy[:2], 0.03))


def test_parameters_by_name_fixed_bounded_and_shared(model):
    sk = model.skeleton
    state = BodyState.initial(model, np.zeros((2, sk.n_dofs)))
    ps = body_parameters(model, state, ["motion", "lengths"], fixed=["wrist_l_flex"],
                         bounds={"knee_l_flex": (0.0, 2.5)})
    assert "wrist_l_flex@0" not in ps.free and "wrist_l_flex@1" not in ps.free
    assert "knee_l_flex@1" in ps.free and ps["knee_l_flex@1"].lower == 0.0
    assert "length:thigh_l" in ps.free and "length:thigh_r" not in ps.free
    assert ps.updated(np.full(ps.size, 1.1))["length:thigh_r"].value == pytest.approx(1.1)
    assert not any(n.startswith("shape:") for n in ps.free)
    alone = body_parameters(model, state, ["lengths"], symmetric=False)
    assert "length:thigh_r" in alone.free
    with pytest.raises(ConfigError, match="unknown parameter 'elbow'"):
        body_parameters(model, state, ["motion"], fixed=["elbow"])
    with pytest.raises(ConfigError, match="unknown group"):
        body_parameters(model, state, ["pose"])
    assert mirror_name("thigh_l") == "thigh_r" and mirror_name("pelvis") is None


def test_clicks_round_trip_and_bad_files_are_named():
    xy = np.arange(2 * 3 * 2, dtype=float).reshape(2, 3, 2)
    xy[1, 2] = np.nan
    c = Clicks(4, ("pelvis", "thigh_l", "shank_l"), xy, note="by hand")
    back = clicks_from_dict(clicks_to_dict(c, ["A", "B"]), ["A", "B"])
    assert back.frame == 4 and back.parts == c.parts and back.note == "by hand"
    assert np.array_equal(np.isnan(back.xy), np.isnan(xy))
    assert np.allclose(back.xy[np.isfinite(xy)], xy[np.isfinite(xy)])
    with pytest.raises(DatasetError, match="clicks.json: joints.pelvis: no camera 'C'"):
        clicks_from_dict({"frame": 0, "joints": {"pelvis": {"C": [1, 2]}}}, ["A", "B"])
    with pytest.raises(DatasetError, match="my.json: expected"):
        clicks_from_dict({"joints": {}}, ["A"], source="my.json")


@pytest.mark.parametrize("kw, match", [
    ({"rounds": 0}, "rounds"), ({"model_sigma": -1.0}, "model_sigma"),
    ({"limit_sigma": 0.0}, "limit_sigma"), ({"smooth_sigma": (1.0,)}, "smooth_sigma"),
    ({"max_points": 0}, "max_points"), ({"outlier": float("nan")}, "outlier"),
    ({"robust_types": ("attractors", "points")}, "robust_types"),
    ({"robust_types": "attractors"}, "robust_types"),
    ({"stiffness": (("lumbar_flex", 0.0),)}, "stiffness"), ({"stiffness": ("lumbar_flex",)}, "stiffness"),
])
def test_bad_fit_settings_are_named(kw, match):
    with pytest.raises(ConfigError, match=match):
        FitConfig(**kw)
