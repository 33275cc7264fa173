"""A task variant in one file, kept outside bench/ (docs/tasks.md, "Adding a task"): open the door to 45 degrees and
hold it there within 15 degrees. It joins the door family (the family's env, its open-90 training data and its
models), so it needs no data of its own. tests/bench/tasks/test_one_file_task_runs.py names it in
DEXBENCH_TASK_MODULES and runs it through `bench.run` and `bench.sweep`."""
from __future__ import annotations

import math

from bench.tasks.base import TaskSpec
from bench.tasks.door import DATASET_ID, ENV_ID, FAMILY, LAYOUT, MAX_STEPS, DoorGoalSpace, HingeNear
from bench.tasks.rules import HoldAtEnd

TOY_DOOR45 = TaskSpec(
    id="toy_door45",
    description="open the door to 45 deg and hold it there (within 15 deg)",
    env_id=ENV_ID,
    max_episode_steps=MAX_STEPS,
    goal_space=DoorGoalSpace(angle=math.radians(45.0)),
    rule=HoldAtEnd(HingeNear(angle_tol=math.radians(15.0)), hold_steps=10),
    layout=LAYOUT,
    family=FAMILY,
    dataset_id=DATASET_ID,
    paper="not in the paper (a task variant of one's own)",
)

TASKS = (TOY_DOOR45,)
