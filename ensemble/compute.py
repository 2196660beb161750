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
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator, Sequence

from .progress import Progress


class Executor:
    """Runs independent tasks on a thread pool (``client`` None) or a ``distributed.Client``.

    num_threads: threads of the pool (default: all cores); progress: report on stderr."""

    def __init__(self, client=None, num_threads: int | None = None, progress: bool = True):
        self.client = client
        self.num_threads = num_threads or os.cpu_count() or 1
        self.progress = progress

    @property
    def workers(self) -> int:
        """Tasks that run at once."""
        if self.client is None:
            return self.num_threads
        return max(1, sum(self.client.nthreads().values()))

    def share(self, obj):
        """``obj`` as an argument of many tasks, sent once (scattered to every worker)."""
        if self.client is None:
            return obj
        return self.client.scatter(obj, broadcast=True, hash=False)

    def map(self, fn: Callable, items: Sequence, *args, label: str, weights: Iterable[int] | None = None) -> Iterator:
        """``fn(item, *args)`` for every item, yielded as they finish (in any order), with
        progress counted in ``weights`` (e.g. the sims of each chunk; default 1 per item).

        On an error or an interrupt the tasks not yet started are cancelled and it is raised."""
        items = list(items)
        weights = list(weights) if weights is not None else [1] * len(items)
        bar = Progress(sum(weights), label, enabled=self.progress)
        if not items:
            return
        if self.client is None:
            pool = concurrent.futures.ThreadPoolExecutor(self.num_threads)
            futures = {pool.submit(fn, item, *args): w for item, w in zip(items, weights)}
            finished = concurrent.futures.as_completed(futures)
        else:
            from distributed import as_completed

            futures = {self.client.submit(fn, item, *args, pure=False): w for item, w in zip(items, weights)}
            finished = as_completed(futures)
        try:
            for future in finished:
                result = future.result()
                bar.update(futures[future])
                yield result
        except BaseException:
            bar.close()
            self._stop(futures, pool if self.client is None else None)
            raise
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


def task_bytes(nside: int, lmax: int, sims: int) -> int:
    """Memory of a task that draws or reads and measures ``sims`` maps at ``nside`` up to
    ``lmax`` (bytes): float32 maps, complex alms, and one float64 scratch map set."""
    npix, nalm = 12 * int(nside) ** 2, (int(lmax) + 2) * (int(lmax) + 3) // 2
    return int(sims) * (3 * npix * 4 + nalm * 16) + 3 * npix * 8 + 3 * nalm * 16


def check_memory(executor: "Executor", per_task: int, what: str) -> None:
    """ValueError before any work if the tasks that run at once on this machine's threads
    would need more memory than is available (a cluster's workers are not checked here)."""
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
              threads_per_worker: int = 1, jobqueue: dict | None = None, progress: bool = True) -> Iterator[Executor]:
    """Start (or connect to) a scheduler and yield its :class:`Executor`.

    kind: ``threads``, ``processes`` (a LocalCluster of ``n_workers`` × ``threads_per_worker``),
    ``jobqueue`` (``jobqueue = {"cluster": class name of dask_jobqueue, "jobs": n, "options":
    {...}}``) or a scheduler's address ``tcp://host:port``. Clients close before their cluster,
    and distributed's own logging is kept at WARNING."""
    if kind == "threads":
        yield Executor(None, num_threads, progress)
        return
    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.WARNING)
    if kind == "processes":
        with LocalCluster(processes=True, n_workers=n_workers, threads_per_worker=threads_per_worker,
                          dashboard_address=None) as cluster, Client(cluster) as client:
            yield Executor(client, progress=progress)
    elif kind == "jobqueue":
        with _jobqueue_cluster(jobqueue or {}) as cluster, Client(cluster) as client:
            cluster.scale(jobs=int((jobqueue or {}).get("jobs", 1)))
            yield Executor(client, progress=progress)
    else:
        with Client(kind) as client:
            yield Executor(client, progress=progress)


def _jobqueue_cluster(jobqueue: dict):
    try:
        module = importlib.import_module("dask_jobqueue")
    except ImportError:
        raise RuntimeError("scheduler: jobqueue needs the dask-jobqueue package "
                           "(pip install dask-jobqueue), which is not installed") from None
    name = jobqueue.get("cluster", "SLURMCluster")
    cls = getattr(module, name, None)
    if not isinstance(cls, type):
        raise ValueError(f"scheduler: dask_jobqueue has no cluster class {name!r}")
    return cls(**jobqueue.get("options", {}))
