import os

os.environ.setdefault("MUJOCO_GL", "disable")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIO_DIR = REPO / "scenarios"
ETH_UCY_DIR = REPO.parent / "shared" / "data" / "eth_ucy"


@pytest.fixture
def scenario_files():
    return sorted(SCENARIO_DIR.glob("*.toml"))
