"""Skeleton of single-DoF joints and its state vector (the paper, section 3.2).

The state of the body is ``S_body = [S_skel, S_motion]`` (eq. 1): ``S_skel``
holds one length coefficient ``s`` per body part (1.0 for the default
adult), ``S_motion`` one value per degree of freedom.  Every node of the
hierarchy has a single DoF, a rotation about (or translation along) one axis;
a hip is three nodes at one place.

Convention
----------
A node's transform to its parent is ``T = Trans(s * offset) @ Rot(axis, theta)``,
the paper's ``D = D_rot_z(theta) . D_ini`` (eq. 3) written parent-from-child:
``D_ini`` translates by the scaled bone and turns the node's local z onto
``axis``; the angle then turns about it.  World positions of a node-local point
follow from the product of the chain (eq. 2).  All transforms are 4x4
homogeneous ``world_from_node`` matrices; units are metres and radians.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import ConfigError, ShapeError, check_array

__all__ = ["Dof", "Part", "Skeleton", "default_skeleton", "load_skeleton", "skeleton_from_dict"]


@dataclass(frozen=True)
class Dof:
    """One single-DoF node.

    Attributes
    ----------
    name : str
    parent : int
        Index of the parent node, -1 for the world.
    kind : {"rotation", "translation"}
    axis : tuple of 3 floats
        Unit axis in the parent's frame at rest.
    offset : tuple of 3 floats
        Position of the node in its parent's frame at rest (metres, before scaling).
    scale : int
        Index into ``Skeleton.parts`` of the length coefficient that multiplies
        ``offset``, or -1 for none.
    limits : tuple of 2 floats
        Lower and upper bound (radians, metres for translations).
    """

    name: str
    parent: int
    kind: str
    axis: tuple[float, float, float]
    offset: tuple[float, float, float]
    scale: int
    limits: tuple[float, float]


@dataclass(frozen=True)
class Part:
    """A body part: rigidly attached to ``node``, spanning ``bone`` from the node's origin.

    ``bvh`` is the name of the part's joint in BVH and glTF exports.
    """

    name: str
    node: int
    bone: tuple[float, float, float]
    bvh: str = ""


@dataclass(frozen=True)
class Skeleton:
    """A hierarchy of single-DoF nodes carrying body parts."""

    name: str
    dofs: tuple[Dof, ...]
    parts: tuple[Part, ...]
    height: float

    # -- names -------------------------------------------------------------
    @property
    def n_dofs(self) -> int:
        return len(self.dofs)

    @property
    def dof_names(self) -> list[str]:
        return [d.name for d in self.dofs]

    @property
    def part_names(self) -> list[str]:
        return [p.name for p in self.parts]

    def dof_index(self, name: str) -> int:
        for i, d in enumerate(self.dofs):
            if d.name == name:
                return i
        raise KeyError(f"no DoF named {name!r}")

    def part_index(self, name: str) -> int:
        for i, p in enumerate(self.parts):
            if p.name == name:
                return i
        raise KeyError(f"no body part named {name!r}; parts are {self.part_names}")

    @property
    def limits(self) -> np.ndarray:
        """Joint limits, shape (D, 2)."""
        return np.array([d.limits for d in self.dofs])

    def rest_state(self) -> np.ndarray:
        """All DoFs zero: shape (D,)."""
        return np.zeros(self.n_dofs)

    def unit_scales(self) -> np.ndarray:
        """``S_skel`` of the default body: shape (P,) of ones."""
        return np.ones(len(self.parts))

    def state_from_dict(self, values: Mapping[str, float]) -> np.ndarray:
        """A motion state (D,) from ``{dof name: value}``; unnamed DoFs are zero."""
        theta = self.rest_state()
        for k, v in values.items():
            theta[self.dof_index(k)] = v
        return theta

    # -- kinematics --------------------------------------------------------
    def local_transforms(self, theta, scales=None) -> np.ndarray:
        """Parent-from-node transforms, (..., D) -> (..., D, 4, 4)."""
        theta = np.asarray(theta, dtype=np.float64)
        if theta.shape[-1:] != (self.n_dofs,):
            raise ShapeError(f"theta: expected shape (..., {self.n_dofs}), got {theta.shape}")
        s = self.unit_scales() if scales is None else np.asarray(scales, dtype=np.float64)
        if s.shape[-1:] != (len(self.parts),):
            raise ShapeError(f"scales: expected shape (..., {len(self.parts)}), got {s.shape}")
        batch = np.broadcast_shapes(theta.shape[:-1], s.shape[:-1])
        axes, offsets, scale, rotates, K, KK = self._local_tables
        # a DoF's offset times its part's length coefficient (1 where it has none)
        factor = np.where(scale >= 0, s[..., np.maximum(scale, 0)], 1.0)
        off = np.broadcast_to(offsets * factor[..., None], batch + (self.n_dofs, 3))
        th = np.broadcast_to(theta, batch + (self.n_dofs,))
        c, sn = np.cos(th)[..., None, None], np.sin(th)[..., None, None]
        T = np.zeros(batch + (self.n_dofs, 4, 4))
        T[..., 3, 3] = 1.0
        # Rodrigues about the rotations' axes; the identity and a move along the axis for the
        # translations
        T[..., :3, :3] = np.where(rotates[:, None, None], np.eye(3) + sn * K + (1 - c) * KK,
                                  np.eye(3))
        T[..., :3, 3] = off + np.where(rotates[:, None], 0.0, th[..., None] * axes)
        return T

    @cached_property
    def _local_tables(self):
        """Constant arrays of :meth:`local_transforms`: axes and offsets (D, 3), each DoF's
        scale index (D,), which DoFs rotate (D,), the axes' cross-product matrices K and
        their squares (D, 3, 3)."""
        axes = np.array([d.axis for d in self.dofs], dtype=np.float64)
        K = np.zeros((self.n_dofs, 3, 3))
        K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axes[:, 2], axes[:, 1], -axes[:, 0]
        K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = axes[:, 2], -axes[:, 1], axes[:, 0]
        return (axes, np.array([d.offset for d in self.dofs], dtype=np.float64),
                np.array([d.scale for d in self.dofs]),
                np.array([d.kind != "translation" for d in self.dofs]), K, K @ K)

    def forward(self, theta, scales=None, root=None) -> np.ndarray:
        """World-from-node transforms of every node (eq. 2).

        Parameters
        ----------
        theta : array_like, shape (..., D)
            ``S_motion``.
        scales : array_like, shape (..., P), optional
            ``S_skel``, one length coefficient per part (default ones).
        root : array_like, shape (4, 4), optional
            World-from-model transform applied before the root node.

        Returns
        -------
        T : ndarray, shape (..., D, 4, 4)
        """
        L = self.local_transforms(theta, scales)
        W = np.empty_like(L)
        for i, d in enumerate(self.dofs):
            if d.parent < 0:
                W[..., i, :, :] = L[..., i, :, :] if root is None else root @ L[..., i, :, :]
            else:
                W[..., i, :, :] = W[..., d.parent, :, :] @ L[..., i, :, :]
        return W

    def part_transforms(self, theta, scales=None) -> np.ndarray:
        """World-from-part transforms, (..., D) -> (..., P, 4, 4)."""
        W = self.forward(theta, scales)
        return W[..., [p.node for p in self.parts], :, :]

    def joint_positions(self, theta, scales=None) -> np.ndarray:
        """World positions of every node's origin, (..., D) -> (..., D, 3)."""
        return self.forward(theta, scales)[..., :3, 3]

    def part_ends(self, theta, scales=None) -> np.ndarray:
        """World positions of each part's proximal and distal end, (..., P, 2, 3)."""
        T = self.part_transforms(theta, scales)
        s = self.unit_scales() if scales is None else np.asarray(scales, dtype=np.float64)
        bones = np.array([p.bone for p in self.parts]) * s[..., None]
        distal = np.einsum("...ij,...j->...i", T[..., :3, :3], bones) + T[..., :3, 3]
        return np.stack([T[..., :3, 3], distal], axis=-2)

    def ancestors(self, node: int) -> list[int]:
        """The chain of nodes from the root down to ``node`` (inclusive)."""
        chain = []
        while node >= 0:
            chain.append(node)
            node = self.dofs[node].parent
        return chain[::-1]

    def point_jacobian(self, theta, node: int, points, scales=None, *, transforms=None):
        """World positions of node-local points and their analytic Jacobians.

        Parameters
        ----------
        theta : array_like, shape (D,)
            ``S_motion``.
        node : int
            The node the points are attached to (e.g. ``Part.node``).
        points : array_like, shape (N, 3)
            Coordinates in that node's frame (metres).
        scales : array_like, shape (P,), optional
            ``S_skel``.
        transforms : ndarray, shape (D, 4, 4), optional
            ``forward(theta, scales)`` when it is already computed (a fit
            evaluating many parts at one state).

        Returns
        -------
        X : ndarray, shape (N, 3)
        J_theta : ndarray, shape (N, 3, D)
            ``dX / d theta``: for a rotation DoF ``omega x (X - o)`` with its
            world axis ``omega`` and pivot ``o``; for a translation DoF its
            world axis; zero for DoFs outside the chain.
        J_scale : ndarray, shape (N, 3, P)
            ``dX / d s``: the world direction of every chain offset scaled by
            that coefficient.
        """
        P = check_array("points", points, ("N", 3))
        return self.points_jacobian(theta, np.full(len(P), int(node)), P, scales,
                                    transforms=transforms)

    def points_jacobian(self, theta, nodes, points, scales=None, *, transforms=None):
        """:meth:`point_jacobian` for points attached to different nodes, in one pass.

        ``nodes`` (N,) names each point's node; the other arguments and the
        results are :meth:`point_jacobian`'s.  A fit evaluates every attached
        point, joint and primitive centre of the body at once this way instead
        of one part at a time.
        """
        theta = np.asarray(theta, dtype=np.float64)
        P = check_array("points", points, ("N", 3))
        nodes = np.asarray(nodes)
        if nodes.shape != (len(P),) or nodes.dtype.kind not in "iu":
            raise ShapeError(f"nodes: expected ({len(P)},) integers, got {nodes.shape} "
                             f"{nodes.dtype}")
        if len(nodes) and (nodes.min() < 0 or nodes.max() >= self.n_dofs):
            raise ShapeError(f"nodes: expected node indices in [0, {self.n_dofs}), got "
                             f"{nodes.min()}..{nodes.max()}")
        s = self.unit_scales() if scales is None else np.asarray(scales, dtype=np.float64)
        W = self.forward(theta, s) if transforms is None else transforms
        chain, parent, axis, offset, rotation, scale_onehot = self._chain_tables
        Rp = np.where((parent >= 0)[:, None, None], W[np.maximum(parent, 0), :3, :3], np.eye(3))
        omega = np.einsum("dij,dj->di", Rp, axis)               # every DoF's world axis
        X = np.einsum("nij,nj->ni", W[nodes, :3, :3], P) + W[nodes, :3, 3]
        v = X[:, None, :] - W[None, :, :3, 3]                    # (N, D, 3) from every pivot
        Jt = np.empty((len(P), 3, self.n_dofs))
        Jt[:, 0] = omega[:, 1] * v[..., 2] - omega[:, 2] * v[..., 1]
        Jt[:, 1] = omega[:, 2] * v[..., 0] - omega[:, 0] * v[..., 2]
        Jt[:, 2] = omega[:, 0] * v[..., 1] - omega[:, 1] * v[..., 0]
        Jt = np.where(rotation[None, None, :], Jt, omega.T[None])  # a translation: its axis
        Jt *= chain[nodes][:, None, :]                           # zero off the point's chain
        # d X / d s_p: the world offsets of the chain's DoFs scaled by s_p, per node
        per_node = np.einsum("nd,dp,dc->ncp", chain, scale_onehot,
                             np.einsum("dij,dj->di", Rp, offset))
        return X, Jt, per_node[nodes]

    @cached_property
    def _chain_tables(self):
        """Constant arrays of the hierarchy for :meth:`points_jacobian`: the chains (D, D)
        (``chain[n, i]`` is 1 where DoF i is on the chain from the root to node n), parents
        (D,), axes and offsets (D, 3), which DoFs rotate (D,), and each DoF's scale (D, P)."""
        D = self.n_dofs
        chain = np.zeros((D, D))
        for n in range(D):
            chain[n, self.ancestors(n)] = 1.0
        onehot = np.zeros((D, len(self.parts)))
        for i, d in enumerate(self.dofs):
            if d.scale >= 0:
                onehot[i, d.scale] = 1.0
        return (chain, np.array([d.parent for d in self.dofs]),
                np.array([d.axis for d in self.dofs], dtype=np.float64),
                np.array([d.offset for d in self.dofs], dtype=np.float64),
                np.array([d.kind != "translation" for d in self.dofs]), onehot)

    @property
    def part_parents(self) -> np.ndarray:
        """Parent part of every part (-1 for the root part), shape (P,).

        The parent is the part carried by the nearest ancestor node that
        carries a part.
        """
        owner = {p.node: j for j, p in enumerate(self.parts)}
        out = np.full(len(self.parts), -1)
        for j, p in enumerate(self.parts):
            node = self.dofs[p.node].parent
            while node >= 0 and node not in owner:
                node = self.dofs[node].parent
            out[j] = owner.get(node, -1) if node >= 0 else -1
        return out

    def part_dofs(self, part: int) -> list[int]:
        """The DoFs that move ``part`` relative to its parent part, root first.

        For the default model these are the single-DoF nodes of one location
        (a hip's flexion, abduction and rotation).
        """
        parent = self.part_parents[part]
        stop = set(self.ancestors(self.parts[parent].node)) if parent >= 0 else set()
        return [i for i in self.ancestors(self.parts[part].node) if i not in stop]

    def bone_lengths(self, scales=None) -> np.ndarray:
        """Length of every part's bone in metres, shape (P,)."""
        s = self.unit_scales() if scales is None else np.asarray(scales, dtype=np.float64)
        return np.linalg.norm(np.array([p.bone for p in self.parts]), axis=1) * s


def skeleton_from_dict(d: Mapping, *, source: str = "skeleton") -> Skeleton:
    """Build and validate a :class:`Skeleton` from the TOML layout of ``human.toml``."""
    model = d.get("model", {})
    dofs_in = d.get("dof")
    parts_in = d.get("part")
    if not dofs_in or not parts_in:
        raise ConfigError(f"{source}: expected [[dof]] and [[part]] tables")
    part_names = [p.get("name") for p in parts_in]
    dof_names: list[str] = []
    dofs = []
    for i, e in enumerate(dofs_in):
        where = f"{source}: dof[{i}]"
        name = e.get("name")
        if not isinstance(name, str) or name in dof_names:
            raise ConfigError(f"{where}.name: expected a new name, got {name!r}")
        parent = e.get("parent", "")
        if parent and parent not in dof_names:
            raise ConfigError(f"{where}.parent: {parent!r} is not an earlier DoF")
        kind = e.get("kind", "rotation")
        if kind not in ("rotation", "translation"):
            raise ConfigError(f"{where}.kind: expected 'rotation' or 'translation', got {kind!r}")
        axis = np.asarray(e.get("axis", (0.0, 0.0, 1.0)), dtype=np.float64)
        if axis.shape != (3,) or not np.isclose(np.linalg.norm(axis), 1.0):
            raise ConfigError(f"{where}.axis: expected a unit 3-vector, got {axis.tolist()}")
        offset = np.asarray(e.get("offset", (0.0, 0.0, 0.0)), dtype=np.float64)
        if offset.shape != (3,):
            raise ConfigError(f"{where}.offset: expected 3 numbers, got {offset.tolist()}")
        scale = e.get("scale", "")
        if scale and scale not in part_names:
            raise ConfigError(f"{where}.scale: {scale!r} is not a part name")
        lim = np.asarray(e.get("limits", (-180.0, 180.0)), dtype=np.float64)
        if lim.shape != (2,) or lim[0] > lim[1]:
            raise ConfigError(f"{where}.limits: expected [low, high], got {lim.tolist()}")
        if kind == "rotation":
            lim = np.deg2rad(lim)
        dofs.append(Dof(name, dof_names.index(parent) if parent else -1, kind, tuple(axis),
                        tuple(offset), part_names.index(scale) if scale else -1, tuple(lim)))
        dof_names.append(name)
    parts = []
    for i, e in enumerate(parts_in):
        where = f"{source}: part[{i}]"
        node = e.get("node")
        if node not in dof_names:
            raise ConfigError(f"{where}.node: {node!r} is not a DoF name")
        bone = np.asarray(e.get("bone"), dtype=np.float64)
        if bone.shape != (3,):
            raise ConfigError(f"{where}.bone: expected 3 numbers, got {e.get('bone')!r}")
        key = "bvh" if "bvh" in e else "name"  # the part's name stands in for a missing bvh
        bvh = e.get(key)
        if not isinstance(bvh, str) or not bvh.isidentifier():
            raise ConfigError(f"{where}.{key}: expected a joint name for BVH and glTF (letters, "
                              f"digits, _), got {bvh!r}")
        if bvh in [q.bvh for q in parts]:
            raise ConfigError(f"{where}.{key}: the joint name {bvh!r} is used twice")
        parts.append(Part(str(e.get("name")), dof_names.index(node), tuple(bone), bvh))
    return Skeleton(str(model.get("name", "skeleton")), tuple(dofs), tuple(parts),
                    float(model.get("height", 1.75)))


def read_toml(path: str | Path, what: str) -> dict:
    """A TOML file as a dict; unreadable or malformed files raise ``ConfigError`` naming ``what``."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: cannot read {what} ({e})") from None


def default_human() -> dict:
    """The packaged ``human.toml`` (skeleton, metaballs and shape parameters) as a dict."""
    return tomllib.loads(resources.files("mocaplab.body").joinpath("data/human.toml").read_text())


def load_skeleton(path: str | Path) -> Skeleton:
    """Read a skeleton TOML file (see ``mocaplab/body/data/human.toml``)."""
    return skeleton_from_dict(read_toml(path, "skeleton"), source=str(path))


def default_skeleton() -> Skeleton:
    """The default adult skeleton (17 parts, 36 DoFs), from ``human.toml``."""
    return skeleton_from_dict(default_human(), source="human.toml")
