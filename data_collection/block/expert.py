"""The block expert's actor as safetensors + JSON, and `BlockExpert`, which runs it with torch alone (no SB3).

TQC's actor (sb3-contrib 2.9.2, MultiInputPolicy): the dict observation is flattened by SB3's CombinedExtractor
(each key flattened, concatenated in the observation space's key order, no normalisation for Box spaces), then
`latent_pi` (Linear + ReLU per hidden layer), `mu` (Linear); the deterministic action is tanh(mu) rescaled from
[-1, 1] to the action bounds (identity for this env). `log_std` is exported too (the stochastic head). A run
trained with observation normalisation exports its running mean/var, applied before flattening as VecNormalize does.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from pathlib import Path

import numpy as np

FORMAT = "dexbench-block-actor-v1"


def json_path(weights: str | os.PathLike) -> Path:
    return Path(weights).with_suffix(".json")


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def export_actor(model, weights_path: str | os.PathLike, info: dict) -> Path:
    """Write `model.policy.actor` as <name>.safetensors + <name>.json (JSON last: it marks a complete export)."""
    import torch
    from safetensors.torch import save

    from stable_baselines3.common.preprocessing import is_image_space

    weights_path = Path(weights_path)
    weights_path.parent.mkdir(parents=True, exist_ok=True)
    actor = model.policy.actor
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous().clone() for k, v in actor.state_dict().items()}
    obs_space = model.observation_space
    keys = list(obs_space.spaces.keys())
    if any(is_image_space(obs_space.spaces[k]) for k in keys):
        raise ValueError("image observations are not supported by the exporter")
    hidden = [m.out_features for m in actor.latent_pi if isinstance(m, torch.nn.Linear)]
    acts = sorted({type(m).__name__ for m in actor.latent_pi if not isinstance(m, torch.nn.Linear)})
    if acts not in ([], ["ReLU"]):
        raise ValueError(f"unsupported activation {acts}")
    norm = model.get_vec_normalize_env()
    obs_norm = None
    if norm is not None:
        for k in keys:
            rms = norm.obs_rms[k]
            tensors[f"obs_rms.{k}.mean"] = torch.as_tensor(rms.mean, dtype=torch.float64).reshape(-1).clone()
            tensors[f"obs_rms.{k}.var"] = torch.as_tensor(rms.var, dtype=torch.float64).reshape(-1).clone()
        obs_norm = {"rule": "clip((x - mean) / sqrt(var + epsilon), -clip, clip) per key (SB3 VecNormalize)",
                    "keys": keys, "clip": float(norm.clip_obs), "epsilon": float(norm.epsilon),
                    "tensors": "obs_rms.<key>.mean / obs_rms.<key>.var (float64)"}
    weights = save(tensors)
    _atomic_write_bytes(weights_path, weights)
    meta = {
        "format": FORMAT,
        "weights_file": weights_path.name,
        "weights_sha256": hashlib.sha256(weights).hexdigest(),
        "architecture": {
            "obs_keys": keys, "obs_dims": [int(np.prod(obs_space.spaces[k].shape)) for k in keys],
            "hidden": hidden, "activation": "relu", "output": "tanh(mu), rescaled to action bounds",
            "action_low": model.action_space.low.tolist(), "action_high": model.action_space.high.tolist(),
            "tensors": {k: list(v.shape) for k, v in tensors.items()},
        },
        "obs_normalisation": obs_norm,  # None: raw env observations
        "exported_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        **info,
    }
    _atomic_write_bytes(json_path(weights_path), json.dumps(meta, indent=1, sort_keys=True).encode())
    return weights_path


class BlockExpert:
    """The exported actor: `act(obs_dict)` -> deterministic action (float32, (20,)); `act_batch` for (N, ...)."""

    def __init__(self, weights_path: str | os.PathLike, device: str = "cpu"):
        import torch
        from safetensors.torch import load

        self.path = Path(weights_path)
        meta_file = json_path(self.path)
        if not self.path.is_file() or not meta_file.is_file():
            raise FileNotFoundError(f"actor {self.path} or its config {meta_file} is missing")
        self.meta = json.loads(meta_file.read_text())
        if self.meta.get("format") != FORMAT:
            raise ValueError(f"{meta_file}: not a {FORMAT} file (format {self.meta.get('format')!r})")
        raw = self.path.read_bytes()
        self.sha256 = hashlib.sha256(raw).hexdigest()
        if self.meta.get("weights_sha256") not in (None, self.sha256):
            raise ValueError(f"{self.path}: sha256 does not match {meta_file}")
        t = {k: v.to(device) for k, v in load(raw).items()}
        arch = self.meta["architecture"]
        self.keys = list(arch["obs_keys"])
        self.layers = []
        for i in range(len(arch["hidden"])):
            self.layers.append((t[f"latent_pi.{2 * i}.weight"], t[f"latent_pi.{2 * i}.bias"]))
        self.mu = (t["mu.weight"], t["mu.bias"])
        self.log_std = (t["log_std.weight"], t["log_std.bias"])
        self.low = torch.tensor(arch["action_low"], dtype=torch.float32, device=device)
        self.high = torch.tensor(arch["action_high"], dtype=torch.float32, device=device)
        self.device = device
        self.torch = torch
        self.norm = None
        spec = self.meta.get("obs_normalisation")
        if spec is not None:
            self.norm = {k: (t[f"obs_rms.{k}.mean"].double().cpu().numpy(), t[f"obs_rms.{k}.var"].double().cpu().numpy())
                         for k in spec["keys"]}
            self.norm_clip, self.norm_eps = float(spec["clip"]), float(spec["epsilon"])

    @property
    def action_dim(self) -> int:
        return int(self.mu[0].shape[0])

    def act_batch(self, obs: dict, noise: np.ndarray | None = None) -> np.ndarray:
        """Deterministic tanh(mu); with `noise` (N, A) ~ N(0,1): tanh(mu + exp(log_std) * noise), as SB3 samples."""
        torch = self.torch
        if self.norm is not None:
            obs = {k: self._normalise(k, obs[k]) for k in self.keys}
        with torch.no_grad():
            x = torch.cat([torch.as_tensor(np.asarray(obs[k]), dtype=torch.float32, device=self.device)
                           .reshape(len(np.asarray(obs[k])), -1) for k in self.keys], dim=1)
            for w, b in self.layers:
                x = torch.relu(torch.nn.functional.linear(x, w, b))
            a = torch.nn.functional.linear(x, *self.mu)
            if noise is not None:
                log_std = torch.clamp(torch.nn.functional.linear(x, *self.log_std), -20.0, 2.0)  # SB3's clip
                a = a + torch.exp(log_std) * torch.as_tensor(noise, dtype=torch.float32, device=self.device)
            a = torch.tanh(a)
            a = self.low + 0.5 * (a + 1.0) * (self.high - self.low)
        return a.cpu().numpy().astype(np.float32)

    def _normalise(self, key: str, x) -> np.ndarray:
        if key not in self.norm:
            return np.asarray(x)
        mean, var = self.norm[key]
        return np.clip((np.asarray(x, dtype=np.float64) - mean) / np.sqrt(var + self.norm_eps),
                       -self.norm_clip, self.norm_clip)

    def act(self, obs: dict) -> np.ndarray:
        return self.act_batch({k: np.asarray(obs[k])[None] for k in self.keys})[0]

    def sample(self, obs: dict, rng: np.random.Generator) -> np.ndarray:
        noise = rng.standard_normal((1, self.action_dim))
        return self.act_batch({k: np.asarray(obs[k])[None] for k in self.keys}, noise)[0]
