import sys
from pathlib import Path

import pytest

FAKE = Path(__file__).with_name("fake_train.py")

#: The train command the launcher tests use. To test against the real trainer, set it to
#: [sys.executable, "-m", "metricrl", "train"] (and pass tiny budgets through TINY overrides).
TRAIN_CMD = [sys.executable, str(FAKE)]
TINY = {"steps": 1000}


def need_submitit():
    """submitit as the slurm launcher imports it (``pytest.importorskip`` would run its logging set-up, which closes
    the handlers dm_control's absl made, and their streams: pytest's capture), or a skip."""
    from metricrl.experiments.launch import import_submitit

    try:
        return import_submitit()
    except ImportError:
        pytest.skip("submitit is not installed (extra 'cluster')")


@pytest.fixture
def train_cmd():
    return list(TRAIN_CMD)
