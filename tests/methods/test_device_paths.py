"""The paths a CUDA user takes, exercised on this CPU machine (the `meta` device stands in for "not the CPU")."""
from __future__ import annotations

import pytest
import torch

from methods.registry import build_planner
from tests import _dexhanddiff_toy as toy

DYN_GUIDE = (
    "import torch\n"
    "def guidance_fn(self, normed_obs, normed_actions, dyn_model=None, without_normalizer=False, **kwargs):\n"
    "    pred = dyn_model(normed_obs[:, :-1], normed_actions[:, :-1])\n"
    "    return -((pred - normed_obs[:, 1:]) ** 2).mean(dim=(1, 2))\n"
)


def test_guide_check_runs_dyn_model_on_the_planners_device(tmp_path):
    """A guide that calls dyn_model is validated on a dummy batch: it must be built where the model's weights are
    (on CUDA it was built on the CPU: a device mismatch refused every such guide)."""
    f = tmp_path / "guide.py"
    f.write_text(DYN_GUIDE)
    torch.manual_seed(0)
    planner = build_planner("dexhanddiff", toy.problem(), dim=8, dim_mults=(1, 2), horizon=8, n_diffusion_steps=4)
    seen = []
    planner.dynamics.register_forward_pre_hook(lambda m, args: seen.extend(a.device.type for a in args))
    planner.set_guide(f)  # on the CPU the whole check passes
    assert seen and set(seen) == {"cpu"}
    seen.clear()
    planner.to("meta")
    try:
        planner.set_guide(f)
    except Exception:  # noqa: BLE001 - meta tensors hold no values: the finiteness check cannot read them
        pass
    assert seen and set(seen) == {"meta"}, seen


def test_sweep_cells_evaluate_on_the_jobs_device():
    """A cell's eval settings hold only the table's overrides; the job's device must reach its config (it stayed
    "cpu" while the model was on CUDA), and the table's overrides still apply."""
    from types import SimpleNamespace

    from bench.presets import get_preset
    from bench.sweep.worker import cell_eval_config
    from bench.tasks import get_task

    prep = SimpleNamespace(task=get_task("door_open90"), preset=get_preset("smoke"),
                           planner=SimpleNamespace(config=SimpleNamespace(horizon=8)))
    cfg = cell_eval_config(prep, {"eval": {"seeds": 3}}, "cuda")
    assert cfg.device == "cuda" and cfg.seeds == 3
    assert cell_eval_config(prep, {"eval": {}}, "cpu").device == "cpu"


def test_protocol_noise_comes_from_one_cpu_stream_on_every_device():
    """bench.run, the sweep worker and the timing run draw plan noise from a CPU generator, so CPU and CUDA cells of
    the same seeds sample the same noise (diffusers draws on the generator's device and moves it)."""
    from diffusers.utils.torch_utils import randn_tensor

    from bench.evaluation import noise_generator

    g = noise_generator(1234)
    assert g.device.type == "cpu"
    a = randn_tensor((2, 3), generator=g, device=torch.device("cpu"))
    b = randn_tensor((2, 3), generator=noise_generator(1234), device=torch.device("meta"))
    assert b.device.type == "meta" and a.shape == b.shape
    assert torch.equal(a, torch.randn((2, 3), generator=noise_generator(1234)))


@pytest.fixture
def fake_cuda(monkeypatch):
    """A process that sees `n` CUDA devices (set through the returned dict): set_rng_state raises IndexError for a
    device it does not have, as torch does."""
    seen = {"n": 1, "set": []}

    def set_rng_state(state, device=0):
        if int(device) >= seen["n"]:
            raise IndexError(f"device {device} of {seen['n']}")
        seen["set"].append(int(device))

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: seen["n"])
    monkeypatch.setattr(torch.cuda, "set_rng_state", set_rng_state)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all",
                        lambda states: [set_rng_state(s, i) for i, s in enumerate(states)])
    return seen


def test_resume_with_fewer_gpus_than_the_checkpoint_saved(fake_cuda):
    """A checkpoint written on a 3-GPU machine resumes on a 1-GPU one (it raised IndexError): training and the
    block expert restore the states of the devices they see."""
    from data_collection.block import runs
    from methods import training

    saved = [torch.zeros(16, dtype=torch.uint8) for _ in range(3)]
    sampler = training.BatchSampler(torch.zeros(4, 2), 2, seed=0)
    state = {"torch_cpu": torch.get_rng_state(), "sampler": sampler.state(), "torch_cuda": saved}
    training._set_rng_state(state, sampler)
    assert fake_cuda["set"] == [0]
    fake_cuda["set"].clear()

    class Space:  # the block expert's action space RNG, the only other state it restores
        np_random = __import__("numpy").random.default_rng(0)

    model = type("M", (), {"action_space": Space()})()
    import random

    import numpy as np

    runs._set_rng_state(model, {"python": random.getstate(), "numpy": np.random.get_state(),
                                "torch": torch.get_rng_state(), "torch_cuda": saved,
                                "action_space": Space.np_random.bit_generator.state})
    assert fake_cuda["set"] == [0]


def test_numerics_policy_is_applied_and_read_back(monkeypatch):
    """TF32 and deterministic algorithms are explicit: the defaults turn TF32 off for cuDNN too (torch leaves it
    on), and what a record states is what the process runs with."""
    from methods.numerics import Numerics, current

    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)  # restored afterwards
    before = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32,
              torch.are_deterministic_algorithms_enabled(), torch.backends.cudnn.deterministic)
    try:
        Numerics().apply()
        assert current()["tf32_matmul"] is False and current()["tf32_cudnn"] is False
        assert current()["deterministic"] is False and current()["cudnn_benchmark"] is False
        Numerics(tf32=True, deterministic=True).apply()
        now = current()
        assert now["tf32_matmul"] and now["tf32_cudnn"] and now["deterministic"]
        assert now["cublas_workspace_config"]
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before[:2]
        torch.use_deterministic_algorithms(before[2])
        torch.backends.cudnn.deterministic = before[3]


def test_records_name_the_guide_backend_that_runs():
    """The captured guide graph is CPU-only (CUDA inputs fall back to autograd): a CUDA record says eager."""
    from methods.accel import accelerate, effective_backends

    planner = build_planner("dexhanddiff", toy.problem(), dim=8, dim_mults=(1, 2), horizon=8, n_diffusion_steps=4)
    accelerate(planner)
    assert effective_backends(planner, "cpu")["guide"] == "graph"
    assert effective_backends(planner, "cuda")["guide"] == "eager"


def test_gemm_conv_biases_live_with_the_weights():
    from torch import nn

    from methods.accel.gemm_conv import GemmConv1d

    conv = nn.Conv1d(4, 8, 5, padding=2, bias=False, device="meta")
    assert GemmConv1d(conv).bias.device.type == "meta"


def test_cpu_speed_paths_are_refused_on_cuda(monkeypatch, capsys):
    """--denoiser gemm and --unet-layout time_major are CPU paths: on CUDA they are refused with a reason (they
    were accepted without a word)."""
    from bench import run as bench_run
    from bench.sweep import main as sweep_main

    monkeypatch.setattr("bench.sweep.placement.cuda_status", lambda: (1, ""))
    for flag in (["--denoiser", "gemm"], ["--unet-layout", "time_major"]):
        rc = bench_run.main(["--method", "dexhanddiff", "--task", "door_open30", "--device", "cuda", *flag])
        assert rc == 2 and "CPU speed path" in capsys.readouterr().err
        assert sweep_main(["table1", "--preset", "smoke", "--device", "cuda", "--quiet", *flag]) == 2
        assert "CPU speed paths" in capsys.readouterr().err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU: the model on CUDA, the caller's obs on the CPU")
def test_dexhanddiff_plans_come_back_on_the_callers_device():
    planner = build_planner("dexhanddiff", toy.problem(), dim=8, dim_mults=(1, 2), horizon=8, n_diffusion_steps=4)
    planner.fit_normalizers(toy.episodes(n=4))
    planner.to("cuda")
    plan = planner.plan(torch.zeros(2, toy.S), torch.full((2, 1), 0.5), generator=torch.Generator().manual_seed(0))
    assert plan.actions.device.type == "cpu" and plan.states.device.type == "cpu"
