"""Which cameras see a point of the fitted body (mocaplab.fitting.reacquire): the closed-form
bounds on the field along a ray and the visibility test against dense sampling."""

import numpy as np
import pytest

from data_synth.cameras import look_at
from mocaplab.body.model import default_model
from mocaplab.camera import Camera
from mocaplab.fitting.observations import Pose
from mocaplab.fitting.reacquire import _first_per_part, segment_field_bounds, visible_cameras


def camera(name, centre, target, f=400.0, size=(384, 288)):
    w, h = size
    return Camera.from_matrices(name, size, [[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]],
                                np.zeros(5), *look_at(centre, target))


@pytest.fixture(scope="module")
def scene():
    model = default_model()
    sk = model.skeleton
    theta = np.zeros(sk.n_dofs)
    theta[:3] = [0.0, 0.0, 1.0]
    for name, v in (("shoulder_l_flex", 0.9), ("elbow_l_flex", 1.2), ("hip_r_flex", 0.4)):
        theta[sk.dof_index(name)] = v
    pose = Pose(model, theta, np.ones(len(sk.parts)), model.unit_shape(), np.ones((len(model), 3)))
    cams = [camera(n, np.array(c, float), [0.0, 0.0, 1.0]) for n, c in
            (("front", [3.5, 0.3, 1.3]), ("side", [0.4, 3.5, 1.2]), ("back", [-3.4, -0.5, 1.1]))]
    # points on the body's surface: the field's threshold crossing along random rays from
    # inside each part
    g = np.random.default_rng(2)
    T = pose.W[[p.node for p in sk.parts]]
    starts = T[g.integers(0, len(sk.parts), 1200), :3, 3]
    d = g.normal(size=(1200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ts = np.linspace(0, 0.4, 801)
    F, _ = pose.body_field((starts[:, None] + ts[None, :, None] * d[:, None]).reshape(-1, 3))
    out = F.reshape(1200, -1) < model.threshold
    first = np.argmax(out, axis=1)
    keep = out.any(axis=1) & (first > 0)
    X = starts[keep] + ts[first[keep], None] * d[keep]
    _, grad = pose.body_field(X)
    normals = -grad / np.linalg.norm(grad, axis=1, keepdims=True)
    return pose, cams, X, normals


def test_the_bounds_hold_the_field_sampled_densely_along_the_segment(scene):
    pose, cams, X, _ = scene
    u = cams[0].centre[None] - X
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    lower, upper = segment_field_bounds(pose, X, u, 0.01, 1.0, chunk=500)
    ts = np.linspace(0.01, 1.0, 991)                           # 1 mm steps
    F, _ = pose.body_field((X[:, None] + ts[None, :, None] * u[:, None]).reshape(-1, 3))
    dense = F.reshape(len(X), -1).max(axis=1)
    assert np.all(dense <= upper * (1 + 1e-9))
    assert np.all(dense >= lower * (1 - 1e-3))
    T = pose.model.threshold
    assert (lower >= T).sum() > 40 and (upper < T).sum() > 40   # both kinds of ray occur


def test_visibility_agrees_with_sampling_every_ray(scene):
    """The old rule, every ray sampled every 2 mm, as the slow reference."""
    pose, cams, X, normals = scene
    vis = visible_cameras(pose, cams, X, normals, margin=0.01, reach=1.0)
    T = pose.model.threshold
    s = np.arange(0.01, 1.0 + 1e-9, 0.002)
    agree = []
    for c, cam in enumerate(cams):
        u = cam.centre[None] - X
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        facing = np.einsum("ij,ij->i", u, normals) > 0.1
        inside = cam.in_image(cam.project(X), margin=10.0)
        F, _ = pose.body_field((X[:, None] + s[None, :, None] * u[:, None]).reshape(-1, 3))
        ref = facing & inside & (F.reshape(len(X), -1) < T).all(axis=1)
        agree.append(np.mean(vis[c] == ref))
        assert (facing & inside & ~ref).sum() > 10        # points hidden by the body
        assert ref.sum() > 80
    assert min(agree) > 0.995, agree


def test_the_sampled_field_kernel_matches_numpy_on_lines_near_the_threshold():
    """``_reaches`` (compiled) against the field summed by numpy at every sample."""
    from mocaplab.fitting.reacquire import _reaches

    g = np.random.default_rng(5)
    n, m = 400, 12
    A = g.uniform(1.0, 40.0, (n, m))
    t_min = g.uniform(-0.2, 1.2, (n, m))                  # each quadratic's vertex
    B = -2.0 * A * t_min
    C = A * t_min**2 + g.uniform(0.3, 2.0, (n, m))
    logw = np.log(g.uniform(0.3, 1.0, m))
    s = np.arange(0.025, 0.8 + 1e-9, 0.02)
    F = np.exp(logw - 2.0 * ((A[:, None] * s[None, :, None] + B[:, None]) * s[None, :, None]
                             + C[:, None])).sum(axis=2)
    for T in (0.35, 0.5, 0.65):
        ref = (F >= T).any(axis=1)
        assert 0.1 < ref.mean() < 0.9                        # both answers occur
        np.testing.assert_array_equal(_reaches(A, B, C, logw, s, T), ref)


def test_first_per_part_keeps_the_first_entries_of_every_part_in_the_keys_order():
    """Against sorting each part's entries by the keys one part at a time."""
    rng = np.random.default_rng(3)
    parts = rng.integers(-1, 6, 500)
    recent = rng.integers(0, 8, 500)          # ties, broken by the second key
    rank = rng.permutation(500)
    for n in (1, 7, 40, 1000):
        got = _first_per_part(parts, -recent, rank, n=n)
        want = []
        for p in np.unique(parts):
            idx = np.nonzero(parts == p)[0]
            idx = sorted(idx, key=lambda i: (-recent[i], rank[i]))
            want += idx[:n]
        assert got.tolist() == sorted(want)
        counts = np.bincount(parts[got] + 1, minlength=7)
        assert counts.max() <= n and (n < 1000 or len(got) == 500)
    assert len(_first_per_part(parts[:0], recent[:0], rank[:0], n=3)) == 0
