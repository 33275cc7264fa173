"""Where a sweep's jobs run on GPUs: checked and decided before anything is scheduled.

Rules (`docs/cluster.md`):
* ``--device cuda`` needs CUDA where the jobs run. The local executor checks this process sees a CUDA device (and
  says whether torch is a CPU-only build or no GPU is visible). The Ray executor checks the cluster's GPUs instead.
* Local executor on CUDA: one job per GPU by default (``--workers`` defaults to the GPU count, not the CPU count),
  and each worker process is pinned to its own GPU (``CUDA_VISIBLE_DEVICES``), so N workers are N CUDA contexts on
  N devices, not N contexts on GPU 0.
* Ray on CUDA: every job asks for GPUs (``--gpus-per-job``, default 1 on CUDA; 0 is refused, since a zero-GPU Ray
  task keeps the node's ``CUDA_VISIBLE_DEVICES`` and every such job would land on GPU 0 unaccounted). A request
  that no node can meet is refused at once, naming what the cluster has (Ray would leave the task pending
  forever).
* ``--gpus-per-job`` on the CPU is refused: the jobs would hold GPUs they never use.
"""
from __future__ import annotations

import os
from dataclasses import dataclass


class PlacementError(ValueError):
    """A device / worker / GPU request that cannot run as asked."""


@dataclass(frozen=True)
class Placement:
    device: str
    workers: int
    gpus_per_job: float
    gpu_ids: tuple[str, ...] = ()  # local executor on CUDA: CUDA_VISIBLE_DEVICES of its workers, in turn


def cuda_status() -> tuple[int, str]:
    """(visible CUDA devices, why none when 0)."""
    import torch

    if torch.version.cuda is None and getattr(torch.version, "hip", None) is None:
        return 0, (f"this torch ({torch.__version__}) is a CPU-only build; install the CUDA build of torch "
                   f"(README, 'GPUs')")
    n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if n == 0:
        vis = os.environ.get("CUDA_VISIBLE_DEVICES")
        return 0, ("torch has CUDA " + str(torch.version.cuda) + " but sees no GPU"
                   + (f" (CUDA_VISIBLE_DEVICES={vis!r})" if vis is not None else " (no driver or device)"))
    return n, ""


def resolve(device: str, executor: str, *, workers: int | None, gpus_per_job: float | None,
            cuda=cuda_status) -> Placement:
    """The placement of a sweep, or PlacementError saying what to change. `cuda` is `cuda_status` (a parameter
    so the rules are testable without a GPU)."""
    if device not in ("cpu", "cuda"):
        raise PlacementError(f"unknown device {device!r}; valid: cpu, cuda")
    if workers is not None and workers <= 0:
        raise PlacementError("--workers must be positive")
    gpus = gpus_per_job
    if gpus is not None and gpus < 0:
        raise PlacementError("--gpus-per-job must be >= 0")
    if device == "cpu":
        if gpus:
            raise PlacementError(f"--gpus-per-job {gpus:g} with --device cpu: the jobs would hold GPUs they never "
                                 f"use; add --device cuda")
        return Placement("cpu", workers or (os.cpu_count() or 1), 0.0)
    if executor == "ray":
        if gpus is None:
            gpus = 1.0
        if gpus == 0:
            raise PlacementError("--device cuda on Ray needs --gpus-per-job > 0 (a zero-GPU task keeps the "
                                 "node's CUDA_VISIBLE_DEVICES, so every job would run on GPU 0 unaccounted)")
        return Placement("cuda", workers or (os.cpu_count() or 1), float(gpus))
    n, why = cuda()
    if n == 0:
        raise PlacementError(f"--device cuda: {why}")
    if gpus:
        raise PlacementError("--gpus-per-job is for the Ray executor; the local executor runs one job per GPU")
    w = workers or n
    # the ids this process sees are 0..n-1; a worker's CUDA_VISIBLE_DEVICES needs the ids they stand for
    vis = [v.strip() for v in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if v.strip()]
    return Placement("cuda", w, 0.0, tuple(vis[:n]) if len(vis) >= n else tuple(str(i) for i in range(n)))


def check_ray_gpus(nodes: list[dict], gpus_per_job: float) -> None:
    """Refuse a per-job GPU request that no live node can meet (``ray.nodes()``: a task runs on one node)."""
    live = [n for n in nodes if n.get("Alive", True)]
    best = max((float((n.get("Resources") or {}).get("GPU", 0.0)) for n in live), default=0.0)
    if gpus_per_job > 0 and best < gpus_per_job:
        total = sum(float((n.get("Resources") or {}).get("GPU", 0.0)) for n in live)
        raise PlacementError(f"each job asks for {gpus_per_job:g} GPU(s) but the Ray cluster has {total:g} GPUs "
                             f"({best:g} on its best node, {len(live)} live nodes): no job could ever be scheduled; "
                             f"lower --gpus-per-job or add GPU nodes")


__all__ = ["Placement", "PlacementError", "check_ray_gpus", "cuda_status", "resolve"]
