import sys
from pathlib import Path

import pytest

FAKE = Path(__file__).with_name("fake_train.py")

#: The train command the launcher tests use. To test against the real trainer, set it to
#: [sys.executable, "-m", "metricrl", "train"] (and pass tiny budgets through TINY overrides).
TRAIN_CMD = [sys.executable, str(FAKE)]
TINY = {"steps": 1000}


@pytest.fixture
def train_cmd():
    return list(TRAIN_CMD)
