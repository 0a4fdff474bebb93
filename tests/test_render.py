"""The rasteriser against a slow, obviously correct ray caster."""

import numpy as np
import pytest

from data_synth.render import Scene, pixel_normalized_map, render_view
from mocaplab.camera import Camera


def tiny_scene():
    # Two overlapping quads at different depths and a tilted triangle.
    V = np.array([
        [-0.3, -0.2, 3.0], [0.3, -0.2, 3.0], [0.3, 0.25, 3.0], [-0.3, 0.25, 3.0],
        [-0.1, -0.4, 2.6], [0.45, -0.3, 2.8], [0.1, 0.1, 3.3],
    ]) * [2.5, 2.5, 1.0]
    F = np.array([[0, 2, 1], [0, 3, 2], [4, 6, 5]], np.int32)
    # normals facing the camera (at the origin looking down +z)
    N = np.tile([0.0, 0.0, -1.0], (len(V), 1))
    albedo = np.array([0.2, 0.5, 0.9], np.float32)  # one constant texture per face
    scene = Scene(
        faces=F, face_part=np.arange(3, dtype=np.int32), tex=np.zeros((len(V), 2)),
        atlas=np.repeat(albedo, 4), atlas_offset=np.array([0, 4, 8]),
        atlas_rows=np.array([2, 2, 2]), atlas_cols=np.array([2, 2, 2]),
        light=np.array([0.0, 0.0, -1.0]), ambient=0.3, background="plain",
        background_level=0.05, wall_point=np.zeros(3), wall_normal=np.array([0, 0, 1.0]),
        wall_u=np.array([1.0, 0, 0]), wall_v=np.array([0, 1.0, 0]),
        wall_texture=np.zeros((2, 2)), floor_texture=np.zeros((2, 2)), background_texel=1.0)
    return scene, V, N, F, albedo


def ray_cast(cam, V, F, xy):
    """Nearest front-facing triangle hit by the ray through each pixel position."""
    xn = cam.pixel_to_normalized(xy)
    d = np.concatenate([xn, np.ones((len(xn), 1))], 1) @ cam.R
    o = cam.centre
    best = np.full(len(xy), np.inf)
    tri = np.full(len(xy), -1)
    for f, (a, b, c) in enumerate(F):
        e1, e2 = V[b] - V[a], V[c] - V[a]
        if np.dot(np.cross(e1, e2), V[a] - o) >= 0:
            continue  # back-facing
        p = np.cross(d, e2)
        det = p @ e1
        tvec = o - V[a]
        u = np.sum(tvec * p, 1) / det
        q = np.cross(tvec, e1)
        v = np.sum(d * q, 1) / det
        t = (q @ e2) / det
        hit = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < best)
        best[hit] = t[hit]
        tri[hit] = f
    depth = best * (d @ cam.R.T)[:, 2]
    return tri, np.where(tri >= 0, depth, np.inf)


@pytest.fixture
def cam():
    return Camera("c", 96, 72, 110.0, 108.0, 47.3, 36.1, (-0.15, 0.08, 1e-3, -2e-3, 0.0))


@pytest.mark.parametrize("row0, step", [(0, 1), (1, 2)])
def test_pixel_centres_match_ray_casting(cam, row0, step):
    scene, V, N, F, _ = tiny_scene()
    view = render_view(scene, cam, pixel_normalized_map(cam), V, N, row0=row0, row_step=step,
                       supersample=1)
    rows = np.arange(row0, cam.height, step)
    X, Y = np.meshgrid(np.arange(cam.width, dtype=float), rows.astype(float))
    tri, depth = ray_cast(cam, V, F, np.stack([X.ravel(), Y.ravel()], 1))
    tri = tri.reshape(X.shape)
    depth = depth.reshape(X.shape)
    agree = view.tri == tri
    assert agree.mean() > 0.995  # only pixel centres on an edge may differ
    assert (tri >= 0).mean() > 0.2 and (tri == 2).sum() > 50  # the scene was really seen
    hit = agree & (tri >= 0)
    assert np.max(np.abs(view.depth[hit] - depth[hit])) < 1e-5


def test_pixels_integrate_their_area(cam):
    scene, V, N, F, albedo = tiny_scene()
    S = 3
    view = render_view(scene, cam, pixel_normalized_map(cam), V, N, supersample=S)
    off = (np.arange(S) + 0.5) / S - 0.5
    X, Y = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    acc = np.zeros(X.shape)
    shade = albedo * (0.3 + 0.7 * 1.0)  # normals face the light
    for oy in off:
        for ox in off:
            tri, _ = ray_cast(cam, V, F, np.stack([(X + ox).ravel(), (Y + oy).ravel()], 1))
            acc += np.where(tri >= 0, shade[np.maximum(tri, 0)], 0.05).reshape(X.shape)
    ref = acc / S**2
    err = np.abs(view.radiance - ref)
    assert np.mean(err < 1e-5) > 0.99
    # edge pixels really are mixtures: partial coverage was integrated
    mixed = (ref > 0.06) & ~np.isin(np.round(ref, 5), np.round(shade, 5))
    assert mixed.sum() > 30


def test_photo_backdrop_matches_ray_casting_planes(cam):
    """The backdrop's nearest plane, depth and shaded texture against a slow ray-plane cast."""
    import dataclasses

    scene, V, N, _, _ = tiny_scene()
    inf = np.inf
    # rows: point, normal towards the camera, u, v, half extents, texel, shading factor
    planes = np.array([
        [0, 0, 6.0, 0, 0, -1.0, 1, 0, 0, 0, -1, 0, inf, inf, 0.01, 0.9],   # wall
        [1.4, -0.3, 4.0, 0, 0, -1.0, 1, 0, 0, 0, -1, 0, 0.3, 0.3, 0.01, 0.7],  # panel
        [-1.6, 0.2, 5.0, 0.5, 0, -np.sqrt(0.75), np.sqrt(0.75), 0, 0.5, 0, -1, 0, 0.3, 0.5,
         0.01, 0.5],  # turned panel
    ])
    values = np.array([0.2, 0.6, 0.8], np.float32)
    scene = dataclasses.replace(
        scene, background="photo", planes=planes, plane_atlas=np.repeat(values, 4),
        plane_offset=np.array([0, 4, 8]), plane_rows=np.array([2, 2, 2]),
        plane_cols=np.array([2, 2, 2]))
    view = render_view(scene, cam, pixel_normalized_map(cam), V, N, supersample=1)
    X, Y = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    xn = cam.pixel_to_normalized(np.stack([X.ravel(), Y.ravel()], 1))
    d = np.concatenate([xn, np.ones((len(xn), 1))], 1) @ cam.R
    best, index = np.full(len(d), np.inf), np.full(len(d), -1)
    for k, p in enumerate(planes):
        t = ((p[:3] - cam.centre) @ p[3:6]) / (d @ p[3:6])
        q = cam.centre + t[:, None] * d - p[:3]
        inside = (np.abs(q @ p[6:9]) <= p[12]) & (np.abs(q @ p[9:12]) <= p[13]) & (t > 0)
        hit = inside & (t < best)
        best[hit], index[hit] = t[hit], k
    index = index.reshape(X.shape)
    depth = (best * (d @ cam.R.T)[:, 2]).reshape(X.shape)
    bg = view.tri < 0  # the body is in front of the backdrop where it is seen
    assert np.all(view.backdrop[~bg] == -1) and 0.2 < bg.mean() < 0.9
    agree = (view.backdrop == index) & bg
    assert agree.sum() > 0.995 * bg.sum() and np.all(np.isin([0, 1, 2], index[bg]))
    assert np.max(np.abs(view.depth[agree] - depth[agree])) < 1e-4
    ref = (planes[:, 15] * values)[index]
    assert np.mean(np.abs(view.radiance - ref)[bg] < 1e-5) > 0.995


def test_mirror_tiling_is_the_reflected_sequence():
    from data_synth.photos import mirror_index

    n = 5
    period = list(range(n)) + list(range(n - 2, 0, -1))  # 0 1 2 3 4 3 2 1
    x = np.arange(-24, 24)
    assert np.array_equal(mirror_index(x, n), [period[i % len(period)] for i in x])
    # continuous between samples: half-way points fold to half-way points
    assert np.allclose(mirror_index([4.5, -0.5, 7.5], n), [3.5, 0.5, 0.5])
