"""Stage 2: ask the model, extract and validate its code, feed every failure back, write the validated guide.

Each round: send the task prompt and the earlier attempts that fit the model's context (``budget``: each attempt's
code, not its prose, and its report; the reply bounded by ``max_tokens``), take the reply's code
(``client.extract_code``), validate it (``validate.Validator``: static allow-list first, then the sandboxed
dummy-batch run), append one JSON line to the round log. A failure goes back to the model as a user message naming
the check, the line and what to fix. The first valid candidate ends the loop and is written as a guide
file: a comment header with the provenance (task, instruction, model, rounds, validation report, the full
prompt) followed by the code exactly as validated, then re-checked as a whole with ``load_guide_file``. A sidecar
``<stem>.json`` holds the same provenance as data; the round log ``<stem>.rounds.jsonl`` is written in every case
(it is also what ``ReplayBackend`` reads for an offline rerun). The guide file's text depends only on the prompt,
the model name and the replies (no clocks), so a replay reproduces it byte for byte.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from bench.llm_guidance.budget import DEFAULT_MAX_TOKENS, ContextBudget, ContextError
from bench.llm_guidance.client import BackendError, extract_code
from bench.llm_guidance.prompt import Prompt, build_prompt
from bench.llm_guidance.validate import ValidationReport, Validator

__all__ = ["GenerationResult", "feedback_message", "generate", "guide_text", "side_paths"]

CODE_FILENAME = "guidance_fn.py"  # the name line numbers in feedback refer to (the extracted code)

FIX_HINTS = {
    "no-code": "Reply with the complete file in one ```python fenced block that defines guidance_fn.",
    "static": "The file is checked before anything runs. Import only torch, math and numpy; no file, network or "
              "process access, no exec/eval/getattr, no underscore attributes or dunder names, no while/try/class; "
              "no in-place writes (build new tensors: x = x + y, not x += y, x[...] = v, x.add_(), .data or out=).",
    "load": "Module level may only hold imports, constants and function definitions; make sure those run.",
    "runtime": "Check the indices and shapes against part 3 of the first message (obs_dim {obs_dim}, "
               "action_dim {action_dim}, goal (B, {goal_dim})); the batch size B and the horizon H vary, so do "
               "not hard-code them.",
    "shape": "Return a float tensor of shape (B,): reduce over the feature axis and over the horizon "
             "(e.g. .sum(-1) then .mean(dim=1)).",
    "non-finite": "Guard divisions, square roots, logs and normalisations with a small epsilon (e.g. 1e-8).",
    "differentiability": "Keep the score a differentiable function of normed_obs and normed_actions: no .detach(), "
                         ".item(), float(), .numpy() on steered terms, no Python branching on tensor values "
                         "(blend with a mask instead), and include the dynamics term "
                         "dyn_model(normed_obs[:, :-1], normed_actions[:, :-1]) so the actions are part of it.",
    "in-place": "Never write into the inputs (or into tensors that share their memory, such as .detach() or "
                ".numpy() views of them) and never change self except self.scaling_factors; build new tensors.",
    "timeout": "It must be fast: avoid Python loops over large ranges; use vectorised tensor operations over "
               "the batch and the horizon.",
    "crash": "The process running your code died (for example by exhausting memory); keep tensors small "
             "(the inputs are only B x H x obs_dim).",
    "validation": "Fix the problem named above.",
}
STAGE_NAMES = {
    "no-code": "code extraction", "static": "static allow-list check (nothing was executed)",
    "load": "loading", "runtime": "dummy-batch run", "shape": "output shape check",
    "non-finite": "finiteness check", "differentiability": "differentiability check",
    "in-place": "no-in-place check", "timeout": "time limit", "crash": "sandbox", "validation": "validation",
}


@dataclass
class GenerationResult:
    ok: bool
    task_id: str
    prompt: Prompt
    rounds: list[dict] = field(default_factory=list)
    code: str | None = None
    report: ValidationReport | None = None
    guide_path: Path | None = None
    sidecar_path: Path | None = None
    log_path: Path | None = None

    @property
    def n_rounds(self) -> int:
        return len(self.rounds)


def side_paths(out: Path) -> tuple[Path, Path]:
    """(sidecar JSON, round log JSONL) next to the guide file ``out``."""
    out = Path(out)
    return out.with_name(out.stem + ".json"), out.with_name(out.stem + ".rounds.jsonl")


def feedback_message(report: ValidationReport, code: str | None, problem, round_no: int, max_rounds: int) -> str:
    """What the model is told after a failed round: which check, where, what is wrong, what to fix."""
    stage = STAGE_NAMES.get(report.stage, report.stage)
    lines = [f"Round {round_no} of {max_rounds}: your file was rejected by the {stage}."]
    src = (code or "").splitlines()
    for p in report.problems[:8]:
        line = int(p.get("line") or 0)
        where = f"line {line}" if line else "the file"
        lines.append(f"- {where}: {p['reason']}")
        if 0 < line <= len(src):
            lines.append(f"      {line} | {src[line - 1].strip()}")
    if len(report.problems) > 8:
        lines.append(f"- ... and {len(report.problems) - 8} more problem(s)")
    hint = FIX_HINTS.get(report.stage, FIX_HINTS["validation"]).format(
        obs_dim=problem.obs_dim, action_dim=problem.action_dim, goal_dim=problem.goal_dim)
    lines += ["", f"How to fix: {hint}",
              "Send the complete corrected file (not a diff) in one ```python block."]
    return "\n".join(lines)


def _comment(text: str) -> list[str]:
    out = []
    for line in text.replace("\r\n", "\n").replace("\r", "\n").split("\n"):
        line = "".join(c for c in line if c == "\t" or c >= " ")  # no control characters in comments
        out.append(("# " + line).rstrip())
    return out


def guide_text(code: str, prompt: Prompt, model: str, rounds: list[dict], report: ValidationReport,
               sidecar_name: str, log_name: str) -> str:
    """The guide file: provenance as comments (invisible to the allow-list), then the validated code."""
    history = [f"round {r['round']}: {r['summary']}" for r in rounds]
    head = [
        "LLM-generated guidance function (python -m bench.llm_guidance). Validated before it was written.",
        f"task: {prompt.task_id}",
        f"instruction: {prompt.instruction}",
        f"model: {model}",
        f"rounds: {len(rounds)} (accepted in round {len(rounds)}; line numbers refer to each reply's code)",
        *[f"  {h}" for h in history],
        "validation report:",
        *[f"  - {c}" for c in report.checks if not c.startswith("finished in")],
        f"  - time limit {report.time_limit_s:g} s per validation run (wall time: see the sidecar)",
        f"prompt sha256: {prompt.sha256} (template sha256 {prompt.template_sha256})",
        f"provenance as data: {sidecar_name}; every round: {log_name}",
        "",
        "---- prompt: system message ----",
        prompt.system,
        "---- prompt: user message ----",
        prompt.user,
        "---- end of prompt ----",
    ]
    return "\n".join(_comment("\n".join(head))) + "\n\n" + code


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def generate(task, instruction: str, backend, *, out: str | Path | None = None, max_rounds: int = 4,
             time_limit: float = 10.0, validator: Validator | None = None, log_path: str | Path | None = None,
             progress: Callable[[str], None] | None = None, max_tokens: int = DEFAULT_MAX_TOKENS,
             context_tokens: int | None = None) -> GenerationResult:
    """Run the two-stage pipeline for ``task`` (id or ``TaskSpec``). Writes the round log (to ``log_path`` or next
    to ``out``) in every case and, if a round validates and ``out`` is given, the guide file and its sidecar.
    Each request bounds its reply to ``max_tokens`` and fits the model's context (``context_tokens``, else what the
    server reports; ``budget.ContextBudget``). Raises ``BackendError`` when the model cannot be asked, or the task
    prompt does not fit its context (the round log so far is kept)."""
    from bench.problem import planning_problem
    from bench.tasks import get_task
    from methods.guidance.user import load_guide_file

    if max_rounds < 1:
        raise ValueError("max_rounds must be at least 1")
    task = get_task(task) if isinstance(task, str) else task
    problem = planning_problem(task)
    say = progress or (lambda _msg: None)
    prompt = build_prompt(task, instruction, time_limit=time_limit)
    out = Path(out) if out is not None else None
    sidecar, default_log = side_paths(out) if out is not None else (None, None)
    log_path = Path(log_path) if log_path is not None else default_log
    own_validator = validator is None
    validator = validator or Validator(time_limit=time_limit)
    result = GenerationResult(False, task.id, prompt, log_path=log_path)
    base = prompt.messages()
    attempts: list[tuple[str, str]] = []  # (code, feedback) of each rejected round
    info = backend.describe()
    if context_tokens is None:
        probe = getattr(backend, "context_tokens", None)
        context_tokens = probe() if callable(probe) else None
    budget = ContextBudget(context_tokens, max_tokens)
    info = {**info, "context_tokens": context_tokens, "max_tokens": max_tokens}
    recorded = getattr(backend, "prompt_sha256", None)
    if recorded and recorded != prompt.sha256:
        say("warning: the replayed replies were recorded for a different prompt (other instruction or template); "
            "they are replayed as they are")
    log = None
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = log_path.open("w")
    try:
        for rnd in range(1, max_rounds + 1):
            say(f"round {rnd}/{max_rounds}: asking {info.get('model')} ({info.get('backend')}) ...")
            try:
                messages, round_max, fit = budget.request(base, attempts)
            except ContextError as e:
                if log is not None:
                    log.write(json.dumps({"round": rnd, "task": task.id, "error": str(e)}) + "\n")
                raise BackendError(str(e)) from None
            try:
                reply = backend.complete(messages, max_tokens=round_max)
            except BackendError as e:
                if log is not None:
                    log.write(json.dumps({"round": rnd, "task": task.id, "error": str(e)}) + "\n")
                raise
            budget.observe(messages, reply.usage)
            code, how = extract_code(reply.text)
            report = validator.validate(code, task.id, CODE_FILENAME)
            summary = report.summary()
            say(f"round {rnd}: {'accepted' if report.ok else 'rejected'}" + ("" if report.ok else f" ({summary})"))
            record = {
                "round": rnd, "task": task.id, "model": getattr(backend, "model", ""), "backend": info.get("backend"),
                "prompt_sha256": prompt.sha256,
                "request": {"messages": len(messages), "new": messages[-1] if rnd > 1 else None,
                            "max_tokens": round_max, **fit,
                            **({"prompt": {"system": prompt.system, "user": prompt.user}} if rnd == 1 else {})},
                "response": reply.text, "served_model": reply.model, "latency_s": round(reply.latency_s, 3),
                "usage": reply.usage,
                "extracted": how, "code": code, "report": report.to_dict(), "summary": summary,
                "time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            }
            result.rounds.append(record)
            if log is not None:
                log.write(json.dumps(record) + "\n")
                log.flush()
            if report.ok:
                result.ok, result.code, result.report = True, code, report
                break
            # the next request carries this attempt's code, not its prose, with the report (budget.py)
            attempts.append((code or "", feedback_message(report, code, problem, rnd, max_rounds)))
        if result.ok and out is not None:
            model = str(getattr(backend, "model", "") or "")
            text = guide_text(result.code, prompt, model, result.rounds, result.report, sidecar.name,
                              log_path.name if log_path else "(no round log)")
            final = validator.validate(text, task.id, out.name)  # the file as written, in the sandbox again
            if not final.ok:
                raise RuntimeError(f"internal error: the assembled guide file fails validation: {final.summary()}")
            tmp = out.with_name(f".{out.stem}.check{os.getpid()}.py")
            _atomic_write(tmp, text)
            try:  # and it loads like any guide file (what bench.run does), before it replaces anything
                load_guide_file(tmp, problem)
                os.replace(tmp, out)
            finally:
                tmp.unlink(missing_ok=True)
            meta = {
                "task": task.id, "instruction": prompt.instruction, "model": model, **{f"client_{k}": v for k, v in
                                                                                       info.items() if k != "model"},
                "rounds": result.n_rounds, "accepted_round": result.n_rounds,
                "round_summaries": [r["summary"] for r in result.rounds],
                "validation": result.report.to_dict(),
                "prompt": {"system": prompt.system, "user": prompt.user, "sha256": prompt.sha256,
                           "template_sha256": prompt.template_sha256},
                "guide_file": out.name, "guide_sha256": hashlib.sha256(text.encode()).hexdigest(),
                "code_sha256": hashlib.sha256(result.code.encode()).hexdigest(),
                "round_log": log_path.name if log_path else None,
                "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            }
            _atomic_write(sidecar, json.dumps(meta, indent=2) + "\n")
            result.guide_path, result.sidecar_path = out, sidecar
    finally:
        if log is not None:
            log.close()
        if own_validator:
            validator.close()
    return result
