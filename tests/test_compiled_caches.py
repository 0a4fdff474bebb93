"""Numba's on-disk caches cannot go stale when an inlined helper of another module changes.

Numba keys a cached kernel on its own source file only.  A module whose
compiled kernels inline helpers from other modules names them in
``INLINED_FROM`` and carries their digest in ``INLINED_DIGEST``: editing a
helper fails this test until the digest is updated, and updating it changes
the kernel's file, which invalidates its cache.
"""

import hashlib
import importlib
from pathlib import Path

import pytest

MODULES = ["mocaplab.lsm.kernel", "mocaplab.lsm.quadratic", "mocaplab.body.model"]


@pytest.mark.parametrize("name", MODULES)
def test_inlined_sources_digest_is_current(name):
    module = importlib.import_module(name)
    here = Path(module.__file__).parent
    h = hashlib.sha256()
    for dep in module.INLINED_FROM:
        h.update((here / dep).read_bytes())
    assert module.INLINED_DIGEST == h.hexdigest()[:16], (
        f"{name}: a module it inlines compiled helpers from changed; set INLINED_DIGEST = "
        f"{h.hexdigest()[:16]!r} so that numba recompiles its cached kernels")


def test_every_module_that_inlines_is_listed():
    root = Path(importlib.import_module("mocaplab").__file__).parent
    declaring = {
        ".".join(("mocaplab", *p.relative_to(root).with_suffix("").parts))
        for p in root.rglob("*.py") if "INLINED_FROM = " in p.read_text()
    }
    assert declaring == set(MODULES)
