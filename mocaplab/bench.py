"""``mocaplab bench``: figures of each stage against ground truth and peers.

A benchmark is a function ``bench_<stage>(dataset: Dataset | None) -> list[Figure]``
registered in :data:`BENCHES`.  Without a dataset it uses (and, the first
time, synthesizes) the default studio dataset; ``--dataset DIR`` runs it on
any studio dataset.  The JSON form (``--json``) is one object::

    {"bench": "synth", "dataset": "<name>", "machine": {"cores": 2},
     "figures": [{"name": ..., "value": ..., "unit": ..., "goal": "<= 120",
                  "met": true, "peer": {"name": ..., "value": ...}, "note": ...}]}

Figure names are snake_case and stable once published.  A figure that could
not be measured has ``"value": null, "met": false`` and a note.
"""

from __future__ import annotations

import os
import platform
import re
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .dataset import Dataset
from .errors import ConfigError

__all__ = ["BENCHES", "Figure", "format_table", "goal_met", "run_bench"]


@dataclass
class Figure:
    """One measured figure, with its goal (``"<= 1.5"``, ``">= 0.9"``, ``"0.8-1.2"``)."""

    name: str
    value: float | None
    unit: str = ""
    goal: str | None = None
    met: bool | None = None
    peer: dict | None = None
    note: str | None = None

    def __post_init__(self):
        if self.value is not None:
            self.value = float(self.value)
            if not np.isfinite(self.value):
                self.note = (self.note + "; " if self.note else "") + f"not finite ({self.value})"
                self.value = None
        if self.goal is not None:
            self.met = False if self.value is None else goal_met(self.value, self.goal)

    def to_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None or k in ("value",)}


_GOAL = re.compile(r"^\s*(<=|>=|<|>)\s*([-+0-9.eE]+)\s*$")
_RANGE = re.compile(r"^\s*([-+0-9.eE]+)\s*-\s*([-+0-9.eE]+)\s*$")


def goal_met(value: float, goal: str) -> bool:
    """Whether ``value`` meets a goal written ``<= x``, ``>= x``, ``< x``, ``> x`` or ``a-b``."""
    m = _GOAL.match(goal)
    if m:
        op, x = m.group(1), float(m.group(2))
        return {"<=": value <= x, ">=": value >= x, "<": value < x, ">": value > x}[op]
    m = _RANGE.match(goal)
    if m:
        return float(m.group(1)) <= value <= float(m.group(2))
    raise ValueError(f"goal: expected '<= x', '>= x' or 'a-b', got {goal!r}")


def default_dataset(progress: bool = True) -> Dataset:
    """The default studio dataset (synthesized into the cache the first time)."""
    from data_synth import cached_dataset

    return cached_dataset("default", progress=progress)


# -- synth ------------------------------------------------------------------------------
def bench_synth(dataset: Dataset | None) -> list[Figure]:
    """The studio: synthesis time and size, and how true its correspondences are."""
    from data_synth import StudioTruth, preset, synthesize
    from data_synth.truth import ViewKey

    from .images import ncc, sample_patches

    figs = []
    if dataset is None:
        with tempfile.TemporaryDirectory(prefix="mocaplab-bench-") as tmp:
            t0 = time.perf_counter()
            ds = synthesize(Path(tmp) / "default", preset("default"), progress=False)
            seconds = time.perf_counter() - t0
            size = ds.size_on_disk()
        dataset = default_dataset(progress=False)
        figs.append(Figure("synthesis_time_s", seconds, "s", "<= 120",
                           note="default preset, fresh, 2 threads"))
    else:
        info = dataset.load_json("truth/studio.json")
        size = dataset.size_on_disk()
        figs.append(Figure("synthesis_time_s", info.get("seconds"), "s", "<= 120",
                           note="as recorded when the dataset was synthesized"))
    figs.append(Figure("dataset_size_mb", size / 1e6, "MB"))

    truth = StudioTruth.load(dataset)
    meta = truth.meta
    parity = meta.parity if meta.interlaced else None
    src = ViewKey("center" if "center" in meta.cameras else meta.cameras[0], 0, parity)
    imgs = dataset.load_field() if meta.interlaced else dataset.load_frames()
    mask = truth.body_mask(src)
    ys, xs = np.nonzero(mask)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(xs), min(4000, len(xs)), replace=False)
    xy = np.stack([xs[pick], ys[pick]], 1) + rng.uniform(-0.5, 0.5, (len(pick), 2))
    ci = truth.camera_index(src.camera)
    nccs, loops = [], []
    for c, name in enumerate(meta.cameras):
        if c == ci:
            continue
        dst = ViewKey(name, 0, parity)
        co = truth.correspond(src, xy, dst)
        v = co.visible
        a = sample_patches(imgs[0, ci], xy[v], 5)
        b = sample_patches(imgs[0, c], co.xy[v], 5)
        nccs.append(ncc(a, b))
        back = truth.correspond(dst, co.xy[v], src)
        loops.append(np.linalg.norm(back.xy - xy[v], axis=1)[back.visible])
    nccs = np.concatenate(nccs)
    loops = np.concatenate(loops)
    figs.append(Figure("true_correspondence_ncc_median", np.nanmedian(nccs), "", ">= 0.9",
                       note=f"11x11 patches at true positions, {len(nccs)} points, field of "
                            "frame 0 (motion between fields does not enter: same exposure)"))
    figs.append(Figure("correspondence_roundtrip_px_p99", np.percentile(loops, 99), "px",
                       "<= 0.005", note="center -> other camera -> center"))
    figs.append(Figure("correspondence_roundtrip_px_max", loops.max(), "px"))
    return figs


BENCHES: dict[str, Callable[[Dataset | None], list[Figure]]] = {
    "synth": bench_synth,
}


def run_bench(stage: str, dataset: str | Path | Dataset | None = None) -> list[dict]:
    """Run one benchmark (or ``"all"``) and return its JSON-ready result objects."""
    stages = list(BENCHES) if stage == "all" else [stage]
    unknown = [s for s in stages if s not in BENCHES]
    if unknown:
        raise ConfigError(f"stage: expected one of {[*BENCHES, 'all']}, got {stage!r}")
    ds = Dataset(dataset) if isinstance(dataset, str | Path) else dataset
    out = []
    for s in stages:
        t0 = time.perf_counter()
        figs = BENCHES[s](ds)
        name = (ds or default_dataset(progress=False)).load_meta().name
        out.append({"bench": s, "dataset": name,
                    "machine": {"cores": os.cpu_count(), "python": platform.python_version()},
                    "seconds": round(time.perf_counter() - t0, 2),
                    "figures": [f.to_dict() for f in figs]})
    return out


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if v == 0 or 1e-3 <= abs(v) < 1e5:
            return f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)


def format_table(results: list[dict]) -> str:
    """Markdown table of benchmark results (the README's table is made from this)."""
    lines = ["| bench | figure | value | unit | goal | met | peer | note |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for f in r["figures"]:
            peer = f.get("peer")
            peer_s = f"{peer['name']}: {_fmt(peer.get('value'))}" if peer else ""
            met = f.get("met")
            lines.append(f"| {r['bench']} | {f['name']} | {_fmt(f.get('value'))} | "
                         f"{f.get('unit', '')} | {f.get('goal') or ''} | "
                         f"{'' if met is None else ('yes' if met else '**no**')} | {peer_s} | "
                         f"{f.get('note') or ''} |")
    return "\n".join(lines)
