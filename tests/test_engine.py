"""The distributed engine: the stages on a two-worker Dask cluster give the serial results bit
for bit, and only paths into the dataset travel between the stage and its tasks."""

from __future__ import annotations

import os
import pickle
import shutil
import socket
from concurrent.futures import Executor

import numpy as np
import pytest

from data_synth import StudioTruth
from mocaplab.dataset import Dataset
from mocaplab.engine import open_executor, parse_scheduler, results_in
from mocaplab.errors import ConfigError
from mocaplab.stages import SurfaceStageConfig, TrackingStageConfig, run_surface, run_tracking
from mocaplab.surface import half_size_config
from mocaplab.tracking import TrackingConfig, Trajectories

distributed = pytest.importorskip("distributed")

SURFACE = SurfaceStageConfig(frames=(0, 1), matching=half_size_config(n_seeds=12))
# small chunks, so that both workers track at once; four frames
TRACKING = TrackingStageConfig(stop=4, new_every=None, tracking=TrackingConfig(chunk=400))


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster on 127.0.0.1: two worker processes of one thread each; its address."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=":0",
                                  env={"NUMBA_NUM_THREADS": "1"}) as c:
        yield c.scheduler_address


def _copy(small_dataset, root) -> Dataset:
    """The small studio with its true rig, in a folder of its own (the stages write there)."""
    shutil.copytree(small_dataset.root, root, ignore=shutil.ignore_patterns("results", "exports"))
    ds = Dataset(root)
    ds.save_rig(StudioTruth.load(small_dataset).rig)
    return ds


class Recording(Executor):
    """Delegates to an executor; keeps the pickled size of every task and of its result."""

    def __init__(self, executor):
        self.executor, self.sent, self.back = executor, [], []

    def submit(self, fn, /, *args):
        self.sent.append(len(pickle.dumps((fn, args))))
        fut = self.executor.submit(fn, *args)
        fut.add_done_callback(lambda f: self.back.append(len(pickle.dumps(f.result()))))
        return fut


@pytest.fixture(scope="module")
def runs(small_dataset, cluster, tmp_path_factory):
    """The surface (two frames) and tracking (four frames) stages, serial and on the cluster."""
    serial = _copy(small_dataset, tmp_path_factory.mktemp("serial") / "ds")
    remote = _copy(small_dataset, tmp_path_factory.mktemp("cluster") / "ds")
    out = {"serial": {"ds": serial}, "cluster": {"ds": remote}}
    out["serial"]["surface"] = run_surface(serial, SURFACE)
    out["serial"]["tracking"] = run_tracking(serial, TRACKING)
    with open_executor(cluster) as ex:
        rec = Recording(ex)
        out["cluster"]["surface"] = run_surface(remote, SURFACE, executor=rec)
        out["cluster"]["surface_tasks"] = (rec.sent, rec.back)
        rec = Recording(ex)
        out["cluster"]["tracking"] = run_tracking(remote, TRACKING, executor=rec)
        out["cluster"]["tracking_tasks"] = (rec.sent, rec.back)
    return out


def _same_arrays(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k


def _without_seconds(x):
    if isinstance(x, dict):
        return {k: _without_seconds(v) for k, v in x.items() if k != "seconds"}
    if isinstance(x, list):
        return [_without_seconds(v) for v in x]
    return x


def test_surface_on_the_cluster_is_the_serial_surface_bit_for_bit(runs):
    """Surface measurement is deterministic (no randomness, each point's matches independent of
    the thread that runs them), so every saved array is identical."""
    s, c = runs["serial"], runs["cluster"]
    assert all(f["points"] > 1000 for f in s["surface"]["frames"])  # real clouds, not empty ones
    for f in (0, 1):
        name = f"frame{f:06d}"
        a, b = s["ds"].load_result("surface", name), c["ds"].load_result("surface", name)
        _same_arrays({k: v for k, v in a.items() if k != "report"},
                     {k: v for k, v in b.items() if k != "report"})
        assert (s["ds"].load_export(f"surface/{name}.ply")
                == c["ds"].load_export(f"surface/{name}.ply"))
    assert _without_seconds(s["surface"]) == _without_seconds(c["surface"])


def test_tracking_on_the_cluster_is_the_serial_tracking_bit_for_bit(runs):
    """Tracking is deterministic too: the chunks of points are the same whichever worker tracks
    them, and their trajectories come back through the dataset as npz (exact)."""
    s, c = runs["serial"], runs["cluster"]
    rep = s["tracking"]
    assert rep["points"] > 1000 and rep["survival"][-1] > 0.5 and rep["frames"] == [0, 4]
    for name in ("trajectories", "filtered"):
        _same_arrays(s["ds"].load_result("tracking", name), c["ds"].load_result("tracking", name))
    assert _without_seconds(rep) == _without_seconds(c["tracking"])
    sent, _ = c["tracking_tasks"]
    assert len(sent) >= 3  # several chunks: both workers had work
    assert not list((c["ds"].root / "results" / "tracking").glob("tasks/*.npz"))  # read, removed
    # the tasks read the template image's surface maps from the dataset; the run removes them
    assert TRACKING.tracking.own_surface
    assert not (c["ds"].root / "results" / "tracking" / "surfaces").exists()


def test_frames_and_results_travel_as_paths(runs):
    """A task carries the dataset's path, the rig, the config and (for tracking) its points;
    never a frame, a background model or surface maps (a half-size field alone is 384 x 288
    bytes, its surface labels and depths 16 times that)."""
    c = runs["cluster"]
    sent, back = c["surface_tasks"]
    assert len(sent) == 2 and max(sent) < 20_000 and max(back) < 20_000
    sent, back = c["tracking_tasks"]
    points = 400 * 3 * 2 * 8  # one chunk's (C, N, 2) start positions
    assert max(sent) < points + 20_000
    assert max(back) < 1_000  # a path: the trajectories themselves are in the dataset


def test_a_dataset_pickles_as_its_path(small_dataset):
    ds = Dataset(small_dataset.root)
    ds.background(ds.load_meta().cameras[0])  # kept in the object
    ds.fields_at(0)  # open sources with cached frames
    data = pickle.dumps(ds)
    assert len(data) < 1_000
    assert pickle.loads(data).root == ds.root


def test_results_in_passes_through_without_a_folder_dataset(small_dataset):
    from mocaplab.dataset import MemoryDataset

    assert results_in(small_dataset, None, "results/tasks", Trajectories) is None
    with open_executor("serial") as ex:
        assert ex is None
    twin = MemoryDataset.from_dataset(small_dataset)
    marker = Recording(None)
    assert results_in(twin, marker, "results/tasks", Trajectories) is marker


def test_local_scheduler_starts_and_closes_its_cluster():
    with open_executor("local", workers=1) as ex:
        pid = ex.submit(os.getpid).result()
        client = ex._client
        assert pid != os.getpid() and len(client.scheduler_info()["workers"]) == 1
    assert client.status == "closed"


def _threads_seen() -> dict:
    """In a worker: its environment's thread variables, numba's threads, Dask's settings."""
    import numba

    from mocaplab.engine import THREAD_VARIABLES

    out = {k: os.environ.get(k) for k in (*THREAD_VARIABLES, "MALLOC_TRIM_THRESHOLD_")}
    out["numba"] = numba.get_num_threads()
    try:
        import dask

        out["profile"] = dask.config.get("distributed.worker.profile.enabled")
    except ImportError:  # pragma: no cover - the cluster extra
        pass
    return out


def test_process_workers_size_their_thread_pools_and_leave_this_environment(monkeypatch):
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "7")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with open_executor("processes", workers=1, threads=1) as ex:
        seen = ex.submit(_threads_seen).result()
    assert seen["numba"] == 1
    assert all(seen[k] == "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                        "MKL_NUM_THREADS")), seen
    # restored: a value that was there, and one that was not
    assert os.environ["OPENBLAS_NUM_THREADS"] == "7" and "OMP_NUM_THREADS" not in os.environ
    for bad in (0, 1.5, True, "1"):
        with pytest.raises(ConfigError, match="threads: expected a whole number"), \
                open_executor("processes", workers=1, threads=bad):
            pass


def _doubled(x):
    import numba

    @numba.njit(parallel=True)
    def kernel(a):
        out = np.empty_like(a)
        for i in numba.prange(len(a)):
            out[i] = 2.0 * a[i]
        return out

    return kernel(x)


def test_this_process_compiles_and_runs_kernels_while_and_after_a_pool_is_open():
    # numba rereads NUMBA_NUM_THREADS at every compilation and refuses a change once its
    # threads run: the pool must not set it here (a fitting after a tracking pool failed so)
    with open_executor("processes", workers=1, threads=1) as ex:
        assert ex.submit(int, "3").result() == 3
        assert _doubled(np.arange(4.0)).tolist() == [0.0, 2.0, 4.0, 6.0]
    assert _doubled(np.ones(3)).tolist() == [2.0, 2.0, 2.0]


def test_local_cluster_workers_run_without_dasks_malloc_trim_and_profiler(monkeypatch):
    # a cluster started before (the module's fixture, or the user's) leaves the variable here
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    with open_executor("local", workers=1, threads=1) as ex:
        seen = ex.submit(_threads_seen).result()
        assert "MALLOC_TRIM_THRESHOLD_" not in os.environ
    assert seen["MALLOC_TRIM_THRESHOLD_"] is None and seen["profile"] is False, seen
    assert seen["numba"] == 1 and seen["OPENBLAS_NUM_THREADS"] == "1", seen
    assert os.environ["MALLOC_TRIM_THRESHOLD_"] == "65536"


@pytest.mark.parametrize("bad", ["", "threads", "dask", "tcp://", "tcp://host", "tcp://host:port",
                                 "tcp://127.0.0.1:0", "tcp://127.0.0.1:70000",
                                 "http://127.0.0.1:8786", "127.0.0.1:8786", 8786, True])
def test_bad_scheduler_strings_say_what_was_expected(bad):
    with pytest.raises(ConfigError, match=r"scheduler: expected one of serial, processes, local "
                                          r"or the address tcp://HOST:PORT"):
        parse_scheduler(bad)
    with pytest.raises(ConfigError, match="scheduler: expected"), open_executor(bad):
        pass


def test_bad_workers_and_an_unreachable_scheduler():
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ConfigError, match="workers: expected a whole number"), \
                open_executor("processes", workers=bad):
            pass
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ConfigError, match=rf"scheduler: no Dask scheduler answered at "
                                          rf"tcp://127.0.0.1:{port} within 1 s"), \
            open_executor(f"tcp://127.0.0.1:{port}", timeout=1):
        pass
    assert parse_scheduler("tcp://10.0.0.5:8786") == parse_scheduler("tcp://[::1]:8786") == "tcp"


def test_scheduler_option_checks_its_value(capsys):
    import argparse

    from mocaplab.engine import add_scheduler_option

    p = argparse.ArgumentParser(prog="x")
    add_scheduler_option(p)
    assert p.parse_args([]).scheduler == "serial"
    assert p.parse_args(["--scheduler", "tcp://node1:8786"]).scheduler == "tcp://node1:8786"
    with pytest.raises(SystemExit):
        p.parse_args(["--scheduler", "tcp://node1"])
    assert "scheduler: expected one of serial, processes, local" in capsys.readouterr().err
