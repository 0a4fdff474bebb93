"""mocaplab: human body modelling from multi-camera video, with photogrammetric rigour.

The pipeline (D'Apuzzo & Plänkers, "Human body modeling from video
sequences"): reference-bar calibration, least squares matching of dense
surfaces, surface tracking, and an articulated metaball body model fitted by
weighted least squares.  Algorithms live in modules on plain arrays; each
stage has a ``run_<stage>(dataset, config)`` orchestrator in ``stages``.
"""

from .camera import Camera, Rig
from .dataset import Dataset, DatasetMeta, MemoryDataset
from .geometry import intersect

__version__ = "0.1.0"

__all__ = ["Camera", "Dataset", "DatasetMeta", "MemoryDataset", "Rig", "__version__", "intersect"]
