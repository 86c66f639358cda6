import os
import signal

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
def ctrl_c_handled():
    """Python's own SIGINT handler for the test, whatever this process inherited.

    A test runner started in the background of a non-interactive shell (``cmd &``, nohup) inherits SIGINT
    ignored, and the code deliberately keeps an ignored SIGINT ignored (a pool worker's): the real-SIGINT cases
    would then test nothing but that rule.
    """
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.fixture
def scenario_files():
    return sorted(SCENARIO_DIR.glob("*.toml"))


def turning_target_track_counts(tracker, dt_s: float = 0.1, nominal_sigma_m: float = 0.02):
    """(tracks reported per tick, every track id) of ``tracker`` on a target at 1 m/s that turns 90 degrees at once.

    The target runs along x for 2 s, then along y, one detection per tick: the stale track's gate misses the turn
    and a second track starts on the target (the hand-over tests of the CV and the IMM tracker).
    """
    import numpy as np

    from estimation.interfaces import EstimatorInput

    counts, ids = [], set()
    for k in range(40):
        t = dt_s * k
        xy = [t, 0.0] if t <= 2.0 else [2.0, 1.0 * (t - 2.0)]
        tick = EstimatorInput(t, np.array([xy]), np.zeros(2), nominal_sigma_m, true_sigma_m=nominal_sigma_m)
        est = tracker.step(tick)
        counts.append(len(est))
        ids.update(e.track_id for e in est)
    return counts, ids
