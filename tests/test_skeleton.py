import numpy as np
import pytest

from mocaplab.body.skeleton import default_skeleton, skeleton_from_dict
from mocaplab.errors import ConfigError, ShapeError


def test_default_skeleton():
    sk = default_skeleton()
    assert len(sk.parts) == 17 and sk.n_dofs == 36
    J = sk.joint_positions(sk.rest_state())
    i = sk.dof_index
    assert np.allclose(J[i("knee_l_flex")] - J[i("hip_l_flex")], [0, 0, -0.42])
    assert J[i("shoulder_l_flex"), 1] > 0 > J[i("shoulder_r_flex"), 1]


def test_bone_lengths_do_not_change_with_the_pose(rng):
    sk = default_skeleton()
    theta = rng.uniform(-1, 1, (50, sk.n_dofs))
    scales = rng.uniform(0.8, 1.2, len(sk.parts))
    ends = sk.part_ends(theta, scales)
    L = np.linalg.norm(ends[..., 1, :] - ends[..., 0, :], axis=-1)
    assert np.allclose(L, sk.bone_lengths(scales)[None], atol=1e-12)
    T = sk.forward(theta, scales)
    R = T[..., :3, :3]
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)


def test_single_dof_joints_rotate_about_their_axis():
    sk = default_skeleton()
    th = sk.state_from_dict({"knee_l_flex": np.deg2rad(90)})
    J = sk.joint_positions(th)
    i = sk.dof_index
    # knee flexion swings the shank backwards (-x) in the sagittal plane
    assert np.allclose(J[i("ankle_l_flex")] - J[i("knee_l_flex")], [-0.42, 0, 0], atol=1e-12)
    th = sk.state_from_dict({"hip_l_flex": np.deg2rad(90)})
    J = sk.joint_positions(th)
    assert np.allclose(J[i("knee_l_flex")] - J[i("hip_l_flex")], [0.42, 0, 0], atol=1e-12)


def test_local_transforms_match_a_dof_by_dof_construction(rng):
    """Batched transforms against each DoF's own: scipy's rotation about its axis (or a move
    along it), its offset times its part's length coefficient."""
    from scipy.spatial.transform import Rotation

    sk = default_skeleton()
    theta = rng.uniform(-1.5, 1.5, (4, 3, sk.n_dofs))
    scales = rng.uniform(0.8, 1.2, (3, len(sk.parts)))
    L = sk.local_transforms(theta, scales)
    assert L.shape == (4, 3, sk.n_dofs, 4, 4)
    assert any(d.kind == "translation" for d in sk.dofs)
    for a in range(4):
        for b in range(3):
            for i, d in enumerate(sk.dofs):
                off = np.array(d.offset) * (scales[b, d.scale] if d.scale >= 0 else 1.0)
                want = np.eye(4)
                if d.kind == "translation":
                    want[:3, 3] = off + theta[a, b, i] * np.array(d.axis)
                else:
                    want[:3, :3] = Rotation.from_rotvec(theta[a, b, i] * np.array(d.axis)).as_matrix()
                    want[:3, 3] = off
                assert np.allclose(L[a, b, i], want, atol=1e-12), d.name
    assert np.allclose(sk.local_transforms(theta[0, 0]), sk.local_transforms(theta[0, 0],
                                                                          sk.unit_scales()))


def test_shape_checks():
    sk = default_skeleton()
    with pytest.raises(ShapeError, match=r"theta: expected shape \(\.\.\., 36\)"):
        sk.forward(np.zeros(3))


def test_malformed_skeleton_data():
    with pytest.raises(ConfigError, match=r"dof\[1\].parent: 'nowhere'"):
        skeleton_from_dict({"dof": [{"name": "a"}, {"name": "b", "parent": "nowhere"}],
                            "part": [{"name": "p", "node": "a", "bone": [0, 0, 1]}]})
    with pytest.raises(ConfigError, match=r"dof\[0\].axis"):
        skeleton_from_dict({"dof": [{"name": "a", "axis": [1, 1, 0]}],
                            "part": [{"name": "p", "node": "a", "bone": [0, 0, 1]}]})


def _chain_jacobian(sk, theta, node, pts, scales):
    """The slow reference: walk the chain from the root to ``node`` one DoF at a time."""
    W = sk.forward(theta, scales)
    X = pts @ W[node, :3, :3].T + W[node, :3, 3]
    Jt = np.zeros((len(pts), 3, sk.n_dofs))
    Js = np.zeros((len(pts), 3, len(sk.parts)))
    for i in sk.ancestors(node):
        d = sk.dofs[i]
        Rp = W[d.parent, :3, :3] if d.parent >= 0 else np.eye(3)
        axis = Rp @ np.array(d.axis)
        for n in range(len(pts)):
            Jt[n, :, i] = axis if d.kind == "translation" else np.cross(axis, X[n] - W[i, :3, 3])
            if d.scale >= 0:
                Js[n, :, d.scale] += Rp @ np.array(d.offset)
    return X, Jt, Js


def test_points_on_many_nodes_at_once_match_the_chain_walk(rng):
    sk = default_skeleton()
    theta = rng.uniform(-0.8, 0.8, sk.n_dofs)
    theta[:3] = [0.2, 0.4, 1.0]
    scales = rng.uniform(0.85, 1.15, len(sk.parts))
    nodes = rng.integers(0, sk.n_dofs, 60)
    pts = rng.normal(0, 0.1, (60, 3))
    X, Jt, Js = sk.points_jacobian(theta, nodes, pts, scales)
    assert np.abs(Jt).max() > 0.1 and np.abs(Js).max() > 0.1
    for n in range(len(pts)):
        Xr, Jtr, Jsr = _chain_jacobian(sk, theta, int(nodes[n]), pts[n:n + 1], scales)
        assert np.allclose(X[n], Xr[0], atol=1e-14)
        assert np.allclose(Jt[n], Jtr[0], atol=1e-13) and np.allclose(Js[n], Jsr[0], atol=1e-13)
    with pytest.raises(ShapeError, match="nodes"):
        sk.points_jacobian(theta, nodes[:5], pts, scales)
    with pytest.raises(ShapeError, match="nodes"):
        sk.points_jacobian(theta, np.full(60, sk.n_dofs), pts, scales)


def test_point_jacobians_match_finite_differences(rng):
    sk = default_skeleton()
    theta = rng.uniform(-0.6, 0.6, sk.n_dofs)
    theta[:3] = [0.3, -0.2, 0.95]
    scales = rng.uniform(0.9, 1.1, len(sk.parts))
    for part in ("hand_l", "foot_r", "head", "pelvis"):
        node = sk.parts[sk.part_index(part)].node
        pts = rng.normal(0, 0.05, (7, 3))
        _, Jt, Js = sk.point_jacobian(theta, node, pts, scales)
        h = 1e-6
        for i in range(sk.n_dofs):
            d = np.zeros(sk.n_dofs)
            d[i] = h
            num = (sk.point_jacobian(theta + d, node, pts, scales)[0]
                   - sk.point_jacobian(theta - d, node, pts, scales)[0]) / (2 * h)
            assert np.allclose(Jt[:, :, i], num, atol=1e-7), (part, sk.dof_names[i])
        for k in range(len(sk.parts)):
            d = np.zeros(len(sk.parts))
            d[k] = h
            num = (sk.point_jacobian(theta, node, pts, scales + d)[0]
                   - sk.point_jacobian(theta, node, pts, scales - d)[0]) / (2 * h)
            assert np.allclose(Js[:, :, k], num, atol=1e-7), (part, k)
        # the chain really moves the point: non-zero columns exactly for its ancestors
        moving = np.abs(Jt).sum(axis=(0, 1)) > 0
        assert set(np.nonzero(moving)[0]) <= set(sk.ancestors(node))
        assert moving[sk.dof_index("root_tx")]
