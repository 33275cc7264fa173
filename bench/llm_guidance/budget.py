"""Keep every request of the feedback loop inside the model's context window.

Local servers (llama.cpp, Ollama, vLLM) run models with 4k-32k token contexts, and a request whose prompt plus
completion exceeds the context fails with HTTP 400. So each request bounds its completion (``max_tokens``) and
carries only what fits. The first message pair is the task prompt, which is always sent. After it come the earlier
attempts, newest first: each attempt's code (not its prose) as the assistant message and its validation report as
the next user message. Older attempts are dropped first; if the newest alone does not fit, its code is cut.

Token counts are estimates: there is no tokenizer here. The estimate starts at a conservative characters-per-token
ratio and is recalibrated from the ``prompt_tokens`` the server reports for each request.
"""
from __future__ import annotations

import math

__all__ = ["DEFAULT_MAX_TOKENS", "ContextBudget", "ContextError"]

DEFAULT_MAX_TOKENS = 2048  # a guide file is 60-150 lines: about 600-2000 tokens
MIN_COMPLETION = 512  # below this a complete guide file cannot come back
CHARS_PER_TOKEN = 3.5  # before the server reports usage (BPE tokenizers give 3.5-4.5 on English and code)
MESSAGE_OVERHEAD = 8  # chat-template tokens around each message
SAFETY = 0.9  # estimates are inflated by 1 / SAFETY: an upper bound of what the server will count


class ContextError(RuntimeError):
    """The task prompt itself does not fit the model's context with room for a reply."""


class ContextBudget:
    def __init__(self, context_tokens: int | None, max_tokens: int = DEFAULT_MAX_TOKENS):
        if max_tokens < 1:
            raise ValueError(f"max_tokens must be positive, got {max_tokens}")
        if context_tokens is not None and context_tokens < 1:
            raise ValueError(f"context_tokens must be positive, got {context_tokens}")
        self.context_tokens, self.max_tokens = context_tokens, max_tokens
        self.chars_per_token = CHARS_PER_TOKEN

    def estimate(self, messages: list[dict]) -> int:
        chars = sum(len(m.get("content") or "") for m in messages)
        return math.ceil(chars / self.chars_per_token / SAFETY) + MESSAGE_OVERHEAD * len(messages)

    def observe(self, messages: list[dict], usage: dict | None) -> None:
        """Recalibrate from the server's count of the prompt it was just sent."""
        tokens = (usage or {}).get("prompt_tokens")
        if not isinstance(tokens, int) or tokens <= MESSAGE_OVERHEAD * len(messages):
            return
        chars = sum(len(m.get("content") or "") for m in messages)
        self.chars_per_token = max(1.0, chars / (tokens - MESSAGE_OVERHEAD * len(messages)))

    def _room(self) -> float:
        return self.context_tokens

    def request(self, base: list[dict], attempts: list[tuple[str, str]]) -> tuple[list[dict], int, dict]:
        """``(messages, max_tokens, info)`` for the next request: ``base`` (system + task prompt), then as many of
        the newest ``attempts`` (code, feedback) as fit beside a completion of ``max_tokens``."""
        pairs = [[{"role": "assistant", "content": _fenced(code) if code.strip() else NO_CODE},
                  {"role": "user", "content": feedback}] for code, feedback in attempts]
        info = {"context_tokens": self.context_tokens, "attempts_total": len(attempts)}
        if self.context_tokens is None:  # unknown context: bound the completion only
            msgs = [*base, *(m for p in pairs for m in p)]
            return msgs, self.max_tokens, {**info, "attempts_sent": len(attempts),
                                           "estimated_prompt_tokens": self.estimate(msgs)}
        need = self.estimate(base)
        avail = self._room() - need
        if avail < MIN_COMPLETION:
            raise ContextError(f"the task prompt alone is about {need} tokens, which leaves no room for a "
                               f"{MIN_COMPLETION}-token reply in a context of {self.context_tokens} tokens; use a "
                               f"model with a larger context (or pass its real size with --context-tokens)")
        if not pairs:
            max_tokens = int(min(self.max_tokens, avail))
            return list(base), max_tokens, {**info, "attempts_sent": 0, "estimated_prompt_tokens": need,
                                            "code_cut": False}
        # the newest attempt and its report come first: the reply shrinks to make room for them, down to
        # MIN_COMPLETION, and below that the attempt's code is cut; older attempts fill what is left
        newest, cut = pairs[-1], False
        max_tokens = int(min(self.max_tokens, max(MIN_COMPLETION, avail - self.estimate(newest))))
        if self.estimate(newest) > avail - max_tokens:
            newest, cut = _cut_to(newest, avail - max_tokens, self), True
        kept = [newest] if newest is not None else []
        budget = avail - max_tokens - sum(self.estimate(p) for p in kept)
        for pair in reversed(pairs[:-1]):
            cost = self.estimate(pair)
            if cost > budget:
                break
            kept.insert(0, pair)
            budget -= cost
        msgs = [*base, *(m for p in kept for m in p)]
        info.update(attempts_sent=len(kept), estimated_prompt_tokens=self.estimate(msgs), code_cut=cut)
        return msgs, max_tokens, info


# What stands for an attempt that held no code. Not a fenced block: a small model shown a placeholder block as its
# own earlier reply sends that block back (SmolLM2-135M did, round after round; results/cpu/llm_local).
NO_CODE = "(That reply held no Python code block.)"


def _fenced(code: str) -> str:
    return f"```python\n{code.rstrip()}\n```"


def _cut_to(pair: list[dict], budget: float, est: ContextBudget) -> list[dict] | None:
    """The attempt with its code cut to its first lines so that the pair costs at most ``budget`` tokens (None
    where not even its report fits)."""
    feedback = pair[1]
    if pair[0]["content"] == NO_CODE:
        return pair if est.estimate(pair) <= budget else None
    code = pair[0]["content"].removeprefix("```python\n").removesuffix("\n```")
    lines = code.split("\n")

    def cut(n: int) -> list[dict]:
        note = f"# ... {len(lines) - n} more lines, cut to fit the model's context"
        return [{"role": "assistant", "content": _fenced("\n".join([*lines[:n], note]))}, feedback]

    lo, hi = 0, len(lines)  # the most lines that fit: est.estimate grows with n
    if est.estimate(cut(0)) > budget:
        return None
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if est.estimate(cut(mid)) <= budget else (lo, mid - 1)
    return cut(lo)
