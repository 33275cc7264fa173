"""Training gates: has a diffusion model learned to denoise?

    python -m bench.diagnostics.gates --method dexhanddiff --task door_open90 --preset lean
        [--step N] [--weights ema|live] [--heldout dexbench/door/dapg-heldout-v0] [--windows 2048] [--out FILE]

A model that predicts roughly E[trajectory | what it is told] whatever its noisy input says looks, in closed loop,
like a model that cannot be steered. These gates measure that directly, on held-out windows (episodes of a dataset
the model was not trained on), in the normalised space the denoiser works in:

* **x0 error per noise level.** For every training timestep t the held-out x0 is noised as in training (the
  planner's own inpainting and condition: ``Planner.diffusion_inputs``) and the network's x0 prediction is scored by
  its mean squared error over the entries it has to predict (inpainted ones left out), states and actions apart.
* **The linear-Gaussian reference.** A Gaussian fitted to training windows (x0 flattened, with the condition
  vector) gives the best *linear* estimate E[x0 | x_t, pinned entries, condition] at each t in closed form. A
  network that has learned to denoise beats it; one that reads only the condition does not.
* **The rank floor.** The U-Net's output head is a 1x1 convolution from ``dim`` channels, so every predicted step
  lies in a ``dim``-dimensional affine subspace of the transition. The per-step PCA residual of that rank (fitted on
  training windows, scored on the held-out ones) is the smallest error such a head can reach.
* **Does the output depend on x_t?** The error with the clean x0 as input (at t = 0) and with pure noise as input
  (at t = K/4, everything else the same) beside the error with x_t at K/4.
* **The training record.** The loss against steps (``metrics.jsonl``), and the EMA's effective averaging window
  and mean weighted step against the run's length.
* **Coupling (a measurement, not a gate).** How much the predicted actions move when x_t's goal quantity (the
  door's hinge) moves, against the same response of the linear-Gaussian reference (`coupling`): the positive
  control of the Jacobian probe, since the reference's response is what the data's linear structure couples.

A model **passes** when (1) at every t >= K/2 its state error (its action error for an action-only planner) is
below max(reference, (1 + floor_margin) x rank floor); (2) its error with pure noise at K/4 is at least
``noise_ratio`` x its error with x_t there; (3) its training loss has flattened: the mean loss over the last
``flat_window`` of the run is at least ``1 - flat_tol`` times the mean loss around a tenth of the run's steps
(less than ``flat_tol`` of its value lost over the last decade of steps). The thresholds are named fields of
`GateConfig`; the record states them.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass

import numpy as np
import torch

from bench.diagnostics.gate_records import loss_rows, store_record, stored_verdict  # noqa: F401 (re-exported)
from methods.backbone.hooks import make_inpaint



@dataclass(frozen=True)
class GateConfig:
    floor_margin: float = 0.10  # within 10 % of the rank floor counts as reaching it
    noise_ratio: float = 1.5  # pure-noise error / x_t error at K/4 must be at least this
    flat_tol: float = 0.10  # the loss may lose at most this fraction over the last decade of steps
    flat_window: float = 0.05  # fraction of the run averaged at each end of that decade
    windows: int = 2048  # held-out windows scored
    fit_windows: int = 30_000  # training windows the Gaussian and the PCA are fitted on
    seed: int = 0


# ---------------------------------------------------------------------------------------------------------------
def sample_windows(planner, episodes, n: int, seed: int):
    """``n`` windows of the planner's training form drawn (without replacement where possible) from episodes; only
    windows whose every step is real (no end padding) when the data marks validity."""
    data = planner.training_data(episodes)
    gen = np.random.default_rng(seed)
    idx = torch.as_tensor(gen.choice(len(data), size=min(len(data), 4 * n), replace=False))
    batch = data[idx]
    if isinstance(batch, dict) and "valid" in batch:
        keep = batch["valid"].reshape(len(batch["valid"]), -1).bool().all(dim=1)
        batch = {k: v[keep] for k, v in batch.items()}
    return {k: v[:n] for k, v in batch.items()} if isinstance(batch, dict) else batch[:n]


def _flat(inputs) -> torch.Tensor:
    x = inputs.x0.reshape(inputs.x0.shape[0], -1).double()
    return x if inputs.cond is None else torch.cat([x, inputs.cond.double()], dim=1)


class GaussianReference:
    """The linear-Gaussian posterior mean of x0 given the noisy sample, the pinned entries and the condition."""

    def __init__(self, fit_inputs, abar: torch.Tensor, jitter: float = 1e-6):
        v = _flat(fit_inputs)
        self.mean = v.mean(0)
        c = v - self.mean
        self.cov = c.T @ c / max(len(v) - 1, 1)
        self.n_x = fit_inputs.x0[0].numel()
        self.abar = abar.double()
        self.jitter = jitter

    def predict(self, inputs, t: int, x_t: torch.Tensor, pinned: torch.Tensor) -> torch.Tensor:
        """E[x0 | y] with y = A v + noise: noisy entries scaled by sqrt(abar_t) with variance 1 - abar_t, pinned
        entries and the condition observed exactly."""
        b = x_t.shape[0]
        y = x_t.reshape(b, -1).double()
        if inputs.cond is not None:
            y = torch.cat([y, inputs.cond.double()], dim=1)
        scale = torch.ones_like(self.mean)
        noise = torch.full_like(self.mean, self.jitter)
        noisy = torch.cat([~pinned.reshape(-1), torch.zeros(len(self.mean) - self.n_x, dtype=torch.bool)])
        scale[noisy] = self.abar[t].sqrt()
        noise[noisy] = 1.0 - self.abar[t]
        a_cov = scale[:, None] * self.cov
        s = scale[:, None] * a_cov.T + torch.diag(noise)  # A Sigma A^T + R
        gain = torch.linalg.solve(s, a_cov).T  # Sigma A^T (A Sigma A^T + R)^-1
        post = self.mean + (y - scale * self.mean) @ gain.T
        return post[:, : self.n_x].reshape(x_t.shape).float()


def rank_floor(fit_x0: torch.Tensor, test_x0: torch.Tensor, rank: int) -> torch.Tensor:
    """Per-entry squared residual (mean over windows and steps, per channel) of the best rank-``rank`` affine
    subspace of the per-step transitions (PCA on ``fit_x0``), on ``test_x0``."""
    d = fit_x0.shape[-1]
    if rank >= d:
        return torch.zeros(d)
    f = fit_x0.reshape(-1, d).double()
    mu = f.mean(0)
    _, _, vt = torch.linalg.svd(f - mu, full_matrices=False)
    basis = vt[:rank]
    x = test_x0.reshape(-1, d).double() - mu
    resid = x - (x @ basis.T) @ basis
    return (resid ** 2).mean(0).float()


def _masked_mse(err: torch.Tensor, free: torch.Tensor, channels) -> float | None:
    if not channels:
        return None
    ch = list(channels)
    e, m = err[..., ch], free[..., ch].to(err.dtype)
    return float((e * m).sum() / m.sum().clamp_min(1))


@torch.no_grad()
def denoising_errors(planner, inputs, reference: GaussianReference | None, seed: int = 0) -> dict:
    """x0 errors of the network (and of the reference) at every training timestep, plus the input-dependence
    tests. Everything in normalised units, mean squared error per predicted entry."""
    diff = planner.diffusion
    k = diff.config.num_train_timesteps
    x0 = inputs.x0
    b, h, d = x0.shape
    inp = make_inpaint(inputs.inpaint, (b, h, d), x0.device, x0.dtype)
    pinned = inp.mask.expand(b, h, d)[0] if inp is not None else torch.zeros(h, d, dtype=torch.bool)
    free = ~pinned.expand(b, h, d)
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randn(x0.shape, generator=gen)
    sc, ac = inputs.state_channels, inputs.action_channels

    def net_x0(x_t, t):
        if inp is not None:
            x_t = inp.apply(x_t)
        tt = torch.full((b,), t, dtype=torch.long)
        return diff.to_x0(diff.network(x_t, tt, inputs.cond), x_t, tt), x_t

    rows = []
    for t in range(k):
        x_t = diff.q_sample(x0, torch.full((b,), t, dtype=torch.long), noise)
        pred, x_t = net_x0(x_t, t)
        err = (pred - x0) ** 2
        row = {"t": t, "state": _masked_mse(err, free, sc), "action": _masked_mse(err, free, ac)}
        if reference is not None:
            ref_err = (reference.predict(inputs, t, x_t, pinned) - x0) ** 2
            row["ref_state"], row["ref_action"] = _masked_mse(ref_err, free, sc), _masked_mse(ref_err, free, ac)
        rows.append(row)
    quarter = k // 4
    clean, _ = net_x0(x0.clone(), 0)
    pure, _ = net_x0(noise.clone(), quarter)
    tests = {"t_quarter": quarter}
    for name, pred in (("clean_input_t0", clean), ("pure_noise_input", pure)):
        err = (pred - x0) ** 2
        tests[name] = {"state": _masked_mse(err, free, sc), "action": _masked_mse(err, free, ac)}
    return {"per_t": rows, "input_tests": tests, "free": free}


@torch.no_grad()
def coupling(planner, inputs, reference: GaussianReference, *, n_exec: int = 8, delta: float = 0.05,
             seed: int = 0, network: bool = True) -> dict | None:
    """Does the predicted x0's *action* part follow the *goal quantity* of x_t (the door's hinge), as guidance on
    the states needs? For windows in which the goal quantity moves (the top half by its change over the window),
    x_t's goal-quantity entries after step 0 are moved by `delta` (normalised units) and the mean |change| of the
    first `n_exec` predicted actions per unit is measured for the network (finite difference) and for the
    linear-Gaussian reference (exact: its gain matrix), the positive control: what the data's linear structure
    couples. None for planners without both state and action channels. ``network=False``: the reference only (a
    property of the data: `bench.diagnostics.data_coupling`)."""
    dims = planner.problem.role_dims("goal_quantity") if "goal_quantity" in planner.problem.roles else []
    if not inputs.state_channels or not inputs.action_channels or not dims:
        return None
    diff = planner.diffusion
    x0 = inputs.x0
    b, h, d = x0.shape
    goal_ch = [inputs.state_channels[i] for i in dims]
    moved = (x0[:, :, goal_ch].amax(dim=(1, 2)) - x0[:, :, goal_ch].amin(dim=(1, 2)))
    keep = moved >= moved.median()
    x0 = x0[keep]
    sub_inputs = type(inputs)(x0, None if inputs.cond is None else inputs.cond[keep],
                              _select_inpaint(inputs.inpaint, keep), inputs.state_channels, inputs.action_channels)
    b = x0.shape[0]
    inp = make_inpaint(sub_inputs.inpaint, (b, h, d), x0.device, x0.dtype)
    pinned = inp.mask.expand(b, h, d)[0] if inp is not None else torch.zeros(h, d, dtype=torch.bool)
    direction = torch.zeros(h, d)
    direction[1:, goal_ch] = 1.0
    direction = direction.masked_fill(pinned, 0.0)
    out_ch = list(inputs.action_channels)
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(seed))
    rows = []
    for t in range(diff.config.num_train_timesteps):
        tt = torch.full((b,), t, dtype=torch.long)
        x_t = diff.q_sample(x0, tt, noise)
        if inp is not None:
            x_t = inp.apply(x_t)
        x_d = x_t + delta * direction
        net = None
        if network:
            f0 = diff.to_x0(diff.network(x_t, tt, sub_inputs.cond), x_t, tt)
            f1 = diff.to_x0(diff.network(x_d, tt, sub_inputs.cond), x_d, tt)
            net = float((f1 - f0)[:, :n_exec, out_ch].abs().mean() / delta)
        r0 = reference.predict(sub_inputs, t, x_t, pinned)
        r1 = reference.predict(sub_inputs, t, x_d, pinned)
        ref = float((r1 - r0)[:, :n_exec, out_ch].abs().mean() / delta)
        rows.append({"t": t, "network": net, "reference": ref,
                     "ratio": net / ref if net is not None and ref > 0 else None})
    return {"windows": int(b), "direction": "goal quantity of every step after the first, +1 normalised unit",
            "response": f"mean |change| of the first {n_exec} predicted actions per unit", "per_t": rows}


def _select_inpaint(spec, keep: torch.Tensor):
    """An inpaint spec of the kind `diffusion_inputs` returns, restricted to the batch rows in `keep`."""
    if not isinstance(spec, dict):
        return spec
    out = {}
    for t, item in spec.items():
        if isinstance(item, tuple):
            dims, vals = item
            out[t] = (dims, vals[keep] if torch.is_tensor(vals) and vals.ndim == 2 else vals)
        else:
            out[t] = item[keep] if torch.is_tensor(item) and item.ndim == 2 else item
    return out


# ---------------------------------------------------------------------------------------------------------------
def ema_window(train_cfg: dict, step: int) -> dict:
    """The EMA's averaging window (update_every / (1 - decay) steps) and the weighted mean step of the live
    weights it averages at ``step`` (resets before ``ema_start_step``, as `methods.backbone.ema.EMA`)."""
    decay, every, start = train_cfg["ema_decay"], train_cfg["ema_update_every"], train_cfg["ema_start_step"]
    updates = [s for s in range(every, step + 1, every)]
    last_reset = None
    for s in updates:
        if s < start:
            last_reset = s
    avg = [s for s in updates if s >= start]
    w = {}
    if last_reset is not None:
        w[last_reset] = 1.0
    for s in avg:
        w = {k: v * decay for k, v in w.items()}
        w[s] = w.get(s, 0.0) + (1.0 - decay)
    total = sum(w.values()) or 1.0
    mean_step = sum(k * v for k, v in w.items()) / total if w else float(step)
    return {"window_steps": every / (1.0 - decay) if decay < 1 else math.inf, "mean_step": mean_step,
            "lag_steps": step - mean_step, "run_steps": step}


def loss_curve(rows: list, step: int, cfg: GateConfig, where: str = "") -> dict:
    if not rows:
        return {"rows": [], "flat": None, "reason": f"no training log ({where or 'none given'})"}
    steps, loss = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    width = max(cfg.flat_window * step, 1.0)

    def around(s, lo_only=False):
        sel = (steps > s - width) & (steps <= (s if lo_only else s + width))
        return float(loss[sel].mean()) if sel.any() else None

    start, end = around(step / 10), around(step, lo_only=True)
    flat = None if start is None or end is None else bool(end >= (1 - cfg.flat_tol) * start)
    return {"rows": [[int(s), float(v)] for s, v in zip(steps, loss)], "loss_at_tenth": start,
            "loss_at_end": end, "flat": flat, "what": "diffusion loss (metrics.jsonl interval means)"}


def verdict(errors: dict, floor: dict, curve: dict, k: int, cfg: GateConfig, channel: str) -> dict:
    fails = []
    for row in errors["per_t"]:
        if row["t"] < k // 2 or row.get(f"ref_{channel}") is None:
            continue
        bar = max(row[f"ref_{channel}"], (1 + cfg.floor_margin) * floor[channel])
        row["bar"] = bar
        if not row[channel] < bar:
            fails.append(f"t={row['t']}: {channel} error {row[channel]:.5f} >= bar {bar:.5f}")
    q = errors["per_t"][errors["input_tests"]["t_quarter"]][channel]
    ratio = errors["input_tests"]["pure_noise_input"][channel] / max(q, 1e-12)
    if ratio < cfg.noise_ratio:
        fails.append(f"pure-noise error is {ratio:.2f}x the x_t error at K/4 (needs {cfg.noise_ratio})")
    if curve.get("flat") is not True:
        fails.append("the training loss has not flattened over the last decade of steps"
                     + (f" ({curve.get('loss_at_tenth')} -> {curve.get('loss_at_end')})" if curve.get("rows") else
                        f" ({curve.get('reason')})"))
    return {"passes": not fails, "channel": channel, "noise_ratio": ratio, "failures": fails}


def run_gates(planner, train_episodes, heldout_episodes, *, loss_log: list, step: int, train_cfg: dict,
              cfg: GateConfig = GateConfig(), log_source: str = "") -> dict:
    """Every gate on a loaded planner (weights already in place); see the module docstring."""
    planner.eval()
    test = planner.diffusion_inputs(sample_windows(planner, heldout_episodes, cfg.windows, cfg.seed))
    fit = planner.diffusion_inputs(sample_windows(planner, train_episodes, cfg.fit_windows, cfg.seed + 1))
    k = planner.diffusion.config.num_train_timesteps
    reference = GaussianReference(fit, planner.diffusion.alphas_cumprod)
    errors = denoising_errors(planner, test, reference, cfg.seed)
    free = errors.pop("free")
    per_channel = rank_floor(fit.x0, test.x0, int(planner.config.dim))
    floor = {}
    for name, ch in (("state", test.state_channels), ("action", test.action_channels)):
        floor[name] = float(per_channel[list(ch)].mean()) if ch else None
    floor["rank"] = int(planner.config.dim)
    channel = "state" if test.state_channels else "action"
    curve = loss_curve(loss_log, step, cfg, log_source)
    out = {"kind": "dexbench.gates", "format_version": 1, "config": asdict(cfg), "step": step,
           "windows": {"test": int(test.x0.shape[0]), "fit": int(fit.x0.shape[0]),
                       "horizon": int(test.x0.shape[1]), "pinned_entries": int((~free[0]).sum())},
           "errors": errors, "rank_floor": floor, "ema": ema_window(train_cfg, step), "loss_curve": curve}
    out["verdict"] = verdict(errors, floor, curve, k, cfg, channel)
    out["coupling"] = coupling(planner, test, reference, seed=cfg.seed)  # a measurement, not a gate
    return out


# ---------------------------------------------------------------------------------------------------------------
def gates_for(method: str, task: str, preset, *, step: int | None = None, weights: str = "ema",
              heldout: str | None = None, data_source: str = "auto", data_root=None, ckpt_dir=None,
              cfg: GateConfig = GateConfig()) -> dict:
    """Load the trained model of (method, task, preset) at `step` (default: the preset's) and run every gate."""
    from bench.data import training_episodes
    from bench.evaluation.cell import prepare
    from bench.presets import get_preset
    from bench.problem import env_family
    from bench.tasks import get_task
    from methods.checkpoint import CheckpointError, checkpoint_at, load_checkpoint

    task_spec = get_task(task)
    preset_obj = get_preset(preset) if isinstance(preset, str) else preset
    step = int(step or preset_obj.train.steps)
    family = env_family(task_spec)
    heldout = heldout or task_spec.family.heldout_dataset
    if heldout is None:
        raise ValueError(f"no held-out dataset is known for {family} tasks; pass --heldout DATASET_ID")
    prep = prepare(method, task_spec, preset_obj, data_source=data_source, data_root=data_root, ckpt_dir=ckpt_dir,
                   train=False, lazy_data=False)
    try:
        ck_path = checkpoint_at(prep.run_dir, step)
    except CheckpointError:  # no local run: the shipped model of this key (EMA weights, no training log)
        from bench.shipped import shipped_model, shipped_step

        ck_path = shipped_model(prep.meta.key())
        if ck_path is None or shipped_step(prep.meta.key()) != step or weights != "ema":
            raise
    ck = load_checkpoint(ck_path, expected=prep.meta)
    prep.planner.load_state_dict(ck.group("ema" if weights == "ema" else "model"))
    train_cfg = ck.config.get("train_config")
    rows, source = loss_rows(prep.run_dir / "metrics.jsonl", step), str(prep.run_dir / "metrics.jsonl")
    if train_cfg is None:  # a shipped folder keeps its training config (and loss curve) in provenance.json
        prov = json.loads((ck_path / "provenance.json").read_text())
        train_cfg, rows, source = prov["train"], prov.get("loss_curve") or rows, str(ck_path / "provenance.json")
    held = training_episodes(task_spec, data_source, data_root, dataset_id=heldout)
    out = run_gates(prep.planner, prep.data, held, loss_log=rows, step=step, train_cfg=train_cfg, cfg=cfg,
                    log_source=source)
    out.update({"method": method, "task": task_spec.id, "preset": preset_obj.name, "weights": weights,
                "model_key": prep.meta.key(), "checkpoint": str(ck_path),
                "train_data": {"id": prep.data.dataset_id, "hash": prep.data.dataset_hash, "episodes": len(prep.data)},
                "heldout_data": {"id": held.dataset_id, "hash": held.dataset_hash, "episodes": len(held)}})
    if prep.run_dir.is_dir():  # beside the model, where its records and its shipped provenance find it
        store_record(prep.run_dir, out)
    return out


def summary(rec: dict) -> str:
    v = rec["verdict"]
    ch = v["channel"]
    lines = [f"{rec['method']} {rec['task']} preset {rec['preset']} step {rec['step']} ({rec['weights']}): "
             f"{'PASSES' if v['passes'] else 'FAILS'} the training gates",
             f"  t   net_{ch}  ref_{ch}   bar      (rank-{rec['rank_floor']['rank']} floor {rec['rank_floor'][ch]:.5f})"]
    for r in rec["errors"]["per_t"]:
        lines.append(f"  {r['t']:2d}  {r[ch]:.5f}  {r.get('ref_' + ch) or float('nan'):.5f}  "
                     + (f"{r['bar']:.5f}" if "bar" in r else "-"))
    it = rec["errors"]["input_tests"]
    lines.append(f"  clean input {it['clean_input_t0'][ch]:.5f}; pure noise {it['pure_noise_input'][ch]:.5f} "
                 f"= {v['noise_ratio']:.2f}x the x_t error at t={it['t_quarter']}")
    c, e = rec["loss_curve"], rec["ema"]
    lines.append(f"  loss {c.get('loss_at_tenth')} at step/10 -> {c.get('loss_at_end')} at the end; EMA window "
                 f"{e['window_steps']:.0f} steps, mean step {e['mean_step']:.0f} of {e['run_steps']}")
    lines += [f"  fails: {f}" for f in v["failures"]]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.diagnostics.gates", description=__doc__.split("\n\n")[0])
    p.add_argument("--method", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--preset", required=True)
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the preset's step count)")
    p.add_argument("--weights", default="ema", choices=["ema", "live"])
    p.add_argument("--heldout", default=None, help="held-out dataset id (default: the env family's)")
    p.add_argument("--data-source", default="auto")
    p.add_argument("--data-root", default=None)
    p.add_argument("--ckpt-dir", default=None)
    p.add_argument("--windows", type=int, default=GateConfig.windows)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=None, help="write the JSON record here (default: stdout summary only)")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    try:
        rec = gates_for(a.method, a.task, a.preset, step=a.step, weights=a.weights, heldout=a.heldout,
                        data_source=a.data_source, data_root=a.data_root, ckpt_dir=a.ckpt_dir,
                        cfg=GateConfig(windows=a.windows))
    except Exception as e:  # noqa: BLE001 - user-facing: one line
        from bench.data import DataError
        from methods.checkpoint import CheckpointError

        if isinstance(e, (DataError, CheckpointError, ValueError, FileNotFoundError)):
            print(f"error: {e}", file=sys.stderr)
            return 2
        raise
    print(summary(rec))
    if a.out:
        from methods.provenance import write_record

        write_record(rec, a.out, module="bench.diagnostics.gates", argv=argv)
    return 0 if rec["verdict"]["passes"] else 1


if __name__ == "__main__":
    sys.exit(main())
