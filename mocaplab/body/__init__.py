"""The articulated body model: skeleton of single-DoF joints (the paper, section 3)."""

from .skeleton import Dof, Part, Skeleton, default_skeleton, load_skeleton

__all__ = ["Dof", "Part", "Skeleton", "default_skeleton", "load_skeleton"]
