"""Command-line interface: ``ensemble <command>``. It parses arguments, builds the run's objects
(:mod:`ensemble.runs`) and calls the steps of :mod:`ensemble.pipeline`."""

from __future__ import annotations

import argparse
import ctypes
import gc
import math
import os
import sys
import warnings
from pathlib import Path


def _config(args):
    """The run config with the command-line overrides (scheduler)."""
    from .config import load_config, overridden

    cfg = load_config(args.config)
    if getattr(args, "scheduler", None):
        compute = overridden(cfg.compute, f"--scheduler {args.scheduler}", scheduler=args.scheduler)
        cfg = cfg.model_copy(update={"compute": compute})
    return cfg


def _section(cfg, name: str, path):
    section = getattr(cfg, name)
    if section is None:
        raise ValueError(f"config {path}: no '{name}' section")
    return section


def _chunked(section, args):
    """``section`` (simulate or measure) with the ``--chunk-size`` given, checked as the config is."""
    from .config import overridden

    if not args.chunk_size:
        return section
    return overridden(section, f"--chunk-size {args.chunk_size}", chunk_size=args.chunk_size)


def _executor(cfg, args):
    from .compute import scheduler

    return scheduler(**cfg.compute.settings(), progress=not args.quiet)


def _run_config(cfg, args, until: str | None = None, only: str | None = None) -> int:
    """Every step of ``cfg`` (or those ``until`` / ``only`` select), then the headline numbers."""
    from . import pipeline, runs
    from .atomic import write_text
    from .config import dump_config

    steps = pipeline.steps_selected(until, only)
    resolved, text = runs.resolved_path(cfg), dump_config(cfg)
    with _executor(cfg, args) as executor:
        for task, what in pipeline.run(runs.tasks(cfg, executor), until=until, only=only):
            print(f"{task.step:<9} {task.target}: {what}", flush=True)
    if not resolved.exists() or resolved.read_text() != text:  # the settings of the steps that ran
        resolved.parent.mkdir(parents=True, exist_ok=True)
        write_text(resolved, text)
    if cfg.measure is not None and "report" in steps:
        print(_headline(runs.report_dir(cfg)))
    print(f"resolved config: {resolved}")
    return 0


def _headline(out: Path) -> str:
    """The run's headline numbers (from its summary) and where its report is."""
    import json

    from .report import combined_rows

    n = json.loads((out / "summary.json").read_text())
    extra = "".join(f", {label} {'undefined' if n[key] is None else f'{n[key]:.4g}'}" for key, label in
                    (*combined_rows(n), ("gamma", "gamma"), ("D_noise_median_sims", "noise-only median D"))
                    if key in n)
    return (f"{n['n_sims']} sims, mask {n['mask']} (f_sky {n['fsky']:.3f}): alpha Fisher p {n['alpha_fisher_p']:.4g}, "
            f"calibrated p {n['alpha_calibrated_p']:.4g}; D {n['D']:.4g} (p {n['D_p']:.4g}, sims' median "
            f"{n['D_median_sims']:.4g}){extra}\nreport: {out / 'report.html'}")


def _run(args) -> int:
    return _run_config(_config(args), args, args.until, args.only)


def _demo(args) -> int:
    from importlib.resources import files

    from .config import load_config
    from .store import check_folder

    folder = Path(args.folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"demo folder {folder}: is a file; give a folder (new or existing)")
    check_folder(folder, "demo folder")
    folder.mkdir(parents=True, exist_ok=True)
    embedded = files("ensemble.data") / "demo.yaml"
    (folder / "demo.yaml").write_text(embedded.read_text())
    return _run_config(load_config(folder / "demo.yaml", base=folder), args)


def _config_command(args) -> int:
    from .config import dump_config, json_schema

    if args.action == "schema":
        sys.stdout.write(json_schema())
        return 0
    if args.config is None:
        raise ValueError(f"config {args.action}: give the config file")
    cfg = _config(args)
    if args.action == "show":
        sys.stdout.write(dump_config(cfg))
    else:
        from .runs import check

        check(cfg)
        print(f"config {args.config}: valid")
    return 0


def _simulate(args) -> int:
    from . import pipeline, runs

    cfg = _config(args)
    sim = _chunked(_section(cfg, "simulate", args.config), args)
    ensemble = runs.generated(cfg, sim.sims.ids())
    with _executor(cfg, args) as executor:
        written = pipeline.simulate(ensemble, sim.store, chunk_size=sim.chunk_size,
                                    executor=executor, config=runs.recorded(cfg, "generator", "simulate"))
    if not args.quiet:
        print(f"map store {sim.store}: sims {sim.sims.start}..{sim.sims.stop - 1}, wrote {len(written)} chunks")
    return 0


def _measure(args) -> int:
    from . import pipeline, query, runs

    cfg = _config(args)
    m = _chunked(_section(cfg, "measure", args.config), args)
    ensemble = runs.measured_ensemble(cfg)
    spec = runs.spec(m, ensemble.nside)
    with _executor(cfg, args) as executor:
        written = pipeline.measure(ensemble, m.results, spec, group=m.group, chunk_size=m.chunk_size,
                                   executor=executor, config=runs.recorded(cfg, "generator", "measure"))
    if not args.quiet:
        none = "" if "observed" in query.groups(m.results)[m.group] else " (the maps have no observed map)"
        print(f"result store {m.results} group {m.group!r}: {ensemble.sims.size} sims{none}, measured "
              f"{len(written)} chunks")
    return 0


def _ingest(args) -> int:
    from . import pipeline, runs

    cfg = _config(args)
    ing = _section(cfg, "ingest", args.config)
    ensembles = runs.prepared_ensembles(cfg)
    with _executor(cfg, args) as executor:
        reports = pipeline.ingest(ensembles, ing.stores, ing.ids(), skip_bad_files=ing.skip_bad_files,
                                  executor=executor, config=runs.recorded(cfg, "source", "ingest"))
    for r in reports:
        extra = f", {len(r.unavailable)} requested not offered by the source" if r.unavailable else ""
        print(f"map store {r.path} ({r.kind}): {r.held} sims, prepared {len(r.prepared)} now{extra}")
    return 0


def _results_target(args):
    """``(config or None, result store, group or None)`` of ``infer`` / ``report``: the target
    is a YAML run config (its ``measure.results`` and ``measure.group``) or a result store."""
    from .config import load_config

    target = Path(args.target)
    if not target.is_file():
        return None, target, args.group
    cfg = load_config(target)
    m = _section(cfg, "measure", target)
    return cfg, m.results, args.group or m.group


def _infer_options(args, cfg, held: dict | None = None) -> dict:
    """The inference options of ``infer`` / ``report``: the config's (or ``held``, those of an
    inference made before, or the defaults) with the command line's in place of them."""
    from .config import InferConfig, overridden
    from .runs import measured_ids

    if args.nu_range and not args.nu_range[0] <= args.nu_range[1]:
        raise ValueError(f"--nu-range {args.nu_range[0]:g} {args.nu_range[1]:g}: expected LOW <= HIGH")
    given = {"estimator": args.estimator, "limits": args.limits,
             "nu_range": tuple(args.nu_range) if args.nu_range else None}
    given = {k: v for k, v in given.items() if v is not None}
    where = " ".join(f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, tuple) else v}"
                     for k, v in given.items())
    held = dict(held or {})
    sims = held.pop("sims", None)
    options = overridden(cfg.infer if cfg else InferConfig(**held), where, **given).model_dump()
    return {**options, "sims": measured_ids(cfg) if cfg else sims}


def _infer(args) -> int:
    from . import pipeline, report, runs

    cfg, results, group = _results_target(args)
    if cfg is not None and group == cfg.measure.group:
        runs.check_observed(cfg)
    ds = pipeline.infer(results, group, **_infer_options(args, cfg),
                        config=runs.recorded(cfg, "generator", "measure", "infer") if cfg else None)
    if not args.quiet:
        n = report.summary(ds)
        print(f"inference {n['results_store']}/inference: {n['n_sims']} sims, alpha Fisher p {n['alpha_fisher_p']:.4g}, "
              f"calibrated p {n['alpha_calibrated_p']:.4g}, D {n['D']:.4g} (p {n['D_p']:.4g}, "
              f"sims' median {n['D_median_sims']:.4g})")
    return 0


def _report(args) -> int:
    from . import masks, pipeline, query, runs
    from .config import ReportConfig, dump_config
    from .ensembles import MapStore

    cfg, results, group = _results_target(args)
    group = query.resolve_group(results, group)
    rep = cfg.report if cfg else ReportConfig()
    nside = int(query.open_part(results, group, "sims").attrs["nside"])
    if cfg is not None:
        footprint = runs.footprint(cfg.measure.mask, nside)
        maps = args.maps or runs.spectra_maps(cfg)
    else:
        footprint = None if args.galactic_cut is None else masks.Footprint(
            masks.galactic_cut(nside, args.galactic_cut), name=f"|b|>{args.galactic_cut:g}")
        maps = args.maps
    if args.maps is not None:
        MapStore(args.maps)  # a map store, or one line saying what it is
    maps = Path(maps) if maps is not None and Path(maps).exists() else None
    out = Path(args.out or (runs.report_dir(cfg) if cfg else Path(results).with_name(f"{Path(results).stem}-report")
                            / group))
    noise = cfg.measure.noise_store if cfg is not None else None
    noise = noise if noise is not None and cfg.measure.noise_group in query.groups(results) else None
    held = None  # a result store alone: its inference's options (and sims) stand unless the command line gives others
    if cfg is None and "inference" in query.groups(results)[group]:
        made = query.open_part(results, group, "inference")
        held = {k: made.attrs[f"infer_{k}"] for k in ("estimator", "limits", "nu_range", "beta")
                if f"infer_{k}" in made.attrs}
        if made.attrs.get("infer_sims", "all") != "all":
            held["sims"] = made.sim_id.values.tolist()
    written = pipeline.report(results, group, out, maps=maps, footprint=footprint,
                              spectra_sims=rep.spectra_sims if args.spectra_sims is None else args.spectra_sims,
                              apodization_deg=rep.apodization_deg, alpha_nu=rep.alpha_nu, reinfer=args.reinfer,
                              infer_options=_infer_options(args, cfg, held),
                              config=runs.recorded(cfg, "generator", "measure", "infer") if cfg else None,
                              noise=noise, noise_group=cfg.measure.noise_group if noise is not None else None,
                              config_text=dump_config(cfg) if cfg else None)
    if not args.quiet:
        print(f"report of {results}/{group} in {out}: " + ", ".join(p.name for p in written))
    return 0


def _query(args) -> int:
    from . import query

    names = [n.strip() for v in args.var or [] for n in v.split(",") if n.strip()] or None
    ds = query.select(query.open_part(args.store, args.group, args.part), names, sim=args.sim, nu=args.nu)
    print(query.to_json(ds) if args.json else query.to_table(ds))
    return 0


def _sources(args) -> int:
    from .sources import list_sources

    rows = [("name", "module", "description"), *list_sources()]
    widths = [max(len(row[k]) for row in rows) for k in range(2)]
    for name, module, description in rows:
        print(f"{name:<{widths[0]}}  {module:<{widths[1]}}  {description}")
    return 0


def _generators(args) -> int:
    from .generators import available_generators

    for name, ep in sorted(available_generators().items()):
        print(f"{name:<16}  {ep.value}")
    return 0


def _lookalikes(args) -> int:
    from .lookalike import write_lookalikes
    from .planck import PlanckSource
    from .sources import available_sources

    known = {c.pipeline for c in available_sources().values() if issubclass(c, PlanckSource) and c.pipeline}
    if not set(args.pipelines) <= known:
        raise ValueError(f"--pipelines: unknown {sorted(set(args.pipelines) - known)}; the sources' pipelines are "
                         f"{sorted(known)}")
    written = write_lookalikes(args.outdir, nside=args.nside, nsims=args.nsims, seed=args.seed,
                               pipelines=tuple(args.pipelines), missing_cmb=tuple(args.missing_cmb))
    print(f"{args.outdir}: " + ", ".join(f"{len(paths)} {kind}" for kind, paths in written.items())
          + f" files at Nside {args.nside}")
    return 0


def _sensitivity(args) -> int:
    from . import pipeline
    from .compute import Executor
    from .report import write_sensitivity_page

    if len(set(args.gamma)) < len(args.gamma):
        raise ValueError(f"--gamma {' '.join(f'{g:g}' for g in args.gamma)}: a gamma is given twice")
    summary = pipeline.sensitivity(
        args.out, dust=args.dust, dust_fwhm_arcmin=args.dust_fwhm_arcmin, anisotropy=args.anisotropy, nside=args.nside,
        fwhm_arcmin=args.fwhm_arcmin, gammas=args.gamma, nsims=args.nsims, thresholds=args.thresholds,
        fsky=args.fsky, std_threshold=args.std_threshold, seed=args.seed, executor=Executor(progress=not args.quiet))
    print(f"{summary['signal']}; mask f_sky {summary['fsky']:.3f}; {args.nsims} SI simulations per gamma")
    print(f"{'gamma':>8} {'alpha Fisher p':>15} {'calibrated p':>13} {'D':>8} {'D p':>8}")
    for r in summary["rows"]:
        print(f"{r['gamma']:8g} {r['alpha_fisher_p']:15.3g} {r['alpha_calibrated_p']:13.3g} {r['D']:8.3f} "
              f"{r['D_p']:8.3g}")
    page = write_sensitivity_page(args.out, summary)
    print(f"written: {args.out}/sensitivity.zarr, sensitivity_{{alpha,D,spectra,maps}}.png, summary.json, {page.name}")
    return 0


def _add_run_options(parser: argparse.ArgumentParser, chunks: bool = True) -> None:
    parser.add_argument("config", help="YAML run configuration")
    parser.add_argument("--scheduler", help="threads | processes | tcp://host:port | jobqueue (overrides the config)")
    if chunks:
        parser.add_argument("--chunk-size", type=_positive, help="sims per chunk (overrides the config)")
    parser.add_argument("--quiet", action="store_true", help="no progress")


def _add_infer_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", help="YAML run configuration, or a result store")
    parser.add_argument("--group", help="result group (default: the config's, or the store's only group)")
    parser.add_argument("--estimator", choices=("add-one", "exact"), help="p-value estimator (overrides the config)")
    parser.add_argument("--limits", choices=("index", "quantile"), help="68%% limits (overrides the config)")
    parser.add_argument("--nu-range", type=_number(), nargs=2, metavar=("LOW", "HIGH"),
                        help="thresholds combined into one p-value (overrides the config)")
    parser.add_argument("--quiet", action="store_true", help="print nothing on success")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ensemble", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="every step of a config (simulate or ingest, measure, infer, spectra, report), "
                                     "skipping what is complete; rerun to resume")
    _add_run_options(run, chunks=False)
    run.add_argument("--until", metavar="STEP",
                     help="stop after this step (simulate ingest measure infer spectra report)")
    run.add_argument("--only", metavar="STEP", help="run this step only")
    run.set_defaults(func=_run)
    demo = sub.add_parser("demo", help="a run of the embedded demo config (a planted anisotropy against 200 SI "
                                       "simulations) into a folder, with report.html")
    demo.add_argument("folder", nargs="?", default="ensemble-demo", help="folder of the run (default: ensemble-demo)")
    demo.add_argument("--quiet", action="store_true", help="no progress")
    demo.set_defaults(func=_demo)
    conf = sub.add_parser("config", help="check a config without running it, show it resolved, or print the "
                                         "JSON schema of configs")
    conf.add_argument("action", choices=("check", "show", "schema"))
    conf.add_argument("config", nargs="?", help="YAML run configuration (check, show)")
    conf.set_defaults(func=_config_command)
    simulate = sub.add_parser("simulate", help="build, append to or resume a map store")
    _add_run_options(simulate)
    simulate.set_defaults(func=_simulate)
    measure = sub.add_parser("measure", help="measure a map store or a streamed generator into a result store")
    _add_run_options(measure)
    measure.set_defaults(func=_measure)
    ingest = sub.add_parser("ingest", help="prepare a source's observed map and simulations into map stores "
                                           "(resumable)")
    _add_run_options(ingest, chunks=False)
    ingest.set_defaults(func=_ingest)
    infer = sub.add_parser("infer", help="p-values, limits and combined p-values of a result group, "
                                         "written to <results>/<group>/inference")
    _add_infer_options(infer)
    infer.set_defaults(func=_infer)
    report = sub.add_parser("report", help="figures (PNG) and summary of a result group")
    _add_infer_options(report)
    report.add_argument("--out", help="output directory (default: <results>-report/<group>)")
    report.add_argument("--maps", help="map store for the EE power spectra (default: the config's)")
    report.add_argument("--spectra-sims", type=int, help="sims in the power spectra (default 100)")
    report.add_argument("--galactic-cut", type=float, help="|b| cut (deg) of the results' mask, without a config "
                                                           "(default: full sky)")
    report.add_argument("--reinfer", action="store_true", help="rerun the inference even if stored")
    report.set_defaults(func=_report)
    query = sub.add_parser("query", help="print variables of a result group by label (table or JSON)")
    query.add_argument("store", help="result store")
    query.add_argument("--group", help="result group (default: the store's only group)")
    query.add_argument("--part", choices=("sims", "observed", "inference"), default="inference")
    query.add_argument("--var", action="append", help="variable(s), repeatable or comma-separated "
                                                        "(default: the statistics of the part)")
    query.add_argument("--sim", help="simulation ids: 3 or 3:5 (ids 3 and 4)")
    query.add_argument("--nu", help="thresholds: 0 (the nearest) or -1:1 (all in [-1, 1])")
    query.add_argument("--json", action="store_true", help="JSON instead of a text table")
    query.set_defaults(func=_query)
    sources = sub.add_parser("sources", help="list the map sources (built-in and plug-ins)")
    sources.set_defaults(func=_sources)
    gens = sub.add_parser("generators", help="list the map generators (built-in and plug-ins)")
    gens.set_defaults(func=_generators)
    lookalikes = sub.add_parser("lookalikes", help="write synthetic files in the Planck PR3 / FFP10 layouts")
    lookalikes.add_argument("outdir")
    lookalikes.add_argument("--nside", type=int, default=256)
    lookalikes.add_argument("--nsims", type=int, default=12, help="CMB and noise simulations 0..nsims-1")
    lookalikes.add_argument("--pipelines", nargs="+", default=["smica"], help="smica nilc sevem commander")
    lookalikes.add_argument("--missing-cmb", nargs="*", type=int, default=[], help="CMB ids left out (as FFP10's 970)")
    lookalikes.add_argument("--seed", type=int, default=0)
    lookalikes.set_defaults(func=_lookalikes)
    sens = sub.add_parser("sensitivity", help="the toy nSI study: an nSI map plus SI noise at several gamma "
                          "against SI simulations of its spectrum")
    sens.add_argument("--dust", help="FFP10 353 GHz dust Q/U file (default: a synthetic dust-like nSI map)")
    sens.add_argument("--dust-fwhm-arcmin", type=_number(low=0), default=5.0, help="beam of the dust file")
    sens.add_argument("--anisotropy", type=_number(low=0), default=0.1,
                      help="strength of the synthetic map's alignment")
    sens.add_argument("--nside", type=_nside, default=128)
    sens.add_argument("--fwhm-arcmin", type=_number(low=0), default=60.0)
    sens.add_argument("--gamma", type=_number(above=0, infinite=True), nargs="+",
                      default=[float("inf"), 2.0, 1.0, 0.5], help="signal-to-noise ratios (inf: no noise)")
    sens.add_argument("--nsims", type=_number(int, low=2), default=1000)
    sens.add_argument("--thresholds", type=_number(int, low=2), default=33)
    sens.add_argument("--fsky", type=_number(above=0, high=1), default=0.6,
                      help="keep the quietest fraction of Nside-16 superpixels")
    sens.add_argument("--std-threshold", type=_number(above=0),
                      help="or keep superpixels with std below this (map units, e.g. 6 uK)")
    sens.add_argument("--seed", type=_number(int, low=0), default=2026)
    sens.add_argument("--out", default="sensitivity")
    sens.add_argument("--quiet", action="store_true")
    sens.set_defaults(func=_sensitivity)
    return parser


def _error_line(exc: BaseException) -> str:
    """One line for an error: a file-system error names its path and its cause."""
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        return f"cannot write or read {where}: {exc.strerror}" if where else exc.strerror
    return str(exc)


def _number(kind=float, low: float = -math.inf, above: float | None = None, high: float = math.inf,
            infinite: bool = False):
    """An argparse type: a finite number of ``kind`` (or +inf, if ``infinite``) in [low, high]
    and, if given, > ``above``."""
    bounds = " and ".join(filter(None, (f">= {low:g}" if low > -math.inf else "", f"> {above:g}" if above is not None
                                        else "", f"<= {high:g}" if high < math.inf else "")))
    wanted = f"{'an integer' if kind is int else 'a number'}{' ' + bounds if bounds else ''}{' or inf' * infinite}"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}") from None
        if value == math.inf and infinite:
            return value
        if not (math.isfinite(value) and low <= value <= high and (above is None or value > above)):
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}")
        return value

    return parse


def _nside(text: str) -> int:
    """An argparse type: an Nside (a power of 2) of at least 16, the superpixels of the study's mask."""
    value = _number(int, low=16)(text)
    if value & (value - 1):
        raise argparse.ArgumentTypeError(f"expected a power of 2 >= 16, got {text!r}")
    return value


_positive = _number(int, low=1)
"""An argparse type: an integer >= 1."""


GC_THRESHOLD = 50_000
"""Allocations between two collections of the youngest generation in the program (default 700)."""

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
"""glibc's ``mallopt`` parameters (malloc.h)."""

HEAP_LIMIT = 64 << 20
"""Bytes up to which the program's allocations come from glibc's heap, and freed memory it
keeps there (glibc's own adaptive limit stops at 32 MB; a map store chunk of 16 Nside-128
sims is 37.7 MB)."""


def _reuse_freed_memory() -> None:
    """On glibc, allocations up to :data:`HEAP_LIMIT` reuse freed heap memory instead of fresh
    pages, whose first touches cost most of reading a chunk file above 32 MB (0.9 against
    0.06–0.12 ms/MB below). Elsewhere (not Linux, or a C library without ``mallopt``) nothing
    changes."""
    if not sys.platform.startswith("linux"):
        return  # (ctypes.CDLL(None), the process's own symbols, is POSIX; macOS has no mallopt)
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is not None:
        mallopt(M_MMAP_THRESHOLD, HEAP_LIMIT)
        mallopt(M_TRIM_THRESHOLD, HEAP_LIMIT)


def main(argv: list[str] | None = None) -> int:
    """Run a command; a failure is one line on stderr (exit 2), an interrupt exit 130.

    Run as the program (``argv`` None), the process collects garbage less often (start-up
    creates some 200,000 long-lived objects, which the default thresholds traverse again and
    again: 0.3 s), spares the objects it leaves at exit the collections of the
    interpreter's shutdown (0.5–1 s after a measure) and reuses freed memory
    (:func:`_reuse_freed_memory`)."""
    if argv is None:
        gc.set_threshold(GC_THRESHOLD, 10, 10)
        _reuse_freed_memory()
    try:
        return _command(argv)
    finally:
        if argv is None:
            gc.freeze()


def _command(argv: list[str] | None) -> int:
    from .compute import Interrupted

    args = build_parser().parse_args(argv)
    label = f"ensemble {args.command}"

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{label}: warning: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = show
        try:
            return args.func(args)
        except Interrupted as exc:
            print(f"{label}: {exc}", file=sys.stderr)
            return 130
        except KeyboardInterrupt:
            print(f"{label}: interrupted; rerun the same command to resume", file=sys.stderr)
            return 130
        except BrokenPipeError:  # the reader of the output went away (`| head`)
            sys.stdout = open(os.devnull, "w")
            return 0
        except (ValueError, KeyError, RuntimeError, OSError) as exc:
            print(f"{label}: error: {_error_line(exc)}", file=sys.stderr)
            return 2


if __name__ == "__main__":
    sys.exit(main())
