"""Ingestion of look-alike FFP10 files into map stores: equality with one-by-one preparation on a
2-process cluster, resume after SIGKILL, unreadable files, missing ids, config and CLI."""

import collections
import os
import shutil

import healpy as hp
import numpy as np
import pytest
import xarray as xr
import yaml
import zarr

from ensemble import cli, config, lookalike, masks, pipeline, planck, runs, statistics, store
from ensemble.compute import Executor
from ensemble.ensembles import MapStore
from ensemble.measurement import MeasurementSpec
from ensemble.prepare import prepare_e

from .kill import run_and_kill, wait_for_complete

NSIDE_IN, NSIDE_OUT, NSIMS, MISSING = 64, 32, 13, 5  # 12 CMB+noise pairs: CMB 5 is missing
PAIRS = [k for k in range(NSIMS) if k != MISSING]


@pytest.fixture(scope="module")
def datadir(tmp_path_factory):
    d = tmp_path_factory.mktemp("lookalikes")
    lookalike.write_lookalikes(d, nside=NSIDE_IN, nsims=NSIMS, missing_cmb=(MISSING,), pipelines=("smica",),
                               splits=False)
    return d


def run_config(data_dir, stores, **ingest_options) -> dict:
    return {"source": {"name": "smica", "data_dir": str(data_dir)},
            "ingest": {"preparation": {"nside_out": NSIDE_OUT}, "stores": {k: str(v) for k, v in stores.items()},
                       **ingest_options},
            "measure": {"results": "unused.zarr"}}


def write_config(path, data) -> str:
    path.write_text(yaml.safe_dump(data))
    return str(path)


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(processes=True, n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as c:
        yield c


def ingest(cfg, executor=None):
    """``ensemble ingest`` of a validated config, on ``executor`` (default: 2 threads)."""
    return pipeline.ingest(runs.prepared_ensembles(cfg), cfg.ingest.stores, cfg.ingest.ids(),
                           skip_bad_files=cfg.ingest.skip_bad_files,
                           executor=executor or Executor(num_threads=2, progress=False))


def open_maps(path):
    return xr.open_zarr(path, consolidated=False)


@pytest.fixture(scope="module")
def built(tmp_path_factory, datadir, client):
    """The three stores ingested once on the 2-process cluster."""
    out = tmp_path_factory.mktemp("stores")
    stores = {"cmb+noise": out / "maps.zarr", "cmb": out / "cmb.zarr", "noise": out / "noise.zarr"}
    cfg = config.RunConfig.model_validate(run_config(datadir, stores))
    reports = ingest(cfg, Executor(client, progress=False))
    return stores, reports


def one_by_one(datadir, sim, parts):
    """Prepared float32 maps of ``parts`` of ``sim`` read by healpy, beam from the data file."""
    qu = sum(hp.read_map(datadir / f"dx12_v3_smica_{part}_mc_{sim:05d}_raw.fits", field=(1, 2), dtype=np.float64)
             for part in parts) * 1e6
    beam = planck.read_beam(datadir / lookalike.component_map_name("smica", NSIDE_IN)).pol_beam
    return prepare_e(qu[0], qu[1], beam_in=beam, nside_out=NSIDE_OUT).astype(np.float32)


@pytest.fixture
def reads(monkeypatch):
    """How often each file is read (by name) while the test runs."""
    counts = collections.Counter()
    read_qu = planck.read_qu

    def counted(path, **kwargs):
        counts[path.name] += 1
        return read_qu(path, **kwargs)

    monkeypatch.setattr(planck, "read_qu", counted)
    return counts


def test_cluster_ingestion_equals_preparing_one_by_one(datadir, built):
    stores, reports = built
    assert [(r.kind, r.prepared, r.bad) for r in reports] == [
        ("cmb+noise", PAIRS, {}), ("cmb", PAIRS, {}), ("noise", list(range(NSIMS)), {})]
    parts = {"cmb+noise": ("cmb", "noise"), "cmb": ("cmb",), "noise": ("noise",)}
    for kind, path in stores.items():
        ds = open_maps(path)
        assert {k: ds.attrs[k] for k in ("nside", "lmax", "fwhm_arcmin", "units")} == {
            "nside": NSIDE_OUT, "lmax": 3 * NSIDE_OUT - 1, "fwhm_arcmin": 60.0, "units": "uK"}
        assert ds.maps.data.chunksize[0] == 1 and ds.attrs["sim_kind"] == kind
        np.testing.assert_array_equal(ds.sim.values, [s for s in range(NSIMS) if kind == "noise" or s != MISSING])
        for sim in ds.sim.values:
            np.testing.assert_array_equal(ds.maps.sel(sim=sim).values, one_by_one(datadir, sim, parts[kind]))
    obs = planck.read_component_map(datadir / lookalike.component_map_name("smica", NSIDE_IN))
    expect = prepare_e(obs.q, obs.u, beam_in=obs.beam, nside_out=NSIDE_OUT).astype(np.float32)
    ds = open_maps(stores["cmb+noise"])
    np.testing.assert_array_equal(ds.observed.values, expect)
    assert ds.attrs["ffp10_skipped"] == {"cmb": [MISSING], "noise": []} and ds.attrs["prep_niter"] == 3


def test_each_simulation_file_is_read_once_for_all_stores(tmp_path, datadir, built, reads):
    stores = {kind: tmp_path / path.name for kind, path in built[0].items()}
    cfg = config.RunConfig.model_validate(run_config(datadir, stores, sims=[0, 1, MISSING]))
    reports = ingest(cfg)
    assert [sorted(r.prepared) for r in reports] == [[0, 1], [0, 1], [0, 1, MISSING]]
    sim_files = {name: n for name, n in reads.items() if "_mc_" in name}
    assert sorted(sim_files) == sorted(planck.CMB_PATTERN.format(method="smica", k=k) for k in (0, 1)) + sorted(
        planck.NOISE_PATTERN.format(method="smica", k=k) for k in (0, 1, MISSING))
    assert set(sim_files.values()) == {1}
    for kind, path in stores.items():
        mine, theirs = open_maps(path), open_maps(built[0][kind])
        np.testing.assert_array_equal(mine.maps.values, theirs.maps.sel(sim=mine.sim).values)


def test_each_map_is_analysed_once_and_a_sum_from_its_parts_alms(tmp_path, datadir, built, monkeypatch):
    """With its parts ingested too, CMB+noise E and B come from the CMB and noise analyses: two
    spin-2 analyses per simulation for four stores, and the maps of a one-store ingest (which
    analyses the summed maps) to a float32 unit of their peak."""
    from ensemble import sphere

    stores = {"cmb+noise": tmp_path / "e.zarr", "cmb+noise B": tmp_path / "b.zarr", "cmb": tmp_path / "cmb.zarr",
              "noise": tmp_path / "noise.zarr"}
    ingest(config.RunConfig.model_validate(run_config(datadir, stores, sims=[0])))  # and the observed maps
    calls = collections.Counter()
    map2alm = sphere.map2alm

    def counted(maps, lmax, spin=0, **kwargs):
        calls[spin] += 1
        return map2alm(maps, lmax, spin=spin, **kwargs)

    monkeypatch.setattr(sphere, "map2alm", counted)
    ingest(config.RunConfig.model_validate(run_config(datadir, stores, sims=[0, 1, 2])))
    assert calls == {2: 4}, calls  # sims 1 and 2
    alone = {"cmb+noise": tmp_path / "alone-e.zarr", "cmb+noise B": tmp_path / "alone-b.zarr"}
    ingest(config.RunConfig.model_validate(run_config(datadir, alone, sims=[0, 1, 2])))
    for key, path in alone.items():
        summed, direct = open_maps(stores[key]).maps.values, open_maps(path).maps.values
        ulp = np.spacing(np.abs(direct).max(axis=-1, keepdims=True))  # float32, at the peak of each field
        assert (np.abs(summed - direct) <= ulp).all(), (key, (np.abs(summed - direct) / ulp).max())
    np.testing.assert_array_equal(open_maps(stores["cmb+noise"]).maps.values,
                                  open_maps(built[0]["cmb+noise"]).maps.sel(sim=[0, 1, 2]).values)


SLOW_INGEST = """
import sys, time
from ensemble import cli, planck

read = planck.FFP10Simulations.read


def slow(self, k, **kwargs):
    time.sleep(0.25)
    return read(self, k, **kwargs)


planck.FFP10Simulations.read = slow
sys.exit(cli.main(["ingest", {config!r}, "--scheduler", "threads", "--quiet"]))
"""


def test_resume_after_sigkill_prepares_only_the_rest(tmp_path, datadir, built):
    path = tmp_path / "maps.zarr"
    cfg_path = write_config(tmp_path / "run.yaml", run_config(datadir, {"cmb+noise": path},
                                                               sims={"start": 0, "stop": NSIMS}))
    run_and_kill(SLOW_INGEST.format(config=cfg_path), path, complete_at_least=4)
    group = zarr.open_group(path, mode="r")
    sims, complete = group["sim"][:], group["complete"][:]
    held = sims[complete]
    assert 4 <= held.size < len(PAIRS), "the kill must land mid-run"
    chunks = {p: os.stat(path / "maps" / "c" / str(p) / "0" / "0").st_mtime_ns for p in np.flatnonzero(complete)}
    report, = ingest(config.load_config(cfg_path))
    assert sorted(report.prepared) == [s for s in PAIRS if s not in held]  # finished sims are not redone
    assert {p: os.stat(path / "maps" / "c" / str(p) / "0" / "0").st_mtime_ns for p in chunks} == chunks
    a, b = zarr.open_group(path, mode="r"), zarr.open_group(built[0]["cmb+noise"], mode="r")
    assert report.unavailable == [MISSING] and a.attrs["unavailable_sims"] == [MISSING]
    assert sorted(a.array_keys()) == sorted(b.array_keys())
    for name in a.array_keys():
        np.testing.assert_array_equal(a[name][...], b[name][...], err_msg=name)


def test_unreadable_file_fails_by_name_or_is_skipped(tmp_path, datadir, capsys):
    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    bad = data / planck.CMB_PATTERN.format(method="smica", k=7)
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])  # truncated
    path = tmp_path / "maps.zarr"
    cfg = run_config(data, {"cmb+noise": path})
    assert cli.main(["ingest", write_config(tmp_path / "a.yaml", cfg), "--scheduler", "threads", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "1 simulation(s) could not be read" in err and f"sim 7: FitsFormatError: {bad}" in err and "truncated" in err
    ensemble = MapStore(path)  # the readable ones; sim 7 is recorded as failed, not a gap
    assert ensemble.sims.tolist() == [s for s in PAIRS if s != 7] and ensemble.failed == [7]
    spec = MeasurementSpec(masks.Footprint.full_sky(ensemble.nside), statistics.Thresholds.uniform(-1, 1, 5))
    with pytest.warns(pipeline.IngestWarning, match=r"1 sims whose files could not be read are left out \(ids \[7\]"):
        pipeline.measure(ensemble, tmp_path / "results.zarr", spec)
    cfg["ingest"]["skip_bad_files"] = True
    assert cli.main(["ingest", write_config(tmp_path / "b.yaml", cfg), "--quiet"]) == 0
    out = capsys.readouterr()
    assert "prepared 0 now" in out.out and bad.name in out.err
    attrs = zarr.open_group(path, mode="r").attrs
    assert list(attrs["failed_sims"]) == ["7"] and bad.name in attrs["failed_sims"]["7"]
    shutil.copy(datadir / bad.name, bad)  # the file repaired: the rerun prepares it
    assert cli.main(["ingest", write_config(tmp_path / "c.yaml", cfg), "--quiet"]) == 0
    assert "prepared 1 now" in capsys.readouterr().out
    assert MapStore(path).sims.tolist() == PAIRS and zarr.open_group(path, mode="r").attrs["failed_sims"] == {}


def test_an_observed_file_changed_since_the_store_was_made_is_refused(tmp_path, datadir, capsys):
    """The observed map is prepared again when its file's size or time changed and compared
    with the stored one: a file rewritten in place (here Q and U doubled) would leave the store
    mixed."""
    from astropy.io import fits

    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    cfg = write_config(tmp_path / "a.yaml", run_config(data, {"cmb+noise": tmp_path / "maps.zarr"}))
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    assert cli.main(["ingest", cfg, "--quiet"]) == 0  # unchanged: nothing to do
    observed = next(data.glob("COM_CMB_IQU-smica_*_full.fits"))
    os.utime(observed)  # touched, not changed: the same map, accepted
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    with fits.open(observed, mode="update") as hdul:
        for name in ("Q_STOKES", "U_STOKES"):
            hdul[1].data[name] *= 2
    assert cli.main(["ingest", cfg, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"its observed map is not the one {observed} gives now" in err and len(err.strip().splitlines()) == 1


def test_a_complete_store_needs_no_files_but_an_incomplete_or_other_one_does(tmp_path, datadir, capsys):
    """Raw files removed (or moved) after ingest: a rerun with the source and preparation the
    stores were last ingested with, whose sims they hold, has nothing to do and says why (also
    for fewer sims, or one store of two); a store that lacks a sim, or another preparation,
    still needs the files and names what is missing."""
    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    stores = {"cmb+noise": tmp_path / "maps.zarr", "noise": tmp_path / "noise.zarr"}
    cfg = write_config(tmp_path / "a.yaml", run_config(data, stores))
    assert cli.main(["ingest", write_config(tmp_path / "few.yaml", run_config(data, stores, sims=[0, 1])),
                     "--quiet"]) == 0  # then grown by the config a.yaml
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    before = {k: open_maps(p).maps.values for k, p in stores.items()}
    shutil.rmtree(data)
    capsys.readouterr()
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    out = capsys.readouterr()
    assert f"(cmb+noise): {len(PAIRS)} sims, prepared 0 now" in out.out and "(noise): 13 sims, prepared 0 now" in out.out
    assert out.err.count("the store holds every sim asked for, made with these settings: nothing to ingest") == 2
    assert f"{data}: no smica map matching" in out.err
    for kind, path in stores.items():
        np.testing.assert_array_equal(open_maps(path).maps.values, before[kind])
    fewer = run_config(data, {"cmb+noise": stores["cmb+noise"]}, sims=[0, 2])
    assert cli.main(["ingest", write_config(tmp_path / "fewer.yaml", fewer), "--quiet"]) == 0
    assert "nothing to ingest" in capsys.readouterr().err
    other = run_config(data, stores)
    other["ingest"]["preparation"]["fwhm_out_arcmin"] = 90.0
    assert cli.main(["ingest", write_config(tmp_path / "b.yaml", other), "--quiet"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"ensemble ingest: error: map store {stores['cmb+noise']} was last ingested with other source or preparation "
        f"settings, which needs the source's files: {data}: no smica map matching COM_CMB_IQU-smica_*_R3.0*_full.fits")
    store.unmark(stores["noise"], None, [PAIRS[0]])
    for chunk in (stores["noise"] / "maps" / "c" / str(PAIRS[3])).rglob("*"):  # (the noise store holds 0..12)
        if chunk.is_file():
            chunk.unlink()  # a lost chunk
    assert cli.main(["ingest", cfg, "--quiet"]) == 2
    assert f"map store {stores['noise']} lacks 2 sims (ids [{PAIRS[0]}, {PAIRS[3]}]), which needs the source's " \
           f"files: {data}: no smica map matching" in capsys.readouterr().err


def test_a_sim_whose_file_changed_is_prepared_again(tmp_path, datadir, capsys):
    """A sim file rewritten after its sim was prepared (a header fixed as a note advised, a
    file replaced) is prepared again by the next ingest, equal to a fresh ingest of the files,
    and the results measured from it are measured again by the next measure."""
    from astropy.io import fits

    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    measure = {"results": str(tmp_path / "results.zarr"), "thresholds": {"num": 5}, "directions_nside": 1}
    cfg = write_config(tmp_path / "a.yaml", {**run_config(data, {"cmb+noise": tmp_path / "maps.zarr"}),
                                             "measure": measure})
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    assert cli.main(["measure", cfg, "--quiet"]) == 0
    changed = data / planck.CMB_PATTERN.format(method="smica", k=PAIRS[1])
    with fits.open(changed, mode="update") as hdul:
        for name in ("Q_STOKES", "U_STOKES"):
            hdul[1].data[name] *= 1.5
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    out = capsys.readouterr()
    assert "prepared 1 now" in out.out
    assert f"the files of 1 sims changed since they were prepared (ids [{PAIRS[1]}])" in out.err
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    assert "prepared 0 now" in capsys.readouterr().out
    fresh = write_config(tmp_path / "b.yaml", {**run_config(data, {"cmb+noise": tmp_path / "fresh.zarr"}),
                                               "measure": {**measure, "results": str(tmp_path / "fresh-results.zarr")}})
    assert cli.main(["ingest", fresh, "--quiet"]) == 0
    np.testing.assert_array_equal(open_maps(tmp_path / "maps.zarr").maps.values,
                                  open_maps(tmp_path / "fresh.zarr").maps.values)
    # the results of the changed sim are measured again, and only they
    assert cli.main(["measure", cfg, "--quiet"]) == 0
    assert (f"the maps of 1 sims were prepared again since they were measured (their files changed; ids "
            f"[{PAIRS[1]}]): measuring them again") in capsys.readouterr().err
    assert cli.main(["measure", cfg]) == 0
    assert "measured 0 chunks" in capsys.readouterr().out
    assert cli.main(["measure", fresh, "--quiet"]) == 0
    again, new = (store.open_dataset(tmp_path / name, "default/sims") for name in ("results.zarr", "fresh-results.zarr"))
    for name in ("alpha", "D"):
        np.testing.assert_array_equal(again[name].values, new[name].values)


def test_a_changed_sim_whose_new_file_fails_is_measured_once_it_is_held_again(tmp_path, datadir, capsys):
    """A sim whose file is replaced by an unreadable one is left out by the next ingest (with
    skip_bad_files) and measure keeps its results; once a readable new file is ingested, measure
    measures it again."""
    from astropy.io import fits

    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    measure = {"results": str(tmp_path / "results.zarr"), "thresholds": {"num": 5}, "directions_nside": 1}
    cfg = write_config(tmp_path / "a.yaml", {**run_config(data, {"cmb+noise": tmp_path / "maps.zarr"},
                                                          skip_bad_files=True), "measure": measure})
    assert cli.main(["ingest", cfg, "--quiet"]) == 0 and cli.main(["measure", cfg, "--quiet"]) == 0
    changed = data / planck.CMB_PATTERN.format(method="smica", k=PAIRS[1])
    good = changed.read_bytes()
    changed.write_bytes(b"not a FITS file")
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    assert cli.main(["measure", cfg, "--quiet"]) == 0
    assert "could not be read are left out" in capsys.readouterr().err
    changed.write_bytes(good)
    with fits.open(changed, mode="update") as hdul:
        hdul[1].data["Q_STOKES"] *= 1.5
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    assert cli.main(["measure", cfg, "--quiet"]) == 0
    assert f"were prepared again since they were measured (their files changed; ids [{PAIRS[1]}])" in \
        capsys.readouterr().err


def test_a_raw_file_removed_after_ingest_leaves_the_results_usable(tmp_path, datadir, capsys):
    """The listing of the source's files is recorded with the maps but does not identify them: a
    sim file removed after it was prepared (its sim still held) does not tie the results to it."""
    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    measure = {"results": str(tmp_path / "results.zarr"), "thresholds": {"num": 5}, "directions_nside": 1}
    cfg = write_config(tmp_path / "a.yaml", {**run_config(data, {"cmb+noise": tmp_path / "maps.zarr"}),
                                             "measure": measure})
    assert cli.main(["ingest", cfg, "--quiet"]) == 0 and cli.main(["measure", cfg, "--quiet"]) == 0
    (data / planck.CMB_PATTERN.format(method="smica", k=PAIRS[1])).unlink()
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    assert cli.main(["measure", cfg]) == 0
    assert "measured 0 chunks" in capsys.readouterr().out
    assert cli.main(["infer", cfg, "--quiet"]) == 0


def test_a_sim_of_a_killed_run_whose_file_changed_is_prepared_again(tmp_path, datadir, monkeypatch, capsys):
    """A run killed after writing its sims, before its end (as if by SIGKILL: nothing of the end
    of the run is done), has recorded the stats of their files: a file changed afterwards is
    noticed by the next ingest."""
    from astropy.io import fits

    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    cfg = write_config(tmp_path / "a.yaml", run_config(data, {"cmb+noise": tmp_path / "maps.zarr"}))
    with monkeypatch.context() as patched:
        patched.setattr(pipeline, "_record_failures", lambda report: None)
        assert cli.main(["ingest", cfg, "--quiet"]) == 0
    changed = data / planck.CMB_PATTERN.format(method="smica", k=PAIRS[2])
    with fits.open(changed, mode="update") as hdul:
        hdul[1].data["Q_STOKES"] *= 1.5
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    out = capsys.readouterr()
    assert "prepared 1 now" in out.out
    assert f"the files of 1 sims changed since they were prepared (ids [{PAIRS[2]}])" in out.err


def test_sims_held_without_a_record_of_their_files_are_recorded(tmp_path, datadir, capsys):
    """A store whose sims have no record of their files (made by an earlier version) says so
    once, records them, and notices a later change."""
    from astropy.io import fits

    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    cfg = write_config(tmp_path / "a.yaml", run_config(data, {"cmb+noise": tmp_path / "maps.zarr"}))
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    group = zarr.open_group(tmp_path / "maps.zarr", mode="r+")
    group.attrs["inputs"] = {k: v for k, v in group.attrs["inputs"].items() if k != str(PAIRS[3])}
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    out = capsys.readouterr()
    assert "prepared 0 now" in out.out
    assert f"1 sims were prepared without a record of their files (ids [{PAIRS[3]}])" in out.err
    assert str(PAIRS[3]) in zarr.open_group(tmp_path / "maps.zarr", mode="r").attrs["inputs"]
    with fits.open(data / planck.CMB_PATTERN.format(method="smica", k=PAIRS[3]), mode="update") as hdul:
        hdul[1].data["Q_STOKES"] *= 1.5
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    out = capsys.readouterr()
    assert "prepared 1 now" in out.out and "without a record" not in out.err


def test_a_sim_of_an_implausible_amplitude_is_noted(tmp_path, datadir, capsys):
    """A CMB file in mK labelled K_CMB passes every check of its own columns, but its prepared
    map is some 1000 times the observed map's: noted, on the terminal and in the store."""
    from astropy.io import fits

    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    with fits.open(data / planck.CMB_PATTERN.format(method="smica", k=PAIRS[0]), mode="update") as hdul:
        for name in ("Q_STOKES", "U_STOKES"):
            hdul[1].data[name] *= 1000
    cfg = write_config(tmp_path / "a.yaml", run_config(data, {"cmb+noise": tmp_path / "maps.zarr"}))
    assert cli.main(["ingest", cfg, "--quiet"]) == 0
    err = capsys.readouterr().err
    assert f"sim {PAIRS[0]} (cmb+noise): the rms of its prepared map is" in err and "units" in err
    assert err.count("times the observed map's") == 1
    notes = zarr.open_group(tmp_path / "maps.zarr", mode="r").attrs["notes"]
    assert "times the observed map's" in notes[str(PAIRS[0])][0]


def test_config_errors_name_the_file_and_field(tmp_path, datadir):
    good = run_config(datadir, {"cmb+noise": tmp_path / "m.zarr"})
    invalid = [
        ({"ingest": {**good["ingest"], "preparation": {"nside_out": 33}}}, "ingest.preparation"),
        ({"ingest": {**good["ingest"], "preparation": {"nside_out": 32, "lmax": 500}}}, "ingest.preparation"),
        ({"source": {**good["source"], "kind": "cmb"}}, "source.kind"),
        ({"source": {"name": "nope"}}, "source: .*unknown source 'nope'"),
        ({"ingest": {**good["ingest"], "stores": {"cmb+noise": str(tmp_path / "m.zarr"),
                                                  "noise": str(tmp_path / "m.zarr")}}}, "a store of its own"),
    ]
    for k, (update, match) in enumerate(invalid):
        path = write_config(tmp_path / f"c{k}.yaml", {**good, **update})
        with pytest.raises(ValueError, match=f"(?s)config {path}: invalid.*{match}"):
            config.load_config(path)
    unbuildable = [  # valid YAML, refused when the source is built, before any work
        ({"source": {**good["source"], "colour": "blue"}}, "source 'smica'.*colour"),
        ({"ingest": {**good["ingest"], "stores": {"dust": "x.zarr"}}}, "kind must be one of"),
    ]
    for k, (update, match) in enumerate(unbuildable):
        with pytest.raises(ValueError, match=match):
            runs.prepared_ensembles(config.load_config(write_config(tmp_path / f"u{k}.yaml", {**good, **update})))
    cfg = config.load_config(write_config(tmp_path / "ok.yaml", good))
    assert runs.measured_store(cfg) == tmp_path / "m.zarr"  # measure defaults to the first ingested store


def test_sources_and_lookalikes_commands(tmp_path, capsys):
    assert cli.main(["sources"]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert rows[0].split() == ["name", "module", "description"]
    assert any(r.split()[:2] == ["smica", "ensemble.planck"] for r in rows)
    assert cli.main(["lookalikes", str(tmp_path), "--nside", "16", "--nsims", "3", "--missing-cmb", "1"]) == 0
    sims = planck.FFP10Simulations(tmp_path, "smica")
    assert sims.ids.tolist() == [0, 2] and sims.skipped == {"cmb": [1], "noise": []}


def test_readers_notes_reach_the_user_and_the_store(tmp_path, datadir, capsys):
    """A file without POLCCONV, read by a worker thread: the assumption is warned of on the
    terminal and recorded in the store (before, the warning was lost on two threads)."""
    from astropy.io import fits

    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    quiet = data / planck.NOISE_PATTERN.format(method="smica", k=3)
    fits.delval(quiet, "POLCCONV", ext=1)
    path = tmp_path / "maps.zarr"
    cfg = run_config(data, {"cmb+noise": path}, sims=[2, 3, 4])
    assert cli.main(["ingest", write_config(tmp_path / "a.yaml", cfg), "--scheduler", "threads", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert f"warning: {quiet} HDU 1: no POLCCONV keyword; assumed COSMO" in err
    notes = zarr.open_group(path, mode="r").attrs["notes"]
    assert list(notes) == ["3"] and any("assumed COSMO" in n for n in notes["3"])


def test_t_and_e_stores_from_one_read_and_fields_refuse_to_be_compared(tmp_path, datadir, reads):
    from ensemble import inference, masks, statistics
    from ensemble.measurement import MeasurementSpec

    stores = {"cmb+noise": tmp_path / "e.zarr", "cmb+noise T": tmp_path / "t.zarr"}
    ingest(config.RunConfig.model_validate(run_config(datadir, stores, sims=[0, 1, 2])))
    assert {n for name, n in reads.items() if "_mc_" in name} == {1}, reads  # each file read once for T and E
    fields = {kind: zarr.open_group(path, mode="r").attrs["field"] for kind, path in stores.items()}
    assert fields == {"cmb+noise": "E", "cmb+noise T": "T"}
    spec = MeasurementSpec(masks.Footprint.full_sky(NSIDE_OUT), statistics.Thresholds.uniform(-1.5, 1.5, 7), None)
    for kind, path in stores.items():
        pipeline.measure(MapStore(path), tmp_path / "results.zarr", spec, group=kind.replace(" ", "-"),
                         executor=Executor(progress=False))
    e_observed = xr.open_zarr(tmp_path / "results.zarr", group="cmb+noise/observed", consolidated=False)
    t_sims = xr.open_zarr(tmp_path / "results.zarr", group="cmb+noise-T/sims", consolidated=False)
    with pytest.raises(ValueError, match=r"mismatched field between data \('E'\) and simulations \('T'\)"):
        inference.infer(e_observed, t_sims, beta=False)


def test_ingest_memory_is_checked_before_the_simulations(tmp_path, datadir, monkeypatch):
    from ensemble import compute

    path = tmp_path / "maps.zarr"
    cfg = config.RunConfig.model_validate(run_config(datadir, {"cmb+noise": path}, sims=[0, 1]))
    monkeypatch.setattr(pipeline, "ingest_task_bytes", lambda nside_in: 10**15 if nside_in == NSIDE_IN else 0)
    with pytest.raises(ValueError, match=rf"ingest of Nside-{NSIDE_IN} files: 2 tasks at once need about"):
        ingest(cfg)
    assert not zarr.open_group(path, mode="r")["complete"][:].any(), "no simulation was prepared"
    assert compute.ingest_task_bytes(2048) / 1e9 == pytest.approx(3.0, rel=0.02)


def test_an_absurd_value_in_a_file_fails_that_sim_naming_the_file(tmp_path, datadir, capsys):
    from astropy.io import fits

    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    spiked = data / planck.NOISE_PATTERN.format(method="smica", k=3)
    with fits.open(spiked, mode="update") as hdul:
        hdul[1].data["Q_STOKES"][100] = 1e20
    path = tmp_path / "maps.zarr"
    cfg = run_config(data, {"cmb+noise": path}, sims=[2, 3, 4])
    assert cli.main(["ingest", write_config(tmp_path / "a.yaml", cfg), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"sim 3: FitsFormatError: {spiked} HDU 1 column Q_STOKES: absurd value 1e+20 at row 100" in err, err
    assert MapStore(path).failed == [3]


def test_ctrl_c_during_ingest_counts_the_sims_of_every_store(tmp_path, datadir):
    import signal
    import subprocess
    import sys

    stores = {"cmb+noise": tmp_path / "maps.zarr", "noise": tmp_path / "noise.zarr"}
    cfg_path = write_config(tmp_path / "run.yaml", run_config(datadir, stores, sims={"start": 0, "stop": NSIMS}))
    proc = subprocess.Popen([sys.executable, "-c", SLOW_INGEST.format(config=cfg_path)], stderr=subprocess.PIPE,
                            text=True)
    wait_for_complete(proc, stores["noise"], 4)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 130 and "Traceback" not in err, err
    both = set(range(NSIMS)) - {MISSING}  # every store holds these, the noise store also MISSING
    held = {kind: set(zarr.open_group(p, mode="r")["sim"][:][zarr.open_group(p, mode="r")["complete"][:]].tolist())
            for kind, p in stores.items()}
    done = len(set(range(NSIMS)) - (both - held["cmb+noise"]) - (set(range(NSIMS)) - held["noise"]))
    assert f"interrupted; {done} of {NSIMS} sims done; rerun the same command to resume" in err, err
