"""Shipped models (bench.shipped): exported once, found without training, and without the dataset."""
from __future__ import annotations

import pytest
import torch

from tests.bench.test_run import data_root  # noqa: F401 - the 4-episode door set fixture


def test_export_then_evaluate_without_training_or_data(data_root, tmp_path, monkeypatch):
    from bench import shipped
    from bench.evaluation.cell import prepare
    from bench.data import DatasetSummary

    monkeypatch.setattr(shipped, "REPO", tmp_path / "repo")
    trained = prepare("dexhanddiff", "door_open30", "smoke", data_source="dapg", data_root=data_root,
                      ckpt_dir=tmp_path / "ckpt_a")
    assert trained.train_info["trained"] is True
    out = shipped.export(trained, command="test")
    assert out == tmp_path / "repo" / "results" / "smoke" / "models" / trained.model_key
    assert {p.name for p in out.iterdir()} == {"model.safetensors", "config.json", "summary.json", "provenance.json"}
    with pytest.raises(FileExistsError):
        shipped.export(trained)

    # a machine with the dataset but an empty checkpoint folder: the shipped weights, no training
    again = prepare("dexhanddiff", "door_open30", "smoke", data_source="dapg", data_root=data_root,
                    ckpt_dir=tmp_path / "ckpt_b", lazy_data=True)
    assert again.train_info["trained"] is False and again.train_info["shipped"] == str(out)
    for (k, a), (_, b) in zip(trained.planner.state_dict().items(), again.planner.state_dict().items()):
        assert torch.equal(a, b), k

    # a machine without the dataset: found by method, config, preset and env; evaluated with the shipped summary
    bare = prepare("dexhanddiff", "door_open30", "smoke", data_source="dapg", data_root=tmp_path / "no_data",
                   ckpt_dir=tmp_path / "ckpt_c", lazy_data=True)
    assert isinstance(bare.data, DatasetSummary) and bare.model_key == trained.model_key
    assert bare.train_info["trained"] is False
    obs = torch.zeros(1, 39)
    g = torch.Generator().manual_seed(0)
    p1 = trained.planner.eval().plan(obs, torch.ones(1, 1), generator=g)
    p2 = bare.planner.eval().plan(obs, torch.ones(1, 1), generator=torch.Generator().manual_seed(0))
    assert torch.equal(p1.actions, p2.actions)

    # --shipped: the committed model whatever data is here; a clear error where none is committed
    only = prepare("dexhanddiff", "door_open30", "smoke", data_source="dapg", data_root=tmp_path / "no_data",
                   ckpt_dir=tmp_path / "ckpt_e", shipped_only=True)
    assert only.model_key == trained.model_key and only.train_info["shipped"] == str(out)
    from bench.evaluation.cell import MethodUnavailable

    with pytest.raises(MethodUnavailable, match="no shipped diffuser model"):
        prepare("diffuser", "door_open30", "smoke", data_root=data_root, ckpt_dir=tmp_path / "ckpt_f",
                shipped_only=True)

    # nothing shipped and no dataset: the usual data error
    from bench.data import DataError

    with pytest.raises(DataError):
        prepare("diffuser", "door_open30", "smoke", data_source="dapg", data_root=tmp_path / "no_data",
                ckpt_dir=tmp_path / "ckpt_d", lazy_data=True)


def test_a_shipped_config_that_does_not_parse_is_one_clear_line(tmp_path, monkeypatch, capsys):
    """`bench.run --shipped` over a truncated config.json ended in a raw JSONDecodeError traceback; now it names
    the file and how to restore it, like a damaged model.safetensors does."""
    from bench import run as bench_run
    from bench import shipped

    monkeypatch.setattr(shipped, "REPO", tmp_path / "repo")
    bad = tmp_path / "repo" / "results" / "cpu" / "models" / "0123456789abcdef"
    bad.mkdir(parents=True)
    (bad / "config.json").write_text('{"key": "0123456789abcdef", "method_id": "dexhan')
    (bad / "summary.json").write_text("{}")
    rc = bench_run.main(["--method", "dexhanddiff", "--task", "door_open90", "--preset", "cpu", "--shipped",
                         "--tries", "1", "--seeds", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert "config.json does not parse" in err and str(bad) in err


def test_export_of_a_kept_earlier_step(data_root, tmp_path, monkeypatch):
    """`python -m bench.shipped --train-steps N` ships the checkpoint of step N of a run trained further."""
    import json

    from bench import shipped
    from bench.evaluation.cell import prepare
    from bench.presets import get_preset
    from bench.shipped.__main__ import main

    monkeypatch.setattr(shipped, "REPO", tmp_path / "repo")
    kw = dict(data_source="dapg", data_root=data_root, ckpt_dir=tmp_path / "ckpt")
    prepare("dexhanddiff", "door_open30", "smoke", **kw)
    prepare("dexhanddiff", "door_open30", get_preset("smoke").with_train_steps(40), **kw)
    argv = ["--method", "dexhanddiff", "--task", "door_open30", "--preset", "smoke", "--data-source", "dapg",
            "--data-root", str(data_root), "--ckpt-dir", str(tmp_path / "ckpt"), "--train-steps", "20"]
    assert main(argv) == 0
    out = next((tmp_path / "repo" / "results" / "smoke" / "models").iterdir())
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["step"] == 20 and "trained on to step 40" in prov["training_run"]["note"]


def test_a_kept_checkpoint_loads_while_a_trainer_holds_the_lock(data_root, tmp_path):
    """Diagnostics of a curve's earlier step run beside the training that continues the same model."""
    import threading

    from bench.evaluation.cell import model_lock, prepare

    kw = dict(data_source="dapg", data_root=data_root, ckpt_dir=tmp_path / "ckpt")
    trained = prepare("dexhanddiff", "door_open30", "smoke", **kw)
    loaded = {}
    with model_lock(trained.run_dir):  # what a trainer of the next stage holds
        t = threading.Thread(target=lambda: loaded.update(p=prepare("dexhanddiff", "door_open30", "smoke", **kw)),
                             daemon=True)
        t.start()
        t.join(timeout=120)
        assert not t.is_alive(), "the load waited for the training lock"
    assert loaded["p"].train_info == {**loaded["p"].train_info, "trained": False, "loaded_step": 20}
    for (k, a), (_, b) in zip(trained.planner.state_dict().items(), loaded["p"].planner.state_dict().items()):
        assert torch.equal(a, b), k
