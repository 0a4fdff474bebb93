import numpy as np
import pytest

from data_synth import cached_dataset, preset


@pytest.fixture(scope="session")
def small_dataset():
    """The small studio preset (interlaced), synthesized once into the cache."""
    return cached_dataset("small")


@pytest.fixture(scope="session")
def small_progressive(tmp_path_factory):
    """The small preset filmed progressively, full-size images, two frames."""
    cfg = preset("small").with_overrides({
        "name": "walk-small-progressive",
        "render": {"interlaced": False},
        "motion": {"frames": 2},
        "cameras": {"width": 768, "image_height": 576, "focal": 900.0},
        "subject": {"texel_mm": 1.5, "mesh_edge_mm": 12.0},
        "bar": {"positions": 60},
    })
    return cached_dataset(cfg)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
