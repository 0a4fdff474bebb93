"""Errors for bad input.

Every error a user can cause is a :class:`ValueError` subclass from this
module, and its message says where the problem is (file, field or argument),
what was expected and what came.  Failures of *estimation* are not errors:
they are results (``success=False`` and a reason code per point).
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DatasetError",
    "FrameCountError",
    "ImageError",
    "MocaplabError",
    "RigFileError",
    "ShapeError",
]


class MocaplabError(ValueError):
    """Base class of every input error raised by mocaplab."""


class ShapeError(MocaplabError):
    """An array argument has the wrong shape or dtype."""


class RigFileError(MocaplabError):
    """A rig (camera calibration) file or dictionary is malformed."""


class DatasetError(MocaplabError):
    """A dataset folder is incomplete or inconsistent."""


class ImageError(DatasetError):
    """An image or video file cannot be read, or images disagree in size."""


class FrameCountError(DatasetError):
    """Cameras (or a file and its metadata) disagree about the number of frames."""


class ConfigError(MocaplabError):
    """A configuration file or value is malformed."""


def check_shape(name: str, array, shape: tuple) -> None:
    """Raise :class:`ShapeError` unless ``array.shape`` matches ``shape``.

    ``shape`` holds ints for fixed sizes and ``None`` for free ones, e.g.
    ``check_shape("points", xy, (None, 2))``.
    """
    got = getattr(array, "shape", None)
    if got is None or len(got) != len(shape) or any(
        s is not None and g != s for g, s in zip(got, shape, strict=True)
    ):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"{name}: expected an array of shape {want}, got shape {got}")
