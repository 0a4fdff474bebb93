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


def test_no_kernel_reassociates():
    """Reassociation makes a kernel compiled in the process and the same kernel loaded from
    the disk cache round differently (numba issue 10617): every kernel takes FASTMATH."""
    from mocaplab.compiled import FASTMATH
    assert not {"reassoc", "fast"} & FASTMATH
    root = Path(importlib.import_module("mocaplab").__file__).parent
    loose = [str(p.relative_to(root)) for p in root.rglob("*.py") if "fastmath=True" in p.read_text()]
    assert not loose


_BODY_KERNELS = """
import sys, numpy as np
from mocaplab.body.model import default_model
m = default_model(); sk = m.skeleton
g = np.random.default_rng(1)
theta = g.uniform(-0.3, 0.3, sk.n_dofs); theta[:3] = [0, 0, 1.0]
X = g.normal([0, 0, 1.0], 0.4, (3000, 3))
fj = m.field_jacobian(X, theta, sk.unit_scales(), np.ones(m.n_shape))
np.savez(sys.argv[1], value=fj.value, gradient=fj.gradient, theta=fj.theta)
"""


def test_a_fresh_compile_and_a_cached_kernel_agree_bit_for_bit(tmp_path):
    """The body's field kernels compiled into an empty cache, then loaded from it by a second
    process: the same numbers to the last bit (with ``fastmath=True`` the pose Jacobians
    differed by 4e-15)."""
    import os
    import subprocess
    import sys

    import numpy as np

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    for run in ("fresh", "cached"):
        subprocess.run([sys.executable, "-c", _BODY_KERNELS, str(tmp_path / f"{run}.npz")],
                       env=env, check=True, timeout=300)
    assert list((tmp_path / "cache").rglob("*.nbi"))  # the second run had a cache to load
    a, b = np.load(tmp_path / "fresh.npz"), np.load(tmp_path / "cached.npz")
    assert np.abs(a["theta"]).max() > 0
    for k in a.files:
        assert np.array_equal(a[k], b[k]), k


def _dispatchers() -> dict:
    """Every compiled kernel of the matcher, the surface and the tracker: its signatures."""
    from numba.core.dispatcher import Dispatcher

    names = ["mocaplab.lsm.kernel", "mocaplab.lsm.quadratic", "mocaplab.lsm.spline",
             "mocaplab.lsm.correlation", "mocaplab.lsm.linalg", "mocaplab.surface",
             "mocaplab.tracking.search"]
    out = {}
    for name in names:
        module = importlib.import_module(name)
        for attr, obj in vars(module).items():
            if isinstance(obj, Dispatcher):
                out[f"{name}.{attr}"] = obj
    return out


def test_warm_up_compiles_what_the_surface_and_tracking_stages_call(small_dataset, tmp_path):
    """After :func:`mocaplab.warmup.warm_up`, the stages on a recording (8-bit frames, its
    masks) need no kernel specialisation it did not compile or load: a demo that warms up
    beside its synthesis compiles nothing later."""
    import shutil

    from data_synth import StudioTruth
    from mocaplab.dataset import Dataset
    from mocaplab.stages import SurfaceStageConfig, TrackingStageConfig, run_surface, run_tracking
    from mocaplab.surface import half_size_config
    from mocaplab.warmup import warm_up

    assert warm_up() > 0
    kernels = _dispatchers()
    before = {k: set(d.signatures) for k, d in kernels.items()}
    for k in ("lsm.kernel.match_batch", "lsm.spline._filter_rows", "surface._farthest_kernel",
              "tracking.search._search_batch"):  # the matcher's, the surface's, the tracker's
        assert before[f"mocaplab.{k}"], k
    shutil.copytree(small_dataset.root, tmp_path / "ds",
                    ignore=shutil.ignore_patterns("results", "exports"))
    ds = Dataset(tmp_path / "ds")
    ds.save_rig(StudioTruth.load(small_dataset).rig)
    run_surface(ds, SurfaceStageConfig(frames=(0,), matching=half_size_config(n_seeds=8)))
    run_tracking(ds, TrackingStageConfig(stop=3, new_every=None))
    new = {k: set(d.signatures) - before[k] for k, d in kernels.items()}
    assert not any(new.values()), {k: v for k, v in new.items() if v}
