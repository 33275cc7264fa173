"""Suite-wide settings, and the `slow` marks of the tests listed in slow_tests.txt."""
import re
import sys
from collections import defaultdict
from pathlib import Path

import pytest
import torch

SLOW_LIST = Path(__file__).with_name("slow_tests.txt")
SLOW_SECONDS = 2.0


def _slow_ids() -> set[str]:
    if not SLOW_LIST.is_file():
        return set()
    return {line.strip() for line in SLOW_LIST.read_text().splitlines() if line.strip() and not line.startswith("#")}


def pytest_collection_modifyitems(config, items):
    slow = _slow_ids()
    for item in items:
        if item.nodeid in slow:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """The tests' models are tiny and dominated by per-op overhead: one thread is faster, and two threads competing
    with another process for the 2 cores ran up to 10x slower (see docs/protocol.md, CPU threads)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True, scope="session")
def _private_dexbench_home(tmp_path_factory):
    """Caches the code writes under the dexbench home (checkpoints, data summaries) go to a temporary folder, never
    the user's ~/.cache/dexbench."""
    mp = pytest.MonkeyPatch()
    mp.setenv("DEXBENCH_HOME", str(tmp_path_factory.mktemp("dexbench_home")))
    yield
    mp.undo()


if __name__ == "__main__":  # the slow list from a `pytest --durations=0` log (setup + call + teardown per test)
    seconds = defaultdict(float)
    for line in Path(sys.argv[1]).read_text().splitlines():
        m = re.match(r"^([0-9.]+)s (?:call|setup|teardown) +(.+?)\s*$", line)
        if m:
            seconds[m.group(2)] += float(m.group(1))
    print("\n".join(line for line in SLOW_LIST.read_text().splitlines() if line.startswith("#")))
    print("\n".join(sorted(n for n, t in seconds.items() if t >= SLOW_SECONDS)))
