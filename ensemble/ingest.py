"""Ingestion: a source's observed map and simulations, prepared, into map stores.

For the stores of ``ingest.stores`` (kind ``cmb+noise``, ``cmb`` or ``noise``) the simulations
not yet in each store are prepared one simulation per task (read Q, U →
:func:`ensemble.prepare.prepare_e` → float32 ``(3, npix_out)`` for every store that lacks it; a
task holds one simulation's input maps) on the scheduler (a distributed client or threads), at
most ``in_flight`` at once, and this process appends them in id order as they finish
(:func:`ensemble.store.append_sim`: chunks of one sim, each marked complete after its maps). So
a store only ever holds whole simulations, no two tasks write one chunk, and a rerun after an
interruption prepares only the simulations not yet stored. When a kind is the sum of others
that are ingested too (:attr:`ensemble.sources.Source.parts`: CMB + noise), each part's file is
read once and the sum is formed from the parts as read. The observed map is prepared the same
way and stored beside them (``observed``).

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

from . import readers, store
from .config import RunConfig
from .progress import progress_iter

__all__ = ["BadFiles", "StoreReport", "ingest"]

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


def _read_sim(ensemble, sim: int) -> tuple[bool, object]:
    """``(True, StokesMaps)`` of simulation ``sim`` of ``ensemble``'s source, or ``(False, the read error)``."""
    try:
        return True, ensemble.source.simulation(int(sim))
    except READ_ERRORS as exc:
        return False, f"{type(exc).__name__}: {exc}"


def _prepare_sim(ensembles: dict, sim: int, kinds: list[str]) -> dict[str, tuple[bool, object]]:
    """``{kind: (True, prepared float32 (3, npix_out))}``, or ``(False, the read error)``, for
    simulation ``sim`` of each of ``kinds`` (``ensembles``: kind → PreparedEnsemble). A kind whose
    parts are all among ``ensembles`` is summed from the parts, each read once; the input maps
    are dropped as soon as no remaining kind needs them."""
    sums = {k: ensembles[k].source.parts.get(k, ()) for k in kinds}
    needs = {k: p if p and set(p) <= ensembles.keys() else (k,) for k, p in sums.items()}
    order = sorted(kinds, key=lambda k: needs[k] != (k,))  # sums last, from the parts already read
    read, out = {}, {}
    for i, kind in enumerate(order):
        for p in needs[kind]:
            if p not in read:
                read[p] = _read_sim(ensembles[p], sim)
        got = [read[p] for p in needs[kind]]
        later = {p for k in order[i + 1:] for p in needs[k]}
        for p in set(needs[kind]) - later:
            del read[p]
        failed = [msg for ok, msg in got if not ok]
        if failed:
            out[kind] = False, "; ".join(failed)
            continue
        maps = got[0][1] if len(got) == 1 else readers.sum_simulation([m for _, m in got])
        del got
        out[kind] = True, ensembles[kind].prepare(maps).astype(np.float32)
        del maps
    return out


def _prepare_observed(ensembles: list) -> list[tuple[np.ndarray, dict]]:
    """The prepared observed map (float32) and its attrs of each ensemble, one after the other
    (one observed map in memory at a time)."""
    out = []
    for ensemble in ensembles:
        maps = ensemble.source.observed()
        attrs = {k: v for k, v in maps.attrs.items() if isinstance(v, (str, int, float, bool))}
        out.append((ensemble.prepare(maps).astype(np.float32), {**attrs, "observed": ensemble.source.name}))
        del maps
    return out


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


@dataclass
class _Store:
    """One store of an ingestion run: its source, its writer and what it still lacks."""

    kind: str
    ensemble: object
    group: object
    todo: np.ndarray
    listing: dict
    report: StoreReport

    @classmethod
    def open(cls, cfg: RunConfig, kind: str, path) -> "_Store":
        """Open (or create) the map store at ``path`` for the simulations of ``kind``."""
        ing = cfg.ingest
        path = Path(path)
        source = cfg.source.build(**({} if kind == "cmb+noise" else {"kind": kind}))
        ensemble = source.prepared(ing.preparation)
        checked = ensemble.attrs()  # before the simulations are listed: what must not change
        ids, unavailable = ing.ids(source.simulation_ids())
        listing = {k: v for k, v in ensemble.attrs().items() if k not in checked}
        group = store.open_sim_writer(path, ensemble.nside, {**checked, "sim_kind": kind}, expect=ing.expect(),
                                      config=cfg.model_dump(mode="json", include={"source", "ingest"}))
        return cls(kind, ensemble, group, ids[~np.isin(ids, group["sim"][:])], listing,
                   StoreReport(kind, path, unavailable=unavailable.tolist()))

    def add(self, sim: int, ok: bool, result) -> None:
        if ok:
            store.append_sim(self.group, sim, result)
            self.report.prepared.append(int(sim))
        else:
            self.report.bad[int(sim)] = result

    def close(self, observed: tuple[np.ndarray, dict] | None) -> StoreReport:
        """Write the observed map ``(maps, attrs)`` if given and the listing attributes; the
        report of this run."""
        report, group = self.report, self.group
        if observed is not None:
            store.write_observed_map(group, *observed, f"map store {report.path}")
        skipped = {k: v for k, v in group.attrs.get("skipped_sims", {}).items() if int(k) not in report.prepared}
        group.attrs.update(store._json({**self.listing, "unavailable_sims": report.unavailable,
                                        "skipped_sims": {**skipped, **{str(k): v for k, v in report.bad.items()}}}))
        report.held = int(group["sim"].shape[0])
        return report


def _ingest_stores(cfg: RunConfig, pool: _Pool, progress: bool) -> list[StoreReport]:
    """Prepare into every store of ``cfg.ingest`` the simulations it lacks, one task per id."""
    stores = [_Store.open(cfg, kind, path) for kind, path in cfg.ingest.stores.items()]
    unobserved = [s for s in stores if "observed" not in s.group]
    observed = pool.submit(_prepare_observed, [s.ensemble for s in unobserved]) if unobserved else None
    ensembles = {s.kind: s.ensemble for s in stores}
    if pool.client is not None:
        ensembles = pool.client.scatter(ensembles, broadcast=True, hash=False)
    lacking = {s.kind: set(s.todo.tolist()) for s in stores}
    ids = sorted(set().union(*lacking.values()))
    wanted = {sim: [kind for kind, sims in lacking.items() if sim in sims] for sim in ids}
    window = cfg.ingest.in_flight or 2 * pool.workers
    stream = _in_order(lambda sim: pool.submit(_prepare_sim, ensembles, sim, wanted[sim]), ids, window)
    for sim in progress_iter(ids, f"ingest {', '.join(lacking)}", enabled=progress):
        _, future = next(stream)
        results = future.result()
        for s in stores:
            if s.kind in results:
                s.add(sim, *results[s.kind])
    maps = dict(zip((s.kind for s in unobserved), observed.result())) if observed is not None else {}
    return [s.close(maps.get(s.kind)) for s in stores]


def ingest(cfg: RunConfig, client=None, *, num_threads: int | None = None, progress: bool = True) -> list[StoreReport]:
    """Run the ``ingest`` section of ``cfg`` into each of its stores (client: a distributed
    Client, or None for ``num_threads`` threads). Raises :class:`BadFiles` at the end if a file
    could not be read and ``skip_bad_files`` is false (the readable simulations are stored)."""
    if cfg.ingest is None or cfg.source is None:
        raise ValueError("the config needs 'source' and 'ingest' sections")
    pool = _Pool(client, num_threads)
    try:
        reports = _ingest_stores(cfg, pool, progress)
    finally:
        pool.close()
    bad = [f"  {r.path} sim {k}: {msg}" for r in reports for k, msg in sorted(r.bad.items())]
    if bad and not cfg.ingest.skip_bad_files:
        raise BadFiles(f"{len(bad)} simulation(s) could not be read (set ingest.skip_bad_files: true to skip "
                       "them; they are recorded in the store attribute skipped_sims):\n" + "\n".join(bad))
    if bad:
        print(f"skipped {len(bad)} unreadable simulation(s):\n" + "\n".join(bad), file=sys.stderr)
    return reports
