"""Exports: BVH motion files and glTF 2.0 binary (.glb) skinned meshes of the body model,
PLY files of measured clouds and of meshes.

Convention
----------
mocaplab's world is in metres, right-handed, Z up; at rest the subject faces +x
with y to its left, and every skeleton node frame is aligned with the world.
BVH and glTF files are usually read Y up with the subject facing +Z.  That
frame is reached by the proper rotation :data:`YUP_FROM_ZUP` (a cyclic
permutation, det +1), ``X_file = C @ X_ours``: ``(x, y, z)_ours -> (y, z, x)``.
Transforms are conjugated, ``C @ T @ C.T``, so a rotation about our z is a
rotation about the file's Y, about our x one about Z, about our y one about X.
Every glTF export uses it (glTF 2.0 specification, "Coordinate System and
Units": Y up, +Z forward, metres); BVH uses it for ``up="y"`` and keeps our
frame for ``up="z"``.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from .body.skeleton import Skeleton
from .body.skin import Skin
from .dataset import atomic_write_bytes, atomic_write_text
from .errors import ConfigError, ShapeError, check_array

__all__ = ["OPENSIM_FROM_ZUP", "YUP_FROM_ZUP", "bvh_text", "cloud_ply_bytes", "euler_zxy_from_matrix",
           "glb_bytes", "ply_bytes", "trc_text", "write_bvh", "write_cloud_ply", "write_glb", "write_ply"]

YUP_FROM_ZUP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
YUP_FROM_ZUP.flags.writeable = False

OPENSIM_FROM_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""OpenSim's ground frame (X forward, Y up, Z right) from a Z-up world: ``(x, y, z) -> (x, z, -y)``,
a rotation of -90 degrees about x (det +1); the world's x stays the forward axis."""
OPENSIM_FROM_ZUP.flags.writeable = False

_AXES = "XYZ"


# -- argument checks --------------------------------------------------------------
def _check_positive(name: str, value) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ConfigError(f"{name}: expected a finite number > 0, got {value!r}")
    return v


def _check_motion(skeleton: Skeleton, thetas, scales) -> tuple[np.ndarray, np.ndarray]:
    """``thetas`` as (T, D) and ``scales`` as (P,), finite, or a clear error."""
    th = np.asarray(thetas, dtype=np.float64)
    D, P = skeleton.n_dofs, len(skeleton.parts)
    if th.ndim != 2 or th.shape[1] != D or len(th) == 0:
        raise ShapeError(f"thetas: expected shape (T, {D}) with T >= 1 (one row of the "
                         f"skeleton's {D} DoFs per frame), got shape {th.shape}")
    if not np.all(np.isfinite(th)):
        raise ConfigError(f"thetas: expected finite values, frame {np.argwhere(~np.isfinite(th))[0, 0]} "
                          "has NaN or infinity")
    s = skeleton.unit_scales() if scales is None else np.asarray(scales, dtype=np.float64)
    if s.shape != (P,):
        raise ShapeError(f"scales: expected shape ({P},) (one length coefficient per body part), "
                         f"got shape {s.shape}")
    if not np.all(np.isfinite(s) & (s > 0)):
        raise ConfigError(f"scales: expected finite coefficients > 0, got {s.tolist()}")
    return th, s


def _frame(up: str) -> np.ndarray:
    if up == "y":
        return np.asarray(YUP_FROM_ZUP)
    if up == "z":
        return np.eye(3)
    raise ConfigError(f"up: expected 'y' (Y up, facing +Z) or 'z' (mocaplab's frame), got {up!r}")


def _conjugate(T: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``R @ T @ R.T`` for 4x4 transforms ``T`` (..., 4, 4) and a 3x3 rotation ``R``."""
    R4 = np.eye(4)
    R4[:3, :3] = R
    return R4 @ T @ R4.T


def _parent_from_part(skeleton: Skeleton, world_from_part: np.ndarray) -> np.ndarray:
    """Parent-part-from-part transforms (..., P, 4, 4); the world is the root's parent."""
    W = world_from_part
    out = W.copy()
    for j, parent in enumerate(skeleton.part_parents):
        if parent >= 0:
            out[..., j, :, :] = np.linalg.inv(W[..., parent, :, :]) @ W[..., j, :, :]
    return out


# -- Euler angles -----------------------------------------------------------------
def _rot(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotations about coordinate ``axis`` (0, 1, 2) by ``angle`` (...,): (..., 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    i, k = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.zeros(np.shape(angle) + (3, 3))
    R[..., axis, axis] = 1.0
    R[..., i, i], R[..., i, k], R[..., k, i], R[..., k, k] = c, -s, s, c
    return R


def euler_zxy_from_matrix(R) -> np.ndarray:
    """Intrinsic Z-X-Y Euler angles of rotation matrices: ``R = Rz(a) @ Rx(b) @ Ry(c)``.

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)
        Rotation matrices.

    Returns
    -------
    angles : ndarray, shape (..., 3)
        ``(a, b, c)`` in radians, ``b`` in [-pi/2, pi/2]: the values of BVH
        channels ``Zrotation Xrotation Yrotation`` (in degrees there).

    Notes
    -----
    From the product, ``R[2, 1] = sin b``, ``(R[0, 1], R[1, 1]) = cos b (-sin a, cos a)``
    and ``(R[2, 0], R[2, 2]) = cos b (-sin c, cos c)``.  ``b`` is taken with
    ``atan2`` (accurate near +-90 degrees), ``a`` from the second column and
    ``c`` from what remains, ``(Rz(a) Rx(b))^T R``.  Near gimbal lock ``a`` is
    poorly determined, but its error times ``cos b`` stays at rounding level
    and the remainder absorbs it (at ``cos b = 0``, ``Rz(a) Rx(90) = Rx(90) Ry(a)``),
    so the angles reproduce ``R`` to rounding error everywhere.

    Examples
    --------
    >>> from scipy.spatial.transform import Rotation
    >>> R = Rotation.from_euler("ZXY", [0.3, -0.2, 1.1]).as_matrix()  # upper case: intrinsic
    >>> np.round(euler_zxy_from_matrix(R), 12).tolist()
    [0.3, -0.2, 1.1]
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ShapeError(f"R: expected shape (..., 3, 3), got {R.shape}")
    cb = np.hypot(R[..., 0, 1], R[..., 1, 1])
    b = np.arctan2(R[..., 2, 1], cb)
    a = np.arctan2(-R[..., 0, 1], R[..., 1, 1])
    Q = np.swapaxes(_rot(2, a) @ _rot(0, b), -1, -2) @ R
    c = np.arctan2(Q[..., 0, 2], Q[..., 0, 0])
    return np.stack([a, b, c], axis=-1)


# -- BVH ----------------------------------------------------------------------------
class _BvhJoint(NamedTuple):
    name: str
    offset: np.ndarray        # (3,) in the file's frame and unit
    channels: list[str]
    values: np.ndarray        # (T, len(channels))
    end: np.ndarray | None    # End Site offset of a leaf, (3,)


def _axis_channels(skeleton: Skeleton, dofs: list[int], R: np.ndarray):
    """One BVH channel per DoF, ``[(name, dof, sign)]``, or None when the DoFs do not allow it.

    They do when every axis is +- a coordinate axis of the file's frame, no axis
    repeats within translations or rotations, translations come before rotations
    and no node after the first rotation is offset: then the DoFs' product is
    BVH's ``Trans(OFFSET + positions) @ R_1 @ R_2 @ R_3``.
    """
    out, rotating = [], False
    for i in dofs:
        d = skeleton.dofs[i]
        if rotating and np.any(np.asarray(d.offset) != 0):
            return None
        a = R @ np.asarray(d.axis)
        k = int(np.argmax(np.abs(a)))
        if not np.isclose(abs(a[k]), 1.0, rtol=0, atol=1e-12):
            return None
        name = _AXES[k] + ("position" if d.kind == "translation" else "rotation")
        if (d.kind == "translation" and rotating) or any(name == c for c, _, _ in out):
            return None
        rotating |= d.kind == "rotation"
        out.append((name, i, float(np.sign(a[k]))))
    positions = sorted((c for c in out if c[0].endswith("position")), key=lambda c: c[0])
    return positions + [c for c in out if c[0].endswith("rotation")]


def _fallback_channels(skeleton: Skeleton, dofs: list[int]) -> list[str]:
    """Channels of a part whose DoFs are not one per axis: positions (when its
    offset can move) then ``Zrotation Xrotation Yrotation``."""
    kinds = [skeleton.dofs[i].kind for i in dofs]
    first_rot = kinds.index("rotation") if "rotation" in kinds else len(kinds)
    moving = "translation" in kinds or any(np.any(np.asarray(skeleton.dofs[i].offset) != 0)
                                           for i in dofs[first_rot + 1:])
    return (["Xposition", "Yposition", "Zposition"] if moving else []) + (
        ["Zrotation", "Xrotation", "Yrotation"] if first_rot < len(kinds) else [])


def _bvh_joint(skeleton, j, thetas, local, rest, R, scale) -> _BvhJoint:
    """The BVH joint of part ``j`` from its parent-from-part transforms in the file's frame.

    ``local`` (T, 4, 4) and ``rest`` (4, 4) are already conjugated into that frame.
    """
    part, dofs = skeleton.parts[j], skeleton.part_dofs(j)
    plan = _axis_channels(skeleton, dofs, R)
    channels = [c for c, _, _ in plan] if plan is not None else _fallback_channels(skeleton, dofs)
    position = scale * local[:, :3, 3]
    if plan is not None:
        cols = [position[:, _AXES.index(c[0])] if c.endswith("position")
                else np.rad2deg(sign * thetas[:, i]) for c, i, sign in plan]
    else:
        euler = np.rad2deg(euler_zxy_from_matrix(local[:, :3, :3]))
        cols = [position[:, _AXES.index(c[0])] if c.endswith("position")
                else euler[:, "ZXY".index(c[0])] for c in channels]
    offset = scale * rest[:3, 3]
    for c in channels:
        if c.endswith("position"):
            offset[_AXES.index(c[0])] = 0.0  # the channel carries it: no double count in any reader
    values = np.stack(cols, axis=1) if cols else np.zeros((len(thetas), 0))
    return _BvhJoint(part.bvh, offset, channels, values, None)


def _with_end_sites(skeleton, joints, scales, R, scale) -> list[_BvhJoint]:
    parents = skeleton.part_parents
    leaves = set(range(len(joints))) - set(parents.tolist())
    return [jt._replace(end=scale * (R @ (np.asarray(skeleton.parts[j].bone) * scales[j])))
            if j in leaves else jt for j, jt in enumerate(joints)]


def _num(v: float) -> str:
    return f"{v:.9f}"


def _hierarchy_lines(joints, children, j, depth) -> list[str]:
    pad, jt = "  " * depth, joints[j]
    lines = [f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {jt.name}", f"{pad}{{",
             f"{pad}  OFFSET {' '.join(map(_num, jt.offset))}",
             f"{pad}  CHANNELS {len(jt.channels)}{''.join(' ' + c for c in jt.channels)}"]
    for k in children[j]:
        lines += _hierarchy_lines(joints, children, k, depth + 1)
    if jt.end is not None:
        lines += [f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET {' '.join(map(_num, jt.end))}",
                  f"{pad}  }}"]
    return lines + [f"{pad}}}"]


def _depth_first(children, j) -> list[int]:
    return [j] + [i for k in children[j] for i in _depth_first(children, k)]


def bvh_text(skeleton: Skeleton, thetas, scales=None, *, fps: float = 25.0, up: str = "y",
             scale: float = 1.0) -> str:
    """A motion as the text of a Biovision Hierarchy (BVH) file.

    Parameters
    ----------
    skeleton : Skeleton
        Its parts become the joints (named ``Part.bvh``, nested by ``part_parents``).
    thetas : array_like, shape (T, D)
        ``S_motion`` of every frame, ``D = skeleton.n_dofs``.
    scales : array_like, shape (P,), optional
        ``S_skel``, one length coefficient per part (default ones).
    fps : float
        Frames per second (``Frame Time: 1/fps``).
    up : {"y", "z"}
        ``"y"`` writes the file in the Y-up frame :data:`YUP_FROM_ZUP`, ``"z"``
        in mocaplab's own frame.
    scale : float
        Multiplies every length: 1 for metres, 100 for centimetres.

    Returns
    -------
    text : str

    Notes
    -----
    BVH (Biovision Hierarchy, the format of Biovision's motion capture
    services, as described in Meredith & Maddock 2001, "Motion capture file
    formats explained", and Thingvold 1999): a HIERARCHY of joints, each with
    an ``OFFSET`` from its parent and a list of ``CHANNELS``, then a MOTION
    section of one line per frame with every channel's value in hierarchy
    order.  A joint's local transform is ``Trans(OFFSET + positions) @ R_1 @ R_2 ...``
    with ``R_k`` the rotation of its k-th rotation channel (degrees) in the
    order listed.

    A joint's OFFSET is the part node's rest position relative to the parent
    part's node (scaled).  When the part's DoFs are rotations about (and
    translations along) distinct coordinate axes, each DoF is one channel: a
    hip flexion about our -y is ``Xrotation`` (``up="y"``) holding
    ``-theta``.  Otherwise (oblique axes of custom skeletons) the part's local
    rotation is written as ``Zrotation Xrotation Yrotation`` Euler angles
    (:func:`euler_zxy_from_matrix`), exact to rounding.  Position channels
    carry the whole local translation and the matching OFFSET components are
    0, so readers that add OFFSET to position channels and readers that
    replace it read the same motion.  Leaf parts end in an ``End Site`` at the
    distal end of their bone.  Values are written with 9 decimals.

    Examples
    --------
    >>> from mocaplab.body.skeleton import default_skeleton
    >>> sk = default_skeleton()
    >>> print(bvh_text(sk, sk.rest_state()[None]).splitlines()[4].strip())
    CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
    """
    R = _frame(up)
    fps, scale = _check_positive("fps", fps), _check_positive("scale", scale)
    thetas, scales = _check_motion(skeleton, thetas, scales)
    parents = skeleton.part_parents
    roots = np.flatnonzero(parents < 0)
    if len(roots) != 1:
        raise ConfigError(f"skeleton: BVH needs exactly one root part, {skeleton.name!r} has "
                          f"{[skeleton.parts[j].name for j in roots]}")
    local = _conjugate(_parent_from_part(skeleton, skeleton.part_transforms(thetas, scales)), R)
    rest = _conjugate(_parent_from_part(skeleton, skeleton.part_transforms(skeleton.rest_state(), scales)), R)
    joints = [_bvh_joint(skeleton, j, thetas, local[:, j], rest[j], R, scale)
              for j in range(len(skeleton.parts))]
    joints = _with_end_sites(skeleton, joints, scales, R, scale)
    children = [np.flatnonzero(parents == j).tolist() for j in range(len(parents))]
    order = _depth_first(children, int(roots[0]))
    motion = np.concatenate([joints[j].values for j in order], axis=1)
    lines = ["HIERARCHY", *_hierarchy_lines(joints, children, int(roots[0]), 0), "MOTION",
             f"Frames: {len(thetas)}", f"Frame Time: {1.0 / fps:.9f}"]
    lines += [" ".join(map(_num, row)) for row in motion]
    return "\n".join(lines) + "\n"


def write_bvh(path: str | Path, skeleton: Skeleton, thetas, scales=None, *, fps: float = 25.0,
              up: str = "y", scale: float = 1.0) -> None:
    """Write a motion as a BVH file (atomically); the arguments are those of :func:`bvh_text`."""
    atomic_write_text(path, bvh_text(skeleton, thetas, scales, fps=fps, up=up, scale=scale))


# -- glTF 2.0 binary ------------------------------------------------------------------
_COMPONENT = {np.dtype(np.uint8): 5121, np.dtype(np.uint16): 5123, np.dtype(np.uint32): 5125,
              np.dtype(np.float32): 5126}
_TYPE = {(): "SCALAR", (3,): "VEC3", (4,): "VEC4", (4, 4): "MAT4"}
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


class _Buffer:
    """The GLB's one buffer, with its buffer views and accessors (glTF 2.0, "Binary Data Storage").

    Every buffer view starts at a multiple of 4 bytes ("Data Alignment"), so
    every accessor's components are aligned.
    """

    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, *, target: int | None = None, bounds: bool = False) -> int:
        """Store ``array`` (N, ...) as one buffer view and one accessor; return the accessor index.

        MAT4 elements are written column-major ("Accessor Data Types");
        ``bounds`` adds per-component ``min``/``max`` ("Accessors Bounds":
        required for POSITION and for animation inputs), taken from the stored values themselves.
        """
        elems = array.shape[1:]
        flat = np.swapaxes(array, -1, -2) if elems == (4, 4) else array
        self.data += b"\0" * (-len(self.data) % 4)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": array.nbytes}
        if target is not None:
            view["target"] = target
        self.data += np.ascontiguousarray(flat).tobytes()
        self.views.append(view)
        acc = {"bufferView": len(self.views) - 1, "componentType": _COMPONENT[array.dtype],
               "count": len(array), "type": _TYPE[elems]}
        if bounds:
            comps = array.reshape(len(array), -1)
            acc["min"], acc["max"] = comps.min(0).tolist(), comps.max(0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _glb_container(gltf: dict, binary: bytes) -> bytes:
    """The GLB file (glTF 2.0, "GLB File Format Specification"): a 12-byte header, then a JSON
    chunk padded with spaces and a BIN chunk padded with zeros, both to 4 bytes."""
    text = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    binary = bytes(binary) + b"\0" * (-len(binary) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(binary), 0x004E4942)
    chunks += binary
    return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks


def _quaternions(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of rotations (T, 3, 3), on one hemisphere from frame
    to frame so that LINEAR (slerp) interpolation takes the short way."""
    q = Rotation.from_matrix(R).as_quat()
    for k in range(1, len(q)):
        if q[k] @ q[k - 1] < 0:
            q[k] = -q[k]
    return q


def _influences(skin: Skin, n_parts: int) -> tuple[np.ndarray, np.ndarray]:
    """JOINTS_0 and WEIGHTS_0 as glTF wants them (glTF 2.0, "Skinned Mesh Attributes"):
    no joint twice in a vertex (duplicates are summed), weights below 1e-7 dropped,
    index 0 in unused slots, float weights summing to 1."""
    joints = np.asarray(skin.joints, dtype=np.int64).copy()
    weights = np.asarray(skin.weights, dtype=np.float64).copy()
    if joints.min(initial=0) < 0 or joints.max(initial=0) >= n_parts:
        raise ShapeError(f"skin.joints: expected part indices in 0..{n_parts - 1}, "
                         f"got {joints.min()}..{joints.max()}")
    if np.any(weights < 0) or not np.allclose(weights.sum(1), 1.0, atol=1e-6):
        raise ShapeError("skin.weights: expected non-negative weights, each row summing to 1")
    for k in range(1, 4):
        for m in range(k):
            dup = (joints[:, k] == joints[:, m]) & (weights[:, m] > 0)
            weights[dup, m] += weights[dup, k]
            weights[dup, k] = 0.0
    weights[weights < 1e-7] = 0.0  # below float32's resolution next to the main weight
    weights /= weights.sum(1, keepdims=True)
    joints[weights == 0] = 0
    return joints.astype(np.uint8 if n_parts <= 256 else np.uint16), weights.astype(np.float32)


def _mesh_accessors(buf: _Buffer, skin: Skin, n_parts: int) -> dict:
    """The mesh primitive of the skin in glTF's frame (glTF 2.0, "Meshes")."""
    C = np.asarray(YUP_FROM_ZUP)
    v = (np.asarray(skin.vertices, dtype=np.float64) @ C.T).astype(np.float32)
    n = np.asarray(skin.normals, dtype=np.float64) @ C.T
    n = (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)
    faces = np.asarray(skin.faces)
    index_type = np.uint16 if skin.n_vertices <= 65535 else np.uint32  # 65535 restarts primitives
    joints, weights = _influences(skin, n_parts)
    attributes = {"POSITION": buf.add(v, target=_ARRAY_BUFFER, bounds=True),
                  "NORMAL": buf.add(n, target=_ARRAY_BUFFER),
                  "JOINTS_0": buf.add(joints, target=_ARRAY_BUFFER),
                  "WEIGHTS_0": buf.add(weights, target=_ARRAY_BUFFER)}
    indices = buf.add(faces.reshape(-1).astype(index_type), target=_ELEMENT_ARRAY_BUFFER)
    return {"attributes": attributes, "indices": indices, "mode": 4}


def _joint_nodes(skeleton: Skeleton, local: np.ndarray) -> list[dict]:
    """One node per part ("Nodes and Hierarchy") holding the translation and rotation
    ("Transformations") of its parent-from-part transform ``local`` (P, 4, 4)."""
    q = Rotation.from_matrix(local[:, :3, :3]).as_quat()
    parents = skeleton.part_parents
    nodes = []
    for j, part in enumerate(skeleton.parts):
        node = {"name": part.bvh, "translation": local[j, :3, 3].tolist(), "rotation": q[j].tolist()}
        children = np.flatnonzero(parents == j).tolist()
        if children:
            node["children"] = children
        nodes.append(node)
    return nodes


def _animation(buf: _Buffer, local: np.ndarray, fps: float) -> dict:
    """Translation and rotation channels of every joint node (glTF 2.0, "Animations"),
    LINEAR, keyed at ``k / fps`` from parent-from-part transforms ``local`` (T, P, 4, 4)."""
    times = (np.arange(len(local)) / fps).astype(np.float32)
    t_acc = buf.add(times, bounds=True)
    samplers, channels = [], []
    for j in range(local.shape[1]):
        outputs = {"translation": local[:, j, :3, 3], "rotation": _quaternions(local[:, j, :3, :3])}
        for path, values in outputs.items():
            out = buf.add(values.astype(np.float32))
            channels.append({"sampler": len(samplers), "target": {"node": j, "path": path}})
            samplers.append({"input": t_acc, "output": out, "interpolation": "LINEAR"})
    return {"name": "motion", "samplers": samplers, "channels": channels}


def _check_bind_lengths(skeleton: Skeleton, bind: np.ndarray, scales: np.ndarray, default: bool) -> None:
    """A clear error when ``skin.bind`` was posed with other limb lengths than ``scales`` give.

    A part whose DoFs are rotations with no offset after the first sits at a
    fixed translation from its parent part whatever the angles: the offsets'
    sum, scaled.  Parts with translations, or offsets after a rotation, are not
    checked (their translation depends on the bind pose's values).
    """
    want = _parent_from_part(skeleton, skeleton.part_transforms(skeleton.rest_state(), scales))[:, :3, 3]
    have = _parent_from_part(skeleton, bind)[:, :3, 3]
    parents = skeleton.part_parents
    for j, part in enumerate(skeleton.parts):
        dofs = [skeleton.dofs[i] for i in skeleton.part_dofs(j)]
        if parents[j] < 0 or any(d.kind != "rotation" for d in dofs) or any(
                np.any(np.asarray(d.offset) != 0) for d in dofs[1:]):
            continue
        gap = np.linalg.norm(have[j] - want[j])
        if gap > 1e-6:
            k = dofs[0].scale
            by = f", its offset scaled by scales[{k}] ({skeleton.parts[k].name})" if k >= 0 else ""
            given = "the default scales (ones)" if default else "the scales given"
            raise ConfigError(
                f"scales: the skin was bound with other limb lengths than {given}: part "
                f"{part.name!r} is {np.linalg.norm(have[j]):.4f} m from its parent part "
                f"{skeleton.parts[parents[j]].name!r} in skin.bind, {np.linalg.norm(want[j]):.4f} m "
                f"with these scales{by}; pass the scales the skin was built with")


def glb_bytes(skin: Skin, skeleton: Skeleton, thetas=None, scales=None, *, fps: float = 25.0) -> bytes:
    """A skinned body, and optionally its motion, as a glTF 2.0 binary (.glb) file.

    Parameters
    ----------
    skin : Skin
        The mesh, bound to ``skeleton``'s parts (``skin.bind`` has shape (P, 4, 4)).
    skeleton : Skeleton
        Its parts become the skin's joint nodes (named ``Part.bvh``, nested by
        ``part_parents``).
    thetas : array_like, shape (T, D), optional
        ``S_motion`` of every frame; without it the file holds the bind pose only.
    scales : array_like, shape (P,), optional
        ``S_skel`` for the animation (default ones): those the skin was built
        with, or its limbs stretch as it moves.
    fps : float
        Frames per second: frame ``k`` is keyed at ``k / fps`` seconds.

    Returns
    -------
    data : bytes

    Raises
    ------
    ConfigError
        With ``thetas``, when ``skin.bind`` puts a part at another distance
        from its parent part than ``scales`` do (beyond 1 micrometre): the skin
        was bound with other limb lengths.  Checked for every part whose DoFs
        are rotations with no offset after the first (every part of the
        default skeleton but the root).  A coefficient that scales no offset
        (a leaf part's) only lengthens its own bone, which the mesh already
        holds, and need not match.

    Notes
    -----
    Follows the glTF 2.0 specification (Khronos Group, version 2.0.1; section
    names in quotes): one mesh with one triangle primitive carrying POSITION
    (with min/max), NORMAL, JOINTS_0 (unsigned byte, unsigned short beyond
    256 parts) and WEIGHTS_0 (float) ("Meshes", "Skinned Mesh Attributes");
    a skin ("Skins") whose joints are one node per part, each node's
    translation and rotation being ``parent_from_part`` of the bind pose
    ``skin.bind``, with ``inverseBindMatrices`` the inverses of the bind
    transforms ("Joint Hierarchy"); and, with ``thetas``, one animation
    ("Animations") with LINEAR translation and rotation (unit quaternions,
    x y z w) channels for every joint.  Everything is converted to glTF's
    Y-up frame with :data:`YUP_FROM_ZUP` ("Coordinate System and Units").
    A vertex of the file skinned at frame ``k`` (``sum_i w_i world(joint_i)
    IBM_i v``) is ``C @ skin.posed(skeleton.part_transforms(thetas[k], scales))``.
    The skinned mesh's node is a root node without a transform, as skinned
    meshes ignore their node's transform ("Skins").  The binary layout is
    that of "GLB File Format Specification".
    """
    fps = _check_positive("fps", fps)
    default_scales = scales is None
    if thetas is not None:
        thetas, scales = _check_motion(skeleton, thetas, scales)
    P = len(skeleton.parts)
    bind = np.asarray(skin.bind, dtype=np.float64)
    if bind.shape != (P, 4, 4):
        raise ShapeError(f"skin.bind: expected shape ({P}, 4, 4) (one transform per part of "
                         f"{skeleton.name!r}), got {bind.shape}")
    if thetas is not None:
        _check_bind_lengths(skeleton, bind, scales, default=default_scales)
    C = np.asarray(YUP_FROM_ZUP)
    buf = _Buffer()
    primitive = _mesh_accessors(buf, skin, P)
    ibm = buf.add(np.linalg.inv(_conjugate(bind, C)).astype(np.float32))
    roots = np.flatnonzero(skeleton.part_parents < 0).tolist()
    nodes = _joint_nodes(skeleton, _conjugate(_parent_from_part(skeleton, bind), C))
    nodes.append({"name": skeleton.name, "mesh": 0, "skin": 0})
    gltf = {"asset": {"version": "2.0", "generator": "mocaplab"}, "scene": 0,
            "scenes": [{"nodes": [P, *roots]}], "nodes": nodes,
            "meshes": [{"name": skeleton.name, "primitives": [primitive]}],
            "skins": [{"inverseBindMatrices": ibm, "joints": list(range(P))}]}
    if len(roots) == 1:
        gltf["skins"][0]["skeleton"] = roots[0]
    if thetas is not None:
        local = _conjugate(_parent_from_part(skeleton, skeleton.part_transforms(thetas, scales)), C)
        gltf["animations"] = [_animation(buf, local, fps)]
    gltf["buffers"] = [{"byteLength": len(buf.data) + (-len(buf.data) % 4)}]
    gltf["bufferViews"], gltf["accessors"] = buf.views, buf.accessors
    return _glb_container(gltf, bytes(buf.data))


def write_glb(path: str | Path, skin: Skin, skeleton: Skeleton, thetas=None, scales=None, *,
              fps: float = 25.0) -> None:
    """Write a skinned body as a .glb file (atomically); the arguments are those of :func:`glb_bytes`."""
    atomic_write_bytes(path, glb_bytes(skin, skeleton, thetas, scales, fps=fps))


# -- PLY ----------------------------------------------------------------------------------------
_PLY_TYPES = {np.dtype(np.float32): "float", np.dtype(np.float64): "double",
              np.dtype(np.uint8): "uchar", np.dtype(np.int32): "int"}


def ply_bytes(vertices, *, faces=None, properties=None) -> bytes:
    """Points or a triangle mesh as a binary little-endian PLY file (Turk's polygon format).

    Parameters
    ----------
    vertices : array_like, shape (N, 3)
        Positions (written as float32 ``x, y, z``; metres in mocaplab's frame).
    faces : array_like of int, shape (F, 3), optional
        Triangles (a ``face`` element with a ``vertex_indices`` list).
    properties : dict of str to array_like of shape (N,), optional
        More per-vertex properties, e.g. ``{"red": ..., "green": ..., "blue": ...}``
        (uint8) or ``{"quality": ...}``; float64 and int32 are kept, other
        floats become float32, bools uint8.

    Returns
    -------
    bytes
    """
    V = np.asarray(vertices, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ShapeError(f"vertices: expected shape (N, 3), got {V.shape}")
    cols = [("x", V[:, 0].astype(np.float32)), ("y", V[:, 1].astype(np.float32)),
            ("z", V[:, 2].astype(np.float32))]
    for name, value in (properties or {}).items():
        a = np.asarray(value)
        if a.shape != (len(V),):
            raise ShapeError(f"properties[{name!r}]: expected shape ({len(V)},), got {a.shape}")
        if not name.isidentifier() or name in "xyz":
            raise ConfigError(f"properties: {name!r} is not a usable PLY property name")
        if a.dtype == bool:
            a = a.astype(np.uint8)
        elif a.dtype.kind == "f" and a.dtype != np.float64:
            a = a.astype(np.float32)
        elif a.dtype.kind in "iu" and a.dtype not in (np.uint8, np.int32):
            a = a.astype(np.int32)
        cols.append((name, a))
    rec = np.empty(len(V), dtype=[(n, a.dtype.newbyteorder("<")) for n, a in cols])
    for n, a in cols:
        rec[n] = a
    head = ["ply", "format binary_little_endian 1.0", "comment written by mocaplab",
            f"element vertex {len(V)}"]
    head += [f"property {_PLY_TYPES[np.dtype(a.dtype)]} {n}" for n, a in cols]
    body = [rec.tobytes()]
    if faces is not None:
        F = np.asarray(faces)
        if F.ndim != 2 or F.shape[1] != 3 or (F.size and (F.min() < 0 or F.max() >= len(V))):
            raise ShapeError(f"faces: expected shape (F, 3) of vertex indices below {len(V)}, got "
                             f"shape {F.shape}")
        tri = np.empty(len(F), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        tri["n"], tri["i"] = 3, F
        head += [f"element face {len(F)}", "property list uchar int vertex_indices"]
        body.append(tri.tobytes())
    return ("\n".join(head + ["end_header"]) + "\n").encode("ascii") + b"".join(body)


def write_ply(path: str | Path, vertices, *, faces=None, properties=None) -> None:
    """Write :func:`ply_bytes` atomically (a mesh: ``Mesh.vertices, faces=Mesh.faces``)."""
    atomic_write_bytes(path, ply_bytes(vertices, faces=faces, properties=properties))


def cloud_ply_bytes(cloud) -> bytes:
    """A measured surface (:class:`mocaplab.surface.Cloud`) as the bytes of a PLY file.

    Per point: the grey value (as ``red = green = blue``), ``quality`` (the
    length of the coordinates' standard deviation vector, metres), the image
    residual (``residual``, pixels), the smallest NCC (``ncc``) and the number
    of views (``views``).
    """
    grey = np.clip(np.rint(cloud.grey), 0, 255).astype(np.uint8)
    return ply_bytes(cloud.xyz, properties={
        "red": grey, "green": grey, "blue": grey,
        "quality": np.linalg.norm(cloud.std, axis=1).astype(np.float32),
        "residual": np.asarray(cloud.residual, np.float32),
        "ncc": np.asarray(cloud.ncc, np.float32),
        "views": np.asarray(cloud.n_views, np.uint8)})


def write_cloud_ply(path: str | Path, cloud) -> None:
    """:func:`cloud_ply_bytes` written atomically to ``path``, for MeshLab or CloudCompare."""
    atomic_write_bytes(path, cloud_ply_bytes(cloud))


def trc_text(xyz, *, fps: float, names=None, units: str = "mm", start_frame: int = 1,
             file_name: str = "trajectories.trc", up: str = "z") -> str:
    """Marker trajectories as an OpenSim/Motion Analysis ``.trc`` text (tab-separated).

    Parameters
    ----------
    xyz : array_like, shape (T, M, 3)
        Positions in metres (world frame, Z up), NaN where a marker is not tracked
        (written as empty fields, the format's missing value).
    fps : float
        Frame rate.
    names : sequence of str, optional
        Marker names (default ``P0``, ``P1``, ...).
    units : {"mm", "m"}
        Written with 3 decimals in millimetres, 6 in metres (a micrometre).
    start_frame : int
        Number of the first frame in the file (1 by convention).
    file_name : str
        The name written on the header's first line.
    up : {"z", "y"}
        ``"z"`` keeps the world frame; ``"y"`` writes OpenSim's frame
        (:data:`OPENSIM_FROM_ZUP`: X forward, Y up, Z right).

    Returns
    -------
    str

    Notes
    -----
    The layout OpenSim reads (its ``TRCFileAdapter``; Motion Analysis's
    "PathFileType 4"): a first line ``PathFileType 4 (X/Y/Z) <file>``, a
    line of header keys and one of their values (``DataRate CameraRate
    NumFrames NumMarkers Units OrigDataRate OrigDataStartFrame
    OrigNumFrames``), the marker names each followed by two empty columns
    after ``Frame#`` and ``Time``, the coordinate names ``X1 Y1 Z1 X2 ...``,
    an empty line, then one line per frame.  Time is ``k / fps`` from 0 for
    the ``k``-th line.
    """
    X = check_array("xyz", xyz, ("T", "M", 3))
    fps = _check_positive("fps", fps)
    if units not in ("mm", "m"):
        raise ConfigError(f"units: expected 'mm' or 'm', got {units!r}")
    if up not in ("z", "y"):
        raise ConfigError(f"up: expected 'z' (the world, Z up) or 'y' (OpenSim's frame), got {up!r}")
    T, M = X.shape[:2]
    names = [f"P{i}" for i in range(M)] if names is None else [str(n) for n in names]
    if len(names) != M:
        raise ShapeError(f"names: expected {M} marker names, got {len(names)}")
    if up == "y":
        X = X @ np.asarray(OPENSIM_FROM_ZUP).T
    scale, digits = (1000.0, 3) if units == "mm" else (1.0, 6)
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{file_name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
             "OrigDataStartFrame\tOrigNumFrames",
             f"{fps:.6g}\t{fps:.6g}\t{T}\t{M}\t{units}\t{fps:.6g}\t{start_frame}\t{T}",
             "Frame#\tTime\t" + "\t".join(f"{n}\t\t" for n in names).rstrip("\t"),
             "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(M)),
             ""]
    for k in range(T):
        vals = X[k] * scale
        cells = ["" if not np.isfinite(v) else f"{v:.{digits}f}" for v in vals.ravel()]
        lines.append(f"{start_frame + k}\t{k / fps:.5f}\t" + "\t".join(cells))
    return "\n".join(lines) + "\n"
