"""What one run is, resolved once: the task spec, the preset, the method's registry entry, the planning problem and
the speed options, as one frozen `RunSpec`.

The command lines (`bench.run`, `bench.report.film`) and the sweep worker turn their strings into a `RunSpec` with
`resolve_run`, the one place a task, preset or method name is looked up; everything below (`bench.evaluation.cell`,
the evaluation, the records) takes the resolved objects. A notebook builds one the same way:

    spec = resolve_run("diffusion_policy", "door_open30", "smoke")
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping


class MethodUnavailable(ValueError):
    """The method cannot be built for this task (or with these settings)."""


@dataclass(frozen=True)
class SpeedOptions:
    """How a run computes, never what: the denoiser and guide backends planning uses (`methods.accel.accelerate`;
    None: jit and graph) and the U-Net layout training uses (None: channels_first). None of them changes a model key."""

    denoiser: str | None = None
    guide_backend: str | None = None
    unet_layout: str | None = None


@dataclass(frozen=True)
class RunSpec:
    """One method on one task under one preset, every name resolved. `method` is the id asked for (records and
    checkpoints name it); `entry` is the registry entry that builds the planner (a selecting id such as `cond_dp`
    already followed). `preset` carries `--train-steps` and the training speed options; `max_episode_steps` is the
    episode cap asked for (None: the preset's, else the task's), in the problem and the evaluation alike;
    `planner_overrides` are sampling-time config fields (they leave the trained model unchanged)."""

    method: str
    entry: Any
    task: Any
    preset: Any
    problem: Any
    max_episode_steps: int | None = None
    speed: SpeedOptions = SpeedOptions()
    planner_overrides: Mapping[str, Any] = field(default_factory=dict)

    def with_overrides(self, overrides: Mapping[str, Any] | None) -> "RunSpec":
        return dataclasses.replace(self, planner_overrides=dict(overrides or {}))


def resolve_run(method: str, task, preset, *, max_episode_steps: int | None = None, train_steps: int | None = None,
                speed: SpeedOptions | None = None, planner_overrides: Mapping[str, Any] | None = None) -> RunSpec:
    """The `RunSpec` of `method` on `task` (an id or a `TaskSpec`) under `preset` (a name or a `Preset`): the one
    look-up of each name. Raises `UnknownPresetError` or `UnknownTaskError` for a name that does not exist, and
    `MethodUnavailable` for a method that is not registered or cannot plan this task (all three are ValueErrors).
    `train_steps`: train the preset's model to this many steps (the same model key: a budget study resumes it)."""
    from bench.presets import get_preset
    from bench.problem import planning_problem
    from bench.tasks import get_task
    from methods import registry

    speed = speed or SpeedOptions()
    preset = get_preset(preset) if isinstance(preset, str) else preset
    if train_steps is not None:
        preset = preset.with_train_steps(train_steps)
    if speed.unet_layout is not None:
        preset = preset.with_speed_options(unet_layout=speed.unet_layout)
    task = get_task(task) if isinstance(task, str) else task
    try:
        asked = registry.get_method(method)
    except registry.UnknownMethodError:
        raise MethodUnavailable(f"unknown method {method!r}; valid methods: {', '.join(registry.METHODS)}") from None
    problem = planning_problem(task, max_episode_steps=max_episode_steps or preset.protocol.max_episode_steps)
    try:
        entry = asked.resolve(problem)
    except (ImportError, ValueError, KeyError) as e:
        raise MethodUnavailable(f"method {method} is not available: {e}") from None
    return RunSpec(method, entry, task, preset, problem, max_episode_steps, speed, dict(planner_overrides or {}))


__all__ = ["MethodUnavailable", "RunSpec", "SpeedOptions", "resolve_run"]
