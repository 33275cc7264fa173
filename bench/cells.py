"""The cells of a set of tables and the key of each (`bench.store.cell_key`): what a sweep runs and what a report
reads from the store, so the two share it without importing each other.

A cell's key covers everything that decides its numbers: the method and task, the try, the preset's training
settings and protocol (`cell_preset_spec`), the trained model's key (`model_identity`: method config, dataset
identity, preset), the planner's sampling-time settings (`sampling_settings`), the evaluation config, the guide
file's sha256, the device and, where it changes results, the denoiser backend (`denoiser_spec`).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable


@dataclass
class PlannedCell:
    key: str
    spec: dict
    method: str
    task: str
    try_idx: int
    model_key: str
    guide: str | None
    eval: dict


@dataclass
class SweepPlan:
    cells: list[PlannedCell] = field(default_factory=list)
    skipped: dict = field(default_factory=dict)  # (method, task, guide) -> reason
    model_of: dict = field(default_factory=dict)  # model key -> (method, task) that trains it
    entry_cells: dict = field(default_factory=dict)  # (table, row, col) -> [cell keys]
    notes: list = field(default_factory=list)  # what the plan assumed (a dataset identity taken from the store)


def _repo_path(p: str) -> Path:
    from bench.tables import REPO

    path = Path(p)
    return path if path.is_absolute() else REPO / path


def recorded_dataset_identity(task, data_source: str, recorded: dict[str, set[str]], err) -> tuple[str, str]:
    """The one (dataset id, hash) that stored cells were made from for this task and source, for a dataset that is
    not on this machine (`err`, its DataError, is raised again when there is none, or more than one)."""
    from bench.data import DataError, candidate_dataset_ids

    found = [(i, h) for i in candidate_dataset_ids(task, data_source) for h in sorted(recorded.get(i, ()))]
    if len(found) == 1:
        return found[0]
    if found:
        raise DataError(f"{str(err).splitlines()[0]}; the store holds cells of {len(found)} versions of it "
                        f"({', '.join(f'{i} {h}' for i, h in found)}): build the dataset or pass --data-source")
    raise err


def model_identity(method: str, task, preset, data_source: str, data_root, cache: dict,
                   recorded: Callable[[], dict] | None = None) -> tuple[str, object]:
    """(model key, planner config) of `method` on `task` under `preset`, without loading episodes or weights.
    Where the dataset is absent and `recorded` is given (the store's `dataset_identities`), the identity the stored
    cells name stands in for it (`cache["notes"]` says so)."""
    from bench.data import DataError, dataset_identity
    from bench.problem import planning_problem
    from methods import registry
    from methods.planner import checkpoint_meta

    dkey = (task.train_data, task.split.name if task.split else None, data_source, str(data_root))
    if dkey not in cache:
        try:
            cache[dkey] = dataset_identity(task, data_source, data_root)
        except DataError as err:
            if recorded is None:
                raise
            if "recorded" not in cache:
                cache["recorded"] = recorded()
            cache[dkey] = recorded_dataset_identity(task, data_source, cache["recorded"], err)
            cache.setdefault("notes", []).append(
                f"{cache[dkey][0]} is not on this machine: its identity (hash {cache[dkey][1]}) is the one the "
                f"store's cells name")
    dataset_id, dataset_hash = cache[dkey]
    problem = planning_problem(task, max_episode_steps=preset.protocol.max_episode_steps)
    entry = registry.get_method(method).resolve(problem)
    config = entry.make_config(defaults=preset.planner)
    meta = checkpoint_meta(entry.planner_class(), config, dataset_id, dataset_hash, preset.key())
    return meta.key(), config


def cell_preset_spec(preset) -> dict:
    """What of a preset decides a cell's numbers: the model identity's training config plus the step count, the
    planner overrides and the protocol (not logging, progress or speed options, which change nothing)."""
    import dataclasses

    key = preset.key()
    return {"name": key["name"], "train": {**key["train"], "steps": preset.train.steps},
            "planner": dict(preset.planner), "protocol": dataclasses.asdict(preset.protocol)}


def sampling_settings(config) -> dict:
    """The planner's sampling-time settings (guidance scale, term weights, caps, ...): they decide a cell's numbers
    but not its model, so they are part of the cell key and not of the model key."""
    import json

    from methods.checkpoint import to_jsonable

    cls = type(config)
    # fields added after cells were stored: left out of the key while at the value that reproduces the behaviour
    # from before the field existed (not the current default, which may have changed since), so adding one keeps
    # the finished cells and a changed default makes new keys
    omit = {f for f, legacy in getattr(cls, "KEY_OMIT_AT", {}).items() if getattr(config, f) == legacy}
    d = to_jsonable(config.to_dict())
    return json.loads(json.dumps({f: d[f] for f in getattr(cls, "SAMPLING_FIELDS", ()) if f in d and f not in omit}))


def denoiser_spec(backend: str | None = None) -> dict:
    """The denoiser backend's part of a cell key: nothing for eager and jit (bitwise the same records, so existing
    keys stay valid), the name for the others (gemm, inductor: float-rounding equal, so their cells are kept apart).
    ``backend`` None: the default (``jit``)."""
    from methods.accel.denoiser import BITWISE_BACKENDS, default_backend

    name = default_backend() if backend is None else backend
    return {} if name in BITWISE_BACKENDS else {"denoiser": name}


def numerics_spec(numerics: dict | None = None) -> dict:
    """The numerics policy's part of a cell key: nothing for the defaults (existing keys stay valid), the settings
    otherwise (TF32 or deterministic kernels change CUDA results, so their cells are kept apart)."""
    from methods.numerics import Numerics

    n = Numerics(**(numerics or {}))
    return {} if n == Numerics() else {"numerics": n.as_dict()}


def plan_sweep(tables, preset, *, data_source="auto", data_root=None, device="cpu", denoiser=None,
               recorded_datasets: Callable[[], dict] | None = None, numerics: dict | None = None) -> SweepPlan:
    """The cells of `tables` under `preset` and their keys; `denoiser`: the backend the cells are evaluated with.
    `recorded_datasets` (a report's store's `dataset_identities`): where a dataset is absent, key its cells by the
    identity stored cells name, so that a checkout without the data still finds the committed results."""
    import dataclasses

    from bench.evaluation.cell import eval_config_for
    from bench.data import DataError
    from bench.store import cell_key
    from bench.tasks import get_task

    plan = SweepPlan()
    seen: dict = {}
    cache: dict = {}
    preset_spec = cell_preset_spec(preset)
    for table in tables:
        for e in table.entries:
            ident = (e.method, e.task, e.guide, e.eval)
            if ident in plan.skipped:
                continue
            if ident not in seen:
                task = get_task(e.task)
                guide_sha = None
                if e.guide is not None:
                    gp = _repo_path(e.guide)
                    if not gp.is_file():
                        plan.skipped[ident] = f"no guide file {e.guide}"
                        continue
                    guide_sha = hashlib.sha256(gp.read_bytes()).hexdigest()
                try:
                    mkey, config = model_identity(e.method, task, preset, data_source, data_root, cache,
                                                  recorded_datasets)
                except DataError as err:
                    plan.skipped[ident] = str(err).splitlines()[0]
                    continue
                except (ValueError, ImportError, TypeError) as err:
                    plan.skipped[ident] = f"method {e.method} is not available on {e.task}: {err}"
                    continue
                cfg = eval_config_for(task, preset, config, device=device, progress=False, **e.eval_overrides)
                eval_spec = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("progress", "tries")}
                sampling = sampling_settings(config)
                keys = []
                for t in range(cfg.tries):
                    spec = {"method": e.method, "task": task.id, "try": t, "preset": preset_spec, "model_key": mkey,
                            "sampling": sampling, "eval": eval_spec, "guide_sha256": guide_sha, "device": device,
                            **denoiser_spec(denoiser), **numerics_spec(numerics)}
                    c = PlannedCell(cell_key(spec), spec, e.method, task.id, t, mkey,
                                    str(_repo_path(e.guide)) if e.guide else None, dict(e.eval_overrides))
                    plan.cells.append(c)
                    keys.append(c.key)
                plan.model_of.setdefault(mkey, (e.method, task.id))
                seen[ident] = keys
            plan.entry_cells[(table.name, e.row, e.col)] = seen[ident]
    plan.notes = cache.get("notes", [])
    return plan


def restrict(table, methods=None, tasks=None):
    """The table with only the entries of the given method and task ids (None: all); a registered method the table
    does not list gets a row of its own (`bench.tables.with_methods`)."""
    import dataclasses

    from bench.tables import NOT_IN_PAPER, with_methods

    if not methods and not tasks:
        return table
    from methods.registry import METHODS

    table = with_methods(table, [m for m in methods or () if m in METHODS])  # unknown ids are the CLI's to refuse
    entries = tuple(e for e in table.entries if (not methods or e.method in methods) and (not tasks or e.task in tasks))
    rows = tuple(r for r in table.rows if any(e.row == r for e in entries))
    cols = tuple(c for c in table.cols if any(e.col == c for e in entries))
    paper_average, note = table.paper_average, table.note
    averaged_over, all_of = (rows, table.rows) if table.average == "row" else (cols, table.cols)
    all_of = tuple(lab for lab in all_of if not lab.endswith(NOT_IN_PAPER))  # the paper's (not with_tasks' new)
    if table.average and paper_average and averaged_over != all_of:
        # the paper's printed average covers every row (column); beside ours, over fewer, it would mislead
        paper_average = _paper_mean_over(entries, table.average)
        note = "; ".join(x for x in (note, f"the paper's average is recomputed over the {len(averaged_over)} "
                                            f"{'rows' if table.average == 'row' else 'columns'} shown (its printed "
                                            f"one covers all {len(all_of)})") if x)
    return dataclasses.replace(table, entries=entries, rows=rows, cols=cols, paper_average=paper_average, note=note)


def _paper_mean_over(entries, average: str) -> dict:
    """Per column (average="row") or per row (average="col"): the mean of the paper's numbers over the entries,
    only where the paper has every one of them."""
    groups: dict[str, list] = {}
    for e in entries:
        groups.setdefault(e.col if average == "row" else e.row, []).append(e.paper)
    return {lab: round(sum(p[0] for p in ps) / len(ps), 1) for lab, ps in groups.items()
            if all(p is not None for p in ps)}


