"""Provenance helpers shared by datasets, checkpoints, run records and benchmarks: file digests, package versions,
the CPU model and the load average."""
from __future__ import annotations

import hashlib
import importlib.metadata as md
import os
import platform
from pathlib import Path
from typing import Iterable


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 hex digest of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def package_versions(packages: Iterable[str], *, missing_as_none: bool = False) -> dict[str, str | None]:
    """``{"python": ..., pkg: version}``; a package that is not installed is left out (or None)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for pkg in packages:
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            if missing_as_none:
                out[pkg] = None
    return out


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (Linux), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load1() -> float | None:
    """The 1-minute load average (None where the OS has none): benchmarks record it before and after."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return None
