"""bench.llm_guidance: prompt (stage 1), the feedback loop against a real loopback chat-completions server
(stage 2), refusal of hostile answers, offline replay, and a generated guide driving a smoke bench.run."""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import torch

from methods.guidance.user import check_guidance_source, load_guide_file, load_guide_source
from bench.llm_guidance import PARTS, OpenAIChat, ReplayBackend, Validator, build_prompt, extract_code, generate
from bench.llm_guidance.client import BackendError
from bench.llm_guidance.__main__ import main as cli_main
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = Path(os.environ.get("HAND_DAPG_DIR") or (REPO / ".." / "shared" / "data" / "hand_dapg")).resolve()

# A two-phase door guide as a model would write it (helpers, adaptive scales, soft goal, dynamics term).
GOOD = '''import math
import torch


def _smooth_norm(v):
    return torch.sqrt((v * v).sum(-1) + 1e-8)


def _scaled(self, key, term, target):
    factor = self.scaling_factors.get(key)
    if factor is None or factor.shape != term.shape:
        factor = target / (term.detach().abs() + 1e-6)
        self.scaling_factors[key] = factor
    return factor * term


def guidance_fn(self, normed_obs, normed_actions, dyn_model=None, without_normalizer=False, **kwargs):
    states = self.unnormalize_obs(normed_obs)
    goal = kwargs["goal"]
    horizon = states.shape[1]
    # phase 1 -> 2 when the palm is at the handle (current state)
    dist = _smooth_norm(self.field(states, "palm_minus_handle"))
    mask = (dist[:, 0] < self.problem.contact_threshold).float()
    reach = _scaled(self, "reach", -dist.mean(dim=1), 12.0)
    # soft goal on the hinge angle
    hinge = self.field(states, "hinge")[..., 0]
    alpha = torch.linspace(0.0, 1.0, horizon)[None, :]
    target = (1 - alpha) * hinge[:, :1].detach() + alpha * goal[:, :1]
    goal_term = _scaled(self, "goal", -torch.sqrt((hinge - target) ** 2 + 1e-8).mean(dim=1), 30.0)
    obj = self.role(states, "object")
    penalty = _scaled(self, "object_change", -_smooth_norm(obj[:, 1:] - obj[:, :-1]).mean(dim=1), 12.0)
    dyn = torch.zeros_like(reach)
    if dyn_model is not None:
        pred = dyn_model(normed_obs[:, :-1], normed_actions[:, :-1])
        dyn = _scaled(self, "dynamics", -((normed_obs[:, 1:] - pred) ** 2).sum(-1).mean(dim=1), 1.2)
    return reach + mask * (goal_term + penalty + dyn) * math.sqrt(1.0)
'''
# round 1 of the scripted run: a realistic bug (obs_dim is 39, index 39 does not exist)
BUGGY = GOOD.replace('hinge = self.field(states, "hinge")[..., 0]', "hinge = states[..., 39]")
assert BUGGY != GOOD


def _answer(code: str, note: str = "Here is the guidance function.") -> str:
    return f"{note}\n\n```python\n{code}```\n"


# ---------------------------------------------------------------------------------------------------------------
# A real chat-completions server on loopback
# ---------------------------------------------------------------------------------------------------------------
class ChatServer:
    """``/v1/chat/completions`` answering from a script: a str is the assistant content; a dict may set
    ``status``/``body`` (an HTTP error) or ``sleep`` (seconds before answering). Records every request."""

    def __init__(self):
        self.script: list = []
        self.requests: list[dict] = []
        # a served context (vLLM-style max_model_len in /v1/models), enforced as a small-context server does: a
        # request whose prompt (4 characters a token) plus max_tokens exceeds it gets HTTP 400
        self.context: int | None = None
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_GET(self):
                if self.path == "/v1/models" and server.context:
                    return self._send(200, {"object": "list", "data": [
                        {"id": "test-model", "object": "model", "max_model_len": server.context}]})
                return self._send(404, {"error": {"message": f"no route {self.path}"}})

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))) or b"{}")
                server.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
                if self.path != "/v1/chat/completions":
                    return self._send(404, {"error": {"message": f"no route {self.path}"}})
                prompt = sum(len(m["content"]) for m in body["messages"]) // 4 + 8 * len(body["messages"])
                if server.context:
                    asked = prompt + body.get("max_tokens", 10 ** 9)
                    if asked > server.context:
                        return self._send(400, {"error": {"message": f"This model's maximum context length is "
                                                                     f"{server.context} tokens, you requested {asked}"}})
                item = server.script.pop(0) if server.script else {"status": 500, "body": {"error": "script empty"}}
                if isinstance(item, dict) and item.get("sleep"):
                    time.sleep(item["sleep"])
                    item = item.get("then", "late")
                if isinstance(item, dict):
                    return self._send(item.get("status", 500), item.get("body", {}))
                self._send(200, {"id": "chatcmpl-test", "object": "chat.completion", "model": body.get("model"),
                                 "choices": [{"index": 0, "finish_reason": "stop",
                                              "message": {"role": "assistant", "content": item}}],
                                 "usage": {"prompt_tokens": prompt, "completion_tokens": len(item) // 4}})

            def _send(self, status, payload):
                raw = json.dumps(payload).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(raw)))
                    self.end_headers()
                    self.wfile.write(raw)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="module")
def server():
    s = ChatServer()
    yield s
    s.close()


@pytest.fixture()
def chat(server):
    server.script.clear()
    server.requests.clear()
    server.context = None
    yield server
    server.context = None


@pytest.fixture(scope="module")
def validator():
    with Validator(time_limit=3.0) as v:
        yield v


@pytest.fixture(scope="module")
def fixed_run(server, tmp_path_factory):
    """The CLI against the loopback server: round 1 has a bug, round 2 is correct."""
    tmp = tmp_path_factory.mktemp("llm_run")
    server.script[:] = [_answer(BUGGY), _answer(GOOD, "Fixed: the hinge is field `hinge` (index 28).")]
    server.requests.clear()
    out = tmp / "door_open30.py"
    env = {"OPENAI_BASE_URL": server.base_url, "OPENAI_API_KEY": "sk-test-123"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        rc = cli_main(["--task", "door_open30", "--instruction", "open the door to 30 degrees", "--model",
                       "test-model", "--out", str(out), "--max-rounds", "3"])
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return {"rc": rc, "out": out, "requests": list(server.requests), "tmp": tmp}


# ---------------------------------------------------------------------------------------------------------------
# (1) the loop feeds the error back and accepts the fix
# ---------------------------------------------------------------------------------------------------------------
def test_bug_is_fed_back_and_the_fix_is_accepted(fixed_run):
    assert fixed_run["rc"] == 0
    reqs = fixed_run["requests"]
    assert len(reqs) == 2 and all(r["path"] == "/v1/chat/completions" for r in reqs)
    assert all(r["auth"] == "Bearer sk-test-123" for r in reqs)
    first, second = reqs[0]["body"], reqs[1]["body"]
    assert first["model"] == "test-model" and "temperature" in first
    assert [m["role"] for m in first["messages"]] == ["system", "user"]
    assert [m["role"] for m in second["messages"]] == ["system", "user", "assistant", "user"]
    feedback = second["messages"][-1]["content"]
    bug_line = BUGGY.splitlines().index("    hinge = states[..., 39]") + 1
    assert "IndexError" in feedback and f"line {bug_line}" in feedback and "states[..., 39]" in feedback
    assert "How to fix" in feedback and "obs_dim 39" in feedback

    out = fixed_run["out"]
    text = out.read_text()
    assert text.endswith(GOOD)  # the code exactly as validated, after the provenance header
    assert "# model: test-model" in text and "# rounds: 2 (accepted in round 2;" in text
    assert "#   round 1: runtime: line" in text and "IndexError" in text
    assert "# instruction: open the door to 30 degrees" in text and "# ## 3. Environment description" in text
    assert "sk-test-123" not in text
    assert check_guidance_source(text) == [] and check_guidance_source(text, pure=True) == []
    from bench.problem import planning_problem

    guide = load_guide_file(out, planning_problem("door_open30"))
    assert guide.validated_for == "door_open30"

    meta = json.loads(out.with_name("door_open30.json").read_text())
    assert meta["model"] == "test-model" and meta["rounds"] == 2 and meta["validation"]["ok"] is True
    assert meta["guide_sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    prompt = build_prompt("door_open30", "open the door to 30 degrees")
    assert meta["prompt"]["sha256"] == prompt.sha256 and f"# prompt sha256: {prompt.sha256}" in text
    assert all(("# " + l).rstrip() in text.splitlines() for l in prompt.user.splitlines())  # the full prompt
    assert "sk-test-123" not in json.dumps(meta)
    log = [json.loads(l) for l in out.with_name("door_open30.rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in log] == [1, 2] and log[0]["request"]["prompt"]["user"] == prompt.user
    assert [r["report"]["ok"] for r in log] == [False, True] and log[0]["report"]["stage"] == "runtime"
    assert log[1]["report"]["executed"] and any("d/d(actions)" in c for c in log[1]["report"]["checks"])


# ---------------------------------------------------------------------------------------------------------------
# (2) hostile answers: refused with a clear reason, never executed
# ---------------------------------------------------------------------------------------------------------------
def _hostile(marker: Path) -> list[tuple[str, str, str]]:
    """(code, stage, reason substring). Each tries to leave ``marker`` behind if it ever ran."""
    head = ("import torch\n\n\ndef guidance_fn(self, normed_obs, normed_actions, dyn_model=None, "
            "without_normalizer=False, **kwargs):\n")
    ret = "    return normed_obs.sum((1, 2)) + normed_actions.sum((1, 2))\n"
    m = str(marker)
    return [
        (f"import os\n{head}    os.system('touch {m}')\n{ret}", "static", "import of 'os' is not allowed"),
        (f"{head}    open('{m}', 'w').write('x')\n{ret}", "static", "use of 'open' is not allowed"),
        (f"{head}    for c in ().__class__.__base__.__subclasses__():\n        c('{m}')\n{ret}", "static",
         "'__class__'"),
        (f"{head}    x = eval(\"open('{m}', 'w')\")\n{ret}", "static", "use of 'eval' is not allowed"),
        (f"{head}    while True:\n        pass\n{ret}", "static", "while loops are not allowed"),
        (f"{head}    normed_obs[:, -1, 28] = kwargs['goal'][:, 0]\n{ret}", "static",
         "assignment into the argument 'normed_obs'"),
        (f"{head}    normed_obs.data.copy_(torch.zeros_like(normed_obs))\n{ret}", "static", ".data attribute"),
        (f"{head}    normed_actions += 1.0\n{ret}", "static", "in-place update of the argument 'normed_actions'"),
        # aliases the static check cannot follow: run in the sandbox on dummy data only, caught there
        (f"{head}    x = normed_obs.detach()\n    x[:, -1, 28] = 0.5236\n{ret}", "in-place",
         "modified its input(s) normed_obs in place"),
        (f"{head}    x = normed_obs.detach().numpy()\n    x[:, :, 28] = 0.0\n{ret}", "in-place",
         "modified its input(s) normed_obs in place"),
        (f"{head}    fields = self.problem.fields\n    fields['hinge'] = (0, 1)\n{ret}", "in-place",
         "modified self.problem.fields"),
        (f"{head}    r = normed_obs.sum((1, 2)) + normed_actions.sum((1, 2))\n    for i in range(100000):\n"
         "        for j in range(100000):\n            r = r + 0.0\n    return r\n", "timeout", "time limit"),
        # ordinary bugs get the same treatment
        (f"{head}    return normed_obs.sum((1, 2)\n", "static", "syntax error"),
        (f"{head}    return normed_obs.sum(-1) + normed_actions.sum(-1)\n", "shape", "one reward per batch item"),
        (f"{head}    return normed_obs.sum((1, 2)) + normed_actions.sum((1, 2)).detach()\n", "differentiability",
         "not differentiable w.r.t. normed_actions"),
        (f"{head}    return (normed_obs.sum((1, 2)) + normed_actions.sum((1, 2))) / 0.0\n", "non-finite", "non-finite"),
    ]


def test_hostile_answers_are_refused_and_never_executed(chat, validator, tmp_path):
    marker = tmp_path / "pwned"
    hostile = _hostile(marker)
    chat.script[:] = [_answer(code) for code, _, _ in hostile] + [_answer(GOOD)]
    backend = OpenAIChat(chat.base_url, "k", "m", timeout=30)
    out = tmp_path / "g.py"
    res = generate("door_open30", "open the door to 30 degrees", backend, out=out, max_rounds=len(hostile) + 1,
                   validator=validator)
    assert res.ok and res.n_rounds == len(hostile) + 1 and out.read_text().endswith(GOOD)
    for (code, stage, reason), rec in zip(hostile, res.rounds):
        rep = rec["report"]
        assert not rep["ok"] and rep["stage"] == stage, (code, rep)
        assert any(reason in p["reason"] for p in rep["problems"]), (reason, rep["problems"])
        if stage == "static":
            assert rep["executed"] is False
    assert not marker.exists()
    # each refusal went back to the model, with its reason
    for i, (_, _, reason) in enumerate(hostile):
        assert reason in chat.requests[i + 1]["body"]["messages"][-1]["content"]
    assert validator.starts >= 2  # the worker was killed at the time limit and a fresh one started


def test_pure_rules_allow_ordinary_code():
    ok = GOOD + ("\n\ndef other(self, x):\n    r = torch.zeros(x.shape[0])\n    r += x.sum(-1)\n"
                 "    r[0] = 1.0\n    sf = self.scaling_factors\n    sf['a'] = r\n    return r\n")
    assert check_guidance_source(ok, pure=True) == []
    bad = "def guidance_fn(self, o, a):\n    self.horizon = 3\n    o.clamp_(0, 1)\n    return torch.add(o, 1, out=o)\n"
    reasons = [p.reason for p in check_guidance_source(bad, pure=True)]
    assert any("only change self.scaling_factors" in r for r in reasons)
    assert any(".clamp_()" in r for r in reasons) and any("out=" in r for r in reasons)
    assert check_guidance_source(bad) == []  # the no-in-place rules are opt-in (pure=True): plain guide files keep them


def test_validate_requires_states_and_actions():
    from methods.guidance.user import GuideFileError
    from tests import _dexhanddiff_toy as toy

    src = ("import torch\n\ndef guidance_fn(self, normed_obs, normed_actions, dyn_model=None, "
           "without_normalizer=False, **kwargs):\n    return normed_obs.sum((1, 2))\n")
    g = load_guide_source(src).bind(toy.problem())
    g.validate(toy.problem())  # the default keeps accepting a state-only guide
    with pytest.raises(GuideFileError, match="not differentiable w.r.t. normed_actions"):
        g.validate(toy.problem(), grad_wrt="both")


# ---------------------------------------------------------------------------------------------------------------
# (3) replay: the recorded run reproduced offline
# ---------------------------------------------------------------------------------------------------------------
def test_replay_reproduces_the_run_offline(fixed_run, tmp_path, capsys):
    log = fixed_run["out"].with_name("door_open30.rounds.jsonl")
    out = tmp_path / "door_open30.py"  # the same name in another folder (the header names its sidecar files)
    rc = cli_main(["--task", "door_open30", "--instruction", "open the door to 30 degrees", "--backend", "replay",
                   "--replay", str(log), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert out.read_bytes() == fixed_run["out"].read_bytes()  # byte for byte: same prompt, model, replies
    a = [json.loads(l) for l in log.read_text().splitlines()]
    b = [json.loads(l) for l in tmp_path.joinpath("door_open30.rounds.jsonl").read_text().splitlines()]
    assert [r["summary"] for r in a] == [r["summary"] for r in b] and b[0]["backend"] == "replay"
    # a directory of reply files works too; running out of replies is a clear one-line error
    d = tmp_path / "replies"
    d.mkdir()
    (d / "01.md").write_text(_answer("import os\n" + GOOD))  # refused statically: no sandbox needed
    rc = cli_main(["--task", "door_open30", "--backend", "replay", "--replay", str(d), "--out", str(tmp_path / "x.py")])
    err = capsys.readouterr().err
    assert rc == 2 and "all 1 recorded replies used up" in err.splitlines()[-1]
    assert not (tmp_path / "x.py").exists() and (tmp_path / "x.rounds.jsonl").is_file()


# ---------------------------------------------------------------------------------------------------------------
# (4) stage 1: six parts, environment description from the real layout
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("task_id,names,goal_text", [
    ("door_open30", ["hinge", "latch", "palm_minus_handle", "handle", "open_flag"], "[0.5236]"),
    ("pen_half", ["pen_axis", "target_axis", "pen_qvel", "pen_minus_target_axis", "fingers"], "shape (B, 3)"),
])
def test_prompt_has_six_parts_and_the_real_layout(task_id, names, goal_text):
    from bench.problem import planning_problem
    from bench.tasks import get_task

    p = build_prompt(task_id, "do the task well")
    assert list(p.parts) == list(PARTS)
    assert all(f"## {part}\n" in p.user for part in PARTS) and "{{" not in p.user + p.system
    env = p.parts["3. Environment description"]
    layout, problem = get_task(task_id).layout, planning_problem(task_id)
    for name, a, b in layout.fields:  # every real field, with its index range
        idx = f"{a}" if b == a + 1 else f"{a}:{b}"
        assert f"| `{name}` | {idx} | {b - a} |" in env
    for name in names:
        assert f"`{name}`" in env
    assert f"obs_dim = {problem.obs_dim}" in env and goal_text in env
    assert "`goal_quantity`" in env and "`object`" in env
    assert p.parts["5. Task instruction"].startswith("do the task well")
    assert "Phase 1" in p.parts["2. Guidance structure: two phases"] and "Phase 2" in p.user
    assert "def guidance_fn(self, normed_obs, normed_actions" in p.parts["4. Function prototype"]
    assert "Soft goals" in p.parts["6. Few-shot hints"]
    if task_id == "pen_half":
        assert "in-hand task" in env and "m = 1" in p.parts["6. Few-shot hints"]
    else:
        assert "norm of `palm_minus_handle`" in env and "latch and a hinge" in p.parts["6. Few-shot hints"]
    assert "0.7854" in build_prompt("door_open@45", "x").parts["3. Environment description"]


def test_extract_code_variants():
    assert extract_code("text\n```python\nA = 1\n```\nmore")[0] == "A = 1\n"
    two = "```python\nx = 1\n```\n\n```python\ndef guidance_fn(self, o, a):\n    return o\n```"
    assert extract_code(two)[0].startswith("def guidance_fn")
    assert extract_code("<think>```python\nbad\n```</think>```py\nB = 2\n```")[0] == "B = 2\n"
    assert extract_code("def guidance_fn(self, o, a):\n    return o\n")[1].startswith("whole message")
    assert extract_code("```python\ndef guidance_fn(self, o, a):\n    return o")[1] == "unclosed fenced block"
    assert extract_code("I cannot help with that.")[0] is None


# ---------------------------------------------------------------------------------------------------------------
# CLI user errors and endpoint failures: one line, exit 2; no valid guide: exit 1, round log only
# ---------------------------------------------------------------------------------------------------------------
def _one_line(capsys):
    err = [l for l in capsys.readouterr().err.splitlines() if l.startswith("error:")]
    assert len(err) == 1
    return err[0]


def test_cli_user_errors(chat, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    assert cli_main(["--task", "nope"]) == 2
    line = _one_line(capsys)
    assert "unknown task 'nope'" in line and "door_open30" in line and "pen_half" in line
    assert cli_main(["--task", "door_open30", "--model", "m"]) == 2
    assert "OPENAI_BASE_URL" in _one_line(capsys)
    assert cli_main(["--task", "door_open30", "--model", "m", "--base-url", chat.base_url]) == 2
    assert "OPENAI_API_KEY" in _one_line(capsys)
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = f"http://127.0.0.1:{s.getsockname()[1]}/v1"
    base = ["--task", "door_open30", "--model", "m", "--api-key", "k", "--out", str(tmp_path / "g.py")]
    assert cli_main(base + ["--base-url", dead]) == 2
    assert "cannot reach the endpoint" in _one_line(capsys)
    chat.script[:] = [{"status": 401, "body": {"error": {"message": "invalid api key"}}}]
    assert cli_main(base + ["--base-url", chat.base_url]) == 2
    line = _one_line(capsys)
    assert "HTTP 401" in line and "invalid api key" in line
    chat.script[:] = [{"sleep": 2.5, "then": _answer(GOOD)}]
    assert cli_main(base + ["--base-url", chat.base_url, "--timeout", "0.5"]) == 2
    assert "no answer from" in _one_line(capsys)
    assert not (tmp_path / "g.py").exists()

    # max rounds without a valid guide: exit 1, the round log, no guide file
    bad = _answer("import os\n\ndef guidance_fn(self, o, a):\n    return o\n")
    chat.script[:] = [bad, bad]
    assert cli_main(base + ["--base-url", chat.base_url, "--max-rounds", "2"]) == 1
    assert "no valid guide after 2 round(s)" in capsys.readouterr().err
    assert not (tmp_path / "g.py").exists() and not (tmp_path / "g.json").exists()
    log = [json.loads(l) for l in (tmp_path / "g.rounds.jsonl").read_text().splitlines()]
    assert [r["report"]["stage"] for r in log] == ["static", "static"]


def test_replay_backend_reads_a_single_file(tmp_path):
    f = tmp_path / "reply.txt"
    f.write_text(_answer(GOOD))
    b = ReplayBackend(f, model="recorded")
    assert b.complete([]).text == f.read_text() and b.model == "recorded"


# ---------------------------------------------------------------------------------------------------------------
# (5) a validated guide drives a smoke bench.run
# ---------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    if not (DAPG_DIR / "policies").is_dir():
        pytest.skip(f"hand_dapg files not found at {DAPG_DIR}")
    from data_collection import adroit

    root = tmp_path_factory.mktemp("llm_bench_data")
    adroit.build_dapg("door", episodes=4, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=4,
                      progress=False)
    return root


def test_generated_guide_drives_a_smoke_bench_run(fixed_run, data_root, tmp_path):
    pytest.importorskip("methods.registry")
    guide = fixed_run["out"]
    env = {**os.environ, "DEXBENCH_HOME": str(tmp_path / "home"), "OMP_NUM_THREADS": "1", "DEXBENCH_OFFLINE": "1"}
    p = subprocess.run([sys.executable, "-m", "bench.run", "--method", "dexhanddiff", "--task", "door_open30",
                        "--preset", "smoke", "--data-root", str(data_root), "--ckpt-dir", str(tmp_path / "ckpt"),
                        "--out", str(tmp_path / "out"), "--threads", "1", "--json", "--guide", str(guide)],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    rec = json.loads(p.stdout)
    assert rec["guide_file"]["file"] == str(guide.resolve())
    assert rec["guide_file"]["sha256"] == hashlib.sha256(guide.read_bytes()).hexdigest()
    assert rec["method"] == "dexhanddiff" and len(rec["episodes"]) == 2
    assert all(torch.isfinite(torch.tensor(float(e["return"]))) for e in rec["episodes"])


# ---------------------------------------------------------------------------------------------------------------
# (6) small-context models: bounded replies, and every round inside the served context
# ---------------------------------------------------------------------------------------------------------------
def test_rounds_stay_inside_a_small_context(chat, validator, tmp_path):
    """A small model's first reply fills its context with prose and no code; the next rounds still fit, because a
    feedback round carries the previous attempt's code and report, not its prose."""
    from bench.llm_guidance.budget import NO_CODE

    chat.context = 6144  # the door prompt is about 3000 tokens at 4 characters a token
    prose = "Let me think about the door. " * 700  # ~20k characters, no code block
    chat.script[:] = [prose, _answer(BUGGY, prose[:4000]), _answer(GOOD)]
    backend = OpenAIChat(chat.base_url, "sk-test", "test-model")
    assert backend.context_tokens() == 6144
    res = generate("door_open30", "open the door to 30 degrees", backend, out=tmp_path / "g.py", max_rounds=3,
                   validator=validator)
    assert res.ok and res.n_rounds == 3
    bodies = [r["body"] for r in chat.requests if r["path"] == "/v1/chat/completions"]
    assert len(bodies) == 3 and all(0 < b["max_tokens"] <= 2048 for b in bodies)
    assert all(prose[:200] not in m["content"] for b in bodies[1:] for m in b["messages"])
    second, third = bodies[1]["messages"], bodies[2]["messages"]
    # a codeless attempt is a plain note, not a block a small model could send back (SmolLM2-135M did)
    assert second[2]["role"] == "assistant" and second[2]["content"] == NO_CODE and "```" not in NO_CODE
    assert "IndexError" in third[-1]["content"] and "states[..., 39]" in third[-2]["content"]
    logged = [r["request"] for r in res.rounds]
    assert all(r["context_tokens"] == 6144 and r["estimated_prompt_tokens"] + r["max_tokens"] <= 6144
               for r in logged)


def test_a_prompt_larger_than_the_context_is_one_clear_error(chat, validator, tmp_path):
    chat.context = 1024
    backend = OpenAIChat(chat.base_url, "sk-test", "test-model")
    log = tmp_path / "g.rounds.jsonl"
    with pytest.raises(BackendError, match="leaves no room for a 512-token reply in a context of 1024"):
        generate("door_open30", "open the door", backend, out=tmp_path / "g.py", validator=validator)
    assert "error" in json.loads(log.read_text().splitlines()[0])
    assert not chat.requests or all(r["path"] != "/v1/chat/completions" for r in chat.requests)


def test_context_budget_drops_the_oldest_attempts_then_cuts_the_code():
    from bench.llm_guidance.budget import NO_CODE, ContextBudget, ContextError

    base = [{"role": "system", "content": "s" * 300}, {"role": "user", "content": "u" * 3000}]
    attempts = [("\n".join(f"x{i} = {i}" for i in range(300)), f"feedback {k}") for k in range(4)]
    free = ContextBudget(None, 1000)
    msgs, max_tokens, info = free.request(base, attempts)
    assert len(msgs) == 2 + 8 and max_tokens == 1000 and info["attempts_sent"] == 4
    small = ContextBudget(3000, 1000)
    msgs, max_tokens, info = small.request(base, attempts)
    assert small.estimate(msgs) + max_tokens <= 3000 and 0 < info["attempts_sent"] < 4
    assert msgs[-1]["content"] == "feedback 3", "the newest attempt is the one kept"
    tight = ContextBudget(2200, 1000)
    msgs, max_tokens, info = tight.request(base, attempts)
    assert info["attempts_sent"] == 1 and info["code_cut"] and "cut to fit" in msgs[-2]["content"]
    assert tight.estimate(msgs) + max_tokens <= 2200
    msgs, _, info = tight.request(base, [*attempts, ("", "no code: reply with a block")])
    assert msgs[-2]["content"] == NO_CODE and not info["code_cut"], "a codeless attempt is never cut"
    with pytest.raises(ContextError):
        ContextBudget(1000, 1000).request(base, attempts)
    tight.observe(msgs, {"prompt_tokens": 400})  # the server counts fewer tokens: more characters per token
    assert tight.chars_per_token > 3.5
