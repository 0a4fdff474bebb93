"""Limbs a frame does not see: which DoFs are hidden, their gaps filled, their tighter prior."""

import numpy as np
import pytest

from mocaplab.body.skeleton import default_skeleton
from mocaplab.errors import ConfigError, ShapeError
from mocaplab.fitting import FrameObservations
from mocaplab.fitting.observations import prior_residuals
from mocaplab.fitting.sequence import SequenceConfig, dof_parts, fill_hidden, hidden_dofs


@pytest.fixture(scope="module")
def skeleton():
    return default_skeleton()


def test_a_dof_moves_its_own_part_and_everything_below_it(skeleton):
    sk = skeleton
    moves = dof_parts(sk)
    part = {name: i for i, name in enumerate(sk.part_names)}
    for d in sk.dofs:                       # a slow reference: walk up from every part
        i = sk.dof_index(d.name)
        below = set()
        for p, pt in enumerate(sk.parts):
            node = pt.node
            while node >= 0:
                if node == i:
                    below.add(p)
                node = sk.dofs[node].parent
        assert set(np.flatnonzero(moves[i])) == below, d.name
    assert moves[sk.dof_index("root_tx")].all()
    elbow = np.flatnonzero(moves[sk.dof_index("elbow_l_flex")])
    assert {part["forearm_l"], part["hand_l"]} == set(elbow)


def test_hidden_dofs_are_those_whose_parts_drew_too_few_observations(skeleton):
    sk = skeleton
    names = sk.part_names
    seen = np.full((6, len(names)), 20)                 # 20 observations on every part
    seen[2:5, names.index("forearm_l")] = 0             # the left forearm's lost in frames 2-4
    seen[3, names.index("hand_l")] = 0                  # and the hand in frame 3
    hidden = hidden_dofs(sk, seen, min_points=10)
    assert hidden.shape == (6, sk.n_dofs)
    elbow, wrist = sk.dof_index("elbow_l_flex"), sk.dof_index("wrist_l_flex")
    shoulder = sk.dof_index("shoulder_l_flex")
    # the elbow moves forearm and hand: the hand's 20 still see it, but not in frame 3
    assert hidden[:, elbow].tolist() == [False, False, False, True, False, False]
    assert hidden[:, wrist].tolist() == [False, False, False, True, False, False]
    assert not hidden[:, shoulder].any()                # the upper arm sees it
    # every other DoF moves a part that is seen
    others = np.ones(sk.n_dofs, bool)
    others[[elbow, wrist]] = False
    assert not hidden[:, others].any()
    # a threshold above a part's own count hides the DoFs that move it alone
    strict = hidden_dofs(sk, seen, min_points=40)
    assert strict[0, wrist] and not strict[0, elbow]   # hand: 20; forearm and hand: 40
    assert not strict[:, [sk.dof_index(n) for n in ("root_tx", "root_ty", "root_tz")]].any()
    assert hidden_dofs(sk, seen, min_points=0).sum() == 0
    with pytest.raises(ShapeError, match="hidden_dofs"):
        hidden_dofs(sk, seen[:, :-1], 10)


def test_gaps_are_interpolated_between_the_frames_that_see_them_and_held_at_the_ends():
    theta = np.array([[0.0, 5.0, 1.0],
                      [1.0, 9.0, 1.0],
                      [9.0, 9.0, 1.0],
                      [9.0, 9.0, 1.0],
                      [4.0, 9.0, 1.0],
                      [5.0, 7.0, 1.0]])
    hidden = np.zeros_like(theta, bool)
    hidden[2:4, 0] = True            # an interior gap: 1 -> 4 over three steps
    hidden[:2, 1] = True             # the start: held at frame 2's value
    hidden[5, 1] = True              # the end: held at frame 4's value
    hidden[:, 2] = True              # never seen: left alone
    out = fill_hidden(theta, hidden)
    assert np.allclose(out[:, 0], [0, 1, 2, 3, 4, 5])
    assert np.allclose(out[:, 1], [9, 9, 9, 9, 9, 9])
    assert np.allclose(out[:, 2], 1.0)
    assert np.array_equal(out[~hidden], theta[~hidden])  # what a frame sees is not touched
    assert theta[2, 0] == 9.0                            # the input is not modified


def test_a_reference_sigma_per_dof_weighs_each_dof_and_inf_leaves_it_free():
    from mocaplab.body.model import default_model
    from mocaplab.fitting.observations import Pose

    model = default_model()
    sk = model.skeleton
    g = np.random.default_rng(1)
    theta = g.normal(0, 0.2, sk.n_dofs)
    ref = theta + g.normal(0, 0.1, sk.n_dofs)
    sigma = g.uniform(0.01, 0.5, sk.n_dofs)
    sigma[5] = np.inf
    pose = Pose(model, theta, sk.unit_scales(), model.unit_shape(), np.ones((len(model), 3)))
    kw = dict(limits=sk.limits, limit_sigma=None, reference=ref, smooth_sigma=(0.5, 0.2),
              shape_sigma=None, length_sigma=None, radius_sigma=None)
    r, J = prior_residuals(pose, reference_sigma=sigma, **kw)
    assert np.allclose(r, (theta - ref) / sigma)       # sigma's own, not smooth_sigma's
    assert r[5] == 0 and not J[5].any()
    assert np.allclose(J[:, :sk.n_dofs], np.diag(1 / sigma))
    r0, _ = prior_residuals(pose, **kw)                 # without: smooth_sigma by kind
    trans = np.array([d.kind == "translation" for d in sk.dofs])
    assert np.allclose(r0, (theta - ref) / np.where(trans, 0.2, 0.5))
    with pytest.raises(ConfigError, match="reference_sigma"):
        FrameObservations(reference=ref, reference_sigma=sigma[:-1])
    with pytest.raises(ConfigError, match="without a reference"):
        FrameObservations(reference_sigma=sigma)
    with pytest.raises(ConfigError, match="hidden_sigma"):
        SequenceConfig(hidden_sigma=0.0)
    with pytest.raises(ConfigError, match="hidden_points"):
        SequenceConfig(hidden_points=-1)
    for bad in (0.0, -0.5, float("nan"), True, "half"):
        with pytest.raises(ConfigError, match="reacquire_weak"):
            SequenceConfig(reacquire_weak=bad)
    assert SequenceConfig(reacquire_weak=None).reacquire_weak is None
    for bad in (0, -3, 2.5, True, "all"):
        with pytest.raises(ConfigError, match="reacquire_weak_points"):
            SequenceConfig(reacquire_weak_points=bad)
    assert SequenceConfig(reacquire_weak_points=None).reacquire_weak_points is None


def test_a_fit_counts_the_observations_that_fell_on_every_part():
    """``FitResult.seen``: the attractors and outline rays of every part, from the final
    segmentation; a part with no point near it draws none."""
    from mocaplab.body.mesh import isosurface
    from mocaplab.body.model import default_model
    from mocaplab.fitting import Attractors, BodyState, FitConfig, fit

    model = default_model()
    sk = model.skeleton
    theta = np.zeros(sk.n_dofs)
    theta[2] = 1.0
    s = sk.unit_scales()
    T = model.part_transforms(theta, s)
    iso = isosurface(model.metaballs(s), T, model.threshold, voxel=0.012,
                     groups=[[p] for p in range(len(sk.parts))])
    X = iso.vertices
    hand = sk.part_names.index("hand_l")
    far = np.linalg.norm(X - T[hand, :3, 3], axis=1) > 0.25   # nothing near the left hand
    X = X[far]
    state = BodyState(theta[None], s, model.unit_shape(), np.ones((len(model), 3)))
    res = fit(model, [FrameObservations(attractors=Attractors(X, 0.002))], state,
              FitConfig(free=("motion",), rounds=1, max_nfev=3, max_points=None))
    assert res.seen.shape == (1, len(sk.parts))
    assert res.seen[0, hand] == 0
    assert res.seen[0].sum() == (res.parts[0] >= 0).sum()       # no rays: the attractors
    assert np.array_equal(res.seen[0], np.bincount(res.parts[0][res.parts[0] >= 0],
                                                   minlength=len(sk.parts)))
    assert res.seen[0, sk.part_names.index("chest")] > 50
