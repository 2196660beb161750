"""The toy nSI sensitivity study: band-pass, dust mask, noise scaling, loss of power with γ, and
its options checked."""

import numpy as np
import pytest

from ensemble import cli, masks, sensitivity, statistics
from ensemble.compute import Executor


def test_bandpass_values():
    f = sensitivity.bandpass(60)
    assert np.all(f[:35] == 0) and f[35] == pytest.approx(0, abs=1e-15) and np.all(f[40:] == 1)
    assert f[37] == pytest.approx(np.cos(np.pi / 2 * 3 / 5) ** 2)
    assert np.all(np.diff(f) >= 0)


@pytest.fixture(scope="module")
def study():
    nside = 64
    signal = sensitivity.smooth_to_maps(sensitivity.synthetic_dust_alm(nside, np.random.default_rng(3), anisotropy=0.3), nside)
    mask = sensitivity.std_mask(signal[0], 16, fsky=0.6)
    footprint = masks.Footprint(mask, name="dust std")
    return sensitivity.SensitivityStudy(signal, footprint, statistics.Thresholds.uniform(-2, 2, 21), nsims=100, chunk=50)


def test_dust_mask_keeps_the_quiet_sky(study):
    assert study.footprint.fsky == pytest.approx(0.6, abs=0.01)
    u = study.signal[0]
    assert u[study.footprint.mask].std() < u[~study.footprint.mask].std()
    threshold = sensitivity.std_mask(u, 16, threshold=np.inf)
    assert threshold.all()


def test_noise_is_scaled_to_gamma(study):
    noise = study.noise()
    pix = study.footprint.pixels
    for gamma in (2.0, 0.5):
        added = study.noisy_map(gamma, noise) - study.signal
        assert study.signal[0, pix].std() / added[0, pix].std() == pytest.approx(gamma, rel=1e-10)


def test_noise_dilutes_the_anisotropy(study):
    out = study.run(Executor(progress=False))
    d = out.D.sel(result="value").values
    assert np.all(np.diff(d) < 0)  # γ = ∞, 2, 1, 0.5
    assert float(out.D.sel(result="p", gamma=np.inf)) < 0.02
    assert float(out.alpha_calibrated_p.sel(gamma=np.inf)) < 0.02
    fisher = out.alpha_fisher_p.values
    assert fisher[0] < 1e-6 and fisher[-1] > fisher[0]
    # the SI simulations share the noisy map's spectrum: their median trace matches the map's
    ratio = out.trace.sel(result="value") / out.trace.sel(result="median")
    assert float(np.abs(ratio.sel(gamma=0.5) - 1).mean()) < 0.1


def test_command_writes_results_figures_and_summary(tmp_path):
    import json

    import xarray as xr

    out = tmp_path / "sens"
    assert cli.main(["sensitivity", "--nside", "32", "--nsims", "20", "--thresholds", "11", "--gamma", "inf", "1",
                     "--out", str(out), "--quiet"]) == 0
    stored = xr.open_zarr(out / "sensitivity.zarr", consolidated=False)
    summary = json.loads((out / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"not JSON: {c}"))
    assert [r["gamma"] for r in summary["rows"]] == [None, 1.0]  # (standard JSON: γ = ∞ is null)
    np.testing.assert_array_equal([r["D_p"] for r in summary["rows"]], stored.D.sel(result="p").values)
    for name in ("sensitivity_alpha", "sensitivity_D", "sensitivity_spectra"):
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("option, value, message", [
    ("--gamma", "-1", "argument --gamma: expected a number > 0 or inf, got '-1'"),
    ("--gamma", "nan", "argument --gamma: expected a number > 0 or inf, got 'nan'"),
    ("--fsky", "1.5", "argument --fsky: expected a number > 0 and <= 1, got '1.5'"),
    ("--nside", "48", "argument --nside: expected a power of 2 >= 16, got '48'"),
    ("--nside", "8", "argument --nside: expected an integer >= 16, got '8'"),
    ("--nsims", "0", "argument --nsims: expected an integer >= 2, got '0'"),
    ("--thresholds", "1", "argument --thresholds: expected an integer >= 2, got '1'"),
    ("--fwhm-arcmin", "-60", "argument --fwhm-arcmin: expected a number >= 0, got '-60'"),
    ("--anisotropy", "nan", "argument --anisotropy: expected a number >= 0, got 'nan'"),
])
def test_options_out_of_their_range_are_one_line_naming_them(tmp_path, capsys, option, value, message):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sensitivity", "--out", str(tmp_path / "out"), option, value])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == f"ensemble sensitivity: error: {message}"
    assert not (tmp_path / "out").exists()


def test_a_gamma_given_twice_is_refused(tmp_path, capsys):
    assert cli.main(["sensitivity", "--out", str(tmp_path / "out"), "--gamma", "inf", "inf"]) == 2
    assert capsys.readouterr().err.splitlines() == ["ensemble sensitivity: error: --gamma inf inf: a gamma is given twice"]
