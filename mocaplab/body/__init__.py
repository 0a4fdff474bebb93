"""The articulated body model: single-DoF skeleton and ellipsoidal metaballs (the paper, section 3)."""

from .metaballs import Metaballs, field
from .skeleton import Dof, Part, Skeleton, default_skeleton, load_skeleton

__all__ = ["Dof", "Metaballs", "Part", "Skeleton", "default_skeleton", "field", "load_skeleton"]
