"""The steps of an analysis, each a function of plain objects: an ensemble
(:class:`ensemble.ensembles.Ensemble`), a :class:`MeasurementSpec`, store paths and an
:class:`ensemble.compute.Executor`. The command line only parses arguments and calls them;
notebooks call the same functions.

- :func:`simulate`: an ensemble's maps into a map store;
- :func:`ingest`: prepared sources' maps into map stores, each file read once;
- :func:`measure`: an ensemble (generated, stored or prepared) into a result group;
- :func:`infer`: observed against simulations, written to ``<group>/inference``;
- :func:`report`: figures and summary of a result group;
- :func:`sensitivity`: the toy nSI study.

Every writing step holds the store's lock and writes by the store protocol of
:mod:`ensemble.store`, so an interrupted run is completed by running it again, and a rerun
after a finished run does nothing.
"""

from __future__ import annotations

import warnings
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import xarray as xr

from . import store
from .compute import Executor, check_memory, task_bytes
from .measurement import MeasurementSpec, labelled
from .conventions import PROVENANCE_KEYS, digest, jsonable
from .provenance import provenance_attrs


class Interrupted(RuntimeError):
    """A step stopped by the user; what was written is kept and a rerun resumes it."""

    def __init__(self, done: int, total: int):
        super().__init__(f"interrupted; {done} of {total} sims done; rerun the same command to resume")
        self.done, self.total = done, total


class IngestWarning(UserWarning):
    """An assumption made or a doubt raised while reading a source's files."""


def _resolve(executor: Executor | None) -> Executor:
    return executor if executor is not None else Executor()


def _run(executor: Executor, fn, chunks, *args, table: store.Table, label: str):
    """Run ``fn((lo, hi, ids), *args)`` for every chunk; Ctrl-C becomes :class:`Interrupted`."""
    items = [(lo, hi, table.sims[lo:hi]) for lo, hi in chunks]
    done = int(table.complete.sum()) - sum(int(table.complete[lo:hi].sum()) for lo, hi in chunks)
    try:
        for lo, hi in executor.map(fn, items, *args, label=label, weights=[hi - lo for lo, hi, _ in items]):
            done += hi - lo
    except KeyboardInterrupt:
        raise Interrupted(done, table.sims.size) from None
    return [lo for lo, _ in chunks]


# --- simulate -----------------------------------------------------------------------------------

def _simulate_chunk(item, ensemble, path: str) -> tuple[int, int]:
    lo, hi, ids = item
    maps = ensemble.draw_batch(ids, dtype=np.float32)
    store.write_chunk(path, None, xr.Dataset({"maps": (("sim", "field", "cell_ids"), maps)}), lo, hi)
    return lo, hi


def _observed_to_store(path: Path, ensemble) -> None:
    """Write the ensemble's observed map unless the store holds this one; an error if the
    store holds another."""
    observed = ensemble.observed()
    if observed is None:
        return
    maps, attrs = observed
    held = store.observed_map(path)
    if held is not None:
        if held[1]["observed_sha256"] != digest(np.asarray(maps, dtype=np.float32)):
            raise store.StoreMismatch(
                f"map store {path}: holds another observed map ({held[1]['observed_sha256']}, "
                f"{held[1].get('generator', '')}) than the run's; use another store")
        return
    store.write_observed_map(path, maps, attrs)


def simulate(ensemble, path, *, chunk_size: int = 16, executor: Executor | None = None,
             config: dict | None = None) -> list[int]:
    """Create, append to or resume the map store at ``path`` so that it holds every sim of
    ``ensemble`` (and its observed map). chunk_size: sims per chunk (fixed at creation);
    config: the run's configuration, recorded as a hash. Returns the start positions of the
    chunks written by this call."""
    executor = _resolve(executor)
    path = Path(path)
    attrs = {**ensemble.attrs(), "chunk_size": chunk_size, **provenance_attrs(config)}
    check_memory(executor, task_bytes(ensemble.nside, attrs.get("lmax", 3 * ensemble.nside - 1), chunk_size),
                 f"simulate {path}")
    with store.writing(path):
        table = store.open_table(path, None, store.map_template(ensemble.nside, attrs.get("units", "")), ensemble.sims,
                                 chunk=chunk_size, attrs=attrs, label=f"map store {path}")
        _observed_to_store(path, ensemble)
        return _run(executor, _simulate_chunk, table.pending(), executor.share(ensemble), str(path), table=table,
                    label=f"simulate {path.name}")


# --- measure ------------------------------------------------------------------------------------

def _measure_chunk(item, ensemble, spec: MeasurementSpec, results: str, group: str) -> tuple[int, int]:
    lo, hi, ids = item
    ds = spec.measure(labelled(ensemble.draw_batch(ids, dtype=np.float32), ids))
    store.write_chunk(results, f"{group}/sims", ds, lo, hi)
    return lo, hi


def _measure_observed(ensemble, spec: MeasurementSpec, results: Path, group: str, attrs: dict) -> None:
    """Measure the observed map unless the group holds the measurement of this very map (its
    content hash); a changed observed map is measured again, with a warning."""
    observed = ensemble.observed()
    if observed is None:
        return
    maps, obs_attrs = observed
    maps = np.asarray(maps, dtype=np.float32)
    sha = digest(maps)
    part = results / group / "observed"
    if (part / "zarr.json").exists():
        held = store.open_dataset(results, f"{group}/observed").attrs
        if held.get("observed_sha256") == sha and store.same_attrs(held, spec.attrs()):
            return
        if held.get("observed_sha256") != sha:
            warnings.warn(f"result store {results} group {group!r}: the observed map changed "
                          f"({held.get('observed_sha256')} → {sha}); measuring it again", stacklevel=3)
    ds = spec.measure(maps, what="the observed map")
    ds.attrs = jsonable({**attrs, **{k: v for k, v in obs_attrs.items() if k not in PROVENANCE_KEYS},
                         "observed_sha256": sha})
    store.write_dataset(ds, results, f"{group}/observed")


def measure(ensemble, results, spec: MeasurementSpec, *, group: str = "default", chunk_size: int | None = None,
            executor: Executor | None = None, config: dict | None = None) -> list[int]:
    """Measure every sim of ``ensemble`` not yet complete in ``results``/``group``, and its
    observed map unless measured already. chunk_size: sims per result chunk (default 16;
    fixed at creation); other settings need another group (else
    StoreMismatch). Returns the start positions of the chunks measured by this call."""
    executor = _resolve(executor)
    results = Path(results)
    attrs = {**ensemble.attrs(), **spec.attrs()}
    chunk = chunk_size or 16
    check_memory(executor, task_bytes(ensemble.nside, attrs.get("lmax", 3 * ensemble.nside - 1), chunk),
                 f"measure {results}")
    with store.writing(results):
        table = store.open_table(results, f"{group}/sims", spec.template(ensemble.nside), ensemble.sims, chunk=chunk,
                                 attrs={**attrs, **provenance_attrs(config)},
                                 label=f"result store {results} group {group!r}")
        _measure_observed(ensemble, spec, results, group, {**attrs, **provenance_attrs(config)})
        return _run(executor, _measure_chunk, table.pending(), executor.share(ensemble), executor.share(spec),
                    str(results), group, table=table, label=f"measure {group}")


# --- infer and report ---------------------------------------------------------------------------

def infer(results, group: str | None = None, *, estimator: str = "add-one", limits: str = "index",
          nu_range: tuple[float, float] = (-2.0, 2.0), beta: bool = True, config: dict | None = None) -> xr.Dataset:
    """Infer observed vs sims of ``results``/``group`` (:func:`ensemble.inference.infer`) and
    write ``<group>/inference`` (replacing an earlier one atomically). Returns it (lazy)."""
    from . import inference, query

    results = Path(results)
    group = query.resolve_group(results, group)
    sims, observed = query.open_part(results, group, "sims"), query.open_part(results, group, "observed")
    options = {"estimator": estimator, "limits": limits, "nu_range": tuple(nu_range), "beta": beta}
    ds = inference.infer(observed, sims, **options).load()
    attrs = {(f"results_{k}" if k in PROVENANCE_KEYS else k): v for k, v in sims.attrs.items()}
    attrs.update({f"observed_{k}": v for k, v in observed.attrs.items()
                  if k not in PROVENANCE_KEYS and sims.attrs.get(k) != v})
    ds.attrs = jsonable({**attrs, "results_store": f"{results}/{group}",
                         **{f"infer_{k}": (list(v) if isinstance(v, tuple) else v) for k, v in options.items()},
                         **provenance_attrs(config)})
    with store.writing(results):
        store.write_dataset(ds, results, f"{group}/inference")
    return query.open_part(results, group, "inference")


def report(results, group: str | None, out, *, maps=None, footprint=None, spectra_sims: int = 100,
           apodization_deg: float = 5.0, alpha_nu: float = 0.0, reinfer: bool = False,
           infer_options: dict | None = None, config: dict | None = None) -> list[Path]:
    """Figures and summary of ``results``/``group`` in ``out`` (inferring first if the group
    has no inference, or if ``reinfer``); maps: a map store for the power spectra."""
    from . import query
    from . import report as reports

    group = query.resolve_group(results, group)
    if reinfer or "inference" not in query.groups(results)[group]:
        infer(results, group, **(infer_options or {}), config=config)
    return reports.write_report(results, group, out, maps=maps, footprint=footprint, spectra_sims=spectra_sims,
                                apodization_deg=apodization_deg, alpha_nu=alpha_nu)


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


def _ingest_sim(item, ensembles: dict, targets: dict) -> tuple[int, dict, list[str]]:
    """Prepare simulation ``sim`` for every kind of ``targets`` (kind → (store path, position))
    and write it; a kind whose parts are ingested too is summed from them, each file read once.
    Returns ``(sim, {kind: None or the read error}, notes)``."""
    from .planck import sum_simulation

    sim, kinds = item
    sums = {k: ensembles[k].source.parts.get(k, ()) for k in kinds}
    needs = {k: p if p and set(p) <= ensembles.keys() else (k,) for k, p in sums.items()}
    order = sorted(kinds, key=lambda k: needs[k] != (k,))  # sums last, from the parts already read
    read, status, notes = {}, {}, []
    for i, kind in enumerate(order):
        for p in needs[kind]:
            if p not in read:
                read[p] = _read(ensembles[p], sim)
                if read[p][0]:
                    notes.extend(n for n in read[p][1].attrs.get("notes", []) if n not in notes)
        got = [read[p] for p in needs[kind]]
        for p in set(needs[kind]) - {p for k in order[i + 1:] for p in needs[k]}:
            del read[p]
        failed = [msg for ok, msg in got if not ok]
        if failed:
            status[kind] = "; ".join(failed)
            continue
        maps = got[0][1] if len(got) == 1 else sum_simulation([m for _, m in got])
        del got
        path, pos = targets[kind][sim]
        prepared = ensembles[kind].prepare(maps).astype(np.float32)[None]
        store.write_chunk(path, None, xr.Dataset({"maps": (("sim", "field", "cell_ids"), prepared)}), pos, pos + 1)
        status[kind] = None
        del maps
    return sim, status, notes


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
    reports, targets = {}, {}
    with ExitStack() as locks:
        for kind, path in stores.items():
            locks.enter_context(store.writing(path))
            reports[kind], targets[kind] = _open_ingested(kind, Path(path), ensembles[kind], sims, config)
        lacking = [k for k in stores if store.observed_map(stores[k]) is None]
        shared = executor.share(ensembles)
        for observed in executor.map(_prepare_observed, [lacking], shared, label="observed maps") if lacking else []:
            for kind, (maps, attrs) in zip(lacking, observed):
                _warn_notes(attrs.get("notes", []))
                store.write_observed_map(stores[kind], maps, attrs)
        ids = sorted(set().union(*(t.keys() for t in targets.values())))
        items = [(sim, [k for k in stores if sim in targets[k]]) for sim in ids]
        try:
            for sim, status, notes in executor.map(_ingest_sim, items, shared, targets, label="ingest"):
                _warn_notes(notes)
                for kind, error in status.items():
                    if error is None:
                        reports[kind].prepared.append(sim)
                    else:
                        reports[kind].bad[sim] = error
                    if notes:
                        reports[kind].notes[sim] = notes
        except KeyboardInterrupt:
            done = sum(len(r.prepared) for r in reports.values())
            raise Interrupted(done, sum(len(t) for t in targets.values())) from None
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


def _open_ingested(kind: str, path: Path, ensemble, sims, config: dict | None) -> tuple[StoreReport, dict]:
    """Open (or create) the map store of ``kind`` for the ids of ``sims`` its source offers;
    its report and the sims still to write, ``{sim: (path, position)}``."""
    checked = {**ensemble.attrs(), "sim_kind": kind}  # before the listing of the simulations
    offered = np.asarray(ensemble.sims, dtype=np.int64)
    wanted = offered if sims is None else store.sim_ids(sims)
    ids, unavailable = wanted[np.isin(wanted, offered)], wanted[~np.isin(wanted, offered)]
    table = store.open_table(path, None, store.map_template(ensemble.nside, checked.get("units", "")), ids, chunk=1,
                             attrs={**checked, "chunk_size": 1, **provenance_attrs(config)},
                             label=f"map store {path}")
    store.set_attrs(path, {**ensemble.source.listing(), "unavailable_sims": unavailable.tolist()})
    todo = {int(s): (str(path), int(p)) for p, s in enumerate(table.sims) if not table.complete[p]}
    return StoreReport(kind, path, unavailable=unavailable.tolist()), todo


def _warn_notes(notes) -> None:
    for note in notes:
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
    if report.notes:
        group.attrs["notes"] = {**group.attrs.get("notes", {}), **{str(k): v for k, v in report.notes.items()}}
    report.held = len(written)
    report.prepared.sort()


# --- the demo and the sensitivity study ---------------------------------------------------------

def demo(*, nside: int = 128, fwhm_arcmin: float = 60.0, galactic_cut: float = 12.7, thresholds: int = 33,
         strength: float = 1.0, nsims: int = 200, seed: int = 2026, executor: Executor | None = None) -> str:
    """α and D of an SI map and of a planted-anisotropy map against ``nsims`` Planck 2018 ΛCDM
    E-mode simulations; returns the table as text."""
    from . import beams, generators, inference, masks, spectra, statistics
    from .ensembles import Generated
    from .measurement import measured

    lmax = 3 * nside - 1
    cl = spectra.planck2018_lcdm("EE", lmax)
    bl = beams.gaussian_beam(fwhm_arcmin, lmax, spin=2)
    footprint = masks.Footprint(masks.galactic_cut(nside, galactic_cut), name=f"|b|>{galactic_cut:g}")
    spec = MeasurementSpec(footprint, statistics.Thresholds.uniform(-2, 2, thresholds), directions_nside=None)
    sims = measured(Generated(generators.GaussianSI(cl, nside, root_seed=seed, bl=bl), range(nsims)), spec,
                    executor=executor, dtype=np.float64, label="demo simulations")
    maps = {"SI map": generators.GaussianSI(cl, nside, root_seed=seed + 1, bl=bl),
            "planted": generators.PlantedAnisotropy(cl, nside, strength, root_seed=seed + 1, bl=bl)}
    results = {name: inference.infer(spec.measure(gen.draw(0)), sims, beta=False) for name, gen in maps.items()}
    lines = [f"Planck 2018 LCDM EE, Nside {nside}, lmax {lmax}, {fwhm_arcmin:g}' FWHM, mask {footprint.name} "
             f"(f_sky {footprint.fsky:.3f}), {thresholds} thresholds (dnu {spec.thresholds.dnu:g}), "
             f"{nsims} SI simulations",
             f"{'nu':>6} {'sims: median':>13} {'68% limits':>17} " + " ".join(f"{n:>10}" for n in results)]
    sim_alpha = next(iter(results.values())).alpha
    for k, nu in enumerate(spec.thresholds.nu):
        med, low, high = (float(sim_alpha.sel(result=r)[k]) for r in ("median", "low", "high"))
        row = " ".join(f"{float(r.alpha.sel(result='value')[k]):10.4f}" for r in results.values())
        lines.append(f"{nu:6.3f} {med:13.4f}   [{low:.4f}, {high:.4f}] {row}")
    for label, pick in [("alpha Fisher p", lambda r: float(r.alpha_fisher_p)),
                        ("alpha calibrated p", lambda r: float(r.alpha_calibrated_p)),
                        ("D", lambda r: float(r.D.sel(result="value"))),
                        ("D p", lambda r: float(r.D.sel(result="p")))]:
        lines.append(f"{label:>39} " + " ".join(f"{pick(r):10.4g}" for r in results.values()))
    lines.append(f"{'D of the simulations: median':>39} {float(sims.D.median()):10.4f}")
    return "\n".join(lines)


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
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
