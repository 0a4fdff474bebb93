"""Z-buffered rasterisation of the textured mesh, with area-integrating pixels.

Triangles are straight in the *undistorted normalised* image plane, so the
rasteriser tests each sample's undistorted normalised position against the
triangle there: lens distortion is exact, not a post-warp.  Each pixel
averages S x S samples spread over its area (a box filter, as a sensor
integrates light), so edges and texture are not aliased.  Depth and the 3-D
barycentric coordinates are interpolated perspective-correctly.

Shading is Lambertian (view-independent, so one surface point has the same
radiance in every camera; cameras differ by gain and offset only).

The kernels are compiled with numba and release the GIL, so cameras render in
parallel threads.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numba
import numpy as np

from mocaplab.camera import Camera

__all__ = ["Scene", "View", "pixel_normalized_map", "render_view"]


def pixel_normalized_map(cam: Camera) -> np.ndarray:
    """Undistorted normalised coordinates of every pixel centre and their derivatives.

    Returns
    -------
    nm : ndarray, shape (H, W, 6)
        ``(xn, yn, dxn/dx, dxn/dy, dyn/dx, dyn/dy)``; a sample at offset
        (dx, dy) from a pixel centre lies at ``(xn, yn) + J (dx, dy)`` to within
        about 1e-5 px for mild lenses.
    """
    H, W = cam.height, cam.width
    x, y = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    h = 0.25
    c = cam.pixel_to_normalized(np.stack([x, y], -1))
    px = cam.pixel_to_normalized(np.stack([x + h, y], -1))
    mx = cam.pixel_to_normalized(np.stack([x - h, y], -1))
    py = cam.pixel_to_normalized(np.stack([x, y + h], -1))
    my = cam.pixel_to_normalized(np.stack([x, y - h], -1))
    dx = (px - mx) / (2 * h)
    dy = (py - my) / (2 * h)
    return np.concatenate([c, dx[..., :1], dy[..., :1], dx[..., 1:], dy[..., 1:]], axis=-1)


@numba.njit(nogil=True, cache=True)
def _rasterize(vn, vz, vpx, faces, face_ok, nm, row0, row_step, S, zbuf, tbuf, b1buf, b2buf):
    """Fill the z-buffer of the rows row0, row0 + row_step, ... with S x S samples per pixel."""
    H = nm.shape[0]
    W = nm.shape[1]
    nrows = zbuf.shape[0]
    margin = 0.02
    for f in range(faces.shape[0]):
        if not face_ok[f]:
            continue
        i0 = faces[f, 0]
        i1 = faces[f, 1]
        i2 = faces[f, 2]
        x0 = vn[i0, 0]
        y0 = vn[i0, 1]
        x1 = vn[i1, 0]
        y1 = vn[i1, 1]
        x2 = vn[i2, 0]
        y2 = vn[i2, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0:
            continue
        inv_area = 1.0 / area
        iz0 = 1.0 / vz[i0]
        iz1 = 1.0 / vz[i1]
        iz2 = 1.0 / vz[i2]
        pxmin = min(vpx[i0, 0], min(vpx[i1, 0], vpx[i2, 0])) - margin
        pxmax = max(vpx[i0, 0], max(vpx[i1, 0], vpx[i2, 0])) + margin
        pymin = min(vpx[i0, 1], min(vpx[i1, 1], vpx[i2, 1])) - margin
        pymax = max(vpx[i0, 1], max(vpx[i1, 1], vpx[i2, 1])) + margin
        c_lo = max(int(np.ceil(pxmin - 0.5)), 0)
        c_hi = min(int(np.floor(pxmax + 0.5)), W - 1)
        r_lo = max(int(np.ceil(pymin - 0.5)), 0)
        r_hi = min(int(np.floor(pymax + 0.5)), H - 1)
        if c_lo > c_hi or r_lo > r_hi:
            continue
        # first row of this field at or after r_lo
        k = (r_lo - row0 + row_step - 1) // row_step
        if k < 0:
            k = 0
        r = row0 + k * row_step
        while r <= r_hi and k < nrows:
            for c in range(c_lo, c_hi + 1):
                xc = nm[r, c, 0]
                yc = nm[r, c, 1]
                jxx = nm[r, c, 2]
                jxy = nm[r, c, 3]
                jyx = nm[r, c, 4]
                jyy = nm[r, c, 5]
                for b in range(S):
                    oy = (b + 0.5) / S - 0.5
                    for a in range(S):
                        ox = (a + 0.5) / S - 0.5
                        px = xc + jxx * ox + jxy * oy
                        py = yc + jyx * ox + jyy * oy
                        w0 = ((x1 - px) * (y2 - py) - (x2 - px) * (y1 - py)) * inv_area
                        if w0 < 0.0:
                            continue
                        w1 = ((x2 - px) * (y0 - py) - (x0 - px) * (y2 - py)) * inv_area
                        if w1 < 0.0:
                            continue
                        w2 = 1.0 - w0 - w1
                        if w2 < 0.0:
                            continue
                        iz = w0 * iz0 + w1 * iz1 + w2 * iz2
                        z = 1.0 / iz
                        s = b * S + a
                        if z < zbuf[k, c, s]:
                            zbuf[k, c, s] = z
                            tbuf[k, c, s] = f
                            b1buf[k, c, s] = w1 * iz1 * z
                            b2buf[k, c, s] = w2 * iz2 * z
            k += 1
            r += row_step


@numba.njit(nogil=True, cache=True)
def _texture(atlas, off, rows, cols, tr, tc):
    r = min(max(tr, 0.0), rows - 1.000001)
    r0 = int(r)
    fr = r - r0
    r1 = min(r0 + 1, rows - 1)
    cc = tc - np.floor(tc / cols) * cols
    c0 = int(cc)
    fc = cc - c0
    c0 = c0 % cols
    c1 = (c0 + 1) % cols
    a = atlas[off + r0 * cols + c0] * (1 - fc) + atlas[off + r0 * cols + c1] * fc
    b = atlas[off + r1 * cols + c0] * (1 - fc) + atlas[off + r1 * cols + c1] * fc
    return a * (1 - fr) + b * fr


@numba.njit(nogil=True, cache=True)
def _plane_texture(tex, texel, u, v):
    rows = tex.shape[0]
    cols = tex.shape[1]
    x = u / texel
    y = v / texel
    x = x - np.floor(x / cols) * cols
    y = y - np.floor(y / rows) * rows
    c0 = int(x) % cols
    r0 = int(y) % rows
    fx = x - np.floor(x)
    fy = y - np.floor(y)
    c1 = (c0 + 1) % cols
    r1 = (r0 + 1) % rows
    return ((tex[r0, c0] * (1 - fx) + tex[r0, c1] * fx) * (1 - fy)
            + (tex[r1, c0] * (1 - fx) + tex[r1, c1] * fx) * fy)


@numba.njit(nogil=True, cache=True)
def _backdrop_hit(planes, dx, dy, dz, centre):
    """Nearest backdrop plane along the ray ``centre + t d`` (t > 0): (index or -1, t, u, v).

    ``planes`` rows: point (3), normal facing the cameras (3), in-plane axes
    u (3) and v (3), half extents along u and v (inf for unbounded), texel,
    shading factor.
    """
    best = -1
    best_t = 1e30
    best_u = 0.0
    best_v = 0.0
    for k in range(planes.shape[0]):
        den = dx * planes[k, 3] + dy * planes[k, 4] + dz * planes[k, 5]
        if den > -1e-9:
            continue
        t = ((planes[k, 0] - centre[0]) * planes[k, 3] + (planes[k, 1] - centre[1]) * planes[k, 4]
             + (planes[k, 2] - centre[2]) * planes[k, 5]) / den
        if t <= 0.0 or t >= best_t:
            continue
        X = centre[0] + t * dx - planes[k, 0]
        Y = centre[1] + t * dy - planes[k, 1]
        Z = centre[2] + t * dz - planes[k, 2]
        u = X * planes[k, 6] + Y * planes[k, 7] + Z * planes[k, 8]
        v = X * planes[k, 9] + Y * planes[k, 10] + Z * planes[k, 11]
        if abs(u) > planes[k, 12] or abs(v) > planes[k, 13]:
            continue
        best = k
        best_t = t
        best_u = u
        best_v = v
    return best, best_t, best_u, best_v


@numba.njit(nogil=True, cache=True)
def _backdrop_radiance(planes, flat, off, rows, cols, dx, dy, dz, centre, bg_level):
    k, _, u, v = _backdrop_hit(planes, dx, dy, dz, centre)
    if k < 0:
        return bg_level
    tex = flat[off[k]:off[k] + rows[k] * cols[k]].reshape((rows[k], cols[k]))
    # image rows run downwards: v (up) is the negative row direction
    return planes[k, 15] * _plane_texture(tex, planes[k, 14], u, -v)


@numba.njit(nogil=True, cache=True)
def _backdrop_truth(planes, nm, Rt, centre, row0, row_step, tri, depth, index):
    """Depth (camera Z) and plane index of the backdrop at the pixel centres without body."""
    for k in range(tri.shape[0]):
        r = row0 + k * row_step
        for c in range(tri.shape[1]):
            if tri[k, c] >= 0:
                continue
            xn = nm[r, c, 0]
            yn = nm[r, c, 1]
            dx = Rt[0, 0] * xn + Rt[0, 1] * yn + Rt[0, 2]
            dy = Rt[1, 0] * xn + Rt[1, 1] * yn + Rt[1, 2]
            dz = Rt[2, 0] * xn + Rt[2, 1] * yn + Rt[2, 2]
            i, t, _, _ = _backdrop_hit(planes, dx, dy, dz, centre)
            index[k, c] = i
            if i >= 0:
                depth[k, c] = t  # the ray's direction has unit camera Z


@numba.njit(nogil=True, cache=True)
def _shade(tbuf, b1buf, b2buf, faces, face_part, vtex, vnorm, atlas, aoff, arows, acols,
           light, ambient, nm, row0, row_step, S, bg_mode, bg_level, Rt, centre,
           wall_p, wall_n, wall_u, wall_v, wall_tex, floor_tex, texel_bg,
           planes, pflat, poff, prows, pcols, out):
    nrows = tbuf.shape[0]
    W = tbuf.shape[1]
    inv = 1.0 / (S * S)
    for k in range(nrows):
        r = row0 + k * row_step
        for c in range(W):
            acc = 0.0
            for s in range(S * S):
                f = tbuf[k, c, s]
                if f >= 0:
                    l1 = b1buf[k, c, s]
                    l2 = b2buf[k, c, s]
                    l0 = 1.0 - l1 - l2
                    i0 = faces[f, 0]
                    i1 = faces[f, 1]
                    i2 = faces[f, 2]
                    p = face_part[f]
                    tr = l0 * vtex[i0, 0] + l1 * vtex[i1, 0] + l2 * vtex[i2, 0]
                    tc = l0 * vtex[i0, 1] + l1 * vtex[i1, 1] + l2 * vtex[i2, 1]
                    alb = _texture(atlas, aoff[p], arows[p], acols[p], tr, tc)
                    nx = l0 * vnorm[i0, 0] + l1 * vnorm[i1, 0] + l2 * vnorm[i2, 0]
                    ny = l0 * vnorm[i0, 1] + l1 * vnorm[i1, 1] + l2 * vnorm[i2, 1]
                    nz = l0 * vnorm[i0, 2] + l1 * vnorm[i1, 2] + l2 * vnorm[i2, 2]
                    nn = np.sqrt(nx * nx + ny * ny + nz * nz)
                    d = (nx * light[0] + ny * light[1] + nz * light[2]) / nn
                    if d < 0.0:
                        d = 0.0
                    acc += alb * (ambient + (1.0 - ambient) * d)
                elif bg_mode == 0:
                    acc += bg_level
                else:
                    a = s % S
                    b = s // S
                    ox = (a + 0.5) / S - 0.5
                    oy = (b + 0.5) / S - 0.5
                    xn = nm[r, c, 0] + nm[r, c, 2] * ox + nm[r, c, 3] * oy
                    yn = nm[r, c, 1] + nm[r, c, 4] * ox + nm[r, c, 5] * oy
                    dx = Rt[0, 0] * xn + Rt[0, 1] * yn + Rt[0, 2]
                    dy = Rt[1, 0] * xn + Rt[1, 1] * yn + Rt[1, 2]
                    dz = Rt[2, 0] * xn + Rt[2, 1] * yn + Rt[2, 2]
                    if bg_mode == 2:
                        acc += _backdrop_radiance(planes, pflat, poff, prows, pcols, dx, dy, dz,
                                                  centre, bg_level)
                        continue
                    t_floor = 1e30
                    if dz < 0.0:
                        t_floor = -centre[2] / dz
                    den = dx * wall_n[0] + dy * wall_n[1] + dz * wall_n[2]
                    t_wall = 1e30
                    if den > 1e-9:
                        t_wall = ((wall_p[0] - centre[0]) * wall_n[0]
                                  + (wall_p[1] - centre[1]) * wall_n[1]
                                  + (wall_p[2] - centre[2]) * wall_n[2]) / den
                    if t_wall < t_floor and t_wall < 1e29:
                        X = centre[0] + t_wall * dx - wall_p[0]
                        Y = centre[1] + t_wall * dy - wall_p[1]
                        Z = centre[2] + t_wall * dz - wall_p[2]
                        u = X * wall_u[0] + Y * wall_u[1] + Z * wall_u[2]
                        v = X * wall_v[0] + Y * wall_v[1] + Z * wall_v[2]
                        acc += _plane_texture(wall_tex, texel_bg, u, v)
                    elif t_floor < 1e29:
                        acc += 0.85 * _plane_texture(floor_tex, texel_bg,
                                                     centre[0] + t_floor * dx,
                                                     centre[1] + t_floor * dy)
                    else:
                        acc += bg_level
            out[k, c] = acc * inv


_BACKGROUND_MODES = {"plain": 0, "textured": 1, "photo": 2}


@dataclass(frozen=True)
class Scene:
    """What stays fixed while the subject moves: mesh topology, texture, light, background.

    ``background`` is ``"plain"`` (``background_level`` everywhere), ``"textured"``
    (the ``wall_*`` plane and the floor with their periodic textures, unshaded)
    or ``"photo"``: the nearest of ``planes`` (K, 16) along each sample's ray,
    rows as in ``_backdrop_hit`` (wall, floor, panels), each textured by its
    periodic photograph ``plane_atlas[plane_offset[k]:]`` of shape
    (``plane_rows[k]``, ``plane_cols[k]``) at its texel size and multiplied by
    its Lambertian shading factor.
    """

    faces: np.ndarray
    face_part: np.ndarray
    tex: np.ndarray
    atlas: np.ndarray
    atlas_offset: np.ndarray
    atlas_rows: np.ndarray
    atlas_cols: np.ndarray
    light: np.ndarray
    ambient: float
    background: str
    background_level: float
    wall_point: np.ndarray
    wall_normal: np.ndarray
    wall_u: np.ndarray
    wall_v: np.ndarray
    wall_texture: np.ndarray
    floor_texture: np.ndarray
    background_texel: float
    planes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 16)))
    plane_atlas: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(1))
    plane_offset: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.int64))
    plane_rows: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    plane_cols: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass(frozen=True)
class View:
    """One rendered field (or progressive frame) of one camera.

    ``radiance`` (rows, W) float32 is the mean over each pixel's samples;
    ``tri`` (rows, W) int32 the triangle seen at each pixel centre (-1 none)
    and ``depth`` (rows, W) float32 its camera-frame Z (inf for none).
    With the photographic backdrop, ``depth`` is also the backdrop's where
    ``tri`` is -1 and ``backdrop`` (rows, W) int8 the index of the backdrop
    plane seen there (-1 for the body or nothing); else ``backdrop`` is None.
    Rows are ``row0, row0 + row_step, ...`` of the frame.
    """

    radiance: np.ndarray
    tri: np.ndarray
    depth: np.ndarray
    backdrop: np.ndarray | None = None


def render_view(scene: Scene, cam: Camera, nm: np.ndarray, vertices: np.ndarray,
                normals: np.ndarray, *, row0: int = 0, row_step: int = 1,
                supersample: int = 3) -> View:
    """Render the rows ``row0::row_step`` of camera ``cam`` for posed ``vertices``.

    Parameters
    ----------
    scene : Scene
    cam : Camera
        Frame-coordinate camera (the full image size).
    nm : ndarray, shape (H, W, 6)
        :func:`pixel_normalized_map` of ``cam``.
    vertices, normals : ndarray, shape (V, 3)
        Posed mesh in world coordinates.
    """
    H, W = cam.height, cam.width
    nrows = len(range(row0, H, row_step))
    Xc = cam.world_to_camera(vertices)
    z = Xc[:, 2]
    vn = Xc[:, :2] / z[:, None]
    vpx = cam.normalized_to_pixel(vn)
    f = scene.faces
    v0 = vertices[f[:, 0]]
    fn = np.cross(vertices[f[:, 1]] - v0, vertices[f[:, 2]] - v0)
    front = np.einsum("ij,ij->i", fn, v0 - cam.centre) < 0
    ok = front & np.all(z[f] > 0.05, axis=1) & np.all(np.isfinite(vpx[f]).reshape(len(f), -1), 1)

    def buffers(S):
        return (np.full((nrows, W, S * S), np.inf, np.float32),
                np.full((nrows, W, S * S), -1, np.int32),
                np.zeros((nrows, W, S * S), np.float32),
                np.zeros((nrows, W, S * S), np.float32))

    S = int(supersample)
    zb, tb, b1, b2 = buffers(S)
    _rasterize(vn, z, vpx, f, ok, nm, row0, row_step, S, zb, tb, b1, b2)
    out = np.empty((nrows, W), np.float32)
    Rt = np.ascontiguousarray(cam.R.T)
    _shade(tb, b1, b2, f, scene.face_part, scene.tex, normals, scene.atlas, scene.atlas_offset,
           scene.atlas_rows, scene.atlas_cols, scene.light, scene.ambient, nm, row0, row_step, S,
           _BACKGROUND_MODES[scene.background], scene.background_level, Rt, cam.centre,
           scene.wall_point, scene.wall_normal, scene.wall_u, scene.wall_v, scene.wall_texture,
           scene.floor_texture, scene.background_texel, scene.planes, scene.plane_atlas,
           scene.plane_offset, scene.plane_rows, scene.plane_cols, out)
    # Pixel-centre pass for the ground truth.
    zc, tc, _, _ = buffers(1)
    _rasterize(vn, z, vpx, f, ok, nm, row0, row_step, 1, zc, tc, _, _)
    tri, depth = tc[:, :, 0], zc[:, :, 0]
    if scene.background != "photo":
        return View(out, tri, depth)
    index = np.full(tri.shape, -1, np.int8)
    _backdrop_truth(scene.planes, nm, Rt, cam.centre, row0, row_step, tri, depth, index)
    return View(out, tri, depth, index)
