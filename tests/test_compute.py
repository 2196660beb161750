"""Schedulers, run configurations and the simulate / measure commands."""

import platform
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from ensemble import cli, compute, config, runs, store
from ensemble.ensembles import MapStore


RUN = {
    "generator": {"kind": "planted", "nside": 16, "fwhm_arcmin": 60.0, "root_seed": 3, "params": {"strength": 0.5}},
    "simulate": {"store": "maps.zarr", "sims": {"start": 0, "stop": 24}, "chunk_size": 8,
                 "observed": {"root_seed": 99, "sim": 4}},
    "measure": {"results": "results.zarr", "thresholds": {"start": -1.5, "stop": 1.5, "num": 7},
                "mask": {"kind": "galactic-cut", "latitude_deg": 20.0}, "directions_nside": 2},
}


def write(tmp_path, data, name="run.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("data, field", [
    ({"generator": {"nside": 48}}, "generator"),
    ({"generator": {"kind": "no-such"}}, "generator"),
    ({"generator": {"nside": 32, "lmax": 2000}}, "generator"),
    ({"generator": {"nside": 32, "lmax": 100000}}, "generator"),
    ({"simulate": {"store": "x.zarr", "sims": {"start": 5, "stop": 5}}}, "simulate.sims"),
    ({"compute": {"scheduler": "gpu"}}, "compute"),
    ({"measure": {"results": "r.zarr", "thresholds": {"num": 0}}}, "measure.thresholds.num"),
    ({"measure": {"results": "r.zarr", "thresholds": {"num": 1}}}, "measure.thresholds"),
    ({"measure": {"results": "r.zarr", "mask": {"kind": "galactic-cut", "latitude_deg": -10}}},
     "measure.mask.latitude_deg"),
    ({"measure": {"results": "r.zarr", "mask": {"kind": "fits"}}}, "measure.mask"),
    ({"generator": {"nside": 16, "beam": 5}}, "generator.beam"),
    (["not", "a", "mapping"], r"\(top\)"),
])
def test_invalid_configs_name_the_field(tmp_path, data, field):
    with pytest.raises(ValueError, match=rf"config .*run.yaml: invalid\n  {field}|config .*run.yaml: expected"):
        config.load_config(write(tmp_path, data))


def test_threads_and_jobqueue_without_the_package(monkeypatch):
    with compute.scheduler("threads", num_threads=3) as executor:
        assert executor.client is None and executor.workers == 3
        assert sorted(executor.map(lambda x, y: x * y, [1, 2, 3], 10, label="test")) == [10, 20, 30]
    monkeypatch.setitem(sys.modules, "dask_jobqueue", None)  # as if it were not installed
    cfg = config.ComputeConfig(scheduler="jobqueue", jobqueue={"cluster": "SLURMCluster"})
    with pytest.raises(RuntimeError, match="dask-jobqueue"):
        with compute.scheduler(**cfg.settings()):
            pass


def test_cli_simulate_measure_and_address(tmp_path, monkeypatch):
    from distributed import LocalCluster

    monkeypatch.chdir(tmp_path)
    path = write(tmp_path, RUN)
    assert cli.main(["simulate", str(path), "--quiet"]) == 0
    cfg = config.load_config(path)
    ds = store.open_dataset("maps.zarr")
    gen = runs.generator(cfg.generator)
    np.testing.assert_array_equal(ds.maps.sel(sim=17).values, gen.draw(17).astype(np.float32))
    assert ds.attrs["anisotropy_strength"] == 0.5 and ds.observed.attrs["root_seed"] == 99
    with LocalCluster(processes=True, n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster:
        assert cli.main(["measure", str(path), "--quiet", "--scheduler", cluster.scheduler_address,
                         "--chunk-size", "5"]) == 0
    got = store.open_dataset("results.zarr", "default/sims")
    assert got.alpha.data.chunksize[0] == 5 and got.attrs["mask"] == "|b|>20"
    # streamed on threads into another group gives the same numbers
    streamed = {**RUN, "measure": {**RUN["measure"], "source": "stream", "group": "streamed"}}
    assert cli.main(["measure", str(write(tmp_path, streamed, "stream.yaml")), "--quiet"]) == 0
    again = store.open_dataset("results.zarr", "streamed/sims")
    for name in ("alpha", "D", "f"):
        np.testing.assert_array_equal(got[name].values, again[name].values)
    np.testing.assert_array_equal(store.open_dataset("results.zarr", "default/observed").D.values,
                                  store.open_dataset("results.zarr", "streamed/observed").D.values)


def test_cli_reports_mismatch(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["simulate", str(write(tmp_path, RUN)), "--quiet"]) == 0
    other = {**RUN, "generator": {**RUN["generator"], "fwhm_arcmin": 30.0}}
    assert cli.main(["simulate", str(write(tmp_path, other, "other.yaml")), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "map store maps.zarr: model_cl_sha256 (the spectrum of the maps" in err
    assert "in the store but the run asks for" in err
    with pytest.raises(FileNotFoundError, match="no-such.zarr"):
        MapStore(tmp_path / "no-such.zarr")


def test_workers_killed_by_a_task_are_one_line_saying_what_to_do():
    """distributed's KilledWorker (the workers running a task died, e.g. out of memory) becomes
    one line naming the step and the task."""
    from ensemble.compute import Executor

    class KilledWorker(Exception):
        pass

    def task(item):
        raise KilledWorker("_measure_chunk-c47c", "tcp://127.0.0.1:1", 3)

    with pytest.raises(RuntimeError, match=r"^measure g: the workers that ran a task died \(_measure_chunk-c47c\); "
                                           r"too little memory per worker\?"):
        list(Executor(progress=False).map(task, [1], label="measure g"))


def test_a_scheduler_without_workers_is_one_line_not_a_wait(monkeypatch):
    from distributed import LocalCluster

    monkeypatch.setattr(compute, "WORKER_WAIT", 1.0)
    with LocalCluster(n_workers=0, dashboard_address=None, protocol="tcp", host="127.0.0.1") as cluster:
        with compute.scheduler(cluster.scheduler_address, progress=False) as executor:
            with pytest.raises(RuntimeError, match=rf"^scheduler {cluster.scheduler_address}: no worker connected in "
                                                   r"1 s; start workers \(`dask worker tcp://"):
                list(executor.map(abs, [1], label="t"))


@pytest.mark.parametrize("how", ["leave", "pause"])
def test_a_step_whose_workers_all_leave_or_pause_stops_saying_so(monkeypatch, how):
    """Workers the user started that die (here: leave) or are paused mid-step: the step stops
    after WORKER_WAIT s with one line, instead of waiting for ever."""
    from distributed import LocalCluster
    from distributed.core import Status

    monkeypatch.setattr(compute, "WORKER_WAIT", 1.0)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None, protocol="tcp",
                      host="127.0.0.1", memory_limit=0) as cluster:  # (no memory monitor to unpause it)
        with compute.scheduler(cluster.scheduler_address, progress=False) as executor:
            results = executor.map(time.sleep, [0.2] * 40, label="measure g")
            next(results)
            if how == "leave":
                cluster.scale(0)
            else:
                worker = next(iter(cluster.workers.values()))
                worker.loop.add_callback(setattr, worker, "status", Status.paused)
            start = time.monotonic()
            with pytest.raises(RuntimeError, match=rf"^measure g: scheduler {cluster.scheduler_address} has had no "
                                                   r"running worker for 1 s \(its workers died, left or are paused\); "
                                                   r"start workers \(`dask worker tcp://.*`\); \d+ of 40 sims done; "
                                                   "rerun to resume$"):
                list(results)
            assert time.monotonic() - start < 10


HEAP = """
import ctypes, sys
from ensemble import cli
class Info(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = Info
if sys.argv[1] == "tuned":
    cli._reuse_freed_memory()
for _ in range(2):
    block = bytearray(40 << 20)  # a chunk file of 16 Nside-128 sims, as zarr reads it
    print(libc.mallinfo2().hblkhd >= 40 << 20, end=" ")
    del block
print(libc.mallinfo2().arena >= 40 << 20)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's allocator")
def test_the_program_reads_large_chunks_into_reused_memory():
    """Run as the program, a 40 MB block comes from the heap and stays there once freed (the
    next one reuses its pages); by default glibc maps every such block afresh."""
    def run(mode):
        return subprocess.run([sys.executable, "-c", HEAP, mode], capture_output=True, text=True, check=True).stdout.split()

    assert run("default") == ["True", "True", "False"]
    assert run("tuned") == ["False", "False", "True"]


def test_the_heap_setting_is_skipped_off_linux(monkeypatch):
    """Off Linux the program loads no C library for it (Windows has no ``CDLL(None)``)."""
    def no_library(name):
        raise TypeError("no process-wide symbol table here")

    monkeypatch.setattr(cli.sys, "platform", "win32")
    monkeypatch.setattr(cli.ctypes, "CDLL", no_library)
    cli._reuse_freed_memory()
