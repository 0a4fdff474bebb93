"""The default body model, its pose Jacobian, the isosurface and the layered skin."""

import numpy as np
import pytest
from scipy.optimize import brentq

from mocaplab.body.mesh import field_grid, isosurface
from mocaplab.body.metaballs import Metaballs, field, field_derivatives
from mocaplab.body.model import default_model, model_from_dict
from mocaplab.body.skeleton import default_human
from mocaplab.body.skin import cast_rays, chains, layered_skin
from mocaplab.errors import ConfigError, ShapeError
from mocaplab.evaluate import point_mesh_distance


@pytest.fixture(scope="module")
def model():
    return default_model()


@pytest.fixture(scope="module")
def standing(model):
    sk = model.skeleton
    theta = sk.rest_state()
    theta[sk.dof_index("root_tz")] = 0.95
    return theta


def walking_pose(model, rng):
    sk = model.skeleton
    lim = sk.limits
    theta = rng.uniform(np.maximum(lim[:, 0], -0.4), np.minimum(lim[:, 1], 0.4))
    theta[:3] = [0.3, -0.1, 0.95]
    return theta


def human_dict():
    return default_human()


def test_default_model_has_three_metaballs_per_part(model):
    sk = model.skeleton
    assert len(sk.parts) == 17 and len(model) == 51
    assert np.all(np.bincount(model.part) == 3)
    assert model.threshold == 0.5
    # weights of eq. 8: 1 in the middle of a part, 0.5 at its ends
    assert np.all(np.sort(model.weight.reshape(17, 3), axis=1) == [0.5, 0.5, 1.0])
    assert "upper_arm_width" in model.shape_names and model.n_shape == 22
    # every primitive's z axis runs along its bone
    bones = np.array([p.bone for p in sk.parts])[model.part]
    bones /= np.linalg.norm(bones, axis=1, keepdims=True)
    assert np.allclose(model.axes[:, :, 2], bones)
    assert np.allclose(np.einsum("mji,mjk->mik", model.axes, model.axes), np.eye(3))


def test_each_limbs_own_surface_ends_near_its_joints_and_the_feet_have_soles(model):
    """What the fit matches is every part's own surface (eq. 15): a limb's must end about
    its half thickness past each joint, or the fit reads the overlap as length (before, a
    shank's ran on 12 cm below the ankle).  Scanned along each bone at 0.5 mm steps and
    across the foot below the ankle."""
    sk = model.skeleton
    theta = sk.rest_state()
    T = model.part_transforms(theta)
    balls = model.metaballs()

    def inside(p, local):
        X = local @ T[p][:3, :3].T + T[p][:3, 3]
        return field_derivatives(balls, X, T, parts=[p]).value >= model.threshold

    for name in ("upper_arm_l", "forearm_l", "thigh_l", "shank_r", "upper_arm_r", "forearm_r"):
        p = sk.part_index(name)
        bone = np.array(sk.parts[p].bone)
        L = np.linalg.norm(bone)
        s = np.arange(-0.3, L + 0.3, 0.0005)
        on = s[inside(p, s[:, None] * bone / L)]
        assert on.min() < 0.02 and on.max() > L - 0.02, name       # covers its bone
        assert -on.min() < 0.08 and on.max() - L < 0.06, name      # and stops at the joints
    for name in ("hand_l", "hand_r"):                  # a hand's bone ends at the fingertips
        p = sk.part_index(name)
        bone = np.array(sk.parts[p].bone)
        L = np.linalg.norm(bone)
        s = np.arange(-0.1, L + 0.1, 0.0005)
        on = s[inside(p, s[:, None] * bone / L)]
        assert abs(on.max() - L) < 0.003 and -0.05 < on.min() < 0, name   # (10 mm short before)
    foot = sk.part_index("foot_l")
    z = np.arange(0.05, -0.2, -0.0005)                              # straight down the ankle
    for x in (-0.03, 0.0, 0.05):                                    # heel to instep
        col = np.c_[np.full_like(z, x), np.zeros_like(z), z]
        sole = z[inside(foot, col)].min()
        assert -0.11 < sole < -0.08, x                              # a shod foot's sole
    behind = np.c_[np.arange(0.0, -0.15, -0.0005), np.zeros(300), np.full(300, -0.06)]
    assert behind[inside(foot, behind), 0].min() < -0.05           # and a heel


def test_shape_parameters_and_length_coefficients_act_on_their_radii(model):
    sk = model.skeleton
    g = model.shape_from_dict({"upper_arm_width": 1.2, "thigh_depth": 0.9})
    r = model.shaped_radii(shape=g)
    arm = np.isin(model.part, [sk.part_index("upper_arm_l"), sk.part_index("upper_arm_r")])
    thigh = np.isin(model.part, [sk.part_index("thigh_l"), sk.part_index("thigh_r")])
    assert np.allclose(r[arm, 1], 1.2 * model.radii[arm, 1])
    assert np.allclose(r[arm][:, [0, 2]], model.radii[arm][:, [0, 2]])
    assert np.allclose(r[thigh, 0], 0.9 * model.radii[thigh, 0])
    others = ~(arm | thigh)
    assert np.allclose(r[others], model.radii[others])
    # a longer shank carries its primitives along and stretches them along the bone
    s = sk.unit_scales()
    s[sk.part_index("shank_l")] = 1.1
    shank = model.part == sk.part_index("shank_l")
    a, b = model.metaballs(), model.metaballs(scales=s)
    assert np.allclose(b.centre[shank], 1.1 * a.centre[shank])
    assert np.allclose(b.radii[shank, 2], 1.1 * a.radii[shank, 2])
    assert np.allclose(b.radii[shank, :2], a.radii[shank, :2])
    with pytest.raises(KeyError, match="no shape parameter"):
        model.shape_from_dict({"tail_length": 2.0})
    with pytest.raises(ShapeError, match="shape"):
        model.metaballs(shape=np.ones(3))
    with pytest.raises(ConfigError, match="shape: expected positive"):
        model.field(np.zeros((1, 3)), sk.rest_state(), shape=np.zeros(model.n_shape))
    with pytest.raises(ConfigError, match="radii: expected positive"):
        model.metaballs(radii=-model.radii)


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["limb"][0].update(parts=["tail"]), "limb\\[0\\].parts"),
    (lambda d: d["limb"][1]["balls"][0].update(radii=[0.1, -0.1, 0.1]), "balls\\[0\\].radii"),
    (lambda d: d["shape"].append(dict(name="x", parts=["pelvis"], axes="x")), "already scaled"),
    (lambda d: d["shape"][0].update(axes="w"), "axes"),
    (lambda d: d["metaballs"].update(threshold=1.5), "threshold"),
    (lambda d: d["shape"][0].update(axes="xx"), "distinct letters"),
    (lambda d: d["part"][1].update(bvh="Hips"), "used twice"),
    (lambda d: d["part"][4].pop("bvh") and d["part"][4].update(name="the head"), "part\\[4\\].name"),
])
def test_bad_model_data_is_named(edit, match):
    d = human_dict()
    edit(d)
    with pytest.raises(ConfigError, match=match):
        model_from_dict(d, source="my.toml")


def test_pose_jacobian_matches_finite_differences(model, rng):
    sk = model.skeleton
    theta = walking_pose(model, rng)
    X = sk.part_ends(theta).reshape(-1, 3).repeat(4, axis=0) + rng.normal(0, 0.05, (136, 3))
    for parts in (None, [sk.part_index("forearm_r")]):
        fj = model.field_jacobian(X, theta, parts=parts)
        F, J, dL = fj.value, fj.theta, fj.radii
        assert np.allclose(fj.gradient, model.field_derivatives(X, theta, parts=parts).gradient)
        assert np.allclose(F, model.field(X, theta, parts=parts), rtol=1e-12)
        dL_ref = model.field_derivatives(X, theta, parts=parts, radius_derivatives=True).radii
        assert np.allclose(dL, dL_ref)
        h = 1e-6
        num = np.empty_like(J)
        for k in range(sk.n_dofs):
            e = np.zeros(sk.n_dofs)
            e[k] = h
            num[:, k] = (model.field(X, theta + e, parts=parts)
                         - model.field(X, theta - e, parts=parts)) / (2 * h)
        assert np.abs(num).max() > 1.0  # the points feel the pose
        assert np.allclose(J, num, atol=1e-6 * np.abs(num).max())
        if parts is not None:  # a forearm does not depend on the other arm or the legs
            moved = np.abs(J).max(axis=0) > 0
            assert not moved[sk.dof_index("elbow_l_flex")] and not moved[sk.dof_index("knee_r_flex")]
            assert moved[sk.dof_index("elbow_r_flex")] and moved[sk.dof_index("root_rz")]


def test_length_jacobian_matches_finite_differences(model, rng):
    sk = model.skeleton
    theta = walking_pose(model, rng)
    s = rng.uniform(0.9, 1.1, len(sk.parts))
    X = sk.part_ends(theta, s).reshape(-1, 3).repeat(4, axis=0) + rng.normal(0, 0.05, (136, 3))
    for parts in (None, [sk.part_index("shank_l")]):
        dS = model.field_jacobian(X, theta, s, parts=parts, scale_derivatives=True).scales
        h = 1e-6
        num = np.empty_like(dS)
        for q in range(len(s)):
            e = np.zeros(len(s))
            e[q] = h
            num[:, q] = (model.field(X, theta, s + e, parts=parts)
                         - model.field(X, theta, s - e, parts=parts)) / (2 * h)
        assert np.abs(num).max() > 1.0
        assert np.allclose(dS, num, atol=1e-6 * np.abs(num).max())


def test_per_point_parts_match_one_part_at_a_time(model, rng):
    """The one-pass kernel with every point's own part against a loop over the parts."""
    sk = model.skeleton
    theta = walking_pose(model, rng)
    X = sk.part_ends(theta).reshape(-1, 3).repeat(6, axis=0) + rng.normal(0, 0.05, (204, 3))
    own = rng.integers(0, len(sk.parts), len(X))
    fj = model.field_jacobian(X, theta, point_parts=own, scale_derivatives=True)
    for p in np.unique(own):
        sel = own == p
        ref = model.field_jacobian(X[sel], theta, parts=[p], scale_derivatives=True)
        for name in ("value", "theta", "radii", "scales", "gradient"):
            assert np.allclose(getattr(fj, name)[sel], getattr(ref, name), rtol=1e-10,
                               atol=1e-12), name
    with pytest.raises(ConfigError, match="parts or point_parts"):
        model.field_jacobian(X, theta, parts=[0], point_parts=own)
    with pytest.raises(ShapeError, match="point_parts"):
        model.field_jacobian(X, theta, point_parts=own[:3])


def sphere(radius_L=0.2, weight=1.0):
    return Metaballs(np.array([0]), np.zeros((1, 3)), np.eye(3)[None],
                     np.full((1, 3), radius_L), np.array([weight]))


def test_isosurface_of_one_primitive_is_its_threshold_sphere():
    balls = sphere()
    T = np.eye(4)[None]
    mesh = isosurface(balls, T, 0.5, voxel=0.005)
    r = 0.2 * np.sqrt(np.log(1.0 / 0.5) / 2.0)  # d = ln(w / T) / 2 on the surface
    assert np.allclose(np.linalg.norm(mesh.vertices, axis=1), r, atol=2e-4)
    assert mesh.volume() == pytest.approx(4 / 3 * np.pi * r**3, rel=5e-3)
    assert np.all(np.einsum("ij,ij->i", mesh.normals, mesh.vertices) > 0)  # outward
    with pytest.raises(ValueError, match="never reaches"):
        isosurface(balls, T, 1.5)


def test_field_grid_matches_the_direct_field(model, standing):
    """The truncated, recurrence-based splat against the plain field at every voxel."""
    balls, T = model.metaballs(), model.part_transforms(standing)
    vol, origin = field_grid(balls, T, model.threshold, voxel=0.02)
    idx = np.stack(np.meshgrid(*map(np.arange, vol.shape), indexing="ij"), -1).reshape(-1, 3)
    ref = field(balls, origin + 0.02 * idx, T).reshape(vol.shape)
    assert ref.max() > 1.0
    # each primitive is cut where it is below 1e-3 T; a few overlap anywhere
    assert np.abs(vol - ref).max() < 5 * 1e-3 * model.threshold
    assert np.abs(vol - ref).max() > 1e-7  # the truncation is really there


def test_isosurface_of_the_default_model(model, standing):
    balls, T = model.metaballs(), model.part_transforms(standing)
    mesh = isosurface(balls, T, model.threshold)
    F, G, _ = field_derivatives(balls, mesh.vertices, T)
    dist = np.abs(F - model.threshold) / np.linalg.norm(G, axis=1)
    assert np.percentile(dist, 99) < 1e-3  # marching cubes' linear interpolation at 5 mm
    assert 0.07 < mesh.volume() < 0.11  # an adult's volume in cubic metres
    top = mesh.vertices[:, 2].max() - mesh.vertices[:, 2].min()
    assert 1.7 < top < 1.9
    # per-part surfaces are the fitting's view (eq. 15): a union inside the global blend
    parts = isosurface(balls, T, model.threshold, groups=[[p] for p in range(17)])
    assert parts.volume() < mesh.volume()
    F = field(balls, parts.vertices, T)
    assert np.percentile(F, 5) > model.threshold * 0.999


def test_chains_of_the_default_skeleton(model):
    names = [[model.skeleton.parts[p].name for p in c] for c in chains(model.skeleton)]
    assert names == [["pelvis", "abdomen", "chest", "neck", "head"],
                     ["upper_arm_l", "forearm_l", "hand_l"], ["upper_arm_r", "forearm_r", "hand_r"],
                     ["thigh_l", "shank_l", "foot_l"], ["thigh_r", "shank_r", "foot_r"]]


def test_ray_casting_against_a_scalar_root_finder(model, standing, rng):
    balls, T = model.metaballs(), model.part_transforms(standing)
    arm = chains(model.skeleton)[1]
    o = np.repeat(T[arm, :3, 3], 8, axis=0) + np.array([0, 0, -0.1])
    d = rng.normal(size=(len(o), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = cast_rays(balls, T, model.threshold, o, d, parts=arm)

    def F(t, k):
        return field(balls, (o[k] + t * d[k])[None], T, parts=arm)[0] - model.threshold

    for k in range(len(o)):
        if F(0.0, k) <= 0:
            assert r[k] == 0.0
            continue
        ts = np.linspace(0, 0.5, 2001)
        first = np.argmax([F(t, k) <= 0 for t in ts])
        ref = brentq(F, ts[first - 1], ts[first], args=(k,), xtol=1e-12)
        assert r[k] == pytest.approx(ref, abs=1e-7)


@pytest.fixture(scope="module")
def skin(model, standing):
    return layered_skin(model, standing)


def test_layered_skin_is_closed_and_outward(skin):
    f = skin.faces
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    assert np.all(count == 2)  # no gaps, no seams left open between the patches
    a, b, c = (skin.vertices[f[:, k]] for k in range(3))
    assert np.all(np.isfinite(skin.vertices))
    assert 0.06 < np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6 < 0.11
    assert np.all(skin.weights >= 0) and np.allclose(skin.weights.sum(axis=1), 1.0)
    assert set(np.unique(skin.piece)) == set(range(17))


def test_layered_skin_follows_the_implicit_surface(model, standing, skin):
    """Signed distance of every vertex to its own chain's surface F = T."""
    balls, T = model.metaballs(), model.part_transforms(standing)
    err = np.zeros(skin.n_vertices)
    for chain in chains(model.skeleton):
        on = np.isin(skin.piece, chain)
        F, G, _ = field_derivatives(balls, skin.vertices[on], T, parts=chain)
        err[on] = (F - model.threshold) / np.linalg.norm(G, axis=1)
    # the approximating B-spline lies a little inside a convex surface, never far
    assert 0.0 < np.median(err) < 2e-3
    assert np.percentile(np.abs(err), 99) < 10e-3


def test_layered_skin_moves_with_the_skeleton(model, standing, skin, rng):
    sk = model.skeleton
    theta = standing.copy()
    for name, v in (("knee_l_flex", 0.6), ("elbow_r_flex", 0.7), ("hip_l_flex", 0.4),
                    ("shoulder_l_abd", 0.5), ("lumbar_twist", 0.2), ("root_rz", 0.8)):
        theta[sk.dof_index(name)] = v
    V, N = skin.posed(sk.part_transforms(theta))
    rebuilt = layered_skin(model, theta)
    d = point_mesh_distance(V, rebuilt.vertices, rebuilt.faces)
    assert np.median(d) < 2e-3 and np.percentile(d, 95) < 15e-3
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
    # the rest of the body did not move relative to the rotated pelvis
    head = skin.piece == sk.part_index("head")
    M = skin.skinning_matrices(sk.part_transforms(theta))[sk.part_index("head")]
    assert np.allclose(V[head], skin.vertices[head] @ M[:3, :3].T + M[:3, 3], atol=1e-9)


def test_load_model_reads_a_file_and_names_a_bad_one(tmp_path):
    from importlib import resources

    from mocaplab.body.model import load_model

    good = tmp_path / "me.toml"
    good.write_text(resources.files("mocaplab.body").joinpath("data/human.toml").read_text())
    assert len(load_model(good)) == 51
    bad = tmp_path / "broken.toml"
    bad.write_text("[metaballs\nthreshold = 0.5\n")
    with pytest.raises(ConfigError, match="broken.toml: cannot read body model"):
        load_model(bad)


@pytest.mark.parametrize("kw, match", [(dict(sections=1), "sections"), (dict(around=2), "around"),
                                       (dict(subdivisions=0), "subdivisions"),
                                       (dict(rmax=0.0), "rmax")])
def test_layered_skin_names_a_bad_argument(model, kw, match):
    with pytest.raises(ConfigError, match=match):
        layered_skin(model, **kw)


def test_layered_skin_follows_longer_limbs(model, standing):
    """The last part of a chain (here the head) is laid out along its scaled bone."""
    sk = model.skeleton
    s = sk.unit_scales()
    s[sk.part_index("head")] = 1.25
    a = layered_skin(model, standing, sections=2, around=12, subdivisions=1)
    b = layered_skin(model, standing, s, sections=2, around=12, subdivisions=1)
    top = lambda skin: skin.vertices[skin.piece == sk.part_index("head"), 2].max()  # noqa: E731
    assert 0.03 < top(b) - top(a) < 0.08  # the crown rises with a quarter longer head
