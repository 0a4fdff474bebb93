"""The layered skin of the complete animation model (the paper, section 3.1).

A polygon mesh bound to the skeleton's body parts: every vertex carries up
to four part indices and blend weights, so the skin follows the skeleton by
linear blend skinning.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ShapeError

__all__ = ["Skin"]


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
