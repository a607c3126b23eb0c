from pathlib import Path

import pytest
from hoi.synth.scene import synth_sequence

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def tiny_seq(tmp_path_factory) -> Path:
    """A small procedural sequence with ground truth, made once per test session."""
    return synth_sequence(tmp_path_factory.mktemp("seq") / "tiny", frames=16, seed=3, size=(96, 128))
