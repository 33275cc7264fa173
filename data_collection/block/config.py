"""Named TQC+HER hyperparameter configs for the Shadow Hand block expert, each field with its source.

rl-baselines3-zoo has no HandManipulate entry. Its TQC "her-defaults" (FACTS.md section 4) are batch 2048,
gamma 0.95, lr 1e-3, tau 0.05, net [512, 512, 512], 'future' goals x4; buffer_size 1e6 and learning_starts 1000 are
what its TQC Fetch* entries use. `fast` keeps the zoo's learning settings but shrinks the model and batch to what
this 2-core CPU can train (measured in FACTS.md: ~73 env-steps/s with 2 envs in DummyVecEnv and 2 torch threads,
10% deterministic success after 75k steps, +0.16 per 100k steps up to 212k).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass(frozen=True)
class BlockTrainConfig:
    name: str
    batch_size: int
    net_arch: tuple[int, ...]
    learning_rate: float = 1e-3
    gamma: float = 0.95
    tau: float = 0.05
    buffer_size: int = 1_000_000
    learning_starts: int = 1000
    n_sampled_goal: int = 4
    goal_selection_strategy: str = "future"
    n_envs: int = 1
    train_freq: int = 1  # vec-env steps between updates
    gradient_steps: int = 1  # per update (SB3 2.x: counted per vec-env step)
    ent_coef: str = "auto"
    n_critics: int = 2
    n_quantiles: int = 25
    top_quantiles_to_drop_per_net: int = 2
    torch_threads: int = 2  # CPU only; ignored on a GPU
    normalize_obs: bool = False  # running mean/std of every observation key (SB3 VecNormalize), clipped
    clip_obs: float = 5.0
    sources: dict = field(default_factory=dict, compare=False, hash=False)

    def sb3_kwargs(self) -> dict:
        from stable_baselines3 import HerReplayBuffer

        return dict(
            learning_rate=self.learning_rate, buffer_size=self.buffer_size, learning_starts=self.learning_starts,
            batch_size=self.batch_size, tau=self.tau, gamma=self.gamma, train_freq=self.train_freq,
            gradient_steps=self.gradient_steps, ent_coef=self.ent_coef, top_quantiles_to_drop_per_net=
            self.top_quantiles_to_drop_per_net, replay_buffer_class=HerReplayBuffer,
            replay_buffer_kwargs=dict(n_sampled_goal=self.n_sampled_goal,
                                      goal_selection_strategy=self.goal_selection_strategy),
            policy_kwargs=dict(net_arch=list(self.net_arch), n_critics=self.n_critics, n_quantiles=self.n_quantiles),
        )

    def hyperparameters(self) -> dict:
        """Everything that defines the learner (what a resumed run must match), JSON-ready."""
        d = dataclasses.asdict(self)
        d.pop("sources")
        if not self.normalize_obs:  # off: identical to a run from before the option existed (same identity)
            d.pop("normalize_obs")
            d.pop("clip_obs")
        d["net_arch"] = list(self.net_arch)
        return d

    def with_changes(self, **changes) -> "BlockTrainConfig":
        return dataclasses.replace(self, **changes)


ZOO_SRC = "rl-baselines3-zoo TQC her-defaults (FACTS.md section 4)"
ZOO_FETCH_SRC = "rl-baselines3-zoo TQC Fetch* entries (e.g. FetchReach-v1: buffer 1e6, learning_starts 1000)"
SB3_SRC = "sb3-contrib 2.9.2 TQC default"

_COMMON_SOURCES = {
    "learning_rate": ZOO_SRC, "gamma": ZOO_SRC, "tau": ZOO_SRC, "n_sampled_goal": ZOO_SRC,
    "goal_selection_strategy": ZOO_SRC, "buffer_size": ZOO_FETCH_SRC,
    "learning_starts": ZOO_FETCH_SRC + "; must exceed one episode (100 steps x n_envs) for HER sampling",
    "ent_coef": SB3_SRC + " (zoo uses it too)", "n_critics": SB3_SRC, "n_quantiles": SB3_SRC,
    "top_quantiles_to_drop_per_net": SB3_SRC,
    "train_freq": SB3_SRC + " (1 update per vec-env step, as in the FACTS.md measurement)",
    "gradient_steps": SB3_SRC + " (1 gradient step per vec-env step)",
    "normalize_obs": "SB3 default (off); see fast_norm",
    "clip_obs": "OpenAI baselines HER norm_clip (5), used only when normalize_obs is on",
}

CONFIGS: dict[str, BlockTrainConfig] = {
    "fast": BlockTrainConfig(
        name="fast", batch_size=256, net_arch=(256, 256, 256), n_envs=2, torch_threads=2,
        sources={**_COMMON_SOURCES,
                 "batch_size": "measured on this CPU (FACTS.md section 4): zoo's 2048 runs at 3.9 env-steps/s",
                 "net_arch": "measured on this CPU (FACTS.md section 4): zoo's [512]*3 is too slow here",
                 "n_envs": "measured: DummyVecEnv x2 with 2 torch threads, 73 env-steps/s (SubprocVecEnv: 49)",
                 "torch_threads": "measured: 2 threads beat 1 on 2 cores (41 vs 31 env-steps/s, one env)"},
    ),
    # `fast` plateaued near 0.24 (100k-150k steps). The HER baselines that solve the hand tasks (Plappert et al.
    # 2018) normalise observations and goals with running statistics; this is `fast` with only that changed, so
    # the two learning curves compare one factor.
    "fast_norm": BlockTrainConfig(
        name="fast_norm", batch_size=256, net_arch=(256, 256, 256), n_envs=2, torch_threads=2, normalize_obs=True,
        sources={**_COMMON_SOURCES,
                 "batch_size": "as fast", "net_arch": "as fast", "n_envs": "as fast", "torch_threads": "as fast",
                 "normalize_obs": "OpenAI baselines HER (running mean/std of obs and goals, clip 5); SB3 VecNormalize "
                                  "with norm_reward off, the replay buffer keeps raw observations"},
    ),
    # `fast` rose to 0.52 by 300k steps and then hovered at 0.39-0.46 (to 400k). The HER baselines that reach the
    # hand tasks average each Adam step over their MPI workers' batches, a far larger effective batch than our one
    # learner's 256. A lower learning rate cuts the same gradient noise at no cost per step; `fast_lr3e-4` is
    # `fast` with only that changed, meant to continue a `fast` run (`train --init-from <fast run>/ckpt_...`).
    "fast_lr3e-4": BlockTrainConfig(
        name="fast_lr3e-4", batch_size=256, net_arch=(256, 256, 256), n_envs=2, torch_threads=2, learning_rate=3e-4,
        sources={**_COMMON_SOURCES,
                 "batch_size": "as fast", "net_arch": "as fast", "n_envs": "as fast", "torch_threads": "as fast",
                 "learning_rate": "fast's 1e-3 / ~3 for the late plateau (see the comment in config.py)"},
    ),
    # The zoo's gamma 0.95 comes from the 50-step Fetch tasks; the HER baselines set gamma = 1 - 1/T, 0.99 for these
    # 100-step episodes. gamma changes the value scale, so this is a fresh run: `fast` with only gamma changed, to
    # compare against `fast`'s curve at equal steps.
    "fast_g0.99": BlockTrainConfig(
        name="fast_g0.99", batch_size=256, net_arch=(256, 256, 256), n_envs=2, torch_threads=2, gamma=0.99,
        sources={**_COMMON_SOURCES,
                 "batch_size": "as fast", "net_arch": "as fast", "n_envs": "as fast", "torch_threads": "as fast",
                 "gamma": "OpenAI baselines HER: gamma = 1 - 1/T for T = 100-step episodes (Plappert et al. 2018)"},
    ),
    "zoo": BlockTrainConfig(
        name="zoo", batch_size=2048, net_arch=(512, 512, 512), n_envs=1, torch_threads=2,
        sources={**_COMMON_SOURCES, "batch_size": ZOO_SRC, "net_arch": ZOO_SRC,
                 "n_envs": "rl-baselines3-zoo default (1 env)", "torch_threads": "this machine's 2 cores"},
    ),
    # Test-only: a few hundred steps in seconds (checkpoint / resume / export mechanics).
    "tiny": BlockTrainConfig(
        name="tiny", batch_size=32, net_arch=(32, 32), buffer_size=5_000, learning_starts=150, n_envs=1,
        torch_threads=1, sources={**_COMMON_SOURCES, "batch_size": "test-only", "net_arch": "test-only",
                                  "buffer_size": "test-only", "learning_starts": "test-only (> one 100-step episode)"},
    ),
}


def get_config(name: str) -> BlockTrainConfig:
    if name not in CONFIGS:
        raise KeyError(f"unknown config {name!r}; valid: {', '.join(CONFIGS)}")
    return CONFIGS[name]
