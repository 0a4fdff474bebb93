"""One progress-bar helper for terminals and notebooks.

``tqdm.auto`` draws a widget bar in a notebook and a text bar elsewhere; the
``disable`` flag is always passed explicitly (the ``TQDM_DISABLE`` variable
does not reach notebook bars), and ``MOCAPLAB_PROGRESS=0`` turns bars off.
"""

from __future__ import annotations

import os

__all__ = ["progress_bar"]


def progress_bar(iterable=None, *, total=None, desc=None, disable: bool = False, **kw):
    """A tqdm bar over ``iterable`` (or a manual one with ``total``)."""
    from tqdm.auto import tqdm

    off = disable or os.environ.get("MOCAPLAB_PROGRESS", "1") == "0"
    return tqdm(iterable, total=total, desc=desc, disable=off, mininterval=0.5, leave=False, **kw)
