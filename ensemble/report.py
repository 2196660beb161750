"""From an inferred result group to the paper's figures and headline numbers.

:func:`write_report` turns ``<results>/<group>`` (its ``inference``, ``sims`` and ``observed``
parts) into PNG figures, ``summary.json`` / ``summary.txt`` (:func:`summary`), ``tables.txt``
(:func:`tables`) and ``report.html`` (:func:`html_page`: one self-contained page); with
the power spectra of a map store (of its field: EE, TT or BB) (:func:`spectra`: MASTER on the mask apodized by
``apodization_deg``, and γ with a noise-only store) and the noise-only group, their figures. Figures and
numbers follow the table of statistics (:data:`ensemble.statistics.STATISTICS`): every
statistic with a p-value tail gets its figure and its rows.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import atomic, inference, query, sphere, statistics, store
from .conventions import default_lmax, jsonable
from .xarrays import xr


def summary(result: xr.Dataset, spectra: xr.Dataset | None = None, noise: xr.Dataset | None = None) -> dict:
    """Headline numbers of an inference Dataset (and of the spectra and of the noise-only
    group's inference ``noise``, if given: ``gamma``, ``D_noise_*``), JSON-able: for
    every statistic with a p-value tail, its combined p-values (``<name>_fisher_p``,
    ``<name>_calibrated_p``, ``<name>_fisher_statistic``) if combined over thresholds, and for
    a scalar one the data's value, p, the simulations' median and 68% limits (``D``, ``D_p``,
    ``D_median_sims``, ``D_68_sims``), and for a local one its whole-sky p and the patch of the
    smallest p (``alpha_local_global_p``, ``alpha_local_global_patch``, ``…_lonlat``)."""
    out = {"results_store": result.attrs.get("results_store")}
    for stat in (s for s in statistics.inferred() if s.name in result.data_vars):
        name, values = stat.name, result[stat.name]
        if f"{name}_global_p" in result:
            patch = result[f"{name}_global_patch"]
            out[f"{name}_global_p"] = float(result[f"{name}_global_p"])
            out[f"{name}_global_patch"] = int(patch)
            out[f"{name}_global_patch_lonlat"] = [float(result.patch_lon.sel(patch=patch)),
                                                  float(result.patch_lat.sel(patch=patch))]
        for key in ("fisher_p", "calibrated_p", "fisher_statistic"):
            if f"{name}_{key}" in result:
                out[f"{name}_{key}"] = float(result[f"{name}_{key}"])
        if values.dims == ("result",):
            out[name] = float(values.sel(result="value"))
            out[f"{name}_p"] = float(values.sel(result="p"))
            out[f"{name}_median_sims"] = float(values.sel(result="median"))
            out[f"{name}_68_sims"] = [float(values.sel(result="low")), float(values.sel(result="high"))]
    out.update({
        "n_sims": int(result.nsim),
        "thresholds": [float(v) for v in result.nu.values],
        "dnu": result.attrs.get("dnu"),
        "nu_range_combined": [float(result.nu_min), float(result.nu_max)],
        "pvalue_estimator": str(result.pvalue_estimator.values),
        "limits_method": str(result.limits_method.values),
        "mask": result.attrs.get("mask"),
        "fsky": result.attrs.get("fsky"),
        "nside": result.attrs.get("nside"),
        "fwhm_arcmin": result.attrs.get("fwhm_arcmin"),
        "observed_generator": result.attrs.get("observed_generator"),
        "created": result.attrs.get("created"),
        "software": result.attrs.get("software"),
    })
    if spectra is not None:
        out["spectra"] = {"n_sims": int(spectra.sizes["sim"]), "apodization_fwhm_deg": spectra.attrs.get(
            "apodization_fwhm_deg"), "fsky_w2": float(spectra.attrs["fsky_w2"]),
            "max_abs_residual": float(np.nanmax(np.abs(spectra.residual.values)))}
        if "gamma_median" in spectra:
            out["gamma"] = float(spectra.gamma_median)
    if noise is not None:
        out.update({"D_noise_p": float(noise.D.sel(result="p")),
                    "D_noise_median_sims": float(noise.D.sel(result="median")),
                    "D_noise_68_sims": [float(noise.D.sel(result=r)) for r in ("low", "high")],
                    "n_noise_sims": int(noise.nsim)})
    return jsonable(out)


def _summary_text(numbers: dict) -> str:
    rows = [(k, json.dumps(v) if isinstance(v, (list, dict)) else str(v)) for k, v in numbers.items()]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows) + "\n"


def tables(result: xr.Dataset) -> str:
    """Every statistic with a p-value tail of an inference Dataset as aligned text: the data's
    value, the simulations' median and 68% limits and the p-value, per threshold."""
    names = [s.name for s in statistics.inferred() if s.name in result.data_vars and "patch" not in s.dims]
    local = [f"{s.name}_patch_p" for s in statistics.inferred() if f"{s.name}_patch_p" in result]
    return query.to_table(result[names]) + "\n" + (query.to_table(result[local]) + "\n" if local else "")


def _band_width(nside: int) -> int:
    """The width (in l) of the D_l bands of :func:`_bands` at ``nside``."""
    return max(4, nside // 8)


def _bands(nside: int, lmax: int):
    """D_l bands of width ≈ Nside/8 from l = 2 covering every l up to ``lmax`` (the last one
    wider), so that no power is left out of the MASTER model."""
    from .powerspec import Bins

    width = _band_width(nside)
    starts = np.arange(2, lmax - width + 2, width)
    return Bins(tuple(starts), (*(starts[1:] - 1), lmax), dl=True)


def _resolution(ds: xr.Dataset) -> tuple[int, int]:
    """``(nside, lmax)`` of the maps of a map store."""
    nside = sphere.npix_to_nside(ds.maps.shape[-1])
    return nside, int(ds.attrs.get("lmax") or default_lmax(nside))


def spectra_skipped(maps_path) -> str | None:
    """Why the map store ``maps_path`` has no spectra (its lmax, or 2·Nside, below the end
    of the first band of :func:`_bands`), or None if it has."""
    return _too_low(maps_path, *_resolution(store.open_dataset(maps_path)))


def _too_low(maps_path, nside: int, lmax: int) -> str | None:
    """:func:`spectra_skipped` for maps at ``nside`` and ``lmax``."""
    least = 1 + _band_width(nside)
    if lmax >= least and 2 * nside >= least:
        return None
    return (f"no spectra: map store {maps_path} has lmax {lmax} at Nside {nside}; their first band (l = "
            f"2..{least}) needs an lmax and a 2*Nside of at least {least}")


def spectra(maps_path, mask, *, nsims: int = 100, apodization_deg: float = 5.0, noise=None) -> xr.Dataset:
    """MASTER spectra (D_l bands) of the maps' field (EE, TT or BB) of the first ``nsims``
    complete sims and of the observed map of a map store, on ``mask`` (Footprint or bool
    ``(npix,)``) apodized by ``apodization_deg``. The beam (the store's ``fwhm_arcmin``, of
    the field's spin: :func:`~ensemble.spectra.beam_spin`) is removed; the bands
    cover l ≤ lmax and those up to 2·Nside are returned, where the estimator is unbiased (see
    :mod:`ensemble.powerspec`). noise: a noise-only map store; then the observed map's γ
    against each of its first ``nsims`` sims (``gamma``, ``gamma_median``,
    :func:`ensemble.powerspec.signal_to_noise_of_sum`)."""
    from .beams import gaussian_beam
    from .ensembles import MapStore, noise_store
    from .spectra import beam_spin
    from .powerspec import ensemble_spectra, signal_to_noise_of_sum

    observed = store.observed_map(maps_path)
    if observed is None:
        raise ValueError(f"map store {maps_path}: no observed map to compare with the simulations")
    ds = store.open_dataset(maps_path)
    nside, lmax = _resolution(ds)
    if (reason := _too_low(maps_path, nside, lmax)) is not None:
        raise ValueError(reason)
    field = ds.attrs.get("field", "E")
    bl = gaussian_beam(float(ds.attrs.get("fwhm_arcmin", 0.0)), lmax, spin=beam_spin(field))
    sims = ds.maps.isel(sim=np.flatnonzero(ds.complete.values)[:nsims])
    data = xr.DataArray(observed[0], dims=ds.maps.dims[1:])
    out = ensemble_spectra(sims, mask, lmax=lmax, bins=_bands(nside, lmax), bl=bl, fwhm_deg=apodization_deg,
                           data=data)
    out = out.isel(band=out.l_max.values <= 2 * nside).compute()
    if noise is not None:
        noise = noise_store(noise, MapStore(maps_path))
        noise_maps = store.open_dataset(noise.path).maps.isel(sim=noise.positions[:nsims])
        gamma = signal_to_noise_of_sum(data.sel(field="u") if "field" in data.coords else data[0],
                                       noise_maps.isel(field=0).compute(), mask)
        out = out.assign(gamma=gamma.gamma.rename(sim="noise_sim"), gamma_median=gamma.gamma_median)
    return out.assign_attrs(units=ds.maps.attrs.get("units", ""), maps=str(maps_path), field=field)


def checked_footprint(results, group: str, footprint):
    """``footprint`` (default: the full sky at the results' Nside), checked to be the results' mask."""
    from .masks import Footprint

    result = query.open_part(results, group, "sims")
    footprint = footprint or Footprint.full_sky(int(result.attrs["nside"]))
    _check_mask(footprint, result)
    return footprint


def spectra_settings(maps, footprint, nsims: int, apodization_deg: float, noise) -> dict:
    """What the spectra of :func:`spectra` depend on, recorded with them."""
    observed = store.observed_map(maps)
    held = int(store.open_dataset(maps).complete.values.sum())
    return {"spectra_maps": str(maps), "spectra_observed_sha256": observed[1]["observed_sha256"] if observed else "",
            "spectra_sims": min(int(nsims), held), "apodization_deg": float(apodization_deg),
            "mask_sha256": footprint.digest, "spectra_noise": str(noise or "")}


def _check_mask(footprint, result: xr.Dataset) -> None:
    digest = result.attrs.get("mask_sha256")
    if digest is not None and footprint.digest != digest:
        raise ValueError(f"mask for the spectra ({footprint.name}, {footprint.digest}) is not the mask of the "
                         f"results ({result.attrs.get('mask')}, {digest})")


def _figures(result: xr.Dataset, sims: xr.Dataset, alpha_nu: float) -> dict:
    """``{name: axes}``: per statistic with a p-value tail, ``<name>`` (per threshold against
    the simulations' limits, or a scalar's histogram), ``<name>_correlation`` if combined over
    thresholds and ``<name>_distribution`` (at ν = ``alpha_nu``) if Beta-fitted; per local
    statistic ``<name>_map`` (its values at ``alpha_nu`` and p per patch on the sky)."""
    from . import plots

    figures = {}
    for stat in (s for s in statistics.inferred() if s.name in result.data_vars):
        name = stat.name
        if "patch" in stat.dims:
            figure = plots.local_figure(result, name, alpha_nu)
            if figure is not None:
                figures[f"{name}_map"] = figure
            continue
        if "nu" in stat.dims:
            figures[name] = plots.threshold_figure(result, name)
        else:
            figures[name] = plots.histogram_figure(result, sims, name)
        if f"{name}_correlation" in result:
            figures[f"{name}_correlation"] = plots.correlation_figure(result, name)
        if stat.beta:
            figures[f"{name}_distribution"] = plots.distribution_figure(sims, name, alpha_nu)
    return figures


def _sky_maps(observed: xr.Dataset) -> dict:
    """``{<name>_map: axes}``: every statistic of the observed map over a HEALPix dim (f(n) over
    the directions, local maps over patches) as a sky map; f(n) with the preferred axis."""
    import healpy as hp

    from . import plots

    figures = {}
    for name, var in observed.data_vars.items():
        if var.ndim != 1 or observed[var.dims[0]].attrs.get("grid_name") != "healpix":
            continue
        stat = statistics.STATISTICS.get(name)
        title = f"{stat.long_name if stat is not None else name} of the data"
        ax = plots.sky_figure({title: np.asarray(var.values, dtype=np.float64)}, ncol=1)
        if name == "f" and "axis" in observed:
            axis = np.asarray(observed.axis.values, dtype=np.float64)
            x, y = hp.projector.MollweideProj(xsize=800).vec2xy(np.stack([axis, -axis], axis=1))
            ax.plot(x, y, "w*", ms=14, mec="k", label="preferred axis (both ends)")
            ax.legend(fontsize=8, loc="lower right")
        figures[f"{name}_map"] = ax
    return figures


def _noise_figure(results, noise_group: str):
    """The D histogram of the noise-only simulations with the data's D, and their inference."""
    from . import plots

    noise = query.open_part(results, noise_group, "inference").load()
    noise_sims = query.open_part(results, noise_group, "sims")[["D"]].load()
    ax = plots.histogram_figure(noise, noise_sims, "D")
    ax.set_title(f"D of {int(noise.nsim)} noise-only simulations", fontsize=9)
    return ax, noise


def write_report(results, group: str | None, out, *, spectra: xr.Dataset | None = None, footprint=None,
                 alpha_nu: float | None = None, noise_group: str | None = None, config_text: str | None = None,
                 stores: dict | None = None, notes=()) -> list[Path]:
    """PNG figures, ``summary.json`` / ``summary.txt``, ``tables.txt`` and ``report.html`` of
    ``results``/``group`` in ``out``.

    Needs ``<group>/inference`` and every sim measured. spectra: from :func:`spectra` (their
    figure); footprint: the mask (its figure); noise_group: a group of noise-only simulations
    measured alike (their D histogram); config_text: the resolved config; stores: ``{label:
    map store}`` whose provenance the page lists; notes: lines the page shows first (e.g. why
    it has no spectra); alpha_nu: the threshold of the Beta-fit figure (default: the one nearest 0).
    Returns the paths written."""
    from . import plots

    group = query.resolve_group(results, group)
    result = query.open_part(results, group, "inference").load()
    observed = query.open_part(results, group, "observed").load()
    sims = query.open_part(results, group, "sims")
    if "sim_id" in result.coords:  # the sims the inference compared with
        sims = sims.sel(sim=result.sim_id.values)
    inference.require_complete(sims)
    sims = sims[[s.name for s in statistics.inferred() if s.name in sims.data_vars]].load()
    nu, half = sims.nu.values, 0.5 * float(sims.attrs.get("dnu", 0.0))
    alpha_nu = float(min(nu, key=abs)) if alpha_nu is None else alpha_nu
    if not nu[0] - half <= alpha_nu <= nu[-1] + half:
        raise ValueError(f"report.alpha_nu {alpha_nu:g}: outside the thresholds of {results}/{group} "
                         f"({nu[0]:g}..{nu[-1]:g})")
    out = Path(out)
    store.check_folder(out, "report folder")
    (out / "report.html").unlink(missing_ok=True)  # written last: a report cut short is not current
    earlier = _listed(out)
    figures = {**_figures(result, sims, alpha_nu), **_sky_maps(observed)}
    noise = None
    if noise_group is not None:
        figures["D_noise"], noise = _noise_figure(results, noise_group)
    if spectra is not None:
        figures["spectra"] = plots.spectra_figure(spectra)
    if footprint is not None:
        title = f"mask {footprint.name}: f_sky = {footprint.fsky:.3f}"
        figures["mask"] = plots.sky_figure({title: footprint.mask.astype(np.float64)}, ncol=1)
    pictures = [plots.save(ax, out / f"{name}.png") for name, ax in figures.items()]
    numbers = summary(result, spectra, noise)
    inputs = {"inference": dict(result.attrs),
              **({"noise-only inference": dict(noise.attrs)} if noise is not None else {}),
              **{label: store.open_dataset(path).attrs for label, path in (stores or {}).items()}}
    texts = dict(zip(TEXTS, (json.dumps(numbers, indent=1, allow_nan=False) + "\n", _summary_text(numbers),
                             tables(result), config_text)))
    texts = {name: text for name, text in texts.items() if text}
    written = pictures + [atomic.write_text(out / name, text) for name, text in texts.items()]
    names = [p.name for p in written] + ["report.html"]
    atomic.write_text(out / FILES, "".join(f"{name}\n" for name in names))
    for name in earlier - set(names):  # an earlier report's files this one has not (a figure, the config)
        if (out / name).is_file() or (out / name).is_symlink():
            (out / name).unlink()
    page = html_page(f"{results}/{group}", numbers, result, pictures, config_text, inputs, notes)
    return [*written, atomic.write_text(out / "report.html", page)]


FILES = "report-files.txt"
"""The list of the files of the report in its folder, so that the next report removes those it
does not write again."""


TEXTS = ("summary.json", "summary.txt", "tables.txt", "config.yaml")
"""The text files of a report besides its page."""


def _listed(out: Path) -> set[str]:
    """The names :data:`FILES` lists in ``out`` (none: empty) that a report writes: plain
    names of its figures (``.png``) and :data:`TEXTS`."""
    try:
        lines = (out / FILES).read_text().splitlines()
    except (FileNotFoundError, NotADirectoryError, UnicodeDecodeError):
        return set()
    return {name for name in lines if name == Path(name).name and (name.endswith(".png") or name in TEXTS)}


def is_current(results, group: str, out, *, spectra: xr.Dataset | None = None, noise_group: str | None = None,
               config_text: str | None = None) -> bool:
    """True if ``out`` holds the report of ``results``/``group`` as it is now: its page, and
    its summary and config equal to those the inputs give (each file is written whole,
    :mod:`ensemble.atomic`, so one that exists is complete)."""
    out = Path(out)
    if not all((out / name).exists() for name in ("report.html", "summary.json")):
        return False
    noise = None if noise_group is None else query.open_part(results, noise_group, "inference").load()
    numbers = summary(query.open_part(results, group, "inference").load(), spectra, noise)
    held_config = (out / "config.yaml").read_text() if (out / "config.yaml").exists() else None
    return json.loads((out / "summary.json").read_text()) == numbers and held_config == config_text


# --- the page -----------------------------------------------------------------------------------

HEADLINE = (("alpha_fisher_p", "α Fisher p"), ("alpha_calibrated_p", "α calibrated p"), ("D", "D"),
            ("D_p", "D p"), ("D_median_sims", "D: simulations' median"), ("gamma", "γ (signal / noise)"),
            ("D_noise_median_sims", "D: noise-only simulations' median"), ("D_noise_p", "D p against noise only"),
            ("n_sims", "N sims"), ("mask", "mask"), ("fsky", "f_sky"), ("nside", "Nside"))

STYLE = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:2px 8px;text-align:right}
th{background:#eee}td.k{text-align:left}figure{display:inline-block;vertical-align:top;margin:0.5em;width:520px}
img{max-width:520px}
pre{background:#f6f6f6;padding:1em;overflow-x:auto;font-size:12px}"""


def _cell(value) -> str:
    import html

    if isinstance(value, float):
        return f"{value:.5g}"
    return html.escape(json.dumps(value) if isinstance(value, (list, dict)) else str(value))


def _table(head, rows, keys: bool = False) -> str:
    """An HTML table of ``rows`` under the column names ``head`` (left-aligned if ``keys``)."""
    td = "<td class=k>" if keys else "<td>"
    header = "<tr>" + "".join(f"<th>{_cell(h)}</th>" for h in head) + "</tr>" if head else ""
    return f"<table>{header}" + "".join("<tr>" + "".join(f"{td}{_cell(v)}</td>" for v in row) + "</tr>"
                                        for row in rows) + "</table>"


def combined_rows(numbers: dict) -> list[tuple[str, str]]:
    """``(key, label)`` of the combined p's in ``numbers`` of every statistic combined over
    thresholds but α (V0, V1, V2: Fisher, calibrated)."""
    rows = [(f"{s.name}_{key}", f"{s.name} {label} p") for s in statistics.inferred() if s.combine
            and s.name != "alpha" for key, label in (("fisher_p", "Fisher"), ("calibrated_p", "calibrated"))]
    return [(key, label) for key, label in rows if key in numbers]


def _headline(numbers: dict) -> list[tuple[str, str]]:
    """The rows of the headline table present in ``numbers``: :data:`HEADLINE`, then
    :func:`combined_rows` and the whole-sky p of every local statistic."""
    local = [(f"{s.name}_global_p", f"{s.name}: whole-sky p") for s in statistics.inferred() if "patch" in s.dims]
    return [(key, label) for key, label in (*HEADLINE, *combined_rows(numbers), *local) if key in numbers]


def _patch_table(result: xr.Dataset) -> str:
    """Every patch's centre and the p of each local statistic."""
    names = [s.name for s in statistics.inferred() if f"{s.name}_patch_p" in result]
    if not names:
        return ""
    rows = zip(result.patch.values.tolist(), result.patch_lon.values.tolist(), result.patch_lat.values.tolist(),
               *(result[f"{n}_patch_p"].values.tolist() for n in names))
    return _table(["patch", "lon", "lat", *(f"{n} p" for n in names)], rows)


def _threshold_table(result: xr.Dataset, name: str) -> str:
    """A statistic per threshold: value, the simulations' median and 68% limits, p."""
    values = result[name].transpose("nu", "result")
    rows = ([float(nu), *map(float, row)] for nu, row in zip(values.nu.values, values.values))
    return f"<h3>{name}</h3>" + _table(["ν", *values.result.values.tolist()], rows)


CAPTIONS = {
    "alpha": "α per threshold: the data against the simulations' median and 68% limits",
    "alpha_correlation": "correlation of α between thresholds over the simulations",
    "alpha_distribution": "α at one threshold over the simulations, with the fitted Beta density",
    "trace": "tr W1 per threshold: the data against the simulations",
    "D": "D over the simulations, the data's dashed",
    "D_noise": "D over the noise-only simulations, the data's dashed",
    "f_map": "D's f(n) of the data over directions, with the preferred axis",
    "alpha_local_map": "α of each patch (local frames) and log10 of its p; the whole-sky p in the title",
    "alpha_transported_map": "α of each patch with the tensors parallel-transported to its centre, and log10 of "
                             "its p",
    "D_local_map": "D of each patch and log10 of its p",
    "spectra": "bandpowers of the maps' field (EE, TT or BB) for the data and the simulations (MASTER), and the "
               "residual",
    "mask": "the mask",
}
"""Captions of the figures in the page (others are captioned by their names)."""


def _images(paths) -> str:
    """The PNG figures ``paths`` embedded as data URIs, with their captions."""
    import base64
    import html

    return "".join(f'<figure><img alt="{p.stem}" src="data:image/png;base64,'
                   f'{base64.b64encode(p.read_bytes()).decode()}"><figcaption>'
                   f"{html.escape(CAPTIONS.get(p.stem, p.stem.replace('_', ' ')))}</figcaption></figure>"
                   for p in paths)


def page(title: str, sections: dict) -> str:
    """One self-contained HTML page (no network: figures are data URIs) of ``{heading: html}``."""
    import html

    body = "".join(f"<h2>{html.escape(heading)}</h2>{content}" for heading, content in sections.items() if content)
    return (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style></head><body><h1>{html.escape(title)}</h1>{body}</body></html>\n")


def html_page(title: str, numbers: dict, result: xr.Dataset, figures: list[Path], config_text: str | None,
              inputs: dict, notes=()) -> str:
    """The report's page: the ``notes``, the headline numbers, every per-threshold table, every
    figure, the resolved config and the provenance of every input (``{label: attrs}``)."""
    import html

    return page(title, {
        "Notes": "".join(f"<p>{html.escape(note)}</p>" for note in notes),
        "Headline numbers": _table((), ((label, numbers[key]) for key, label in _headline(numbers)), keys=True),
        "Per threshold": "".join(_threshold_table(result, s.name) for s in statistics.inferred()
                                 if s.name in result.data_vars and result[s.name].dims == ("nu", "result")),
        "Per patch": _patch_table(result),
        "Figures": _images(figures),
        "Configuration": f"<pre>{html.escape(config_text)}</pre>" if config_text else "",
        "Provenance of the inputs": "".join(f"<h3>{html.escape(label)}</h3>" + _table((), sorted(attrs.items()), True)
                                            for label, attrs in inputs.items())})


def write_sensitivity_page(out, summary: dict) -> Path:
    """``report.html`` of the sensitivity study in ``out``: its numbers per γ and its figures."""
    out = Path(out)
    rows = summary["rows"]
    numbers = _table(list(rows[0]), (r.values() for r in rows))
    study = _table((), ((k, v) for k, v in summary.items() if k != "rows"), keys=True)
    return atomic.write_text(out / "report.html", page(f"sensitivity study: {summary['signal']}", {
        "Per noise level": numbers, "Figures": _images(sorted(out.glob("*.png"))), "Study": study}))
