"""``mocaplab bench loading``: memory and time of reading a recording, and decode speed.

Every measurement runs in a fresh Python process, so that its peak resident
memory (its high-water mark, :func:`~mocaplab.bench.memory.high_water_bytes`,
less the process's size after its imports) is its own: what it holds,
OpenCV's decoders included.  (``getrusage``'s ``ru_maxrss`` would not do: a
child's counts its parent's size at the fork, 2.7 GB in ``bench all``.)

- one frame of every camera (:meth:`~mocaplab.dataset.Dataset.frames_at`)
  against the whole sequence (:meth:`~mocaplab.dataset.Dataset.load_frames`),
  each beside the size of the grey pixels it returns;
- the background model of the template camera (computed, then kept) and a
  foreground mask with it kept;
- the surface stage for one frame (the true rig, the default configuration),
  which reads that frame and the template camera's kept background model;
- decoding the same videos (each camera's frames written once as colour
  MJPG) to grey by :class:`~mocaplab.dataset.FrameSource` and by plain
  OpenCV (``cv2.VideoCapture.read`` and ``cv2.cvtColor``), best of two.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from ..camera import default_template
from ..dataset import Dataset
from .data import default_dataset
from .figures import Figure
from .memory import high_water_bytes, reset_high_water, resident_bytes

__all__ = ["bench_loading"]

_MB = 1e6


def _child(what: str, root: str, arg: str) -> dict:
    """One measurement (run as ``python -m mocaplab.bench.loading WHAT ROOT ARG``)."""
    import time

    import cv2

    from ..dataset import FrameSource
    from ..stages import SurfaceStageConfig, run_surface

    ds = Dataset(root)
    ds.load_meta()
    reset_high_water()
    base = resident_bytes()
    t0 = time.perf_counter()
    nbytes, frames = 0, 0
    if what == "frame":
        imgs = ds.frames_at(int(arg))
        nbytes = sum(a.nbytes for a in imgs)
    elif what == "sequence":
        nbytes = ds.load_frames().nbytes
    elif what == "background":  # the model of one camera, then one frame's mask with it kept
        cam = ds.load_meta().cameras[int(arg)]
        nbytes = ds.background(cam).nbytes
        seconds = time.perf_counter() - t0
        t1 = time.perf_counter()
        ds.foreground_mask(cam, 0)
        peak = high_water_bytes()
        return {"seconds": seconds, "peak_bytes": max(0, peak - base), "nbytes": nbytes,
                "mask_seconds": time.perf_counter() - t1}
    elif what == "surface":
        run_surface(ds, SurfaceStageConfig(frames=(int(arg),), ply=False, force=True))
    elif what in ("ours", "opencv"):
        for path in sorted(Path(arg).glob("*.avi")):
            if what == "ours":
                for img in FrameSource(path, cache=1):
                    nbytes += img.nbytes
                    frames += 1
            else:
                cap = cv2.VideoCapture(str(path))
                while True:
                    ok, bgr = cap.read()
                    if not ok:
                        break
                    nbytes += cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).nbytes
                    frames += 1
                cap.release()
    seconds = time.perf_counter() - t0
    peak = high_water_bytes()
    return {"seconds": seconds, "peak_bytes": max(0, peak - base), "nbytes": nbytes,
            "frames": frames}


def _run(what: str, root: Path, arg: str = "") -> dict:
    env = dict(os.environ)
    here = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = here + os.pathsep + env.get("PYTHONPATH", "")
    done = subprocess.run([sys.executable, "-m", "mocaplab.bench.loading", what, str(root), arg],
                          capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"bench loading {what}: {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _videos(ds: Dataset, out: Path) -> None:
    """Each camera's frames as a colour MJPG video in ``out``, written frame by frame."""
    import cv2

    meta = ds.load_meta()
    for cam in meta.cameras:
        src = ds.source(cam)
        w, h = src.size
        writer = cv2.VideoWriter(str(out / f"{cam}.avi"), cv2.VideoWriter_fourcc(*"MJPG"),
                                 meta.fps, (w, h), isColor=True)
        for img in src:
            writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        writer.release()
    ds.close()


def _surface_copy(ds: Dataset, out: Path) -> Path:
    """A dataset that refers to ``ds``'s frames (and holds its true rig as rig.json)."""
    from dataclasses import replace

    meta = ds.load_meta()
    files = {"frames": {c: str(ds.camera_path(c).resolve()) for c in meta.cameras}}
    copy = Dataset(out / "surface")
    copy.save_meta(replace(meta, files=files, calibration_count=0))
    if ds.has_rig("truth/rig.json"):
        copy.save_rig(ds.load_rig("truth/rig.json"))
    return copy.root


def bench_loading(dataset: Dataset | None = None) -> list[Figure]:
    ds = dataset if dataset is not None else default_dataset(progress=False)
    meta = ds.load_meta()
    root = ds.root
    one = _run("frame", root, str(meta.frame_count // 2))
    seq = _run("sequence", root)
    figs = [
        Figure("one_frame_all_cameras_s", one["seconds"], "s"),
        Figure("one_frame_all_cameras_peak_mb", one["peak_bytes"] / _MB, "MB",
               f"<= {4 * one['nbytes'] / _MB + 16:.1f}",
               note=f"4x its {one['nbytes'] / _MB:.1f} MB of grey pixels, and 16 MB"),
        Figure("one_frame_all_cameras_pixels_mb", one["nbytes"] / _MB, "MB"),
        Figure("whole_sequence_s", seq["seconds"], "s"),
        Figure("whole_sequence_peak_mb", seq["peak_bytes"] / _MB, "MB",
               f"<= {1.25 * seq['nbytes'] / _MB + 16:.0f}",
               note=f"1.25x its {seq['nbytes'] / _MB:.0f} MB of grey pixels, and 16 MB"),
        Figure("whole_sequence_pixels_mb", seq["nbytes"] / _MB, "MB"),
    ]
    with tempfile.TemporaryDirectory(prefix="mocaplab-bench-") as tmp:
        tmp = Path(tmp)
        _videos(ds, tmp)
        runs = {"opencv": [], "ours": []}
        for _ in range(2):  # alternating, so that both see the same load of the machine
            for w in runs:
                runs[w].append(_run(w, root, str(tmp)))
        best = {w: min(r["seconds"] for r in rs) for w, rs in runs.items()}
        n = runs["ours"][0]["frames"]
        ok = n == runs["opencv"][0]["frames"] and n > 0
        figs += [
            Figure("decode_grey_fps", n / best["ours"] if ok else None, "frames/s",
                   peer={"name": "opencv_read_cvtcolor", "value": round(n / best["opencv"], 1)},
                   note=f"{n} colour MJPG frames, every camera"),
            Figure("decode_grey_speed_vs_opencv", best["opencv"] / best["ours"] if ok else None,
                   "", ">= 0.9", note="ours / plain OpenCV, frames per second"),
        ]
        copy = _surface_copy(ds, tmp)
        tpl = str(default_template(len(meta.cameras)))
        bg = _run("background", copy, tpl)
        figs += [Figure("background_model_s", bg["seconds"], "s",
                        note=f"median of {min(meta.frame_count, Dataset.background_frames)} "
                             "processed images of the template camera, kept for every later "
                             "call"),
                 Figure("background_model_peak_mb", bg["peak_bytes"] / _MB, "MB",
                        note="holds the images the median is taken of"),
                 Figure("foreground_mask_kept_model_s", bg["mask_seconds"], "s")]
        if ds.has_rig("truth/rig.json"):
            surf = _run("surface", copy, str(meta.frame_count // 2))
            figs += [Figure("surface_one_frame_s", surf["seconds"], "s"),
                     Figure("surface_one_frame_peak_mb", surf["peak_bytes"] / _MB, "MB",
                            note=f"one frame's grey pixels: {one['nbytes'] / _MB:.1f} MB; "
                                 f"the sequence's {seq['nbytes'] / _MB:.0f} MB")]
    return figs


if __name__ == "__main__":
    print(json.dumps(_child(*sys.argv[1:4])))
