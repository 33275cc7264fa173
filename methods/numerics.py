"""The numerics policy on CUDA: TF32 and deterministic algorithms as explicit, recorded choices.

Defaults (``Numerics()``): **no TF32** anywhere (matrix products and cuDNN convolutions in full fp32, so a CUDA run
agrees with the CPU to float tolerance; torch's own default lets cuDNN convolutions use TF32 while ``Linear`` stays
fp32), and **non-deterministic algorithms allowed** (cuDNN may pick non-deterministic backward kernels, so two CUDA
runs of the same seed agree only to tolerance). ``deterministic=True`` asks torch for deterministic algorithms
(an error names any operation that has none) and sets ``CUBLAS_WORKSPACE_CONFIG``, which makes a CUDA run
bit-identical to itself on the same device, driver and library versions. Nothing here changes CPU results.
Every record carries ``current()``.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass

import torch


@dataclass(frozen=True)
class Numerics:
    tf32: bool = False
    deterministic: bool = False

    def apply(self) -> None:
        torch.backends.cuda.matmul.allow_tf32 = self.tf32
        torch.backends.cudnn.allow_tf32 = self.tf32
        torch.backends.cudnn.benchmark = False  # autotuning picks kernels by timing: not reproducible
        torch.backends.cudnn.deterministic = self.deterministic
        if self.deterministic:
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(self.deterministic)

    def as_dict(self) -> dict:
        return asdict(self)


def current() -> dict:
    """What this process runs with (what a record states)."""
    return {"tf32_matmul": bool(torch.backends.cuda.matmul.allow_tf32),
            "tf32_cudnn": bool(torch.backends.cudnn.allow_tf32),
            "cudnn_benchmark": bool(torch.backends.cudnn.benchmark),
            "deterministic": bool(torch.are_deterministic_algorithms_enabled()),
            "cublas_workspace_config": os.environ.get("CUBLAS_WORKSPACE_CONFIG")}


__all__ = ["Numerics", "current"]
