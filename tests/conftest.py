"""Suite-wide settings."""
import pytest
import torch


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
