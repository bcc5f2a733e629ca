"""Suite-wide set-up."""

import signal

# A suite started in the background of a non-interactive shell (`./scripts/test.sh &`, some CI runners) inherits
# SIGINT ignored, and exec passes SIG_IGN on to every child: the tests that Ctrl-C a trainer or a sweep would
# then wait forever. A Python handler here is reset to the default in each child, so they see Ctrl-C again.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``-n 2 --dist loadgroup``): one test file per worker at a time, so a module's fixtures
    are built once; the launcher files share one group, so two Ray clusters or Slurm emulations never overlap."""
    import pytest

    if not config.pluginmanager.hasplugin("xdist"):
        return
    together = {"test_launch.py", "test_real_trainer.py"}
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group("launchers" if name in together else str(item.path)))
