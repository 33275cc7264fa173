"""Stage 2 transport: chat backends (an OpenAI-compatible HTTP endpoint, or recorded replies) and code extraction.

``OpenAIChat`` speaks the chat-completions protocol with the standard library only: ``POST {base_url}/chat/
completions`` with ``{"model", "messages", "temperature", "max_tokens"}`` and ``Authorization: Bearer <key>``; the
reply is ``choices[0].message.content``. ``context_tokens()`` asks the server for the model's context size. Hosted APIs, vLLM (``http://host:8000/v1``) and Ollama (``http://host:11434/v1``)
all speak it. ``ReplayBackend`` answers from recorded replies (a round log ``*.rounds.jsonl`` written by an
earlier run, a directory of text files, or one text file), for offline reruns. Every failure is a
``BackendError`` with a one-line message (nothing here prints or exits).
"""
from __future__ import annotations

import http.client
import json
import re
import socket
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["BackendError", "ChatReply", "OpenAIChat", "ReplayBackend", "extract_code", "redact_url"]

LOOPBACK = {"127.0.0.1", "localhost", "::1"}


class BackendError(RuntimeError):
    """The model could not be asked (unreachable, timed out, HTTP error, malformed answer, replay exhausted)."""


@dataclass
class ChatReply:
    text: str
    model: str = ""
    latency_s: float = 0.0
    usage: dict = field(default_factory=dict)


def redact_url(url: str) -> str:
    """``url`` without user:password@ (safe to log)."""
    p = urllib.parse.urlsplit(url)
    if p.username or p.password:
        host = p.hostname or ""
        if p.port:
            host = f"{host}:{p.port}"
        p = p._replace(netloc=host)
    return urllib.parse.urlunsplit(p)


class OpenAIChat:
    """A chat-completions endpoint. ``timeout`` is per request (seconds)."""

    name = "openai"

    def __init__(self, base_url: str, api_key: str, model: str, *, timeout: float = 120.0,
                 temperature: float = 0.2):
        p = urllib.parse.urlsplit(base_url)
        if p.scheme not in ("http", "https") or not p.netloc:
            raise BackendError(f"base URL {base_url!r} is not an http(s) URL (e.g. https://api.openai.com/v1)")
        self.base_url = base_url.rstrip("/")
        self.url = self.base_url + "/chat/completions"
        self.api_key = api_key
        self.model = model
        self.timeout = float(timeout)
        self.temperature = float(temperature)
        handlers = [urllib.request.ProxyHandler({})] if (p.hostname or "") in LOOPBACK else []
        self._opener = urllib.request.build_opener(*handlers)

    def describe(self) -> dict:
        return {"backend": self.name, "base_url": redact_url(self.base_url), "model": self.model,
                "temperature": self.temperature, "timeout_s": self.timeout}

    def context_tokens(self) -> int | None:
        """The served model's context size where the server says it: ``max_model_len`` in vLLM's ``/models``,
        ``meta.n_ctx`` / ``n_ctx_train`` in llama.cpp's, or llama.cpp's ``/props``. None where it says nothing
        (Ollama and llama-cpp-python's server among them: pass ``--context-tokens``)."""
        root = self.base_url[: -len("/v1")] if self.base_url.endswith("/v1") else self.base_url
        models = self._get_json(self.base_url + "/models")
        entries = models.get("data") if isinstance(models, dict) else None
        for entry in entries if isinstance(entries, list) else []:
            if not isinstance(entry, dict) or (entry.get("id") not in (None, self.model) and len(entries) > 1):
                continue
            meta = entry.get("meta") if isinstance(entry.get("meta"), dict) else {}
            for value in (entry.get("max_model_len"), entry.get("context_length"), meta.get("n_ctx"),
                          meta.get("n_ctx_train")):
                if isinstance(value, int) and value > 0:
                    return value
        props = self._get_json(root + "/props")
        settings = props.get("default_generation_settings") if isinstance(props, dict) else None
        n_ctx = settings.get("n_ctx") if isinstance(settings, dict) else None
        return n_ctx if isinstance(n_ctx, int) and n_ctx > 0 else None

    def _get_json(self, url: str):
        req = urllib.request.Request(url, method="GET", headers={"Accept": "application/json",
                                                                 "Authorization": f"Bearer {self.api_key}"})
        try:
            with self._opener.open(req, timeout=min(self.timeout, 10.0)) as r:
                return json.loads(r.read().decode("utf-8", errors="replace"))
        except (urllib.error.URLError, OSError, ValueError, http.client.HTTPException):
            return None

    def complete(self, messages: list[dict], max_tokens: int | None = None) -> ChatReply:
        url = redact_url(self.url)
        request = {"model": self.model, "messages": messages, "temperature": self.temperature}
        if max_tokens is not None:
            request["max_tokens"] = int(max_tokens)
        body = json.dumps(request).encode()
        req = urllib.request.Request(self.url, data=body, method="POST", headers={
            "Content-Type": "application/json", "Accept": "application/json",
            "Authorization": f"Bearer {self.api_key}"})
        t0 = time.monotonic()
        try:
            with self._opener.open(req, timeout=self.timeout) as r:
                raw = r.read()
        except urllib.error.HTTPError as e:
            raise BackendError(f"{url} answered HTTP {e.code} {e.reason}: {_error_detail(e)}") from None
        except urllib.error.URLError as e:
            if isinstance(e.reason, (TimeoutError, socket.timeout)):
                raise BackendError(f"no answer from {url} within {self.timeout:g} s (--timeout)") from None
            raise BackendError(f"cannot reach the endpoint {url}: {e.reason}") from None
        except (TimeoutError, socket.timeout):
            raise BackendError(f"no answer from {url} within {self.timeout:g} s (--timeout)") from None
        except (ConnectionError, http.client.HTTPException, OSError) as e:
            raise BackendError(f"connection to {url} failed: {type(e).__name__}: {e}") from None
        latency = time.monotonic() - t0
        try:
            data = json.loads(raw.decode("utf-8", errors="replace"))
            msg = data["choices"][0]["message"]
            content = msg.get("content")
        except (ValueError, KeyError, IndexError, TypeError, AttributeError):
            raise BackendError(f"{url} did not answer in the chat-completions format "
                               f"(choices[0].message.content): {raw[:200]!r}") from None
        if isinstance(content, list):  # content parts (some servers)
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str) or not content.strip():
            raise BackendError(f"{url} returned an empty answer")
        return ChatReply(content, str(data.get("model") or self.model), latency,
                         data.get("usage") if isinstance(data.get("usage"), dict) else {})


def _error_detail(e: urllib.error.HTTPError) -> str:
    try:
        raw = e.read()[:2000].decode("utf-8", errors="replace")
    except Exception:  # noqa: BLE001
        return "(no body)"
    try:
        err = json.loads(raw).get("error")
        if isinstance(err, dict) and err.get("message"):
            return str(err["message"])[:300]
        if isinstance(err, str):
            return err[:300]
    except (ValueError, AttributeError):
        pass
    return " ".join(raw.split())[:300] or "(no body)"


class ReplayBackend:
    """Recorded replies, in order. ``path``: a round log (``.jsonl``: each record's ``response``), a directory
    (every ``*.txt`` / ``*.md`` file, by name), or one text file (a single reply)."""

    name = "replay"

    def __init__(self, path: str | Path, model: str | None = None):
        self.path = Path(path)
        self.replies, self.recorded_model, self.prompt_sha256 = _load_replies(self.path)
        self.model = model or self.recorded_model or "replay"
        self.used = 0

    def describe(self) -> dict:
        return {"backend": self.name, "replay": str(self.path), "model": self.model, "replies": len(self.replies)}

    def context_tokens(self) -> None:
        return None

    def complete(self, messages: list[dict], max_tokens: int | None = None) -> ChatReply:
        if self.used >= len(self.replies):
            raise BackendError(f"replay {self.path}: all {len(self.replies)} recorded replies used up")
        text = self.replies[self.used]
        self.used += 1
        return ChatReply(text, self.model, 0.0, {})


def _load_replies(path: Path) -> tuple[list[str], str | None, str | None]:
    if not path.exists():
        raise BackendError(f"replay source {path} does not exist")
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix in (".txt", ".md"))
        if not files:
            raise BackendError(f"replay directory {path} holds no *.txt or *.md reply files")
        return [p.read_text() for p in files], None, None
    text = path.read_text()
    if path.suffix != ".jsonl":
        return [text], None, None
    replies, model, sha = [], None, None
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            raise BackendError(f"replay {path}:{i}: not a JSON line") from None
        if isinstance(rec, dict) and isinstance(rec.get("response"), str):
            replies.append(rec["response"])
            model = model or rec.get("model")
            sha = sha or rec.get("prompt_sha256")
    if not replies:
        raise BackendError(f"replay {path}: no records with a 'response'")
    return replies, model, sha


# ---------------------------------------------------------------------------------------------------------------
_FENCE = re.compile(r"^[ \t]*```[ \t]*([A-Za-z0-9_+.-]*)[^\n]*\n(.*?)^[ \t]*```[ \t]*$", re.S | re.M)
_OPEN_FENCE = re.compile(r"^[ \t]*```[ \t]*(python3?|py)?[ \t]*\n(.*)\Z", re.S | re.M)
_THINK = re.compile(r"<think>.*?</think>", re.S | re.I)
_PY = ("python", "py", "python3")


def extract_code(text: str) -> tuple[str | None, str]:
    """The guidance code in a model reply: ``(code or None, how)``. The last ```python block that defines
    ``guidance_fn`` (models often show a fragment before the full file), else the last python (or unlabelled)
    block; an unclosed block (a truncated reply) counts; no fence at all: the whole message."""
    text = _THINK.sub("", text.replace("\r\n", "\n"))
    blocks = [(lang.lower(), body) for lang, body in _FENCE.findall(text)]
    cands = [b for lang, b in blocks if lang in _PY] or [b for lang, b in blocks if lang == ""]
    if cands:
        with_fn = [b for b in cands if "def guidance_fn" in b]
        return (with_fn or cands)[-1].strip("\n") + "\n", "fenced block"
    if blocks:
        return None, f"only non-python code blocks ({', '.join(sorted({l or '?' for l, _ in blocks}))})"
    m = _OPEN_FENCE.search(text)
    if m:
        return m.group(2).strip("\n") + "\n", "unclosed fenced block"
    if "```" in text:
        return None, "a code fence that could not be parsed"
    if "def guidance_fn" in text:
        return text.strip("\n") + "\n", "whole message (no fence)"
    return None, "no code (no ```python block and no guidance_fn)"
