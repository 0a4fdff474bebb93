"""BVH and glTF export, read back by third-party readers.

BVH files are parsed by bvhio, whose forward kinematics (float32 glm) must
put every joint where the skeleton has it; .glb files are checked by the
Khronos glTF validator (the npm package, run with Node.js) and read back with
pygltflib, with skinning and joint transforms recomputed from the file.
"""


import bvhio
import glm
import numpy as np
import pygltflib
import pytest
from scipy.spatial.transform import Rotation

from data_synth.config import MotionConfig
from data_synth.motion import walk_states
from mocaplab.body.model import default_model
from mocaplab.body.skeleton import default_skeleton, skeleton_from_dict
from mocaplab.body.skin import Skin, layered_skin
from mocaplab.errors import ConfigError, ShapeError
from mocaplab.export import (
    YUP_FROM_ZUP,
    bvh_text,
    euler_zxy_from_matrix,
    glb_bytes,
    write_bvh,
    write_glb,
)

C = np.asarray(YUP_FROM_ZUP)


@pytest.fixture(scope="module")
def skeleton():
    return default_skeleton()


@pytest.fixture(scope="module")
def scales(skeleton):
    return np.random.default_rng(3).uniform(0.9, 1.1, len(skeleton.parts))


def random_states(skeleton, n, rng):
    """States uniform within the joint limits, the pelvis within 2 m of the origin."""
    lim = skeleton.limits.copy()
    lim[[i for i, d in enumerate(skeleton.dofs) if d.kind == "translation"]] = (-2.0, 2.0)
    return rng.uniform(lim[:, 0], lim[:, 1], size=(n, skeleton.n_dofs))


@pytest.fixture(scope="module")
def motions(skeleton):
    cfg = MotionConfig()
    walk = walk_states(skeleton, cfg, np.arange(cfg.frames) / cfg.fps, np.random.default_rng(1))
    return {"random": random_states(skeleton, 40, np.random.default_rng(2)), "walk": walk}


# -- BVH ---------------------------------------------------------------------------
def bvhio_positions(path, names):
    """World positions (T, P, 3) of the named joints and of their End Sites (NaN for inner joints), by bvhio.

    bvhio turns each joint so that its local +Y points at its tip (the End
    Site for a leaf), so a leaf's tip is ``(0, |End Site|, 0)`` in its frame.
    """
    bvh = bvhio.readAsBvh(str(path))
    tips = {j.Name: glm.length(j.EndSite) for j, _, _ in bvh.Root.layout() if not j.Children}
    root = bvhio.readAsHierarchy(str(path))
    X, E = np.zeros((bvh.FrameCount, len(names), 3)), np.full((bvh.FrameCount, len(names), 3), np.nan)
    for k in range(bvh.FrameCount):
        root.loadPose(k)
        joints = {j.Name: j for j, _, _ in root.layout()}
        for p, name in enumerate(names):
            X[k, p] = joints[name].PositionWorld
            if name in tips:
                E[k, p] = joints[name].pointToWorld(glm.vec3(0.0, tips[name], 0.0))
    return X, E


def expected_positions(skeleton, thetas, scales, R, scale):
    T = skeleton.part_transforms(thetas, scales)
    ends = skeleton.part_ends(thetas, scales)[..., 1, :]
    return scale * T[..., :3, 3] @ R.T, scale * ends @ R.T


def leaves(skeleton):
    return set(range(len(skeleton.parts))) - set(skeleton.part_parents.tolist())


def check_fk(tmp_path, skeleton, thetas, scales, up, scale):
    """Max deviation (metres) of bvhio's joint and End Site positions from the skeleton's.

    bvhio computes in float32: its own rounding is a few 1e-7 m within 2 m of
    the origin, well above that of the file (9 decimals).
    """
    R = C if up == "y" else np.eye(3)
    path = tmp_path / "motion.bvh"
    write_bvh(path, skeleton, thetas, scales, up=up, scale=scale)
    X, E = bvhio_positions(path, [p.bvh for p in skeleton.parts])
    X0, E0 = expected_positions(skeleton, thetas, scales, R, scale)
    cols = sorted(leaves(skeleton))
    assert np.isfinite(E[:, cols]).all()
    return max(np.abs(X - X0).max(), np.abs(E[:, cols] - E0[:, cols]).max()) / scale


@pytest.mark.parametrize("motion", ["random", "walk"])
def test_bvhio_forward_kinematics_reproduces_the_skeleton(tmp_path, skeleton, scales, motions, motion):
    err = check_fk(tmp_path, skeleton, motions[motion], scales, "y", 1.0)
    print(f"bvhio FK, {motion}: max deviation {err:.2e} m")
    assert err < 1e-6


def test_bvh_z_up_in_centimetres(tmp_path, skeleton, scales, motions):
    err = check_fk(tmp_path, skeleton, motions["walk"], scales, "z", 100.0)
    print(f"bvhio FK, z up, cm: max deviation {err:.2e} m")
    assert err < 1e-6
    text = bvh_text(skeleton, motions["walk"][:1], scales, up="z", scale=100.0)
    offset = text.split("JOINT Spine")[1].splitlines()[2].split()
    T = skeleton.part_transforms(skeleton.rest_state(), scales)
    hips, spine = skeleton.part_index("pelvis"), skeleton.part_index("abdomen")
    want = 100.0 * (np.linalg.inv(T[hips]) @ T[spine])[:3, 3]
    assert offset[0] == "OFFSET" and np.allclose([float(v) for v in offset[1:]], want, atol=1e-9)


def channels_of(text):
    """``{joint: [channels]}`` and the motion (T, N) from BVH text, in file order."""
    out, name = {}, None
    lines = text.splitlines()
    for line in lines[:lines.index("MOTION")]:
        words = line.split()
        if words[0] in ("ROOT", "JOINT"):
            name = words[1]
        elif words[0] == "CHANNELS":
            out[name] = words[2:]
    rows = [[float(v) for v in line.split()] for line in lines[lines.index("MOTION") + 3:]]
    return out, np.array(rows)


def column(channels, joint, channel):
    k = 0
    for name, chs in channels.items():
        if name == joint:
            return k + chs.index(channel)
        k += len(chs)
    raise KeyError(joint)


@pytest.mark.parametrize(("up", "hips", "flex"), [
    ("y", ["Xposition", "Yposition", "Zposition", "Yrotation", "Xrotation", "Zrotation"], "Xrotation"),
    ("z", ["Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"], "Yrotation"),
])
def test_bvh_one_channel_per_dof(skeleton, motions, up, hips, flex):
    th = motions["random"][:5]
    text = bvh_text(skeleton, th, up=up)
    channels, motion = channels_of(text)
    assert channels["Hips"] == hips
    assert sum(map(len, channels.values())) == skeleton.n_dofs == motion.shape[1]
    # hip flexion turns about our -y: the file's X (y up) or Y (z up) axis, by -theta
    assert np.allclose(motion[:, column(channels, "LeftUpLeg", flex)],
                       -np.rad2deg(th[:, skeleton.dof_index("hip_l_flex")]), atol=1e-8)
    up_axis = "Yposition" if up == "y" else "Zposition"
    assert np.allclose(motion[:, column(channels, "Hips", up_axis)], th[:, skeleton.dof_index("root_tz")],
                       atol=1e-8)
    assert text.splitlines()[-len(th) - 1] == "Frame Time: 0.040000000"


OBLIQUE = {
    "model": {"name": "oblique"},
    "dof": [
        {"name": "tx", "kind": "translation", "axis": [1.0, 0.0, 0.0]},
        {"name": "ty", "parent": "tx", "kind": "translation", "axis": [0.0, 1.0, 0.0]},
        {"name": "tz", "parent": "ty", "kind": "translation", "axis": [0.0, 0.0, 1.0], "offset": [0, 0, 1]},
        {"name": "tilt", "parent": "tz", "axis": [0.6, 0.0, 0.8]},
        {"name": "elbow", "parent": "tilt", "offset": [0.0, 0.1, 0.3], "scale": "base",
         "axis": [0.70710678118654757, 0.70710678118654757, 0.0]},
        {"name": "elbow_twist", "parent": "elbow", "axis": [0.0, 0.0, 1.0]},
        {"name": "wrist_a", "parent": "elbow_twist", "offset": [0.0, 0.0, 0.25], "scale": "arm",
         "axis": [0.0, 0.0, 1.0]},
        {"name": "wrist_b", "parent": "wrist_a", "offset": [0.05, 0.0, 0.0], "axis": [1.0, 0.0, 0.0]},
    ],
    "part": [
        {"name": "base", "bvh": "Base", "node": "tilt", "bone": [0.0, 0.0, 0.3]},
        {"name": "arm", "bvh": "Arm", "node": "elbow_twist", "bone": [0.0, 0.0, 0.25]},
        {"name": "hand", "bvh": "Hand", "node": "wrist_b", "bone": [0.1, 0.0, 0.0]},
    ],
}


def test_bvh_euler_fallback_for_oblique_axes(tmp_path):
    sk = skeleton_from_dict(OBLIQUE)
    th = np.random.default_rng(4).uniform(-1.5, 1.5, size=(30, sk.n_dofs))
    scales = np.array([1.1, 0.9, 1.0])
    channels, _ = channels_of(bvh_text(sk, th, scales))
    assert channels == {
        "Base": ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"],
        "Arm": ["Zrotation", "Xrotation", "Yrotation"],
        # a moving offset (wrist_b sits 5 cm from wrist_a's axis) needs position channels
        "Hand": ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]}
    for up in ("y", "z"):
        err = check_fk(tmp_path, sk, th, scales, up, 1.0)
        print(f"bvhio FK, Euler fallback, {up} up: max deviation {err:.2e} m")
        assert err < 1e-6


def test_euler_zxy_reproduces_rotations_including_gimbal_lock():
    R = Rotation.random(500, random_state=5).as_matrix()
    locked = Rotation.from_euler("ZXY", [[0.3, np.pi / 2, -0.4], [1.0, -np.pi / 2, 2.0],
                                         [0.1, np.pi / 2 - 1e-10, 0.2]]).as_matrix()
    R = np.concatenate([R, locked])
    a, b, c = np.moveaxis(euler_zxy_from_matrix(R), -1, 0)
    back = Rotation.from_euler("ZXY", np.stack([a, b, c], 1)).as_matrix()
    assert np.abs(back - R).max() < 1e-12
    assert np.all(np.abs(b) <= np.pi / 2)


def test_write_bvh_is_the_text_and_leaves_no_temporary(tmp_path, skeleton, motions):
    path = tmp_path / "walk.bvh"
    write_bvh(path, skeleton, motions["walk"], fps=30.0)
    assert path.read_text() == bvh_text(skeleton, motions["walk"], fps=30.0)
    assert [p.name for p in tmp_path.iterdir()] == ["walk.bvh"]
    assert f"Frames: {len(motions['walk'])}" in path.read_text()


@pytest.mark.parametrize(("bad", "error", "match"), [
    (lambda D, P: {"thetas": np.zeros(D)}, ShapeError, r"thetas: expected shape \(T, {D}\)"),
    (lambda D, P: {"thetas": np.zeros((3, D - 1))}, ShapeError,
     r"thetas: expected shape \(T, {D}\).*got shape \(3, {D1}\)"),
    (lambda D, P: {"thetas": np.zeros((0, D))}, ShapeError, r"T >= 1"),
    (lambda D, P: {"thetas": np.full((2, D), np.nan)}, ConfigError,
     r"thetas: expected finite values, frame 0"),
    (lambda D, P: {"scales": np.ones(P + 1)}, ShapeError, r"scales: expected shape \({P},\)"),
    (lambda D, P: {"scales": -np.ones(P)}, ConfigError, r"scales: expected finite coefficients > 0"),
    (lambda D, P: {"up": "x"}, ConfigError, r"up: expected 'y' .* or 'z'"),
    (lambda D, P: {"fps": 0.0}, ConfigError, r"fps: expected a finite number > 0, got 0.0"),
    (lambda D, P: {"scale": np.inf}, ConfigError, r"scale: expected a finite number > 0"),
], ids=["one-frame-1d", "wrong-D", "no-frames", "nan", "wrong-P", "negative-scales", "up", "fps", "scale"])
def test_bvh_bad_arguments(skeleton, bad, error, match):
    D, P = skeleton.n_dofs, len(skeleton.parts)
    args = {"thetas": np.zeros((2, D))} | bad(D, P)
    with pytest.raises(error, match=match.format(D=D, D1=D - 1, P=P)):
        bvh_text(skeleton, args.pop("thetas"), **args)


def test_bvh_needs_one_root_part():
    d = {"dof": [{"name": "a"}, {"name": "b"}],
         "part": [{"name": "one", "node": "a", "bone": [0, 0, 1]},
                  {"name": "two", "node": "b", "bone": [0, 0, 1]}]}
    with pytest.raises(ConfigError, match=r"exactly one root part.*\['one', 'two'\]"):
        bvh_text(skeleton_from_dict(d), np.zeros((1, 2)))


# -- glTF ----------------------------------------------------------------------------
def tube_skin(skeleton, scales, *, sides=8, rings=4, radius=0.03):
    """A tube of vertices around every bone at the rest pose, weighted to its part;
    the ring at a part's proximal end is shared half and half with the parent part."""
    bind = skeleton.part_transforms(skeleton.rest_state(), scales)
    parents = skeleton.part_parents
    phi = 2 * np.pi * np.arange(sides) / sides
    V, N, J, W, F, piece = [], [], [], [], [], []
    for j, part in enumerate(skeleton.parts):
        bone = np.asarray(part.bone) * scales[j]
        u = bone / np.linalg.norm(bone)
        e1 = np.cross(u, [0.3, 0.5, 0.8])
        e1 /= np.linalg.norm(e1)
        radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * np.cross(u, e1)
        base = sum(map(len, V))
        for a, t in enumerate(np.linspace(0.0, 1.0, rings)):
            V.append((t * bone + radius * radial) @ bind[j, :3, :3].T + bind[j, :3, 3])
            N.append(radial @ bind[j, :3, :3].T)
            blend = a == 0 and parents[j] >= 0
            J.append(np.tile([j, parents[j] if blend else 0, 0, 0], (sides, 1)))
            W.append(np.tile([0.5, 0.5, 0, 0] if blend else [1.0, 0, 0, 0], (sides, 1)))
            piece.append(np.full(sides, j))
        for a in range(rings - 1):
            i = np.arange(sides)
            p00, p01 = base + a * sides + i, base + a * sides + (i + 1) % sides
            p10, p11 = p00 + sides, p01 + sides
            F += [np.stack([p00, p01, p11], 1), np.stack([p00, p11, p10], 1)]
    cat = np.concatenate
    return Skin(cat(V), cat(F), cat(N), cat(J), cat(W), bind, cat(piece))


@pytest.fixture(scope="module")
def skin(skeleton, scales):
    return tube_skin(skeleton, scales)


def with_random_influences(skin, n_parts, rng):
    """Four distinct parts per vertex with random weights."""
    joints = np.argsort(rng.random((skin.n_vertices, n_parts)), axis=1)[:, :4]
    weights = rng.dirichlet(np.ones(4), size=skin.n_vertices)
    return Skin(skin.vertices, skin.faces, skin.normals, joints, weights, skin.bind, skin.piece)


def layered(scales):
    """The real layered skin of the default model, bound standing at rest."""
    model = default_model()
    theta = model.skeleton.rest_state()
    theta[model.skeleton.dof_index("root_tz")] = 0.95
    return layered_skin(model, theta, scales, sections=3, around=16, subdivisions=2)


@pytest.mark.parametrize(("animated", "influences"),
                         [(False, "tubes"), (True, "tubes"), (True, "random"), (True, "layered")])
def test_glb_passes_the_khronos_validator(gltf_validator, skin, skeleton, scales, motions, animated,
                                          influences):
    if influences == "random":
        skin = with_random_influences(skin, len(skeleton.parts), np.random.default_rng(6))
    if influences == "layered":
        skin = layered(scales)
    data = glb_bytes(skin, skeleton, motions["walk"] if animated else None, scales)
    report = gltf_validator(data)
    issues = report["issues"]
    print(f"glTF validator {report['validatorVersion']}: {issues['numErrors']} errors, "
          f"{issues['numWarnings']} warnings, {issues['numInfos']} infos, {issues['numHints']} hints")
    assert issues["numErrors"] == 0, issues["messages"]
    assert issues["numWarnings"] == 0, issues["messages"]
    assert report["info"]["animationCount"] == int(animated)
    assert report["info"]["totalVertexCount"] == skin.n_vertices
    assert report["info"]["hasSkins"] and report["info"]["totalTriangleCount"] == len(skin.faces)


def test_glb_refuses_scales_other_than_the_skins(gltf_validator, skeleton, motions):
    """A skin bound with a longer left thigh, animated with unit scales, would stretch the
    thigh as it moves: without its scales the export says so; with them it is valid."""
    s = skeleton.unit_scales()
    s[skeleton.part_index("thigh_l")] = 1.1
    skin = layered(s)
    with pytest.raises(ConfigError, match=r"scales: the skin was bound with other limb lengths than "
                       r"the default scales.*'shank_l' is 0.4620 m from its parent part 'thigh_l'.*"
                       r"0.4200 m"):
        glb_bytes(skin, skeleton, motions["walk"])
    with pytest.raises(ConfigError, match=r"other limb lengths than the scales given"):
        glb_bytes(skin, skeleton, motions["walk"], s * 1.001)
    issues = gltf_validator(glb_bytes(skin, skeleton, motions["walk"], s))["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
    glb_bytes(skin, skeleton)  # the bind pose alone needs no scales


def test_the_validator_reports_a_broken_file(gltf_validator, skin, skeleton):
    data = glb_bytes(skin, skeleton)
    assert data.count(b'"mode":4') == 1
    issues = gltf_validator(data.replace(b'"mode":4', b'"mode":9'))["issues"]
    assert issues["numErrors"] >= 1


def read_glb(data):
    """The glTF document (pygltflib) and ``accessor(i) -> ndarray`` (count, ...)."""
    gltf = pygltflib.GLTF2.load_from_bytes(data)
    blob = gltf.binary_blob()
    dtypes = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
    sizes = {"SCALAR": (), "VEC3": (3,), "VEC4": (4,), "MAT4": (4, 4)}

    def accessor(i):
        a = gltf.accessors[i]
        view = gltf.bufferViews[a.bufferView]
        shape = sizes[a.type]
        n = a.count * int(np.prod(shape))
        x = np.frombuffer(blob, dtypes[a.componentType], n, (view.byteOffset or 0) + (a.byteOffset or 0))
        x = x.reshape((a.count,) + shape).astype(np.float64)
        return np.swapaxes(x, -1, -2) if shape == (4, 4) else x  # column-major

    return gltf, accessor


def world_transforms(gltf, trs):
    """World matrices (N, 4, 4) of every node from ``trs[node] = (translation, rotation)``."""
    parent = {c: i for i, n in enumerate(gltf.nodes) for c in (n.children or [])}
    W = {}

    def world(i):
        if i not in W:
            t, q = trs.get(i, (None, None))
            M = np.eye(4)
            M[:3, :3] = Rotation.from_quat([0, 0, 0, 1] if q is None else q).as_matrix()
            M[:3, 3] = 0.0 if t is None else t
            W[i] = world(parent[i]) @ M if i in parent else M
        return W[i]

    return np.array([world(i) for i in range(len(gltf.nodes))])


def test_glb_round_trip(tmp_path, skin, skeleton, scales, motions):
    thetas = motions["walk"]
    path = tmp_path / "walk.glb"
    write_glb(path, skin, skeleton, thetas, scales, fps=25.0)
    gltf, accessor = read_glb(path.read_bytes())
    P = len(skeleton.parts)
    prim = gltf.meshes[0].primitives[0]
    X = accessor(prim.attributes.POSITION)
    assert len(X) == skin.n_vertices
    assert np.abs(X - skin.vertices @ C.T).max() < 1e-6
    assert [gltf.nodes[j].name for j in gltf.skins[0].joints] == [p.bvh for p in skeleton.parts]
    joints = accessor(prim.attributes.JOINTS_0).astype(int)
    weights = accessor(prim.attributes.WEIGHTS_0)
    assert np.allclose(weights.sum(1), 1.0, atol=1e-6)
    ibm = accessor(gltf.skins[0].inverseBindMatrices)
    anim = gltf.animations[0]
    times = accessor(anim.samplers[0].input)
    assert np.allclose(times, np.arange(len(thetas)) / 25.0)

    worst_joint = worst_vertex = 0.0
    for k in range(0, len(thetas), 3):
        trs = {i: (n.translation, n.rotation) for i, n in enumerate(gltf.nodes)}
        for ch in anim.channels:
            t, q = trs[ch.target.node]
            value = accessor(anim.samplers[ch.sampler].output)[k]
            trs[ch.target.node] = (value, q) if ch.target.path == "translation" else (t, value)
        W = world_transforms(gltf, trs)[gltf.skins[0].joints]
        T = skeleton.part_transforms(thetas[k], scales)
        want = np.einsum("ij,pjk,lk->pil", np.block([[C, np.zeros((3, 1))], [0, 0, 0, 1]]), T,
                         np.block([[C, np.zeros((3, 1))], [0, 0, 0, 1]]))
        worst_joint = max(worst_joint, np.abs(W - want).max())
        M = np.einsum("vk,vkij->vij", weights, (W @ ibm)[joints])
        skinned = np.einsum("vij,vj->vi", M[:, :3, :3], X) + M[:, :3, 3]
        worst_vertex = max(worst_vertex, np.abs(skinned - skin.posed(T)[0] @ C.T).max())
    print(f"glb round trip: joints {worst_joint:.1e}, skinned vertices {worst_vertex:.1e} (float32 file)")
    assert worst_joint < 1e-6
    assert worst_vertex < 2e-6
    assert len(anim.channels) == 2 * P


def test_glb_without_motion_holds_the_bind_pose(skin, skeleton):
    gltf, accessor = read_glb(glb_bytes(skin, skeleton))
    assert not gltf.animations
    W = world_transforms(gltf, {i: (n.translation, n.rotation) for i, n in enumerate(gltf.nodes)})
    W = W[gltf.skins[0].joints]
    ibm = accessor(gltf.skins[0].inverseBindMatrices)
    assert np.abs(W @ ibm - np.eye(4)).max() < 1e-6
    mesh_node = next(n for n in gltf.nodes if n.mesh is not None)
    assert mesh_node.skin == 0 and mesh_node.translation is None and mesh_node.rotation is None


def test_glb_merges_repeated_joints_and_clears_unused_slots(skin, skeleton):
    joints = np.array(skin.joints).copy()
    weights = np.array(skin.weights).copy()
    joints[0], weights[0] = [3, 3, 7, 5], [0.25, 0.25, 0.5, 0.0]
    odd = Skin(skin.vertices, skin.faces, skin.normals, joints, weights, skin.bind, skin.piece)
    gltf, accessor = read_glb(glb_bytes(odd, skeleton))
    prim = gltf.meshes[0].primitives[0]
    assert accessor(prim.attributes.JOINTS_0)[0].tolist() == [3, 0, 7, 0]
    assert accessor(prim.attributes.WEIGHTS_0)[0].tolist() == [0.5, 0.0, 0.5, 0.0]


def test_glb_ignores_coefficients_that_scale_no_offset(skeleton, motions):
    """A longer hand is in the mesh alone: the animation with unit scales is the right one."""
    s = skeleton.unit_scales()
    s[skeleton.part_index("hand_l")] = 1.3
    skin = tube_skin(skeleton, s)
    gltf, accessor = read_glb(glb_bytes(skin, skeleton, motions["walk"][:2]))
    anim = gltf.animations[0]
    ch = next(c for c in anim.channels if c.target.node == skeleton.part_index("hand_l")
              and c.target.path == "translation")
    T = skeleton.part_transforms(motions["walk"][1], s)
    local = np.linalg.inv(T[skeleton.part_index("forearm_l")]) @ T[skeleton.part_index("hand_l")]
    assert np.allclose(accessor(anim.samplers[ch.sampler].output)[1], C @ local[:3, 3], atol=1e-6)


def test_glb_bad_arguments(skin, skeleton):
    with pytest.raises(ShapeError, match=r"skin.bind: expected shape \(3, 4, 4\)"):
        glb_bytes(skin, skeleton_from_dict(OBLIQUE))
    D, P = skeleton.n_dofs, len(skeleton.parts)
    bad = Skin(skin.vertices, skin.faces, skin.normals, np.array(skin.joints) + P, skin.weights,
               skin.bind, skin.piece)
    with pytest.raises(ShapeError, match=rf"skin.joints: expected part indices in 0..{P - 1}"):
        glb_bytes(bad, skeleton)
    with pytest.raises(ShapeError, match=rf"thetas: expected shape \(T, {D}\)"):
        glb_bytes(skin, skeleton, np.zeros(D))
    with pytest.raises(ConfigError, match=r"fps: expected a finite number > 0"):
        glb_bytes(skin, skeleton, np.zeros((2, D)), fps=-1)


# -- PLY ------------------------------------------------------------------------------------------
def test_ply_mesh_reads_back_with_plyfile(tmp_path):
    import plyfile

    from mocaplab.body.mesh import isosurface
    from mocaplab.body.metaballs import Metaballs
    from mocaplab.export import write_ply

    ball = Metaballs(np.array([0]), np.zeros((1, 3)), np.eye(3)[None], np.full((1, 3), 0.2),
                     np.array([1.0]))
    mesh = isosurface(ball, np.eye(4)[None], 0.5, voxel=0.02)
    path = tmp_path / "ball.ply"
    write_ply(path, mesh.vertices, faces=mesh.faces, properties={"nz": mesh.normals[:, 2]})
    ply = plyfile.PlyData.read(str(path))
    v = ply["vertex"]
    assert len(v.data) == len(mesh.vertices)
    assert np.allclose(np.column_stack([v["x"], v["y"], v["z"]]), mesh.vertices, atol=1e-7)
    assert np.allclose(v["nz"], mesh.normals[:, 2], atol=1e-7)
    faces = np.stack(ply["face"]["vertex_indices"])
    assert np.array_equal(faces, mesh.faces)


def test_cloud_ply_carries_the_quality_of_every_point(tmp_path, rng):
    import plyfile

    from mocaplab.export import write_cloud_ply
    from mocaplab.surface import Cloud

    N = 500
    cloud = Cloud(rng.normal(0, 1, (N, 3)), rng.normal(0, 100, (3, N, 2)),
                  np.abs(rng.normal(0, 1e-3, (N, 3)))[:, :, None] ** 2 * np.eye(3),
                  rng.uniform(0, 0.3, N), rng.uniform(0.8, 1, N),
                  rng.uniform(0, 255, N), rng.choice([2, 3], N), rng.uniform(0.5, 2, N))
    write_cloud_ply(tmp_path / "c.ply", cloud)
    v = plyfile.PlyData.read(str(tmp_path / "c.ply"))["vertex"]
    assert np.allclose(np.column_stack([v["x"], v["y"], v["z"]]), cloud.xyz, atol=1e-6)
    assert np.array_equal(v["red"], np.rint(cloud.grey).astype(np.uint8))
    assert np.allclose(v["quality"], np.linalg.norm(cloud.std, axis=1), rtol=1e-6)
    assert np.array_equal(v["views"], cloud.n_views)
    assert np.allclose(v["ncc"], cloud.ncc, atol=1e-7)


def test_ply_bad_arguments():
    from mocaplab.export import ply_bytes

    with pytest.raises(ShapeError, match="vertices"):
        ply_bytes(np.zeros((4, 2)))
    with pytest.raises(ShapeError, match="faces"):
        ply_bytes(np.zeros((4, 3)), faces=[[0, 1, 4]])
    with pytest.raises(ShapeError, match="properties\\['q'\\]"):
        ply_bytes(np.zeros((4, 3)), properties={"q": np.zeros(3)})
    with pytest.raises(ConfigError, match="PLY property name"):
        ply_bytes(np.zeros((4, 3)), properties={"two words": np.zeros(4)})
