"""The synthetic studio: a textured walker filmed by a calibrated rig, with every true quantity kept.

``data_synth.synthesize(folder, config)`` writes a dataset in the layout of
the project's DESIGN (images, ``dataset.json``) plus ``truth/``: the true rig,
states, joints, meshes and, for every camera and frame, the body surface
point each pixel sees.  ``data_synth.StudioTruth`` reads it back and answers
true correspondences between any two views.
"""

from .config import PRESETS, StudioConfig, check_config, load_config, preset
from .studio import cached_dataset, notebook_dataset, synthesize
from .truth import StudioTruth

__all__ = ["PRESETS", "StudioConfig", "StudioTruth", "cached_dataset", "check_config", "load_config",
           "notebook_dataset", "preset", "synthesize"]
