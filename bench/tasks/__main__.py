"""`python -m bench.tasks` lists the task ids; `--show ID` prints one task's full definition."""
from __future__ import annotations

import argparse
import sys

from bench.tasks import UnknownTaskError, get_task, list_tasks


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.tasks", description=__doc__)
    p.add_argument("--show", metavar="ID", help="print the full definition of a task (e.g. door_open@45)")
    args = p.parse_args(argv)
    if args.show:
        try:
            print(get_task(args.show).describe())
        except UnknownTaskError as e:
            print(e, file=sys.stderr)
            return 2
        return 0
    tasks = list_tasks()
    width = max(len(t.id) for t in tasks)
    for t in tasks:
        print(f"{t.id:<{width}}  {t.description}")
    print(f"{'door_open@<deg>':<{width}}  open the door to any angle in (0, 139] degrees")
    return 0


if __name__ == "__main__":
    sys.exit(main())
