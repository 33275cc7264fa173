"""What DexHandDiff's guidance costs inside one plan, term by term (the `--guide-cost` section of bench.perf.efficiency).

For each task: the median plan call (`bench.perf.profile_methods.profile_planning`) of the paper-size model (untrained
weights, batch 1, K steps, the task's plan horizon) with the full composed guide and with guidance off
(``guide="none"``, no dynamics term), so ``guide_share = 1 - unguided / guided`` is the part of a plan that guidance
takes; then one guide evaluation as the sampler does it (the composed reward and its autograd gradient w.r.t. the
plan, on a random normalised plan) and each term alone (its reward and gradient, through the same unnormalising
view). Per-step figures times K give the guidance's share of a plan without the sampler's clipping and bookkeeping.
The composed guide's step is also timed as the captured graph plans use by default (`guide_step_ms_graph`,
`methods.accel.guide_graph`); the plan timings use the planner's default guide backend (`guide_backend`).
"""
from __future__ import annotations

from bench.perf.common import median_ms




def _reward_and_grad(reward_fn, x, goal, planner):
    """One guide evaluation as the sampler does it: the reward of the plan's view and its gradient w.r.t. x."""
    import torch

    def call():
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            torch.autograd.grad(reward_fn(planner._view(xg, goal)).sum(), xg, allow_unused=True)

    return call


def measure_guide_cost(task_ids, *, steps: int = 20, plan_reps: int = 10, guide_reps: int = 50,
                       device: str = "cpu", preset: str = "paper", log=print) -> list[dict]:
    import torch

    from bench.perf.profile_methods import build_timing_planner
    from bench.evaluation import horizons_for
    from bench.presets import get_preset
    from bench.perf.profile_methods import profile_planning, reset_state
    from bench.tasks import get_task
    from methods.accel import backends
    from methods.accel.guide_graph import GraphGuide

    preset, dev = get_preset(preset), torch.device(device)
    out = []
    for task_id in task_ids:
        task = get_task(task_id)
        planner = build_timing_planner("dexhanddiff", task, preset, device)
        h = horizons_for(task, train_horizon=planner.config.horizon).plan_horizon
        obs, goal = reset_state(task)

        def plan_ms(p):
            return profile_planning(p, obs, goal, h, "ddpm", steps, 1, plan_reps, dev, 0)["plan_ms_median"]

        guided = plan_ms(planner)
        unguided = plan_ms(build_timing_planner("dexhanddiff", task, preset, device, guide="none",
                                                dynamics_guide=False))
        x = torch.randn(1, h, planner.transition_dim, device=dev)
        goal_t = torch.as_tensor(goal, device=dev)[None]
        composed = planner.composed
        composed.reset()
        per_step = median_ms(_reward_and_grad(composed, x, goal_t, planner), guide_reps, dev)
        terms = {t.name: median_ms(_reward_and_grad(t.reward, x, goal_t, planner), guide_reps, dev)
                 for t in composed.spec.terms}
        # the scaling factors are measured by now: the graph runs
        captured = GraphGuide(name="guide_cost")(planner.make_guidance(goal_t)).value_and_grad
        graph_step = (median_ms(lambda: captured(x, None), guide_reps, dev)
                      if captured(x, None) is not None else None)
        rec = {"task": task_id, "plan_horizon": h, "steps": steps, "backend": backends(planner)["denoiser"],
               "threads": torch.get_num_threads(), "guided_plan_ms": guided,
               "unguided_plan_ms": unguided, "guide_share": 1.0 - unguided / guided,
               "guide_step_ms": per_step, "guide_steps_ms": per_step * steps, "term_step_ms": terms,
               "guide_backend": backends(planner)["guide"], "guide_step_ms_graph": graph_step}
        share = 100 * rec["guide_share"]
        log(f"{task_id}: guided plan {guided:.1f} ms, unguided {unguided:.1f} ms (guidance {share:.0f} %); "
            f"one guide step {per_step:.2f} ms eager ("
            + ", ".join(f"{k} {v:.2f}" for k, v in terms.items())
            + (f"), {graph_step:.2f} ms as a captured graph" if graph_step is not None else "), not captured"))
        out.append(rec)
    return out
