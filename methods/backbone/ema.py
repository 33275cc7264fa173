"""Exponential moving average of a module's weights (Diffuser's schedule).

``EMA.update(step)`` is called by the training loop after the optimiser step that completed ``step`` (1-based);
every ``update_every`` steps the shadow copy is either *reset* to the live weights (while ``step < start_step``,
Diffuser's warm-up: averaging the first random-init steps only slows the average down) or moved towards them:
``shadow = decay * shadow + (1 - decay) * param``. Buffers (e.g. BatchNorm statistics) are copied, not averaged.

The shadow is a dict of tensors keyed like ``module.state_dict()``, so it is saved in a checkpoint as is (under the
``ema.`` prefix) and loaded into a fresh module with ``module.load_state_dict(ema_state)``. We do not use diffusers'
``EMAModel``: its decay warm-up differs from Diffuser's and it has no reset-until-step schedule.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

__all__ = ["EMA"]


class EMA:
    def __init__(self, module: nn.Module, decay: float = 0.995, update_every: int = 10, start_step: int = 2000):
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"EMA decay must be in [0, 1], got {decay}")
        if update_every < 1:
            raise ValueError(f"EMA update_every must be >= 1, got {update_every}")
        self.module = module
        self.decay = float(decay)
        self.update_every = int(update_every)
        self.start_step = int(start_step)
        self._param_names = {name for name, _ in module.named_parameters()}
        self.shadow: dict[str, torch.Tensor] = {
            k: v.detach().clone() for k, v in module.state_dict().items()
        }

    @torch.no_grad()
    def update(self, step: int) -> None:
        if step % self.update_every:
            return
        live = self.module.state_dict()
        reset = step < self.start_step
        for name, value in live.items():
            dst = self.shadow[name]
            if reset or name not in self._param_names or not dst.is_floating_point():
                dst.copy_(value)
            else:
                dst.lerp_(value.to(dst.dtype), 1.0 - self.decay)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.shadow

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing = set(self.shadow) - set(state)
        unexpected = set(state) - set(self.shadow)
        if missing or unexpected:
            raise KeyError(f"EMA state mismatch: missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}")
        for k, v in state.items():
            self.shadow[k].copy_(v)

    def copy_to(self, module: nn.Module) -> None:
        module.load_state_dict(self.shadow)

    def averaged_model(self) -> nn.Module:
        """A deep copy of the module carrying the EMA weights, in eval mode, without gradients."""
        model = copy.deepcopy(self.module)
        self.copy_to(model)
        model.eval().requires_grad_(False)
        return model
