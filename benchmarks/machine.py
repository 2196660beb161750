"""The one line every benchmark prints first: the machine and the software it ran on."""

from __future__ import annotations

import os
import platform


def describe() -> str:
    """CPU count and model, load average, Python and the numeric libraries' versions."""
    import ducc0
    import numba
    import numpy as np

    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"machine: cpus {os.cpu_count()} ({model}); load average {os.getloadavg()[0]:.2f} (timings assume "
            f"an idle machine); python {platform.python_version()}, numpy {np.__version__}, "
            f"numba {numba.__version__}, ducc0 {ducc0.__version__}")
