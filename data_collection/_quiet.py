"""Import gymnasium-robotics without its reward-change notice.

gymnasium-robotics 1.4.2 prints a notice about the v1 dense-reward change to stderr at every import; the harness
already corrects for it (`adroit_specs.AdroitSpec.d4rl_reward`), so the notice is noise in every CLI and log.
"""
import contextlib
import io


def import_gymnasium_robotics():
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics  # noqa: F401  (registers the envs)
    return gymnasium_robotics
