"""benchmarks/planning_failures.py: refuses the report seeds, describes a collision and the ticks before it."""

import subprocess
import sys
from pathlib import Path

import pytest

from estimation import DEFAULT_ESTIMATOR

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "planning_failures.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("seeds", ["5:2", "1000,5"])
def test_report_seeds_are_refused(seeds):
    out = _run("--seeds", seeds)
    assert out.returncode == 2 and "report seeds" in out.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--seeds", "1000"), "FIRST:COUNT"),
        (("--seeds", "abc:3"), "FIRST:COUNT"),
        (("--seeds", "1000:0"), "FIRST:COUNT"),
        (("--seeds", "1000,x"), "A,B,C"),
        (("--seeds", "1000,1000"), "each once"),
        (("--seeds", "1000,-3"), "seeds >= 0"),
        (("--estimator-settings", "[1]"), "JSON object"),
        (("--planner-settings", "{oops"), "not JSON"),
        (("--estimator", "nope"), "estimator.name"),
        (("--planner-settings", '{"bogus": 1}'), "bogus"),
        (("--workers", "0"), "--workers"),
    ],
)
def test_bad_input_is_one_usage_error(args, message):
    out = _run("--seeds", "1000:1", *args)
    assert out.returncode == 2 and message in out.stderr
    assert "Traceback" not in out.stderr


def test_a_collision_is_described_with_the_ticks_before_it():
    # the obstacle-blind planner collides in almost every random_mixed scene, and early
    out = _run("--seeds", "1000:1", "--planner", "go-to-goal", "--workers", "1", "--last-ticks", "3")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("1000: collision: t=")
    ticks = [line for line in lines if line.startswith("    t=")]
    assert len(ticks) == 3 and all("from the robot centre" in line for line in ticks)
    assert lines[-1].startswith(f"{DEFAULT_ESTIMATOR} + go-to-goal, seeds 1000-1000: reached 0/1, collisions 1")


def test_a_seed_list_runs_those_seeds_and_names_them():
    out = _run("--seeds", "1001,1000", "--planner", "go-to-goal", "--workers", "1")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert [line.split(":")[0] for line in lines[:-1]] == ["1001", "1000"]  # both collide, in the order given
    assert lines[-1].startswith(f"{DEFAULT_ESTIMATOR} + go-to-goal, seeds 1001,1000: reached 0/2, collisions 2")
