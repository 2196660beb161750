"""The steps of an analysis, each a function of plain objects: an ensemble
(:class:`ensemble.ensembles.Ensemble`), a :class:`MeasurementSpec`, store paths and an
:class:`ensemble.compute.Executor`. The command line only parses arguments and calls them;
notebooks call the same functions.

- :func:`simulate`: an ensemble's maps into a map store;
- :func:`ingest`: prepared sources' maps into map stores, each file read once;
- :func:`measure`: an ensemble (generated, stored or prepared) into a result group;
- :func:`infer`: observed against simulations, written to ``<group>/inference``;
- :func:`report`: figures and summary of a result group;
- :func:`sensitivity`: the toy nSI study;
- :func:`run`: the tasks of a whole run in order, skipping those that are current.

Every writing step holds the store's lock and writes by the store protocol of
:mod:`ensemble.store`, so an interrupted run is completed by running it again, and a rerun
after a finished run does nothing.
"""

from __future__ import annotations

import warnings
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from . import atomic, store
from .compute import Executor, Interrupted, check_memory, ingest_task_bytes, task_bytes
from .measurement import MAX_MAPS, MeasurementSpec, measure_batch
from .conventions import PROVENANCE_KEYS, check_group_name, default_lmax, digest, first_ids, jsonable
from .provenance import config_hash, provenance_attrs
from .xarrays import xr


class IngestWarning(UserWarning):
    """An assumption made or a doubt raised while reading a source's files."""


def _resolve(executor: Executor | None) -> Executor:
    return executor if executor is not None else Executor()


TASK_SIMS = 32
"""Sims of one measurement task on a thread pool, at most (whole consecutive chunks; a larger
chunk is one task): its fixed costs (the result datasets and a zarr write, about 15 ms) are
then about 3% of its work with chunks of 8 as of 32 (:func:`joined_chunks`). On a cluster a
task is a chunk: a lost worker loses only its running chunks, and adaptive scaling follows
the queue of chunks."""


def joined_chunks(chunks: list[tuple[int, int]], sims: int, workers: int) -> list[tuple[int, int]]:
    """Consecutive chunks ``(lo, hi)`` joined into tasks of up to ``sims`` sims (a chunk is
    never split), and of fewer if that would leave one of ``workers`` without a task."""
    total = sum(hi - lo for lo, hi in chunks)
    size = max(1, min(sims, total // max(workers, 1)))
    tasks = []
    for lo, hi in chunks:
        if tasks and tasks[-1][1] == lo and hi - tasks[-1][0] <= size:
            tasks[-1] = (tasks[-1][0], hi)
        else:
            tasks.append((lo, hi))
    return tasks


def _run(executor: Executor, fn, chunks, *args, table: store.Table, label: str, task_sims: int = 0):
    """Run ``fn((lo, hi, ids), *args, table's Chunks)`` for every chunk, or for tasks of
    ``task_sims`` sims (:func:`joined_chunks`); Ctrl-C becomes :class:`Interrupted`."""
    tasks = joined_chunks(chunks, task_sims, executor.workers) if task_sims else chunks
    items = [(lo, hi, table.sims[lo:hi]) for lo, hi in tasks]
    try:
        list(executor.map(fn, items, *args, table.chunks(), label=label, weights=[hi - lo for lo, hi, _ in items]))
    except KeyboardInterrupt:  # the running chunks have finished: count what the store holds
        raise Interrupted(int(store.Table(table.path, table.group).complete.sum()), table.sims.size) from None
    return [lo for lo, _ in chunks]


# --- simulate -----------------------------------------------------------------------------------

def _simulate_chunk(item, ensemble, chunks: store.Chunks) -> tuple[int, int]:
    from .kernels import count_invalid

    lo, hi, ids = item
    maps = ensemble.draw_batch(ids, dtype=np.float32)
    bad = [int(sim) for sim, m in zip(ids, maps) if count_invalid(m.reshape(-1))]
    if bad:
        raise ValueError(f"map store {chunks.path}: the generator drew non-finite maps for sims {bad[:10]} "
                         "(its parameters overflow?); nothing of them was written")
    chunks.write(xr.Dataset({"maps": (("sim", "field", "cell_ids"), maps)}), lo, hi)
    return lo, hi


def _observed_to_write(path: Path, ensemble) -> tuple[np.ndarray, dict] | None:
    """The ensemble's observed map unless the store holds this one; an error if the store
    holds another (checked before the store is touched)."""
    observed = ensemble.observed()
    if observed is None:
        return None
    maps, attrs = observed
    if not np.isfinite(maps).all():
        raise ValueError(f"map store {path}: the run's observed map holds non-finite values; nothing was written")
    held = store.observed_map(path) if (path / "zarr.json").exists() else None
    if held is None:
        return observed
    if held[1]["observed_sha256"] != digest(np.asarray(maps, dtype=np.float32)):
        raise store.StoreMismatch(f"map store {path}: holds another observed map ({held[1]['observed_sha256']}, "
                                  f"{held[1].get('generator', '')}) than the run's; use another store")
    return None


def _contiguous(ids: np.ndarray) -> bool:
    return ids.size > 0 and bool(np.all(np.diff(ids) == 1))


def _check_no_gap(path: Path, sims: np.ndarray) -> None:
    """StoreMismatch if a store of consecutive ids would get a run of consecutive ids that
    leaves a gap after them or starts before them (a mistyped range)."""
    held = store.Table(path, None).sims
    if _contiguous(held) and _contiguous(sims) and not held[0] <= sims[0] <= held[-1] + 1:
        raise store.StoreMismatch(f"map store {path}: holds sims {held[0]}..{held[-1]}; the run's sims "
                                  f"{sims[0]}..{sims[-1]} would leave a gap or start before them")


def simulate(ensemble, path, *, chunk_size: int = 16, executor: Executor | None = None,
             config: dict | None = None) -> list[int]:
    """Create, append to or resume the map store at ``path`` so that it holds every sim of
    ``ensemble`` (and its observed map). chunk_size: sims per chunk (fixed at creation: an
    existing store keeps its own); config: the run's configuration, recorded as a hash.
    Returns the start positions of the chunks written by this call."""
    executor = _resolve(executor)
    path = Path(path)
    held = store.read_attrs(path) if (path / "zarr.json").exists() else {}
    chunk_size = int(held.get("chunk_size", chunk_size))
    attrs = {**ensemble.attrs(), "chunk_size": chunk_size, **provenance_attrs(config)}
    check_memory(executor, task_bytes(ensemble.nside, attrs.get("lmax", default_lmax(ensemble.nside)), chunk_size),
                 f"simulate {path}")
    with store.writing(path, kind="map"):
        if (path / "zarr.json").exists():  # the maps' settings first: the most telling mismatch
            store.check_attrs(f"map store {path}", store.read_attrs(path), attrs)
            _check_no_gap(path, ensemble.sims)
        observed = _observed_to_write(path, ensemble)
        template = partial(store.map_template, ensemble.nside, attrs.get("units", ""), attrs.get("fields"))
        table = store.open_table(path, None, template, ensemble.sims, chunk=chunk_size, attrs=attrs,
                                 label=f"map store {path}")
        if observed is not None:
            store.write_observed_map(path, *observed)
        return _run(executor, _simulate_chunk, table.pending(), executor.share(ensemble), table=table,
                    label=f"simulate {path.name}")


# --- measure ------------------------------------------------------------------------------------

def _measure_chunk(item, ensemble, spec: MeasurementSpec, chunks: store.Chunks) -> tuple[int, int]:
    lo, hi, ids = item
    chunks.write(measure_batch(ids, ensemble, spec), lo, hi)
    return lo, hi


DERIVED_PARTS = ("inference", "spectra")
"""The parts of a result group computed from its measurements, removed when they change."""


def _measure_observed(ensemble, spec: MeasurementSpec, results: Path, group: str, attrs: dict) -> bool:
    """Measure the observed map unless the group holds the measurement of this very map (its
    content hash); a changed observed map is measured again, with a warning. True if it was
    measured."""
    observed = ensemble.observed()
    if observed is None:
        return False
    maps, obs_attrs = observed
    maps = np.asarray(maps, dtype=np.float32)
    sha = digest(maps)
    part = results / group / "observed"
    if (part / "zarr.json").exists():
        held = store.read_attrs(results, f"{group}/observed")
        if held.get("observed_sha256") == sha and store.same_attrs(held, spec.attrs()):
            return False
        if held.get("observed_sha256") != sha:
            warnings.warn(f"result store {results} group {group!r}: the observed map changed "
                          f"({held.get('observed_sha256')} → {sha}); measuring it again", stacklevel=3)
    ds = spec.measure(maps, what="the observed map")
    ds.attrs = jsonable({**attrs, **{k: v for k, v in obs_attrs.items() if k not in PROVENANCE_KEYS},
                         "observed_sha256": sha})
    store.write_dataset(ds, results, f"{group}/observed")
    return True


def _unmark_revised(ensemble, results: Path, part: str, table: store.Table) -> store.Table:
    """The table with the sims whose maps were prepared again since they were measured (their
    input files changed: the map store's ``revised`` counts, against those the table records)
    marked not measured, with a warning; the table then records the map store's counts."""
    revised = getattr(ensemble, "revised", {})
    if not revised:
        return table
    seen = store.read_attrs(results, part).get("maps_revised", {})
    held = set(ensemble.held[0].tolist())  # a sim whose new files failed: counted once it is held again
    revised = {**seen, **{s: n for s, n in revised.items() if int(s) in held}}
    measured = set(table.sims[table.complete].tolist())
    stale = sorted({int(s) for s, n in revised.items() if seen.get(s, 0) != n} & measured)
    if stale:
        warnings.warn(f"result store {results} {part}: the maps of {len(stale)} sims were prepared again since they "
                      f"were measured (their files changed; ids {first_ids(stale)}): measuring them again",
                      stacklevel=3)
        table = store.unmark(results, part, stale)
    if revised != seen:
        store.set_attrs(results, {"maps_revised": revised}, part)
    return table


def measure(ensemble, results, spec: MeasurementSpec, *, group: str = "default", chunk_size: int | None = None,
            executor: Executor | None = None, config: dict | None = None) -> list[int]:
    """Measure every sim of ``ensemble`` not yet complete in ``results``/``group``, and its
    observed map unless measured already (in this process, while the sims' tasks run).
    chunk_size: sims per result chunk (default 16; fixed at creation); other settings need
    another group (else StoreMismatch). Returns the start positions of the chunks measured by
    this call."""
    executor = _resolve(executor)
    results = Path(results)
    spec.check_fields(ensemble)
    failed = getattr(ensemble, "failed", [])
    if failed:
        warnings.warn(f"map store {ensemble.path}: {len(failed)} sims whose files could not be read are left out "
                      f"(ids {first_ids(failed)}; their errors are in the store "
                      "attribute failed_sims): fix the files and rerun `ensemble ingest` to add them", IngestWarning,
                      stacklevel=2)
    attrs = {**ensemble.attrs(), **spec.attrs()}
    chunk = chunk_size or 16
    check_memory(executor, task_bytes(ensemble.nside, attrs.get("lmax", default_lmax(ensemble.nside)),
                                      min(chunk, MAX_MAPS)), f"measure {results}")
    check_group_name(group)
    with store.writing(results, kind="result"):
        table = store.open_table(results, f"{group}/sims", partial(spec.template, ensemble.nside), ensemble.sims,
                                 chunk=chunk, attrs={**attrs, **provenance_attrs(config)},
                                 label=f"result store {results} group {group!r}")
        table = _unmark_revised(ensemble, results, f"{group}/sims", table)
        pending = table.pending()
        if pending:  # what was inferred from the group no longer holds
            store.remove_parts(results, group, DERIVED_PARTS)
        with ThreadPoolExecutor(1) as beside:  # the observed map: its kernel loads while the sims' tasks draw
            observed = beside.submit(_measure_observed, ensemble, spec, results, group,
                                     {**attrs, **provenance_attrs(config)})
            written = _run(executor, _measure_chunk, pending, executor.share(ensemble), executor.share(spec),
                           table=table, label=f"measure {group}",
                           task_sims=TASK_SIMS if executor.client is None else 0)
            if observed.result():
                store.remove_parts(results, group, DERIVED_PARTS)
        return written


# --- infer and report ---------------------------------------------------------------------------

def _sims_label(sims) -> str:
    """How an inference records the sims it used: ``all``, or their count and digest."""
    return "all" if sims is None else f"{len(sims)} ids, sha256 {digest(np.asarray(sims, np.int64))[:16]}"


def _inferred_sims(results, group: str, sims) -> xr.Dataset:
    """The ``sims`` part of a group, at the ids ``sims`` (None: all); ValueError naming the ids
    it lacks."""
    from . import query

    store.Table(results, f"{group}/sims").check_lost("rerun `ensemble measure` to measure them again")
    table = query.open_part(results, group, "sims")
    if sims is None:
        return table
    ids = np.asarray(sims, np.int64)
    lacking = ids[~np.isin(ids, table.sim.values)]
    if lacking.size:
        raise ValueError(f"{results}/{group}: {lacking.size} of the {ids.size} sims to infer are not measured (ids "
                         f"{first_ids(lacking)}); run `ensemble measure` first")
    return table.sel(sim=ids)


INFERRED = ("alpha", "D")
"""The statistics every inference (and report) is made of."""


def infer(results, group: str | None = None, *, estimator: str = "add-one", limits: str = "index",
          nu_range: tuple[float, float] = (-2.0, 2.0), beta: bool = True, sims=None,
          config: dict | None = None) -> xr.Dataset:
    """Infer observed vs sims of ``results``/``group`` (:func:`ensemble.inference.infer`) and
    write ``<group>/inference`` (replacing an earlier one atomically). sims: the ids to
    compare with (None: every sim of the group). Returns it (lazy)."""
    from . import inference, query, statistics

    results = Path(results)
    group = query.resolve_group(results, group)
    observed = query.open_part(results, group, "observed")
    chosen, sims = sims, _inferred_sims(results, group, sims)
    options = {"estimator": estimator, "limits": limits, "nu_range": tuple(nu_range), "beta": beta}
    lacking = [name for name in INFERRED if name not in sims.attrs.get("statistics", INFERRED)]
    if lacking:
        raise ValueError(f"{results}/{group}: measures {sims.attrs['statistics']}, not {lacking}: infer compares "
                         f"{' and '.join(INFERRED)} (and beside them the other statistics); measure them too "
                         "(measure.statistics), into another group")
    nu = sims.nu.values
    if not sims.nu.sel(nu=statistics.nu_window(*nu_range)).size:
        raise ValueError(f"nu range [{nu_range[0]:g}, {nu_range[1]:g}] holds no threshold of {results}/{group} "
                         f"(thresholds {nu[0]:g}..{nu[-1]:g}); nothing was written")
    try:
        ds = inference.infer(observed, sims, **options).load()
    except ValueError as exc:
        raise ValueError(f"{results}/{group}: {exc}") from None
    ds = ds.assign_coords(sim_id=("sim_id", sims.sim.values, {"long_name": "the simulations compared with"}))
    attrs = {(f"results_{k}" if k in PROVENANCE_KEYS else k): v for k, v in sims.attrs.items()}
    attrs.update({f"observed_{k}": v for k, v in observed.attrs.items()
                  if k not in PROVENANCE_KEYS and sims.attrs.get(k) != v})
    ds.attrs = jsonable({**attrs, "results_store": f"{results}/{group}",
                         **{f"infer_{k}": (list(v) if isinstance(v, tuple) else v) for k, v in options.items()},
                         "infer_sims": _sims_label(chosen),
                         **provenance_attrs(config)})
    with store.writing(results, kind="result"):
        store.write_dataset(ds, results, f"{group}/inference")
    return query.open_part(results, group, "inference")


def report(results, group: str | None, out, *, maps=None, footprint=None, spectra_sims: int = 100,
           apodization_deg: float = 5.0, alpha_nu: float | None = None, reinfer: bool = False,
           infer_options: dict | None = None, config: dict | None = None, noise=None, noise_group: str | None = None,
           config_text: str | None = None) -> list[Path]:
    """Figures, summary and ``report.html`` of ``results``/``group`` in ``out`` (inferring first
    the groups whose inference is missing or not current, :func:`inference_current`, or all
    if ``reinfer``); maps: a map store for the power
    spectra (stored in ``<group>/spectra``); noise: a noise-only map store for γ; noise_group:
    the group of the noise-only measurement; config_text: the resolved config for the page."""
    from . import query
    from . import report as reports

    group = query.resolve_group(results, group)
    for name in (group, noise_group) if noise_group is not None else (group,):
        options = INFER_DEFAULTS | (infer_options or {}) | ({} if name == group else {"sims": None})
        if reinfer or not inference_current(results, name, options):
            infer(results, name, **options, config=config)
    spec = None if maps is None else spectra(results, group, maps, footprint, nsims=spectra_sims,
                                             apodization_deg=apodization_deg, noise=noise)
    skipped = reports.spectra_skipped(maps) if maps is not None and spec is None else None
    return reports.write_report(results, group, out, spectra=spec, footprint=footprint, alpha_nu=alpha_nu,
                                noise_group=noise_group, config_text=config_text, notes=[skipped] if skipped else [],
                                stores={label: path for label, path in (("maps", maps), ("noise maps", noise)) if path})


INFER_DEFAULTS = {"estimator": "add-one", "limits": "index", "nu_range": (-2.0, 2.0), "beta": True, "sims": None}
"""The options of :func:`infer` when none are given."""


# --- ingest -------------------------------------------------------------------------------------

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
    notes: dict[int, list[str]] = field(default_factory=dict)


def _read(ensemble, sim: int):
    """``(True, maps read)`` of simulation ``sim`` of the ensemble's source, or ``(False, the error)``."""
    try:
        return True, ensemble.source.simulation(int(sim))
    except READ_ERRORS as exc:
        return False, f"{type(exc).__name__}: {exc}"


AMPLITUDE = (0.01, 30.0)
"""The plausible ratios (low, high) of a prepared simulation's rms to its store's observed
map's: no simulation is 30 times the data, none 100 times weaker but a noise map or a B map
(which may be far weaker than the data); outside, a unit is probably wrong (mK read as K)."""

NOISE_HIGH = 3.0
"""The highest plausible ratio for a noise simulation: the data hold the noise, so no noise map
is much stronger than them (a T noise map read 1000 times too strong is some 15 times the data)."""


def _amplitude_note(kind: str, field: str, sim: int, prepared: np.ndarray, reference: float | None) -> list[str]:
    """A note if the rms of the prepared map ``(nf, npix)`` of sim ``sim`` is not a plausible
    multiple (:data:`AMPLITUDE`, :data:`NOISE_HIGH`) of its store's observed map's rms ``reference``."""
    rms = float(np.std(prepared[0], dtype=np.float64))
    low = 0.0 if kind == "noise" or field == "B" else AMPLITUDE[0]
    high = NOISE_HIGH if kind == "noise" else AMPLITUDE[1]
    if not reference or low <= rms / reference <= high:
        return []
    return [f"sim {sim} ({kind}): the rms of its prepared map is {rms / reference:.3g} times the observed map's "
            f"({rms:.3g} against {reference:.3g}): the units of its files, or of the observed map's, are probably "
            "wrong"]


def _ingest_sim(item, ensembles: dict, targets: dict, references: dict) -> tuple[int, dict, dict]:
    """Prepare simulation ``sim`` for every store of ``targets`` (store → (its Chunks, position)) and
    write it; stores of one kind of simulation (their ensembles' ``kind``, else the store's name;
    e.g. its T, E and B stores) share one read, and a kind whose parts are ingested too is
    summed from them, each file read once and each map analysed once per spin, lmax and niter
    (a sum's alms are the sum of its parts': equal to the analysis of the summed maps to
    rounding, 1e-16 relative). references: the rms of each store's observed map (a prepared
    sim far from it is noted). Returns ``(sim, {store: None or the read error}, {store: the
    readers' notes on its files}``)."""
    from .planck import common_nside

    sim, kinds = item
    kind_of = {k: ensembles[k].kind or k for k in ensembles}
    reader = {}
    for k in sorted(ensembles, key=lambda k: ensembles[k].config.field != "T"):  # T stores need I read
        reader.setdefault(kind_of[k], k)
    sums = {k: ensembles[k].source.parts.get(kind_of[k], ()) for k in kinds}
    needs = {k: p if p and set(p) <= reader.keys() else (kind_of[k],) for k, p in sums.items()}
    order = sorted(kinds, key=lambda k: needs[k] != (kind_of[k],))  # sums last, from the parts already read
    read, status, notes, part_notes, analysed = {}, {}, {}, {}, {}
    for i, kind in enumerate(order):
        ensemble, key = ensembles[kind], ensembles[kind].analysis_key
        for p in needs[kind]:
            if p not in read:
                read[p] = _read(ensembles[reader[p]], sim)
                part_notes[p] = read[p][1].attrs.get("notes", []) if read[p][0] else []
        notes[kind] = list(dict.fromkeys(n for p in needs[kind] for n in part_notes[p]))
        failed = [read[p][1] for p in needs[kind] if not read[p][0]]
        if failed:
            status[kind] = "; ".join(failed)
            continue
        for p in needs[kind]:
            if (p, key) not in analysed:
                analysed[p, key] = ensemble.analysis(read[p][1])
        alms = [analysed[p, key] for p in needs[kind]]
        parts = [read[p][1] for p in needs[kind]]
        prepared = (ensemble.prepare(parts[0], alms[0]) if len(parts) == 1
                    else ensemble.prepare_analysis(sum(alms[1:], alms[0]), common_nside(parts)))
        del parts, alms
        notes[kind] += _amplitude_note(kind_of[kind], ensemble.config.field, sim, prepared, references.get(kind))
        wanted = {p for k in order[i + 1:] for p in needs[k] if (p, ensembles[k].analysis_key) not in analysed}
        for p in [p for p, (ok, maps) in read.items() if ok and maps.q is not None and p not in wanted]:
            read[p] = True, replace(read[p][1], q=None, u=None, i=None, bad=None)  # no later store analyses it
        chunks, pos = targets[kind][sim]
        chunks.write(xr.Dataset({"maps": (("sim", "field", "cell_ids"), prepared.astype(np.float32)[None])}),
                     pos, pos + 1)
        status[kind] = None
    return sim, status, notes


def _file_stat(attrs: dict) -> list[int] | None:
    """``[size, mtime_ns]`` of the file an observed map was read from (its attrs' ``file``), or
    None if unknown or unreadable."""
    try:
        stat = Path(attrs["file"]).stat()
    except (KeyError, TypeError, OSError):
        return None
    return [stat.st_size, stat.st_mtime_ns]


def _prepare_observed(kinds, ensembles: dict) -> list:
    """The prepared observed maps of ``kinds``, one after the other (one input map in memory)."""
    return [ensembles[k].observed() for k in kinds]


def ingest(ensembles: dict, stores: dict, sims=None, *, skip_bad_files: bool = False,
           executor: Executor | None = None, config: dict | None = None) -> list[StoreReport]:
    """Prepare into the map store ``stores[kind]`` the observed map and the simulations of
    ``ensembles[kind]`` (a :class:`~ensemble.sources.PreparedEnsemble`) that it lacks.

    sims: the ids to ingest (default: every one each source offers); ids a source does not
    offer are recorded in ``unavailable_sims``. Stores have chunks of one sim; one task per
    simulation prepares it for every store that lacks it and writes it there. Files that
    cannot be read are recorded in ``failed_sims`` (id → error naming the file) and, unless
    ``skip_bad_files``, the run fails at the end with :class:`BadFiles` listing them.
    Assumptions and doubts of the readers (``notes``) are warned of and recorded."""
    executor = _resolve(executor)
    reports, targets, warned = {}, {}, set()
    with ExitStack() as locks:
        for kind, path in stores.items():
            locks.enter_context(store.writing(path, kind="map"))
            try:
                reports[kind], targets[kind] = _open_ingested(kind, Path(path), ensembles[kind], sims, config)
            except FileNotFoundError as exc:  # the source's files are gone: nothing to do if nothing is lacking
                lacking = _lacking(Path(path), kind, sims, config)
                if lacking:
                    raise FileNotFoundError(f"map store {path} {lacking}, which needs the source's files: {exc}") \
                        from None
                warnings.warn(f"map store {path}: {exc}; the store holds every sim asked for, made with these "
                              "settings: nothing to ingest (without the files, their changes cannot be seen)",
                              IngestWarning, stacklevel=2)
                reports[kind], targets[kind] = StoreReport(kind, Path(path)), {}
        held = {k: store.observed_map(p) for k, p in stores.items()}
        shared = executor.share(ensembles)
        kinds = [k for k, observed in held.items() if observed is None or  # lacking, or its file changed since
                 _file_stat(observed[1]) not in (None, observed[1].get("file_stat"))]
        for observed in executor.map(_prepare_observed, [kinds], shared, label="observed maps") if kinds else []:
            for kind, (maps, attrs) in zip(kinds, observed):
                _warn_notes(attrs.get("notes", []), warned)
                attrs = {**attrs, "file_stat": _file_stat(attrs)}
                if held[kind] is None or held[kind][1]["observed_sha256"] == digest(np.asarray(maps, dtype=np.float32)):
                    store.write_observed_map(stores[kind], maps, attrs)  # (the same map: its file's stat recorded)
                    held[kind] = maps, attrs
                else:
                    raise store.StoreMismatch(
                        f"map store {stores[kind]}: its observed map is not the one {attrs.get('file', 'the source')} "
                        "gives now (the file, or its beam, changed since the store was made); the sims prepared "
                        "with the old one would not match: use another store, or restore the file")
        nside_in = max((observed[1].get("nside_in", 0) for observed in held.values() if observed), default=0)
        if nside_in:  # known from the observed maps' files
            check_memory(executor, ingest_task_bytes(nside_in), f"ingest of Nside-{nside_in} files")
        ids = sorted(set().union(*(t.keys() for t in targets.values())))
        items = [(sim, [k for k in stores if sim in targets[k]]) for sim in ids]
        try:
            references = {k: float(np.std(observed[0][0], dtype=np.float64))
                          for k, observed in held.items() if observed}
            for sim, status, notes in executor.map(_ingest_sim, items, shared, targets, references, label="ingest"):
                _warn_notes([n for kind_notes in notes.values() for n in kind_notes], warned)
                for kind, error in status.items():
                    if error is None:
                        reports[kind].prepared.append(sim)
                    else:
                        reports[kind].bad[sim] = error
                    if notes.get(kind):
                        reports[kind].notes[sim] = notes[kind]
        except KeyboardInterrupt:  # the running tasks have finished: count the sims every store holds
            tables = [store.Table(path, None) for path in stores.values()]
            wanted = set().union(*(t.sims.tolist() for t in tables))
            missing = set().union(*(t.sims[~t.complete].tolist() for t in tables))
            raise Interrupted(len(wanted - missing), len(wanted)) from None
        finally:
            for kind, report in reports.items():
                _record_failures(report)
    out = list(reports.values())
    bad = [f"  {r.path} sim {k}: {msg}" for r in out for k, msg in sorted(r.bad.items())]
    if bad and not skip_bad_files:
        raise BadFiles(f"{len(bad)} simulation(s) could not be read (set ingest.skip_bad_files: true to skip "
                       "them; they are recorded in the store attribute failed_sims):\n" + "\n".join(bad))
    if bad:
        warnings.warn(f"skipped {len(bad)} unreadable simulation(s):\n" + "\n".join(bad), IngestWarning, stacklevel=2)
    return out


def _input_stats(ensemble, sims) -> dict[str, list]:
    """``{sim: [[size, mtime_ns] of each file]}`` of the files the source reads ``sims`` from
    (:meth:`~ensemble.sources.Source.simulation_files`); sims of unknown or unreadable files are
    left out."""
    out = {}
    for sim in np.asarray(sims, dtype=np.int64).tolist():
        try:
            stats = [Path(p).stat() for p in ensemble.source.simulation_files(sim)]
        except (KeyError, OSError):
            continue
        if stats:
            out[str(sim)] = [[s.st_size, s.st_mtime_ns] for s in stats]
    return out


def _open_ingested(kind: str, path: Path, ensemble, sims, config: dict | None) -> tuple[StoreReport, dict]:
    """Open (or create) the map store of ``kind`` for the ids of ``sims`` its source offers;
    its report and the sims still to write, ``{sim: (the store's Chunks, position)}``: those not
    written, and those whose files changed since they were (marked not written first, so that
    a kill cannot leave them half rewritten). The stats of the files of the sims to write are
    recorded (``inputs``) before any is written, so that a sim is never held without them."""
    checked = {**ensemble.attrs(), "sim_kind": ensemble.kind or kind}  # before the listing of the simulations
    offered = np.asarray(ensemble.sims, dtype=np.int64)
    wanted = offered if sims is None else store.sim_ids(sims)
    ids, unavailable = wanted[np.isin(wanted, offered)], wanted[~np.isin(wanted, offered)]
    template = partial(store.map_template, ensemble.nside, checked.get("units", ""), checked.get("fields"))
    table = store.open_table(path, None, template, ids, chunk=1,
                             attrs={**checked, "chunk_size": 1, **provenance_attrs(config)},
                             label=f"map store {path}")
    listing = {**ensemble.source.listing(), "unavailable_sims": unavailable.tolist(),  # of this run: not compared
               "ingest_settings": _settings_hash(config, kind)}
    store.set_attrs(path, {**listing, "listing_keys": sorted(listing)})
    recorded = store.read_attrs(path).get("inputs", {})
    held = _input_stats(ensemble, table.sims[table.complete])
    changed = [int(s) for s, stats in held.items() if recorded.get(s, stats) != stats]
    unrecorded = {s: stats for s, stats in held.items() if s not in recorded}
    if unrecorded:  # (a store of an earlier version): checked from now on
        warnings.warn(f"map store {path}: {len(unrecorded)} sims were prepared without a record of their files "
                      f"(ids {first_ids(sorted(map(int, unrecorded)))}): their files are taken as unchanged and "
                      "recorded now", IngestWarning, stacklevel=3)
        recorded = {**recorded, **unrecorded}
    if changed:
        warnings.warn(f"map store {path}: the files of {len(changed)} sims changed since they were prepared (ids "
                      f"{first_ids(changed)}): they are prepared again", IngestWarning, stacklevel=3)
        revised = store.read_attrs(path).get("revised", {})  # before the sims are unmarked: see measure
        store.set_attrs(path, {"revised": {**revised, **{str(s): revised.get(str(s), 0) + 1 for s in changed}}})
        table = store.unmark(path, None, changed)
    chunks = table.chunks()
    todo = {int(s): (chunks, int(p)) for p, s in enumerate(table.sims) if not table.complete[p]}
    stats = _input_stats(ensemble, list(todo))
    if stats or unrecorded:
        store.set_attrs(path, {"inputs": {**recorded, **stats}})
    return StoreReport(kind, path, unavailable=unavailable.tolist()), todo


def _settings_hash(config: dict | None, kind: str) -> str | None:
    """Hash of what makes the maps of the store of ``kind`` in the config of an ingest (its
    source, its preparation and the store's key), not of which sims it asks for."""
    if config is None:
        return None
    return config_hash({"source": config.get("source"), "preparation": config.get("ingest", {}).get("preparation"),
                        "store": kind})


def _lacking(path: Path, kind: str, sims, config: dict | None) -> str | None:
    """What the map store ``path`` lacks to be complete as the settings of ``config`` make it
    (:func:`_settings_hash`, recorded at its last ingest): None if nothing, else a phrase
    naming it (other settings, the sims it lacks or whose chunks are lost, its observed map)."""
    if not (path / "zarr.json").exists():
        return "is not made yet"
    if config is None:
        return "cannot be checked against the settings of an ingest without a config"
    if store.read_attrs(path).get("ingest_settings") != _settings_hash(config, kind):
        return "was last ingested with other source or preparation settings"
    table = store.Table(path, None)
    held = np.setdiff1d(table.sims[table.complete], store.lost_sims(table.lost(), table.sims, table.chunk))
    missing = np.setdiff1d(table.sims if sims is None else store.sim_ids(sims), held)
    if missing.size:
        return f"lacks {missing.size} sims (ids {first_ids(missing)})"
    return None if store.observed_map(path) is not None else "lacks its observed map"


def _warn_notes(notes, warned: set) -> None:
    """Warn of each note not yet warned of in this run."""
    for note in notes:
        if note not in warned:
            warned.add(note)
            warnings.warn(note, IngestWarning, stacklevel=3)


def _record_failures(report: StoreReport) -> None:
    """Record the store's unreadable sims (those of earlier runs that are still not written,
    and this run's) in ``failed_sims`` and the readers' notes in ``notes`` (sim → lines), and
    count what it holds."""
    import zarr

    group = zarr.open_group(report.path, mode="r+")
    complete = group["complete"][:]
    written = set(group["sim"][:][complete].tolist())
    earlier = {k: v for k, v in group.attrs.get("failed_sims", {}).items() if int(k) not in written}
    group.attrs["failed_sims"] = {**earlier, **{str(k): v for k, v in report.bad.items()}}
    prepared = {str(k) for k in report.prepared}
    notes = {k: v for k, v in group.attrs.get("notes", {}).items() if k not in prepared}  # a redone sim's are new
    group.attrs["notes"] = {**notes, **{str(k): v for k, v in report.notes.items()}}
    report.held = len(written)
    report.prepared.sort()


# --- the sensitivity study ---------------------------------------------------------------------

def sensitivity(out, *, dust=None, dust_fwhm_arcmin: float = 5.0, anisotropy: float = 0.1, nside: int = 128,
                fwhm_arcmin: float = 60.0, gammas=(np.inf, 2.0, 1.0, 0.5), nsims: int = 1000, thresholds: int = 33,
                fsky: float | None = 0.6, std_threshold: float | None = None, seed: int = 2026,
                executor: Executor | None = None) -> dict:
    """The toy nSI study (:mod:`ensemble.sensitivity`) on the FFP10 dust file ``dust`` or a
    synthetic dust-like map, written to ``out`` (``sensitivity.zarr``, figures,
    ``summary.json``). Returns the summary."""
    import json

    from . import generators, masks, plots, statistics
    from . import sensitivity as study_module

    if dust:
        signal = study_module.dust_template_maps(dust, nside, fwhm_arcmin, dust_fwhm_arcmin)
        source = f"dust template {dust}"
    else:
        rng = np.random.default_rng([seed, 0])
        signal = study_module.smooth_to_maps(study_module.synthetic_dust_alm(nside, rng, anisotropy), nside, fwhm_arcmin)
        source = f"synthetic dust-like nSI map (anisotropy {anisotropy:g})"
    cut = {"threshold": std_threshold} if std_threshold is not None else {"fsky": fsky}
    footprint = masks.Footprint(study_module.std_mask(signal[0], 16, **cut),
                                name=f"dust std mask ({', '.join(f'{k} {v:g}' for k, v in cut.items())})")
    study = study_module.SensitivityStudy(signal, footprint, statistics.Thresholds.uniform(-2, 2, thresholds),
                                          gammas=tuple(gammas), nsims=nsims, fwhm_arcmin=fwhm_arcmin, root_seed=seed)
    result = study.run(_resolve(executor)).assign_attrs(signal=source)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store.write_dataset(result, out / "sensitivity.zarr")
    for name, ax in plots.sensitivity_figures(result).items():
        plots.save(ax, out / f"{name}.png")
    panels, noise = {}, study.noise()
    for gamma, cl in zip(result.gamma.values, result.cl.values):
        label = "no noise" if np.isinf(gamma) else f"gamma = {gamma:g}"
        panels[f"nSI map + noise, {label}"] = study.noisy_map(gamma, noise)[0]
        panels[f"SI simulation, {label}"] = generators.GaussianSI(cl, nside, root_seed=seed).draw(0)[0]
    plots.save(plots.sky_figure(panels, footprint.mask), out / "sensitivity_maps.png")
    rows = [{"gamma": float(g), "alpha_fisher_p": float(result.alpha_fisher_p.sel(gamma=g)),
             "alpha_calibrated_p": float(result.alpha_calibrated_p.sel(gamma=g)),
             "D": float(result.D.sel(gamma=g, result="value")), "D_p": float(result.D.sel(gamma=g, result="p"))}
            for g in result.gamma.values]
    summary = {"signal": source, "fsky": footprint.fsky, "nsims": nsims, "rows": rows}
    atomic.write_text(out / "summary.json", json.dumps(jsonable(summary), indent=2, allow_nan=False))  # γ ∞: null
    return summary


# --- run: every step a configuration implies ----------------------------------------------------

STEPS = ("simulate", "ingest", "measure", "infer", "spectra", "report")
"""The steps of :func:`run`, in order."""


@dataclass(frozen=True)
class Task:
    """One step of a run on one target. ``action()`` does what is left of it and says what it
    did (None: nothing was left); ``current()``, if given, is True when the step's outputs exist,
    are complete and were made with the run's settings, so that ``action`` is not called (steps
    without it, those of the store protocol, are no-ops when complete)."""

    step: str
    target: str
    action: Callable[[], str | None]
    current: Callable[[], bool] | None = None


def steps_selected(until: str | None = None, only: str | None = None) -> tuple[str, ...]:
    """The steps of a run up to ``until`` (included), or ``only`` that one."""
    for name in (until, only):
        if name is not None and name not in STEPS:
            raise ValueError(f"unknown step {name!r}; steps: {', '.join(STEPS)}")
    if until is not None and only is not None:
        raise ValueError(f"--until {until} and --only {only}: give one of them")
    if only is not None:
        return (only,)
    return STEPS[:STEPS.index(until) + 1] if until is not None else STEPS


def run(tasks, *, until: str | None = None, only: str | None = None) -> Iterator[tuple[Task, str]]:
    """Do the ``tasks`` of the selected steps in order, skipping those that are current;
    yields ``(task, what it did or "complete")`` as each is done."""
    selected = steps_selected(until, only)
    chosen = [t for t in tasks if t.step in selected]
    for option, step in (("--only", only), ("--until", until)):
        if step is not None and step not in {t.step for t in tasks}:
            raise ValueError(f"{option} {step}: this config has no {step} step (its steps: "
                             f"{', '.join(dict.fromkeys(t.step for t in tasks)) or 'none'})")
    for task in chosen:
        if task.current is not None and task.current():
            yield task, "complete"
        else:
            yield task, task.action() or "complete"


def inference_current(results, group: str, options: dict) -> bool:
    """True if ``<group>/inference`` exists and was inferred with ``options`` from the group's
    simulations and observed map as they are now."""
    from . import query

    if "inference" not in query.groups(results).get(group, []):
        return False
    held = query.open_part(results, group, "inference")
    sims, observed = query.open_part(results, group, "sims"), query.open_part(results, group, "observed")
    chosen = options.get("sims")
    expect = {**{f"infer_{k}": v for k, v in options.items() if k != "sims"}, "infer_sims": _sims_label(chosen),
              "observed_observed_sha256": observed.attrs.get("observed_sha256")}
    nsim = sims.sizes["sim"] if chosen is None else len(chosen)
    return int(held.nsim) == nsim and store.same_attrs(held.attrs, expect)


def _check_spectra_maps(results, group: str, maps) -> None:
    """ValueError unless the map store ``maps`` is one ``results``/``group`` was measured from:
    the same observed map, and the attrs the group records of its maps."""
    from . import query
    from .ensembles import MapStore

    measured = query.open_part(results, group, "observed").attrs.get("observed_sha256")
    held = store.observed_map(maps)
    if measured and held and held[1].get("observed_sha256") != measured:
        raise ValueError(f"map store {maps} holds another observed map than the one measured in {results}/{group} "
                         f"(sha256 {held[1].get('observed_sha256', '?')[:12]} against {measured[:12]}); give the "
                         "map store the group was measured from")
    recorded = query.open_part(results, group, "sims").attrs
    mine = MapStore(maps).attrs()
    differ = store.differences(recorded, {k: v for k, v in mine.items() if k in recorded})
    if differ:
        raise ValueError(f"map store {maps} holds other maps than those measured in {results}/{group}: "
                         + ", ".join(f"{k} {want!r} in the store, {have!r} in the results" for k, have, want in differ)
                         + "; give the map store the group was measured from")


def spectra_current(results, group: str, maps, footprint, *, nsims: int = 100, apodization_deg: float = 5.0,
                    noise=None) -> bool:
    """True if ``<group>/spectra`` holds the spectra :func:`spectra` would compute (an error
    if ``maps`` is not a store the group was measured from)."""
    from . import report as reports

    _check_spectra_maps(results, group, maps)
    if not (Path(results) / group / "spectra" / "zarr.json").exists():
        return False
    footprint = reports.checked_footprint(results, group, footprint)
    settings = reports.spectra_settings(maps, footprint, nsims, apodization_deg, noise)
    return store.same_attrs(store.open_dataset(results, f"{group}/spectra").attrs, settings)


def spectra(results, group: str, maps, footprint, *, nsims: int = 100, apodization_deg: float = 5.0,
            noise=None) -> xr.Dataset | None:
    """The EE spectra of the map store ``maps`` (:func:`ensemble.report.spectra`) and, with a
    noise-only map store ``noise``, the data's γ, written to ``<group>/spectra`` unless it holds
    them for these settings and maps already. Returns them, or None (writing nothing) if the
    maps' lmax is too low for any band (:func:`ensemble.report.spectra_skipped`)."""
    from . import report as reports

    if nsims < 2:
        raise ValueError(f"spectra of {nsims} simulations: expected at least 2")
    options = {"nsims": nsims, "apodization_deg": apodization_deg, "noise": noise}
    if not spectra_current(results, group, maps, footprint, **options):
        if reports.spectra_skipped(maps) is not None:
            return None
        footprint = reports.checked_footprint(results, group, footprint)
        settings = reports.spectra_settings(maps, footprint, nsims, apodization_deg, noise)
        ds = reports.spectra(maps, footprint, nsims=nsims, apodization_deg=apodization_deg, noise=noise)
        with store.writing(results):
            store.write_dataset(ds.assign_attrs(jsonable(settings)), results, f"{group}/spectra")
    return store.open_dataset(results, f"{group}/spectra").load()


def report_current(results, group: str, out, *, maps=None, footprint=None, spectra_sims: int = 100,
                   apodization_deg: float = 5.0, noise=None, noise_group: str | None = None,
                   config_text: str | None = None) -> bool:
    """True if ``out`` holds the report :func:`report` would write (with these arguments) from
    the inference and spectra as they are now."""
    from . import report as reports

    options = {"nsims": spectra_sims, "apodization_deg": apodization_deg, "noise": noise}
    spec = None
    if maps is not None and reports.spectra_skipped(maps) is None:
        if not spectra_current(results, group, maps, footprint, **options):
            return False
        spec = spectra(results, group, maps, footprint, **options)
    return reports.is_current(results, group, out, spectra=spec, noise_group=noise_group, config_text=config_text)
