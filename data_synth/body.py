"""The studio's subject: a textured triangle mesh on the default skeleton.

Each body part is a generalised cylinder along its bone: smooth cross-sections
whose depth, width, centre and shape (second and third harmonics) vary along
the limb, closed by rounded caps that overlap the neighbouring parts at the
joints.  It is deliberately richer than the fitting model (three ellipsoidal
metaballs per limb): tens of cross-sections per part, none of them an ellipse.

The texture is an albedo map per part in (along-bone, around-bone)
coordinates, fixed to the surface: cloth prints, denim, shoes with almost no
texture, skin with very little, hair; or, per material group
(``SubjectConfig.cloth_texture``, ``skin_texture``), real photographs
(:mod:`.photos`).  A surface point is identified by its
triangle and barycentric coordinates, which do not change with the pose
(each triangle belongs to one rigid part).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator

from mocaplab.body.skeleton import Skeleton

from .config import SubjectConfig
from .photos import photo_map

__all__ = ["BodyMesh", "body_scales", "build_body", "noise"]

# Cross-section profiles per part: (s, half depth, half width, depth offset)
# in metres along the bone for the default adult; ``caps`` are the lengths of
# the rounded ends before s = 0 and after the last station; ``frame`` names the
# depth direction (x forward for most parts, "up" for the feet).
_PROFILES: dict[str, dict] = {
    "pelvis": dict(stations=[(-0.13, 0.095, 0.150, -0.010), (-0.07, 0.110, 0.168, -0.016),
                             (0.00, 0.106, 0.160, -0.010), (0.08, 0.096, 0.145, 0.000)],
                   caps=(0.06, 0.03), material="trousers"),
    "abdomen": dict(stations=[(0.00, 0.100, 0.146, 0.004), (0.08, 0.106, 0.140, 0.012),
                              (0.17, 0.106, 0.150, 0.004)], caps=(0.03, 0.03), material="shirt"),
    "chest": dict(stations=[(0.00, 0.106, 0.150, 0.000), (0.10, 0.116, 0.166, 0.006),
                            (0.185, 0.110, 0.190, 0.000), (0.235, 0.075, 0.125, -0.010)],
                  caps=(0.03, 0.045), material="shirt"),
    "neck": dict(stations=[(-0.02, 0.056, 0.056, 0.000), (0.05, 0.050, 0.051, 0.002),
                           (0.10, 0.052, 0.050, 0.006)], caps=(0.02, 0.02), material="skin"),
    "head": dict(stations=[(0.00, 0.070, 0.058, 0.012), (0.05, 0.092, 0.074, 0.016),
                           (0.11, 0.100, 0.080, 0.008), (0.155, 0.094, 0.077, 0.000)],
                 caps=(0.03, 0.06), material="head"),
    "upper_arm": dict(stations=[(0.00, 0.050, 0.050, 0.000), (0.06, 0.050, 0.053, -0.002),
                                (0.16, 0.047, 0.045, 0.000), (0.30, 0.040, 0.043, 0.002)],
                      caps=(0.045, 0.035), material="shirt"),
    "forearm": dict(stations=[(0.00, 0.040, 0.042, 0.000), (0.07, 0.043, 0.040, -0.002),
                              (0.19, 0.031, 0.028, 0.000), (0.26, 0.026, 0.021, 0.000)],
                    caps=(0.03, 0.02), material="skin"),
    "hand": dict(stations=[(0.00, 0.030, 0.018, 0.000), (0.05, 0.046, 0.016, 0.002),
                           (0.12, 0.043, 0.013, 0.004), (0.16, 0.030, 0.010, 0.006)],
                 caps=(0.015, 0.02), material="skin"),
    "thigh": dict(stations=[(0.00, 0.082, 0.080, 0.000), (0.10, 0.086, 0.079, -0.006),
                            (0.25, 0.071, 0.066, 0.000), (0.40, 0.056, 0.051, 0.006)],
                  caps=(0.05, 0.05), material="trousers"),
    "shank": dict(stations=[(0.00, 0.050, 0.050, 0.000), (0.12, 0.060, 0.052, -0.015),
                            (0.30, 0.042, 0.038, -0.005), (0.42, 0.035, 0.033, 0.000)],
                  caps=(0.04, 0.035), material="trousers"),
    "foot": dict(stations=[(-0.04, 0.035, 0.032, -0.010), (0.00, 0.042, 0.036, -0.020),
                           (0.10, 0.030, 0.045, -0.030), (0.19, 0.020, 0.044, -0.034)],
                 caps=(0.03, 0.03), material="shoes", frame="up"),
}


def _profile_key(part: str) -> str:
    for suffix in ("_l", "_r"):
        if part.endswith(suffix):
            return part[: -len(suffix)]
    return part


@dataclass(frozen=True)
class BodyMesh:
    """The subject's mesh in part-local coordinates.

    Attributes
    ----------
    vertices : ndarray, shape (V, 3)
        Rest positions in the frame of each vertex's part (metres).
    normals : ndarray, shape (V, 3)
        Outward unit normals in the part frame.
    faces : ndarray of int32, shape (F, 3)
    vertex_part : ndarray of int32, shape (V,)
    face_part : ndarray of int32, shape (F,)
    tex : ndarray, shape (V, 2)
        (row, column) texture coordinates in texels of the vertex's part.
    atlas : ndarray of float32, shape (A,)
        Every part's albedo map, flattened one after the other.
    atlas_offset, atlas_rows, atlas_cols : ndarray of int64, shape (P,)
    part_names : tuple of str
    """

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    vertex_part: np.ndarray
    face_part: np.ndarray
    tex: np.ndarray
    atlas: np.ndarray
    atlas_offset: np.ndarray
    atlas_rows: np.ndarray
    atlas_cols: np.ndarray
    part_names: tuple[str, ...]

    def texture(self, part: int) -> np.ndarray:
        """The albedo map of one part, shape (rows, cols)."""
        o, r, c = self.atlas_offset[part], self.atlas_rows[part], self.atlas_cols[part]
        return self.atlas[o:o + r * c].reshape(r, c)

    def posed(self, part_transforms) -> tuple[np.ndarray, np.ndarray]:
        """World vertices and normals for world-from-part transforms (P, 4, 4)."""
        T = np.asarray(part_transforms)
        R = T[self.vertex_part, :3, :3]
        t = T[self.vertex_part, :3, 3]
        v = np.einsum("vij,vj->vi", R, self.vertices) + t
        n = np.einsum("vij,vj->vi", R, self.normals)
        return v, n


def body_scales(skeleton: Skeleton, cfg: SubjectConfig) -> np.ndarray:
    """``S_skel`` of the subject: height ratio, times leg and arm length factors."""
    s = np.full(len(skeleton.parts), cfg.height / skeleton.height)
    for i, name in enumerate(skeleton.part_names):
        key = _profile_key(name)
        if key in ("thigh", "shank"):
            s[i] *= cfg.leg_length
        elif key in ("upper_arm", "forearm"):
            s[i] *= cfg.arm_length
    return s


def _part_frame(bone: np.ndarray, kind: str):
    axis = bone / np.linalg.norm(bone)
    if kind == "up":
        e2 = np.array([0.0, 1.0, 0.0])
        e1 = np.cross(axis, e2)
        e1 *= np.sign(e1[2]) or 1.0
    else:
        e1 = np.array([1.0, 0.0, 0.0]) - axis * axis[0]
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        e2 *= np.sign(e2[1]) or 1.0
    return axis, e1 / np.linalg.norm(e1), e2 / np.linalg.norm(e2)


def noise(shape, sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    """Band-limited Gaussian noise, periodic in both axes, unit standard deviation."""
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    H = np.exp(-2.0 * (np.pi * sigma_px) ** 2 * (fx**2 + fy**2))
    out = np.fft.irfft2(np.fft.rfft2(white) * H, s=shape)
    return out / (out.std() + 1e-12)


def _albedo(material: str, rows: int, cols: int, texel_mm: float,
            rng: np.random.Generator) -> np.ndarray:
    """Albedo map for one part; rows run along the bone, columns around it."""
    mm = 1.0 / texel_mm
    shape = (rows, cols)
    r = np.arange(rows)[:, None] * texel_mm
    phi = np.arange(cols)[None, :] * (2 * np.pi / cols)
    if material == "shirt":
        a = 0.52 + 0.16 * noise(shape, 4.5 * mm, rng) + 0.10 * noise(shape, 14 * mm, rng)
        stripes = 0.07 * np.sin(2 * np.pi * r / 38.0 + 0.6 * np.sin(3 * phi))
        # A plain, poorly textured patch (a printed logo block) on each part.
        centre = rng.uniform(0, 2 * np.pi)
        patch = np.exp(-(np.angle(np.exp(1j * (phi - centre))) / 0.45) ** 6
                       - ((r - r.max() * 0.5) / max(r.max() * 0.25, 1e-3)) ** 6)
        a = (a + stripes) * (1 - patch) + (0.80 + 0.01 * noise(shape, 6 * mm, rng)) * patch
    elif material == "trousers":
        twill = 0.05 * np.sin(2 * np.pi * (r + phi * 60.0) / 3.2)
        a = 0.33 + 0.11 * noise(shape, 4.0 * mm, rng) + 0.07 * noise(shape, 18 * mm, rng) + twill
    elif material == "shoes":
        a = 0.14 + 0.015 * noise(shape, 8.0 * mm, rng)
    elif material == "skin":
        a = 0.63 + 0.035 * noise(shape, 3.0 * mm, rng) + 0.045 * noise(shape, 16 * mm, rng)
    elif material == "head":
        skin = 0.63 + 0.04 * noise(shape, 3.0 * mm, rng) + 0.05 * noise(shape, 12 * mm, rng)
        a = _with_hair(skin, r, phi, mm, rng)
    else:
        raise ValueError(f"unknown material {material!r}")
    return np.clip(a, 0.03, 0.97).astype(np.float32)


def _with_hair(skin: np.ndarray, r: np.ndarray, phi: np.ndarray, mm: float,
               rng: np.random.Generator) -> np.ndarray:
    """The head's albedo: ``skin`` (rows, cols) with procedural hair over the top and back."""
    hair = 0.16 + 0.07 * noise(skin.shape, 2.5 * mm, rng)
    # Hair covers the top and the back (columns around phi = pi face backwards).
    back = 0.5 * (1 - np.cos(phi))
    along = r / r.max()
    w = np.clip((along - 0.72) * 8 + back * 1.6 * (along > 0.25), 0, 1)
    return skin * (1 - w) + hair * w


# Photographs per material (names of ``photos.PHOTOS``) and the albedo mean and standard
# deviation they are mapped to: prints on the shirt, fine isotropic textures for the
# trousers' weave, low-contrast mottled ones for the skin (the procedural materials' levels).
_PHOTO_MATERIALS: dict[str, tuple[tuple[str, ...], float, float]] = {
    "shirt": (("astronaut", "camera", "chelsea", "coffee", "rocket", "text"), 0.52, 0.16),
    "trousers": (("grass", "gravel"), 0.33, 0.11),
    "skin": (("cell", "moon"), 0.63, 0.05),
    "head": (("cell", "moon"), 0.63, 0.05),
}
_GROUPS = {"shirt": "cloth_texture", "trousers": "cloth_texture", "skin": "skin_texture",
           "head": "skin_texture"}


def _photo_albedo(material: str, rows: int, cols: int, cfg: SubjectConfig,
                  rng: np.random.Generator) -> np.ndarray:
    """Albedo map (rows along the bone, columns around it) from a photograph.

    The photograph (chosen and placed by ``rng``) is laid at ``cfg.photo_texel_mm``
    per photograph pixel and mirror-tiled; around the limb the column
    coordinate is mirrored at column 0 and at the half circumference, so the
    texture is continuous across the seam.  The head keeps its procedural hair.
    """
    names, mean, std = _PHOTO_MATERIALS[material]
    name = names[int(rng.integers(len(names)))]
    y0, x0 = rng.uniform(0.0, 4096.0, size=2)
    r = np.arange(rows, dtype=np.float64)[:, None]
    c = np.arange(cols, dtype=np.float64)[None, :]
    around = np.minimum(c, cols - c)
    a = photo_map(name, r + y0, around + x0, scale=cfg.texel_mm / cfg.photo_texel_mm,
                  mean=mean, std=std)
    if material == "head":
        phi = c * (2 * np.pi / cols)
        a = _with_hair(a, r * cfg.texel_mm, phi, 1.0 / cfg.texel_mm, rng)
    return np.clip(a, 0.03, 0.97).astype(np.float32)


def build_body(skeleton: Skeleton, cfg: SubjectConfig, rng: np.random.Generator) -> BodyMesh:
    """Build the subject's mesh and texture for ``skeleton`` scaled by ``cfg``.

    Deterministic in ``rng``: shapes get small random harmonics and the
    textures are random fields.
    """
    scales = body_scales(skeleton, cfg)
    edge = cfg.mesh_edge_mm / 1000.0
    texel = cfg.texel_mm / 1000.0
    V, N, F, VP, FP, TEX = [], [], [], [], [], []
    atlas, offs, rows_l, cols_l = [], [], [], []
    n_vert = 0
    offset = 0
    for pi, part in enumerate(skeleton.parts):
        prof = _PROFILES[_profile_key(part.name)]
        s = scales[pi]
        girth = cfg.girth * float(cfg.limb_girth.get(part.name, 1.0))
        st = np.array(prof["stations"], dtype=np.float64)
        st_s = st[:, 0] * s
        depth = PchipInterpolator(st_s, st[:, 1] * girth * s)
        width = PchipInterpolator(st_s, st[:, 2] * girth * s)
        shift = PchipInterpolator(st_s, st[:, 3] * s)
        cap0, cap1 = (c * s * girth for c in prof["caps"])
        bone = np.array(part.bone) * s
        axis, e1, e2 = _part_frame(bone, prof.get("frame", "x"))
        h2, h3 = rng.uniform(0.0, 0.05, size=(2, 2))
        ps2, ps3 = rng.uniform(0, 2 * np.pi, size=(2, 2))
        s0, s1 = st_s[0], st_s[-1]

        def surface(tau, phi, s0=s0, s1=s1, cap0=cap0, cap1=cap1, depth=depth, width=width,
                    shift=shift, axis=axis, e1=e1, e2=e2, h2=h2, h3=h3, ps2=ps2, ps3=ps3):
            """Surface point for tau in [0, 1] (end to end) and angle phi."""
            L = s1 - s0
            total = cap0 + L + cap1
            u = tau * total
            sv = np.where(u < cap0, s0 - cap0 * np.cos(np.clip(u / cap0, 0, 1) * np.pi / 2),
                          np.where(u > cap0 + L,
                                   s1 + cap1 * np.sin(np.clip((u - cap0 - L) / cap1, 0, 1)
                                                      * np.pi / 2),
                                   s0 + (u - cap0)))
            rf = np.where(u < cap0, np.sin(np.clip(u / cap0, 0, 1) * np.pi / 2),
                          np.where(u > cap0 + L,
                                   np.cos(np.clip((u - cap0 - L) / cap1, 0, 1) * np.pi / 2), 1.0))
            sc = np.clip(sv, s0, s1)
            f = (sc - s0) / (s1 - s0)
            a2 = h2[0] * (1 - f) + h2[1] * f
            a3 = h3[0] * (1 - f) + h3[1] * f
            p2 = ps2[0] * (1 - f) + ps2[1] * f
            p3 = ps3[0] * (1 - f) + ps3[1] * f
            rho = 1.0 + a2 * np.cos(2 * phi + p2) + a3 * np.cos(3 * phi + p3)
            d = depth(sc) * rf * rho
            w = width(sc) * rf * rho
            return (sv[..., None] * axis + (shift(sc) + d * np.cos(phi))[..., None] * e1
                    + (w * np.sin(phi))[..., None] * e2)

        length = cap0 + (s1 - s0) + cap1
        circ = 2 * np.pi * max(float(np.max(st[:, 1:3])) * girth * s, 1e-3)
        nu = max(int(np.ceil(length / edge)), 6) + 1
        nv = max(int(np.ceil(circ / edge)), 8)
        tau = np.linspace(0.0, 1.0, nu)
        phi = np.linspace(0.0, 2 * np.pi, nv + 1)
        T, P = np.meshgrid(tau, phi, indexing="ij")
        pts = surface(T, P)
        pts[:, -1] = pts[:, 0]  # the seam: identical positions
        eps = 1e-5
        dT = surface(np.clip(T + eps, 0, 1), P) - surface(np.clip(T - eps, 0, 1), P)
        dP = surface(T, P + eps) - surface(T, P - eps)
        nrm = np.cross(dT, dP)
        nrm[0] = -axis
        nrm[-1] = axis
        centre_line = pts.mean(axis=1, keepdims=True)
        outward = np.sum(nrm * (pts - centre_line), axis=-1)
        if np.median(outward[1:-1]) < 0:
            nrm = -nrm
        nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
        nrm[:, -1] = nrm[:, 0]

        # texture coordinates: rows along the surface, columns around it
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts.mean(axis=1), axis=0),
                                                              axis=1) + 1e-9)])
        arc = np.maximum(arc, np.linspace(0, length, nu))
        trows = int(np.ceil(arc[-1] / texel)) + 2
        tcols = int(np.ceil(circ / texel))
        tex = np.stack(np.broadcast_arrays((arc / texel)[:, None],
                                           (phi / (2 * np.pi) * tcols)[None, :]), -1)
        material = prof["material"]
        if material in _GROUPS and getattr(cfg, _GROUPS[material]) == "photo":
            albedo = _photo_albedo(material, trows, tcols, cfg, rng)
        else:
            albedo = _albedo(material, trows, tcols, cfg.texel_mm, rng)

        idx = np.arange(nu * (nv + 1)).reshape(nu, nv + 1)
        a_, b_ = idx[:-1, :-1], idx[:-1, 1:]
        c_, d_ = idx[1:, :-1], idx[1:, 1:]
        quads = np.stack([a_, b_, d_, c_], -1).reshape(-1, 4)
        tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
        flat = pts.reshape(-1, 3)
        # Orient faces outward.
        fn = np.cross(flat[tri[:, 1]] - flat[tri[:, 0]], flat[tri[:, 2]] - flat[tri[:, 0]])
        area = np.linalg.norm(fn, axis=1)
        keep = area > 1e-12
        tri = tri[keep]
        fn = fn[keep]
        vn = nrm.reshape(-1, 3)[tri].sum(axis=1)
        if np.sum(np.sum(fn * vn, axis=1) > 0) < len(tri) / 2:
            tri = tri[:, [0, 2, 1]]

        V.append(flat)
        N.append(nrm.reshape(-1, 3))
        F.append(tri + n_vert)
        VP.append(np.full(len(flat), pi, np.int32))
        FP.append(np.full(len(tri), pi, np.int32))
        TEX.append(tex.reshape(-1, 2))
        atlas.append(albedo.ravel())
        offs.append(offset)
        rows_l.append(trows)
        cols_l.append(tcols)
        offset += albedo.size
        n_vert += len(flat)
    return BodyMesh(
        vertices=np.concatenate(V), normals=np.concatenate(N),
        faces=np.concatenate(F).astype(np.int32), vertex_part=np.concatenate(VP),
        face_part=np.concatenate(FP), tex=np.concatenate(TEX),
        atlas=np.concatenate(atlas).astype(np.float32),
        atlas_offset=np.array(offs, np.int64), atlas_rows=np.array(rows_l, np.int64),
        atlas_cols=np.array(cols_l, np.int64), part_names=tuple(skeleton.part_names))
