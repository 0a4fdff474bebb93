"""Where the stages' tasks run: serially, in local processes, or on a Dask distributed cluster.

The per-frame work of the pipeline is independent from frame to frame (the
paper measures each frame's surface on its own, section 2.2, and fits each
frame's posture from its neighbours' starting values, section 4.3), and the
tracking of section 2.3 splits into spatially compact chunks of points.
:func:`mocaplab.stages.run_surface`, :func:`~mocaplab.stages.run_tracking`
and :func:`~mocaplab.stages.run_fitting` therefore take any
``concurrent.futures``-style ``executor``; :func:`open_executor` makes one
from a scheduler's name, so that a command (``mocaplab run --scheduler``)
or a notebook needs nothing else::

    with open_executor("local") as ex:
        run_surface(dataset, SurfaceStageConfig(frames=range(8)), executor=ex)

What travels between the stage and its tasks are paths into the dataset, not
images: a :class:`~mocaplab.dataset.Dataset` pickles as its folder's path, a
task reads its frames from there, writes what it measured into the dataset
and returns a short summary or the path of what it wrote
(:func:`results_in`).  On a cluster of several machines the dataset folder
must therefore be at the same path on every worker: a shared filesystem, or
an object store mounted as one.

Dask is an optional dependency (the ``cluster`` extra), imported only when a
``"local"`` or ``"tcp://..."`` scheduler is opened.
"""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from contextlib import contextmanager

from .dataset import Dataset
from .errors import ConfigError

__all__ = ["LOCAL_CLUSTER_CONFIG", "SCHEDULERS", "THREAD_VARIABLES", "abandon",
           "add_scheduler_option", "default_workers", "environment", "map_tasks", "open_executor",
           "parse_scheduler", "results_in", "worker_environment"]

#: The scheduler names :func:`open_executor` takes, besides the address ``tcp://HOST:PORT`` of a
#: running Dask scheduler.
SCHEDULERS = ("serial", "processes", "local")

_ADDRESS = re.compile(r"^tcp://(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>\d{1,5})$")


def default_workers() -> int:
    """Worker processes of ``"processes"`` and ``"local"``: one per core of this machine."""
    return max(1, os.cpu_count() or 1)


def parse_scheduler(scheduler: str | None) -> str:
    """The kind of executor ``scheduler`` names: ``"serial"``, ``"processes"``, ``"local"`` or
    ``"tcp"``.

    Parameters
    ----------
    scheduler : str or None
        ``None`` or ``"serial"`` (run in this process), ``"processes"``,
        ``"local"``, or ``"tcp://HOST:PORT"``.

    Raises
    ------
    ConfigError
        Anything else, naming what was expected.

    Examples
    --------
    >>> parse_scheduler(None), parse_scheduler("local"), parse_scheduler("tcp://10.0.0.5:8786")
    ('serial', 'local', 'tcp')
    """
    if scheduler is None:
        return "serial"
    if isinstance(scheduler, str):
        if scheduler in SCHEDULERS:
            return scheduler
        m = _ADDRESS.match(scheduler)
        if m and 0 < int(m.group("port")) < 65536:
            return "tcp"
    raise ConfigError(f"scheduler: expected one of {', '.join(SCHEDULERS)} or the address "
                      f"tcp://HOST:PORT of a running Dask scheduler, got {scheduler!r}")


def add_scheduler_option(parser) -> None:
    """Add ``--scheduler`` to an ``argparse`` parser (a command's one way to name where its
    tasks run), checked by :func:`parse_scheduler`; pass ``args.scheduler`` to
    :func:`open_executor`."""
    import argparse

    def checked(text: str) -> str:
        try:
            parse_scheduler(text)
        except ConfigError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return text

    parser.add_argument("--scheduler", type=checked, default="serial",
                        metavar="serial|processes|local|tcp://HOST:PORT",
                        help="where the per-frame and per-chunk tasks run: this process "
                             "(default), local processes, a Dask cluster on this machine, or "
                             "the Dask scheduler at that address (workers see the dataset at "
                             "the same path)")


def _one_thread_per_worker(threads: int) -> None:
    """Worker initializer: the compiled kernels' threads of one worker process."""
    import numba

    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


#: The environment variables that size a process's thread pools when it starts: numba's, and
#: the BLAS and OpenMP libraries' that numpy and scipy load.
THREAD_VARIABLES = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                    "MKL_NUM_THREADS")


def worker_environment(threads: int) -> dict[str, str]:
    """The environment of a worker process that may use ``threads`` threads: every pool of
    :data:`THREAD_VARIABLES` at that size.  Left alone, each worker's BLAS starts a thread per
    core, and two workers run four threads on two cores: even alone, a process whose kernels
    run one thread measured the default studio's surface in 19.7 s a frame with the BLAS's two
    threads and in 17.8 s with one."""
    return {name: str(threads) for name in THREAD_VARIABLES}


@contextmanager
def environment(values: dict[str, str | None]) -> Iterator[None]:
    """``os.environ`` with ``values`` set (``None``: unset) while the context lasts (processes
    started in it inherit them), restored on exit."""
    saved = {k: os.environ.get(k) for k in values}
    for k, v in values.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


#: Dask settings of the ``"local"`` cluster, for stages whose tasks compute for seconds:
#:
#: - Dask's nannies start their workers with ``MALLOC_TRIM_THRESHOLD_=65536`` (and leave it in
#:   the starting process's environment, so it is unset there too): glibc then returns every
#:   freed block above 64 KiB to the system, and the stages, which allocate and free large
#:   temporaries per batch of points, fault the pages in again each time.  On the default
#:   studio's surface, two workers took 22-25 s a frame each with it, 17-18 s without.
#: - The workers' statistical profiler (a stack sample every 10 ms), and the event loops'
#:   ticks every 20 ms and system monitors every 0.5 s in the four processes of a two-worker
#:   cluster, take the cores from the tasks: 15 % of a core while idle, 4 % with these
#:   settings; 15-16 s a frame each.  (Two plain worker processes: 14 s.)
LOCAL_CLUSTER_CONFIG = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
}


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ConfigError("scheduler: 'local' and tcp:// schedulers need Dask distributed, which "
                          "is not installed (pip install 'mocaplab[cluster]')") from None
    return distributed


@contextmanager
def open_executor(scheduler: str | None = None, *, workers: int | None = None,
                  threads: int | None = None, timeout: float = 10.0
                  ) -> Iterator[Executor | None]:
    """The executor a scheduler names, for the stages' ``executor=`` argument; closed on exit.

    This is the one function a command or notebook calls to turn a
    ``--scheduler`` option (:func:`add_scheduler_option`) into an executor:
    ``mocaplab run --scheduler`` and anything else that runs the stages opens
    its executor here and passes it to every stage.  The stages' results do
    not depend on which executor runs them.

    Parameters
    ----------
    scheduler : str or None
        ``None`` or ``"serial"``: no executor (the stages run in this
        process).  ``"processes"``: a ``ProcessPoolExecutor`` of ``workers``
        spawned processes.  ``"local"``: a Dask ``LocalCluster`` on
        127.0.0.1 of ``workers`` worker processes with one thread each,
        started here with :data:`LOCAL_CLUSTER_CONFIG` and closed on exit.
        ``"tcp://HOST:PORT"``: a Dask
        ``Client`` of the running scheduler at that address (started with
        ``dask scheduler``, its workers with ``dask worker tcp://HOST:PORT``,
        or any Dask deployment); its workers must see the dataset at the
        same path as this process.
    workers : int, optional
        Worker processes for ``"processes"`` and ``"local"``
        (default :func:`default_workers`: one per core).  The compiled
        kernels and the BLAS of each use ``cores // workers`` threads
        (:func:`worker_environment`), so the workers do not compete for the
        cores.
    threads : int, optional
        Threads of each worker of ``"processes"`` and ``"local"`` instead of
        ``cores // workers`` (e.g. 1 for one worker that leaves the other
        cores free).
    timeout : float
        Seconds to wait for a ``tcp://`` scheduler to answer.

    Yields
    ------
    concurrent.futures.Executor or None
        For Dask, the client's ``get_executor(pure=False)``: every task is run
        (tasks write into the dataset, so two equal ones are not merged).

    Raises
    ------
    ConfigError
        A scheduler that is none of the above, a bad ``workers`` or ``threads``, Dask
        missing for ``"local"`` or ``tcp://``, or no scheduler answering at
        the address within ``timeout``.

    Examples
    --------
    >>> with open_executor("serial") as ex:
    ...     print(ex)
    None
    """
    kind = parse_scheduler(scheduler)
    if workers is None:
        workers = default_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers: expected a whole number of worker processes >= 1, got "
                          f"{workers!r}")
    if not (isinstance(timeout, int | float) and timeout > 0):
        raise ConfigError(f"timeout: expected a positive number of seconds, got {timeout!r}")
    if threads is None:
        threads = max(1, default_workers() // workers)
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ConfigError(f"threads: expected a whole number of threads per worker >= 1, got "
                          f"{threads!r}")
    if kind == "serial":
        yield None
    elif kind == "processes":
        import multiprocessing

        # the workers are spawned on demand, while the context lasts: they inherit its
        # environment, which sizes their BLAS's threads before numpy is imported there.
        # Not numba's: this process's numba rereads NUMBA_NUM_THREADS whenever it compiles
        # and refuses a value other than that of the threads it has launched; the workers'
        # initializer sizes theirs
        env = worker_environment(threads)
        del env["NUMBA_NUM_THREADS"]
        with environment(env), \
                ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                    initializer=_one_thread_per_worker,
                                    initargs=(threads,)) as pool:
            yield pool
    elif kind == "local":
        distributed = _distributed()
        import dask

        with dask.config.set(LOCAL_CLUSTER_CONFIG), \
                environment({"MALLOC_TRIM_THRESHOLD_": None}), \
                distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                         host="127.0.0.1", dashboard_address=":0",
                                         env=worker_environment(threads),
                                         ) as cluster, distributed.Client(cluster) as client:
            client.wait_for_workers(workers)
            yield client.get_executor(pure=False)
    else:
        distributed = _distributed()
        try:
            client = distributed.Client(scheduler, timeout=timeout)
        except (OSError, TimeoutError) as e:
            raise ConfigError(f"scheduler: no Dask scheduler answered at {scheduler} within "
                              f"{timeout:g} s (expected a running `dask scheduler` there: "
                              f"{type(e).__name__})") from None
        with client:
            yield client.get_executor(pure=False)


# -- results as paths into the dataset ------------------------------------------------------
def _run_and_save(dataset: Dataset, relpath: str, fn, args) -> str:
    """A task of :func:`results_in`: ``fn(*args)`` written into the dataset; its path."""
    dataset.save_arrays(relpath, fn(*args).to_arrays())
    return relpath


class _Loaded(Future):
    """The future of a task whose result is a path: its result is what the path holds."""

    def __init__(self, inner: Future, dataset: Dataset, kind: type):
        super().__init__()
        self._inner, self._dataset, self._kind = inner, dataset, kind

    def result(self, timeout=None):
        relpath = self._inner.result(timeout)
        try:
            return self._kind.from_arrays(self._dataset.load_arrays(relpath))
        finally:
            self._dataset.remove_arrays(relpath)

    def done(self) -> bool:
        return self._inner.done()

    def cancel(self) -> bool:
        return self._inner.cancel()

    def discard(self) -> None:
        """The result is not wanted: the task is cancelled if it has not started, else its
        file is removed when it ends (at once if it has)."""
        if not self._inner.cancel():
            self._inner.add_done_callback(self._remove)

    def _remove(self, inner: Future) -> None:
        if not inner.cancelled() and inner.exception() is None:
            self._dataset.remove_arrays(inner.result())


class _ResultsInDataset(Executor):
    """An executor whose tasks write their results into the dataset (see :func:`results_in`)."""

    def __init__(self, executor: Executor, dataset: Dataset, folder: str, kind: type):
        self.executor, self.dataset, self.folder, self.kind = executor, dataset, folder, kind

    def submit(self, fn, /, *args, **kwargs):
        if kwargs:
            raise TypeError("results_in: tasks take positional arguments only")
        relpath = f"{self.folder}/task-{uuid.uuid4().hex}"
        inner = self.executor.submit(_run_and_save, self.dataset, relpath, fn, args)
        return _Loaded(inner, self.dataset, self.kind)

    def shutdown(self, wait: bool = True, **kwargs) -> None:  # the wrapped executor is not ours
        pass


def abandon(futures) -> None:
    """Futures whose results are no longer wanted (a run that failed or was interrupted):
    those not started are cancelled, and the files of those whose results travel through a
    dataset (:func:`results_in`) are removed when they end, so that nothing is left behind."""
    for f in futures:
        if isinstance(f, _Loaded):
            f.discard()
        else:
            f.cancel()


def map_tasks(executor: Executor | None, fn, jobs) -> Iterator:
    """``fn(*job)`` for every job, in order: one after another without an executor, else all
    submitted to it at once and their results yielded as they are asked for."""
    if executor is None:
        return (fn(*job) for job in jobs)
    futures = [executor.submit(fn, *job) for job in jobs]
    return (f.result() for f in futures)


def results_in(dataset, executor: Executor | None, folder: str, kind: type):
    """``executor`` with its tasks' results travelling through the dataset instead of the wire.

    Each task ``fn(*args)`` of the returned executor runs where ``executor``
    runs it, writes ``fn(*args).to_arrays()`` to ``<folder>/task-<id>.npz`` in
    the dataset and returns that path; ``future.result()`` reads it back as
    ``kind.from_arrays(...)`` and deletes the file.  The arrays (npz, no
    pickles) come back bit for bit.

    Parameters
    ----------
    dataset : Dataset or MemoryDataset
    executor : concurrent.futures.Executor or None
    folder : str
        Where in the dataset, e.g. ``"results/tracking/tasks"``.
    kind : type
        The tasks' result type, with ``to_arrays()`` and ``from_arrays(dict)``
        (e.g. :class:`~mocaplab.tracking.Trajectories`).

    Returns
    -------
    Executor or None
        ``executor`` itself when there is none, or when the dataset lives in
        memory (a worker's copy of it would not come back).
    """
    if executor is None or not isinstance(dataset, Dataset):
        return executor
    return _ResultsInDataset(executor, dataset, folder, kind)
