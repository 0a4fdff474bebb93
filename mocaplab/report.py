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
from pathlib import Path

from .dataset import Dataset, atomic_write_text
from .errors import DatasetError

__all__ = ["notebooks_dir", "poll_in_slices", "run_demo", "run_notebook"]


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


def run_notebook(path: Path, out_dir: Path, env: dict[str, str], *, timeout: int = 900) -> dict:
    """Execute one notebook with ``env`` set; write ``<name>.ipynb`` and ``<name>.html``.

    A cell that errors or runs longer than ``timeout`` seconds stops the
    notebook; the returned ``error`` names the cell.  While a cell runs, a
    line every ``HEARTBEAT_S`` seconds says which one.
    """
    try:
        import nbformat
        from nbclient.exceptions import CellExecutionError, CellTimeoutError
        from nbconvert import HTMLExporter
    except ImportError:
        raise _missing("nbclient/nbconvert") from None
    nb = nbformat.read(path, as_version=4)
    out_dir.mkdir(parents=True, exist_ok=True)
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    t0 = time.perf_counter()
    error = None
    code_cells = sum(c.cell_type == "code" for c in nb.cells)
    try:
        with _Heartbeat(path.name, len(nb.cells)) as beat:
            client = _client_class()(nb, timeout=timeout, kernel_name="python3",
                                     resources={"metadata": {"path": str(out_dir)}},
                                     on_cell_start=beat.cell_started)
            try:
                client.execute()
            except CellExecutionError as e:
                last = _ANSI.sub("", str(e)).strip().splitlines()[-1] if str(e) else "cell error"
                error = f"{beat.where()}: {last}"
            except CellTimeoutError:
                error = f"{beat.where()}: did not finish within {timeout} s"
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    seconds = time.perf_counter() - t0
    atomic_write_text(out_dir / path.name, nbformat.writes(nb))
    html_nb = nbformat.from_dict(nb)
    html_nb.metadata.pop("widgets", None)  # widgets cannot run in a static page
    body, _ = HTMLExporter().from_notebook_node(html_nb)
    atomic_write_text(out_dir / (path.stem + ".html"), _offline(body))
    return {"notebook": path.name, "html": path.stem + ".html", "seconds": round(seconds, 1),
            "cells": code_cells, "error": error}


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


def run_demo(out: Path, *, preset: str = "default", seed: int = 0, dataset: str | None = None,
             timeout: int = 900) -> Path:
    """Synthesize (or reuse) the dataset, execute the notebooks, write ``report/index.html``."""
    from data_synth import preset as make_preset
    from data_synth import synthesize
    from data_synth.studio import code_digest

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if dataset is None:
        cfg = make_preset(preset, seed=seed)
        ds_dir = out / "dataset"
        info = ds_dir / "truth" / "studio.json"
        have = json.loads(info.read_text()) if info.is_file() else {}
        if (have.get("digest"), have.get("code")) != (cfg.digest(), code_digest()):
            print(f"synthesizing the {preset} studio dataset into {ds_dir} ...", flush=True)
            synthesize(ds_dir, cfg, overwrite=True)
        ds = Dataset(ds_dir)
    else:
        ds = Dataset(dataset)
        ds.load_meta()
    report = out / "report"
    stamps_file = report / "stamps.json"
    stamps = json.loads(stamps_file.read_text()) if stamps_file.is_file() else {}
    results = []
    env = {"MOCAPLAB_DATASET": str(ds.root.resolve()), "MOCAPLAB_QUICK": "0",
           "MOCAPLAB_PROGRESS": "0"}
    for nb in sorted(notebooks_dir().glob("[0-9][0-9]_*.ipynb")):
        stamp = _stamp(nb, ds.root)
        prev = stamps.get(nb.name)
        if prev and prev["stamp"] == stamp and prev["error"] is None \
                and (report / prev["html"]).is_file():
            print(f"{nb.name}: up to date", flush=True)
            results.append(prev)
            continue
        print(f"executing {nb.name} ...", flush=True)
        r = run_notebook(nb, report, env, timeout=timeout)
        r["stamp"] = stamp
        print(f"  {r['seconds']} s" + (f", ERROR: {r['error']}" if r["error"] else ""), flush=True)
        results.append(r)
        stamps[nb.name] = r
        atomic_write_text(stamps_file, json.dumps(stamps, indent=2))
    rows = "\n".join(
        f"<tr><td><a href='{html.escape(r['html'])}'>{html.escape(r['notebook'])}</a></td>"
        f"<td>{r['seconds']} s</td><td>{'ok' if r['error'] is None else html.escape(r['error'])}"
        "</td></tr>" for r in results)
    meta = ds.load_meta()
    page = (f"<!doctype html><meta charset='utf-8'><title>mocaplab demo</title>"
            f"<h1>mocaplab demo</h1><p>Dataset <b>{html.escape(meta.name)}</b>: "
            f"{len(meta.cameras)} cameras, {meta.frame_count} frames, "
            f"{meta.image_size[0]}x{meta.image_size[1]}.</p>"
            f"<table border=1 cellpadding=4><tr><th>notebook</th><th>time</th><th>status</th></tr>"
            f"{rows}</table>")
    atomic_write_text(report / "index.html", page)
    failed = [r["notebook"] for r in results if r["error"]]
    if failed:
        raise DatasetError(f"notebooks failed: {failed}; see {report}")
    return report / "index.html"
