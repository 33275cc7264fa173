"""Named run presets: training config + planner config overrides + protocol settings.

| preset | model (dim, dim_mults) | train horizon | K | train steps | batch | tries x seeds | episodes |
|---|---|---|---|---|---|---|---|
| smoke | 8, (1, 2) | 8 | 5 | 20 | 32 | 1 x 2 | `max_episode_steps` 24 (3 plans) |
| quick | 32, (1, 2, 4, 8) | 32 | 20 | 2000 | 64 | 1 x 5 | full length |
| cpu | 32, (1, 2, 4, 8) | 32 | 20 | 3 000 | 256 | 3 x 10 | full length |
| paper | 32, (1, 2, 4, 8) | 32 | 20 | 500 000 | 256 | 3 x 10 | full length |
| lean | 64, (1, 1, 2) | 16 | 20 | 60 000 | 64 | 3 x 10 | full length |

The presets:
- `smoke` checks the mechanics only: tiny models, seconds per method.
- `quick` is a run of minutes on a CPU: the paper's architecture at fewer steps and a smaller batch. It is far from
  trained. It keeps the paper's width: the output head's rank (`dim`) bounds how well any step of the 28-67-dim
  transition can be predicted (docs/protocol.md, section 7).
- `cpu` keeps everything of `paper` but the step count, for reproducing the tables on a 2-core machine. Its 3000
  steps, the same for every method, let one session train the heaviest model (the joint DexHandDiff model, about an
  hour on 1-2 cores) and evaluate its cells. The timings are in `results/cpu/README.md`.
- `paper` is the appendix: Adam 2e-4, batch 256, 5e5 steps, K = 20, train horizon 32, 3 tries x 10 seeds.
- `lean` is the CPU configuration meant to be trained until the models pass the training gates
  (`bench.diagnostics.gates`): the method unchanged (x0 prediction, K = 20, DexHandDiff's joint states and actions
  with its dynamics model), the cost cut where the method does not live. 16-step windows (planned 16, executed 8),
  two down-samplings instead of three, batch 64, and an EMA whose averaging window (update_every / (1 - decay) =
  1000 steps) is a small part of the run. The paper does not give the U-Net's width; `lean` widens the first level
  to 64 channels, because the output head maps `dim` channels onto the 67-dim door transition, so with dim 32 every
  planned step lies in a 32-dim subspace whose floor (0.0100 on the door states) sits at the gate's threshold. At
  (1, 1, 2) the wider net costs about what dim 32 at (1, 2, 4) does. Adam at 1e-3, not the paper's 2e-4: at 3000
  steps its held-out state x0 error was 17-23 % lower at every noise level (`results/lean/lr_probe/`). Checkpoints
  of the curve's steps are kept.
The planning horizon and replanning period are per task (its family's, `bench.evaluation.horizons_for`), capped at the
preset's training horizon (a smoke model trained on 8-step windows plans 8 steps).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from methods.training import RESUMABLE_CHANGES, TrainConfig


class UnknownPresetError(ValueError):
    pass


@dataclass(frozen=True)
class Protocol:
    tries: int = 3
    seeds: int = 10
    max_episode_steps: int | None = None  # None: the task's own episode length
    sampler: str = "ddpm"
    steps: int | None = None  # denoising steps at inference (None: the planner's K)
    timing_episodes: int = 1  # batch-1 episodes run to measure the control frequency (0: skip)


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    train: TrainConfig
    planner: dict[str, Any] = field(default_factory=dict)  # build_planner overrides
    protocol: Protocol = Protocol()
    # how the training steps run (a methods.accel.train.SpeedOptions; None: the defaults): never part of the key
    speed: Any = None

    def key(self) -> dict:
        """What identifies the trained model of this preset (goes into the checkpoint key): the name and the
        training config minus the fields a resumed run may change (so raising `steps` continues training)."""
        train = {k: v for k, v in dataclasses.asdict(self.train).items() if k not in RESUMABLE_CHANGES}
        return {"name": self.name, "train": train}

    def with_train_steps(self, steps: int) -> "Preset":
        """The same preset (hence the same model key) trained to `steps`: a budget study continues its model."""
        return dataclasses.replace(self, train=dataclasses.replace(self.train, steps=int(steps)))

    def with_speed_options(self, **options) -> "Preset":
        """The same preset (same model key) trained with other speed options (``methods.accel.train``)."""
        from methods.accel.train import SpeedOptions, with_speed_options

        speed = with_speed_options(self.speed, **options)
        return dataclasses.replace(self, speed=None if speed == SpeedOptions() else speed)

    def train_speed(self):
        """The speed options the training loop runs this preset's steps with (``methods.accel.train.SpeedOptions``;
        the training loop itself takes them from ``bench.evaluation.cell.train_or_load``)."""
        from methods.accel.train import SpeedOptions

        return self.speed if self.speed is not None else SpeedOptions()

    def with_protocol(self, **changes) -> "Preset":
        changes = {k: v for k, v in changes.items() if v is not None}
        return dataclasses.replace(self, protocol=dataclasses.replace(self.protocol, **changes))

    def as_dict(self) -> dict:
        train = {**dataclasses.asdict(self.train), **self.train_speed().as_dict()}  # (the speed options as before)
        return {"name": self.name, "description": self.description, "train": train,
                "planner": dict(self.planner), "protocol": dataclasses.asdict(self.protocol)}


PRESETS: dict[str, Preset] = {
    "smoke": Preset(
        name="smoke",
        description="mechanics check: tiny U-Net, 20 training steps, 1 try x 2 seeds, 24-step episodes",
        train=TrainConfig(steps=20, batch_size=32, lr=2e-4, ema_start_step=0, ema_update_every=1,
                          log_every=10, checkpoint_every=20, keep_checkpoints=1, seed=0, progress=False),
        planner={"dim": 8, "dim_mults": (1, 2), "horizon": 8, "n_diffusion_steps": 5},
        protocol=Protocol(tries=1, seeds=2, max_episode_steps=24, timing_episodes=1),
    ),
    "quick": Preset(
        name="quick",
        description="minutes on a CPU: paper architecture (dim 32, (1,2,4,8)), train horizon 32, 2000 steps, "
                    "batch 64, 1 try x 5 seeds",
        train=TrainConfig(steps=2000, batch_size=64, lr=2e-4, ema_start_step=500, log_every=100,
                          checkpoint_every=500, keep_checkpoints=2, seed=0, progress=True),
        planner={"dim": 32, "dim_mults": (1, 2, 4, 8), "horizon": 32, "n_diffusion_steps": 20},
        protocol=Protocol(tries=1, seeds=5, timing_episodes=1),
    ),
    "cpu": Preset(
        name="cpu",
        description="the door tables at CPU scale: paper architecture, batch 256, Adam 2e-4, K=20, 3 tries x 10 "
                    "seeds; only the step count shrinks (3000, about an hour per model on 2 AVX2 cores)",
        train=TrainConfig(steps=3000, batch_size=256, lr=2e-4, ema_start_step=1000, log_every=100,
                          checkpoint_every=500, keep_checkpoints=2, seed=0, progress=True),
        planner={"dim": 32, "dim_mults": (1, 2, 4, 8), "horizon": 32, "n_diffusion_steps": 20},
        protocol=Protocol(tries=3, seeds=10, timing_episodes=1),
    ),
    "paper": Preset(
        name="paper",
        description="the paper's appendix: dim 32 (1,2,4,8), horizon 32, batch 256, Adam 2e-4, 5e5 steps, K=20, "
                    "3 tries x 10 seeds",
        train=TrainConfig(steps=500_000, batch_size=256, lr=2e-4, ema_start_step=2000, log_every=100,
                          checkpoint_every=10_000, keep_checkpoints=2, seed=0, progress=True),
        planner={"dim": 32, "dim_mults": (1, 2, 4, 8), "horizon": 32, "n_diffusion_steps": 20},
        protocol=Protocol(tries=3, seeds=10, timing_episodes=1),
    ),
    "lean": Preset(
        name="lean",
        description="trained to pass the training gates on a CPU: dim 64, (1,1,2), train horizon 16, batch 64, "
                    "Adam 1e-3, K=20, EMA window 1000 steps, 60 000 steps, 3 tries x 10 seeds",
        train=TrainConfig(steps=60_000, batch_size=64, lr=1e-3, ema_decay=0.995, ema_update_every=5,
                          ema_start_step=500, log_every=100, checkpoint_every=1000, keep_checkpoints=2,
                          keep_steps=(1000, 3000, 10_000, 30_000, 60_000), seed=0, progress=False),
        planner={"dim": 64, "dim_mults": (1, 1, 2), "horizon": 16, "n_diffusion_steps": 20},
        protocol=Protocol(tries=3, seeds=10, timing_episodes=1),
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise UnknownPresetError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}") from None


def list_presets() -> list[str]:
    return list(PRESETS)


__all__ = ["PRESETS", "Preset", "Protocol", "UnknownPresetError", "get_preset", "list_presets"]
