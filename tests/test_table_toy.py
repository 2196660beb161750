"""A statistic added through the table alone (a derivation and one entry) is measured, inferred,
queried by default, summarised, tabulated and drawn, with numbers equal to a plain numpy
computation."""

import numpy as np
import pytest
import scipy.stats

from ensemble import beams, generators, inference, masks, query, report, statistics, store

NSIDE, LMAX, NSIM = 32, 95, 60
THRESHOLDS = statistics.Thresholds.uniform(-2, 2, 9)


def mean_gradient(values):
    """Mean |∇x| per threshold bin of the rescaled field x (per radian), from tr W1 and the
    pixel counts: tr W1 = ΔΩ/(16π Δν) Σ_bin |∇x|."""
    return values["trace"] * 16 * np.pi * values["dnu"] / (values["pixel_area"] * values["bin_pixels"])


TOY = statistics.Statistic("grad_mean", ("nu",), mean_gradient, tail="upper", combine=True,
                           label=r"$\langle|\nabla u|\rangle$", long_name="mean |grad u| per threshold bin")


@pytest.fixture(scope="module")
def toy():
    stat = statistics.register(TOY)
    yield stat
    del statistics.STATISTICS[stat.name]


@pytest.fixture(scope="module")
def measured(toy):
    """60 SI maps and a planted-anisotropy map at Nside 32 (3° beam) on a 70% cut."""
    bl = beams.gaussian_beam(180.0, LMAX)
    footprint = masks.Footprint(masks.galactic_cut(NSIDE, 20.0), name="|b|>20")
    sims_maps = generators.GaussianSI(np.ones(LMAX + 1), NSIDE, root_seed=11, bl=bl).draw_batch(range(NSIM))
    observed_map = generators.PlantedAnisotropy(np.ones(LMAX + 1), NSIDE, strength=0.5, root_seed=4, bl=bl).draw(0)
    sims = statistics.measure(sims_maps, footprint, THRESHOLDS, directions_nside=None)
    observed = statistics.measure(observed_map, footprint, THRESHOLDS, directions_nside=None)
    return sims_maps, observed_map, footprint, sims, observed


def numpy_mean_gradient(maps, pixels):
    """The same quantity from the maps ``(..., 3, npix)`` with numpy alone: ``(..., nu)``."""
    maps = np.asarray(maps, dtype=np.float64).reshape(-1, 3, maps.shape[-1])[:, :, pixels]
    out = []
    for u, gt, gp in maps:
        x = (u - u.mean()) / u.std()
        g = np.hypot(gt, gp) / u.std()
        d = x[:, None] - THRESHOLDS.values[None, :]
        inside = (d >= -THRESHOLDS.dnu / 2) & (d < THRESHOLDS.dnu / 2)
        out.append((g[:, None] * inside).sum(0) / inside.sum(0))
    return np.squeeze(np.array(out))


def test_measured_like_any_statistic(measured):
    sims_maps, observed_map, footprint, sims, observed = measured
    assert sims.grad_mean.dims == ("sim", "nu") and observed.grad_mean.dims == ("nu",)
    assert sims.grad_mean.attrs["long_name"] == TOY.long_name
    np.testing.assert_allclose(sims.grad_mean.values, numpy_mean_gradient(sims_maps, footprint.pixels), rtol=1e-12)
    np.testing.assert_allclose(observed.grad_mean.values, numpy_mean_gradient(observed_map, footprint.pixels),
                               rtol=1e-12)


def test_inferred_with_its_tail(measured):
    *_, sims, observed = measured
    out = inference.infer(observed, sims)
    toy = out.grad_mean
    assert toy.dims == ("nu", "result") and out.attrs["p_tail_grad_mean"] == "upper"
    values, data = np.sort(sims.grad_mean.values, axis=0), observed.grad_mean.values
    np.testing.assert_array_equal(toy.sel(result="value"), data)
    np.testing.assert_array_equal(toy.sel(result=["median", "low", "high"]).values, values[[30, 10, 50]].T)
    p = (np.sum(sims.grad_mean.values >= data, axis=0) + 1) / (NSIM + 1)
    np.testing.assert_allclose(toy.sel(result="p"), p, rtol=1e-15)
    assert float(out.grad_mean_fisher_p) == pytest.approx(scipy.stats.combine_pvalues(p, method="fisher").pvalue)
    assert out.grad_mean_correlation.dims == ("nu", "nu_") and 0 < float(out.grad_mean_calibrated_p) <= 1
    np.testing.assert_array_equal(out.alpha.values, inference.infer(observed.drop_vars("grad_mean"),
                                                                     sims.drop_vars("grad_mean")).alpha.values)


def test_queried_summarised_and_reported(measured, tmp_path):
    *_, footprint, sims, observed = measured
    result = inference.infer(observed, sims)
    assert "grad_mean" in query.select(sims).data_vars and "grad_mean" in query.select(observed).data_vars
    assert {"grad_mean", "grad_mean_fisher_p", "grad_mean_calibrated_p"} <= set(query.select(result).data_vars)
    numbers = report.summary(result)
    assert numbers["grad_mean_fisher_p"] == float(result.grad_mean_fisher_p)
    assert numbers["grad_mean_calibrated_p"] == float(result.grad_mean_calibrated_p)
    assert "grad_mean: rows nu; columns result" in report.tables(result)

    results = tmp_path / "results.zarr"
    store.write_dataset(sims.assign(complete=("sim", np.ones(NSIM, bool))), results, "toy/sims")
    store.write_dataset(observed, results, "toy/observed")
    store.write_dataset(result, results, "toy/inference")
    written = {p.name for p in report.write_report(results, "toy", tmp_path / "report", footprint=footprint)}
    assert {"grad_mean.png", "grad_mean_correlation.png", "alpha.png", "D.png"} <= written
    assert "grad_mean" in query.select(query.open_part(results, "toy", "sims")).data_vars
