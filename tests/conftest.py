import os

os.environ.setdefault("MUJOCO_GL", "disable")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIO_DIR = REPO / "scenarios"
# the ETH/UCY data (not part of the project): $SDAENAV_DATA/eth_ucy, by default the shared copy beside the repository
os.environ.setdefault("SDAENAV_DATA", str(REPO.parent / "shared" / "data"))
ETH_UCY_DIR = Path(os.environ["SDAENAV_DATA"]) / "eth_ucy"
#: the smallest valid scenario file: one constant-velocity obstacle (tests edit it into invalid ones)
MINIMAL_SCENARIO_TOML = """
name = "t"
duration_s = 5.0
[robot]
start = [0.0, 0.0]
goal = [5.0, 5.0]
[[moving_obstacles]]
name = "a"
radius_m = 0.3
[moving_obstacles.motion]
model = "constant_velocity"
start = [3.0, 0.0]
"""


@pytest.fixture
def scenario_files():
    return sorted(SCENARIO_DIR.glob("*.toml"))
