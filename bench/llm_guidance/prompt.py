"""Stage 1: the task prompt, built from ``methods/guidance/prompt_template.md`` and the task's registry entry.

The environment description is generated from the task's real named state layout (``bench.tasks`` layout
fields, their documented meanings and roles) and from ``bench.problem.planning_problem`` (extra named slices,
roles, goal vector, inpainted goal dims, contact threshold, guidance scale), never written per task by hand.
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from methods.guidance.user import MAX_RANGE

TEMPLATE = Path(__file__).resolve().parents[2] / "methods" / "guidance" / "prompt_template.md"
PARTS = ("1. Function purpose", "2. Guidance structure: two phases", "3. Environment description",
         "4. Function prototype", "5. Task instruction", "6. Few-shot hints")
DEFAULT_TIME_LIMIT = 10.0

# What each guidance role means (roles are named in bench/problem.py; unknown roles are listed without a note).
ROLE_NOTES = {
    "hand": "the robot hand (joint angles, palm position where observed)",
    "palm": "the palm position (the hand's reference point for reaching)",
    "contact": "where the hand must be to act on the object (phase 1 target)",
    "contact_offset": "hand-minus-contact vector; its norm is the hand-to-contact distance",
    "object": "the object's state: it should change only in phase 2, and smoothly",
    "goal_quantity": "the state entries the goal is about (what success is measured on)",
    "goal": "the goal as it appears in the observation",
    "fingers": "finger joints",
    "wrist": "wrist joints",
    "nail": "the nail (its head position and touch sensor)",
}


@dataclass
class Prompt:
    task_id: str
    instruction: str
    system: str
    user: str
    parts: dict[str, str] = field(default_factory=dict)  # heading -> body of the six parts
    template_sha256: str = ""

    @property
    def sha256(self) -> str:
        return hashlib.sha256((self.system + "\n\x00\n" + self.user).encode()).hexdigest()

    def messages(self) -> list[dict]:
        return [{"role": "system", "content": self.system}, {"role": "user", "content": self.user}]

    def text(self) -> str:
        return f"[system]\n{self.system}\n\n[user]\n{self.user}\n"


# ---------------------------------------------------------------------------------------------------------------
# Environment description
# ---------------------------------------------------------------------------------------------------------------
def _unit(name: str, meaning: str) -> str:
    """Physical unit of a layout field, inferred from its documented meaning and its name."""
    m, n = meaning.lower(), name.lower()
    if "quaternion" in m:
        return "unit quaternion"
    if "unit vector" in m or "axis" in n:
        return "unitless (direction)"
    if "flag" in m or "flag" in n or "sensor" in m or "touch" in n:
        return "unitless"
    if "velocit" in m or n.endswith(("qvel", "vel")):
        return "m/s, rad/s"
    if "slides" in m:
        return "m (slides), rad (hinges)"
    if "slide" in n or "insertion" in n:
        return "m"
    if n.endswith("qpos") or "hand joints" in m:
        return "rad"
    if "position" in m or "pos" in n or "_minus_" in n or n in ("palm", "handle"):
        return "m"
    if any(w in m for w in ("euler", "rad", "angle", "joint", "rotation")) or "joint" in n \
            or n in ("arm_rot", "wrist", "fingers", "latch", "hinge"):
        return "rad"
    if "slide" in m:
        return "m"
    return ""


def _idx(a: int, b: int) -> str:
    return f"{a}" if b == a + 1 else f"{a}:{b}"


def environment_description(task, problem) -> str:
    """Markdown description of ``task``'s state layout, roles, goal and actions, generated from the registry."""
    layout = task.layout
    doc = dict(layout.doc)
    fields = dict(problem.fields)
    lines = [
        f"Task `{task.id}`: {task.description}.",
        f"Simulator: MuJoCo, environment `{task.env_id}`; an episode lasts at most {task.max_episode_steps} control "
        "steps; the planner re-plans every few steps, so your function scores short plans of H steps.",
        f"Goal: {task.goal_space.description}.",
        f"Success rule: {task.rule.describe()}.",
    ]
    if task.split is not None:
        s = task.split
        lines.append(f"Goal split: trained on goals with {s.quantity} on the {s.train_side} side; tested on the "
                     f"{s.test_side} side, which the training data never shows (the guidance must carry the plan "
                     "there).")
    key = f" (the flat `{layout.obs_key}` entry of the env's dict observation)" if layout.obs_key else ""
    lines += [
        "",
        f"State vector{key}: obs_dim = {problem.obs_dim}. Index the last axis of the *unnormalised* states "
        "`states = self.unnormalize_obs(normed_obs)`, shape (B, H, obs_dim), or use `self.field(states, name)`.",
        "",
        "| field | index | size | unit | meaning |",
        "|---|---|---|---|---|",
    ]
    spans = sorted(fields.items(), key=lambda kv: (kv[1][0], -(kv[1][1] - kv[1][0])))
    for name, (a, b) in spans:
        meaning = doc.get(name, "")
        parent = next((p for p, (pa, pb) in spans if p != name and pa <= a and b <= pb and (pb - pa) > (b - a)), None)
        if parent:
            meaning = (meaning + "; " if meaning else "") + f"part of `{parent}`"
        if name not in layout.names:
            meaning = (meaning + "; " if meaning else "") + "named by the planning problem (not in the env layout)"
        lines.append(f"| `{name}` | {_idx(a, b)} | {b - a} | {_unit(name, doc.get(name, ''))} | {meaning} |")
    lines += ["", "Roles (groups of fields with a fixed meaning for guidance):"]
    for role, members in problem.roles.items():
        dims = problem.role_dims(role)
        note = ROLE_NOTES.get(role, "")
        if role == "contact" and problem.in_hand:
            note = "where the object is held (it is in the hand from the first step)"
        where = ", ".join(f"`{m}`" for m in members) if members else "(none: not observed in this task)"
        rng = f" (state indices {_ranges(dims)})" if dims else ""
        lines.append(f"- `{role}`: {where}{rng}" + (f" -- {note}" if note else ""))
    lines += ["", _contact_text(problem), ""]
    goal = np.asarray(task.goal_vector(task.sample_goal_for_seed(0)), dtype=float)
    gd, gv = _inpaint(problem, goal)
    gnames = _names_of(fields, gd)
    lines += [
        f"Goal vector `kwargs['goal']`: shape (B, {problem.goal_dim}), physical units, one row per plan "
        f"(all rows equal within an episode); e.g. for episode seed 0: {_fmt(goal)}.",
        f"The goal expressed on the state: state indices `goal_normed_dims` = {gd} ({gnames}) should reach "
        f"{_fmt(gv)} (physical; `kwargs['goal_normed']` holds the same targets normalised).",
        f"Actions: {problem.action_dim} actuator commands per step; `self.unnormalize_actions(normed_actions)` gives "
        "the env's action in [-1, 1] per actuator (position targets of the hand's joints, scaled).",
        f"The planner multiplies the gradient of your score by a guidance scale of {problem.guidance_scale:g} and "
        "clips large steps, so a score of order 10-100 at the start of an episode is a good size.",
    ]
    return "\n".join(lines)


def _ranges(dims: list[int]) -> str:
    out, start = [], None
    for i, d in enumerate(dims):
        if start is None:
            start = d
        if i + 1 == len(dims) or dims[i + 1] != d + 1:
            out.append(_idx(start, d + 1))
            start = None
    return ", ".join(out)


def _names_of(fields: dict, dims: list[int]) -> str:
    names = [n for n, (a, b) in fields.items() if set(range(a, b)) <= set(dims) and b > a]
    # keep the widest names only (drop a field contained in another listed one)
    keep = [n for n in names if not any(m != n and fields[m][0] <= fields[n][0] and fields[n][1] <= fields[m][1]
                                        and fields[m] != fields[n] for m in names)]
    return ", ".join(f"`{n}`" for n in keep) or "no named field"


def _inpaint(problem, goal: np.ndarray) -> tuple[list[int], np.ndarray]:
    import torch

    dims, values = problem.goal_inpaint(torch.as_tensor(goal, dtype=torch.float32)[None])
    return [int(d) for d in dims], values[0].detach().numpy().astype(float)


def _fmt(x: np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.4g}" for v in np.asarray(x, dtype=float).ravel()) + "]"


def _contact_text(problem) -> str:
    if problem.in_hand:
        return ("Phase switch: this is an in-hand task; the object is held from the first step, so every plan is "
                "in phase 2 (use m = 1; there is no reaching phase).")
    off = problem.roles.get("contact_offset", ())
    palm, contact = problem.roles.get("palm", ()), problem.roles.get("contact", ())
    if off:
        how = f"the norm of `{off[0]}` (state indices {_ranges(problem.role_dims('contact_offset'))})"
    elif palm and contact:
        how = f"the norm of `{palm[0]}` - `{contact[0]}`"
    else:
        how = "not observable in this task"
    return (f"Phase switch: the hand-to-contact distance is {how}, in metres; phase 2 starts below "
            f"{problem.contact_threshold:g} m (`self.problem.contact_threshold`). Use the current state "
            "`states[:, 0]` for the switch.")


# ---------------------------------------------------------------------------------------------------------------
# Template
# ---------------------------------------------------------------------------------------------------------------
def _read_template(path: Path) -> tuple[str, str, dict[str, str], str]:
    raw = path.read_text()
    sha = hashlib.sha256(raw.encode()).hexdigest()
    text = re.sub(r"<!--.*?-->\n?", "", raw, flags=re.S)
    main, *blocks = re.split(r"^@@hints[ \t]+", text, flags=re.M)
    hints = {}
    for b in blocks:
        name, _, body = b.partition("\n")
        hints[name.strip()] = body.strip()
    if not main.lstrip().startswith("## System"):
        raise ValueError(f"{path}: the template must start with a '## System' section")
    body = main.lstrip()[len("## System"):]
    system, sep, user = body.partition("\n## ")
    if not sep:
        raise ValueError(f"{path}: no user part after the System section")
    return system.strip(), ("## " + user).strip(), hints, sha


def _fill(text: str, values: dict[str, str], path: Path) -> str:
    missing = sorted(set(re.findall(r"\{\{(\w+)\}\}", text)) - set(values))
    if missing:
        raise ValueError(f"{path}: unknown placeholder(s) {', '.join(missing)}")
    return re.sub(r"\{\{(\w+)\}\}", lambda m: values[m.group(1)], text)


def build_prompt(task, instruction: str, *, time_limit: float = DEFAULT_TIME_LIMIT,
                 template: str | Path | None = None) -> Prompt:
    """The stage-1 prompt for ``task`` (a ``TaskSpec`` or id) and a free-text instruction."""
    from bench.problem import env_family, planning_problem
    from bench.tasks import get_task

    if isinstance(task, str):
        task = get_task(task)
    problem = planning_problem(task)
    path = Path(template) if template else TEMPLATE
    system, user, hints, sha = _read_template(path)
    fam = env_family(task)
    hint_text = "\n".join(h for h in (hints.get("common", ""), hints.get(fam, "")) if h)
    phase_note = ("For this task the object is already in the hand: every plan is in phase 2 (m = 1)."
                  if problem.in_hand else "For this task the switch distance is described at the end of part 3.")
    values = {
        "environment": environment_description(task, problem),
        "instruction": instruction.strip(),
        "hints": hint_text,
        "phase_note": phase_note,
        "contact_threshold": f"{problem.contact_threshold:g}",
        "obs_dim": str(problem.obs_dim),
        "action_dim": str(problem.action_dim),
        "goal_dim": str(problem.goal_dim),
        "time_limit": f"{time_limit:g}",
        "max_range": f"{MAX_RANGE:,}",
    }
    system = _fill(system, values, path)
    user = _fill(user, values, path)
    parts = {}
    for chunk in re.split(r"^## ", user, flags=re.M):
        head, _, body = chunk.partition("\n")
        if head.strip():
            parts[head.strip()] = body.strip()
    return Prompt(task.id, instruction.strip(), system, user, parts, sha)


__all__ = ["DEFAULT_TIME_LIMIT", "PARTS", "Prompt", "TEMPLATE", "build_prompt", "environment_description"]
