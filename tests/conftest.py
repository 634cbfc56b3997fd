from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "demo"


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
