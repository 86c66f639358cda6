"""benchmarks/prediction_coverage.py: one recorded episode replayed open loop, and its usage errors."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from estimation import DEFAULT_ESTIMATOR

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "prediction_coverage.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--seeds", "5:2"), "report seeds"),
        (("--horizons", "0.55"), "multiples of 0.1 s"),
        (("--horizons", "0,1"), "(0, 10]"),
        (("--candidate", "nope"), "unknown estimator"),
        (("--candidate", "fixed {oops"), "not JSON"),
        (("--candidate", 'sdae-aq {"adaptive_q_predictions": "nominal-member"}'), "nominal-member"),
        (("--planner", "nope"), "planner.name"),
        (("--workers", "0"), "--workers"),
    ],
)
def test_bad_input_is_one_usage_error(args, message):
    out = _run(*args)
    assert out.returncode == 2 and message in out.stderr
    assert "Traceback" not in out.stderr


def test_one_episode_is_replayed_for_each_candidate():
    # the obstacle-blind planner keeps the recorded episode short; the candidates replay its detections
    bank = 'sdae-bank {"adaptive_q_predictions": "nominal-member"}'
    out = _run("--seeds", "1000:1", "--workers", "1", "--planner", "go-to-goal", "--horizons", "0.5,1",
               "--candidate", "fixed", "--candidate", bank)  # fmt: skip
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith(f"1 random_mixed episodes recorded with {DEFAULT_ESTIMATOR} + go-to-goal")
    assert lines[1] == "fixed" and lines[4] == 'sdae-bank {"adaptive_q_predictions": "nominal-member"}'
    rows = [line for line in lines if line.strip().startswith("all")]
    assert len(rows) == 4 and [r.split()[1] for r in rows] == ["0.5", "1.0"] * 2
    for row in rows:
        n, rmse, cover, miss = (float(re.search(rf"{key} +([0-9.]+)", row).group(1))
                                for key in ("n", "rmse", "cov95", "miss"))  # fmt: skip
        assert n > 100 and 0.0 < rmse < 2.0 and 0.5 < cover <= 1.0 and 0.0 <= miss < 0.5
    # both replays saw the same scenes: about as many scored points each
    counts = [float(re.search(r"n +([0-9]+)", r).group(1)) for r in rows]
    assert abs(counts[0] - counts[2]) < 0.1 * counts[0]
