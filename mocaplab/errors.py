"""Errors for bad input.

Every error a user can cause is a :class:`ValueError` subclass from this
module (and only these are raised for bad input), and its message says where
the problem is (file, field or argument), what was expected and what came.
Failures of *estimation* are not errors: they are results (``success=False``
and a reason code per point).
:func:`check_array` is the one check of array arguments at public entries;
:func:`check_fields` the one check of a config's flags and nested configs.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ConfigError",
    "DatasetError",
    "FrameCountError",
    "ImageError",
    "MocaplabError",
    "RigError",
    "RigFileError",
    "ShapeError",
    "check_array",
    "check_fields",
]


class MocaplabError(ValueError):
    """Base class of every input error raised by mocaplab."""


class ShapeError(MocaplabError):
    """An array argument has the wrong shape or dtype."""


class RigError(MocaplabError):
    """A rig's cameras are inconsistent (duplicate names, no cameras, other image sizes)."""


class RigFileError(RigError):
    """A rig (camera calibration) file or dictionary is malformed."""


class DatasetError(MocaplabError):
    """A dataset folder is incomplete or inconsistent."""


class ImageError(DatasetError):
    """An image or video file cannot be read, or images disagree in size."""


class FrameCountError(DatasetError):
    """Cameras (or a file and its metadata) disagree about the number of frames."""


class ConfigError(MocaplabError):
    """A configuration file or value is malformed."""


def _shape_text(shape: tuple) -> str:
    parts = ["..." if s is Ellipsis else ("N" if s is None else str(s)) for s in shape]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def check_array(name: str, value, shape: tuple, *, dtype=np.float64, finite: bool = False) -> np.ndarray:
    """``value`` as an array of ``dtype`` and of ``shape``, or a :class:`ShapeError` naming ``name``.

    The one check at every public entry that takes an array: a wrong shape is
    an error that says what was expected and what came, never a silent
    reshape.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : array_like
    shape : tuple
        One entry per axis: an int for a fixed size, a string (``"N"``) or
        ``None`` for a free one; a string repeated must be the same size each
        time.  A leading ``...`` allows any number of leading axes.
    dtype : numpy dtype or None
        What to convert to (``None`` keeps the array's own dtype).
    finite : bool
        Also reject NaN and infinite values.

    Returns
    -------
    ndarray
        The converted array (the input itself when nothing needed converting).

    Examples
    --------
    >>> check_array("xy", [[1.0, 2.0]], ("N", 2)).shape
    (1, 2)
    >>> check_array("xy", [1.0, 2.0], ("N", 2))
    Traceback (most recent call last):
    ...
    mocaplab.errors.ShapeError: xy: expected shape (N, 2), got shape (2,)
    """
    try:
        a = np.asarray(value) if dtype is None else np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise ShapeError(f"{name}: expected an array of numbers, got {type(value).__name__} ({e})") from None
    spec = tuple(shape)
    lead = bool(spec) and spec[0] is Ellipsis
    fixed = spec[1:] if lead else spec
    got = a.shape
    ok = len(got) >= len(fixed) if lead else len(got) == len(fixed)
    sizes: dict[str, int] = {}
    if ok:
        for g, s in zip(got[len(got) - len(fixed):], fixed, strict=True):
            if isinstance(s, str):
                if sizes.setdefault(s, g) != g:
                    ok = False
            elif s is not None and g != s:
                ok = False
    if not ok:
        raise ShapeError(f"{name}: expected shape {_shape_text(spec)}, got shape {got}")
    if finite and a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise ShapeError(f"{name}: expected finite numbers, got {bad} NaN or infinite value(s)")
    return a


def check_fields(config, kind: type, names) -> None:
    """A :class:`ConfigError` naming ``Config.field`` for the first of the fields ``names`` of
    ``config`` that is not a ``kind``: a flag (``bool``: ``True`` or ``False``, not a string
    such as ``'no'``, which would turn the option on) or a nested config's class."""
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, kind):
            what = "True or False" if kind is bool else f"{_article(kind.__name__)} {kind.__name__}"
            raise ConfigError(f"{type(config).__name__}.{name}: expected {what}, got {value!r}")


def _article(word: str) -> str:
    """'a' or 'an' before a class name: 'an' before a vowel, or before a leading initialism
    spelled out from a vowel sound ('an LSMConfig', 'a SurfaceConfig')."""
    spelled = len(word) > 1 and word[:2].isupper()
    return "an" if word[0] in "AEIOU" or (spelled and word[0] in "FHLMNRSX") else "a"
