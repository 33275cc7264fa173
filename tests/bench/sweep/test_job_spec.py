"""A sweep job's names (plain strings, so jobs pickle) are resolved once, in the worker, into its frozen run."""
from __future__ import annotations

import dataclasses

import pytest


def test_a_job_is_resolved_once_into_its_run(monkeypatch):
    pytest.importorskip("methods.registry")
    import bench.presets
    import bench.tasks
    from bench.evaluation.run_spec import SpeedOptions
    from bench.sweep.worker import job_spec
    from methods import registry

    calls = []
    for module, name in ((bench.tasks, "get_task"), (bench.presets, "get_preset"), (registry, "get_method")):
        real = getattr(module, name)
        monkeypatch.setattr(module, name, lambda key, _real=real, _name=name: calls.append((_name, key)) or _real(key))
    job = {"method": "cond_dp", "task": "door_open30", "preset": "smoke", "denoiser": "eager",
           "guide_backend": "eager", "unet_layout": "time_major"}
    spec = job_spec(job)
    # cond_dp picks Decision Diffuser on the door: the selected entry is a second id, looked up by the registry
    assert calls == [("get_preset", "smoke"), ("get_task", "door_open30"), ("get_method", "cond_dp"),
                     ("get_method", "decision_diffuser")]
    assert spec.method == "cond_dp" and spec.entry.id == "decision_diffuser" and spec.task.id == "door_open30"
    assert spec.speed == SpeedOptions(denoiser="eager", guide_backend="eager", unet_layout="time_major")
    assert spec.preset.as_dict()["train"]["unet_layout"] == "time_major"
    assert spec.problem.max_episode_steps == spec.preset.protocol.max_episode_steps
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.method = "diffuser"
