"""Receding-horizon evaluation of a planner on a task's test goals (protocol: docs/protocol.md).

* `tries x seeds` episodes; episode seed `episode_seed(try, seed_index)` (recorded), which seeds the env reset and
  hence the test goal (`TaskEnv`: `goal_rng(seed)`, test side of a half split).
* The `seeds` episodes of one try run as a batch of envs in lock-step (same length, same replanning schedule): at
  each replanning step ONE batched `planner.plan(obs (B,S), goal (B,G), ...)` call plans for all of them; each env
  then executes the first `replan_every` actions of its plan (fewer if the plan is shorter or the episode ends).
* The torch generator of a try is seeded from `generator_seed(try, seeds)`, so a run is reproducible for the same
  (planner, try, number of seeds, sampler, device).
* Ghost-state L2: for every plan with states, at each executed step k >= 1 the distance
  `|| (states[:, k] - s_k) / scale ||_2` between the predicted state and the state the simulator reached after the
  first k executed actions, with `scale` the per-dimension std of the training observations (floored; constant
  dims 1); averaged over the executed steps of a plan, then over an episode's plans.
* Timing: `plan_ms` is the wall time of each batched plan call (for the whole batch); `control_hz` is measured on
  separate batch-1 episode(s): executed actions per wall second, planning and env stepping included, after one
  untimed warm-up plan call.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm.auto import tqdm

from bench.evaluation.protocol import (GOAL_SIDE, TIMING_SEED_OFFSET, EvalConfig, episode_seed, generator_seed,
                                       noise_generator)

@dataclass
class BatchResult:
    records: list[dict]
    plan_calls: int
    plan_ms: list[float]
    wall_s: float
    env_steps: int


def _state(task, obs) -> np.ndarray:
    key = task.layout.obs_key
    return np.asarray(obs[key] if key is not None else obs, dtype=np.float32)


def _call_plan(planner, obs, goal, history, cfg: EvalConfig, generator):
    # Planners with guidance need gradients inside plan(); they manage grad mode themselves.
    return planner.plan(obs, goal, history=history, sampler=cfg.sampler, steps=cfg.steps, generator=generator,
                        horizon=cfg.plan_horizon)


def _role_dims(task, role: str) -> list[int]:
    """State indices of a layout role (empty if the task's layout has no such role)."""
    layout = getattr(task, "layout", None)
    try:
        members = layout.role(role) if layout is not None else ()
    except KeyError:
        return []
    return [i for m in members for i in range(*layout.slice(m).indices(layout.obs_dim))]


def run_batch(planner, task, seeds: list[int], cfg: EvalConfig, *, scale: np.ndarray | None = None,
              generator: torch.Generator | None = None, meta: dict | None = None, on_step=None) -> BatchResult:
    """Run one episode per seed in lock-step, one batched plan call per replanning step; per-episode records.

    `on_step` (optional, e.g. `bench.report.render` filming an episode) is called with keywords `step` (lock-steps
    executed so far), `k` (actions of the current plan executed so far: 0 right after the plan call, then 1, 2,
    ...), `envs`, `plan`, `states` (the (B, S) current states) and `done` (B flags); it must not change them.
    """
    device = torch.device(cfg.device)
    kw = {} if cfg.max_episode_steps is None else {"max_episode_steps": int(cfg.max_episode_steps)}
    envs = [task.make_env(rule=cfg.rule, goal_side=GOAL_SIDE[cfg.split], **kw) for _ in seeds]
    planner.reset()  # per-episode planner state (e.g. DexHandDiff's adaptive guidance scales)
    bar = tqdm(total=envs[0].spec.max_episode_steps if envs[0].spec else None, desc=f"{task.id} x{len(seeds)}",
               unit="step", leave=False, disable=not cfg.progress)
    try:
        B = len(seeds)
        obs_list, goal_vecs = [], []
        for env, s in zip(envs, seeds):
            o, info = env.reset(seed=int(s))
            obs_list.append(_state(task, o))
            goal_vecs.append(task.goal_vector(info["goal"]).astype(np.float32))
        cur = np.stack(obs_list)
        goal_t = torch.as_tensor(np.stack(goal_vecs), device=device)
        history = [cur.copy()]
        scale_t = None if scale is None else np.asarray(scale, dtype=np.float64)
        done = np.zeros(B, dtype=bool)
        steps = np.zeros(B, dtype=int)
        returns = np.zeros(B)
        successes = [False] * B
        ghost_per_ep: list[list[float]] = [[] for _ in range(B)]
        # diagnostics: where the goal quantity ended, how close the hand came to the contact point
        goal_dims, offset_dims = _role_dims(task, "goal_quantity"), _role_dims(task, "contact_offset")
        min_contact = np.full(B, np.inf)
        goal_trace: list[list[list[float]]] = [[] for _ in range(B)]
        plan_ms: list[float] = []
        plan_calls = 0
        lock_steps = 0
        t0 = time.perf_counter()
        while not done.all():
            obs_t = torch.as_tensor(cur, device=device)
            hist_t = torch.as_tensor(np.stack(history, axis=1), device=device)
            tp = time.perf_counter()
            plan = _call_plan(planner, obs_t, goal_t, hist_t, cfg, generator)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            plan_ms.append((time.perf_counter() - tp) * 1000.0)
            plan_calls += 1
            actions = plan.actions.detach().to("cpu", torch.float64).numpy()
            if actions.shape[0] != B or actions.ndim != 3:
                raise RuntimeError(f"planner returned actions of shape {tuple(actions.shape)} for a batch of {B}")
            pred = None if plan.states is None else plan.states.detach().to("cpu", torch.float64).numpy()
            n_exec = min(cfg.replan_every, actions.shape[1])
            if pred is not None and goal_dims:
                g0 = goal_dims[0]
                for b in range(B):
                    if not done[b]:  # what the plan promised for the goal quantity: after this chunk, at its end
                        goal_trace[b].append([lock_steps, round(float(cur[b][g0]), 4),
                                              round(float(pred[b, min(n_exec, pred.shape[1] - 1), g0]), 4),
                                              round(float(pred[b, -1, g0]), 4)])
            if on_step is not None:
                on_step(step=lock_steps, k=0, envs=envs, plan=plan, states=cur, done=done)
            reached: list[list[np.ndarray]] = [[] for _ in range(B)]
            for k in range(n_exec):
                for b, env in enumerate(envs):
                    if done[b]:
                        continue
                    o, r, term, trunc, info = env.step(actions[b, k])
                    s = _state(task, o)
                    cur[b] = s
                    reached[b].append(s.astype(np.float64))
                    if offset_dims:
                        min_contact[b] = min(min_contact[b], float(np.linalg.norm(s[offset_dims])))
                    steps[b] += 1
                    returns[b] += float(r)
                    if term or trunc:
                        done[b] = True
                        successes[b] = bool(info.get("task_success", env.episode_success()))
                history.append(cur.copy())
                bar.update(1)
                lock_steps += 1
                if on_step is not None:
                    on_step(step=lock_steps, k=k + 1, envs=envs, plan=plan, states=cur, done=done)
                if done.all():
                    break
            if pred is not None:
                for b in range(B):
                    n = min(len(reached[b]), pred.shape[1] - 1)
                    if n <= 0:
                        continue
                    diff = pred[b, 1: n + 1] - np.stack(reached[b][:n])
                    if scale_t is not None:
                        diff = diff / scale_t
                    ghost_per_ep[b].append(float(np.linalg.norm(diff, axis=-1).mean()))
        wall = time.perf_counter() - t0
    finally:
        bar.close()
        for env in envs:
            env.close()
    meta = meta or {}
    records = []
    for b, s in enumerate(seeds):
        g = ghost_per_ep[b]
        records.append({
            **meta,
            "seed": int(s),
            "success": bool(successes[b]),
            "steps": int(steps[b]),
            "return": float(returns[b]),
            "plan_count": plan_calls,
            "plan_ms_mean": float(np.mean(plan_ms)) if plan_ms else None,
            "plan_ms": [round(x, 3) for x in plan_ms],
            "ghost_l2": float(np.mean(g)) if g else None,
            "goal": [float(x) for x in goal_vecs[b]],
            "final_goal_quantity": [float(x) for x in cur[b][goal_dims]] if goal_dims else None,
            "min_contact_distance": float(min_contact[b]) if offset_dims and np.isfinite(min_contact[b]) else None,
            "goal_trace": goal_trace[b] or None,
        })
    return BatchResult(records, plan_calls, plan_ms, wall, int(steps.sum()))


def measure_control_frequency(planner, task, cfg: EvalConfig, try_idx: int = 0) -> dict:
    """Batch-1 episode(s): executed actions per wall second (planning + env stepping), after a warm-up plan."""
    device = torch.device(cfg.device)
    out = []
    for i in range(cfg.timing_episodes):
        seed = episode_seed(try_idx + i, TIMING_SEED_OFFSET, cfg.split)
        gen = noise_generator(seed)
        env = task.make_env(rule=cfg.rule, goal_side=GOAL_SIDE[cfg.split])
        o, info = env.reset(seed=seed)
        env.close()
        obs_t = torch.as_tensor(_state(task, o)[None], device=device)
        goal_t = torch.as_tensor(task.goal_vector(info["goal"]).astype(np.float32)[None], device=device)
        _call_plan(planner, obs_t, goal_t, obs_t[:, None], cfg, gen)  # warm-up, untimed
        res = run_batch(planner, task, [seed], cfg, generator=gen)
        out.append({"seed": seed, "steps": res.env_steps, "wall_s": res.wall_s, "plans": res.plan_calls,
                    "plan_ms_mean": float(np.mean(res.plan_ms)),
                    "control_hz": res.env_steps / res.wall_s if res.wall_s > 0 else math.inf,
                    "plan_hz": res.plan_calls / res.wall_s if res.wall_s > 0 else math.inf})
    if not out:
        return {}
    return {
        "episodes": out,
        "control_hz": float(np.mean([o["control_hz"] for o in out])),
        "plan_hz": float(np.mean([o["plan_hz"] for o in out])),
        "plan_ms_batch1": float(np.mean([o["plan_ms_mean"] for o in out])),
    }


@dataclass
class EvalResult:
    records: list[dict]
    per_try: list[dict]
    summary: dict
    timing: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def evaluate(planner, task, cfg: EvalConfig, *, scale: np.ndarray | None = None, method_id: str = "",
             progress=None) -> EvalResult:
    """The full protocol: `cfg.tries` batches of `cfg.seeds` lock-step episodes, then the batch-1 timing run."""
    was_training = planner.training
    planner.eval()
    try:
        records, per_try = [], []
        for t in range(cfg.tries):
            seeds = [episode_seed(t, i, cfg.split) for i in range(cfg.seeds)]
            gseed = generator_seed(t, cfg.seeds, cfg.split)
            gen = noise_generator(gseed)
            meta = {"task": task.id, "method": method_id, "try": t}
            res = run_batch(planner, task, seeds, cfg, scale=scale, generator=gen, meta=meta)
            for i, r in enumerate(res.records):
                r["seed_index"] = i
                r["generator_seed"] = gseed
            records.extend(res.records)
            rate = float(np.mean([r["success"] for r in res.records]))
            per_try.append({"try": t, "success_rate": rate, "plan_calls": res.plan_calls,
                            "plan_ms_mean": float(np.mean(res.plan_ms)), "wall_s": res.wall_s,
                            "env_steps_per_s": res.env_steps / res.wall_s if res.wall_s > 0 else None,
                            "generator_seed": gseed})
            if progress is not None:
                progress(f"try {t}: success {rate:.2f} ({res.plan_calls} plan calls, {res.wall_s:.1f} s)")
        timing = measure_control_frequency(planner, task, cfg) if cfg.timing_episodes > 0 else {}
    finally:
        planner.train(was_training)
    rates = np.array([p["success_rate"] for p in per_try])
    ghosts = [r["ghost_l2"] for r in records if r["ghost_l2"] is not None]
    summary = {
        "episodes": len(records),
        "success_mean": float(rates.mean()),
        "success_std": float(rates.std(ddof=0)),  # population std across tries
        "success_per_try": rates.tolist(),
        "ghost_l2": float(np.mean(ghosts)) if ghosts else None,
        "plan_ms_mean": float(np.mean([p["plan_ms_mean"] for p in per_try])),
        "control_hz": timing.get("control_hz"),
        "plan_hz": timing.get("plan_hz"),
        "plan_ms_batch1": timing.get("plan_ms_batch1"),
    }
    return EvalResult(records, per_try, summary, timing, dataclasses.asdict(cfg))


__all__ = ["BatchResult", "EvalResult", "evaluate", "measure_control_frequency", "run_batch"]
