"""The allow-list loader of the hand_dapg policy and demo pickles."""
from __future__ import annotations

import io
import os
import pickle
import pickletools
import struct
import subprocess
import sys
import urllib.error
from pathlib import Path

import numpy as np
import pytest

from data_collection import dapg
from data_collection.adroit_specs import ADROIT_SPECS, ADROIT_TASKS
from data_collection.dapg import DapgLoadError, UnsafePickleError
from tests import REPO_ROOT

REPO = REPO_ROOT
ARCH = {"door": (39, 32, 32, 28), "hammer": (46, 32, 32, 26), "pen": (45, 64, 64, 24), "relocate": (39, 32, 32, 30)}


def _dapg_dir() -> Path:
    return Path(os.environ.get("HAND_DAPG_DIR") or (REPO / ".." / "shared" / "data" / "hand_dapg")).resolve()


DAPG_DIR = _dapg_dir()
needs_data = pytest.mark.skipif(
    not (DAPG_DIR / "policies").is_dir(),
    reason=f"hand_dapg files not found at {DAPG_DIR} (set HAND_DAPG_DIR to the folder with policies/)",
)


class _Evil:
    """Unpickling this runs `touch <marker>` under a plain unpickler."""

    def __init__(self, marker: Path, fn=os.system):
        self.marker, self.fn = marker, fn

    def __reduce__(self):
        if self.fn is eval:
            return eval, (f"open({str(self.marker)!r}, 'w').close()",)
        return self.fn, (f"touch {self.marker}",)


def _policy_bytes(task: str = "door") -> bytes:
    return (DAPG_DIR / "policies" / f"{task}-v0.pickle").read_bytes()


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


@needs_data
@pytest.mark.parametrize("task", ADROIT_TASKS)
def test_loads_policy_with_right_shapes(task):
    policy = dapg.load_policy(task, DAPG_DIR, allow_download=False)
    assert policy.layer_sizes == ARCH[task]
    assert policy.sha256 == dapg.PINNED_SHA256[f"policies/{task}-v0.pickle"]
    assert policy.nonlinearity == "tanh"
    spec = ADROIT_SPECS[task]
    obs = np.random.default_rng(0).normal(size=spec.obs_dim)
    mean = policy.mean_action(obs)
    assert mean.shape == (spec.action_dim,) and mean.dtype == np.float64 and np.all(np.isfinite(mean))
    s1 = policy.sample_action(obs, np.random.default_rng(1))
    s2 = policy.sample_action(obs, np.random.default_rng(1))
    assert np.array_equal(s1, s2) and not np.allclose(s1, mean)
    # the noise is the policy's own: its std is exp(log_std)
    draws = np.stack([policy.sample_action(obs, np.random.default_rng(k)) for k in range(400)])
    np.testing.assert_allclose(draws.std(axis=0), np.exp(policy.log_std), rtol=0.25)


@needs_data
def test_forward_matches_a_torch_reimplementation():
    import torch

    policy = dapg.load_policy("pen", DAPG_DIR, allow_download=False)
    layers = [torch.nn.Linear(w.shape[1], w.shape[0]).double() for w in policy.weights]
    with torch.no_grad():
        for layer, w, b in zip(layers, policy.weights, policy.biases):
            layer.weight.copy_(torch.from_numpy(w))
            layer.bias.copy_(torch.from_numpy(b))
        obs = np.random.default_rng(3).normal(size=(5, 45))
        x = (torch.from_numpy(obs) - torch.from_numpy(policy.in_shift)) / (torch.from_numpy(policy.in_scale) + 1e-8)
        for layer in layers[:-1]:
            x = torch.tanh(layer(x))
        out = layers[-1](x) * torch.from_numpy(policy.out_scale) + torch.from_numpy(policy.out_shift)
    np.testing.assert_allclose(policy.mean_action(obs), out.numpy(), rtol=1e-12, atol=1e-12)


@needs_data
def test_door_mean_action_succeeds():
    from data_collection.rollout import make_env, rollout_episode

    policy = dapg.load_policy("door", DAPG_DIR, allow_download=False)
    spec = ADROIT_SPECS["door"]
    env = make_env("door")
    for seed in range(5):
        ep = rollout_episode(env, policy, spec, seed, deterministic=True)
        assert spec.d4rl_episode_success(ep["success"]), f"seed {seed}"


# ----- refusing unsafe pickles ---------------------------------------------------------------------------------


@pytest.mark.parametrize("fn", [os.system, eval], ids=["os.system", "builtins.eval"])
def test_rejects_code_execution_globals(tmp_path, fn):
    marker = tmp_path / "pwned"
    payload = pickle.dumps(_Evil(marker, fn), protocol=3)
    # the payload is real: a plain unpickle (in a child process) runs it
    proof = tmp_path / "proof"
    subprocess.run([sys.executable, "-c", "import pickle,sys; pickle.loads(sys.stdin.buffer.read())"],
                   input=pickle.dumps(_Evil(proof, fn), protocol=3), check=True)
    assert proof.exists()
    path = _write(tmp_path, "door-v0.pickle", payload)
    with pytest.warns(UserWarning, match="differs from the pinned"), pytest.raises(UnsafePickleError) as err:
        dapg.load_policy_file(path, "door")
    assert str(path) in str(err.value)
    assert ("posix.system" in str(err.value) or "os.system" in str(err.value)) if fn is os.system \
        else "builtins.eval" in str(err.value)
    with pytest.warns(UserWarning), pytest.raises(UnsafePickleError):
        dapg.load_demos_file(path)
    assert not marker.exists()


@needs_data
def test_rejects_modified_global_in_real_policy(tmp_path):
    data = _policy_bytes()
    assert b"cbuiltins\ngetattr\n" in data
    bad = _write(tmp_path, "door-v0.pickle", data.replace(b"cbuiltins\ngetattr\n", b"cbuiltins\neval\n", 1))
    with pytest.warns(UserWarning, match="differs from the pinned"):
        with pytest.raises(UnsafePickleError, match=r"builtins\.eval"):
            dapg.load_policy_file(bad, "door")


@needs_data
def test_rejects_tampered_nested_torch_blob(tmp_path):
    data = _policy_bytes()
    marker = tmp_path / "pwned"
    op = next((op, arg, pos) for op, arg, pos in pickletools.genops(data) if op.name == "BINBYTES")
    _, blob, pos = op
    evil = pickle.dumps(_Evil(marker), protocol=2)
    tampered = data[:pos] + b"B" + struct.pack("<I", len(evil)) + evil + data[pos + 5 + len(blob):]
    path = _write(tmp_path, "door-v0.pickle", tampered)
    with pytest.warns(UserWarning):
        with pytest.raises(UnsafePickleError, match="weights_only"):
            dapg.load_policy_file(path, "door")
    assert not marker.exists()


@needs_data
def test_rejects_getattr_outside_allow_list(tmp_path):
    data = _policy_bytes()
    # getattr(_VariableFunctions, 'tanh') -> getattr(_VariableFunctions, 'load') (same length keeps the stream valid)
    i = data.index(b"X\x04\x00\x00\x00tanh")
    path = _write(tmp_path, "door-v0.pickle", data[:i] + b"X\x04\x00\x00\x00load" + data[i + 9:])
    with pytest.warns(UserWarning):
        with pytest.raises(UnsafePickleError, match="getattr"):
            dapg.load_policy_file(path, "door")


@needs_data
def test_truncated_stream_is_refused(tmp_path):
    path = _write(tmp_path, "door-v0.pickle", _policy_bytes()[:20000])
    with pytest.warns(UserWarning):
        with pytest.raises(UnsafePickleError, match="door-v0.pickle"):
            dapg.load_policy_file(path, "door")


@needs_data
def test_own_policy_with_other_sha_loads_with_warning(tmp_path):
    data = bytearray(_policy_bytes())
    # flip a low mantissa byte of the last float in the first weight storage: still a valid pickle
    op = next((arg, pos) for op, arg, pos in pickletools.genops(bytes(data)) if op.name == "BINBYTES")
    blob, pos = op
    data[pos + 5 + len(blob) - 8] ^= 0x01
    path = _write(tmp_path, "door-v0.pickle", bytes(data))
    with pytest.warns(UserWarning, match="differs from the pinned"):
        policy = dapg.load_policy_file(path, "door")
    assert policy.sha256 != dapg.PINNED_SHA256["policies/door-v0.pickle"]
    assert policy.layer_sizes == ARCH["door"]


@needs_data
def test_wrong_task_is_a_clear_error(tmp_path):
    path = _write(tmp_path, "hammer-v0.pickle", _policy_bytes("door"))
    with pytest.warns(UserWarning):
        with pytest.raises(DapgLoadError, match="39 -> 28"):
            dapg.load_policy_file(path, "hammer")


@needs_data
def test_demos_load_with_numpy_only_allow_list():
    demos, sha = dapg.load_demos("door", DAPG_DIR, allow_download=False)
    assert sha == dapg.PINNED_SHA256["demonstrations/door-v0_demos.pickle"]
    assert len(demos) == 25
    assert sum(len(d["observations"]) for d in demos) == 6729
    assert demos[0]["observations"].shape[1] == 39 and demos[0]["actions"].shape[1] == 28
    # the demo loader does not accept the policy's globals
    with pytest.raises(UnsafePickleError, match="mjrl"):
        dapg.restricted_load(_policy_bytes(), dapg._NUMPY_GLOBALS, "policy")


def test_object_dtype_is_refused():
    data = pickle.dumps(np.array([1, "x"], dtype=object), protocol=3)
    with pytest.raises(UnsafePickleError):
        dapg.restricted_load(data, dapg._NUMPY_GLOBALS, "obj")
    ok = dapg.restricted_load(pickle.dumps({"a": np.arange(5.0)}, protocol=3), dapg._NUMPY_GLOBALS, "ok")
    assert np.array_equal(ok["a"], np.arange(5.0))


# ----- locating and downloading --------------------------------------------------------------------------------


def test_offline_download_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.delenv("HAND_DAPG_DIR", raising=False)
    monkeypatch.setenv("DEXBENCH_CACHE", str(tmp_path / "cache"))

    def offline(*a, **k):
        raise urllib.error.URLError("no network")

    monkeypatch.setattr(dapg.urllib.request, "urlopen", offline)
    with pytest.raises(DapgLoadError) as err:
        dapg.load_policy("door")
    msg = str(err.value)
    assert "\n" not in msg and "--dapg-dir" in msg and "HAND_DAPG_DIR" in msg and "hand_dapg" in msg
    assert not any((tmp_path / "cache").rglob("*.pickle*"))


def test_download_with_wrong_sha_is_deleted(tmp_path, monkeypatch):
    monkeypatch.setenv("DEXBENCH_CACHE", str(tmp_path / "cache"))

    class Resp(io.BytesIO):
        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

    monkeypatch.setattr(dapg.urllib.request, "urlopen", lambda url, timeout=None: Resp(b"not the policy"))
    with pytest.raises(DapgLoadError, match="expected 288dd213"):
        dapg.download("policies/door-v0.pickle")
    assert not any((tmp_path / "cache").rglob("*.pickle*"))


@needs_data
def test_download_with_right_sha_goes_to_cache(tmp_path, monkeypatch):
    monkeypatch.delenv("HAND_DAPG_DIR", raising=False)
    monkeypatch.setenv("DEXBENCH_CACHE", str(tmp_path / "cache"))
    payload = _policy_bytes("door")
    seen = []

    class Resp(io.BytesIO):
        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

    def fake(url, timeout=None):
        seen.append(url)
        return Resp(payload)

    monkeypatch.setattr(dapg.urllib.request, "urlopen", fake)
    policy = dapg.load_policy("door")
    assert seen == ["https://raw.githubusercontent.com/aravindr93/hand_dapg/master/dapg/policies/door-v0.pickle"]
    assert Path(policy.path) == tmp_path / "cache" / "policies" / "door-v0.pickle"
    dapg.load_policy("door")  # second time from the cache, no download
    assert len(seen) == 1


@pytest.mark.parametrize("stream", [
    # BUILD onto the stand-in class object itself (would setattr on the class)
    b"\x80\x03cmjrl.policies.gaussian_mlp\nMLP\nN}X\x01\x00\x00\x00xK\x01s\x86b.",
    # BUILD onto the shared _VariableFunctions placeholder
    b"\x80\x03ctorch._C\n_VariableFunctions\n}X\x01\x00\x00\x00xK\x01sb.",
], ids=["class-setattr", "shared-placeholder-state"])
def test_stand_ins_cannot_be_modified(stream):
    with pytest.raises(UnsafePickleError):
        dapg.restricted_load(stream, dapg._POLICY_GLOBALS, "crafted")
    assert not hasattr(dapg.StandInMLP, "x")
