"""The layered skin of the complete animation model (the paper, section 3.1).

The skin is made in the three steps of Shen & Thalmann (1995) that the paper
describes: (1) the implicit surface of the metaballs is sampled along cross
sections perpendicular to the bones by ray casting (the root of ``F = T``
along rays from the bone axis); (2) the samples of each body part are the
control points of a cubic B-spline patch, periodic around the limb and
clamped along it; (3) the patches are tessellated into one polygon mesh.

Pieces join without gaps along a *chain* of parts that continue one another
(pelvis-abdomen-chest-neck-head, upper arm-forearm-hand, thigh-shank-foot):
neighbouring patches share the cross section at their joint as their
boundary control row, so both evaluate the same boundary curve and the mesh
uses one row of vertices for it.  The free ends of a chain are closed by
caps that shrink to the point where the bone's axis leaves the surface.  A
chain is cast against its own parts' metaballs, so an arm hanging beside the
torso keeps its own surface; a limb's proximal cap lies inside the trunk (the
pieces overlap there rather than being stitched).

Every vertex carries up to four part indices and blend weights, the
normalised field contributions of each part's metaballs at the vertex, so
the skin follows the skeleton by linear blend skinning.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise
from typing import TYPE_CHECKING

import numpy as np

from ..errors import ConfigError, ShapeError, check_array
from .metaballs import Metaballs, field
from .skeleton import Skeleton

if TYPE_CHECKING:
    from .model import BodyModel

__all__ = ["Skin", "cast_rays", "chains", "layered_skin"]


@dataclass(frozen=True)
class Skin:
    """A skinned triangle mesh in its bind pose.

    Attributes
    ----------
    vertices : ndarray, shape (V, 3)
        World coordinates in the bind pose (metres, Z up).
    faces : ndarray of int, shape (F, 3)
        Counter-clockwise seen from outside.
    normals : ndarray, shape (V, 3)
        Outward unit normals in the bind pose.
    joints : ndarray of int, shape (V, 4)
        Indices into ``Skeleton.parts`` of the parts that move each vertex.
    weights : ndarray, shape (V, 4)
        Blend weights, non-negative, each row summing to 1 (unused slots 0).
    bind : ndarray, shape (P, 4, 4)
        World-from-part transforms of the bind pose.
    piece : ndarray of int, shape (V,)
        The body part whose B-spline patch produced each vertex.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    bind: np.ndarray
    piece: np.ndarray

    def __post_init__(self):
        V = len(self.vertices)
        for name, shape in (("vertices", (V, 3)), ("normals", (V, 3)), ("joints", (V, 4)),
                            ("weights", (V, 4)), ("piece", (V,))):
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise ShapeError(f"Skin.{name}: expected shape {shape}, got {a.shape}")
        f = np.asarray(self.faces)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ShapeError(f"Skin.faces: expected shape (F, 3), got {f.shape}")
        b = np.asarray(self.bind)
        if b.ndim != 3 or b.shape[1:] != (4, 4):
            raise ShapeError(f"Skin.bind: expected shape (P, 4, 4), got {b.shape}")

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def skinning_matrices(self, part_transforms) -> np.ndarray:
        """``world_from_part(pose) @ inv(world_from_part(bind))`` per part, (P, 4, 4)."""
        T = np.asarray(part_transforms, dtype=np.float64)
        return T @ np.linalg.inv(self.bind)

    def posed(self, part_transforms) -> tuple[np.ndarray, np.ndarray]:
        """Vertices and normals under linear blend skinning.

        Normals are blended with the same matrices as the vertices and
        renormalised (exact where one part moves a vertex, a close
        approximation where several blend).

        Parameters
        ----------
        part_transforms : array_like, shape (P, 4, 4)
            World-from-part transforms of the new pose (``Skeleton.part_transforms``).

        Returns
        -------
        vertices, normals : ndarray, shape (V, 3)
        """
        M = self.skinning_matrices(part_transforms)
        B = np.einsum("vk,vkij->vij", self.weights, M[self.joints])
        v = np.einsum("vij,vj->vi", B[:, :3, :3], self.vertices) + B[:, :3, 3]
        n = np.einsum("vij,vj->vi", B[:, :3, :3], self.normals)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return v, n


def chains(skeleton: Skeleton) -> list[list[int]]:
    """Body parts grouped into chains that continue one another, root first.

    A part continues into the child whose bone (at rest) is most nearly
    parallel to its own, if the angle is below 90 degrees; every other child
    starts a chain of its own.
    """
    parents = skeleton.part_parents
    bones = np.array([p.bone for p in skeleton.parts], dtype=np.float64)
    dirs = bones / np.linalg.norm(bones, axis=1, keepdims=True)
    follow = {}
    for j in range(len(parents)):
        kids = np.nonzero(parents == j)[0]
        if len(kids):
            cos = dirs[kids] @ dirs[j]
            if cos.max() > 0:
                follow[j] = int(kids[np.argmax(cos)])
    starts = [j for j in range(len(parents)) if j not in follow.values()]
    out = []
    for j in starts:
        chain = [j]
        while chain[-1] in follow:
            chain.append(follow[chain[-1]])
        out.append(chain)
    return out


def cast_rays(balls: Metaballs, part_transforms, threshold: float, origins, directions, *,
              parts=None, rmax: float = 0.5, samples: int = 48, refine: int = 30):
    """Distance along each ray to the first crossing of ``F = T`` from inside.

    Parameters
    ----------
    balls, part_transforms
        As for :func:`metaballs.field`.
    threshold : float
    origins, directions : array_like, shape (R, 3)
        Ray origins (inside the surface) and unit directions.
    parts : sequence of int, optional
        Only these parts' metaballs make the field.
    rmax : float
        Longest ray (metres).
    samples : int
        Steps that bracket the crossing; the bracket is then narrowed by
        ``refine`` steps of the Illinois variant of regula falsi.

    Returns
    -------
    r : ndarray, shape (R,)
        0 for rays whose origin is outside (``F(origin) <= T``); ``rmax`` for
        rays that do not leave the surface within ``rmax``.
    """
    o = check_array("origins", origins, ("R", 3))
    d = check_array("directions", directions, (len(o), 3))
    t = np.linspace(0.0, rmax, samples + 1)
    X = o[:, None, :] + t[None, :, None] * d[:, None, :]
    F = field(balls, X.reshape(-1, 3), part_transforms, parts=parts).reshape(len(o), -1) - threshold
    out = F <= 0
    first = np.where(out.any(axis=1), out.argmax(axis=1), samples)
    r = np.full(len(o), rmax)
    r[first == 0] = 0.0
    sel = np.nonzero((first > 0) & out.any(axis=1))[0]
    if not len(sel):
        return r
    k = first[sel]
    a, b = t[k - 1], t[k]
    fa, fb = F[sel, k - 1], F[sel, k]
    side = np.zeros(len(sel))
    for _ in range(refine):
        c = (a * fb - b * fa) / (fb - fa)
        fc = field(balls, o[sel] + c[:, None] * d[sel], part_transforms, parts=parts) - threshold
        left = fc * fb > 0  # the root is between a and c
        a, fa, b, fb = (np.where(left, a, c), np.where(left, fa, fc),
                        np.where(left, c, b), np.where(left, fc, fb))
        # Illinois: halve the stale end's value when the same end is kept twice
        fa = np.where(left & (side > 0), fa / 2, fa)
        fb = np.where(~left & (side < 0), fb / 2, fb)
        side = np.where(left, 1.0, -1.0)
    r[sel] = np.where(np.abs(fa) < np.abs(fb), a, b)
    return r


def _periodic_basis(n_ctrl: int, sub: int) -> np.ndarray:
    """Uniform periodic cubic B-spline basis, (n_ctrl * sub, n_ctrl)."""
    v = np.arange(n_ctrl * sub) / sub
    j = np.floor(v).astype(int)
    f = v - j
    w = np.stack([(1 - f) ** 3, 3 * f**3 - 6 * f**2 + 4, -3 * f**3 + 3 * f**2 + 3 * f + 1, f**3],
                 axis=1) / 6.0
    B = np.zeros((len(v), n_ctrl))
    for m in range(4):
        np.add.at(B, (np.arange(len(v)), (j - 1 + m) % n_ctrl), w[:, m])
    return B


def _clamped_basis(n_ctrl: int, n_eval: int) -> np.ndarray:
    """Clamped cubic B-spline basis on [0, 1] with uniform knots, (n_eval, n_ctrl)."""
    from scipy.interpolate import BSpline

    inner = np.linspace(0.0, 1.0, n_ctrl - 2)
    knots = np.concatenate([[0.0] * 3, inner, [1.0] * 3])
    u = np.linspace(0.0, 1.0, n_eval)
    return BSpline.design_matrix(u, knots, 3).toarray()


def _cap(point, direction, length, n):
    """Cap rows from the pole (``point + length * direction``) towards ``point`` (excluded)."""
    g = np.cos(np.linspace(0.0, np.pi / 2, n + 2)[:-1])
    return [point + length * gk * direction for gk in g]


def _chain_rows(balls, T, threshold, skeleton, scales, chain, *, sections: int, cap_rows: int,
                rmax: float):
    """Cross-section planes along a chain, pole to pole.

    Returns the rows' centres (R, 3) and normals (R, 3), a pole flag (R,), and
    for each part of the chain the first and last row of its patch (a joint
    row is the last row of one patch and the first of the next).
    """
    heads = [T[p, :3, 3] for p in chain]
    last = chain[-1]
    tail = T[last, :3, 3] + T[last, :3, :3] @ (scales[last] * np.array(skeleton.parts[last].bone))
    dirs = [(b - a) / np.linalg.norm(b - a) for a, b in zip(heads, heads[1:] + [tail], strict=True)]
    back, reach = cast_rays(balls, T, threshold, np.array([heads[0], heads[-1]]),
                            np.array([-dirs[0], dirs[-1]]), parts=chain, rmax=rmax)
    # the last part's sections stop short of the pole when its bone pokes out of the surface
    length = min(np.linalg.norm(tail - heads[-1]), 0.75 * reach)
    ends = heads[1:] + [heads[-1] + length * dirs[-1]]
    fwd = reach - length
    centres = _cap(heads[0], -dirs[0], back, cap_rows)
    normals = [dirs[0]] * len(centres)
    spans = []
    for i, (a, b, d) in enumerate(zip(heads, ends, dirs, strict=True)):
        first = len(centres) - 1 if i else 0
        for f in np.linspace(0.0, 1.0, sections + 2)[0 if i == 0 else 1:-1]:
            centres.append(a + f * (b - a))
            normals.append(d)
        centres.append(b)
        n = d + dirs[i + 1] if i + 1 < len(chain) else d
        normals.append(n / np.linalg.norm(n))
        if i + 1 == len(chain):
            cap = _cap(b, d, fwd, cap_rows)[::-1]
            centres += cap
            normals += [d] * len(cap)
        spans.append((first, len(centres) - 1))
    pole = np.zeros(len(centres), bool)
    pole[[0, -1]] = True
    return np.array(centres), np.array(normals), pole, spans


def _ring_frames(normals, first_ref):
    """A reference direction per row, carried along the chain with minimal twist."""
    refs = []
    e = np.asarray(first_ref, dtype=np.float64)
    for n in normals:
        e = e - (e @ n) * n
        e = e / np.linalg.norm(e)
        refs.append(e)
    return np.array(refs)


def _grid_faces(rows: list[np.ndarray]) -> np.ndarray:
    """Triangles between consecutive rings of vertex indices (a ring of one is a pole)."""
    faces = []
    for a, b in pairwise(rows):
        if len(a) == 1:
            faces.append(np.column_stack([np.full(len(b), a[0]), np.roll(b, -1), b]))
        elif len(b) == 1:
            faces.append(np.column_stack([a, np.roll(a, -1), np.full(len(a), b[0])]))
        else:
            a1, b1 = np.roll(a, -1), np.roll(b, -1)
            faces.append(np.column_stack([a, a1, b]))
            faces.append(np.column_stack([a1, b1, b]))
    return np.concatenate(faces)


def layered_skin(model: BodyModel, theta=None, scales=None, shape=None, *, radii=None,
                 sections: int = 4, around: int = 24, subdivisions: int = 3,
                 cap_rows: int = 3, rmax: float = 0.5) -> Skin:
    """The complete layered skin (section 3.1) of a body model in one pose.

    Parameters
    ----------
    model : BodyModel
    theta : array_like, shape (D,), optional
        ``S_motion`` of the pose (default the rest pose); it becomes the bind pose.
    scales, shape, radii
        ``S_skel``, the shape parameters, or explicit radii (M, 3) (see
        :meth:`BodyModel.metaballs`).
    sections : int
        Cross sections inside each part, between its joints.
    around : int
        Rays per cross section (control points around the limb).
    subdivisions : int
        Tessellated vertices per B-spline span in each direction.
    cap_rows : int
        Cross sections in each end cap, before the pole.
    rmax : float
        Longest ray (metres).

    Returns
    -------
    Skin
        Bound to the pose's part transforms; faces wind outwards.

    Notes
    -----
    The B-spline patches approximate their control points (the ray-cast
    samples on ``F = T``), so the skin lies slightly inside the implicit
    surface where it is convex: the smoothing the paper calls "blending twice".
    """
    for name, value, low in (("sections", sections, 2), ("around", around, 3),
                             ("subdivisions", subdivisions, 1), ("cap_rows", cap_rows, 0)):
        if int(value) != value or value < low:
            raise ConfigError(f"{name}: expected an integer >= {low}, got {value!r}")
    if not rmax > 0:
        raise ConfigError(f"rmax: expected a positive length in metres, got {rmax!r}")
    sk = model.skeleton
    theta = sk.rest_state() if theta is None else np.asarray(theta, dtype=np.float64)
    s_skel = sk.unit_scales() if scales is None else np.asarray(scales, dtype=np.float64)
    balls = model.metaballs(scales, shape, radii)
    T = sk.part_transforms(theta, scales)
    phi = 2 * np.pi * np.arange(around) / around
    Bv = _periodic_basis(around, subdivisions)
    verts, piece, rings = [], [], []
    n_v = 0
    part_chains = chains(sk)
    for chain in part_chains:
        C, N, pole, spans = _chain_rows(balls, T, model.threshold, sk, s_skel, chain,
                                        sections=sections, cap_rows=cap_rows, rmax=rmax)
        x0 = T[chain[0], :3, :3] @ balls.axes[np.nonzero(balls.part == chain[0])[0][0]][:, 0]
        E1 = _ring_frames(N, x0)
        E2 = np.cross(N, E1)
        dirs = np.cos(phi)[None, :, None] * E1[:, None] + np.sin(phi)[None, :, None] * E2[:, None]
        r = cast_rays(balls, T, model.threshold, np.repeat(C, around, axis=0),
                      dirs.reshape(-1, 3), parts=chain, rmax=rmax).reshape(len(C), around)
        r[pole] = 0.0
        ctrl = C[:, None, :] + r[..., None] * dirs
        chain_rings = []
        for i, (a, b) in enumerate(spans):
            Bu = _clamped_basis(b - a + 1, (b - a) * subdivisions + 1)
            grid = np.einsum("ua,ajk,vj->uvk", Bu, ctrl[a:b + 1], Bv)
            for k, row in enumerate(grid):
                if i and k == 0:
                    continue  # the joint's ring, already made by the previous patch
                at_pole = (k == 0 and i == 0 and pole[a]) or (k == len(grid) - 1 and pole[b])
                row = C[a if k == 0 else b][None] if at_pole else row
                chain_rings.append(np.arange(n_v, n_v + len(row)))
                verts.append(row)
                piece.append(np.full(len(row), chain[i]))
                n_v += len(row)
        rings.append(chain_rings)
    V = np.concatenate(verts)
    faces = np.concatenate([_grid_faces(cr) for cr in rings])
    normals = _vertex_normals(V, faces)
    joints, weights = _blend_weights(balls, T, V, np.concatenate(piece), part_chains)
    return Skin(V, faces, normals, joints, weights, T, np.concatenate(piece))


def _vertex_normals(V, faces):
    a, b, c = (V[faces[:, k]] for k in range(3))
    fn = np.cross(b - a, c - a)
    n = np.zeros_like(V)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)


def _blend_weights(balls, T, V, piece, part_chains, *, k: int = 4):
    """Up to ``k`` parts per vertex, weighted by their metaballs' field there.

    A vertex is moved by the parts of its own chain (its neighbours along the
    limb), in proportion to the sum of their primitives' ``f_i`` at it.
    """
    P = sum(map(len, part_chains))
    W = np.zeros((len(V), P))
    for chain in part_chains:
        on = np.isin(piece, chain)
        for p in chain:
            W[on, p] = field(balls, V[on], T, parts=[p])
    order = np.argsort(-W, axis=1)[:, :k]
    w = np.take_along_axis(W, order, axis=1)
    w[:, 0] = np.maximum(w[:, 0], 1e-300)
    w /= w.sum(axis=1, keepdims=True)
    return order, w
