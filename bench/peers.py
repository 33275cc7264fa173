"""Planning latency of our planner next to its peers, in one run: same horizon, transition size and step count.

    python -m bench.peers --json results/benchmarks/peers_cpu.json [--horizon 8] [--steps 20] [--repeats 20]
        [--threads 1] [--device cpu] [--lerobot-venv DIR | --no-lerobot]

Rows (batch 1, untrained random-init weights: costs, not quality; DDPM with ``steps`` denoising steps everywhere):

* ``ours/dexhanddiff``: ``registry.build_planner("dexhanddiff", planning_problem(door_open90), dim=32,
  dim_mults=(1, 2, 4, 8), horizon=32, n_diffusion_steps=20)`` (the paper size) -> ``planner.plan(obs, goal,
  history, sampler="ddpm", steps=K, horizon=H)`` as ``bench.evaluate._call_plan`` calls it, with the full
  dual-phase guidance and the dynamics-model term. ``ours/dexhanddiff_unguided``: the same model (same 67-dim
  joint transition, same weights) with ``guide="none", dynamics_guide=False``: the apples-to-apples row for an
  unguided peer. ``ours/noguide``: the registered No-guide ablation (state-only 39-dim diffusion + inverse
  dynamics). Normalisers are fitted on synthetic episodes (``bench.profile_methods.synthetic_episodes``); obs and
  goal are the env's reset state (seed 0).
* ``diffusers/ValueGuidedRLPipeline``: diffusers' value-guided RL pipeline with its ``UNet1DModel`` denoiser and
  value function in the configuration of the diffusers hopper checkpoint (``bglick13/hopper-medium-v2-value-
  function-hor32``, i.e. the Diffuser paper's temporal U-Net: ``block_out_channels=(32, 64, 128, 256)``,
  ``DownResnetBlock1D`` x4 / ``UpResnetBlock1D`` x3, ``MidResTemporalBlock1D``, mish, 8 groups; value function
  ``ValueFunctionMidBlock1D`` + ``ValueFunction`` out block, ``downsample_each_block=True``) but with
  ``in_channels = out_channels = transition_dim`` (67), random init, a ``DDPMScheduler(num_train_timesteps=K)``
  (the pipeline iterates ``scheduler.timesteps`` without ``set_timesteps``: K train steps = K inference steps),
  the pipeline's own defaults ``n_guide_steps=2, scale=0.1`` and ``planning_horizon=H, batch_size=B``. The
  unguided row is the same pipeline with ``n_guide_steps=0``. A tiny fake env (``PeerEnv``) provides the
  observation/action spaces and a ``get_dataset()`` dict of the same synthetic episodes, so no D4RL is needed.
* ``lerobot/DiffusionPolicy``: lerobot's ``DiffusionPolicy`` in a separate venv (``scripts/lerobot_venv.sh``),
  timed by this same file run as a script in that venv (``--lerobot-child``), one plan per request so its plans
  interleave with the others; see ``LerobotSession`` for its config and ``_torchvision_import_shim`` for why it
  needs a shim. Absent venv: ``{"peer": "lerobot", "status": "not installed", "why": ...}``.

The pipeline cannot run as-is at our settings, hence ``ValueGuidedPlanner`` (a subclass that keeps
``run_diffusion`` -- the denoising loop and the value guidance, i.e. everything that costs -- untouched and only
re-implements the 20-line ``__call__``): (1) at ``batch_size=1`` its ``y.argsort(0).squeeze()`` is a 0-d index, so
``x[sorted_idx]`` drops the batch axis and ``[:, :, :action_dim]`` raises IndexError; (2) with
``n_guide_steps=0`` ``y`` is None and ``y.argsort`` raises AttributeError (the code after it means to pick a
random sample then); (3) it returns only the first action, the adapter can also return the whole (B, H, A) plan.
``register_modules`` also needs an env object whose class has a ``__module__`` (a ``SimpleNamespace`` fails).

Timing: warm-up calls untimed, then ``repeats`` rounds, each round one call of every row in turn, lerobot's
included (interleaved, so a change of background load hits all rows alike); median and IQR per row; tqdm output of the
pipeline (and anything else on stderr) is swallowed during the timed calls. ``cpu_per_wall`` per row (process CPU
time / wall time of its timed calls) is ~threads when the cores were ours and less when shared. Ratios:
``ours_ms / peer_ms`` for the matching pairs (guided/guided, unguided/unguided; the issue's target: <= 0.5).
"""
from __future__ import annotations

# Only the standard library at module level: this file also runs as a script in the lerobot venv.
import argparse
import contextlib
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_TASK = "door_open90"
DEFAULT_LEROBOT_VENV = Path(os.environ.get("DEXBENCH_LEROBOT_VENV",
                                           Path.home() / ".cache" / "dexbench" / "lerobot-venv"))
TARGET_RATIO = 0.5  # the issue: our plan at most half of each peer's

# the paper-size planner (bench.presets "paper")
OURS_MODEL = {"dim": 32, "dim_mults": (1, 2, 4, 8), "horizon": 32, "n_diffusion_steps": 20}
# the diffusers hopper checkpoint's UNet1DModel / value function (= Diffuser's temporal U-Net at dim 32)
DIFFUSERS_CHANNELS = (32, 64, 128, 256)
# lerobot DiffusionPolicy widths: its default, and one whose widest level matches ours (256)
LEROBOT_DOWN_DIMS = {"default": (512, 1024, 2048), "width256": (64, 128, 256)}

# Why lerobot may be missing (found when scripts/lerobot_venv.sh was written; see that script).
LEROBOT_INSTALL_NOTES = (
    "lerobot 0.3.3-0.4.3 require torch<2.8 and 0.4.4 requires torch<2.11 and diffusers<0.36, so none of them "
    "installs beside our torch 2.13.0 / diffusers 0.43.0; lerobot 0.3.2 (torch>=2.2.1, diffusers>=0.27.2, no upper "
    "bound) resolves with both, but the only torchvision for torch 2.13 on the registry is 0.28.0+cu130 (a CUDA 13 "
    "build) whose C extension cannot load against the CPU torch wheel (libtorch_cuda.so missing), and its "
    "_meta_registrations registers a fake kernel for torchvision::nms without checking that the extension loaded, "
    "so `import torchvision` (which lerobot does unconditionally) raises 'operator torchvision::nms does not exist'."
    " Run scripts/lerobot_venv.sh to create the venv; the timing child works around the torchvision import (see "
    "bench.peers._torchvision_import_shim).")


# ---------------------------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------------------------
def _median_iqr(xs: list[float]) -> tuple[float | None, float | None]:
    if not xs:
        return None, None
    if len(xs) < 2:
        return float(xs[0]), 0.0
    q = statistics.quantiles(xs, n=4, method="inclusive")
    return float(statistics.median(xs)), float(q[2] - q[0])


def _load1() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def _count(module) -> int:
    return int(sum(p.numel() for p in module.parameters()))


class _Timer:
    """Per-row timings: wall ms per call, and process CPU / wall over the timed calls."""

    def __init__(self):
        self.ms: list[float] = []
        self.wall = 0.0
        self.cpu = 0.0

    def run(self, fn, *, timed: bool):
        sink = io.StringIO()
        c0, t0 = time.process_time(), time.perf_counter()
        with contextlib.redirect_stderr(sink):
            out = fn()
        t1, c1 = time.perf_counter(), time.process_time()
        if timed:
            self.ms.append((t1 - t0) * 1000.0)
            self.wall += t1 - t0
            self.cpu += c1 - c0
        return out

    def summary(self) -> dict:
        med, iqr = _median_iqr(self.ms)
        return {"plan_ms_median": med, "plan_ms_iqr": iqr, "plan_ms_min": min(self.ms) if self.ms else None,
                "plan_ms_all": [round(x, 3) for x in self.ms], "repeats": len(self.ms),
                "cpu_per_wall": (self.cpu / self.wall) if self.wall > 0 else None}


# ---------------------------------------------------------------------------------------------------------------
# (b) diffusers' ValueGuidedRLPipeline
# ---------------------------------------------------------------------------------------------------------------
class _Space:
    def __init__(self, n: int):
        self.shape = (int(n),)


class PeerEnv:
    """What ``ValueGuidedRLPipeline`` reads from its gym env: ``observation_space.shape``, ``action_space.shape``
    and ``get_dataset()`` (D4RL's dict; the pipeline normalises with its ``observations`` / ``actions`` arrays'
    global mean and std)."""

    def __init__(self, observations, actions):
        import numpy as np

        self._data = {"observations": np.asarray(observations, dtype=np.float32),
                      "actions": np.asarray(actions, dtype=np.float32)}
        self.observation_space = _Space(self._data["observations"].shape[1])
        self.action_space = _Space(self._data["actions"].shape[1])

    def get_dataset(self) -> dict:
        return self._data


def _value_guided_planner_class():
    import numpy as np
    from diffusers.experimental import ValueGuidedRLPipeline
    from diffusers.utils.torch_utils import randn_tensor

    class ValueGuidedPlanner(ValueGuidedRLPipeline):
        """``ValueGuidedRLPipeline`` with a ``__call__`` that works at batch 1 and with ``n_guide_steps=0`` and can
        return the whole plan. ``run_diffusion`` (denoising + value guidance) is the parent's, unchanged."""

        def __call__(self, obs, batch_size=64, planning_horizon=32, n_guide_steps=2, scale=0.1,
                     return_plan=False):
            # as the parent: normalise, batch, inpaint the current state at t = 0, diffuse
            obs = self.normalize(obs, "observations")
            obs = obs[None].repeat(batch_size, axis=0)
            conditions = {0: self.to_torch(obs)}
            shape = (batch_size, planning_horizon, self.state_dim + self.action_dim)
            x1 = randn_tensor(shape, device=self.unet.device)
            x = self.reset_x0(x1, conditions, self.action_dim)
            x = self.to_torch(x)
            x, y = self.run_diffusion(x, conditions, n_guide_steps, scale)
            if y is not None:  # sort by value; reshape(-1), not squeeze(), keeps the batch axis at batch 1
                x = x[y.argsort(0, descending=True).reshape(-1)]
                selected = 0
            else:  # the parent's intent without value guiding: a random sample
                selected = int(np.random.randint(0, batch_size))
            actions = x[:, :, : self.action_dim].detach().cpu().numpy()
            plan = self.de_normalize(actions, key="actions")
            return plan if return_plan else plan[selected, 0]

    return ValueGuidedPlanner


def diffusers_unet_configs(transition_dim: int, channels=DIFFUSERS_CHANNELS) -> tuple[dict, dict]:
    """(denoiser, value function) ``UNet1DModel`` kwargs: the diffusers hopper hor32 checkpoint's configs (from
    diffusers' scripts/convert_models_diffuser_to_diffusers.py) with ``in/out_channels = transition_dim`` and
    ``block_out_channels = channels``."""
    n = len(channels)
    common = dict(in_channels=transition_dim, out_channels=transition_dim, block_out_channels=tuple(channels),
                  down_block_types=("DownResnetBlock1D",) * n, layers_per_block=1, use_timestep_embedding=True,
                  norm_num_groups=8, extra_in_channels=0, time_embedding_type="positional", flip_sin_to_cos=False,
                  freq_shift=1, sample_size=65536, act_fn="mish")
    unet = dict(common, up_block_types=("UpResnetBlock1D",) * (n - 1), mid_block_type="MidResTemporalBlock1D",
                out_block_type="OutConv1DBlock", downsample_each_block=False)
    value = dict(common, up_block_types=(), mid_block_type="ValueFunctionMidBlock1D", out_block_type="ValueFunction",
                 downsample_each_block=True)
    return unet, value


def build_diffusers_pipeline(observations, actions, *, steps: int, channels=DIFFUSERS_CHANNELS, seed: int = 0,
                             device: str = "cpu"):
    """A random-init ``ValueGuidedPlanner`` (the pipeline + adapter) over ``[a, s]`` transitions of the dims of
    ``actions`` / ``observations`` ((N, A) / (N, S) arrays: the fake env's dataset)."""
    import torch
    from diffusers import DDPMScheduler, UNet1DModel

    transition_dim = int(observations.shape[1] + actions.shape[1])
    unet_cfg, value_cfg = diffusers_unet_configs(transition_dim, channels)
    torch.manual_seed(seed)
    unet = UNet1DModel(**unet_cfg)
    value_function = UNet1DModel(**value_cfg)
    # x0 prediction as Diffuser (and ours); fixed_small_log so that the pipeline's exp(0.5 * _get_variance(t)) is
    # the posterior std; no clipping of the Gaussian-normalised sample.
    scheduler = DDPMScheduler(num_train_timesteps=int(steps), beta_schedule="squaredcos_cap_v2", clip_sample=False,
                              variance_type="fixed_small_log", prediction_type="sample")
    pipe = _value_guided_planner_class()(value_function=value_function, unet=unet, scheduler=scheduler,
                                         env=PeerEnv(observations, actions))
    pipe.to(device)
    for m in (pipe.unet, pipe.value_function):
        m.eval()
    return pipe


# ---------------------------------------------------------------------------------------------------------------
# (c) lerobot, through a child process in its own venv
# ---------------------------------------------------------------------------------------------------------------
def _torchvision_import_shim() -> None:
    """Let ``import torchvision`` succeed when its C extension cannot load (the registry's torchvision 0.28.0 is a
    CUDA build; the venv's torch is the CPU wheel): torchvision 0.28's ``_meta_registrations`` calls
    ``torch.library.register_fake("torchvision::nms")`` unguarded, while its other meta kernels check
    ``extension._has_ops()``. Skip fake registrations of torchvision ops that do not exist; nothing else changes
    (DiffusionPolicy on state inputs calls no torchvision op)."""
    import torch
    import torch.library

    orig = torch.library.register_fake

    def guarded(op, *args, **kwargs):
        if isinstance(op, str) and op.startswith("torchvision::"):
            try:
                torch._C._dispatch_find_schema_or_throw(op, "")
            except Exception:  # noqa: BLE001 - the op is not defined: its fake kernel is moot
                return lambda fn: fn
        return orig(op, *args, **kwargs)

    torch.library.register_fake = guarded


def _lerobot_child(spec: dict, proto_in, proto_out) -> None:
    """Runs inside the lerobot venv, driven line by line by ``LerobotSession``: builds one ``DiffusionPolicy`` per
    width variant, runs the warm-up, answers ``ready``; then each ``plan NAME`` line runs one timed plan and
    answers its wall ms and CPU s; ``done`` answers the records (params, config, shapes) and ends."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import importlib

    import torch

    torch.set_num_threads(int(spec["threads"]))
    shim = False
    try:
        importlib.import_module("torchvision")
    except RuntimeError:  # "operator torchvision::nms does not exist": see _torchvision_import_shim
        for k in [k for k in sys.modules if k == "torchvision" or k.startswith("torchvision.")]:
            del sys.modules[k]
        _torchvision_import_shim()
        shim = True
        importlib.import_module("torchvision")
    from importlib.metadata import version

    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    S, G, A = int(spec["state_dim"]), int(spec["env_state_dim"]), int(spec["action_dim"])
    H, K, B = int(spec["horizon"]), int(spec["steps"]), int(spec["batch"])
    dev = torch.device(spec["device"])

    def t(x):
        return torch.as_tensor(x, dtype=torch.float32)

    def send(obj):
        proto_out.write(json.dumps(obj) + "\n")
        proto_out.flush()

    stats = {k: {s: t(v) for s, v in d.items()} for k, d in spec["stats"].items()}
    obs = t(spec["obs"]).to(dev).expand(B, S).contiguous()
    env_state = t(spec["env_state"]).to(dev).expand(B, G).contiguous()
    versions = {"python": platform.python_version()}
    for pkg in ("torch", "torchvision", "diffusers", "lerobot", "numpy"):
        try:
            versions[pkg] = version(pkg)
        except Exception:  # noqa: BLE001
            pass
    policies, info, timers, shapes = {}, {}, {}, {}
    for name, down_dims in spec["down_dims"].items():
        torch.manual_seed(int(spec["seed"]))
        cfg = DiffusionConfig(
            n_obs_steps=1, horizon=H, n_action_steps=H, down_dims=tuple(down_dims),
            noise_scheduler_type="DDPM", num_train_timesteps=K, num_inference_steps=K, device=spec["device"],
            input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(S,)),
                            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(G,))},
            output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(A,))},
            normalization_mapping={"VISUAL": NormalizationMode.MEAN_STD, "STATE": NormalizationMode.MIN_MAX,
                                   "ENV": NormalizationMode.MIN_MAX, "ACTION": NormalizationMode.MIN_MAX},
        )
        policies[name] = DiffusionPolicy(cfg, dataset_stats=stats).to(dev).eval()
        timers[name] = _Timer()
        info[name] = {
            "params": {"total": _count(policies[name]), "denoiser": _count(policies[name].diffusion.unet)},
            "config": {"n_obs_steps": 1, "horizon": H, "n_action_steps": H, "down_dims": list(down_dims),
                       "kernel_size": cfg.kernel_size, "n_groups": cfg.n_groups,
                       "diffusion_step_embed_dim": cfg.diffusion_step_embed_dim,
                       "use_film_scale_modulation": cfg.use_film_scale_modulation,
                       "noise_scheduler_type": "DDPM", "num_train_timesteps": K, "num_inference_steps": K,
                       "prediction_type": cfg.prediction_type, "beta_schedule": cfg.beta_schedule,
                       "clip_sample": cfg.clip_sample, "normalization": "min_max (state, env state, action)"}}
    batch = {"observation.state": obs, "observation.environment_state": env_state}

    def plan(name):
        policy = policies[name]
        policy.reset()  # empty action queue: select_action runs one full diffusion (a plan) and pops action 0
        a = policy.select_action(dict(batch))
        return [int(a.shape[0]), 1 + len(policy._queues["action"]), int(a.shape[1])]

    for _ in range(int(spec["warmup"])):
        for name in policies:
            timers[name].run(lambda: plan(name), timed=False)
    send({"ready": list(policies), "versions": versions, "torch_threads": torch.get_num_threads(),
          "torchvision_shim": shim})
    for line in proto_in:
        cmd = line.split()
        if not cmd:
            continue
        if cmd[0] == "plan":
            name = cmd[1]
            shapes[name] = timers[name].run(lambda: plan(name), timed=True)
            send({"ms": timers[name].ms[-1]})
        elif cmd[0] == "done":
            break
    send({"records": [{"name": n, **info[n], **timers[n].summary(), "actions_shape": shapes.get(n)}
                      for n in policies]})


class LerobotSession:
    """lerobot ``DiffusionPolicy`` rows, timed by a child process in the lerobot venv (this file run as a script
    there) that the caller drives one plan at a time, so its plans interleave with the in-process rows.

    Config: action diffusion over ``horizon`` actions (lerobot diffuses the action sequence only, conditioned by
    FiLM on the observation), ``n_obs_steps=1`` (our planners condition on the current state),
    ``n_action_steps=horizon``, ``observation.state`` = the 39-dim state, ``observation.environment_state`` = the
    goal vector (DiffusionConfig needs an image or an env state), DDPM with ``num_train_timesteps =
    num_inference_steps = steps``, lerobot's defaults otherwise (kernel 5, 8 groups, step embedding 128, FiLM
    scale modulation); random init; min/max normalisation stats of the synthetic episodes. One plan =
    ``policy.reset(); policy.select_action(batch)`` (normalise, one ``generate_actions`` over the horizon,
    unnormalise, queue the chunk), timed inside the child (the pipe round trip is not counted).

    ``status`` is "ok" after ``start()``, else "not installed" / "error" with ``why``."""

    def __init__(self, venv: Path | None, *, obs, goal, stats: dict, horizon: int, steps: int, batch: int,
                 warmup: int, threads: int, device: str, seed: int, down_dims: dict | None = None,
                 timeout_s: float = 900.0):
        self.venv = None if venv is None else Path(venv)
        self.base = {"peer": "lerobot", "model": "lerobot DiffusionPolicy", "horizon": horizon, "steps": steps,
                     "batch": batch, "threads": threads, "device": device, "variant": "unguided"}
        self.spec = {"state_dim": len(obs), "env_state_dim": len(goal), "action_dim": len(stats["action"]["min"]),
                     "horizon": horizon, "steps": steps, "batch": batch, "warmup": warmup, "threads": threads,
                     "device": device, "seed": seed, "obs": [float(x) for x in obs],
                     "env_state": [float(x) for x in goal], "stats": stats,
                     "down_dims": {k: list(v) for k, v in (down_dims or LEROBOT_DOWN_DIMS).items()}}
        self.timeout_s = timeout_s
        self.names: list[str] = []
        self.proc = None
        self.ready: dict = {}
        self.status, self.why = "not started", None
        self._err = None
        self._load0 = None

    def start(self) -> bool:
        import tempfile

        py = None if self.venv is None else self.venv / "bin" / "python"
        if py is None or not py.exists():
            self.status = "not installed"
            self.why = (f"no lerobot venv at {self.venv} (create it with scripts/lerobot_venv.sh). "
                        + LEROBOT_INSTALL_NOTES)
            return False
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
        env.update(OMP_NUM_THREADS=str(self.spec["threads"]), MKL_NUM_THREADS=str(self.spec["threads"]),
                   HF_HUB_OFFLINE="1", WANDB_MODE="disabled", TQDM_DISABLE="1")
        self._err = tempfile.TemporaryFile(mode="w+")
        self._load0 = _load1()
        self.proc = subprocess.Popen([str(py), str(Path(__file__).resolve()), "--lerobot-child"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._err, text=True,
                                     env=env, cwd=str(self.venv), bufsize=1)
        self._send(json.dumps(self.spec))
        msg = self._recv()
        if msg is None or "ready" not in msg:
            return False
        self.ready = msg
        self.names = list(msg["ready"])
        self.status = "ok"
        return True

    def _send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def _recv(self) -> dict | None:
        import select

        ready, _, _ = select.select([self.proc.stdout], [], [], self.timeout_s)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            self._fail("no answer from the timing child" + ("" if ready else f" within {self.timeout_s:.0f} s"))
            return None
        return json.loads(line)

    def _fail(self, what: str) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        tail = ""
        if self._err is not None:
            self._err.seek(0)
            tail = self._err.read().strip()[-1500:]
        rc = None if self.proc is None else self.proc.returncode
        self.status, self.why = "error", f"{what} (exit {rc}): {tail}"

    def plan(self, name: str) -> float | None:
        """One timed plan of variant ``name`` in the child; its wall ms (None after a failure)."""
        if self.status != "ok":
            return None
        self._send(f"plan {name}")
        msg = self._recv()
        return None if msg is None else msg["ms"]

    def finish(self) -> list[dict]:
        """The records (one per variant), or one status record saying why there are none."""
        recs = None
        if self.status == "ok":
            self._send("done")
            msg = self._recv()
            if msg is not None:
                recs = msg["records"]
                self.proc.wait(timeout=60)
        if self._err is not None:
            self._err.close()
        if recs is None:
            return [{**self.base, "id": "lerobot/DiffusionPolicy", "status": self.status, "why": self.why,
                     "plan_ms_median": None}]
        out = []
        for rec in recs:
            name = rec.pop("name")
            dd = tuple(rec["config"]["down_dims"])
            notes = [
                f"separate venv and process ({self.venv}), driven one plan at a time so its plans interleave with "
                "the in-process rows; lerobot diffuses the action sequence only "
                f"(transition {self.spec['action_dim']} dims) conditioned on state + env state (goal), so its "
                "transition cannot be 67: same horizon, step count and batch",
                "one plan = policy.reset(); policy.select_action(batch) (one generate_actions over the horizon)",
                f"down_dims {list(dd)}: " + ("lerobot's default" if name == "default" else
                                              "widest level 256 like ours" if name == "width256" else name),
            ]
            if self.ready.get("torchvision_shim"):
                notes.append("torchvision 0.28.0+cu130 cannot load its C ops on the CPU torch wheel; imported with "
                             "bench.peers._torchvision_import_shim (skips the unguarded fake registration of "
                             "torchvision::nms); a state-only DiffusionPolicy uses no torchvision op")
            out.append({**self.base, "id": f"lerobot/DiffusionPolicy[{name}]", "status": "ok",
                        "model": f"lerobot DiffusionPolicy (ConditionalUnet1D, down_dims {dd})",
                        "transition_dim": self.spec["action_dim"], "params": rec.pop("params"),
                        "config": rec.pop("config"), "versions": self.ready.get("versions"),
                        "torch_threads": self.ready.get("torch_threads"), **rec,
                        "loadavg_1min_start": self._load0, "loadavg_1min_end": _load1(), "notes": notes})
        return out


def lerobot_row(venv: Path | None, *, obs, goal, stats: dict, horizon: int, steps: int, batch: int, repeats: int,
                warmup: int, threads: int, device: str, seed: int, down_dims: dict | None = None,
                timeout_s: float = 900.0) -> list[dict]:
    """lerobot rows alone (not interleaved with anything): ``repeats`` rounds over its variants."""
    s = LerobotSession(venv, obs=obs, goal=goal, stats=stats, horizon=horizon, steps=steps, batch=batch,
                       warmup=warmup, threads=threads, device=device, seed=seed, down_dims=down_dims,
                       timeout_s=timeout_s)
    if s.start():
        for _ in range(repeats):
            for name in s.names:
                s.plan(name)
    return s.finish()


# ---------------------------------------------------------------------------------------------------------------
# the measurement
# ---------------------------------------------------------------------------------------------------------------
def _ours_rows(problem, task, data, obs, goal, *, horizon, steps, batch, model, device, seed) -> list[dict]:
    import torch

    from methods import registry

    rows = []
    variants = [
        ("ours/dexhanddiff", "dexhanddiff", {}, "guided",
         "full guidance: dual-phase composed goal/interaction terms + dynamics-model term (x0 guidance, 1 step)"),
        ("ours/dexhanddiff_unguided", "dexhanddiff", {"guide": "none", "dynamics_guide": False}, "unguided",
         "the same joint [a, s] model without any guidance (guide='none', dynamics_guide=False)"),
        ("ours/noguide", "noguide", {}, "unguided",
         "registered No-guide ablation: state-only diffusion (39 dims) + inverse-dynamics actions"),
    ]
    o = torch.as_tensor(obs, device=device)[None].expand(batch, -1).contiguous()
    g = torch.as_tensor(goal, device=device)[None].expand(batch, -1).contiguous()
    hist = o[:, None]
    for rid, mid, extra, variant, desc in variants:
        torch.manual_seed(seed)
        planner = registry.build_planner(mid, problem, **dict(model), n_diffusion_steps=steps, **extra)
        planner.fit_normalizers(data)
        planner.to(device).eval()
        denoiser = planner.diffusion.model
        counter = [0]

        def call(planner=planner, counter=counter):
            if hasattr(planner, "reset"):
                planner.reset()  # every timed plan is an episode's first (adaptive scales recomputed)
            gen = torch.Generator(device=device).manual_seed(seed + counter[0])
            counter[0] += 1
            plan = planner.plan(o, g, history=hist, sampler="ddpm", steps=steps, generator=gen, horizon=horizon)
            if torch.device(device).type == "cuda":
                torch.cuda.synchronize(device)
            return plan.actions

        cfg = planner.config
        rows.append({
            "id": rid, "peer": "ours", "variant": variant, "call": call,
            "model": f"dexbench {mid} TemporalUnet dim {cfg.dim} mults {tuple(cfg.dim_mults)} "
                     f"(channels {tuple(cfg.dim * m for m in cfg.dim_mults)})",
            "transition_dim": int(planner.transition_dim),
            "params": {"total": _count(planner), "denoiser": _count(denoiser),
                       "by_child": {n: _count(m) for n, m in planner.named_children() if _count(m) > 0}},
            "config": {"method": mid, **{k: (list(v) if isinstance(v, tuple) else v) for k, v in dict(model).items()},
                       "n_diffusion_steps": steps, **extra, "sampler": "ddpm", "plan_steps": steps,
                       "plan_horizon": horizon, "task": task.id,
                       "guidance_scale": float(problem.guidance_scale if getattr(cfg, "guidance_scale", None) is None
                                               else cfg.guidance_scale)},
            "notes": [desc, "planner.plan(obs, goal, history=obs[:, None], sampler='ddpm', steps=K, horizon=H) as "
                      "bench.evaluate._call_plan; planner.reset() before each call; untrained weights"],
        })
    return rows


def _diffusers_rows(data, obs, *, horizon, steps, batch, channels, device, seed) -> list[dict]:
    import numpy as np

    observations = np.concatenate([np.asarray(x, dtype=np.float32) for x in data.observations])
    actions = np.concatenate([np.asarray(x, dtype=np.float32) for x in data.actions])
    pipe = build_diffusers_pipeline(observations, actions, steps=steps, channels=channels, seed=seed, device=device)
    params = {"total": _count(pipe.unet) + _count(pipe.value_function), "denoiser": _count(pipe.unet),
              "value_function": _count(pipe.value_function)}
    unet_cfg, value_cfg = diffusers_unet_configs(observations.shape[1] + actions.shape[1], channels)
    paper = tuple(channels) == DIFFUSERS_CHANNELS
    model = (f"diffusers ValueGuidedRLPipeline: UNet1DModel block_out_channels {tuple(channels)} + UNet1DModel "
             f"value function" + (" (the diffusers hopper hor32 / Diffuser-paper configuration)" if paper else ""))
    obs64 = np.asarray(obs, dtype=np.float64)
    rows = []
    for rid, variant, n_guide in (("diffusers/ValueGuidedRLPipeline", "guided", 2),
                                  ("diffusers/ValueGuidedRLPipeline_unguided", "unguided", 0)):
        def call(n_guide=n_guide):
            return pipe(obs64, batch_size=batch, planning_horizon=horizon, n_guide_steps=n_guide, scale=0.1,
                        return_plan=True)

        rows.append({
            "id": rid, "peer": "diffusers", "variant": variant, "call": call, "model": model,
            "transition_dim": int(observations.shape[1] + actions.shape[1]), "params": dict(params),
            "config": {"unet": _jsonable(unet_cfg), "value_function": _jsonable(value_cfg),
                       "scheduler": {k: _jsonable(v) for k, v in dict(pipe.scheduler.config).items()
                                     if not k.startswith("_")},
                       "n_guide_steps": n_guide, "scale": 0.1, "planning_horizon": horizon, "batch_size": batch,
                       "num_inference_steps": steps},
            "notes": [
                ("pipeline defaults n_guide_steps=2, scale=0.1: per denoising step 2 value-function forward + "
                 "backward passes, then 1 denoiser forward" if n_guide else
                 "n_guide_steps=0: denoiser forward only (the pipeline skips value guidance; random sample pick)"),
                "bench.peers.ValueGuidedPlanner: the pipeline with __call__ fixed for batch 1 / n_guide_steps=0 "
                "(run_diffusion unchanged); random init; PeerEnv fake env with the synthetic episodes as dataset",
                "the value-function branch is counted in params of both rows (the unguided row never calls it)",
            ],
        })
    return rows


def _jsonable(v):
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if hasattr(v, "tolist"):
        return v.tolist()
    return v


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("torch", "diffusers", "numpy", "dexbench"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    return out


RATIO_PAIRS = (  # (ours id, peer id prefix): the comparisons the issue asks for
    ("ours/dexhanddiff", "diffusers/ValueGuidedRLPipeline"),
    ("ours/dexhanddiff_unguided", "diffusers/ValueGuidedRLPipeline_unguided"),
    ("ours/dexhanddiff_unguided", "lerobot/DiffusionPolicy"),
    ("ours/dexhanddiff", "lerobot/DiffusionPolicy"),
)


def add_ratios(records: list[dict]) -> list[dict]:
    """``ratio_ours_over_peer`` on each peer record (its matching ours row: guided for a guided peer, unguided
    otherwise; lerobot has no guidance), ``ratios`` (every ours row / this row) and the list of comparisons."""
    by_id = {r["id"]: r for r in records}
    ours = [r for r in records if r["peer"] == "ours" and r.get("plan_ms_median")]
    comps = []
    for r in records:
        if r["peer"] == "ours":
            continue
        ms = r.get("plan_ms_median")
        r["ratios"] = {f"{o['id']}/this": (o["plan_ms_median"] / ms) if ms else None for o in ours}
        match = "ours/dexhanddiff" if r.get("variant") == "guided" else "ours/dexhanddiff_unguided"
        r["ratio_ours_over_peer"] = r["ratios"].get(f"{match}/this")
        r["ratio_ours_id"] = match
        r["meets_target"] = None if r["ratio_ours_over_peer"] is None else r["ratio_ours_over_peer"] <= TARGET_RATIO
    for oid, prefix in RATIO_PAIRS:
        o = by_id.get(oid)
        for r in records:
            if r["id"] == prefix or (prefix.startswith("lerobot/") and r["id"].startswith(prefix + "[")):
                ratio = (o["plan_ms_median"] / r["plan_ms_median"]) if o and o.get("plan_ms_median") and \
                    r.get("plan_ms_median") else None
                comps.append({"ours": oid, "peer": r["id"], "ratio": ratio, "target": TARGET_RATIO,
                              "meets_target": None if ratio is None else ratio <= TARGET_RATIO})
    return comps


def measure_peers(horizon: int = 8, transition_dim: int = 67, steps: int = 20, batch: int = 1, repeats: int = 20,
                  threads: int = 1, device: str = "cpu", *, warmup: int = 2, task: str = DEFAULT_TASK,
                  ours_model: dict | None = None, diffusers_channels=DIFFUSERS_CHANNELS,
                  lerobot_venv: str | Path | None = DEFAULT_LEROBOT_VENV, lerobot_down_dims: dict | None = None,
                  episodes: int = 8, episode_len: int = 60, seed: int = 0, comparisons: list | None = None
                  ) -> list[dict]:
    """Median wall ms per plan of ours and the peers (see the module docstring); one record per row.

    ``ours_model`` overrides the planner size (default ``OURS_MODEL``, the paper's; its ``n_diffusion_steps`` is
    always ``steps``); ``diffusers_channels`` the pipeline's ``block_out_channels``; ``lerobot_venv=None`` skips
    lerobot (reported as not installed), ``lerobot_down_dims`` its width variants. ``transition_dim`` must be the
    task's ``action_dim + obs_dim`` (67 for door); it is checked, not chosen. If ``comparisons`` is a list, the
    ours/peer ratio pairs are appended to it."""
    import torch

    from bench.problem import planning_problem
    from bench.profile_methods import reset_state, synthetic_episodes
    from bench.tasks import get_task

    if min(horizon, steps, batch, repeats, threads) <= 0 or warmup < 0:
        raise ValueError("horizon, steps, batch, repeats and threads must be positive, warmup >= 0")
    torch.set_num_threads(int(threads))
    tsk = get_task(task)
    problem = planning_problem(tsk)
    if problem.action_dim + problem.obs_dim != transition_dim:
        raise ValueError(f"task {task}: transition is {problem.action_dim} actions + {problem.obs_dim} states = "
                         f"{problem.action_dim + problem.obs_dim} dims, not {transition_dim}")
    dev = torch.device(device)
    obs, goal = reset_state(tsk, seed=0)
    data = synthetic_episodes(tsk, problem, obs, episodes, episode_len, seed)
    model = dict(OURS_MODEL if ours_model is None else ours_model)
    model.pop("n_diffusion_steps", None)

    load_start = _load1()
    # the lerobot child first: its imports and model builds take seconds and should not overlap our timings
    lerobot = LerobotSession(None if lerobot_venv is None else Path(lerobot_venv), obs=obs, goal=goal,
                             stats=_lerobot_stats(data, goal), horizon=horizon, steps=steps, batch=batch,
                             warmup=warmup, threads=threads, device=device, seed=seed, down_dims=lerobot_down_dims)
    lerobot.start()
    rows = _ours_rows(problem, tsk, data, obs, goal, horizon=horizon, steps=steps, batch=batch, model=model,
                      device=dev, seed=seed)
    rows += _diffusers_rows(data, obs, horizon=horizon, steps=steps, batch=batch, channels=diffusers_channels,
                            device=device, seed=seed)
    timers = {r["id"]: _Timer() for r in rows}
    shapes = {}
    for _ in range(warmup):
        for r in rows:
            timers[r["id"]].run(r["call"], timed=False)
    for _ in range(repeats):  # interleaved rounds: one plan of every row, lerobot's included
        for r in rows:
            out = timers[r["id"]].run(r["call"], timed=True)
            shapes[r["id"]] = [int(s) for s in out.shape]
        for name in lerobot.names:
            lerobot.plan(name)
    load_end = _load1()
    vers = _versions()
    records = []
    for r in rows:
        rid = r["id"]
        r = {k: v for k, v in r.items() if k not in ("call", "id")}
        records.append({
            "id": rid, "peer": r.pop("peer"), "variant": r.pop("variant"), "status": "ok",
            "model": r.pop("model"), "params": r.pop("params"), "horizon": horizon,
            "transition_dim": r.pop("transition_dim"), "steps": steps, "batch": batch, **timers[rid].summary(),
            "threads": threads, "torch_threads": torch.get_num_threads(), "device": device, "versions": vers,
            "actions_shape": shapes.get(rid), "loadavg_1min_start": load_start, "loadavg_1min_end": load_end, **r,
        })
    for r in lerobot.finish():
        for key in ("transition_dim", "params", "plan_ms_iqr", "versions"):
            r.setdefault(key, None)
        r.setdefault("notes", [])
        records.append(r)
    comps = add_ratios(records)
    if comparisons is not None:
        comparisons.extend(comps)
    return records


def _lerobot_stats(data, goal) -> dict:
    import numpy as np

    s = np.concatenate([np.asarray(x, dtype=np.float64) for x in data.observations])
    a = np.concatenate([np.asarray(x, dtype=np.float64) for x in data.actions])
    g = np.stack([np.asarray(x, dtype=np.float64) for x in data.goals]) if data.goals is not None else None
    if g is None or g.ndim != 2:
        g = np.asarray(goal, dtype=np.float64)[None]

    def st(x):
        lo, hi = x.min(0), x.max(0)
        hi = np.where(hi - lo < 1e-6, lo + 1.0, hi)  # lerobot min/max divides by (max - min)
        return {"min": lo.tolist(), "max": hi.tolist(), "mean": x.mean(0).tolist(),
                "std": (x.std(0) + 1e-6).tolist()}

    return {"observation.state": st(s), "observation.environment_state": st(g), "action": st(a)}


# ---------------------------------------------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------------------------------------------
def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def format_table(records: list[dict]) -> str:
    head = (f"{'row':<44} {'trans':>5} {'params':>10} {'ms median':>10} {'IQR':>7} {'cpu/wall':>8} "
            f"{'ours/peer':>9}  note")
    lines = [head, "-" * len(head)]
    for r in records:
        p = r.get("params") or {}
        note = ""
        if r.get("status") not in (None, "ok"):
            note = f"{r['status']}: {r.get('why', '')[:70]}"
        elif r["peer"] != "ours" and r.get("ratio_ours_over_peer") is not None:
            note = f"vs {r['ratio_ours_id']} (target <= {TARGET_RATIO}: {'met' if r['meets_target'] else 'NOT met'})"
        lines.append(f"{r['id']:<44} {_fmt(r.get('transition_dim'), 'd'):>5} {_fmt(p.get('total'), ',d'):>10} "
                     f"{_fmt(r.get('plan_ms_median'), '.1f'):>10} {_fmt(r.get('plan_ms_iqr'), '.1f'):>7} "
                     f"{_fmt(r.get('cpu_per_wall'), '.2f'):>8} {_fmt(r.get('ratio_ours_over_peer'), '.3f'):>9}  "
                     f"{note}".rstrip())
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bench.peers", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", default="results/benchmarks/peers_cpu.json", help="output JSON path")
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--transition-dim", type=int, default=67)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--task", default=DEFAULT_TASK)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lerobot-venv", default=str(DEFAULT_LEROBOT_VENV))
    p.add_argument("--no-lerobot", action="store_true", help="skip lerobot (reported as not installed)")
    p.add_argument("--lerobot-child", action="store_true", help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    argv_list = list(sys.argv[1:] if argv is None else argv)
    a = _parser().parse_args(argv_list)
    if a.lerobot_child:  # inside the lerobot venv, driven by LerobotSession over stdin / stdout
        here = Path(__file__).resolve().parent  # run as a script: bench/ itself must not shadow other modules
        sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != here]
        sys.stdout.flush()
        proto_out = os.fdopen(os.dup(1), "w")
        os.dup2(2, 1)  # anything the libraries print (Python or C) goes to stderr, off the protocol
        sys.stdout = sys.stderr
        spec = json.loads(sys.stdin.readline())
        _lerobot_child(spec, sys.stdin, proto_out)
        return 0
    from bench.profile_methods import git_info, other_processes

    t0 = time.perf_counter()
    load_before, procs_before = _load1(), other_processes()
    comps: list[dict] = []
    records = measure_peers(a.horizon, a.transition_dim, a.steps, a.batch, a.repeats, a.threads, a.device,
                            warmup=a.warmup, task=a.task, seed=a.seed,
                            lerobot_venv=None if a.no_lerobot else a.lerobot_venv, comparisons=comps)
    table = format_table(records)
    record = {
        "kind": "dexbench.peers", "format_version": 1,
        "created_utc": __import__("datetime").datetime.now(__import__("datetime").timezone.utc)
        .isoformat(timespec="seconds"),
        "command_line": " ".join(["python", "-m", "bench.peers", *argv_list]),
        "git": git_info(),
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "nproc": os.cpu_count(), "device": a.device},
        "settings": {"horizon": a.horizon, "transition_dim": a.transition_dim, "steps": a.steps, "batch": a.batch,
                     "repeats": a.repeats, "warmup": a.warmup, "threads": a.threads, "task": a.task,
                     "seed": a.seed, "target_ratio": TARGET_RATIO},
        "load": {"loadavg_1min_before": load_before, "loadavg_1min_after": _load1(),
                 "busy_processes_before": procs_before, "busy_processes_after": other_processes()},
        "comparisons": comps, "records": records, "table": table.splitlines(),
        "notes": [
            "Untrained (random-init) weights everywhere: latency only.",
            "Rows are timed in interleaved rounds (one plan of each row per round, lerobot's in its child process "
            "included) after warm-up; cpu_per_wall per row says how much of a core each got (1.0 = a whole core "
            "at threads=1).",
            "ratio = ours plan_ms_median / peer plan_ms_median; the issue's target is <= 0.5.",
        ],
        "wall_s": time.perf_counter() - t0,
    }
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=1, allow_nan=False, default=str))
    os.replace(tmp, out)
    print(table)
    print(f"load avg 1 min before {_fmt(load_before, '.2f')}, after {_fmt(record['load']['loadavg_1min_after'], '.2f')}"
          f"; {record['wall_s']:.0f} s; json: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
