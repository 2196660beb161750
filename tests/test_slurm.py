"""``scheduler: jobqueue`` on a single-node SLURM (tests/slurm.py, everything on 127.0.0.1):
measure and ingest equal to threads with a clean output, a job cancelled mid-run, adaptive
scaling, and the memory check before any job is submitted."""

import ipaddress
import os
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest
import yaml
import zarr

from ensemble import lookalike, store

from . import slurm

pytest.importorskip("dask_jobqueue", reason="scheduler: jobqueue needs dask-jobqueue (pip install '.[cluster]')")

RUN = {
    "generator": {"kind": "gaussian-si", "nside": 64, "fwhm_arcmin": 60.0, "root_seed": 7},
    "measure": {"source": "stream", "sims": {"start": 0, "stop": 256}, "results": "results.zarr",
                "thresholds": {"num": 9}, "mask": {"kind": "galactic-cut", "latitude_deg": 20.0},
                "directions_nside": 2, "chunk_size": 8},
}


def jobqueue(tmp_path, jobs=2, **extra) -> dict:
    """Two 1-core jobs whose scheduler and workers listen on the loopback interface only."""
    options = {"cores": 1, "processes": 1, "memory": "2GB", "walltime": "00:10:00", "python": sys.executable,
               "interface": "lo", "scheduler_options": {"dashboard_address": None},
               "log_directory": str(tmp_path / "jobs"), "local_directory": str(tmp_path / "workers")}
    return {"scheduler": "jobqueue", "jobqueue": {"cluster": "SLURMCluster", "jobs": jobs, "options": options,
                                                  **extra}}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """The SLURM daemons, started once for the module; SLURM_CONF set for its clients."""
    if slurm.missing():
        pytest.skip(f"no single-node SLURM: {', '.join(slurm.missing())} not installed (apt-get install slurmd "
                    "slurmctld slurm-client munge)")
    node = slurm.Slurm(tmp_path_factory.mktemp("slurm"))
    try:
        node.start()
    except RuntimeError as exc:
        node.stop()
        pytest.skip(f"the SLURM daemons cannot start here: {exc}")
    before = os.environ.get("SLURM_CONF")
    os.environ.update(node.env)
    yield node
    node.stop()
    if before is None:
        del os.environ["SLURM_CONF"]
    else:
        os.environ["SLURM_CONF"] = before


def start(folder, command: str, data: dict, *extra: str, env: dict | None = None) -> subprocess.Popen:
    """``ensemble command`` on the config ``data``, run in ``folder`` (relative stores land there),
    with ``env`` added to the environment."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "run.yaml").write_text(yaml.safe_dump(data))
    return subprocess.Popen([sys.executable, "-m", "ensemble.cli", command, "run.yaml", *extra], cwd=folder,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, **(env or {})})


def finish(proc: subprocess.Popen, code: int = 0) -> str:
    out = proc.communicate(timeout=120)[0]
    assert proc.returncode == code, out
    return out


def clean(out: str) -> None:
    assert "Traceback" not in out and "ERROR" not in out and "Error" not in out, out


def same_arrays(a, b) -> None:
    a, b = zarr.open_group(a, mode="r"), zarr.open_group(b, mode="r")
    assert sorted(a.array_keys()) == sorted(b.array_keys())
    for name in a.array_keys():
        np.testing.assert_array_equal(a[name][...], b[name][...], err_msg=name)


def same_results(a, b) -> None:
    x, y = (store.open_dataset(p, "default/sims") for p in (a, b))
    np.testing.assert_array_equal(x.sim.values, y.sim.values)
    for name in ("alpha", "D", "f"):
        np.testing.assert_array_equal(x[name].values, y[name].values, err_msg=name)


def listening(cluster: slurm.Slurm, client: subprocess.Popen) -> set[str]:
    """The addresses on which the run's scheduler, the daemons and the jobs' workers listen."""
    procs = [psutil.Process(client.pid)] + [psutil.Process(p.pid) for p in cluster.procs]
    procs += [c for p in procs for c in p.children(recursive=True)]
    found = set()
    for p in procs:
        try:
            found |= {c.laddr.ip for c in p.net_connections("tcp") if c.status == psutil.CONN_LISTEN}
        except psutil.NoSuchProcess:
            pass
    return found


@pytest.fixture(scope="module")
def threads(tmp_path_factory):
    """The measurement of RUN on threads, the reference."""
    folder = tmp_path_factory.mktemp("threads")
    finish(start(folder, "measure", RUN, "--quiet"))
    return folder / "results.zarr"


def test_measure_and_ingest_on_slurm_equal_threads_on_loopback(tmp_path, cluster, threads):
    proc = start(tmp_path / "measure", "measure", {**RUN, "compute": jobqueue(tmp_path)})
    addresses, deadline = set(), time.time() + 60
    while proc.poll() is None and time.time() < deadline:
        addresses |= listening(cluster, proc)
        time.sleep(0.2)
    out = finish(proc)
    clean(out)
    assert "measure default: 256/256 sims (100%)" in out and "measured 32 chunks" in out
    assert addresses and all(ipaddress.ip_address(a).is_loopback for a in addresses), addresses
    same_results(tmp_path / "measure" / "results.zarr", threads)
    assert not cluster.run("squeue", "-h").strip(), "the jobs ended with the run"

    data = tmp_path / "lookalikes"
    lookalike.write_lookalikes(data, nside=64, nsims=6, pipelines=("smica",), splits=False)
    run = {"source": {"name": "smica", "data_dir": str(data)},
           "ingest": {"preparation": {"nside_out": 32}, "stores": {"cmb+noise": "maps.zarr", "noise": "noise.zarr"}},
           "measure": {"results": "unused.zarr"}}
    out = finish(start(tmp_path / "ingest", "ingest", {**run, "compute": jobqueue(tmp_path)}))
    clean(out)
    assert "map store maps.zarr (cmb+noise): 6 sims, prepared 6 now" in out
    finish(start(tmp_path / "ingest-threads", "ingest", run, "--quiet"))
    for name in ("maps.zarr", "noise.zarr"):
        same_arrays(tmp_path / "ingest" / name, tmp_path / "ingest-threads" / name)


@pytest.mark.parametrize("adapt", [False, True], ids=["fixed", "adaptive"])
def test_a_job_cancelled_mid_run(tmp_path, cluster, threads, adapt):
    """scancel of one of the two jobs once 32 sims are measured: the run completes on the other
    job (an adaptive cluster, which starts with one job, has grown to two by then), or a rerun
    completes the store; either way the results equal threads'. The adaptive target of 10 ms of
    work per worker keeps two jobs wanted until the last chunks, however fast the kernels are (at
    the default 5 s, 64 chunks of 50 ms want one job once their durations are known)."""
    compute = jobqueue(tmp_path, adapt=True) if adapt else jobqueue(tmp_path)
    run = {**RUN, "measure": {**RUN["measure"], "chunk_size": 4}, "compute": compute}
    env = {"DASK_DISTRIBUTED__ADAPTIVE__TARGET_DURATION": "10ms"} if adapt else {}
    proc = start(tmp_path, "measure", run, env=env)
    flags = tmp_path / "results.zarr" / "default" / "sims" / "complete"
    deadline = time.time() + 90
    while time.time() < deadline and proc.poll() is None:
        if len(cluster.jobs()) == 2 and (flags / "zarr.json").exists() and zarr.open_array(flags, mode="r")[:].sum() >= 32:
            break
        time.sleep(0.1)
    assert proc.poll() is None, "the run ended before two jobs ran at once and 32 sims were measured"
    cluster.run("scancel", cluster.jobs()[0])
    out = finish(proc, proc.wait(120))
    if proc.returncode != 0:
        finish(start(tmp_path, "measure", run, "--quiet"))
    else:
        assert "Traceback" not in out and "measure default: 256/256 sims (100%)" in out, out
    same_results(tmp_path / "results.zarr", threads)
    assert not cluster.run("squeue", "-h").strip(), "the jobs ended with the run"


def test_memory_is_checked_before_any_job_is_submitted(tmp_path):
    """A worker process of 400 MB cannot hold itself and one task (chunks of 32 Nside-128 maps,
    drawn and measured in batches of MAX_MAPS): the run fails at once with the numbers, and no
    job is submitted (SLURM is not even needed)."""
    run = {**RUN, "generator": {**RUN["generator"], "nside": 128},
           "measure": {**RUN["measure"], "chunk_size": 32}, "compute": jobqueue(tmp_path)}
    run["compute"]["jobqueue"]["options"]["memory"] = "400MB"
    env = {**os.environ, "SLURM_CONF": str(tmp_path / "no-such.conf")}
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(run))
    done = subprocess.run([sys.executable, "-m", "ensemble.cli", "measure", "run.yaml"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        "ensemble measure: error: measure results.zarr: a worker process needs about 0.37 GB (0.30 GB itself and "
        "1 task(s) at once of 0.07 GB) but is paused at 0.32 GB (80% of the 0.40 GB the cluster's memory option "
        "gives it); raise memory, or lower the chunk size or the cores per process"]
