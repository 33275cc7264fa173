"""python -m bench.llm_guidance: write a validated guidance file for a task from a text instruction.

    python -m bench.llm_guidance --task door_open30 --instruction "open the door to 30 degrees" --model M
        [--backend openai|replay] [--base-url URL] [--api-key KEY] [--replay FILE_OR_DIR] [--max-rounds 4]
        [--timeout S] [--validate-timeout S] [--temperature T] [--out FILE] [--print-prompt]

The endpoint comes from --base-url / --api-key or OPENAI_BASE_URL / OPENAI_API_KEY. Output (default
results/llm_guides/<task>.py, the file table 4's LLM column runs): the guide file, <stem>.json (provenance) and
<stem>.rounds.jsonl (every round; replay it offline with --backend replay --replay <stem>.rounds.jsonl).
Exit status: 0 a valid guide was written; 1 no valid guide after --max-rounds (the round log is written, no guide
file); 2 a user error or an unreachable / failing endpoint (one line `error: ...`).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from bench.llm_guidance.budget import DEFAULT_MAX_TOKENS
from methods.provenance import REPO

GUIDE_DIR = REPO / "results" / "llm_guides"


class UserError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UserError(message)


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m bench.llm_guidance", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help="task id (python -m bench.tasks lists them)")
    p.add_argument("--instruction", default=None, help="what the guide should achieve (default: the task's "
                                                       "description)")
    p.add_argument("--backend", default="openai", help="openai (an OpenAI-compatible endpoint) or replay")
    p.add_argument("--base-url", default=None, help="endpoint base URL, e.g. https://api.openai.com/v1, "
                                                    "http://localhost:8000/v1 (vLLM), http://localhost:11434/v1 "
                                                    "(Ollama); default $OPENAI_BASE_URL")
    p.add_argument("--api-key", default=None, help="default $OPENAI_API_KEY")
    p.add_argument("--model", default=None, help="model name the endpoint serves (replay: the recorded one)")
    p.add_argument("--replay", default=None, help="replay backend: a round log (.jsonl), a directory of reply "
                                                  "files (*.txt, *.md, by name) or one reply file")
    p.add_argument("--max-rounds", type=int, default=4)
    p.add_argument("--timeout", type=float, default=120.0, help="seconds per model request (default 120)")
    p.add_argument("--validate-timeout", type=float, default=10.0,
                   help="wall-clock limit of one validation run on the dummy batches (default 10 s)")
    p.add_argument("--temperature", type=float, default=0.2)
    p.add_argument("--max-tokens", type=_positive, default=DEFAULT_MAX_TOKENS,
                   help=f"bound of each reply, in tokens (default {DEFAULT_MAX_TOKENS}; less where the context is "
                        "fuller)")
    p.add_argument("--context-tokens", type=_positive, default=None,
                   help="the model's context size in tokens (default: what the server reports; vLLM and llama.cpp's "
                        "llama-server report it, Ollama and llama-cpp-python's server do not)")
    p.add_argument("--out", default=None, help="guide file to write (default results/llm_guides/<task>.py)")
    p.add_argument("--print-prompt", action="store_true", help="print the stage-1 prompt and exit")
    return p


def _backend(a):
    from bench.llm_guidance.client import BackendError, OpenAIChat, ReplayBackend

    if a.backend == "replay":
        if not a.replay:
            raise UserError("--backend replay needs --replay FILE_OR_DIR (e.g. a *.rounds.jsonl round log)")
        try:
            return ReplayBackend(a.replay, model=a.model)
        except BackendError as e:
            raise UserError(str(e)) from None
    if a.backend != "openai":
        raise UserError(f"unknown backend {a.backend!r}; valid: openai, replay")
    base_url = a.base_url or os.environ.get("OPENAI_BASE_URL")
    key = a.api_key or os.environ.get("OPENAI_API_KEY")
    if not base_url:
        raise UserError("no endpoint: pass --base-url or set OPENAI_BASE_URL (e.g. https://api.openai.com/v1, "
                        "or http://localhost:11434/v1 for a local Ollama)")
    if not key:
        raise UserError("no API key: pass --api-key or set OPENAI_API_KEY (a local server that needs none "
                        "accepts any value, e.g. OPENAI_API_KEY=local)")
    if not a.model:
        raise UserError("--model is required with the openai backend (the model name the endpoint serves)")
    try:
        return OpenAIChat(base_url, key, a.model, timeout=a.timeout, temperature=a.temperature)
    except BackendError as e:
        raise UserError(str(e)) from None


def run(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    from bench.tasks import UnknownTaskError, get_task

    try:
        task = get_task(a.task)
    except UnknownTaskError as e:
        raise UserError(str(e)) from None
    for name in ("max_rounds", "timeout", "validate_timeout"):
        if getattr(a, name) <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be positive (got {getattr(a, name)})")
    instruction = a.instruction if a.instruction is not None else task.description
    if not instruction.strip():
        raise UserError("--instruction is empty")
    from bench.llm_guidance.prompt import build_prompt

    if a.print_prompt:
        print(build_prompt(task, instruction, time_limit=a.validate_timeout).text())
        return 0
    backend = _backend(a)
    out = Path(a.out) if a.out else GUIDE_DIR / f"{task.id}.py"
    if out.exists() and out.is_dir():
        raise UserError(f"--out {out} is a directory")
    from bench.llm_guidance.client import BackendError
    from bench.llm_guidance.loop import generate, side_paths
    from bench.llm_guidance.validate import ValidatorError

    _, log_path = side_paths(out)

    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    try:
        res = generate(task, instruction, backend, out=out, max_rounds=a.max_rounds, time_limit=a.validate_timeout,
                       progress=say, max_tokens=a.max_tokens, context_tokens=a.context_tokens)
    except BackendError as e:
        raise UserError(f"{e} (round log: {log_path})") from None
    except ValidatorError as e:
        raise UserError(str(e)) from None
    if not res.ok:
        say(f"no valid guide after {res.n_rounds} round(s); nothing written except the round log {log_path}")
        return 1
    print(f"guide:      {res.guide_path}")
    print(f"provenance: {res.sidecar_path}")
    print(f"round log:  {res.log_path}")
    print(f"accepted in round {res.n_rounds}; use it with: python -m bench.run --method dexhanddiff "
          f"--task {task.id} --guide {res.guide_path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        return run(argv)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
