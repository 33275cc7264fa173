"""The "ghost state" film of one evaluation episode: what the simulator did beside what the planner said it would.

    python -m bench.report.film --method M --task T [--preset smoke|quick|paper] [--data-root DIR] [--ckpt-dir DIR]
        [--try 0] [--seed-index 0] [--plan-index K|all] [--out DIR] [--format gif|mp4] [--fps 20]
        [--width 320 --height 240] [--max-steps N] [--camera NAME] [--device cpu|cuda]

It trains (or reuses, same checkpoint key as `bench.run`) the planner, then runs the evaluation batch of try
`--try` exactly as `bench.evaluation.evaluate` does (all `seeds` episodes of the preset in lock-step, same episode
seeds, same torch generator seed), and films episode `--seed-index` of it through a hook of `run_batch`. So the
filmed episode and its ghost L2 are the ones of the result tables. Each frame is two panels:

* left, "real": the simulator's state after t executed actions;
* right, "ghost": the state the plan in use predicted for that step (`plan.states[b, k]`, k actions into the
  plan), set into a second `MjData` of the same `MjModel` (`ghost_qpos` below) and rendered alike. Where the
  ghost's hand and object disagree (a door that swings with no hand on the handle, a ball that flies ahead of the
  palm) the plan's states are physically impossible.

Frames: with `--plan-index all` (default) frame 0 is the initial state (ghost: the first plan's state 0, not
scored by `bench.evaluation`) and frame t the state after t actions (ghost: the plan made at the last replanning
step t0 <= t - 1, k = t - t0); with `--plan-index K` only plan K's segment (its k = 0 .. executed actions), and the
episode is cut right after it (so its `ghost_l2_episode` covers plans 0..K). A plan of H states has no state
for its H-th executed action (a smoke model plans 8 and executes 8): that frame's ghost panel is the real one dimmed,
its L2 null, as `bench.evaluation` skips it too. Ghost L2 per frame is `|| (plan.states[b, k] - s_t) / scale ||_2`
with `scale = bench.data.state_scale(data)`, the quantity `bench.evaluation` averages (over a plan's executed
k >= 1, then over the episode's plans).

Outputs in `--out` (default `$DEXBENCH_HOME/renders`): `<stem>.gif|.mp4`, `<stem>_strip.png` (a filmstrip: real
row over ghost row, step and ghost L2 per frame; these two written by `bench.report.video`) and `<stem>.json`
(method, task, seed, steps, per-frame ghost L2, checkpoint key, command line). MP4 needs an ffmpeg executable (on PATH or from
imageio-ffmpeg).
Rendering is offscreen (`mujoco.Renderer`): $MUJOCO_GL if set, else egl, else osmesa, each checked in a child
process first (`import bench` has already imported mujoco with its default GL, so the chosen backend's context
class is put into `mujoco.gl_context`).

Observation -> qpos of the ghost: `bench.report.ghost` (which joints each family's observation copies, fits or keeps).

User errors print one line (`error: ...`) and exit 2.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.report.video import Film, FilmWriteError, Frame, compose, ffmpeg_exe, write_filmstrip, write_gif, write_mp4
from bench.report.ghost import BLOCK_TARGET_OFFSET_X, _mj, ghost_map, ghost_qpos

FORMATS = ("gif", "mp4")
DEVICES = ("cpu", "cuda")
GL_BACKENDS = ("egl", "osmesa")
FREE_CAMERA = "free"  # the env's default free camera (what env.render() shows)
DEFAULT_CAMERA = "fixed"  # Adroit's front camera; envs without it (the Shadow Hand) use FREE_CAMERA
MAX_SIZE = 2048
COMMAND = "bench.report.film"


class UserError(Exception):
    """A mistake in the command line or a missing input: printed as one line, no traceback."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UserError(message)


# ================================================================================================================
# Offscreen OpenGL
# ================================================================================================================
_PROBE = "import mujoco; c = mujoco.GLContext(16, 16); c.make_current(); c.free()"


def _probe_gl(backend: str) -> str | None:
    """None if a MuJoCo GL context of `backend` can be made (in a child process), else the reason."""
    env = {**os.environ, "MUJOCO_GL": backend}
    if backend in GL_BACKENDS:
        env["PYOPENGL_PLATFORM"] = backend
    try:
        p = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.SubprocessError) as e:
        return str(e)
    if p.returncode == 0:
        return None
    lines = [line.strip() for line in p.stderr.splitlines() if line.strip()]
    return lines[-1] if lines else f"exit status {p.returncode}"


def _use_backend_in_process(backend: str) -> None:
    """Point an already imported mujoco at `backend`'s GL context class (mujoco picks one from $MUJOCO_GL when it
    is first imported, and `import bench` imports it before `bench.report.film` runs)."""
    import importlib

    import mujoco

    if mujoco.gl_context.GLContext.__module__ == f"mujoco.{backend}":
        return
    try:
        mujoco.gl_context.GLContext = importlib.import_module(f"mujoco.{backend}").GLContext
    except Exception as e:  # noqa: BLE001  (PyOpenGL raises many kinds)
        raise UserError(f"MUJOCO_GL={backend} cannot be used in this process: {e}") from None


def select_gl() -> str:
    """The offscreen GL backend: $MUJOCO_GL if set, else egl, else osmesa (each checked in a child process)."""
    wanted = os.environ.get("MUJOCO_GL")
    errors = []
    for backend in ([wanted] if wanted else GL_BACKENDS):
        why = _probe_gl(backend)
        if why is None:
            os.environ["MUJOCO_GL"] = backend
            if backend in GL_BACKENDS:
                os.environ.setdefault("PYOPENGL_PLATFORM", backend)
                if "mujoco" in sys.modules:
                    _use_backend_in_process(backend)
            return backend
        errors.append(f"MUJOCO_GL={backend}: {why}")
    raise UserError("no offscreen OpenGL for MuJoCo (" + "; ".join(errors) + "); install EGL (libegl1) or "
                    "OSMesa (libosmesa6), or set MUJOCO_GL to a backend that works here")


# ================================================================================================================
# Rendering
# ================================================================================================================
def camera_names(model) -> list[str]:
    mujoco = _mj()
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]


def default_camera(model) -> str:
    return DEFAULT_CAMERA if DEFAULT_CAMERA in camera_names(model) else FREE_CAMERA


class Panels:
    """Renders a qpos of the real env's model in a scratch `MjData` (the real env's data is never touched)."""

    def __init__(self, task, env, width: int, height: int, camera: str | None = None):
        mujoco = _mj()
        from bench.problem import env_family

        self.task, self.family = task, env_family(task)
        u = env.unwrapped
        self.model = u.model
        # Visual-only settings of the shared model: an offscreen buffer large enough, and a shadow map sized to the
        # frame (the models ask for 4096^2, which dominates software-GL render time at small frame sizes).
        vis = self.model.vis
        vis.global_.offwidth = max(vis.global_.offwidth, width)
        vis.global_.offheight = max(vis.global_.offheight, height)
        vis.quality.shadowsize = min(vis.quality.shadowsize, 1 << max(8, math.ceil(math.log2(4 * max(width, height)))))
        try:
            self.renderer = mujoco.Renderer(self.model, height, width)
        except Exception as e:  # noqa: BLE001  (mujoco.FatalError, GL errors)
            raise UserError(f"offscreen rendering failed (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')}): "
                            f"{str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}") from None
        self.scratch = mujoco.MjData(self.model)
        self.fit_data = mujoco.MjData(self.model)
        name = camera or default_camera(self.model)
        if name == FREE_CAMERA:
            cam = mujoco.MjvCamera()
            mujoco.mjv_defaultFreeCamera(self.model, cam)
            cfg = getattr(getattr(u, "mujoco_renderer", None), "default_cam_config", None) or {}
            for key, value in cfg.items():
                if isinstance(getattr(cam, key), np.ndarray):
                    getattr(cam, key)[:] = value
                else:
                    setattr(cam, key, value)
            self.camera = cam
        else:
            self.camera = name
        self.camera_name = name

    def close(self) -> None:
        self.renderer.close()

    def _goal_marker(self, env, qpos: np.ndarray) -> None:
        """The Shadow Hand's goal block, placed as its `_render_callback` does."""
        u = env.unwrapped
        if self.family != "block" or getattr(u, "goal", None) is None:
            return
        mujoco = _mj()
        goal = np.asarray(u.goal, dtype=np.float64).copy()
        if getattr(u, "target_position", None) == "ignore":
            goal[0] += BLOCK_TARGET_OFFSET_X
        adr = self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "target:joint")]
        qpos[adr:adr + 7] = goal

    def render_qpos(self, env, qpos) -> np.ndarray:
        mujoco = _mj()
        d, real = self.scratch, env.unwrapped.data
        d.qpos[:] = qpos
        self._goal_marker(env, d.qpos)
        d.qvel[:] = 0.0
        d.mocap_pos[:], d.mocap_quat[:] = real.mocap_pos, real.mocap_quat
        mujoco.mj_forward(self.model, d)
        self.renderer.update_scene(d, camera=self.camera)
        return self.renderer.render().copy()

    def real(self, env) -> np.ndarray:
        return self.render_qpos(env, env.unwrapped.data.qpos)

    def ghost(self, env, obs) -> tuple[np.ndarray, np.ndarray]:
        q = ghost_qpos(self.task, obs, env.unwrapped.data.qpos, self.model, self.fit_data)
        return self.render_qpos(env, q), q


# ================================================================================================================
# Filming one evaluation episode
# ================================================================================================================
class _Recorder:
    """The `run_batch` hook: renders episode `b` at every step of the selected plan(s)."""

    def __init__(self, task, b: int, plan_index: int | None, scale, width: int, height: int, camera):
        self.task, self.b, self.plan_index = task, b, plan_index
        self.scale = None if scale is None else np.asarray(scale, dtype=np.float64)
        self.size, self.camera = (width, height), camera
        self.panels: Panels | None = None
        self.frames: list[Frame] = []
        self.plan_no, self.pred, self.finished, self.render_s, self.setup_s = -1, None, False, 0.0, 0.0

    def _wanted(self) -> bool:
        return self.plan_index is None or self.plan_index == self.plan_no

    def __call__(self, *, step, k, envs, plan, states, done):
        if self.finished:
            return
        if k == 0:
            import torch

            self.plan_no += 1
            self.pred = None if plan.states is None else plan.states.detach().to("cpu", torch.float64).numpy()[self.b]
            if self._wanted() and (self.plan_index is not None or step == 0):
                self._capture(envs[self.b], step, 0, states[self.b])
            return
        if self._wanted():
            self._capture(envs[self.b], step, k, states[self.b])
        if done[self.b] or (self.plan_index is not None and self.plan_no > self.plan_index):
            self.finished = True

    def _capture(self, env, step: int, k: int, state) -> None:
        if self.panels is None:
            t_setup = time.perf_counter()
            self.panels = Panels(self.task, env, *self.size, camera=self.camera)
            self.setup_s = time.perf_counter() - t_setup
        t0 = time.perf_counter()
        real = self.panels.real(env)
        pred = self.pred[k] if self.pred is not None and k < self.pred.shape[0] else None
        if pred is None:  # the plan is shorter than the steps executed from it: no state to show
            ghost, l2 = (real // 4).astype(np.uint8), None
        else:
            diff = pred - np.asarray(state, dtype=np.float64)
            if self.scale is not None:
                diff = diff / self.scale
            l2 = float(np.linalg.norm(diff[None], axis=-1)[0])  # the row norm bench.evaluation takes
            ghost, _ = self.panels.ghost(env, pred)
        self.frames.append(Frame(step, self.plan_no, k, l2, k >= 1 and l2 is not None, real, ghost))
        self.render_s += time.perf_counter() - t0


def film_episode(planner, task, cfg, *, try_idx: int = 0, seed_index: int = 0, plan_index: int | None = None,
                 scale=None, width: int = 320, height: int = 240, camera: str | None = None,
                 meta: dict | None = None) -> Film:
    """Run try `try_idx` of the evaluation (all `cfg.seeds` episodes, as `bench.evaluation.evaluate`) and film
    episode `seed_index`. `plan_index` None: every step; K: plan K's segment only."""
    from bench.evaluation import episode_seed, generator_seed, noise_generator, run_batch

    if not 0 <= seed_index < cfg.seeds:
        raise ValueError(f"seed index {seed_index} is outside the batch of {cfg.seeds} seeds")
    seeds = [episode_seed(try_idx, i, cfg.split) for i in range(cfg.seeds)]
    gseed = generator_seed(try_idx, cfg.seeds, cfg.split)
    gen = noise_generator(gseed)  # the evaluation's noise stream, on every device
    rec = _Recorder(task, seed_index, plan_index, scale, width, height, camera)
    was_training = planner.training
    planner.eval()
    try:
        res = run_batch(planner, task, seeds, cfg, scale=scale, generator=gen, meta=meta, on_step=rec)
    finally:
        planner.train(was_training)
        if rec.panels is not None:
            rec.panels.close()
    record = {**res.records[seed_index], "seed_index": seed_index, "generator_seed": gseed}
    return Film(rec.frames, record, seeds, gseed, res.plan_calls, rec.render_s, rec.setup_s,
                rec.panels.camera_name if rec.panels else (camera or ""))


# ================================================================================================================
# Command line
# ================================================================================================================
def _parser(command: str = COMMAND) -> argparse.ArgumentParser:
    p = _Parser(prog=f"python -m {command}", description=__doc__.split("\n\n")[0])
    p.add_argument("--method", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--preset", default="smoke")
    p.add_argument("--data-root", default=None, help="Minari datasets root (default $MINARI_DATASETS_PATH)")
    p.add_argument("--ckpt-dir", default=None)
    p.add_argument("--try", dest="try_idx", type=int, default=0, metavar="N", help="evaluation try (default 0)")
    p.add_argument("--seed-index", type=int, default=0, help="episode of the try's batch (default 0)")
    p.add_argument("--plan-index", default="all", help="film only plan K's segment, or all (default)")
    p.add_argument("--out", default=None, help="output folder (default $DEXBENCH_HOME/renders)")
    p.add_argument("--format", default="gif", help="gif (default) or mp4 (needs ffmpeg)")
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--width", type=int, default=320, help="width of each panel")
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--max-steps", type=int, default=None, help="cut the episode after N steps")
    p.add_argument("--camera", default=None,
                   help=f"a camera of the model, or {FREE_CAMERA!r} (default: {DEFAULT_CAMERA!r} where the model "
                        f"has it, else {FREE_CAMERA!r})")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    return p


def _validate_args(a) -> None:
    """Checks that need no simulator or model."""
    if a.format not in FORMATS:
        raise UserError(f"unknown format {a.format!r}; valid formats: {', '.join(FORMATS)}")
    if a.format == "mp4" and ffmpeg_exe() is None:
        raise UserError("--format mp4 needs an ffmpeg encoder (ffmpeg on PATH or imageio-ffmpeg); none is "
                        "installed here: use --format gif")
    if a.device not in DEVICES:
        raise UserError(f"unknown device {a.device!r}; valid: {', '.join(DEVICES)}")
    if not (a.fps > 0 and math.isfinite(a.fps)):
        raise UserError(f"--fps must be positive (got {a.fps:g})")
    for name in ("width", "height"):
        v = getattr(a, name)
        if not 16 <= v <= MAX_SIZE:
            raise UserError(f"--{name} must be in [16, {MAX_SIZE}] (got {v})")
    if a.max_steps is not None and a.max_steps <= 0:
        raise UserError(f"--max-steps must be positive (got {a.max_steps})")
    if a.try_idx < 0:
        raise UserError(f"--try must be >= 0 (got {a.try_idx})")
    if a.plan_index == "all":
        a.plan = None
    else:
        try:
            a.plan = int(a.plan_index)
        except ValueError:
            raise UserError(f"--plan-index must be a plan number or 'all' (got {a.plan_index!r})") from None
        if a.plan < 0:
            raise UserError(f"--plan-index must be >= 0 (got {a.plan})")


def _validate_names(a) -> None:
    """The names resolved once (`a.spec`, a `RunSpec`), and the checks that need them."""
    from bench.evaluation import SEEDS_PER_TRY
    from bench.evaluation.run_spec import MethodUnavailable, resolve_run
    from bench.presets import UnknownPresetError
    from bench.tasks import UnknownTaskError

    try:
        a.spec = resolve_run(a.method, a.task, a.preset, max_episode_steps=a.max_steps)
    except (UnknownPresetError, UnknownTaskError, MethodUnavailable) as e:
        raise UserError(str(e)) from None
    preset, a.task_spec = a.spec.preset, a.spec.task
    try:
        cls = a.spec.entry.planner_class()
    except (ImportError, ValueError, TypeError, KeyError) as e:
        raise UserError(f"method {a.method} is not available: {e}") from None
    if not getattr(cls, "predicts_states", True):
        raise UserError(f"method {a.method} predicts actions only (no states): it has no ghost to film")
    if a.plan is not None:
        from bench.evaluation import horizons_for

        try:
            config = a.spec.entry.make_config(preset.planner)
        except TypeError as e:
            raise UserError(f"method {a.method} does not take the {preset.name} settings ({e})") from None
        every = horizons_for(a.task_spec, train_horizon=getattr(config, "horizon", None)).replan_every
        length = a.max_steps or preset.protocol.max_episode_steps or a.task_spec.max_episode_steps
        _check_plan_index(a.plan, length, every)
    seeds = preset.protocol.seeds
    if not 0 <= a.seed_index < seeds:
        raise UserError(f"--seed-index must be in [0, {seeds - 1}]: the {preset.name} preset evaluates {seeds} "
                        f"seeds per try (got {a.seed_index})")
    if a.try_idx >= SEEDS_PER_TRY:
        raise UserError(f"--try must be below {SEEDS_PER_TRY} (got {a.try_idx})")
    if a.try_idx >= preset.protocol.tries:
        print(f"note: the {preset.name} preset evaluates {preset.protocol.tries} tries; try {a.try_idx} is not in "
              "its tables", file=sys.stderr)
    if a.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise UserError("--device cuda: no CUDA device is available")


def _check_plan_index(plan: int, length: int, replan_every: int) -> None:
    n_plans = math.ceil(length / replan_every)
    if plan >= n_plans:
        raise UserError(f"--plan-index {plan}: the episode has {n_plans} plans ({length} steps, replanning every "
                        f"{replan_every}); valid: 0..{n_plans - 1} or all")


def _validate_camera(a) -> None:
    env = a.task_spec.make_env()
    try:
        names = camera_names(env.unwrapped.model)
    finally:
        env.close()
    if a.camera is not None and a.camera not in (*names, FREE_CAMERA):
        raise UserError(f"unknown camera {a.camera!r} for {a.task}; valid cameras: {', '.join([*names, FREE_CAMERA])}")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def write_film(a) -> dict:
    """Film the episode the validated arguments `a` name; write the video, the filmstrip and the JSON record."""
    from bench.evaluation.cell import MethodUnavailable, dexbench_home, prepare_run
    from bench.data import DataError, state_scale

    task = a.task_spec
    try:
        prep = prepare_run(a.spec, data_root=a.data_root, ckpt_dir=a.ckpt_dir, device=a.device, train=False,
                           log=_log, lazy_data=True)
    except MethodUnavailable as e:
        raise UserError(str(e)) from None
    except DataError as e:
        raise UserError(str(e)) from None
    planner = prep.planner
    cfg = prep.eval_config(max_episode_steps=a.max_steps, device=a.device, timing_episodes=0, progress=False)
    if a.plan is not None:  # cut the episode after plan K (the plans before it do not depend on its length)
        length = int(cfg.max_episode_steps or task.max_episode_steps)
        _check_plan_index(a.plan, length, cfg.replan_every)
        cfg = dataclasses.replace(cfg, max_episode_steps=min(length, (a.plan + 1) * cfg.replan_every))
    train_info = prep.ensure_trained(a.device, log=_log)

    _log(f"filming {task.id} try {a.try_idx} seed {a.seed_index} (batch of {cfg.seeds}, "
         f"{cfg.max_episode_steps or task.max_episode_steps} steps, plan {cfg.plan_horizon} / replan "
         f"{cfg.replan_every}; MUJOCO_GL={os.environ.get('MUJOCO_GL', '')})")
    t0 = time.perf_counter()
    film = film_episode(planner, task, cfg, try_idx=a.try_idx, seed_index=a.seed_index, plan_index=a.plan,
                        scale=state_scale(prep.data), width=a.width, height=a.height, camera=a.camera,
                        meta={"task": task.id, "method": a.method, "try": a.try_idx})
    episode_s = time.perf_counter() - t0
    if not film.frames:
        raise UserError("no frames were filmed (the episode ended before the selected plan)")

    out_dir = Path(a.out).expanduser() if a.out else dexbench_home() / "renders"
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{task.id}_{a.method}_{prep.preset.name}_try{a.try_idx}_seed{a.seed_index}"
    stem += "" if a.plan is None else f"_plan{a.plan}"
    video, strip, meta_path = (out_dir / f"{stem}.{a.format}", out_dir / f"{stem}_strip.png",
                               out_dir / f"{stem}.json")
    t1 = time.perf_counter()
    images = compose(film.frames)
    try:
        (write_gif if a.format == "gif" else write_mp4)(images, video, a.fps)
    except FilmWriteError as e:
        raise UserError(str(e)) from None
    seed = film.record["seed"]
    write_filmstrip(film.frames, strip, f"{a.method} on {task.id}, seed {seed}: simulator (top) vs planned states "
                                        "(ghost, bottom)")
    write_s = time.perf_counter() - t1
    gm = ghost_map(task)
    out = {
        "kind": "dexbench.render",
        "format_version": 1,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command_line": " ".join(["python", "-m", a.command, *map(shlex.quote, a.argv)]),
        "method": a.method,
        "task": task.id,
        "preset": prep.preset.name,
        "try": a.try_idx,
        "seed_index": a.seed_index,
        "seed": seed,
        "generator_seed": film.generator_seed,
        "batch_seeds": film.seeds,
        "plan_index": "all" if a.plan is None else a.plan,
        "steps": film.record["steps"],
        "plans": film.plans,
        "success": film.record["success"],
        "return": film.record["return"],
        "ghost_l2_episode": film.record["ghost_l2"],  # bench.evaluation's episode value
        "frames": [{"frame": i, "step": f.step, "plan": f.plan, "k": f.k, "ghost_l2": f.ghost_l2,
                    "scored": f.scored} for i, f in enumerate(film.frames)],
        "ghost_l2_per_frame": [f.ghost_l2 for f in film.frames],
        "ghost_l2_units": "|| (predicted - reached) / state_scale(data) ||_2 (bench.evaluation)",
        "ghost_mapping": {"qpos_from_prediction": list(gm.set_qpos), "obs_shown": list(gm.set_obs)},
        "checkpoint": {"key": prep.model_key, "run_dir": str(prep.run_dir),
                       "trained": bool(train_info.get("trained"))},
        "dataset": {"id": prep.data.dataset_id, "hash": prep.data.dataset_hash},
        "eval_config": dataclasses.asdict(cfg),
        "render": {"width": a.width, "height": a.height, "camera": film.camera, "fps": a.fps, "format": a.format,
                   "gl": os.environ.get("MUJOCO_GL", ""), "frames": len(film.frames),
                   "render_ms_per_frame": film.ms_per_frame, "gl_setup_s": film.setup_s, "episode_s": episode_s,
                   "write_s": write_s},
        "files": {"video": str(video), "filmstrip": str(strip), "json": str(meta_path)},
    }
    tmp = meta_path.with_name(meta_path.name + ".tmp")
    tmp.write_text(json.dumps(out, indent=1, allow_nan=False))
    os.replace(tmp, meta_path)
    return out


def main(argv: list[str] | None = None, command: str = COMMAND) -> int:
    """The command line; `command` is the module name the record's command line gives (`bench.report.render`
    for the film's former name)."""
    argv_list = list(sys.argv[1:] if argv is None else argv)
    try:
        a = _parser(command).parse_args(argv_list)
        a.argv, a.command = argv_list, command
        _validate_args(a)
        _validate_names(a)
        select_gl()
        _validate_camera(a)
        out = write_film(a)
        g = out["ghost_l2_episode"]
        print(f"{out['method']} on {out['task']} seed {out['seed']}: {out['steps']} steps, {len(out['frames'])} "
              f"frames, ghost L2 {'n/a' if g is None else f'{g:.3f}'} (episode), "
              f"{out['render']['render_ms_per_frame']:.0f} ms/frame\n"
              + "\n".join(f"{k}: {v}" for k, v in out["files"].items()))
        return 0
    except UserError as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
