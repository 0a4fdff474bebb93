import numpy as np

from data_synth.body import body_scales, build_body
from data_synth.config import MotionConfig, SubjectConfig
from data_synth.motion import gait_angles, walk_states
from mocaplab.body.skeleton import default_skeleton


def test_gait_curves_have_the_shape_of_normal_gait():
    g = {k: np.rad2deg(v) for k, v in gait_angles(np.linspace(0, 1, 201)).items()}
    assert 25 < g["hip_flex"][0] < 35 and -14 < g["hip_flex"].min() < -6
    assert 55 < g["knee_flex"].max() < 68 and g["knee_flex"][:70].max() < 25
    assert -22 < g["ankle_flex"].min() < -12 and 6 < g["ankle_flex"].max() < 14


def test_walk_over_thirty_frames():
    sk = default_skeleton()
    cfg = SubjectConfig()
    scales = body_scales(sk, cfg)
    mesh = build_body(sk, cfg, np.random.default_rng(0))
    feet = [sk.part_index(n) for n in ("foot_l", "foot_r")]

    def lowest(states):
        T = sk.part_transforms(states, scales)
        return np.minimum(*[(np.einsum("tj,vj->tv", T[:, p, 2, :3], mesh.vertices[
            mesh.vertex_part == p]) + T[:, p, 2, 3, None]).min(1) for p in feet])

    m = MotionConfig()
    t = np.arange(m.frames) / m.fps
    X = walk_states(sk, m, t, np.random.default_rng(1), lowest)
    assert t[-1] >= m.cycle * 0.95  # at least one gait cycle (27.5 frames)
    assert np.max(np.abs(lowest(X))) < 1e-9  # a foot is on the ground in every frame
    z = X[:, sk.dof_index("root_tz")]
    assert 0.015 < z.max() - z.min() < 0.07
    x = X[:, sk.dof_index("root_tx")]
    assert np.allclose(np.diff(x).mean() * m.fps, m.speed, rtol=0.02)
    # arms swing in antiphase with the legs
    sh = X[:, sk.dof_index("shoulder_l_flex")]
    hip = X[:, sk.dof_index("hip_l_flex")]
    assert np.corrcoef(sh, hip)[0, 1] < -0.5
    assert np.rad2deg(sh.max() - sh.min()) > 25
