"""CUDA random-number states in checkpoints, portable across machines with different GPU counts.

A run saves the state of every visible CUDA device; a resumed run restores the saved states onto the devices it
sees, in order, and drops the rest. Training uses one device, ``cuda:0``, so a checkpoint written on an 8-GPU box
resumes bit-identically in a one-GPU Ray task; restoring every saved state (``set_rng_state_all``) raised
``IndexError`` there instead.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch


def cuda_rng_states() -> list[torch.Tensor] | None:
    """Every visible device's CUDA RNG state, or None when CUDA is not in use (not available or never
    initialised: reading it would initialise CUDA)."""
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        return torch.cuda.get_rng_state_all()
    return None


def restore_cuda_rng_states(states: Sequence[torch.Tensor] | None) -> int:
    """Restore saved states onto the visible devices (the first ``min(saved, visible)``); returns how many."""
    if not states or not torch.cuda.is_available():
        return 0
    n = min(len(states), torch.cuda.device_count())
    for i in range(n):
        torch.cuda.set_rng_state(states[i].cpu(), device=i)
    return n


__all__ = ["cuda_rng_states", "restore_cuda_rng_states"]
