"""The data the benchmarks run on: the default studio dataset, its photographic variant, and
their processed views."""

from __future__ import annotations

from data_synth.truth import ViewKey

from ..dataset import Dataset, DatasetMeta

__all__ = ["default_dataset", "photo_dataset", "processed_view"]


def default_dataset(progress: bool = True) -> Dataset:
    """The default studio dataset (synthesized into the cache the first time)."""
    from data_synth import cached_dataset

    return cached_dataset("default", progress=progress)


def photo_dataset(progress: bool = True) -> Dataset:
    """The ``photo`` preset's dataset: the default walk with photographic clothing, skin and a
    cluttered photographic backdrop (synthesized into the cache the first time)."""
    from data_synth import cached_dataset

    return cached_dataset("photo", progress=progress)


def processed_view(meta: DatasetMeta, camera: int | str, frame: int = 0) -> ViewKey:
    """The view of the images the stages process: the field of interlaced frames, else the frame.

    Its pixels are those of ``Dataset.load_field`` and its cameras those of
    ``Dataset.load_field_rig``.
    """
    return ViewKey(camera, frame, meta.parity if meta.interlaced else None)
