"""A single-node SLURM on 127.0.0.1 for the tests: munged, slurmctld and slurmd started in the
foreground from files under one folder, stopped by their PIDs."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

PROGRAMS = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "scancel", "sinfo")

CONF = """\
ClusterName=ensembletest
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={root}/munge/munge.socket
StateSaveLocation={root}/state
SlurmdSpoolDir={root}/spool
SlurmctldPidFile={root}/slurmctld.pid
SlurmdPidFile={root}/slurmd.pid
SlurmctldLogFile={root}/slurmctld.log
SlurmdLogFile={root}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
MpiDefault=none
CommunicationParameters=NoInAddrAny,NoCtldInAddrAny
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
ReturnToService=2
SchedulerType=sched/builtin
InactiveLimit=0
KillWait=2
MinJobAge=5
SlurmdTimeout=30
NodeName={host} NodeAddr=127.0.0.1 CPUs=2 RealMemory={memory_mb} State=UNKNOWN
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP
"""


def missing() -> list[str]:
    """The SLURM and munge programs not on PATH."""
    return [name for name in PROGRAMS if shutil.which(name) is None]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Slurm:
    """munged + slurmctld + slurmd of one node (this host, 2 CPUs, ``memory_mb``) under ``root``;
    ``env`` is what a client (sbatch, squeue, dask-jobqueue) needs. Start with :meth:`start`;
    :meth:`stop` ends the three daemons by PID."""

    def __init__(self, root: Path, memory_mb: int = 8000):
        self.root, self.host = Path(root), socket.gethostname().split(".")[0]
        self.conf = self.root / "slurm.conf"
        self.env = {"SLURM_CONF": str(self.conf)}
        self.memory_mb, self.procs = memory_mb, []

    def _logs(self) -> str:
        """The end of every daemon's log and output."""
        files = sorted(self.root.glob("*.log")) + sorted(self.root.glob("*.out"))
        return "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in files)

    def start(self, timeout: float = 30.0) -> None:
        """Start the daemons and wait until the node is idle; RuntimeError with their logs if not."""
        munge = self.root / "munge"
        for d in (munge, self.root / "state", self.root / "spool"):
            d.mkdir(parents=True, exist_ok=True, mode=0o700)
        key = munge / "munge.key"
        key.write_bytes(os.urandom(1024))
        key.chmod(0o400)
        self.conf.write_text(CONF.format(host=self.host, root=self.root, ctld_port=_free_port(),
                                         slurmd_port=_free_port(), memory_mb=self.memory_mb))
        env = {**os.environ, **self.env}
        self._spawn(["munged", "-F", "--force", f"--socket={munge}/munge.socket", f"--key-file={key}",
                     f"--log-file={self.root}/munged.log", f"--pid-file={munge}/munged.pid",
                     f"--seed-file={munge}/munged.seed"], env)
        self._wait(lambda: (munge / "munge.socket").exists(), timeout, "munged did not open its socket")
        self._spawn(["slurmctld", "-D", "-i", "-f", str(self.conf)], env)
        self._spawn(["slurmd", "-D", "-f", str(self.conf), "-N", self.host], env)
        self._wait(lambda: self.run("sinfo", "-h", "-o", "%t").strip() == "idle", timeout, "the node is not idle")

    def _spawn(self, argv: list[str], env: dict) -> None:
        out = open(self.root / f"{argv[0]}.out", "wb")
        self.procs.append(subprocess.Popen(argv, env=env, stdout=out, stderr=subprocess.STDOUT,
                                           start_new_session=True))
        out.close()

    def _wait(self, ready, timeout: float, what: str) -> None:
        deadline = time.time() + timeout
        while time.time() < deadline:
            dead = [p.args[0] for p in self.procs if p.poll() is not None]
            if dead:
                raise RuntimeError(f"{', '.join(dead)} exited at start:\n{self._logs()}")
            if ready():
                return
            time.sleep(0.2)
        raise RuntimeError(f"{what} after {timeout:.0f} s:\n{self._logs()}")

    def run(self, *argv: str) -> str:
        """A SLURM client command's output ('' if it fails)."""
        done = subprocess.run(argv, env={**os.environ, **self.env}, capture_output=True, text=True)
        return done.stdout if done.returncode == 0 else ""

    def jobs(self) -> list[str]:
        """Ids of the running jobs."""
        return self.run("squeue", "-h", "-t", "R", "-o", "%i").split()

    def stop(self) -> None:
        """End the daemons started here, by PID (slurmd first), and wait for them."""
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.procs = []
