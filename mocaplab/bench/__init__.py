"""``mocaplab bench``: figures of each stage against ground truth and peers.

A benchmark is a function ``bench_<stage>(dataset: Dataset | None) -> list[Figure]``,
one module per stage (``synth``, ``calibration``, ``lsm``, ``surface``,
``track``, ``body``, ``fit``; ``loading`` for reading recordings, ``engine`` for the
distributed engine), registered in
:data:`BENCHES`.  Without a dataset it uses (and, the first time,
synthesizes) the default studio dataset; ``--dataset DIR`` runs it on any
studio dataset.  The peers run beside ours are in
:mod:`~mocaplab.bench.peers`, the timing helper in
:mod:`~mocaplab.bench.timing`, the figure type and table in
:mod:`~mocaplab.bench.figures`; the metrics against truth are
:mod:`mocaplab.evaluate`'s, shared with the notebooks.  The JSON form
(``--json``) is one object::

    {"bench": "synth", "dataset": "<name>", "machine": {"cores": 2},
     "figures": [{"name": ..., "value": ..., "unit": ..., "goal": "<= 120",
                  "met": true, "peer": {"name": ..., "value": ...}, "note": ...}]}

Figure names are snake_case and stable once published.  A figure that could
not be measured has ``"value": null, "met": false`` and a note.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

from ..dataset import Dataset
from ..errors import ConfigError
from .body import bench_body
from .calibration import bench_calib
from .data import default_dataset
from .engine import bench_engine
from .figures import Figure, Goal, format_table, goal_met, parse_goal
from .fit import bench_fit
from .loading import bench_loading
from .lsm import bench_lsm
from .surface import bench_surface
from .synth import bench_synth
from .track import bench_track

__all__ = ["BENCHES", "Figure", "Goal", "format_table", "goal_met", "parse_goal", "run_bench"]

BENCHES: dict[str, Callable[[Dataset | None], list[Figure]]] = {
    "synth": bench_synth,
    "calib": bench_calib,
    "lsm": bench_lsm,
    "surface": bench_surface,
    "track": bench_track,
    "body": bench_body,
    "fit": bench_fit,
    "loading": bench_loading,
    "engine": bench_engine,
}


def run_bench(stage: str, dataset: str | Path | Dataset | None = None) -> list[dict]:
    """Run one benchmark (or ``"all"``) and return its JSON-ready result objects.

    Parameters
    ----------
    stage : str
        A key of :data:`BENCHES` or ``"all"``.
    dataset : str, Path, Dataset or None
        A studio dataset; ``None`` for the default one.

    Returns
    -------
    list of dict
        One object per benchmark run, in the JSON form of the module docstring.

    Raises
    ------
    ConfigError
        For an unknown stage.
    """
    stages = list(BENCHES) if stage == "all" else [stage]
    unknown = [s for s in stages if s not in BENCHES]
    if unknown:
        raise ConfigError(f"stage: expected one of {[*BENCHES, 'all']}, got {stage!r}")
    ds = Dataset(dataset) if isinstance(dataset, str | Path) else dataset
    out = []
    for s in stages:
        t0 = time.perf_counter()
        figs = BENCHES[s](ds)
        name = ds.load_meta().name if ds is not None else (
            default_dataset(progress=False).load_meta().name)
        out.append({"bench": s, "dataset": name,
                    "machine": {"cores": os.cpu_count(), "python": platform.python_version()},
                    "seconds": round(time.perf_counter() - t0, 2),
                    "figures": [f.to_dict() for f in figs]})
    return out
