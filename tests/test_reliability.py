"""The promises of the stores (docs/reliability.md), each tested the hard way: two writers at
once, kills swept over the creation of a group, a full disk and a read-only file system at
every write, Ctrl-C, a changed observed map, and chunk files or array metadata lost."""

import errno
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import psutil
import pytest
import yaml
import zarr

from ensemble import cli, store

from .kill import wait_for_complete
from .regression import RESULT_VARS

RUN = {
    "generator": {"kind": "gaussian-si", "nside": 32, "fwhm_arcmin": 60.0, "root_seed": 7},
    "simulate": {"store": "maps.zarr", "sims": {"start": 0, "stop": 96}, "chunk_size": 8,
                 "observed": {"kind": "planted", "root_seed": 1, "params": {"strength": 1.0}}},
    "measure": {"results": "results.zarr", "group": "cut", "chunk_size": 8,
                "thresholds": {"start": -1.5, "stop": 1.5, "num": 9},
                "mask": {"kind": "galactic-cut", "latitude_deg": 20.0}, "directions_nside": 2},
}


def write_config(folder, data=RUN, name="run.yaml"):
    """``data`` with its relative store paths in ``folder``, written there as ``name``."""
    data = {**data, "simulate": {**data["simulate"], "store": str(folder / data["simulate"]["store"])},
            "measure": {**data["measure"], "results": str(folder / data["measure"]["results"])}}
    path = folder / name
    path.write_text(yaml.safe_dump(data))
    return path


def ensemble_command(*args, cwd, **kwargs):
    """``ensemble ARGS`` in a fresh process (started, not waited for)."""
    return subprocess.Popen([sys.executable, "-m", "ensemble.cli", *map(str, args)], cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kwargs)


def results_of(path, group="cut"):
    out = {}
    for part in ("sims", "observed"):
        ds = store.open_dataset(path, f"{group}/{part}")
        out.update({f"{part}/{name}": ds[name].values for name in RESULT_VARS})
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The maps and results of an uninterrupted run."""
    folder = tmp_path_factory.mktemp("reference")
    config = write_config(folder)
    assert cli.main(["simulate", str(config), "--quiet"]) == 0
    assert cli.main(["measure", str(config), "--quiet"]) == 0
    return folder, {name: arr[...] for name, arr in zarr.open_group(folder / "maps.zarr").arrays()}, \
        results_of(folder / "results.zarr")


def assert_complete_and_equal(folder, reference):
    _, maps, results = reference
    got = {name: arr[...] for name, arr in zarr.open_group(folder / "maps.zarr").arrays()}
    assert sorted(got) == sorted(maps)
    for name in maps:
        assert np.array_equal(got[name], maps[name], equal_nan=True), name
    if (folder / "results.zarr").exists():
        for name, values in results_of(folder / "results.zarr").items():
            assert np.array_equal(values, results[name]), name


@pytest.mark.slow
@pytest.mark.parametrize("command", ["simulate", "measure"])
def test_two_writers_never_share_a_store(tmp_path, reference, command):
    """Two processes on one store, started together (random offsets up to 0.4 s), many times:
    one writes, the other fails at once naming the holder (or, once the first has finished,
    finds nothing to do); the store always ends complete and equal to an uninterrupted run."""
    rng = np.random.default_rng(0)
    for trial in range(5):
        folder = tmp_path / f"trial{trial}"
        folder.mkdir()
        config = write_config(folder)
        if command == "measure":
            assert cli.main(["simulate", str(config), "--quiet"]) == 0
        first = ensemble_command(command, config, cwd=folder)
        time.sleep(rng.uniform(0, 0.4))
        second = ensemble_command(command, config, cwd=folder)
        outcomes = []
        for proc in (first, second):
            out, err = proc.communicate(timeout=120)
            outcomes.append((proc.returncode, err))
        locked = [err for code, err in outcomes if code == 2]
        assert all(code in (0, 2) for code, _ in outcomes), outcomes
        assert len(locked) <= 1, outcomes
        for err in locked:
            assert "is being written by pid" in err and "remove the lock" in err, err
        assert_complete_and_equal(folder, reference)


def test_stale_lock_of_a_killed_writer_is_taken_over(tmp_path, reference):
    folder = tmp_path
    config = write_config(folder)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import time, sys; from ensemble import store\n"
        "with store.writing(sys.argv[1]):\n    print('held', flush=True); time.sleep(60)\n"),
        str(folder / "maps.zarr")], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    assert cli.main(["simulate", str(config), "--quiet"]) == 2  # held by a live process
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert store.lock_path(folder / "maps.zarr").exists()  # left behind by the killed process
    assert cli.main(["simulate", str(config), "--quiet"]) == 0
    assert_complete_and_equal(folder, (None, reference[1], {}))


def test_lock_of_a_killed_writer_not_yet_reaped_is_waited_for(tmp_path):
    """A killed writer is a zombie until its parent reaps it, and its pid still answers: the
    next writer waits for it (it writes nothing more) instead of refusing."""
    path = tmp_path / "maps.zarr"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import os, sys; from ensemble import store\n"
        "with store.writing(sys.argv[1]):\n    print('held', flush=True); os.kill(os.getpid(), 9)\n"),
        str(path)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    while psutil.Process(holder.pid).status() != psutil.STATUS_ZOMBIE:
        time.sleep(0.01)
    reaper = threading.Timer(1.0, holder.wait)
    reaper.start()
    start = time.monotonic()
    with store.writing(path):
        waited = time.monotonic() - start
    reaper.join()
    assert 0.9 < waited < store.EXITING_WAIT


def test_empty_lock_of_a_writer_killed_as_it_took_the_lock_is_taken_over(tmp_path):
    """A writer killed between creating its lock marker and writing its pid into it leaves an
    empty marker: the next writer takes it over once it is EMPTY_MARKER_AGE old, waiting if it
    is younger; the error while it is held names no made-up pid."""
    path = tmp_path / "maps.zarr"
    lock = store.lock_path(path)
    lock.touch()
    old = time.time() - 2 * store.EMPTY_MARKER_AGE
    os.utime(lock, (old, old))
    start = time.monotonic()
    with store.writing(path):
        assert time.monotonic() - start < 1.0
    assert not lock.exists()
    lock.touch()
    start = time.monotonic()
    with store.writing(path):
        waited = time.monotonic() - start
    assert store.EMPTY_MARKER_AGE - 0.2 < waited < store.EXITING_WAIT
    lock.touch()
    assert "not yet recorded itself" in store._holder(lock)


def test_kills_swept_over_the_creation_of_a_group(tmp_path, reference):
    """SIGKILL ``ensemble measure`` at times spread over its start (config, store creation,
    the observed map, the first chunks): every rerun completes the results bit-identically."""
    base = tmp_path / "maps"
    base.mkdir()
    config = write_config(base)
    assert cli.main(["simulate", str(config), "--quiet"]) == 0
    for k, delay in enumerate(np.linspace(0.3, 2.4, 8)):
        folder = tmp_path / f"kill{k}"
        folder.mkdir()
        (folder / "maps.zarr").symlink_to(base / "maps.zarr")
        write_config(folder)
        proc = ensemble_command("measure", folder / "run.yaml", cwd=folder)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        assert cli.main(["measure", str(folder / "run.yaml"), "--quiet"]) == 0
        for name, values in results_of(folder / "results.zarr").items():
            assert np.array_equal(values, reference[2][name]), (delay, name)


def _fail_at_write(monkeypatch, n: int, error: OSError):
    """Make the ``n``-th file written by zarr or by the store's writes of new groups
    (``Path.write_bytes``) fail with ``error`` (and every later one)."""
    import pathlib

    import zarr.storage._local as local

    real_put, real_write = local._put, pathlib.Path.write_bytes
    count = {"writes": 0}

    def failing(path):
        count["writes"] += 1
        if count["writes"] >= n:
            raise OSError(error.errno, error.strerror, str(path))

    def put(path, value, exclusive=False):
        failing(path)
        return real_put(path, value, exclusive)

    def write_bytes(path, data):
        failing(path)
        return real_write(path, data)

    monkeypatch.setattr(local, "_put", put)
    monkeypatch.setattr(pathlib.Path, "write_bytes", write_bytes)
    return count


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES, errno.EROFS])
def test_full_disk_or_read_only_at_any_write(tmp_path, reference, monkeypatch, capsys, code):
    """A write error at the n-th file of a run, for n swept over the run: one line naming the
    path and the cause, and the rerun (with the disk fixed) completes bit-identically."""
    folder = tmp_path
    config = write_config(folder)
    for n in (1, 2, 3, 5, 8, 13, 21, 34, 55, 89, 144, 233, 10**6):
        with monkeypatch.context() as patch:
            count = _fail_at_write(patch, n, OSError(code, os.strerror(code)))
            status = cli.main(["simulate", str(config), "--quiet"]) or cli.main(["measure", str(config), "--quiet"])
        err = capsys.readouterr().err
        if count["writes"] < n:
            assert status == 0, err
            break
        assert status == 2, err
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1 and os.strerror(code) in lines[0] and ".zarr" in lines[0], err
    assert_complete_and_equal(folder, reference)


def test_results_path_that_is_a_file(tmp_path, capsys):
    config = write_config(tmp_path, {**RUN, "measure": {**RUN["measure"], "source": "stream"}})
    (tmp_path / "results.zarr").write_text("not a store")
    assert cli.main(["measure", str(config), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "results.zarr" in err, err


def test_the_next_write_of_a_file_removes_what_a_killed_writer_left(tmp_path):
    """A writer killed by SIGKILL halfway through a file leaves its temporary; the next write of
    the file removes it, but not the temporary of a live writer or of a writer on another host
    (one whose name extends this host's included)."""
    from ensemble import atomic

    target = tmp_path / "report.html"
    code = ("import os, signal, sys\nfrom ensemble import atomic\n"
            "with atomic.replacing(sys.argv[1]) as f:\n    f.write(b'half')\n    f.flush()\n"
            "    os.kill(os.getpid(), signal.SIGKILL)\n")
    assert subprocess.run([sys.executable, "-c", code, str(target)]).returncode == -signal.SIGKILL
    left = list(tmp_path.glob(".report.html.tmp-*"))
    assert len(left) == 1 and left[0].read_bytes() == b"half" and not target.exists()
    live = tmp_path / f".report.html.tmp-{atomic.HOST}-{os.getpid()}-00000000"
    dead = left[0].name.split("-")[-2]
    elsewhere = [tmp_path / f".report.html.tmp-{atomic.HOST}x-{dead}-00000000",
                 tmp_path / f".report.html.tmp-{atomic.HOST}-{dead}-{dead}-00000000"]  # host "<this>-<n>"
    for other in (live, *elsewhere):
        other.write_bytes(b"being written")
    atomic.write_text(target, "whole")
    assert target.read_text() == "whole"
    assert sorted(tmp_path.glob(".report.html.tmp-*")) == sorted([live, *elsewhere])


def test_ctrl_c_is_one_line_and_the_rerun_resumes(tmp_path, reference):
    folder = tmp_path
    config = write_config(folder)
    (folder / "maps.zarr").symlink_to(reference[0] / "maps.zarr")
    proc = ensemble_command("measure", config, "--scheduler", "threads", cwd=folder)
    wait_for_complete(proc, folder / "results.zarr" / "cut" / "sims", 8)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("the run finished before the interrupt")
    assert proc.returncode == 130, err
    lines = [line for line in err.splitlines() if "interrupted" in line]
    assert len(lines) == 1 and "of 96 sims done; rerun the same command to resume" in lines[0], err
    assert "Traceback" not in err
    assert cli.main(["measure", str(config), "--quiet"]) == 0
    for name, values in results_of(folder / "results.zarr").items():
        assert np.array_equal(values, reference[2][name]), name


def test_a_changed_observed_map_is_measured_again(tmp_path, reference, capsys):
    folder = tmp_path
    config = write_config(folder)
    assert cli.main(["simulate", str(config), "--quiet"]) == 0
    assert cli.main(["measure", str(config), "--quiet"]) == 0
    first = store.open_dataset(folder / "results.zarr", "cut/observed").D.values
    import shutil

    shutil.rmtree(folder / "maps.zarr")  # rebuilt with another observed map at the same path
    other = {**RUN, "simulate": {**RUN["simulate"], "observed": {"kind": "planted", "root_seed": 2,
                                                                 "params": {"strength": 1.0}}}}
    config = write_config(folder, other)
    assert cli.main(["simulate", str(config), "--quiet"]) == 0
    capsys.readouterr()
    assert cli.main(["measure", str(config), "--quiet"]) == 0
    again = store.open_dataset(folder / "results.zarr", "cut/observed")
    assert again.attrs["observed_sha256"] == zarr.open_group(folder / "maps.zarr")["observed"].attrs["observed_sha256"]
    assert again.D.values != first
    assert "warning: result store" in capsys.readouterr().err  # "… the observed map changed (a → b)"


def test_a_failed_measure_does_not_tie_the_group_to_its_settings(tmp_path, reference, capsys):
    (tmp_path / "maps.zarr").symlink_to(reference[0] / "maps.zarr")
    bad = {**RUN, "measure": {**RUN["measure"], "thresholds": {"start": 50.0, "stop": 90.0, "num": 5}}}
    assert cli.main(["measure", str(write_config(tmp_path, bad, "bad.yaml")), "--quiet"]) == 2
    assert "thresholds" in capsys.readouterr().err
    assert cli.main(["measure", str(write_config(tmp_path)), "--quiet"]) == 0
    for name, values in results_of(tmp_path / "results.zarr").items():
        assert np.array_equal(values, reference[2][name]), name


def _with(data, section, **values):
    return {**data, section: {**data[section], **values}}


@pytest.mark.parametrize("update, message", [
    (lambda d: _with(d, "measure", group=".."), "measure.group"),
    (lambda d: _with(d, "measure", group="maps"), "reserved name"),
    (lambda d: _with(d, "measure", group="zarr.json"), "reserved name"),
    (lambda d: _with(d, "measure", group="Maps"), "reserved name"),
    (lambda d: _with(d, "measure", group="g" * 101), "measure.group"),
    (lambda d: _with(d, "measure", group="g" * 95, noise_store="noise.zarr"), "-noise': expected a plain name"),
    (lambda d: _with(d, "simulate", sims={"start": 0, "stop": 10**11}), "at most"),
    (lambda d: _with(d, "generator", kind="planted", params={"strength": "abc"}), "generator 'planted'"),
    (lambda d: _with(d, "generator", fwhm_arcmin=1e7), "non-finite"),
])
def test_hostile_settings_are_one_line_before_any_write(tmp_path, capsys, update, message):
    config = write_config(tmp_path, update(RUN))
    assert cli.main(["simulate", str(config), "--quiet"]) == 2 or cli.main(["measure", str(config), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) <= 3 and message in err and "Traceback" not in err, err
    assert not (tmp_path / "maps.zarr" / "maps" / "c").exists(), "no map was written"


def test_paths_of_the_wrong_kind_are_refused(tmp_path, reference, capsys):
    config = write_config(tmp_path, _with(RUN, "measure", results=str(reference[0] / "maps.zarr")))
    (tmp_path / "maps.zarr").symlink_to(reference[0] / "maps.zarr")
    cases = [(["measure", str(config)], "is a map store"),
             (["simulate", str(write_config(tmp_path, _with(RUN, "simulate", store=str(reference[0] / "results.zarr")),
                                            "s.yaml"))], "is not a map store")]
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "notes.txt").write_text("mine")
    cases.append((["measure", str(write_config(tmp_path, _with(RUN, "measure", results=str(plain)), "p.yaml"))],
                  "is a folder that is not a zarr store"))
    for args, message in cases:
        assert cli.main([*args, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert (plain / "notes.txt").read_text() == "mine" and sorted(p.name for p in plain.iterdir()) == ["notes.txt"]


def test_remeasuring_removes_the_stale_inference_and_empty_ranges_write_nothing(tmp_path, capsys):
    folder = tmp_path
    config = write_config(folder)
    for step in ("simulate", "measure", "infer"):
        assert cli.main([step, str(config), "--quiet"]) == 0
    inference = folder / "results.zarr" / "cut" / "inference"
    before = store.open_dataset(folder / "results.zarr", "cut/inference").alpha_fisher_p.values
    assert cli.main(["infer", str(config), "--quiet", "--nu-range", "5", "9"]) == 2
    assert "holds no threshold" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["infer", str(config), "--quiet", "--nu-range", "nan", "1"])
    assert "argument --nu-range: expected a number, got 'nan'" in capsys.readouterr().err
    assert store.open_dataset(folder / "results.zarr", "cut/inference").alpha_fisher_p.values == before
    grown = write_config(folder, _with(RUN, "simulate", sims={"start": 0, "stop": 104}))
    assert cli.main(["simulate", str(grown), "--quiet"]) == 0
    assert cli.main(["measure", str(grown), "--quiet"]) == 0
    assert not inference.exists(), "the inference of 96 sims is not served for 104"


def test_a_refused_simulate_leaves_the_store_untouched(tmp_path, capsys):
    config = write_config(tmp_path)
    assert cli.main(["simulate", str(config), "--quiet"]) == 0
    before = {name: arr[...] for name, arr in zarr.open_group(tmp_path / "maps.zarr").arrays()}
    other = _with(RUN, "simulate", sims={"start": 0, "stop": 104},
                  observed={"kind": "planted", "root_seed": 5, "params": {"strength": 1.0}})
    assert cli.main(["simulate", str(write_config(tmp_path, other, "other.yaml")), "--quiet"]) == 2
    assert "another observed map" in capsys.readouterr().err
    after = {name: arr[...] for name, arr in zarr.open_group(tmp_path / "maps.zarr").arrays()}
    assert all(np.array_equal(before[k], after[k]) for k in before) and sorted(before) == sorted(after)


def test_a_lost_observed_chunk_is_an_error_for_measure(tmp_path, capsys):
    config = write_config(tmp_path)
    assert cli.main(["simulate", str(config), "--quiet"]) == 0
    for chunk in (tmp_path / "maps.zarr" / "observed" / "c").rglob("*"):
        if chunk.is_file():
            chunk.unlink()
    assert cli.main(["measure", str(config), "--quiet"]) == 2
    assert "its observed map does not match its recorded hash" in capsys.readouterr().err


def test_lost_or_truncated_chunk_files_are_refused_by_readers_and_rewritten_by_a_rerun(tmp_path, reference, capsys):
    """Chunk files marked complete but deleted or truncated (a cleanup, or a copy taken while
    the store was written) are named by the readers (measure of the maps, infer of the
    results), and a rerun of the writer writes them again: the stores then equal the reference."""
    config = write_config(tmp_path)
    maps, results = tmp_path / "maps.zarr", tmp_path / "results.zarr"
    assert cli.main(["simulate", str(config), "--quiet"]) == 0
    (maps / "maps" / "c" / "3" / "0" / "0").unlink()  # sims 24-31
    assert cli.main(["measure", str(config), "--quiet"]) == 2
    assert (f"error: store {maps}: the files of 8 sims (ids [24, 25, 26, 27, 28, 29, 30, 31]; arrays maps) are "
            "missing or truncated; rerun the command that built the store") in capsys.readouterr().err
    assert cli.main(["simulate", str(config), "--quiet"]) == 0
    assert "writing them again" in capsys.readouterr().err
    assert cli.main(["measure", str(config), "--quiet"]) == 0
    (results / "cut" / "sims" / "D" / "c" / "1").unlink()  # sims 8-15
    alpha = results / "cut" / "sims" / "alpha" / "c" / "5" / "0"
    alpha.write_bytes(alpha.read_bytes()[:40])  # sims 40-47
    assert cli.main(["infer", str(config), "--quiet"]) == 2
    assert ("the files of 16 sims (ids [8, 9, 10, 11, 12, 13, 14, 15, 40, 41], …; arrays D, alpha) are missing or "
            "truncated; rerun `ensemble measure`") in capsys.readouterr().err
    assert cli.main(["measure", str(config)]) == 0
    assert "measure cut: 16/16 sims" in capsys.readouterr().err
    assert_complete_and_equal(tmp_path, reference)
    assert cli.main(["infer", str(config), "--quiet"]) == 0


@pytest.mark.parametrize("array", ["complete", "D"])
def test_a_lost_array_metadata_file_is_named(tmp_path, capsys, array):
    config = write_config(tmp_path, _with(RUN, "simulate", sims={"start": 0, "stop": 16}))
    assert cli.main(["simulate", str(config), "--quiet"]) == 0 and cli.main(["measure", str(config), "--quiet"]) == 0
    (tmp_path / "results.zarr" / "cut" / "sims" / array / "zarr.json").unlink()
    for command in ("measure", "infer"):
        assert cli.main([command, str(config), "--quiet"]) == 2
        assert capsys.readouterr().err.splitlines() == [
            f"ensemble {command}: error: store {tmp_path / 'results.zarr' / 'cut' / 'sims'}: the metadata of the "
            f"arrays ['{array}'] is missing ({tmp_path / 'results.zarr' / 'cut' / 'sims' / array}/zarr.json): the "
            "store is damaged; delete it (or this group) and rerun the command that made it"]


def test_measure_sims_select_from_a_store(tmp_path, reference):
    config = write_config(tmp_path, _with(RUN, "measure", sims={"start": 10, "stop": 30}))
    (tmp_path / "maps.zarr").symlink_to(reference[0] / "maps.zarr")
    assert cli.main(["measure", str(config), "--quiet"]) == 0
    sims = store.open_dataset(tmp_path / "results.zarr", "cut/sims")
    assert sims.sim.values.tolist() == list(range(10, 30))
    np.testing.assert_array_equal(sims.alpha.values, reference[2]["sims/alpha"][10:30])


def test_a_group_grown_with_another_range_of_sims_is_measured_and_inferred(tmp_path, reference):
    """Measuring sims 10-29 into a group that holds 0-19 fills the chunk shared by both (it
    holds sims of the first range too, which the run draws from the store); each range is then
    inferred alone, with results equal to the reference."""
    (tmp_path / "maps.zarr").symlink_to(reference[0] / "maps.zarr")
    for lo, hi in ((0, 20), (10, 30), (0, 20)):
        config = write_config(tmp_path, _with(RUN, "measure", sims={"start": lo, "stop": hi}), f"{lo}-{hi}.yaml")
        assert cli.main(["measure", str(config), "--quiet"]) == 0
        assert cli.main(["infer", str(config), "--quiet"]) == 0
        assert int(store.open_dataset(tmp_path / "results.zarr", "cut/inference").nsim) == 20
    sims = store.open_dataset(tmp_path / "results.zarr", "cut/sims")
    assert sims.sim.values.tolist() == list(range(30))
    np.testing.assert_array_equal(sims.alpha.values, reference[2]["sims/alpha"][:30])


def test_chunk_size_must_be_positive(tmp_path):
    for bad in ("0", "-3"):
        with pytest.raises(SystemExit):
            cli.main(["simulate", str(write_config(tmp_path)), "--chunk-size", bad])


def test_report_does_not_serve_an_inference_made_with_other_options(tmp_path):
    config = write_config(tmp_path)
    for step in ("simulate", "measure"):
        assert cli.main([step, str(config), "--quiet"]) == 0
    assert cli.main(["infer", str(config), "--quiet", "--estimator", "exact"]) == 0
    assert cli.main(["report", str(config), "--quiet"]) == 0  # the config asks for add-one
    held = store.open_dataset(tmp_path / "results.zarr", "cut/inference")
    assert str(held.pvalue_estimator.values) == "add-one"


def test_report_of_a_result_store_serves_its_inference_as_made(tmp_path):
    """Given the result store alone (no config), report keeps the inference made with the
    options given to infer; options on its own command line replace them."""
    config = write_config(tmp_path, _with(RUN, "simulate", sims={"start": 0, "stop": 24}))
    for step in ("simulate", "measure"):
        assert cli.main([step, str(config), "--quiet"]) == 0
    results = tmp_path / "results.zarr"
    assert cli.main(["infer", str(results), "--quiet", "--nu-range", "0", "0", "--estimator", "exact"]) == 0
    made = store.open_dataset(results, "cut/inference").alpha_fisher_p.values
    assert cli.main(["report", str(results), "--out", str(tmp_path / "report"), "--quiet"]) == 0
    held = store.open_dataset(results, "cut/inference")
    assert held.alpha_fisher_p.values == made and held.attrs["infer_nu_range"] == [0, 0]
    assert str(held.pvalue_estimator.values) == "exact"
    assert cli.main(["report", str(results), "--out", str(tmp_path / "report"), "--quiet", "--nu-range", "-1", "1"]) == 0
    assert store.open_dataset(results, "cut/inference").attrs["infer_nu_range"] == [-1, 1]
    part = write_config(tmp_path, _with(RUN, "measure", sims={"start": 0, "stop": 12}), "part.yaml")
    assert cli.main(["infer", str(part), "--quiet"]) == 0  # 12 of the 24 sims
    assert cli.main(["report", str(results), "--out", str(tmp_path / "report"), "--quiet"]) == 0
    assert int(store.open_dataset(results, "cut/inference").nsim) == 12


def test_report_of_a_result_store_draws_alpha_at_its_threshold_nearest_zero(tmp_path):
    data = _with(_with(RUN, "simulate", sims={"start": 0, "stop": 16}), "measure",
                 thresholds={"start": 0.5, "stop": 2.0, "num": 4})
    config = write_config(tmp_path, data)
    for step in ("simulate", "measure"):
        assert cli.main([step, str(config), "--quiet"]) == 0
    assert cli.main(["report", str(tmp_path / "results.zarr"), "--out", str(tmp_path / "report"), "--quiet"]) == 0
    assert (tmp_path / "report" / "alpha_distribution.png").exists()
