"""Joint centres from the parts' motions (SCoRE), against synthetic rigid parts with known joints."""

import numpy as np
import pytest

from mocaplab.body.model import default_model
from mocaplab.errors import ConfigError, ShapeError
from mocaplab.fitting import BodyState, FitConfig, FrameObservations, Joints3D, fit
from mocaplab.fitting.functional import FunctionalConfig, functional_joints, rigid_motion


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_rigid_motion_recovers_a_motion_drops_outliers_and_predicts_its_scatter():
    g = np.random.default_rng(0)
    A = g.normal(0, 0.05, (60, 3))
    R0, t0 = rotation([1, 2, 0.5], 0.4), np.array([0.1, -0.2, 0.05])
    x = np.array([0.0, 0.0, 0.25])                     # a point away from the centroid
    images, predicted = [], []
    for _ in range(300):
        B = A @ R0.T + t0 + g.normal(0, 0.002, A.shape)
        B[:5] += 0.05                                   # five points slid far off
        m = rigid_motion(A, B)
        assert 52 <= m.n <= 55                          # the outliers dropped, few more
        images.append(m.apply(x))
        predicted.append(m.covariance(x))
    images = np.array(images)
    assert np.allclose(images.mean(0), R0 @ x + t0, atol=5e-4)
    emp = np.cov(images.T)
    pred = np.mean(predicted, axis=0)
    ratio = np.sqrt(np.trace(emp) / np.trace(pred))
    assert 0.8 < ratio < 1.25
    assert rigid_motion(A[:3], A[:3]) is None           # too few points
    with pytest.raises(ShapeError, match="rigid_motion"):
        rigid_motion(A, A[:, :2])


def two_parts(joint_type, angles, *, noise=0.002, n=80, seed=1):
    """A parent and a child part of ``n`` points each, articulated at a known centre.

    The parent moves freely; the child turns about the centre, either about one
    fixed axis (a hinge) or about random axes (a ball).  Returns the points (F, 2n, 3),
    their parts (2n,), the centre in row 0 and the hinge axis in row 0.
    """
    g = np.random.default_rng(seed)
    c = np.array([0.1, 0.0, 0.9])
    axis = np.array([0.0, 1.0, 0.0])
    P = c + np.array([0, 0, 0.2]) + g.normal(0, 0.04, (n, 3))      # parent above the joint
    C = c - np.array([0, 0, 0.2]) + g.normal(0, 0.04, (n, 3))      # child below
    frames = []
    for k, a in enumerate(angles):
        Rp = rotation(g.normal(size=3), 0.2 * g.uniform()) if k else np.eye(3)
        tp = g.normal(0, 0.05, 3) if k else np.zeros(3)
        ax = axis if joint_type == "hinge" else g.normal(size=3)
        Rc = Rp @ rotation(ax, a)
        cp = Rp @ c + tp                                            # the joint in frame k
        Pk = P @ Rp.T + tp
        Ck = (C - c) @ Rc.T + cp
        X = np.concatenate([Pk, Ck])
        frames.append(X + (g.normal(0, noise, X.shape) if k else 0.0))
    parts = np.r_[np.full(n, 11), np.full(n, 12)]                   # thigh_l, shank_l
    return np.array(frames), parts, c, axis


@pytest.fixture(scope="module")
def skeleton():
    return default_model().skeleton


def prior_with(skeleton, part, xyz):
    prior = np.zeros((len(skeleton.parts), 3))
    prior[skeleton.part_index(part)] = xyz
    return prior


def test_a_ball_joint_is_found_in_every_direction_within_its_sigma(skeleton):
    g = np.random.default_rng(5)
    X, parts, c, _ = two_parts("ball", np.deg2rad(g.uniform(15, 50, 20)))
    start = c + np.array([0.03, -0.02, 0.04])                       # the model's guess: 5 cm off
    fj, report = functional_joints(skeleton, X, parts, 0, prior_with(skeleton, "shank_l", start))
    assert fj.parts == ("shank_l",)
    err = fj.xyz[0] - c
    assert np.linalg.norm(err) < 0.005
    assert np.count_nonzero(np.any(fj.weight[0] != 0, axis=1)) == 3
    z = fj.weight[0] @ err                                          # in sigmas
    assert np.abs(z).max() < 3.0
    assert report["shank_l"]["frames"] == 19
    assert 40 < report["shank_l"]["moved_mm"] < 60


def test_a_hinge_leaves_its_axis_to_the_model(skeleton):
    g = np.random.default_rng(6)
    X, parts, c, axis = two_parts("hinge", np.deg2rad(g.uniform(15, 60, 20)))
    off = np.array([0.03, 0.04, -0.02])                             # 4 cm of it along the axis
    fj, _ = functional_joints(skeleton, X, parts, 0, prior_with(skeleton, "shank_l", c + off))
    W = fj.weight[0]
    assert np.count_nonzero(np.any(W != 0, axis=1)) == 2
    assert np.linalg.norm(W @ axis) < 0.01 * np.linalg.norm(W)      # hardly a pull along the axis
    err = fj.xyz[0] - c
    assert abs(err @ axis - off @ axis) < 1e-3                      # the axis' part stays
    across = err - (err @ axis) * axis
    assert np.linalg.norm(across) < 0.004                           # across it: found


def test_a_joint_that_hardly_turned_or_lacks_points_is_not_measured(skeleton):
    X, parts, c, _ = two_parts("ball", np.deg2rad(np.full(20, 4.0)))
    prior = prior_with(skeleton, "shank_l", c)
    assert functional_joints(skeleton, X, parts, 0, prior)[0] is None
    X, parts, c, _ = two_parts("ball", np.deg2rad(np.full(20, 30.0)))
    assert functional_joints(skeleton, X, parts, 0, prior)[0] is not None
    assert functional_joints(skeleton, X, parts, 0, prior,
                             FunctionalConfig(exclude=("shank_l",)))[0] is None
    with pytest.raises(ConfigError, match="shin_l"):
        functional_joints(skeleton, X, parts, 0, prior, FunctionalConfig(exclude=("shin_l",)))
    # a centre far from the prior is a false measurement: reported, not used
    far = prior_with(skeleton, "shank_l", c + [0.0, 0.0, 0.07])
    got, report = functional_joints(skeleton, X, parts, 0, far)
    assert got is None and report["shank_l"]["used"] is False
    assert 65 < report["shank_l"]["moved_mm"] < 75
    near = prior_with(skeleton, "shank_l", c + [0.0, 0.0, 0.04])
    assert functional_joints(skeleton, X, parts, 0, near)[1]["shank_l"]["used"] is True
    X, parts, c, _ = two_parts("ball", np.deg2rad(np.full(20, 30.0)), n=8)
    assert functional_joints(skeleton, X, parts, 0, prior)[0] is None
    with pytest.raises(ShapeError, match="prior"):
        functional_joints(skeleton, X, parts, 0, prior[:3])
    with pytest.raises(ConfigError, match="min_rotation"):
        FunctionalConfig(min_rotation=0.0)


def test_the_sigmas_are_honest_over_repeated_experiments(skeleton):
    """Errors in the measured directions over their sigmas, over 40 hinges: near 1.

    Fresh noise in every frame: the least squares covariance is right as it is
    (``inflation=1``); the default inflation widens it for trajectories whose
    errors every frame shares, and widens it by exactly its factor.
    """
    z = []
    for seed in range(40):
        g = np.random.default_rng(100 + seed)
        X, parts, c, _ = two_parts("hinge", np.deg2rad(g.uniform(10, 50, 25)), seed=seed,
                                   noise=0.003, n=30)
        prior = prior_with(skeleton, "shank_l", c)
        fj, _ = functional_joints(skeleton, X, parts, 0, prior,
                                  FunctionalConfig(inflation=1.0, jackknife=0))
        W = fj.weight[0]
        zz = W @ (fj.xyz[0] - c)
        z += list(zz[np.any(W != 0, axis=1)])
        fj4, _ = functional_joints(skeleton, X, parts, 0, prior,
                                   FunctionalConfig(inflation=4.0, jackknife=0))
        assert np.allclose(fj4.weight[0], W / 4.0)
    rms = np.sqrt(np.mean(np.square(z)))
    assert 0.75 < rms < 1.3


def z_scores(config, *, shared: float, noise: float, skeleton, runs: int = 40):
    """Errors over sigmas in the measured directions of ``runs`` simulated hinges.

    ``shared``: every point's error after the first frame, the same in every
    frame (a point that slid on the skin, or a patch that drifted, and stays
    off); ``noise``: fresh in every frame.
    """
    z = []
    for seed in range(runs):
        g = np.random.default_rng(300 + seed)
        X, parts, c, _ = two_parts("hinge", np.deg2rad(g.uniform(10, 50, 25)), seed=seed,
                                   noise=noise, n=30)
        X[1:] += g.normal(0, shared, X.shape[1:]) if shared else 0.0
        fj, _ = functional_joints(skeleton, X, parts, 0, prior_with(skeleton, "shank_l", c), config)
        W = fj.weight[0]
        zz = W @ (fj.xyz[0] - c)
        z += list(zz[np.any(W != 0, axis=1)])
    return np.sqrt(np.mean(np.square(z)))


def test_the_jackknife_keeps_the_sigmas_honest_when_the_frames_share_the_points_errors(skeleton):
    """Least squares take the frames as independent; leaving out blocks of points does not.

    With errors the frames share, the least squares sigmas (no inflation, no
    jackknife) are several times too small; the delete-a-group jackknife over
    slices of points makes them honest, and leaves honest sigmas honest
    where the noise is fresh in every frame.
    """
    plain = FunctionalConfig(inflation=1.0, jackknife=0)
    jack = FunctionalConfig(inflation=1.0, jackknife=10)
    assert z_scores(plain, shared=0.003, noise=0.0005, skeleton=skeleton) > 2.5
    assert 0.75 < z_scores(jack, shared=0.003, noise=0.0005, skeleton=skeleton) < 1.3
    assert 0.7 < z_scores(jack, shared=0.0, noise=0.003, skeleton=skeleton) < 1.3
    with pytest.raises(ConfigError, match="jackknife"):
        FunctionalConfig(jackknife=1)


def test_a_weighted_joint_pulls_the_fit_only_where_it_is_measured():
    model = default_model()
    sk = model.skeleton
    state = BodyState(sk.rest_state()[None], sk.unit_scales(), model.unit_shape(),
                      np.ones((len(model), 3)))
    knee = sk.joint_positions(state.theta[0], state.scales)[sk.parts[sk.part_index("shank_l")].node]
    target = knee + np.array([0.0, 0.0, -0.05])                     # 5 cm lower
    free = FitConfig(free=("lengths",), rounds=1, limit_sigma=None, length_sigma=None,
                     shape_sigma=None, radius_sigma=None, smooth_sigma=None, symmetric=False)
    along = Joints3D(["shank_l"], target[None], weight=np.diag([0, 0, 1000.0])[None])
    res = fit(model, [FrameObservations(joints=along)], state, free)
    moved = sk.joint_positions(res.state.theta[0], res.state.scales)[sk.parts[sk.part_index("shank_l")].node]
    assert abs(moved[2] - target[2]) < 1e-3                         # pulled down
    across = Joints3D(["shank_l"], target[None], weight=np.diag([1000.0, 1000.0, 0])[None])
    res = fit(model, [FrameObservations(joints=across)], state, free)
    moved = sk.joint_positions(res.state.theta[0], res.state.scales)[sk.parts[sk.part_index("shank_l")].node]
    assert abs(moved[2] - knee[2]) < 1e-6                           # not pulled at all
    with pytest.raises(ConfigError, match="either sigma or weight"):
        Joints3D(["shank_l"], target[None])
