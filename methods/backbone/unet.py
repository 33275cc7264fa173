"""Temporal U-Net over trajectories (Janner et al., "Planning with Diffusion", as the DexHandDiff appendix describes).

Layout
------
Input and output are ``(batch, horizon, transition_dim)``; internally the network works on
``(batch, channels, horizon)`` with 1-D convolutions along time.

* Residual block: ``Conv1d(k=5) -> GroupNorm(8) -> Mish``, the time (or time+condition) embedding injected
  after this first conv block, then a second ``Conv1d(k=5) -> GroupNorm(8) -> Mish``, plus a residual
  (1x1 conv when the channel count changes).
* Encoder: for each level ``dim * dim_mults[i]`` two residual blocks, then a stride-2 conv down-sampling except at
  the last level. Mid: two residual blocks. Decoder: mirror of the encoder with skip connections (concatenated)
  and transposed-conv up-sampling. Head: a conv block and a 1x1 conv back to ``transition_dim``.
* Timestep embedding: sinusoidal(dim) -> Linear(dim, 4 dim) -> Mish -> Linear(4 dim, dim).

Conditioning (``cond_dim`` is not None)
---------------------------------------
A condition vector ``cond`` of size ``cond_dim`` (a goal difference, an observation, a return ...) is embedded by
``Linear(cond_dim, 4 dim) -> Mish -> Linear(4 dim, dim)`` and concatenated with the time embedding. Every residual
block then applies FiLM after its first conv block: ``h = h * (1 + scale) + shift`` with ``(scale, shift)`` from a
``Mish -> Linear`` of the joint embedding (the ``1 +`` makes a zero FiLM layer the identity).

Null condition (classifier-free guidance): ``cond_mask`` is a ``(batch,)`` bool/0-1 tensor, 1 = use the condition,
0 = use the *learned null embedding* in place of the condition embedding (a parameter of size ``dim``, initialised to
zero, so at initialisation it equals Decision Diffuser's "multiply the embedding by a Bernoulli mask"). The swap is
done with ``torch.where``, so a masked-out row is bit-identical to calling with ``cond=None`` (all-null), whatever the
condition values (even NaN). We chose a learned null over a fixed zero because a zero vector is a legal embedding
of a real condition; the learned one is free to move away from it.

Without ``cond_dim`` the block adds the time embedding (Janner's design, and the size the paper reports: 3.97M
parameters at transition_dim 67, dim 32, dim_mults (1,2,4,8)).

Horizon
-------
The horizon must be a multiple of ``2 ** (len(dim_mults) - 1)`` (8 for the paper's model; the paper trains at 32 and
plans at 8 or 32). Anything else raises ``ValueError``: we do not pad, because padding would silently shift where
inpainted values (a goal "at the end") sit relative to the network's receptive field.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["TemporalUnet", "SinusoidalPosEmb", "count_parameters"]


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of a (batch,) tensor of diffusion timesteps -> (batch, dim)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"sinusoidal embedding dim must be even, got {dim}")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(
            torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / max(half - 1, 1))
        )
        angles = t.float()[:, None] * freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConvBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish on (batch, channels, horizon)."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2)
        self.norm = nn.GroupNorm(n_groups, c_out)
        self.act = nn.Mish()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(x)))


class ResidualTemporalBlock(nn.Module):
    """Two conv blocks; the embedding is added (or applied as FiLM) after the first one."""

    def __init__(self, c_in: int, c_out: int, embed_dim: int, kernel_size: int, n_groups: int, film: bool):
        super().__init__()
        self.film = film
        self.block1 = ConvBlock(c_in, c_out, kernel_size, n_groups)
        self.block2 = ConvBlock(c_out, c_out, kernel_size, n_groups)
        self.embed = nn.Sequential(nn.Mish(), nn.Linear(embed_dim, 2 * c_out if film else c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        e = self.embed(emb)[:, :, None]
        if self.film:
            scale, shift = e.chunk(2, dim=1)
            h = h * (1 + scale) + shift
        else:
            h = h + e
        h = self.block2(h)
        return h + self.residual(x)


class TemporalUnet(nn.Module):
    """Temporal U-Net ``(batch, horizon, transition_dim) -> (batch, horizon, transition_dim)``.

    ``forward(x, timesteps, cond=None, cond_mask=None)``; ``timesteps`` is an int, a 0-d tensor or a ``(batch,)``
    tensor of diffusion step indices.

    ``layout`` (runtime state, not saved) says which forward runs: ``"channels_first"``, the code below, or
    ``"time_major"``, the same function computed by ``methods.accel.time_major`` (faster CPU training), whose
    ``enabled`` block replaces this instance's forward and sets ``layout``. This class does not import it.
    """

    layout = "channels_first"

    def __init__(
        self,
        transition_dim: int,
        dim: int = 32,
        dim_mults: Sequence[int] = (1, 2, 4, 8),
        cond_dim: int | None = None,
        kernel_size: int = 5,
        n_groups: int = 8,
    ):
        super().__init__()
        dim_mults = tuple(int(m) for m in dim_mults)
        if len(dim_mults) < 1:
            raise ValueError("dim_mults must have at least one level")
        for m in dim_mults:
            if (dim * m) % n_groups:
                raise ValueError(f"channel count dim*mult={dim * m} is not divisible by GroupNorm groups {n_groups}")
        self.transition_dim = int(transition_dim)
        self.dim = int(dim)
        self.dim_mults = dim_mults
        self.cond_dim = None if cond_dim is None else int(cond_dim)
        self.horizon_multiple = 2 ** (len(dim_mults) - 1)

        film = self.cond_dim is not None
        self.time_mlp = nn.Sequential(
            SinusoidalPosEmb(dim), nn.Linear(dim, dim * 4), nn.Mish(), nn.Linear(dim * 4, dim)
        )
        if film:
            self.cond_mlp = nn.Sequential(
                nn.Linear(self.cond_dim, dim * 4), nn.Mish(), nn.Linear(dim * 4, dim)
            )
            self.null_cond = nn.Parameter(torch.zeros(dim))
            embed_dim = 2 * dim
        else:
            self.cond_mlp = None
            self.null_cond = None
            embed_dim = dim

        widths = [dim * m for m in dim_mults]
        chans = [self.transition_dim] + widths
        block = lambda i, o: ResidualTemporalBlock(i, o, embed_dim, kernel_size, n_groups, film)  # noqa: E731

        self.downs = nn.ModuleList()
        for level, (c_in, c_out) in enumerate(zip(chans[:-1], chans[1:])):
            last = level == len(widths) - 1
            self.downs.append(
                nn.ModuleList(
                    [
                        block(c_in, c_out),
                        block(c_out, c_out),
                        nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = widths[-1]
        self.mid1 = block(mid, mid)
        self.mid2 = block(mid, mid)

        self.ups = nn.ModuleList()
        # decoder levels go from the deepest skip back to the first one; the input level is not mirrored
        pairs = list(zip(chans[1:-1], chans[2:]))  # (c_in, c_out) of encoder levels 1..n-1
        for c_in, c_out in reversed(pairs):
            self.ups.append(
                nn.ModuleList(
                    [
                        block(2 * c_out, c_in),
                        block(c_in, c_in),
                        nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1),
                    ]
                )
            )
        self.head = nn.Sequential(
            ConvBlock(dim, dim, kernel_size, n_groups), nn.Conv1d(dim, self.transition_dim, 1)
        )

    # ------------------------------------------------------------------------------------------------------------
    def check_horizon(self, horizon: int) -> None:
        if horizon <= 0 or horizon % self.horizon_multiple:
            ok = ", ".join(str(self.horizon_multiple * k) for k in range(1, 5))
            raise ValueError(
                f"horizon {horizon} is not a positive multiple of {self.horizon_multiple} "
                f"(= 2**(len(dim_mults)-1) for dim_mults={self.dim_mults}); use e.g. {ok}"
            )

    def embed(
        self, timesteps: torch.Tensor | int, batch: int, device: torch.device,
        cond: torch.Tensor | None = None, cond_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        t = timesteps.to(device) if isinstance(timesteps, torch.Tensor) else torch.as_tensor(timesteps, device=device)
        if t.ndim == 0:
            t = t.expand(batch)
        emb = self.time_mlp(t)
        if self.cond_mlp is None:
            if cond is not None:
                raise ValueError("this TemporalUnet was built without cond_dim but a cond was passed")
            return emb
        null = self.null_cond.to(emb.dtype).expand(batch, -1)
        if cond is None:
            c = null
        else:
            if cond.shape != (batch, self.cond_dim):
                raise ValueError(f"cond must have shape ({batch}, {self.cond_dim}), got {tuple(cond.shape)}")
            c = self.cond_mlp(cond.to(emb.dtype))
            if cond_mask is not None:
                keep = torch.as_tensor(cond_mask, device=device).reshape(-1).bool()
                if keep.numel() == 1:
                    keep = keep.expand(batch)
                c = torch.where(keep[:, None], c, null)
        return torch.cat([emb, c], dim=-1)

    def forward(
        self, x: torch.Tensor, timesteps: torch.Tensor | int,
        cond: torch.Tensor | None = None, cond_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if x.ndim != 3 or x.shape[-1] != self.transition_dim:
            raise ValueError(
                f"expected x of shape (batch, horizon, {self.transition_dim}), got {tuple(x.shape)}"
            )
        b, horizon, _ = x.shape
        self.check_horizon(horizon)
        emb = self.embed(timesteps, b, x.device, cond, cond_mask)

        h = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.downs:
            h = res2(res1(h, emb), emb)
            skips.append(h)
            h = down(h)
        h = self.mid2(self.mid1(h, emb), emb)
        # Janner's wiring: the decoder consumes the skips deepest-first (the first one concatenated with the mid
        # block's output); there is one decoder level fewer than encoder levels, so the full-resolution skip of
        # the first level is left unused.
        for res1, res2, up in self.ups:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(res2(res1(h, emb), emb))
        return self.head(h).transpose(1, 2)
