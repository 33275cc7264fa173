"""The planner base class: one `nn.Module` that is trained by `methods.training.train` and plans at test time.

A planner is a config dataclass plus a subclass of `Planner`, registered by id in `methods.registry`. Its
normalisers are submodules, so they live in the state dict and are saved with the checkpoint. Everything a
planner needs from the task comes in the `PlanningProblem`; it never imports `bench`.

Subclasses implement (`DiffusionPlanner` is the base of the ones that sample with the shared diffusion backbone):
  * `fit_normalizers(data)`: fit the normalisers on the training episodes (called once, before training);
  * `training_data(data, device)`: the in-memory training set (a tensor dict or a `WindowDataset`);
  * `loss(batch) -> (loss, logs)`: the whole training objective (diffusion + dynamics / inverse dynamics ...);
  * `plan(obs, goal, ...) -> Plan`: actions (and predicted states) for a batch of current observations.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from methods.base import EpisodeBatch, Plan, PlanningProblem
from methods.checkpoint import CheckpointMeta, checkpoint_at, latest_checkpoint, load_checkpoint
from methods.training import TrainConfig, TrainResult, train


@dataclass(frozen=True)
class PlannerConfig:
    """Fields every planner has; subclasses add their own. Defaults are the paper's appendix values."""

    horizon: int = 32  # training horizon (the paper: 32)
    normalizer: str = "limits"

    # Fields that change only how a trained model samples, never what is trained. They are left out of the
    # checkpoint identity, so registered variants that differ only in them share one trained model (the paper's
    # ablations use one checkpoint "for fair comparison").
    SAMPLING_FIELDS: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def training_identity(self) -> dict:
        """What decides the trained weights: the config minus `SAMPLING_FIELDS`."""
        d = self.to_dict()
        for f in self.SAMPLING_FIELDS:
            d.pop(f, None)
        return d


@dataclass(frozen=True)
class DiffusionPlannerConfig(PlannerConfig):
    """The shared diffusion backbone's fields (a temporal U-Net and a diffusers scheduler)."""

    dim: int = 32
    dim_mults: tuple[int, ...] = (1, 2, 4, 8)
    n_diffusion_steps: int = 20  # K
    prediction_type: str = "sample"  # x0 prediction, as the paper does for DexHandDiff and the CFG baselines
    beta_schedule: str = "squaredcos_cap_v2"


def checkpoint_meta(planner_cls: type, config: PlannerConfig, dataset_id: str, dataset_hash: str,
                    preset: Any = None) -> CheckpointMeta:
    """The checkpoint identity of a model: the planner class's family id (not the registry id, so variants of one
    class can share) and the config's training identity."""
    return CheckpointMeta(planner_cls.method_id, config.training_identity(), dataset_id, dataset_hash, preset)


class Planner(nn.Module):
    method_id: ClassVar[str] = ""
    Config: ClassVar[type[PlannerConfig]] = PlannerConfig
    predicts_states: ClassVar[bool] = True

    def __init__(self, config: PlannerConfig, problem: PlanningProblem):
        super().__init__()
        if not isinstance(config, self.Config):
            raise TypeError(f"{type(self).__name__} needs a {self.Config.__name__}, got {type(config).__name__}")
        self.config = config
        self.problem = problem

    # ---- training -------------------------------------------------------------------------------------------
    def fit_normalizers(self, data: EpisodeBatch) -> None:
        raise NotImplementedError

    def training_data(self, data: EpisodeBatch, device: torch.device | str = "cpu") -> Any:
        raise NotImplementedError

    def loss(self, batch: Any) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raise NotImplementedError

    def fit(
        self,
        data: EpisodeBatch,
        train_config: TrainConfig,
        run_dir: str | Path,
        meta: CheckpointMeta,
        device: torch.device | str = "cpu",
        resume: bool = True,
        speed: Any = None,
    ) -> TrainResult:
        """Fit normalisers, then train every parameter with the shared loop (resumes from `run_dir`); `speed`: how a
        step runs (`methods.training.train`; None: the plain loop)."""
        self.fit_normalizers(data)
        self.to(device)
        result = train(self, self.training_data(data, device), train_config, run_dir, meta, resume=resume,
                       speed=speed)
        if result.ema is not None:  # plan with the EMA weights, as Diffuser does
            result.ema.copy_to(self)
        return result

    # ---- inference ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget per-episode state; the evaluation calls it before every episode. Stateless planners keep this."""

    # A guide file (`--guide FILE`, methods.guidance.user) replaces a planner's own reward guidance at sampling time.
    accepts_guide_file: ClassVar[bool] = False

    def set_guide(self, guide) -> None:
        """Sample with the guide file `guide` (None: the planner's own guidance). Only planners that set
        `accepts_guide_file` take one."""
        raise ValueError(f"{type(self).__name__} takes no guide file (--guide is for the DexHandDiff family)")

    def plan(
        self,
        obs: torch.Tensor,
        goal: torch.Tensor,
        *,
        history: torch.Tensor | None = None,
        sampler: str = "ddpm",
        steps: int | None = None,
        generator: torch.Generator | None = None,
        horizon: int | None = None,
    ) -> Plan:
        raise NotImplementedError

    # ---- persistence ----------------------------------------------------------------------------------------
    def load_trained(self, run_dir: str | Path, meta: CheckpointMeta, use_ema: bool = True,
                     step: int | None = None) -> int:
        """Load the checkpoint of `step` (default: the latest) of `run_dir`, EMA weights by default; returns its
        training step."""
        path = latest_checkpoint(Path(run_dir)) if step is None else checkpoint_at(Path(run_dir), step)
        if path is None:
            raise FileNotFoundError(f"no checkpoint in {run_dir}")
        ck = load_checkpoint(path, expected=meta, map_location=next(self.parameters()).device)
        self.load_state_dict(ck.group("ema" if use_ema else "model"))
        return ck.step


class DiffusionPlanner(Planner):
    """A planner whose sampler is a `methods.backbone.GaussianDiffusion` held as ``self.diffusion``."""

    Config: ClassVar[type[PlannerConfig]] = DiffusionPlannerConfig

    def build_diffusion(self, transition_dim: int, loss_weights: torch.Tensor, *, cond_dim: int | None = None,
                        cond_drop_prob: float = 0.0):
        """The shared backbone: a temporal U-Net over ``transition_dim`` channels (FiLM-conditioned on a
        ``cond_dim`` vector, if any) trained and sampled with the config's diffusers scheduler."""
        from methods.backbone import DiffusionConfig, GaussianDiffusion, TemporalUnet

        c = self.config
        unet = TemporalUnet(transition_dim, dim=c.dim, dim_mults=c.dim_mults, cond_dim=cond_dim)
        unet.check_horizon(c.horizon)
        schedule = DiffusionConfig(num_train_timesteps=c.n_diffusion_steps, beta_schedule=c.beta_schedule,
                                   prediction_type=c.prediction_type, cond_drop_prob=cond_drop_prob)
        return GaussianDiffusion(unet, schedule, loss_weights=loss_weights)

    def diffusion_inputs(self, batch: Any) -> DiffusionInputs:
        """What the denoiser is trained on for a training batch (``training_data(...)[idx]``): the clean
        trajectory x0, the FiLM condition, the inpainted entries, and which channels are states or actions. The
        training gates (``bench.diagnostics.gates``) read a model through this, so it must be what ``loss`` uses."""
        raise NotImplementedError(f"{type(self).__name__} does not expose its diffusion inputs")


@dataclass(frozen=True)
class DiffusionInputs:
    """One batch as the denoiser sees it in training: ``x0`` (B, H, D), ``cond`` (B, C) or None, ``inpaint`` (an
    ``InpaintSpec``: entries pinned to their clean values), and the channel indices of states and of actions."""

    x0: torch.Tensor
    cond: torch.Tensor | None
    inpaint: Any
    state_channels: tuple[int, ...]
    action_channels: tuple[int, ...]
