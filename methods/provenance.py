"""Provenance helpers shared by datasets, checkpoints, run records, diagnostics and benchmarks: file digests, package
versions, the commit, the machine, the CPU model and the load average; where the harness keeps its files
(`dexbench_home`); and `write_record`, the one way a CLI writes a JSON record with its command line and provenance.

One rule for "dirty" (`git_commit`): any change `git status --porcelain` lists, untracked files included (an
untracked module can change what runs); ignored files (outputs, caches) do not count. One machine dict
(`machine`) for every record, benchmarks included."""
from __future__ import annotations

import hashlib
import importlib.metadata as md
import os
import json
import platform
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Iterable, Sequence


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


REPO = Path(__file__).resolve().parents[1]
RECORD_PACKAGES = ("torch", "numpy", "diffusers", "mujoco", "gymnasium", "gymnasium-robotics", "minari", "dexbench")


def dexbench_home() -> Path:
    """Where checkpoints, run records, stores and caches go: ``$DEXBENCH_HOME``, else ``~/.cache/dexbench``."""
    env = os.environ.get("DEXBENCH_HOME")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "dexbench"


def git_commit() -> dict:
    """``{"commit": HEAD, "dirty": bool}`` of the repository ("unknown" outside a git checkout); dirty when
    ``git status --porcelain`` lists anything, untracked files included."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return {"commit": "unknown", "dirty": None}
        st = subprocess.run(["git", "status", "--porcelain"], cwd=REPO, capture_output=True, text=True, timeout=10)
        return {"commit": head.stdout.strip(), "dirty": bool(st.stdout.strip()) if st.returncode == 0 else None}
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "dirty": None}


def machine(device: str = "cpu") -> dict:
    """The machine a record was made on: platform, cores, torch threads, device, the device's (or CPU's) name and
    the host name."""
    import torch

    device = str(device)
    name = cpu_name()
    if device.startswith("cuda") and torch.cuda.is_available():
        name = torch.cuda.get_device_name(0)
    return {"platform": platform.platform(), "nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "device": device, "device_name": name, "hostname": platform.node()}


def versions() -> dict:
    """The versions a result record carries."""
    return package_versions(RECORD_PACKAGES)


def provenance(device: str = "cpu") -> dict:
    """``{"git", "machine", "versions"}``: what every record carries about where it came from."""
    return {"git": git_commit(), "machine": machine(device), "versions": versions()}


def command_line(module: str, argv: Sequence[str] | None = None) -> str:
    """``python -m MODULE ARGS`` (``argv`` default: this process's arguments), shell-quoted so it can be re-run."""
    args = sys.argv[1:] if argv is None else argv
    return " ".join(["python", "-m", module, *map(shlex.quote, map(str, args))])


def write_record(record: dict, out: str | os.PathLike | None, *, module: str, argv: Sequence[str] | None = None,
                 device: str = "cpu", to_stdout: bool = True, allow_nan: bool = True) -> Path | None:
    """Write ``record`` as JSON with its command line and provenance: to ``out`` (parents made, written to a
    temporary file first so a reader never sees half a record), else to stdout (unless ``to_stdout`` is False).

    Added in front: ``command_line`` (``command_line(module, argv)``), ``git``, ``machine``, ``versions``; a key the
    record already has is kept as it is. Returns the path written, or None."""
    full = {"command_line": command_line(module, argv), **provenance(device), **record}
    text = json.dumps(full, indent=1, default=str, allow_nan=allow_nan) + "\n"
    if out is None:
        if to_stdout:
            sys.stdout.write(text)
        return None
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path
