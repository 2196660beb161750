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
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
