"""Interrupting a writer process the hard way, for the resume tests."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import zarr


def wait_for_complete(proc, table, complete_at_least: int, timeout: float = 60.0) -> None:
    """Return once the ``complete`` flags of the table at ``table`` mark ``complete_at_least``
    sims, ``proc`` has exited, or ``timeout`` s have passed."""
    flags, deadline = table / "complete", time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if (flags / "zarr.json").exists() and zarr.open_array(flags, mode="r")[:].sum() >= complete_at_least:
            return
        time.sleep(0.01)


def run_and_kill(script: str, store, complete_at_least: int, timeout: float = 60.0) -> None:
    """Run ``script`` in a fresh Python and SIGKILL it once ``store``'s ``complete`` array marks
    ``complete_at_least`` sims (or after ``timeout`` s); an error if it exits by itself first."""
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(script)])
    wait_for_complete(proc, store, complete_at_least, timeout)
    if proc.poll() is not None:
        raise AssertionError(f"the writer exited by itself (code {proc.returncode}) before it could be killed")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
