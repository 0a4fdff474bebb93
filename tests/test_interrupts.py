"""A run killed at any moment loses nothing: the rerun gives the same files and no temporary ones.

The studio's synthesis of a tiny config (one frame, 192 x 144 images, 20
bar positions: seconds) is run in a child process and killed with SIGKILL,
which no handler can catch, at random moments drawn from a seeded generator
over the length of an uninterrupted run.  After every kill the target folder
is either absent or a complete dataset identical to the reference; after the
last, a rerun completes it, and neither the work folders of the killed runs
(``<folder>.partial-*``, ``<folder>.old-*``) nor the temporary files of
atomic writes (``.<name>.*.tmp``, see ``mocaplab.dataset.atomic_write_bytes``)
are left anywhere.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from data_synth import preset, synthesize

KILLS = 20
TIMING_FIELDS = {"truth/studio.json": ("seconds",)}


def tiny():
    return preset("small").with_overrides({
        "name": "tiny",
        "motion": {"frames": 1},
        "bar": {"positions": 20},
        "cameras": {"width": 192, "image_height": 144, "focal": 225.0},
        "subject": {"texel_mm": 6.0, "mesh_edge_mm": 36.0},
        "render": {"supersample": 1},
    })


def synth_child(folder: str) -> None:
    synthesize(folder, tiny(), progress=False, overwrite=True)


def files(root: Path) -> dict[str, bytes]:
    """Every file below ``root`` by relative path, timing fields left out of JSON files."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            rel = p.relative_to(root).as_posix()
            data = p.read_bytes()
            if rel in TIMING_FIELDS:
                d = json.loads(data)
                for key in TIMING_FIELDS[rel]:
                    d.pop(key)
                data = json.dumps(d, sort_keys=True).encode()
            out[rel] = data
    return out


def temporary_files(root: Path) -> list[str]:
    return sorted(p.name for p in root.rglob("*")
                  if p.name.endswith(".tmp") or ".partial-" in p.name or ".old-" in p.name)


@pytest.mark.slow
def test_killed_synthesis_reruns_to_identical_files_and_leaves_no_temporary_ones(tmp_path):
    ref = tmp_path / "reference" / "ds"
    t0 = time.perf_counter()
    synthesize(ref, tiny(), progress=False)
    seconds = time.perf_counter() - t0
    want = files(ref)
    assert len(want) > 50 and "dataset.json" in want

    ctx = multiprocessing.get_context("forkserver")  # a clean, single-threaded parent per child
    ctx.set_forkserver_preload(["data_synth"])
    target = tmp_path / "runs" / "ds"
    rng = np.random.default_rng(20261216)
    kills, finished, moments = 0, 0, []
    while kills < KILLS:
        assert kills + finished < 3 * KILLS, "the runs end before they can be killed"
        child = ctx.Process(target=synth_child, args=(str(target),))
        child.start()
        moment = float(rng.uniform(0.0, 1.1 * seconds))
        child.join(moment)
        if child.exitcode is None:
            os.kill(child.pid, signal.SIGKILL)
            child.join()
        if child.exitcode == -signal.SIGKILL:
            kills += 1
            moments.append(moment)
        else:  # it ended before the kill reached it
            assert child.exitcode == 0
            finished += 1
        if target.exists():  # never half a dataset under the real name
            assert files(target) == want
    assert kills == KILLS and max(moments) > 0.5 * seconds  # the kills spread over the run

    synthesize(target, tiny(), progress=False, overwrite=True)
    assert files(target) == want
    assert temporary_files(tmp_path / "runs") == []
    assert not [p for p in (tmp_path / "runs").rglob("*.tmp")]


def synth_child_killed_at_publish(folder: str) -> None:
    import data_synth.studio as studio

    def killed(*args):
        os.kill(os.getpid(), signal.SIGKILL)

    studio._publish = killed  # the work folder is complete, its marker moved beside it
    synthesize(folder, tiny(), progress=False, overwrite=True)


@pytest.mark.slow
def test_a_run_killed_while_publishing_leaves_no_work_folder(tmp_path):
    kill_then_rerun(tmp_path, synth_child_killed_at_publish)
    assert temporary_files(tmp_path) == []


def kill_then_rerun(tmp_path: Path, child_target) -> None:
    """Run ``child_target(folder)`` in a child that kills itself, then synthesize there anew."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["data_synth"])
    target = tmp_path / "ds"
    child = ctx.Process(target=child_target, args=(str(target),))
    child.start()
    child.join()
    assert child.exitcode == -signal.SIGKILL
    synthesize(target, tiny(), progress=False, overwrite=True)


def synth_child_killed_removing_the_old_dataset(folder: str) -> None:
    import shutil

    rmtree = shutil.rmtree

    def killed(path, *args, **kwargs):
        if ".old-" in str(path):
            os.kill(os.getpid(), signal.SIGKILL)
        rmtree(path, *args, **kwargs)

    synthesize(folder, tiny(), progress=False)
    shutil.rmtree = killed  # the new dataset is in place, the old one half removed
    synthesize(folder, tiny(), progress=False, overwrite=True)


@pytest.mark.slow
def test_a_run_killed_while_removing_the_old_dataset_leaves_nothing_behind(tmp_path):
    kill_then_rerun(tmp_path, synth_child_killed_removing_the_old_dataset)
    assert temporary_files(tmp_path) == []
