"""Learned dynamics for the planners, on *normalised* states and actions.

``DynamicsModel`` -- the paper's ``T(s, a) -> s'`` (Implementation Details: 3-layer MLP, hidden 512, BatchNorm,
ReLU): ``Linear(s+a, 512) -> BN -> ReLU -> Linear(512, 512) -> BN -> ReLU -> Linear(512, s)``. It predicts the
*state delta*: ``T(s, a) = s + f(s, a)``. We chose the delta because consecutive states are close (the network only
learns the small change, and an untrained model starts at "nothing moves" rather than at noise); since ``s`` and
``s'`` share one normaliser, ``s + f`` is a valid normalised next state. Used by DexHandDiff as the dynamics energy
``|s_{t+1} - T(s_t, a_t)|^2`` (``consistency_error``) during guidance and as an extra training loss.

``InverseDynamics`` -- Decision Diffuser's ``(s, s') -> a``: ``Linear(2s, 512) -> ReLU -> Linear(512, 512) -> ReLU
-> Linear(512, a)``.

Both accept any leading shape ``(..., dim)`` (e.g. a whole planned trajectory ``(B, H, dim)``): leading axes are
flattened for BatchNorm and restored. The ReLUs work in place (on an intermediate nobody else reads): the same
numbers bit for bit, without a fresh 16 MB tensor per layer at the paper's training batch (12 % of the dynamics
model's training time on a 2-core CPU). In training mode BatchNorm needs more than one row; evaluate and guide in
``eval()`` mode (running statistics). Losses are MSE in normalised space and return ``(loss, logs)`` like every
training module, so ``methods.training.train`` trains them directly on dict batches ``{"s", "a", "s_next"}``.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["DynamicsModel", "InverseDynamics", "dynamics_consistent_actions", "transitions_from_episodes"]


def _flat(x: torch.Tensor) -> tuple[torch.Tensor, tuple[int, ...]]:
    return x.reshape(-1, x.shape[-1]), x.shape[:-1]


class DynamicsModel(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, hidden_dim: int = 512):
        super().__init__()
        self.state_dim, self.action_dim, self.hidden_dim = int(state_dim), int(action_dim), int(hidden_dim)
        self.net = nn.Sequential(
            nn.Linear(state_dim + action_dim, hidden_dim), nn.BatchNorm1d(hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, hidden_dim), nn.BatchNorm1d(hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, state_dim),
        )

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Predicted next (normalised) state, same leading shape as ``s``."""
        x, lead = _flat(torch.cat([s, a], dim=-1))
        return s + self.net(x).reshape(*lead, self.state_dim)

    def consistency_error(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Per-item dynamics energy of trajectories: ``sum_t |s_{t+1} - T(s_t, a_t)|^2`` over (B, H, .) -> (B,)."""
        pred = self(states[:, :-1], actions[:, :-1])
        return ((states[:, 1:] - pred) ** 2).flatten(1).sum(dim=1)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        pred = self(batch["s"], batch["a"])
        loss = F.mse_loss(pred, batch["s_next"])
        return loss, {"dynamics_loss": loss.detach()}


def dynamics_consistent_actions(dynamics: DynamicsModel, states: torch.Tensor, actions: torch.Tensor, *,
                                steps: int, lr: float, bound: float | None = 1.0) -> torch.Tensor:
    """The actions ``(B, H, A)`` that make the learned dynamics reproduce the planned states ``(B, H, S)`` (both
    normalised): ``min_a sum_t |s_{t+1} - T(s_t, a_t)|^2`` with the states held fixed, by ``steps`` Adam steps from
    ``actions``, each action kept within ``+-bound`` (the data range under the limits normaliser). The last action
    has no next state and is kept. ``dynamics`` must be in eval mode (BatchNorm running statistics)."""
    if steps <= 0 or states.shape[1] < 2:
        return actions
    s, s_next = states[:, :-1].detach(), states[:, 1:].detach()
    a = actions[:, :-1].detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([a], lr=lr)
    with torch.enable_grad():
        for _ in range(steps):
            err = ((dynamics(s, a) - s_next) ** 2).sum()
            opt.zero_grad(set_to_none=True)
            err.backward()
            opt.step()
            if bound is not None:
                with torch.no_grad():
                    a.clamp_(-bound, bound)
    return torch.cat([a.detach(), actions[:, -1:]], dim=1)


class InverseDynamics(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, hidden_dim: int = 512):
        super().__init__()
        self.state_dim, self.action_dim, self.hidden_dim = int(state_dim), int(action_dim), int(hidden_dim)
        self.net = nn.Sequential(
            nn.Linear(2 * state_dim, hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, action_dim),
        )

    def forward(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        x, lead = _flat(torch.cat([s, s_next], dim=-1))
        return self.net(x).reshape(*lead, self.action_dim)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        pred = self(batch["s"], batch["s_next"])
        loss = F.mse_loss(pred, batch["a"])
        return loss, {"inverse_dynamics_loss": loss.detach()}


def transitions_from_episodes(
    states: list[torch.Tensor], actions: list[torch.Tensor], device=None,
) -> dict[str, torch.Tensor]:
    """Stack ``(s_t, a_t, s_{t+1})`` of every episode into one dict of tensors (``states[i]`` is (T_i + 1, S) or
    (T_i, S) -- in the latter case the last action, which has no successor, is dropped)."""
    s_list, a_list, n_list = [], [], []
    for s, a in zip(states, actions):
        s = torch.as_tensor(s, dtype=torch.float32)
        a = torch.as_tensor(a, dtype=torch.float32)
        t = min(len(a), len(s) - 1)
        s_list.append(s[:t])
        a_list.append(a[:t])
        n_list.append(s[1 : t + 1])
    out = {"s": torch.cat(s_list), "a": torch.cat(a_list), "s_next": torch.cat(n_list)}
    return {k: v.to(device) if device is not None else v for k, v in out.items()}
