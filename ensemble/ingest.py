"""Ingestion: a source's observed map and simulations, prepared, into map stores.

For each store of ``ingest.stores`` (kind ``cmb+noise``, ``cmb`` or ``noise``) the simulations
not yet in the store are prepared one per task (read Q, U → :func:`ensemble.prepare.prepare_e`
→ float32 ``(3, npix_out)``; a task holds one simulation's input maps) on the scheduler (a
distributed client or threads), at most ``in_flight`` at once, and this process appends them in
id order as they finish (:func:`ensemble.store.append_sim`: chunks of one sim, each marked
complete after its maps). So the store only ever holds whole simulations, no two tasks write
one chunk, and a rerun after an interruption prepares only the simulations not yet stored.
The observed map is prepared the same way and stored beside them (``observed``).

Files that cannot be read (truncated, corrupt, wrong layout) are collected; the readable
simulations are stored, the unreadable ones recorded in the store attribute ``skipped_sims``
(id → error naming the file) and, unless ``skip_bad_files``, the run then fails with
:class:`BadFiles` listing them. Requested ids the source does not offer (FFP10's CMB 00970)
are recorded in ``unavailable_sims``.
"""

from __future__ import annotations

import os
import sys
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import store
from .config import RunConfig
from .progress import progress_iter

__all__ = ["BadFiles", "StoreReport", "ingest", "ingest_store"]

READ_ERRORS = (OSError, EOFError, KeyError, ValueError)


class BadFiles(RuntimeError):
    """Simulation files that could not be read; the message lists them by store and id."""


@dataclass
class StoreReport:
    """What one ingestion run did to one store."""

    kind: str
    path: Path
    prepared: list[int] = field(default_factory=list)
    held: int = 0
    bad: dict[int, str] = field(default_factory=dict)
    unavailable: list[int] = field(default_factory=list)


def _prepare_sim(ensemble, sim: int) -> tuple[bool, object]:
    """``(True, prepared float32 (3, npix_out))`` or ``(False, the read error)`` for simulation ``sim``."""
    try:
        maps = ensemble.source.simulation(int(sim))
    except READ_ERRORS as exc:
        return False, f"{type(exc).__name__}: {exc}"
    return True, ensemble.prepare(maps).astype(np.float32)


def _prepare_observed(ensemble) -> tuple[np.ndarray, dict]:
    maps = ensemble.source.observed()
    attrs = {k: v for k, v in maps.attrs.items() if isinstance(v, (str, int, float, bool))}
    return ensemble.prepare(maps).astype(np.float32), {**attrs, "observed": ensemble.source.name}


def _in_order(submit, ids, window: int):
    """``(id, submit(id))`` in the order of ``ids``, with up to ``window`` tasks submitted ahead."""
    queue = deque()
    for sim in ids:
        queue.append((sim, submit(sim)))
        if len(queue) >= window:
            yield queue.popleft()
    yield from queue


class _Pool:
    """``submit(fn, *args)`` on a distributed client, or on a thread pool when there is none."""

    def __init__(self, client, num_threads: int | None):
        self.client = client
        self.pool = None if client is not None else ThreadPoolExecutor(num_threads or os.cpu_count())
        self.workers = (sum(client.nthreads().values()) if client is not None else self.pool._max_workers)

    def submit(self, fn, *args):
        if self.client is not None:
            return self.client.submit(fn, *args, pure=False)
        return self.pool.submit(fn, *args)

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def ingest_store(cfg: RunConfig, kind: str, path, pool: _Pool, *, progress: bool = True) -> StoreReport:
    """Prepare into the map store at ``path`` the observed map and the configured simulations
    of ``cfg.source`` of ``kind`` that it does not hold yet."""
    ing = cfg.ingest
    path = Path(path)
    source = cfg.source.build(**({} if kind == "cmb+noise" else {"kind": kind}))
    ensemble = source.prepared(ing.preparation)
    checked = ensemble.attrs()  # before the simulations are listed: what must not change
    ids, unavailable = ing.ids(source.simulation_ids())
    listing = {k: v for k, v in ensemble.attrs().items() if k not in checked}
    group = store.open_sim_writer(path, ensemble.nside, {**checked, "sim_kind": kind}, expect=ing.expect(),
                                  config=cfg.model_dump(mode="json", include={"source", "ingest"}))
    report = StoreReport(kind, path, unavailable=unavailable.tolist())
    observed = None if "observed" in group else pool.submit(_prepare_observed, ensemble)
    todo = ids[~np.isin(ids, group["sim"][:])]
    window = ing.in_flight or 2 * pool.workers
    ensemble_ref = ensemble if pool.client is None else pool.client.scatter(ensemble, broadcast=True, hash=False)
    stream = _in_order(lambda sim: pool.submit(_prepare_sim, ensemble_ref, sim), todo, window)
    for sim in progress_iter(todo, f"ingest {kind} -> {path.name}", enabled=progress):
        _, future = next(stream)
        ok, result = future.result()
        if ok:
            store.append_sim(group, sim, result)
            report.prepared.append(int(sim))
        else:
            report.bad[int(sim)] = result
    if observed is not None:
        maps, attrs = observed.result()
        store.write_observed_map(group, maps, attrs, f"map store {path}")
    skipped = {k: v for k, v in group.attrs.get("skipped_sims", {}).items() if int(k) not in report.prepared}
    group.attrs.update(store._json({**listing, "unavailable_sims": report.unavailable,
                                    "skipped_sims": {**skipped, **{str(k): v for k, v in report.bad.items()}}}))
    report.held = int(group["sim"].shape[0])
    return report


def ingest(cfg: RunConfig, client=None, *, num_threads: int | None = None, progress: bool = True) -> list[StoreReport]:
    """Run the ``ingest`` section of ``cfg`` into each of its stores (client: a distributed
    Client, or None for ``num_threads`` threads). Raises :class:`BadFiles` at the end if a file
    could not be read and ``skip_bad_files`` is false (the readable simulations are stored)."""
    if cfg.ingest is None or cfg.source is None:
        raise ValueError("the config needs 'source' and 'ingest' sections")
    pool = _Pool(client, num_threads)
    try:
        reports = [ingest_store(cfg, kind, path, pool, progress=progress) for kind, path in cfg.ingest.stores.items()]
    finally:
        pool.close()
    bad = [f"  {r.path} sim {k}: {msg}" for r in reports for k, msg in sorted(r.bad.items())]
    if bad and not cfg.ingest.skip_bad_files:
        raise BadFiles(f"{len(bad)} simulation(s) could not be read (set ingest.skip_bad_files: true to skip "
                       "them; they are recorded in the store attribute skipped_sims):\n" + "\n".join(bad))
    if bad:
        print(f"skipped {len(bad)} unreadable simulation(s):\n" + "\n".join(bad), file=sys.stderr)
    return reports
