"""The demo report: synthesize a dataset, execute every notebook, export HTML.

Notebooks read the dataset folder from ``MOCAPLAB_DATASET`` (and use the small
preset when ``MOCAPLAB_QUICK=1``), so the same notebooks serve the demo at
full size and the tests in quick mode.  A rerun skips what is up to date: the
dataset is kept while its config digest matches, and a notebook's HTML while
the notebook, the package version and the dataset are unchanged.
"""

from __future__ import annotations

import hashlib
import html
import json
import os
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .calibration import correlation_warnings
from .dataset import Dataset, atomic_write_text
from .errors import DatasetError

__all__ = ["notebooks_dir", "poll_in_slices", "run_demo", "run_notebook", "run_stages",
           "stage_figures", "stage_pictures", "strip_widget_views", "summary_page",
           "truth_figures", "write_html"]


def notebooks_dir() -> Path:
    """The project's ``notebooks/`` folder (next to the package in a source checkout)."""
    here = Path(__file__).resolve().parent.parent / "notebooks"
    if not here.is_dir():
        raise DatasetError(f"{here}: notebooks folder not found; the demo runs from a source "
                           "checkout (pip install -e .)")
    return here


def _missing(what: str, extra: str = "notebooks"):
    return ImportError(f"{what} is needed for this; install it with pip install -e \".[{extra}]\"")


POLL_SLICE_S = 1.0
"""Longest single wait on a kernel channel (see :func:`poll_in_slices`)."""

HEARTBEAT_S = 60.0
"""How often a long-running cell is reported while the demo waits for it."""


def poll_in_slices(get_msg):
    """``get_msg`` of a kernel channel that waits in slices of at most ``POLL_SLICE_S``.

    The notebook client waits for a cell's reply with one poll of the
    channel's ZeroMQ socket lasting the whole cell timeout.  Under asyncio
    that poll is woken by the socket's file descriptor, which ZeroMQ signals
    by edges shared between sending and receiving; if an edge is consumed
    elsewhere (a send on the same socket, as widget messages cause), a reply
    already queued would not be seen until the timeout, with client and
    kernel both idle: the likely cause of the demo's rare hangs (not
    reproduced here).  A new poll first asks the socket whether a message is
    ready, so waiting in short slices sees such a reply within a slice.
    """
    from queue import Empty

    async def get(timeout=None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                return await get_msg(timeout=POLL_SLICE_S if left is None else min(left, POLL_SLICE_S))
            except Empty:
                if deadline is not None and time.monotonic() >= deadline:
                    raise

    return get


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _client_class():
    from nbclient import NotebookClient

    class SlicedPollClient(NotebookClient):
        """A notebook client whose waits on the kernel's channels are sliced (see :func:`poll_in_slices`)."""

        async def async_start_new_kernel_client(self):
            kc = await super().async_start_new_kernel_client()
            for channel in (kc.shell_channel, kc.iopub_channel):
                channel.get_msg = poll_in_slices(channel.get_msg)
            return kc

    return SlicedPollClient


class _Heartbeat:
    """Says which cell of a notebook is running, when it started, and every ``HEARTBEAT_S`` after."""

    def __init__(self, name: str, cells: int):
        self.name, self.cells = name, cells
        self.index, self.line, self.started = -1, "", time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def cell_started(self, cell, cell_index, **_):
        self.index, self.started = cell_index, time.monotonic()
        self.line = next((ln for ln in cell.source.splitlines() if ln.strip()), "")[:60]

    def where(self) -> str:
        return f"{self.name}, cell {self.index + 1} of {self.cells} ({self.line})"

    def _run(self):
        while not self._stop.wait(HEARTBEAT_S):
            if self.index >= 0:
                print(f"  still running {self.where()} after {time.monotonic() - self.started:.0f} s",
                      flush=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def strip_widget_views(nb) -> int:
    """Remove the outputs of widgets (``application/vnd.jupyter.widget-view+json``) from ``nb``
    in place; returns how many.

    A static page has no kernel to draw a widget, and without one its view
    falls back to the widget's repr (``interactive(children=(FloatSlider(...``,
    ``HBox(children=...``): the page shows nothing there instead.  The
    notebooks put the still figure a widget stands for in a plain output
    beside it.
    """
    removed = 0
    for cell in nb.cells:
        if cell.get("cell_type") != "code":
            continue
        keep = [o for o in cell.get("outputs", [])
                if "application/vnd.jupyter.widget-view+json" not in o.get("data", {})]
        removed += len(cell.get("outputs", [])) - len(keep)
        cell["outputs"] = keep
    return removed


def run_notebook(path: Path, out_dir: Path, env: dict[str, str], *, timeout: int = 900,
                 progress: bool = False, html: bool = True) -> dict:
    """Execute one notebook with ``env`` set; write ``<name>.ipynb`` and (``html``)
    ``<name>.html``.

    A cell that errors or runs longer than ``timeout`` seconds stops the
    notebook; the returned ``error`` names the cell.  While a cell runs, a
    line every ``HEARTBEAT_S`` seconds says which one; with ``progress`` a bar
    counts the cells.  ``env`` is given to the notebook's kernel alone (this
    process's environment is left as it is, so notebooks may run in several
    threads at once).  Without ``html``, :func:`write_html` makes the page
    later.
    """
    from .progress import progress_bar

    try:
        import nbformat
        from nbclient.exceptions import CellExecutionError, CellTimeoutError
    except ImportError:
        raise _missing("nbclient/nbconvert") from None
    nb = nbformat.read(path, as_version=4)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    error = None
    code_cells = sum(c.cell_type == "code" for c in nb.cells)
    with _Heartbeat(path.name, len(nb.cells)) as beat, \
            progress_bar(total=code_cells, desc=path.stem, disable=not progress) as bar:
        client = _client_class()(nb, timeout=timeout, kernel_name="python3",
                                 resources={"metadata": {"path": str(out_dir)}},
                                 on_cell_start=beat.cell_started,
                                 on_cell_executed=lambda **_: bar.update())
        try:
            client.execute(env={**os.environ, **env})
        except CellExecutionError as e:
            last = _ANSI.sub("", str(e)).strip().splitlines()[-1] if str(e) else "cell error"
            error = f"{beat.where()}: {last}"
        except CellTimeoutError:
            error = f"{beat.where()}: did not finish within {timeout} s"
    seconds = time.perf_counter() - t0
    atomic_write_text(out_dir / path.name, nbformat.writes(nb))
    if html:
        write_html(out_dir / path.name)
    return {"notebook": path.name, "html": path.stem + ".html", "seconds": round(seconds, 1),
            "cells": code_cells, "error": error}


def write_html(executed: Path) -> Path:
    """The static page of an executed notebook beside it (``<name>.html``): widgets' outputs
    left out (:func:`strip_widget_views`), no script loaded from the network."""
    try:
        import nbformat
        from nbconvert import HTMLExporter
    except ImportError:
        raise _missing("nbclient/nbconvert") from None
    nb = nbformat.read(executed, as_version=4)
    nb.metadata.pop("widgets", None)  # widgets cannot run in a static page
    strip_widget_views(nb)
    body, _ = HTMLExporter().from_notebook_node(nb)
    page = executed.with_suffix(".html")
    atomic_write_text(page, _offline(body))
    return page


_REMOTE_SCRIPT = re.compile(r"<script[^>]*\ssrc=[\"']https?://[^>]*>\s*</script>", re.I)


def _offline(page: str) -> str:
    """Drop scripts the HTML template loads from the network (MathJax, the widget manager).

    The report must read offline: figures carry their own plotly.js, and
    widgets do not render in static HTML anyway.
    """
    return _REMOTE_SCRIPT.sub("", page)


def _stamp(nb: Path, dataset: Path) -> str:
    from . import __version__

    h = hashlib.sha256(nb.read_bytes())
    h.update(__version__.encode())
    info = dataset / "truth" / "studio.json"
    h.update(info.read_bytes() if info.is_file() else str(dataset).encode())
    return h.hexdigest()[:16]


STAGES = ("calibration", "surface", "tracking", "fitting")
"""The stages a report summarizes, in the order they run."""

STAGE_TITLES = {"calibration": "Calibration (section 2.1)",
                "surface": "Dense surface by least squares matching (section 2.2)",
                "tracking": "Tracking the surface (section 2.3)",
                "fitting": "Fitting the body model (section 4)"}


#: The first notebook that runs the matcher: the demo waits there for the kernels' warm-up.
WARM_BEFORE = "03_surface"


def _start_warm_up():
    """A spawned process compiling the surface's and tracking's kernels into numba's cache
    (:func:`mocaplab.warmup.warm_up`) while the demo synthesizes the studio and runs the
    first notebooks on the other core; a cold demo spends a minute of one core there."""
    import multiprocessing

    from .warmup import warm_up

    proc = multiprocessing.get_context("spawn").Process(target=warm_up, name="mocaplab-warm-up",
                                                        daemon=True)
    proc.start()
    return proc


def _join_warm_up(proc):
    """Wait for the warm-up process (if any is left); None."""
    if proc is not None:
        proc.join()
    return None


#: Notebooks that read only the studio's truth and none of the stages' results: a cold demo
#: runs them in a second thread while it waits for the kernels' warm-up (which keeps one
#: core) before the first notebook that matches.
BESIDE_WARM_UP = ("05_body_model.ipynb",)


def _save_stamps(path: Path, stamps: dict, results: list) -> None:
    """The stamps of the notebooks whose pages are written, kept for the next run (a notebook
    whose stamp is unchanged, that ran without error and whose page is there, is not executed
    again)."""
    for r in list(results):
        if "stamp" in r:
            stamps[r["notebook"]] = r
    atomic_write_text(path, json.dumps(stamps, indent=2))


def run_demo(out: Path, *, preset: str = "default", seed: int = 0, dataset: str | None = None,
             timeout: int = 900, progress: bool = True) -> Path:
    """Synthesize (or reuse) the dataset, execute the notebooks, write ``report/index.html``.

    The notebooks run the stages on the dataset (calibration, surface,
    tracking, fitting and their exports); the page then scores the stages'
    saved results against the studio's truth (:func:`truth_figures`), lists
    their own precision figures (:func:`stage_figures`), draws a picture per
    stage and links the notebooks' HTML and the exports.

    A second thread writes each notebook's HTML page while the next one runs
    and, on a cold run, executes the notebooks of :data:`BESIDE_WARM_UP` while
    the demo waits for the kernels' warm-up.  A notebook's stamp is saved once
    its page is written, so an interrupted run executes again only what has
    no page.
    """
    from data_synth import preset as make_preset
    from data_synth import synthesize
    from data_synth.studio import code_digest

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    warming = _start_warm_up()
    if dataset is None:
        cfg = make_preset(preset, seed=seed)
        ds_dir = out / "dataset"
        info = ds_dir / "truth" / "studio.json"
        have = json.loads(info.read_text()) if info.is_file() else {}
        if (have.get("digest"), have.get("code")) != (cfg.digest(), code_digest()):
            print(f"synthesizing the {preset} studio dataset into {ds_dir} ...", flush=True)
            synthesize(ds_dir, cfg, overwrite=True, progress=progress)
        ds = Dataset(ds_dir)
    else:
        ds = Dataset(dataset)
        ds.load_meta()
    report = out / "report"
    stamps_file = report / "stamps.json"
    stamps = json.loads(stamps_file.read_text()) if stamps_file.is_file() else {}
    env = {"MOCAPLAB_DATASET": str(ds.root.resolve()), "MOCAPLAB_QUICK": "0",
           "MOCAPLAB_PROGRESS": "0"}
    results, pages = [], []

    def execute(nb: Path, *, bar: bool, note: str = "") -> None:
        print(f"executing {nb.name}{note} ...", flush=True)
        r = run_notebook(nb, report, env, timeout=timeout, progress=bar, html=False)
        print(f"  {nb.name}: {r['seconds']} s" + (f", ERROR: {r['error']}" if r["error"] else ""),
              flush=True)
        results.append(r)   # list.append is atomic: the side lane's notebooks append too
        pages.append(side.submit(publish, nb, r))

    def publish(nb: Path, r: dict) -> None:
        write_html(report / nb.name)
        r["stamp"] = _stamp(nb, ds.root)    # kept for the next run once its page is written

    def up_to_date(nb: Path) -> bool:
        prev = stamps.get(nb.name)
        return bool(prev) and prev["stamp"] == _stamp(nb, ds.root) and prev["error"] is None \
            and (report / prev["html"]).is_file()

    # the side lane: the static pages, and the notebooks that read only the studio while
    # the kernels' warm-up keeps one core and the next notebook waits for it
    notebooks = sorted(notebooks_dir().glob("[0-9][0-9]_*.ipynb"))
    side = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mocaplab-demo")
    beside, running = set(), []
    try:
        for nb in notebooks:
            if nb.name >= WARM_BEFORE and warming is not None:
                if warming.is_alive():
                    for b in notebooks:
                        if b.name in BESIDE_WARM_UP and b.name > nb.name and not up_to_date(b):
                            beside.add(b.name)
                            running.append(side.submit(execute, b, bar=False,
                                                       note=" (beside the kernels' warm-up)"))
                warming = _join_warm_up(warming)
            if nb.name in beside:
                continue
            if up_to_date(nb):
                print(f"{nb.name}: up to date", flush=True)
                results.append(stamps[nb.name])
                continue
            execute(nb, bar=progress)
            _save_stamps(stamps_file, stamps, results)
        for f in running:
            f.result()
        for f in list(pages):     # the side lane's notebooks have added theirs
            f.result()
        _save_stamps(stamps_file, stamps, results)
    finally:
        side.shutdown(wait=True, cancel_futures=True)
    results.sort(key=lambda r: r["notebook"])
    _join_warm_up(warming)
    print("scoring the stages against the studio's truth ...", flush=True)
    studio = (ds.root / "truth" / "studio.json").is_file()
    intro = ("Every stage run by the notebooks on a synthetic studio dataset, its saved results "
             "scored against the studio's truth." if studio else
             "Every stage run by the notebooks on this dataset (it has no truth: only the "
             "stages' own precision figures).")
    page = summary_page(ds, report, title="mocaplab demo", intro=intro, notebooks=results,
                        truth=studio)
    seconds = time.perf_counter() - t_start
    page += (f"<p><small>Made in {seconds:.0f} s (the notebooks: "
             f"{sum(r['seconds'] for r in results):.0f} s, as last executed).</small></p>")
    atomic_write_text(report / "index.html", page)
    failed = [r["notebook"] for r in results if r["error"]]
    if failed:
        raise DatasetError(f"notebooks failed: {failed}; see {report}")
    return report / "index.html"


def run_stages(dataset, stages=STAGES, *, explicit: bool = True, executor=None,
               out: str | Path | None = None, frames: tuple = (0,), force: bool = False,
               progress: bool = False) -> Path:
    """Run ``stages`` on a dataset in order through :mod:`mocaplab.stages`; write a report.

    The stages resume (a stage whose inputs and config are unchanged returns
    its saved report).  Without ``explicit`` (every stage by default),
    calibration is skipped when the dataset brings a rig and no bar
    recording, and fitting when there is no ``clicks.json``.  The report
    (``out``, default ``DATASET/report/index.html``) has each stage's own
    figures (:func:`stage_figures`), a picture per stage and the exports.

    Raises
    ------
    ConfigError
        For an unknown stage.
    DatasetError
        When a stage produces nothing (no points, no trajectories), naming it
        and why; the report is written first.
    """
    from .errors import ConfigError
    from .stages import (
        CalibrationStageConfig,
        FittingStageConfig,
        SurfaceStageConfig,
        TrackingStageConfig,
        run_calibration,
        run_fitting,
        run_surface,
        run_tracking,
    )

    unknown = [s for s in stages if s not in STAGES]
    if unknown or not stages:
        raise ConfigError(f"stages: expected some of {list(STAGES)}, got {list(stages)}")
    if not frames or any(isinstance(k, bool) or not isinstance(k, int | np.integer)
                         for k in frames):
        raise ConfigError(f"frames: expected whole frame numbers, got {frames!r}")
    ds = dataset if isinstance(dataset, Dataset) else Dataset(dataset)
    meta = ds.load_meta()
    chosen = [s for s in STAGES if s in stages]
    if not explicit:
        if "calibration" in chosen and meta.calibration_count == 0 and ds.has_rig():
            print("calibration: the dataset brings rig.json and no bar recording; not "
                  "calibrated", flush=True)
            chosen.remove("calibration")
        if "fitting" in chosen and not (ds.root / "clicks.json").is_file():
            print("fitting: no clicks.json (click the key joints in one frame with "
                  "mocaplab.widgets.JointPlacer); not fitted", flush=True)
            chosen.remove("fitting")
    report_dir = Path(out) if out is not None else ds.root / "report"
    empty = None
    for stage in chosen:
        t0 = time.perf_counter()
        print(f"{stage} ...", flush=True)
        if stage == "calibration":
            rep = run_calibration(ds, CalibrationStageConfig(force=force))
            said = f"sigma0 {rep['sigma0']:.3f}, {rep['positions_used']} bar positions"
        elif stage == "surface":
            rep = run_surface(ds, SurfaceStageConfig(frames=tuple(int(k) for k in frames),
                                                     force=force), executor=executor,
                              progress=progress)
            points = [f["points"] for f in rep["frames"]]
            said = ", ".join(f"frame {f['frame']}: {f['points']} points" for f in rep["frames"])
            if not all(points):
                bad = [f for f in rep["frames"] if not f["points"]]
                why = "; ".join(bad[0].get("warnings") or []) or "nothing matched"
                empty = (f"surface: no points measured in frame {bad[0]['frame']} ({why})")
        elif stage == "tracking":
            rep = run_tracking(ds, TrackingStageConfig(start=int(frames[0]), force=force),
                               executor=executor, progress=progress)
            alive = (rep.get("survival_filtered") or [0.0])
            said = f"{rep['points']} trajectories, {100 * alive[-1]:.0f} % to the last frame"
            if not rep["points"] or not any(alive):
                why = "; ".join(rep.get("warnings") or []) or "every trajectory was lost"
                empty = f"tracking: no trajectories ({why})"
        else:
            rep = run_fitting(ds, FittingStageConfig(force=force), executor=executor,
                              progress=progress)
            said = f"{len(rep['per_frame'])} frames fitted"
            if not rep["per_frame"]:
                empty = "fitting: no frame was fitted"
        print(f"  {said} ({time.perf_counter() - t0:.1f} s)", flush=True)
        for w in rep.get("warnings") or []:
            print(f"  warning: {w}", flush=True)
        if empty:
            break
    page = summary_page(ds, report_dir, title=f"mocaplab run: {meta.name}",
                        intro="The stages' own figures: precision, coverage, survival and fit "
                        "residuals (no truth).", truth=False)
    atomic_write_text(report_dir / "index.html", page)
    if empty:
        raise DatasetError(f"{empty}; the stages after it were not run; report: "
                           f"{report_dir / 'index.html'}")
    return report_dir / "index.html"


# --------------------------------------------------------------------------------------------
# The summary page: figures per stage, a picture per stage, the notebooks and the exports
# --------------------------------------------------------------------------------------------

SEPARATE_BENCH = {
    "calibration": [("aniposelib 0.7.2 bundle_adjust_iter: check 3-D RMS", "5.79 mm",
                     "0.234 mm", "ours lower", "calib")],
    "tracking": [("OpenCV pyramidal LK: RMS 3-D error of all kept positions", "2009 mm",
                  "6.6 mm", "ours <= 0.5x the peer's", "track"),
                 ("OpenCV pyramidal LK: survival of the points that stay visible", "0.91",
                  "0.55", ">= 0.85", "track")],
}
"""Peers' figures the demo does not measure itself, as the README's tables give them from a
separate ``mocaplab bench STAGE`` run on the default studio: (figure, peer, ours in that run,
goal, benchmark)."""


def stage_figures(dataset) -> dict[str, list]:
    """The figures of every stage that has a report, without any truth (precision, coverage,
    survival, fit residuals), as :class:`~mocaplab.bench.figures.Figure` lists by stage."""
    from .bench.figures import Figure

    out: dict[str, list] = {}
    rep = _report(dataset, "calibration")
    if rep is not None:
        rms = rep.get("reprojection_rms_px") or {}
        out["calibration"] = [
            Figure("sigma0", rep.get("sigma0"), "", "0.8-1.2",
                   note="a-posteriori over a-priori image sigma (variance component estimate)"),
            Figure("reprojection_rms_px_max", max(rms.values()) if rms else None, "px",
                   note=", ".join(f"{k} {v:.4f}" for k, v in rms.items())),
            Figure("wand_score", rep.get("wand_score"), "%",
                   note="100 x std / mean of the adjusted bar lengths"),
            Figure("bar_positions_used", rep.get("positions_used"), ""),
            Figure("rejected_observations", rep.get("rejected_observations"), ""),
        ]
    rep = _report(dataset, "surface")
    if rep is not None:
        figs = []
        for f in rep.get("frames", []):
            k = f["frame"]
            share = _mask_share(dataset, k, f["points"])
            figs += [Figure(f"frame{k}_points", f["points"], "",
                            note=f"{f.get('seeds')} seeds"),
                     Figure(f"frame{k}_mask_coverage", share, "",
                            note="points over the person's mask pixels in the template camera"),
                     Figure(f"frame{k}_triplet_fraction", f.get("triplets"), ""),
                     Figure(f"frame{k}_median_residual_px", f.get("median_residual_px"), "px"),
                     Figure(f"frame{k}_median_sigma0", f.get("median_sigma0"), "")]
        out["surface"] = figs
    rep = _report(dataset, "tracking")
    if rep is not None:
        surv, kept = rep.get("survival") or [None], rep.get("survival_filtered") or [None]
        filt = rep.get("filters", {})
        out["tracking"] = [
            Figure("trajectories", rep.get("points"), "",
                   note=f"frames {rep['frames'][0]}..{rep['frames'][1] - 1}"),
            Figure("survival_last_frame", surv[-1], "", note="share of the start frame's points"),
            Figure("survival_last_frame_filtered", kept[-1], "", note="after the filters"),
            Figure("median_sigma_mm", rep.get("median_sigma_mm"), "mm",
                   note="predicted 3-D precision of the kept positions"),
            Figure("removed_by_filters", sum(v for k, v in filt.items() if k.endswith("removed")),
                   "", note=", ".join(f"{k} {v}" for k, v in filt.items() if v)),
        ]
    rep = _report(dataset, "fitting")
    if rep is not None:
        per = rep.get("per_frame", [])
        body = rep.get("body_fit", {})
        res = body.get("residuals", {})
        out["fitting"] = [
            Figure("frames", len(per), "", note=f"clicked frame {rep.get('clicked_frame')}"),
            Figure("frames_converged_fraction",
                   (sum(f["success"] for f in per) / len(per)) if per else None, ""),
            *[Figure(f"body_fit_{name}_rms_sigma", r.get("rms_sigma"), "sigma",
                     note=f"{r.get('count')} observations")
              for name, r in res.items() if isinstance(r, dict)],
            Figure("body_fit_outliers", body.get("outliers"), ""),
            Figure("sequence_seconds", rep.get("seconds"), "s"),
        ]
    return out


def _report(dataset, stage: str) -> dict | None:
    try:
        return dataset.load_report(stage)
    except DatasetError:
        return None


def _mask_share(dataset, k: int, points: int) -> float | None:
    try:
        mask = dataset.load_result("surface", f"frame{k:06d}").get("mask")
    except DatasetError:
        return None
    if mask is None or mask.ndim != 2 or not mask.any():
        return None
    return points / float(mask.sum())


def _world_from_rig(truth, meta):
    """The calibrated rig's frame (the center camera's) to the studio's world frame (ground at
    z = 0): the true pose of the center camera, ``x_world = (x - t) @ R``."""
    from .camera import default_template

    centre = truth.rig[meta.cameras[default_template(len(meta.cameras))]]
    return lambda x: (np.asarray(x) - centre.t) @ centre.R


def truth_figures(dataset, *, peers: bool = True) -> dict[str, list]:
    """The figures of the stages' saved results against the studio's truth, by stage.

    The stages ran on the calibrated rig, whose frame is the center camera's;
    results are moved into the studio's frame with the true pose of that
    camera before they are compared.  Goals are the benchmarks' (see
    :mod:`mocaplab.bench`).  With ``peers``, OpenCV's StereoSGBM is run on the
    same frame and rig beside the surface.
    """
    from data_synth import StudioTruth

    from .bench.figures import Figure
    from .evaluate import camera_error

    truth = StudioTruth.load(dataset)
    meta = truth.meta
    to_world = _world_from_rig(truth, meta)
    out: dict[str, list] = {}
    if dataset.has_rig():
        rig = dataset.load_rig()
        errs = [camera_error(est, truth.rig[est.name]) for est in rig]
        out["calibration"] = [
            Figure("focal_error_pct_max", max(e.focal_pct for e in errs), "%", "<= 0.1"),
            Figure("principal_point_error_px_max",
                   max(float(np.abs(e.principal_point_px).max()) for e in errs), "px", "<= 0.5"),
            Figure("distortion_difference_rms_px_max", max(e.distortion_rms_px for e in errs),
                   "px", "<= 0.1", note="the lens models' difference over the image"),
        ]
    if dataset.has_arrays("results/surface/frame000000"):
        out["surface"] = _surface_truth(dataset, truth, to_world, peers)
    if dataset.has_arrays("results/tracking/trajectories"):
        out["tracking"] = _tracking_truth(dataset, truth, to_world)
    if dataset.has_arrays("results/fitting/motion"):
        out["fitting"] = _fitting_truth(dataset, truth, to_world)
    return out


def _seen_by_every_camera(truth, src) -> np.ndarray:
    """(H, W) the template view's body pixels whose surface point every camera sees: the
    pixels a surface can be measured at, as the surface benchmark counts them."""
    from data_synth.truth import ViewKey

    body = truth.body_mask(src)
    ys, xs = np.nonzero(body)
    xy = np.stack([xs, ys], 1).astype(np.float64)
    seen = np.ones(len(xy), bool)
    for name in truth.meta.cameras:
        if name != src.camera:
            seen &= truth.correspond(src, xy, ViewKey(name, src.frame, src.parity)).visible
    out = np.zeros_like(body, dtype=bool)
    out[ys[seen], xs[seen]] = True
    return out


FALSE_TRAJECTORY_M = 0.02
"""A trajectory is false where it is farther than this from its true surface point in some
frame (the tracking benchmark's rule)."""


def _surface_truth(dataset, truth, to_world, peers: bool) -> list:
    from .bench.figures import Figure
    from .camera import default_template
    from .evaluate import coverage, distance_summary
    from .surface import Cloud

    meta = truth.meta
    cloud = Cloud.from_arrays(dataset.load_result("surface", "frame000000"))
    parity = meta.parity if meta.interlaced else 0
    tpl = default_template(len(meta.cameras))
    from .bench.data import processed_view

    src = processed_view(meta, meta.cameras[tpl])
    d = truth.distance_to_mesh(to_world(cloud.xyz), 0, parity)
    s = distance_summary(d)
    peer = {}
    if peers and len(meta.cameras) >= 2:
        from .bench.peers import sgbm_cloud
        from .evaluate import on_mask

        rig = dataset.load_field_rig()
        fields = [np.asarray(f) for f in dataset.fields_at(0)]
        sg = sgbm_cloud(rig, fields, 0, tpl)
        body = _seen_by_every_camera(truth, src)
        sg = sg[on_mask(body, rig[tpl].project(sg))]
        ps = distance_summary(truth.distance_to_mesh(to_world(sg), 0, parity))
        peer = {"rms": {"name": "opencv_sgbm", "value": 1e3 * ps.rms},
                "median": {"name": "opencv_sgbm", "value": 1e3 * ps.median},
                "outliers": {"name": "opencv_sgbm", "value": ps.outlier_fraction}}
        all3 = body
    else:
        all3 = _seen_by_every_camera(truth, src)
    return [
        Figure("points", len(cloud), "", note="frame 0, the calibrated rig"),
        Figure("coverage", coverage(all3, cloud.xy[tpl]), "", ">= 0.9",
               note="of the body pixels every camera sees"),
        Figure("rms_to_truth_mm", 1e3 * s.rms, "mm", "<= 1.5", peer=peer.get("rms")),
        Figure("median_to_truth_mm", 1e3 * s.median, "mm", peer=peer.get("median")),
        Figure("outliers_10mm_fraction", s.outlier_fraction, "", "<= 0.005",
               peer=peer.get("outliers")),
    ]


VISIBILITY_POINTS = 3000
"""About how many trajectories the demo checks for true visibility (a regular subset, in every
fifth frame and the last: the truth's visibility lookups are the slow part)."""


def _tracking_truth(dataset, truth, to_world) -> list:
    from .bench.data import processed_view
    from .bench.figures import Figure
    from .camera import default_template
    from .tracking import Trajectories

    meta = truth.meta
    parity = meta.parity if meta.interlaced else 0
    traj = Trajectories.from_arrays(dataset.load_result("tracking", "trajectories"))
    kept = Trajectories.from_arrays(dataset.load_result("tracking", "filtered"))
    tpl = default_template(len(meta.cameras))
    rows = np.asarray(traj.frames).astype(int)
    started = np.isfinite(traj.xy[0, tpl]).all(1)   # the start frame's own points
    xy0 = np.where(started[:, None], traj.xy[0, tpl], 0.0)
    src = processed_view(meta, tpl, int(rows[0]))
    tri, bary, _ = truth.surface_points(src, xy0)
    true_xyz = np.stack([truth.pose_surface_points(tri, bary, int(k), parity) for k in rows])
    err_kept = np.linalg.norm(to_world(kept.xyz) - true_xyz, axis=-1)
    err_kept[:, ~started] = np.nan
    step = max(1, len(traj) // VISIBILITY_POINTS)
    pick = np.nonzero(started)[0][::step]
    vis = np.ones(len(pick), bool)
    for k in sorted({*rows[::5].tolist(), int(rows[-1])}):
        for c in range(len(meta.cameras)):
            vis &= truth.correspond(src, xy0[pick], processed_view(meta, c, int(k))).visible
    alive = np.isfinite(kept.xyz[-1, :, 0])
    e = err_kept[np.isfinite(err_kept)]
    worst = np.nanmax(np.where(np.isfinite(err_kept), err_kept, 0.0), axis=0)
    false_after = (worst > FALSE_TRAJECTORY_M) & kept.tracked.any(0) & started
    checked = (f"{len(pick)} points checked" if step == 1 else
               f"one point in {step} checked, {len(pick)}")
    return [
        Figure("survival_visible_sampled", float(alive[pick[vis]].mean()) if vis.any() else None,
               "", note=f"after the filters, of the {int(vis.sum())} points whose surface point "
               f"is visible in every camera in every fifth frame and the last ({checked}); "
               "mocaplab bench track's survival_visible (goal >= 0.85) checks every frame"),
        Figure("survival_all", float(alive[started].mean()) if started.any() else None, ""),
        Figure("rms_3d_mm", 1e3 * float(np.sqrt(np.mean(e ** 2))) if len(e) else None, "mm",
               "<= 2", note="all kept positions"),
        Figure("median_3d_mm", 1e3 * float(np.median(e)) if len(e) else None, "mm"),
        Figure("false_after_filters", float(false_after.sum() / max(started.sum(), 1)), "",
               "<= 0.005", note="off by more than 20 mm in some frame"),
    ]


def _fitting_truth(dataset, truth, to_world) -> list:
    from .bench.figures import Figure
    from .bench.fit import SAGITTAL
    from .body.model import default_model
    from .fitting import BodyState

    meta = truth.meta
    saved = dataset.load_result("fitting", "motion")
    st = BodyState.from_arrays(saved)
    W = np.asarray(saved["world_from_fit"])
    frames = np.asarray(saved["frames"]).astype(int)
    model = default_model()
    sk = model.skeleton
    column = truth.time_index(meta.parity)
    nodes = [p.node for p in sk.parts]
    J = to_world(sk.joint_positions(st.theta, st.scales)[:, nodes] @ W.T)
    err = np.linalg.norm(J - truth.joints[frames, column][:, nodes], axis=-1)
    lengths = 1e3 * np.abs(sk.bone_lengths(st.scales) - sk.bone_lengths(truth.scales))
    sag = [sk.dof_index(n) for n in SAGITTAL]
    ang = np.rad2deg(np.abs(st.theta[:, sag] - truth.states[frames, column][:, sag]))
    return [
        Figure("mpjpe_mm", 1e3 * float(err.mean()), "mm", "<= 15",
               note=f"{len(nodes)} joints over {len(frames)} frames"),
        Figure("limb_length_mae_mm", float(lengths.mean()), "mm", "<= 5",
               note=f"worst {sk.part_names[int(np.argmax(lengths))]} {lengths.max():.0f} mm"),
        Figure("sagittal_angle_mae_deg", float(ang.mean()), "deg", "<= 3",
               note="hips, knees, elbows"),
    ]


def stage_pictures(dataset, folder: Path, *, truth=None) -> dict[str, str]:
    """One PNG per stage with results, in ``folder``; returns their names by stage.

    With the studio's ``truth``, 3-D results are drawn in its world frame
    (ground at z = 0), else in the calibrated rig's (the center camera's).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure as MplFigure

    folder.mkdir(parents=True, exist_ok=True)
    meta = dataset.load_meta()
    to_world = _world_from_rig(truth, meta) if truth is not None else (lambda x: np.asarray(x))
    frame = "world frame, ground at z = 0" if truth is not None else "the center camera's frame"
    out = {}

    def save(fig, stage):
        fig.tight_layout()
        fig.savefig(folder / f"{stage}.png", dpi=90)
        out[stage] = f"{folder.name}/{stage}.png"

    def centres(rig):
        return to_world(np.array([c.centre for c in rig]))

    up = 2 if truth is not None else 1      # the vertical axis of the frame drawn
    if dataset.has_rig() and dataset.has_arrays("results/calibration/observations"):
        rig = dataset.load_rig()
        pts = dataset.load_result("calibration", "observations")["points"]
        pts = to_world(pts[np.isfinite(pts).all(axis=(1, 2))])
        fig = MplFigure(figsize=(9, 3.6))
        for i, (a, b, title) in enumerate(((0, 1, "from above"), (0, up, "from the front"))):
            ax = fig.add_subplot(1, 2, i + 1)
            for p in pts:
                ax.plot(p[:, a], p[:, b], "-", color="#d62728", lw=0.6)
            c = centres(rig)
            ax.plot(c[:, a], c[:, b], "s", color="#1f77b4")
            for cam, xyz in zip(rig, c, strict=True):
                ax.annotate(cam.name, xyz[[a, b]], xytext=(4, 4), textcoords="offset points")
            ax.set_aspect("equal", adjustable="datalim")
            ax.margins(0.15)
            ax.set_xlabel("xyz"[a] + " (m)")
            ax.set_ylabel("xyz"[b] + " (m)")
            if truth is None and b == 1:
                ax.invert_yaxis()
            ax.set_title(f"cameras and bar positions, {title}", fontsize=9)
        save(fig, "calibration")
    rep = _report(dataset, "surface")
    if rep and rep.get("frames"):
        from .surface import Cloud

        k = rep["frames"][0]["frame"]
        cloud = Cloud.from_arrays(dataset.load_result("surface", f"frame{k:06d}"))
        xyz = to_world(cloud.xyz)
        fig = MplFigure(figsize=(9, 4.2))
        for i, (a, b, title) in enumerate(((0, up, "front"), (1 if up == 2 else 2, up, "side"))):
            ax = fig.add_subplot(1, 2, i + 1)
            step = max(1, len(xyz) // 20000)
            ax.scatter(xyz[::step, a], xyz[::step, b], s=0.3, c=cloud.grey[::step], cmap="gray",
                       vmin=0, vmax=255)
            ax.set_aspect("equal", adjustable="datalim")
            if truth is None:
                ax.invert_yaxis()
            ax.set_xlabel("xyz"[a] + " (m)")
            ax.set_ylabel("xyz"[b] + " (m)")
            ax.set_title(f"frame {k}: {len(cloud)} points, {title} ({frame})", fontsize=9)
        save(fig, "surface")
    rep = _report(dataset, "tracking")
    if rep and rep.get("survival"):
        fig = MplFigure(figsize=(7, 3))
        ax = fig.add_subplot(1, 1, 1)
        x = np.arange(rep["frames"][0], rep["frames"][0] + len(rep["survival"]))
        ax.plot(x, rep["survival"], label="as tracked")
        ax.plot(x, rep["survival_filtered"], label="after the filters")
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("frame")
        ax.set_ylabel("share of the start points")
        ax.legend()
        ax.set_title("Survival of the tracked points", fontsize=9)
        save(fig, "tracking")
    rep = _report(dataset, "fitting")
    if rep and dataset.has_arrays("results/fitting/motion"):
        from .body.model import default_model
        from .fitting import BodyState
        from .viz import bone_polyline

        saved = dataset.load_result("fitting", "motion")
        st = BodyState.from_arrays(saved)
        W = np.asarray(saved["world_from_fit"])
        sk = default_model().skeleton
        fig = MplFigure(figsize=(9, 3.6))
        ax = fig.add_subplot(1, 1, 1)
        T = len(st.theta)
        for i in range(0, T, max(1, T // 6)):
            line = to_world(bone_polyline(sk, st.theta[i], st.scales) @ W.T)
            ax.plot(line[:, 0], line[:, up], "-", lw=1.2, color=matplotlib.cm.viridis(i / T))
        ax.set_aspect("equal", adjustable="datalim")
        if truth is None:
            ax.invert_yaxis()
        ax.set_xlabel("x (m)")
        ax.set_ylabel("xyz"[up] + " (m)")
        ax.set_title(f"The fitted skeleton every few frames, from the front ({frame})", fontsize=9)
        save(fig, "fitting")
    return out


def _figure_rows(figs, *, truth: bool) -> str:
    def fmt(v):
        if v is None:
            return "n/a"
        if isinstance(v, float):
            return f"{v:.4g}" if v == 0 or 1e-3 <= abs(v) < 1e5 else f"{v:.3e}"
        return html.escape(str(v))

    rows = []
    for f in figs:
        d = f.to_dict()
        met = d.get("met")
        status = "" if met is None else ("met" if met else "<b>not met</b>")
        peer = d.get("peer")
        peer_txt = f"{html.escape(peer['name'])}: {fmt(peer['value'])}" if peer else ""
        rows.append(f"<tr><td>{html.escape(d['name'])}</td><td>{fmt(d['value'])} "
                    f"{html.escape(d.get('unit') or '')}</td>"
                    f"<td>{html.escape(d.get('goal') or '')}</td><td>{status}</td>"
                    + (f"<td>{peer_txt}</td>" if truth else "")
                    + f"<td>{html.escape(d.get('note') or '')}</td></tr>")
    head = ("<tr><th>figure</th><th>value</th><th>goal</th><th></th>"
            + ("<th>peer, same data</th>" if truth else "") + "<th>note</th></tr>")
    return f"<table>{head}{''.join(rows)}</table>"


_STYLE = ("<style>body{font-family:sans-serif;max-width:1100px;margin:1em auto;padding:0 1em}"
          "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;"
          "padding:3px 6px;font-size:90%;text-align:left}img{max-width:100%}"
          "h2{border-bottom:1px solid #ddd;margin-top:1.5em}</style>")


def summary_page(dataset, report: Path, *, title: str, intro: str, notebooks=(),
                 truth: bool = False, peers: bool = True) -> str:
    """The report's ``index.html``: per stage, its figures (against the studio's truth when
    ``truth``), a picture, and beneath them the notebooks and the exports."""
    meta = dataset.load_meta()
    studio = None
    measured = truth_figures(dataset, peers=peers) if truth else {}
    if truth:
        from data_synth import StudioTruth

        studio = StudioTruth.load(dataset)
    own = stage_figures(dataset)
    pictures = stage_pictures(dataset, report / "figures", truth=studio)
    parts = [f"<!doctype html><meta charset='utf-8'><title>{html.escape(title)}</title>{_STYLE}",
             f"<h1>{html.escape(title)}</h1><p>{intro}</p>",
             f"<p>Dataset <b>{html.escape(meta.name)}</b>: {len(meta.cameras)} cameras "
             f"({html.escape(', '.join(meta.cameras))}), {meta.frame_count} frames of "
             f"{meta.image_size[0]}x{meta.image_size[1]} at {meta.fps:g} fps, "
             f"{'interlaced' if meta.interlaced else 'progressive'}.</p>"]
    for stage in STAGES:
        if stage not in own and stage not in measured:
            continue
        parts.append(f"<h2 id='{stage}'>{html.escape(STAGE_TITLES[stage])}</h2>")
        if stage in measured:
            parts.append("<p>Against the studio's truth (the stage's own results in this "
                         "dataset; goals of <code>mocaplab bench</code>):</p>")
            parts.append(_figure_rows(measured[stage], truth=True))
            extra = SEPARATE_BENCH.get(stage, [])
            if extra:
                parts.append("<p>Peers not run here: figures of a separate <code>mocaplab bench"
                             "</code> run on the default studio, as the README gives them:</p>"
                             "<table><tr><th>figure</th><th>peer</th><th>ours, that run</th>"
                             "<th>goal</th><th>command</th></tr>" + "".join(
                                 f"<tr><td>{html.escape(a)}</td><td>{html.escape(b)}</td>"
                                 f"<td>{html.escape(c)}</td><td>{html.escape(g)}</td>"
                                 f"<td><code>mocaplab bench {s}</code></td></tr>"
                                 for a, b, c, g, s in extra) + "</table>")
        if stage in own:
            parts.append("<p>From the stage's report (no truth needed):</p>")
            parts.append(_figure_rows(own[stage], truth=False))
            rep = _report(dataset, stage) or {}
            warned, expected = rep.get("warnings") or [], []
            if stage == "calibration":
                warned, expected = correlation_warnings(warned, rep.get("parameters") or {})
            if warned:
                parts.append("<p>Warnings:</p><ul>" + "".join(
                    f"<li>{html.escape(str(w))}</li>" for w in warned) + "</ul>")
            if expected:
                pairs = "; ".join(w.split(" between ", 1)[1].split(":", 1)[0] for w in expected)
                parts.append(f"<p>{len(expected)} high correlations between parameters that are "
                             "precise nonetheless, as expected for a rig calibrated from a bar "
                             f"(nothing to do; see the calibration notebook): "
                             f"{html.escape(pairs)}.</p>")
        if stage in pictures:
            parts.append(f"<p><img src='{html.escape(pictures[stage])}' alt='{stage}'></p>")
    if notebooks:
        parts.append("<h2 id='notebooks'>Notebooks</h2><table><tr><th>notebook</th><th>time</th>"
                     "<th>status</th></tr>" + "".join(
                         f"<tr><td><a href='{html.escape(r['html'])}'>{html.escape(r['notebook'])}"
                         f"</a></td><td>{r['seconds']} s</td><td>"
                         f"{'ok' if r['error'] is None else html.escape(r['error'])}</td></tr>"
                         for r in notebooks) + "</table>")
    exports = sorted(p for p in (dataset.root / "exports").rglob("*") if p.is_file()) \
        if (dataset.root / "exports").is_dir() else []
    if exports:
        rel = os.path.relpath(dataset.root / "exports", report)
        shown = [p for p in exports if "meshes" not in p.parts]
        meshes = len(exports) - len(shown)
        parts.append("<h2 id='exports'>Exports</h2><ul>" + "".join(
            f"<li><a href='{html.escape(Path(rel, p.relative_to(dataset.root / 'exports')).as_posix())}'>"
            f"{html.escape(p.relative_to(dataset.root / 'exports').as_posix())}</a> "
            f"({p.stat().st_size / 1e3:.0f} kB)</li>" for p in shown)
            + (f"<li>{meshes} meshes in <a href='{html.escape(Path(rel, 'fitting', 'meshes').as_posix())}/'>"
               "fitting/meshes/</a></li>" if meshes else "") + "</ul>")
    return "".join(parts)
