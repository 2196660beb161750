"""The `files` source, configured from YAML alone: look-alike files rewritten in another layout
(other names, RING, μK, IAU, other columns, a separate text beam file) are
ingested to the same maps as the Planck-layout originals through the built-in source."""

import numpy as np
import yaml

from ensemble import cli, store
from ensemble.healpix_fits import write_healpix_table
from ensemble.lookalike import write_lookalikes
from ensemble.planck import CMB_PATTERN, NOISE_PATTERN, component_map_name, read_beam, read_qu

NSIDE, NSIMS = 32, 3
PREPARATION = {"nside_out": 16, "fwhm_out_arcmin": 60.0, "niter": 3}


def rewrite(src, folder):
    """The Planck-layout file ``src`` as ``folder``: RING, μK_CMB, IAU, columns QQ, UU after a T."""
    maps = read_qu(src, intensity=True)
    write_healpix_table(folder, {"T": maps.i, "QQ": maps.q, "UU": -maps.u}, ordering="RING", units="uK_CMB",
                        polcconv="IAU")


def test_another_layout_gives_the_same_maps(tmp_path):
    planck, other = tmp_path / "planck", tmp_path / "other"
    write_lookalikes(planck, nside=NSIDE, nsims=NSIMS, pipelines=("smica",), splits=False)
    (other / "sims").mkdir(parents=True)
    observed = planck / component_map_name("smica", NSIDE)
    rewrite(observed, other / "sky.fits")
    np.savetxt(other / "beam_bl.txt", np.stack([np.arange(read_beam(observed).pol_beam.size),
                                                read_beam(observed).pol_beam], axis=1))
    for k in range(NSIMS):
        rewrite(planck / CMB_PATTERN.format(method="smica", k=k), other / "sims" / f"lensed-cmb-{k:03d}.fits")
        rewrite(planck / NOISE_PATTERN.format(method="smica", k=k), other / "sims" / f"noise_{k}.fits")
    runs = {
        "planck": {"name": "smica", "data_dir": str(planck)},
        "files": {"name": "files", "data_dir": str(other), "observed": "sky.fits",
                  "cmb": "sims/lensed-cmb-{k:03d}.fits", "noise": "sims/noise_{k}.fits", "columns": ["QQ", "UU"],
                  "units": "uK_CMB", "polcconv": "auto", "beam": {"file": "beam_bl.txt", "column": 1}},
    }
    for name, source in runs.items():
        cfg = {"source": source, "ingest": {"preparation": PREPARATION,
                                            "stores": {"cmb+noise": str(tmp_path / f"{name}-maps.zarr"),
                                                       "noise": str(tmp_path / f"{name}-noise.zarr")}}}
        (tmp_path / f"{name}.yaml").write_text(yaml.safe_dump(cfg))
        assert cli.main(["run", str(tmp_path / f"{name}.yaml"), "--quiet"]) == 0
    for kind in ("maps", "noise"):
        got, expect = (store.open_dataset(tmp_path / f"{name}-{kind}.zarr") for name in ("files", "planck"))
        assert got.sim.values.tolist() == list(range(NSIMS)) and bool(got.complete.all())
        np.testing.assert_allclose(got.maps.values, expect.maps.values, rtol=1e-4, atol=1e-4 * float(expect.maps.std()))
        np.testing.assert_allclose(got.observed.values, expect.observed.values, rtol=1e-4,
                                   atol=1e-4 * float(expect.observed.std()))
    assert store.open_dataset(tmp_path / "files-maps.zarr").observed.attrs["polcconv"] == "IAU (U flipped to COSMO)"


def test_ordering_from_the_config_overrides_a_wrong_header(tmp_path):
    from ensemble import sphere
    from ensemble.sources import get_source

    rng = np.random.default_rng(1)
    q, u = rng.standard_normal((2, 12 * 8**2))
    nested = sphere.ring_to_nest(np.stack([q, u]))
    write_healpix_table(tmp_path / "map.fits", {"Q": nested[0], "U": nested[1]}, ordering="RING", units="uK_CMB")
    source = get_source("files", data_dir=str(tmp_path), observed="map.fits", cmb="map.fits", kind="cmb",
                        ordering="NESTED", beam={"fwhm_arcmin": 30.0})
    maps = source.observed()
    np.testing.assert_allclose(maps.q, q, rtol=1e-6)
    np.testing.assert_allclose(maps.u, u, rtol=1e-6)
    assert "the header says RING" in maps.attrs["ordering_in"]
