"""Planning latency of our planner next to its peers, in one run: same horizon, transition size and step count.

    python -m bench.perf.peers --json results/benchmarks/peers_cpu.json [--horizon 8] [--steps 20] [--repeats 20]
        [--threads 1] [--device cpu] [--lerobot-venv DIR | --no-lerobot]

Rows (batch 1, untrained random-init weights: costs, not quality; DDPM with ``steps`` denoising steps everywhere):

* ``ours/dexhanddiff``: ``registry.build_planner("dexhanddiff", planning_problem(door_open90), dim=32,
  dim_mults=(1, 2, 4, 8), horizon=32, n_diffusion_steps=20)`` (the paper size) -> ``planner.plan(obs, goal,
  history, sampler="ddpm", steps=K, horizon=H)`` as ``bench.evaluation._call_plan`` calls it, with the full
  dual-phase guidance and the dynamics-model term. ``ours/dexhanddiff_unguided``: the same model (same 67-dim
  joint transition, same weights) with ``guide="none", dynamics_guide=False``: the apples-to-apples row for an
  unguided peer. ``ours/noguide``: the registered No-guide ablation (state-only 39-dim diffusion + inverse
  dynamics). Normalisers are fitted on synthetic episodes (``bench.perf.profile_methods.synthetic_episodes``); obs and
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
  timed by ``bench/perf/peers_lerobot.py`` run as a script in that venv (``--lerobot-child``), one plan per request so its plans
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

# Only the standard library (and bench.perf.peers_lerobot, likewise) at module level: importing this is cheap.
import argparse
import sys
import time
from pathlib import Path

from bench.perf.peers_lerobot import DEFAULT_LEROBOT_VENV, LerobotSession, _count, _lerobot_stats, _Timer
from bench.perf.peers_lerobot import lerobot_row  # noqa: F401  (the lerobot rows alone; tests use it)
from bench.perf.common import fmt, text_table
from methods.provenance import REPO, load1, machine, package_versions, write_record

DEFAULT_TASK = "door_open90"
TARGET_RATIO = 0.5  # the issue: our plan at most half of each peer's

# the paper-size planner (bench.presets "paper")
OURS_MODEL = {"dim": 32, "dim_mults": (1, 2, 4, 8), "horizon": 32, "n_diffusion_steps": 20}
# the diffusers hopper checkpoint's UNet1DModel / value function (= Diffuser's temporal U-Net at dim 32)
DIFFUSERS_CHANNELS = (32, 64, 128, 256)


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
# the measurement
# ---------------------------------------------------------------------------------------------------------------
def _ours_rows(problem, task, data, obs, goal, *, horizon, steps, batch, model, device, seed) -> list[dict]:
    import torch

    from methods import registry
    from methods.accel import accelerate, backends

    rows = []
    variants = [
        ("ours/dexhanddiff", "dexhanddiff", {}, "guided",
         "full guidance: dual-phase composed goal/interaction terms + dynamics-model term (x0 guidance, 1 step)"),
        ("ours/dexhanddiff_unguided", "dexhanddiff", {"guide": "none", "dynamics_guide": False}, "unguided",
         "the same joint [a, s] model without any guidance (guide='none', dynamics_guide=False)"),
        ("ours/noguide", "noguide", {}, "unguided",
         "registered No-guide ablation: state-only diffusion (39 dims) + inverse-dynamics actions"),
    ]
    # the same two main rows with the plain eager denoiser (the default is the traced graph, bitwise the same plans)
    # and with the named "gemm" backend (the traced graph with wide convolutions as matrix products; float-rounding
    # equal plans)
    main_rows = variants[:2]
    variants += [(rid + "[eager]", mid, extra, variant, desc + "; eager denoiser")
                 for rid, mid, extra, variant, desc in main_rows]
    variants += [(rid + "[gemm]", mid, extra, variant, desc + "; gemm denoiser backend (named option)")
                 for rid, mid, extra, variant, desc in main_rows]
    o = torch.as_tensor(obs, device=device)[None].expand(batch, -1).contiguous()
    g = torch.as_tensor(goal, device=device)[None].expand(batch, -1).contiguous()
    hist = o[:, None]
    for rid, mid, extra, variant, desc in variants:
        torch.manual_seed(seed)
        planner = registry.build_planner(mid, problem, **dict(model), n_diffusion_steps=steps, **extra)
        planner.fit_normalizers(data)
        planner.to(device).eval()
        backend = rid[rid.index("[") + 1:-1] if rid.endswith("]") else None
        accelerate(planner, denoiser=backend)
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
                       "denoiser_backend": backends(planner)["denoiser"],
                       "guidance_scale": float(problem.guidance_scale if getattr(cfg, "guidance_scale", None) is None
                                               else cfg.guidance_scale)},
            "notes": [desc, "planner.plan(obs, goal, history=obs[:, None], sampler='ddpm', steps=K, horizon=H) as "
                      "bench.evaluation._call_plan; planner.reset() before each call; untrained weights"],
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
                "bench.perf.peers.ValueGuidedPlanner: the pipeline with __call__ fixed for batch 1 / n_guide_steps=0 "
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
    return package_versions(("torch", "diffusers", "numpy", "dexbench"))


RATIO_PAIRS = (  # (ours id, peer id prefix): the comparisons the issue asks for
    ("ours/dexhanddiff", "diffusers/ValueGuidedRLPipeline"),
    ("ours/dexhanddiff_unguided", "diffusers/ValueGuidedRLPipeline_unguided"),
    ("ours/dexhanddiff_unguided", "lerobot/DiffusionPolicy"),
    ("ours/dexhanddiff", "lerobot/DiffusionPolicy"),
    ("ours/dexhanddiff[gemm]", "diffusers/ValueGuidedRLPipeline"),
    ("ours/dexhanddiff_unguided[gemm]", "diffusers/ValueGuidedRLPipeline_unguided"),
    ("ours/dexhanddiff_unguided[gemm]", "lerobot/DiffusionPolicy"),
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
    from bench.perf.profile_methods import reset_state, synthetic_episodes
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

    load_start = load1()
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
    load_end = load1()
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


# ---------------------------------------------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------------------------------------------
PEER_COLUMNS = [("row", "<44"), ("trans", ">5"), ("params", ">10"), ("ms median", ">10"), ("IQR", ">7"),
                ("cpu/wall", ">8"), ("ours/peer", ">9")]


def format_table(records: list[dict]) -> str:
    rows = []
    for r in records:
        p = r.get("params") or {}
        note = ""
        if r.get("status") not in (None, "ok"):
            note = f"{r['status']}: {r.get('why', '')[:70]}"
        elif r["peer"] != "ours" and r.get("ratio_ours_over_peer") is not None:
            note = f"vs {r['ratio_ours_id']} (target <= {TARGET_RATIO}: {'met' if r['meets_target'] else 'NOT met'})"
        rows.append([r["id"], fmt(r.get("transition_dim"), "d"), fmt(p.get("total"), ",d"),
                     fmt(r.get("plan_ms_median"), ".1f"), fmt(r.get("plan_ms_iqr"), ".1f"),
                     fmt(r.get("cpu_per_wall"), ".2f"), fmt(r.get("ratio_ours_over_peer"), ".3f"), note])
    return text_table(PEER_COLUMNS, rows)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bench.perf.peers", description=__doc__.split("\n\n")[0])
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
    return p


def main(argv: list[str] | None = None) -> int:
    argv_list = list(sys.argv[1:] if argv is None else argv)
    a = _parser().parse_args(argv_list)
    from bench.perf.profile_methods import other_processes

    t0 = time.perf_counter()
    load_before, procs_before = load1(), other_processes()
    comps: list[dict] = []
    records = measure_peers(a.horizon, a.transition_dim, a.steps, a.batch, a.repeats, a.threads, a.device,
                            warmup=a.warmup, task=a.task, seed=a.seed,
                            lerobot_venv=None if a.no_lerobot else a.lerobot_venv, comparisons=comps)
    table = format_table(records)
    record = {
        "kind": "dexbench.perf.peers", "format_version": 1,
        "created_utc": __import__("datetime").datetime.now(__import__("datetime").timezone.utc)
        .isoformat(timespec="seconds"),
        "machine": machine(a.device),
        "settings": {"horizon": a.horizon, "transition_dim": a.transition_dim, "steps": a.steps, "batch": a.batch,
                     "repeats": a.repeats, "warmup": a.warmup, "threads": a.threads, "task": a.task,
                     "seed": a.seed, "target_ratio": TARGET_RATIO},
        "load": {"loadavg_1min_before": load_before, "loadavg_1min_after": load1(),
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
    out = write_record(record, a.json, module="bench.perf.peers", argv=argv_list, device=a.device, allow_nan=False)
    print(table)
    print(f"load avg 1 min before {fmt(load_before, '.2f')}, after {fmt(record['load']['loadavg_1min_after'], '.2f')}"
          f"; {record['wall_s']:.0f} s; json: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
