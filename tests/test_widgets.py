import matplotlib
import numpy as np
import pytest

from data_synth import StudioTruth
from data_synth.truth import ViewKey
from mocaplab.errors import ConfigError
from mocaplab.widgets import SeedPicker, SeedPickerWidget

matplotlib.use("Agg")


@pytest.fixture(scope="module")
def scene(small_dataset):
    tr = StudioTruth.load(small_dataset)
    fields = list(small_dataset.load_field()[0])
    rig = tr.rig.field(0)
    src = ViewKey("center", 0, 0)
    tri = tr.maps("center", 0)["tri"][0::2]
    part = np.array(tr.part_names)[tr.vertex_part[tr.faces[np.maximum(tri, 0), 0]]]
    textured = (tri >= 0) & np.isin(part, ["thigh_r", "thigh_l", "pelvis", "shank_r"])
    textured[:, :20] = textured[:, -20:] = False
    ys, xs = np.nonzero(textured)
    pick = np.random.default_rng(5).choice(len(xs), 40, replace=False)
    t = np.stack([xs[pick], ys[pick]], 1).astype(float)
    co = [tr.correspond(src, t, ViewKey(n, 0, 0)) for n in ("left", "right")]
    ok = co[0].visible & co[1].visible
    # points whose texture matches well in both views (not every point does at half size)
    from mocaplab.lsm import match

    for c, cc in zip((0, 2), co, strict=True):
        r = match(fields[1], fields[c], t, np.where(np.isfinite(cc.xy), cc.xy, 0))
        ok &= r.success & (r.ncc > 0.93)
    return fields, rig, t[ok][:4], [c.xy[ok][:4] for c in co]


def test_picker_refines_clicked_seeds(scene, rng):
    fields, rig, t, truth = scene
    p = SeedPicker(fields, rig)
    for k in range(3):
        p.click(0, *(truth[0][k] + rng.uniform(-1, 1, 2)))
        assert k not in p.refined  # waits for every camera
        p.click(1, *t[k])
        p.click(2, *(truth[1][k] + rng.uniform(-1, 1, 2)))
        assert k in p.refined
    s = p.seeds()
    assert s.template == 1 and s.template_xy.shape == (3, 2) and s.xy.shape == (3, 3, 2)
    assert np.array_equal(s.template_xy, t[:3])  # the template clicks are kept
    err = np.linalg.norm(s.xy[[0, 2]] - np.stack([truth[0][:3], truth[1][:3]]), axis=-1)
    assert np.median(err) < 0.5  # from 1 px clicks to sub-pixel matches
    p.undo()
    assert 2 not in p.refined and len(p.clicks[2]) == 2
    assert p.seeds().template_xy.shape == (2, 2)
    with pytest.raises(ConfigError, match="camera"):
        p.click(5, 1.0, 1.0)


def test_widget_forwards_clicks(scene):
    from matplotlib.backend_bases import MouseEvent

    fields, rig, t, truth = scene
    w = SeedPickerWidget(SeedPicker(fields, rig), titles=["left", "center", "right"], aspect=2.0)
    for cam, xy in ((0, truth[0][0]), (1, t[0]), (2, truth[1][0])):
        ax = w.axes[cam]
        x, y = ax.transData.transform(xy)
        w.fig.canvas.callbacks.process("button_press_event",
                                       MouseEvent("button_press_event", w.fig.canvas, x, y, 1))
    assert [len(c) for c in w.picker.clicks] == [1, 1, 1]
    assert np.allclose(w.picker.clicks[1][0], t[0], atol=1e-6)
    assert 0 in w.picker.refined and np.isfinite(w.picker.refined[0]).all()
    assert len(w._artists) == 6  # a cross and a circle per camera
    # a click outside the axes is ignored
    w.fig.canvas.callbacks.process("button_press_event",
                                   MouseEvent("button_press_event", w.fig.canvas, 1, 1, 1))
    assert [len(c) for c in w.picker.clicks] == [1, 1, 1]
    w.click(0, *truth[0][1])
    assert len(w.picker.clicks[0]) == 2


def test_joint_placer_places_joints_in_turn_and_feeds_the_fit(small_dataset):
    from matplotlib.backend_bases import MouseEvent

    from mocaplab.dataset import MemoryDataset
    from mocaplab.fitting.initial import clicks_from_dict
    from mocaplab.widgets import JointPlacer, JointPlacerWidget

    fields = list(small_dataset.load_field()[0])
    sim = clicks_from_dict(small_dataset.load_json("clicks.json"),
                           list(small_dataset.load_meta().cameras))
    placer = JointPlacer(fields, joints=sim.parts[:3])
    w = JointPlacerWidget(placer, aspect=2.0)
    assert placer.current_joint == sim.parts[0]
    for k in range(2):  # the first two joints, by mouse clicks in every camera
        for cam in range(3):
            x, y = w.axes[cam].transData.transform(sim.xy[cam, k])
            w.fig.canvas.callbacks.process("button_press_event",
                                           MouseEvent("button_press_event", w.fig.canvas, x, y, 1))
    assert placer.current_joint == sim.parts[2]  # advanced as each was placed everywhere
    assert np.allclose(placer.xy[:, :2], sim.xy[:, :2], atol=1e-6)
    assert len(w._artists) == 2 * 2 * 3  # a circle and a name per joint and camera
    w.click(0, 10.0, 20.0)
    assert placer.xy[0, 2].tolist() == [10.0, 20.0]
    placer.undo()
    assert np.isnan(placer.xy[0, 2]).all() and placer.current_joint == sim.parts[2]
    got = placer.clicks()
    assert got.parts == sim.parts[:2] and got.xy.shape == (3, 2, 2)
    twin = MemoryDataset.from_dataset(small_dataset, inputs=())
    placer.save(twin)
    back = clicks_from_dict(twin.load_json("clicks.json"), list(twin.load_meta().cameras))
    assert back.parts == sim.parts[:2] and np.allclose(back.xy, sim.xy[:, :2], atol=1e-3)
    w.choice.value = sim.parts[0]  # choosing a joint in the menu makes it current
    assert placer.current_joint == sim.parts[0]
    with pytest.raises(ConfigError, match="joint: expected one of"):
        placer.select("elbow")
    with pytest.raises(ConfigError, match="camera: expected 0..2"):
        placer.click(3, 1.0, 1.0)
