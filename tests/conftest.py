import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _machine_load_unknown(monkeypatch):
    """The thread choosers hold back a second thread while other processes keep a core busy
    (diffcap.inference.cpu_load); a test runs as if the load were unknown (the choice by
    measured speed alone), whatever else the machine is running. tests/inference/test_cpu_load.py
    tests the meter and the holding back."""
    from diffcap.inference import cpu_load

    monkeypatch.setattr(cpu_load.OTHER_LOAD, "cores", lambda: None)
