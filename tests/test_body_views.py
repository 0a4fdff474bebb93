"""Plotly views of the body model and the pose and shape poser."""

import numpy as np
import pytest

from mocaplab import viz
from mocaplab.body.model import default_model
from mocaplab.body.skin import layered_skin
from mocaplab.widgets import BodyPoser


@pytest.fixture(scope="module")
def model():
    return default_model()


def test_ellipsoid_trace_draws_every_metaball_at_its_level(model):
    sk = model.skeleton
    theta = sk.rest_state()
    theta[sk.dof_index("elbow_l_flex")] = 0.8
    balls, T = model.metaballs(), model.part_transforms(theta)
    tr = viz.ellipsoid_trace(balls, T)
    V = np.column_stack([tr.x, tr.y, tr.z]).astype(np.float64)
    per = len(V) // len(balls)
    assert per * len(balls) == len(V) and len(tr.i) == len(balls) * (len(tr.i) // len(balls))
    R = T[balls.part, :3, :3] @ balls.axes
    c = np.einsum("mij,mj->mi", T[balls.part, :3, :3], balls.centre) + T[balls.part, :3, 3]
    q = np.einsum("mji,mnj->mni", R, V.reshape(len(balls), per, 3) - c[:, None])
    d = ((q / balls.radii[:, None, :]) ** 2).sum(axis=2)
    assert np.allclose(d, np.log(2.0) / 2, atol=1e-5)  # where w = 1 alone would reach T = 0.5


def test_skeleton_trace_has_every_bone(model):
    sk = model.skeleton
    tr = viz.skeleton_trace(sk, sk.rest_state())
    xyz = np.column_stack([tr.x, tr.y, tr.z]).astype(np.float64)
    assert len(xyz) == 3 * len(sk.parts) and np.isnan(xyz[2::3]).all()
    assert np.allclose(xyz[0::3], sk.part_ends(sk.rest_state())[:, 0], atol=1e-6)


def test_animation_figure_has_a_frame_per_pose(model):
    sk = model.skeleton
    thetas = np.zeros((6, sk.n_dofs))
    thetas[:, sk.dof_index("root_tx")] = np.linspace(0, 1, 6)
    light = layered_skin(model, sk.rest_state(), sections=2, around=8, subdivisions=1)
    fig = viz.animation_figure(sk, thetas, skin=light, fps=25)
    assert len(fig.frames) == 6 and len(fig.layout.sliders[0].steps) == 6
    x_last = np.asarray(fig.frames[-1].data[1].x, dtype=np.float64)
    assert np.allclose(x_last, light.vertices[:, 0] + 1.0, atol=1e-6)  # the skin walked 1 m
    assert fig.layout.scene.xaxis.autorange is False  # axes stay put while playing


def test_poser_follows_python_and_sliders(model):
    poser = BodyPoser(model)
    before = poser.skin.vertices.copy()
    hand = poser.skin.piece == model.skeleton.part_index("hand_l")
    poser.set(shoulder_l_abd=np.deg2rad(80))
    raised = poser.skin.vertices[hand, 2].mean() - before[hand, 2].mean()
    assert raised > 0.3  # the left hand came up by most of an arm's length
    box = poser.widget()
    fig = box.children[1]
    wide = poser.skin.vertices.copy()
    slider = next(s for s in poser.sliders if s.description == "upper_arm_width")
    slider.value = 1.4
    assert poser.shape[model.shape_names.index("upper_arm_width")] == 1.4
    assert not np.allclose(poser.skin.vertices[:, 1], wide[:, 1])
    assert np.allclose(np.asarray(fig.data[0].x), poser.skin.vertices[:, 0], atol=1e-6)
    with pytest.raises(KeyError, match="no DoF"):
        poser.set(tail_wag=1.0)
    with pytest.raises(KeyError, match="shape parameter"):
        BodyPoser(model, shapes=("tail_length",))


def test_poser_stands_on_the_ground(model):
    poser = BodyPoser(model)
    assert abs(poser.skin.vertices[:, 2].min()) < 1e-9
    assert 0.9 < poser.theta[model.skeleton.dof_index("root_tz")] < 1.05  # the pelvis at hip height


def test_poser_sliders_follow_set(model):
    poser = BodyPoser(model, skin_options=dict(sections=2, around=8, subdivisions=1))
    poser.set(shoulder_l_abd=np.deg2rad(40), chest_width=1.3)
    poser.widget()
    value = {s.description: s.value for s in poser.sliders}
    assert np.isclose(value["shoulder_l_abd"], 40.0) and np.isclose(value["chest_width"], 1.3)
    assert value["elbow_l_flex"] == 0.0 and value["upper_arm_width"] == 1.0
    poser.set(shoulder_l_abd=np.deg2rad(65), upper_arm_width=0.8)
    value = {s.description: s.value for s in poser.sliders}
    assert np.isclose(value["shoulder_l_abd"], 65.0) and np.isclose(value["upper_arm_width"], 0.8)
    assert np.isclose(value["chest_width"], 1.3)


def test_poser_rebuilds_once_per_change(model):
    poser = BodyPoser(model, skin_options=dict(sections=2, around=8, subdivisions=1))
    box = poser.widget()
    rebuild = poser.update
    calls = []
    poser.update = lambda: (calls.append(1), rebuild())
    slider = next(s for s in poser.sliders if s.description == "elbow_l_flex")
    slider.value = 35.0
    assert len(calls) == 1
    assert np.isclose(poser.theta[model.skeleton.dof_index("elbow_l_flex")], np.deg2rad(35.0))
    poser.set(elbow_l_flex=np.deg2rad(50.0), thigh_depth=1.2)
    assert len(calls) == 2 and np.isclose(slider.value, 50.0)
    assert np.allclose(np.asarray(box.children[1].data[0].x), poser.skin.vertices[:, 0], atol=1e-6)
