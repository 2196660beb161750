"""Provenance attributes recorded with every store and result."""

from __future__ import annotations

import hashlib
import json
import shlex
import sys
from datetime import datetime, timezone
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version


@lru_cache(maxsize=1)
def software_version() -> str:
    """Installed version of ``ensemble`` (``"unknown"`` when run from a source tree)."""
    try:
        return version("ensemble")
    except PackageNotFoundError:
        return "unknown"


def config_hash(config: dict) -> str:
    """Stable short hash of a JSON-serialisable configuration."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def provenance_attrs(config: dict | None = None) -> dict:
    """Software version, command line, creation time (UTC) and, if given, the config hash."""
    attrs = {
        "software": f"ensemble {software_version()}",
        "command": shlex.join(sys.argv),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if config is not None:
        attrs["config_hash"] = config_hash(config)
    return attrs
