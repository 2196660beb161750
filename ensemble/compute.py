"""One executor for every step: threads (default), a local process cluster, a running scheduler
by address, or a dask-jobqueue cluster; tasks are independent and reported with progress.

ducc0 transforms and the numba kernels release the GIL, so threads use all cores. Every task
computes whole simulations seeded by their ids and writes its own chunks, so results do not
depend on the executor.
"""

from __future__ import annotations

import concurrent.futures
import importlib
import logging
import os
import threading
import time
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator, Sequence

from .progress import Progress


class Interrupted(RuntimeError):
    """A step stopped by the user; what was written is kept and a rerun resumes it."""

    def __init__(self, done: int, total: int):
        super().__init__(f"interrupted; {done} of {total} sims done; rerun the same command to resume")
        self.done, self.total = done, total


class Executor:
    """Runs independent tasks on a thread pool (``client`` None) or a ``distributed.Client``.

    num_threads: threads of the pool (default: all cores); progress: report on stderr;
    worker_memory, worker_threads: bytes and tasks at once of one worker process of a cluster
    whose workers start later (checked by :func:`check_memory`); start: called once, before
    the first task or shared object is sent (it submits the jobs); address: of a scheduler
    whose workers the user starts, so that a step stops (instead of waiting) when it has had no
    running worker for :data:`WORKER_WAIT` s."""

    def __init__(self, client=None, num_threads: int | None = None, progress: bool = True, *,
                 worker_memory: int | None = None, worker_threads: int = 1, start: Callable[[], None] | None = None,
                 address: str | None = None):
        self.client = client
        self.num_threads = num_threads or os.cpu_count() or 1
        self.progress = progress
        self.worker_memory, self.worker_threads, self._start = worker_memory, worker_threads, start
        self.address = address

    def _started(self) -> None:
        if self._start is not None:
            start, self._start = self._start, None
            start()

    @property
    def workers(self) -> int:
        """Tasks that run at once."""
        if self.client is None:
            return self.num_threads
        return max(1, sum(self.client.nthreads().values()))

    def share(self, obj):
        """``obj`` as an argument of many tasks, sent once: the future of a task that returns
        it, which the scheduler runs again if every worker holding it is lost (scattered data
        would be lost with them)."""
        if self.client is None:
            return obj
        self._started()
        return self.client.submit(_identity, obj, pure=False)

    def map(self, fn: Callable, items: Sequence, *args, label: str, weights: Iterable[int] | None = None) -> Iterator:
        """``fn(item, *args)`` for every item, yielded as they finish (in any order), with
        progress counted in ``weights`` (e.g. the sims of each chunk; default 1 per item).

        On an error or an interrupt the tasks not yet started are cancelled and it is raised."""
        items = list(items)
        weights = list(weights) if weights is not None else [1] * len(items)
        bar = Progress(sum(weights), label, enabled=self.progress)
        if not items:
            return
        self._started()
        if self.client is None:
            pool = concurrent.futures.ThreadPoolExecutor(self.num_threads)
            futures = {pool.submit(fn, item, *args): w for item, w in zip(items, weights)}
            finished = concurrent.futures.as_completed(futures)
        else:
            from distributed import as_completed

            futures = {self.client.submit(fn, item, *args, pure=False): w for item, w in zip(items, weights)}
            finished = as_completed(futures)
        watch = _WorkerWatch(self.client, self.address, list(futures)) if self.address else None
        try:
            for future in finished:
                result = future.result()
                bar.update(futures[future])
                yield result
        except BaseException as exc:
            bar.close()
            self._stop(futures, pool if self.client is None else None)
            if watch is not None and watch.reason:
                raise RuntimeError(f"{label}: {watch.reason}; {bar.done} of {bar.total} {bar.unit} done; rerun to "
                                   "resume") from None
            if type(exc).__name__ == "KilledWorker":  # (distributed's: the workers running a task died)
                raise RuntimeError(f"{label}: the workers that ran a task died ({exc.args[0] if exc.args else exc}); "
                                   "too little memory per worker? (see the workers' logs); rerun to resume") from None
            raise
        finally:
            if watch is not None:
                watch.stop()
        if self.client is None:
            pool.shutdown()

    def _stop(self, futures, pool) -> None:
        """Cancel the tasks not started and let the running ones finish (so that nothing is
        written after the step returns); a second Ctrl-C does not wait."""
        if pool is None:
            self.client.cancel(list(futures))
            return
        try:
            pool.shutdown(wait=True, cancel_futures=True)
        except KeyboardInterrupt:
            pass


def _identity(obj):
    return obj


def task_bytes(nside: int, lmax: int, sims: int) -> int:
    """Memory of a task that draws or reads and measures ``sims`` maps at ``nside`` up to
    ``lmax`` (bytes): float32 maps, complex alms, and one float64 scratch map set."""
    npix, nalm = 12 * int(nside) ** 2, (int(lmax) + 2) * (int(lmax) + 3) // 2
    return int(sims) * (3 * npix * 4 + nalm * 16) + 3 * npix * 8 + 3 * nalm * 16


def ingest_task_bytes(nside_in: int) -> int:
    """Memory of an ingest task that reads and prepares one simulation of Nside ``nside_in``
    for up to three stores (bytes): about 7.5 float64 input maps (3.0 GB measured at Nside 2048,
    ``docs/cluster.md``)."""
    return int(7.5 * 8 * 12 * int(nside_in) ** 2)


WORKER_BYTES = 300_000_000
"""Memory of a worker process before its tasks: Python, the libraries, numba's compiled kernels
and distributed (0.26 GB measured, ``docs/cluster.md``)."""


def check_memory(executor: "Executor", per_task: int, what: str) -> None:
    """ValueError before any work if the tasks that run at once would need more memory than
    there is: on this machine's threads, the memory available; on a jobqueue cluster, what a
    worker process may use of the ``memory`` option before distributed pauses it (other
    clusters' workers are not checked)."""
    if executor.worker_memory is not None:
        import dask

        fraction = dask.config.get("distributed.worker.memory.pause") or 1.0
        need, usable = WORKER_BYTES + per_task * executor.worker_threads, executor.worker_memory * fraction
        if need > usable:
            raise ValueError(f"{what}: a worker process needs about {need / 1e9:.2f} GB ({WORKER_BYTES / 1e9:.2f} GB "
                             f"itself and {executor.worker_threads} task(s) at once of {per_task / 1e9:.2f} GB) but "
                             f"is paused at {usable / 1e9:.2f} GB ({fraction:.0%} of the "
                             f"{executor.worker_memory / 1e9:.2f} GB the cluster's memory option gives it); "
                             "raise memory, or lower the chunk size or the cores per process")
        return
    if executor.client is not None:
        return
    import psutil

    need, available = per_task * executor.workers, psutil.virtual_memory().available
    if need > available:
        raise ValueError(f"{what}: {executor.workers} tasks at once need about {need / 1e9:.1f} GB "
                         f"({per_task / 1e9:.2f} GB each) but {available / 1e9:.1f} GB are available; "
                         "lower the chunk size or the number of threads")


@contextmanager
def scheduler(kind: str = "threads", *, num_threads: int | None = None, n_workers: int = 2,
              threads_per_worker: int = 1, jobqueue: dict | None = None, progress: bool = True,
              log_level: str = "WARNING") -> Iterator[Executor]:
    """Start (or connect to) a scheduler and yield its :class:`Executor`.

    kind: ``threads``, ``processes`` (a LocalCluster of ``n_workers`` × ``threads_per_worker``),
    ``jobqueue`` (``jobqueue = {"cluster": class name of dask_jobqueue, "jobs": n, "options":
    {...}}``, with ``"adapt": True`` between ``"minimum_jobs"`` and ``jobs`` jobs as the tasks
    need) or a scheduler's address ``tcp://host:port``. log_level: of distributed's own logging
    during the run."""
    if kind == "threads":
        yield Executor(None, num_threads, progress)
        return
    from distributed import Client, LocalCluster

    logger = logging.getLogger("distributed")
    level = logger.level
    logger.setLevel(log_level)
    try:
        if kind == "processes":
            with LocalCluster(processes=True, n_workers=n_workers, threads_per_worker=threads_per_worker,
                              dashboard_address=None) as cluster, Client(cluster) as client:
                yield Executor(client, progress=progress)
        elif kind == "jobqueue":
            with _jobqueue_executor(jobqueue or {}, progress) as executor:
                yield executor
        else:
            with Client(kind) as client:
                yield Executor(client, progress=progress, start=lambda: _wait_for_workers(client, kind), address=kind)
    finally:
        logger.setLevel(level)


WORKER_WAIT = 60.0
"""Seconds a run on a scheduler's address waits for its first worker, and for a running one
once its workers have died, left or are paused."""


def _wait_for_workers(client, address: str) -> None:
    """RuntimeError unless a worker is connected to the scheduler at ``address`` within
    :data:`WORKER_WAIT` seconds (a run would otherwise wait without a word)."""
    try:
        client.wait_for_workers(1, timeout=WORKER_WAIT)
    except TimeoutError:
        raise RuntimeError(f"scheduler {address}: no worker connected in {WORKER_WAIT:g} s; start workers "
                           f"(`dask worker {address}`)") from None


class _WorkerWatch:
    """Cancels ``futures`` once the scheduler at ``address`` has had no running worker (all
    died, left or are paused) for :data:`WORKER_WAIT` s, and says so in ``reason``; polls the
    scheduler once a second from a thread of its own until stopped."""

    def __init__(self, client, address: str, futures: list):
        self.client, self.address, self.futures = client, address, futures
        self.reason: str | None = None
        self._stopped = threading.Event()
        threading.Thread(target=self._watch, name="ensemble-worker-watch", daemon=True).start()

    def _running(self) -> int:
        return sum(w.get("status") == "running" for w in self.client.scheduler_info()["workers"].values())

    def _watch(self) -> None:
        seen = time.monotonic()
        while not self._stopped.wait(1.0):
            try:
                if self._running():
                    seen = time.monotonic()
                    continue
            except Exception:  # noqa: BLE001 - the scheduler gone: the step gets distributed's own error
                return
            if time.monotonic() - seen >= WORKER_WAIT:
                self.reason = (f"scheduler {self.address} has had no running worker for {WORKER_WAIT:g} s (its "
                               f"workers died, left or are paused); start workers (`dask worker {self.address}`)")
                self.client.cancel(self.futures)
                return

    def stop(self) -> None:
        self._stopped.set()


@contextmanager
def _jobqueue_executor(jobqueue: dict, progress: bool) -> Iterator[Executor]:
    """An executor on a dask-jobqueue cluster whose jobs are submitted before the first task
    (after the step's memory check). At the end the workers leave first (retired, so that their
    jobs end by themselves), then the client closes, then the cluster and its scheduler."""
    from distributed import Client

    with _jobqueue_cluster(jobqueue) as cluster, Client(cluster) as client:
        job = cluster._dummy_job  # the cluster's own reading of its options and defaults
        jobs, adaptive = int(jobqueue.get("jobs", 1)), None

        def start():
            nonlocal adaptive
            if jobqueue.get("adapt"):
                adaptive = cluster.adapt(minimum_jobs=int(jobqueue.get("minimum_jobs", 1)), maximum_jobs=jobs)
            else:
                cluster.scale(jobs=jobs)

        try:
            yield Executor(client, progress=progress, worker_memory=int(job.worker_memory / job.worker_processes),
                           worker_threads=job.worker_process_threads, start=start)
        finally:
            if adaptive is not None:
                adaptive.stop()
            client.retire_workers(close_workers=True)
            cluster.scale(0)
            _until_disconnected(cluster.scheduler)


def _until_disconnected(scheduler, timeout: float = 10.0) -> None:
    """Wait until no worker's stream is open on ``scheduler`` (this process's), so that closing
    it cancels none (distributed logs each cancelled stream as an ERROR with a traceback)."""
    deadline = time.monotonic() + timeout
    while "register-worker" in list(scheduler._comms.values()) and time.monotonic() < deadline:
        time.sleep(0.05)


def _jobqueue_cluster(jobqueue: dict):
    try:
        module = importlib.import_module("dask_jobqueue")
    except ImportError:
        raise RuntimeError("scheduler: jobqueue needs the dask-jobqueue package "
                           "(pip install 'ensemble[cluster]'), which is not installed") from None
    name = jobqueue.get("cluster", "SLURMCluster")
    cls = getattr(module, name, None)
    if not isinstance(cls, type):
        raise ValueError(f"scheduler: dask_jobqueue has no cluster class {name!r}")
    return cls(**jobqueue.get("options", {}))
