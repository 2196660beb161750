"""Schedulers: threads (default), a local process cluster, a running scheduler by address, or a
dask-jobqueue cluster; and running a list of independent tasks on any of them with progress.

ducc0 transforms and the numba kernels release the GIL, so threads use all cores. Every task
computes whole simulations seeded by their ids, so results do not depend on the scheduler.
"""

from __future__ import annotations

import importlib
from contextlib import contextmanager, nullcontext
from typing import Iterator, Sequence

import dask

from .config import ComputeConfig


@contextmanager
def scheduler(config: ComputeConfig | str | None = None) -> Iterator[object | None]:
    """Start (or connect to) the configured scheduler; yields a ``distributed.Client`` or None
    (threads). A config may be given as its ``scheduler`` string alone."""
    if config is None or isinstance(config, str):
        config = ComputeConfig(scheduler=config or "threads")
    if config.scheduler == "threads":
        yield None
        return
    from distributed import Client, LocalCluster

    if config.scheduler == "processes":
        with LocalCluster(processes=True, n_workers=config.n_workers, threads_per_worker=config.threads_per_worker,
                          dashboard_address=None) as cluster, Client(cluster) as client:
            yield client
    elif config.scheduler == "jobqueue":
        with _jobqueue_cluster(config) as cluster, Client(cluster) as client:
            cluster.scale(jobs=config.jobqueue.jobs)
            yield client
    else:
        with Client(config.scheduler) as client:
            yield client


def _jobqueue_cluster(config: ComputeConfig):
    try:
        jobqueue = importlib.import_module("dask_jobqueue")
    except ImportError:
        raise RuntimeError("scheduler: jobqueue needs the dask-jobqueue package "
                           "(pip install dask-jobqueue), which is not installed") from None
    try:
        cls = getattr(jobqueue, config.jobqueue.cluster)
    except AttributeError:
        raise ValueError(f"scheduler: dask_jobqueue has no cluster class {config.jobqueue.cluster!r}") from None
    return cls(**config.jobqueue.options)


def share(obj, client=None):
    """``obj`` as an argument of many tasks, sent once: a scattered future on a cluster, a
    delayed constant on threads."""
    if client is None:
        return dask.delayed(obj, pure=True)
    return client.scatter(obj, broadcast=True, hash=False)


def run(tasks: Sequence, client=None, *, num_threads: int | None = None, progress: bool = True) -> list:
    """Compute independent ``dask.delayed`` tasks (each writes its own output and returns
    something small); memory is bounded by the tasks in flight, not their number."""
    if not tasks:
        return []
    if client is None:
        from dask.diagnostics import ProgressBar

        with ProgressBar() if progress else nullcontext():
            return list(dask.compute(*tasks, scheduler="threads", num_workers=num_threads))
    futures = client.compute(list(tasks))
    if progress:
        from distributed import progress as distributed_progress

        distributed_progress(futures)
        print()
    return client.gather(futures)

