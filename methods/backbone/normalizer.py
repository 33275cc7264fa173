"""Per-dimension normaliser fitted on data.

``normalize(x) = (x - offset) / scale`` and ``unnormalize(y) = y * scale + offset`` on the last axis, for torch
tensors (differentiable, any device, any leading shape) and numpy arrays.

Modes
-----
* ``"limits"`` (Diffuser's ``LimitsNormalizer``): each dimension's [min, max] over the data maps to [-1, 1]
  (``offset = (max + min) / 2``, ``scale = (max - min) / 2``).
* ``"gaussian"``: zero mean, unit standard deviation per dimension (``offset = mean``, ``scale = std``).

Degenerate dimensions (constant in the data: ``max - min`` or ``std`` below ``eps`` times the dimension's magnitude,
or exactly zero) get ``scale = 1``: the constant maps to 0 and back exactly, no NaN or inf. Statistics are computed in
float64 and stored as float32 buffers.

State: a module whose ``state_dict()`` holds the tensors ``offset``, ``scale`` and ``mode`` (an int64 scalar, 0 =
limits, 1 = gaussian), so it is saved inside a checkpoint's safetensors file like any other weights;
``Normalizer.from_state_dict(sd)`` rebuilds it without knowing the mode or dimension in advance.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

__all__ = ["Normalizer", "MODES"]

MODES = ("limits", "gaussian")


class Normalizer(nn.Module):
    def __init__(self, dim: int, mode: str = "limits"):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"unknown normaliser mode {mode!r}; valid modes: {', '.join(MODES)}")
        self.register_buffer("offset", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("mode", torch.tensor(MODES.index(mode), dtype=torch.int64))

    # ------------------------------------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return self.offset.shape[0]

    @property
    def mode_name(self) -> str:
        return MODES[int(self.mode)]

    @classmethod
    def fit(cls, data, mode: str = "limits", eps: float = 1e-8) -> "Normalizer":
        """Fit on ``data`` of shape ``(..., dim)`` (numpy or torch; all leading axes are pooled)."""
        if isinstance(data, torch.Tensor):
            arr = data.detach().to("cpu", torch.float64).numpy()
        else:
            arr = np.asarray(data, dtype=np.float64)
        if arr.ndim < 1 or arr.shape[-1] == 0:
            raise ValueError(f"cannot fit a normaliser on data of shape {arr.shape}")
        arr = arr.reshape(-1, arr.shape[-1])
        if arr.shape[0] == 0:
            raise ValueError("cannot fit a normaliser on zero rows")
        if not np.isfinite(arr).all():
            bad = np.where(~np.isfinite(arr).all(axis=0))[0]
            raise ValueError(f"data has NaN/inf values in dimensions {bad.tolist()[:10]}")
        norm = cls(arr.shape[-1], mode)
        if mode == "limits":
            lo, hi = arr.min(axis=0), arr.max(axis=0)
            offset, scale = (hi + lo) / 2.0, (hi - lo) / 2.0
        else:
            offset, scale = arr.mean(axis=0), arr.std(axis=0)
        tiny = scale <= eps * np.maximum(1.0, np.abs(offset))
        scale = np.where(tiny, 1.0, scale)
        norm.offset.copy_(torch.from_numpy(offset))
        norm.scale.copy_(torch.from_numpy(scale))
        return norm

    @classmethod
    def from_state_dict(cls, state: Mapping[str, torch.Tensor]) -> "Normalizer":
        norm = cls(int(state["offset"].shape[0]), MODES[int(state["mode"])])
        norm.load_state_dict(dict(state))
        return norm

    # ------------------------------------------------------------------------------------------------------------
    def _params(self, x):
        if isinstance(x, torch.Tensor):
            return self.offset.to(x.device, x.dtype), self.scale.to(x.device, x.dtype)
        dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64
        return self.offset.cpu().numpy().astype(dtype), self.scale.cpu().numpy().astype(dtype)

    def _check(self, x):
        if x.shape[-1] != self.dim:
            raise ValueError(f"normaliser has dim {self.dim} but got an array with last axis {x.shape[-1]}")

    def normalize(self, x):
        if not isinstance(x, torch.Tensor):
            x = np.asarray(x)
        self._check(x)
        offset, scale = self._params(x)
        return (x - offset) / scale

    def unnormalize(self, y):
        if not isinstance(y, torch.Tensor):
            y = np.asarray(y)
        self._check(y)
        offset, scale = self._params(y)
        return y * scale + offset

    def forward(self, x):  # pragma: no cover - convenience
        return self.normalize(x)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, mode={self.mode_name!r}"
