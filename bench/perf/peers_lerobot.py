"""The lerobot row of ``bench.perf.peers``: lerobot's ``DiffusionPolicy`` timed in its own venv, by this file run there as
a script (``--lerobot-child``), driven one plan at a time from the main process (``LerobotSession``).

lerobot cannot install beside our pins (``LEROBOT_INSTALL_NOTES``); ``scripts/lerobot_venv.sh`` builds the separate
venv. This module also holds the small timing helpers the two sides share.
"""
from __future__ import annotations

# Only the standard library at module level: this file runs as a script in the lerobot venv.
import argparse
import contextlib
import io
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from bench.perf.common import median_iqr
from methods.provenance import load1

DEFAULT_LEROBOT_VENV = Path(os.environ.get("DEXBENCH_LEROBOT_VENV",
                                           Path.home() / ".cache" / "dexbench" / "lerobot-venv"))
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
    "bench.perf.peers_lerobot._torchvision_import_shim).")


# ---------------------------------------------------------------------------------------------------------------
# timing helpers (shared with bench.perf.peers)
# ---------------------------------------------------------------------------------------------------------------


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
        med, iqr = median_iqr(self.ms)
        return {"plan_ms_median": med, "plan_ms_iqr": iqr, "plan_ms_min": min(self.ms) if self.ms else None,
                "plan_ms_all": [round(x, 3) for x in self.ms], "repeats": len(self.ms),
                "cpu_per_wall": (self.cpu / self.wall) if self.wall > 0 else None}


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
        self._load0 = load1()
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
                             "bench.perf.peers_lerobot._torchvision_import_shim (skips the unguarded fake registration of "
                             "torchvision::nms); a state-only DiffusionPolicy uses no torchvision op")
            out.append({**self.base, "id": f"lerobot/DiffusionPolicy[{name}]", "status": "ok",
                        "model": f"lerobot DiffusionPolicy (ConditionalUnet1D, down_dims {dd})",
                        "transition_dim": self.spec["action_dim"], "params": rec.pop("params"),
                        "config": rec.pop("config"), "versions": self.ready.get("versions"),
                        "torch_threads": self.ready.get("torch_threads"), **rec,
                        "loadavg_1min_start": self._load0, "loadavg_1min_end": load1(), "notes": notes})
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench/perf/peers_lerobot.py", description="the lerobot timing child")
    p.add_argument("--lerobot-child", action="store_true", required=True)
    p.parse_args(argv)
    here = Path(__file__).resolve().parent  # run as a script: bench/ itself must not shadow other modules
    sys.path[:] = [q for q in sys.path if Path(q or ".").resolve() != here]
    sys.stdout.flush()
    proto_out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)  # anything the libraries print (Python or C) goes to stderr, off the protocol
    sys.stdout = sys.stderr
    spec = json.loads(sys.stdin.readline())
    _lerobot_child(spec, sys.stdin, proto_out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
