"""Command-line interface: ``ensemble <command>``."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _demo(args) -> int:
    from . import beams, generators, inference, masks, spectra, statistics

    nside, lmax = args.nside, 3 * args.nside - 1
    cl = spectra.planck2018_lcdm("EE", lmax)
    bl = beams.gaussian_beam(args.fwhm_arcmin, lmax, spin=2)
    footprint = masks.Footprint(masks.galactic_cut(nside, args.galactic_cut), name=f"|b|>{args.galactic_cut:g}")
    thresholds = statistics.Thresholds.uniform(-2, 2, args.thresholds)
    ensemble = generators.GaussianSI(cl, nside, root_seed=args.seed, bl=bl)
    maps = {
        "SI map": generators.GaussianSI(cl, nside, root_seed=args.seed + 1, bl=bl),
        "planted": generators.PlantedAnisotropy(cl, nside, args.strength, root_seed=args.seed + 1, bl=bl),
    }
    print(f"Planck 2018 LCDM EE, Nside {nside}, lmax {lmax}, {args.fwhm_arcmin:g}' FWHM, mask {footprint.name} "
          f"(f_sky {footprint.fsky:.3f}), {len(thresholds.nu)} thresholds (dnu {thresholds.dnu:g}), "
          f"{args.nsims} SI simulations")
    sims = statistics.measure(ensemble.draw_batch(range(args.nsims)), footprint, thresholds, directions_nside=None)
    results = {}
    for name, gen in maps.items():
        observed = statistics.measure(gen.draw(0), footprint, thresholds, directions_nside=None)
        results[name] = inference.infer(observed, sims, beta=False)
    sim_alpha = next(iter(results.values())).alpha
    print(f"{'nu':>6} {'sims: median':>13} {'68% limits':>17} " + " ".join(f"{n:>10}" for n in results))
    for k, nu in enumerate(thresholds.nu):
        med, low, high = (float(sim_alpha.sel(result=r)[k]) for r in ("median", "low", "high"))
        row = " ".join(f"{float(r.alpha.sel(result='value')[k]):10.4f}" for r in results.values())
        print(f"{nu:6.3f} {med:13.4f}   [{low:.4f}, {high:.4f}] {row}")
    for label, pick in [
        ("alpha Fisher p", lambda r: float(r.alpha_fisher_p)),
        ("alpha calibrated p", lambda r: float(r.alpha_calibrated_p)),
        ("D", lambda r: float(r.D.sel(result="value"))),
        ("D p", lambda r: float(r.D.sel(result="p"))),
    ]:
        print(f"{label:>39} " + " ".join(f"{pick(r):10.4g}" for r in results.values()))
    print(f"{'D of the simulations: median':>39} {float(sims.D.median()):10.4f}")
    return 0


def _run_config(args):
    """The run config with the command-line overrides (scheduler, chunk size)."""
    from .config import ComputeConfig, load_config

    cfg = load_config(args.config)
    if args.scheduler:
        compute = ComputeConfig(**{**cfg.compute.model_dump(), "scheduler": args.scheduler})
        cfg = cfg.model_copy(update={"compute": compute})
    return cfg


def _reporting_errors(handler):
    """Print a configuration or store error as one line on stderr (exit status 2)."""

    def run(args) -> int:
        try:
            return handler(args)
        except (ValueError, FileNotFoundError, RuntimeError) as exc:
            print(f"ensemble {args.command}: error: {exc}", file=sys.stderr)
            return 2

    return run


def _observed(cfg, observed_cfg):
    from .config import build_generator

    if observed_cfg is None:
        return None
    gen = build_generator(observed_cfg.generator(cfg.generator))
    return gen, observed_cfg.sim


@_reporting_errors
def _simulate(args) -> int:
    from . import compute, store
    from .config import build_generator

    cfg = _run_config(args)
    if cfg.simulate is None:
        raise ValueError(f"config {args.config}: no 'simulate' section")
    sim = cfg.simulate
    observed = _observed(cfg, sim.observed)
    if observed is not None:
        gen, i = observed
        observed = (gen.draw(i), {**gen.attrs(), "observed_sim": i})
    with compute.scheduler(cfg.compute) as client:
        written = store.build_map_store(
            sim.store, build_generator(cfg.generator), sim.sims.ids(), expect=cfg.generator.expect(),
            chunk_size=args.chunk_size or sim.chunk_size, observed=observed,
            config=cfg.model_dump(mode="json", include={"generator", "simulate"}), client=client,
            num_threads=cfg.compute.num_threads, progress=not args.quiet)
    if not args.quiet:
        print(f"map store {sim.store}: sims {sim.sims.start}..{sim.sims.stop - 1}, wrote {len(written)} chunks")
    return 0


@_reporting_errors
def _measure(args) -> int:
    from . import compute, measure
    from .config import build_generator

    cfg = _run_config(args)
    m = cfg.measure
    if m is None:
        raise ValueError(f"config {args.config}: no 'measure' section")
    chunk = args.chunk_size or m.chunk_size
    if m.source == "store":
        path = m.store or (cfg.simulate.store if cfg.simulate else None)
        if path is None:
            raise ValueError(f"config {args.config}: measure.store (or simulate.store) is required for source: store")
        source = measure.StoreSource(path, cfg.generator.expect())
    else:
        sims = m.sims or (cfg.simulate.sims if cfg.simulate else None)
        if sims is None:
            raise ValueError(f"config {args.config}: measure.sims (or simulate.sims) is required for source: stream")
        observed = _observed(cfg, cfg.simulate.observed if cfg.simulate else None)
        source = measure.StreamSource(build_generator(cfg.generator), sims.ids(), cfg.generator.expect(),
                                      observed=observed, chunk=chunk or 16)
    with compute.scheduler(cfg.compute) as client:
        done = measure.measure_ensemble(
            source, m.results, m.mask.build(source.nside), m.thresholds.build(), group=m.group,
            directions_nside=m.directions_nside, chunk_size=chunk,
            config=cfg.model_dump(mode="json", include={"generator", "measure"}), client=client,
            num_threads=cfg.compute.num_threads, progress=not args.quiet)
    if not args.quiet:
        print(f"result store {m.results} group {m.group!r}: {source.sims.size} sims, measured {len(done)} chunks")
    return 0


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="YAML run configuration (see configs/)")
    parser.add_argument("--scheduler", help="threads | processes | tcp://host:port | jobqueue (overrides the config)")
    parser.add_argument("--chunk-size", type=int, help="sims per chunk (overrides the config)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _results_target(args):
    """``(config or None, result store, group or None)`` of ``infer`` / ``report``: the target
    is a YAML run config (its ``measure.results`` and ``measure.group``) or a result store."""
    from pathlib import Path

    from .config import load_config

    target = Path(args.target)
    if not target.is_file():
        return None, target, args.group
    cfg = load_config(target)
    if cfg.measure is None:
        raise ValueError(f"config {target}: no 'measure' section (it names the result store)")
    return cfg, cfg.measure.results, args.group or cfg.measure.group


def _infer_options(args, cfg) -> dict:
    from .config import InferConfig

    base = (cfg.infer if cfg else InferConfig()).model_dump()
    given = {"estimator": args.estimator, "limits": args.limits,
             "nu_range": tuple(args.nu_range) if args.nu_range else None}
    return InferConfig(**{**base, **{k: v for k, v in given.items() if v is not None}}).model_dump()


def _run_inference(cfg, results, group, options):
    from . import report

    config = cfg.model_dump(mode="json", include={"generator", "measure", "infer"}) if cfg else None
    return report.infer_store(results, group, **options, config=config)


@_reporting_errors
def _infer(args) -> int:
    from . import report

    cfg, results, group = _results_target(args)
    ds = _run_inference(cfg, results, group, _infer_options(args, cfg))
    if not args.quiet:
        numbers = report.summary(ds)
        print(f"inference {numbers['results_store']}/inference: {numbers['n_sims']} sims, "
              f"alpha Fisher p {numbers['alpha_fisher_p']:.4g}, calibrated p {numbers['alpha_calibrated_p']:.4g}, "
              f"D {numbers['D']:.4g} (p {numbers['D_p']:.4g}, sims' median {numbers['D_median_sims']:.4g})")
    return 0


@_reporting_errors
def _query(args) -> int:
    from . import query

    names = [n.strip() for v in args.var or [] for n in v.split(",") if n.strip()] or None
    ds = query.select(query.open_any(args.store, args.group, args.part), names, sim=args.sim, nu=args.nu)
    print(query.to_json(ds) if args.json else query.to_table(ds))
    return 0


def _report_maps(args, cfg, rep):
    """The map store of the spectra: the option, the config's, or the measured store if it exists."""
    from pathlib import Path

    if args.maps or rep.maps:
        return Path(args.maps or rep.maps)
    if cfg is None or cfg.measure.source != "store":
        return None
    path = cfg.measure.store or (cfg.simulate.store if cfg.simulate else None)
    return path if path is not None and Path(path).exists() else None


@_reporting_errors
def _report(args) -> int:
    from pathlib import Path

    from . import masks, query, report
    from .config import ReportConfig

    cfg, results, group = _results_target(args)
    group = query.resolve_group(results, group)
    rep = cfg.report if cfg else ReportConfig()
    if args.reinfer or "inference" not in query.groups(results)[group]:
        _run_inference(cfg, results, group, _infer_options(args, cfg))
    nside = int(query.open_any(results, group, "sims").attrs["nside"])
    if cfg is not None:
        footprint = cfg.measure.mask.build(nside)
    elif args.galactic_cut is not None:
        footprint = masks.Footprint(masks.galactic_cut(nside, args.galactic_cut), name=f"|b|>{args.galactic_cut:g}")
    else:
        footprint = None
    results_path = Path(results)
    out = Path(args.out or rep.out or results_path.with_name(f"{results_path.stem}-report") / group)
    written = report.write_report(
        results, group, out, maps=_report_maps(args, cfg, rep), footprint=footprint,
        spectra_sims=args.spectra_sims or rep.spectra_sims, apodization_deg=rep.apodization_deg,
        alpha_nu=rep.alpha_nu)
    if not args.quiet:
        print(f"report of {results}/{group} in {out}: " + ", ".join(p.name for p in written))
    return 0


def _add_infer_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", help="YAML run configuration, or a result store")
    parser.add_argument("--group", help="result group (default: the config's, or the store's only group)")
    parser.add_argument("--estimator", choices=("add-one", "exact"), help="p-value estimator (overrides the config)")
    parser.add_argument("--limits", choices=("index", "quantile"), help="68%% limits (overrides the config)")
    parser.add_argument("--nu-range", type=float, nargs=2, metavar=("LOW", "HIGH"),
                        help="thresholds combined into one p-value (overrides the config)")
    parser.add_argument("--quiet", action="store_true", help="print nothing on success")


@_reporting_errors
def _ingest(args) -> int:
    from . import compute, ingest

    cfg = _run_config(args)
    if cfg.ingest is None:
        raise ValueError(f"config {args.config}: no 'ingest' section")
    with compute.scheduler(cfg.compute) as client:
        reports = ingest.ingest(cfg, client, num_threads=cfg.compute.num_threads, progress=not args.quiet)
    for r in reports:
        extra = f", {len(r.unavailable)} requested not offered by the source" if r.unavailable else ""
        print(f"map store {r.path} ({r.kind}): {r.held} sims, prepared {len(r.prepared)} now{extra}")
    return 0


def _sources(args) -> int:
    from .sources import list_sources

    rows = [("name", "module", "description"), *list_sources()]
    widths = [max(len(row[k]) for row in rows) for k in range(2)]
    for name, module, description in rows:
        print(f"{name:<{widths[0]}}  {module:<{widths[1]}}  {description}")
    return 0


def _lookalikes(args) -> int:
    from .lookalike import write_lookalikes

    written = write_lookalikes(args.outdir, nside=args.nside, nsims=args.nsims, seed=args.seed,
                               pipelines=tuple(args.pipelines), missing_cmb=tuple(args.missing_cmb))
    print(f"{args.outdir}: " + ", ".join(f"{len(paths)} {kind}" for kind, paths in written.items())
          + f" files at Nside {args.nside}")
    return 0


def _sensitivity(args) -> int:
    import json
    from pathlib import Path

    from . import generators, masks, plots, sensitivity, statistics, store

    nside = args.nside
    if args.dust:
        signal = sensitivity.dust_template_maps(args.dust, nside, args.fwhm_arcmin, args.dust_fwhm_arcmin)
        source = f"dust template {args.dust}"
    else:
        rng = np.random.default_rng([args.seed, 0])
        signal = sensitivity.smooth_to_maps(sensitivity.synthetic_dust_alm(nside, rng, args.anisotropy), nside,
                                            args.fwhm_arcmin)
        source = f"synthetic dust-like nSI map (anisotropy {args.anisotropy:g})"
    cut = {"threshold": args.std_threshold} if args.std_threshold is not None else {"fsky": args.fsky}
    mask = sensitivity.std_mask(signal[0], 16, **cut)
    footprint = masks.Footprint(mask, name=f"dust std mask ({', '.join(f'{k} {v:g}' for k, v in cut.items())})")
    study = sensitivity.SensitivityStudy(
        signal, footprint, statistics.Thresholds.uniform(-2, 2, args.thresholds), gammas=tuple(args.gamma),
        nsims=args.nsims, fwhm_arcmin=args.fwhm_arcmin, root_seed=args.seed)
    result = study.run(progress=not args.quiet).assign_attrs(signal=source)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    store.write_dataset(result, out / "sensitivity.zarr")
    for name, ax in plots.sensitivity_figures(result).items():
        plots.save(ax, out / f"{name}.png")
    panels, noise = {}, study.noise()
    for gamma, cl in zip(result.gamma.values, result.cl.values):
        label = "no noise" if np.isinf(gamma) else f"gamma = {gamma:g}"
        panels[f"nSI map + noise, {label}"] = study.noisy_map(gamma, noise)[0]
        panels[f"SI simulation, {label}"] = generators.GaussianSI(cl, nside, root_seed=args.seed).draw(0)[0]
    plots.save(plots.sky_figure(panels, footprint.mask), out / "sensitivity_maps.png")
    rows = [{"gamma": float(g), "alpha_fisher_p": float(result.alpha_fisher_p.sel(gamma=g)),
             "alpha_calibrated_p": float(result.alpha_calibrated_p.sel(gamma=g)),
             "D": float(result.D.sel(gamma=g, result="value")), "D_p": float(result.D.sel(gamma=g, result="p"))}
            for g in result.gamma.values]
    (out / "summary.json").write_text(json.dumps({"signal": source, "fsky": footprint.fsky, "nsims": args.nsims,
                                                  "rows": rows}, indent=2))
    print(f"{source}; mask f_sky {footprint.fsky:.3f}; {args.nsims} SI simulations per gamma")
    print(f"{'gamma':>8} {'alpha Fisher p':>15} {'calibrated p':>13} {'D':>8} {'D p':>8}")
    for r in rows:
        print(f"{r['gamma']:8g} {r['alpha_fisher_p']:15.3g} {r['alpha_calibrated_p']:13.3g} {r['D']:8.3f} {r['D_p']:8.3g}")
    print(f"written: {out}/sensitivity.zarr, sensitivity_{{alpha,D,spectra,maps}}.png, summary.json")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ensemble", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="alpha and D of a synthetic SI map and of a planted anisotropic map against SI simulations")
    demo.add_argument("--nside", type=int, default=128)
    demo.add_argument("--fwhm-arcmin", type=float, default=60.0)
    demo.add_argument("--galactic-cut", type=float, default=12.7, help="|b| cut in degrees (12.7: f_sky 0.78)")
    demo.add_argument("--thresholds", type=int, default=33)
    demo.add_argument("--strength", type=float, default=1.0, help="planted anisotropy strength")
    demo.add_argument("--nsims", type=int, default=200, help="SI simulations to compare with")
    demo.add_argument("--seed", type=int, default=2026)
    demo.set_defaults(func=_demo)
    simulate = sub.add_parser("simulate", help="build, append to or resume a map store")
    _add_run_options(simulate)
    simulate.set_defaults(func=_simulate)
    measure = sub.add_parser("measure", help="measure a map store or a streamed generator into a result store")
    _add_run_options(measure)
    measure.set_defaults(func=_measure)
    infer = sub.add_parser("infer", help="p-values, limits and combined p-values of a result group, "
                                         "written to <results>/<group>/inference")
    _add_infer_options(infer)
    infer.set_defaults(func=_infer)
    query = sub.add_parser("query", help="print variables of a result group by label (table or JSON)")
    query.add_argument("store", help="result store")
    query.add_argument("--group", help="result group (default: the store's only group)")
    query.add_argument("--part", choices=("sims", "observed", "inference"), default="inference")
    query.add_argument("--var", action="append", help="variable(s), repeatable or comma-separated "
                                                        "(default: alpha, p-values, D)")
    query.add_argument("--sim", help="simulation ids: 3 or 3:5 (ids 3 and 4)")
    query.add_argument("--nu", help="thresholds: 0 (the nearest) or -1:1 (all in [-1, 1])")
    query.add_argument("--json", action="store_true", help="JSON instead of a text table")
    query.set_defaults(func=_query)
    report = sub.add_parser("report", help="figures (PNG) and summary of a result group")
    _add_infer_options(report)
    report.add_argument("--out", help="output directory (default: <results>-report/<group>)")
    report.add_argument("--maps", help="map store for the EE power spectra (default: the config's)")
    report.add_argument("--spectra-sims", type=int, help="sims in the power spectra (default 100)")
    report.add_argument("--galactic-cut", type=float, help="|b| cut (deg) of the results' mask, without a config "
                                                           "(default: full sky)")
    report.add_argument("--reinfer", action="store_true", help="rerun the inference even if stored")
    report.set_defaults(func=_report)
    ingest = sub.add_parser("ingest", help="prepare a source's observed map and simulations into map stores "
                                           "(resumable)")
    ingest.add_argument("config", help="YAML run configuration with 'source' and 'ingest' sections")
    ingest.add_argument("--scheduler", help="threads | processes | tcp://host:port | jobqueue (overrides the config)")
    ingest.add_argument("--quiet", action="store_true", help="no progress")
    ingest.set_defaults(func=_ingest)
    sources = sub.add_parser("sources", help="list the map sources (built-in and plug-ins)")
    sources.set_defaults(func=_sources)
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
    sens.add_argument("--dust-fwhm-arcmin", type=float, default=5.0, help="beam of the dust file")
    sens.add_argument("--anisotropy", type=float, default=0.1, help="strength of the synthetic map's alignment")
    sens.add_argument("--nside", type=int, default=128)
    sens.add_argument("--fwhm-arcmin", type=float, default=60.0)
    sens.add_argument("--gamma", type=float, nargs="+", default=[float("inf"), 2.0, 1.0, 0.5])
    sens.add_argument("--nsims", type=int, default=1000)
    sens.add_argument("--thresholds", type=int, default=33)
    sens.add_argument("--fsky", type=float, default=0.6, help="keep the quietest fraction of Nside-16 superpixels")
    sens.add_argument("--std-threshold", type=float, help="or keep superpixels with std below this (map units, e.g. 6 uK)")
    sens.add_argument("--seed", type=int, default=2026)
    sens.add_argument("--out", default="sensitivity")
    sens.add_argument("--quiet", action="store_true")
    sens.set_defaults(func=_sensitivity)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
