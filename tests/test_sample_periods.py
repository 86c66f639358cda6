"""benchmarks/sample_periods.py: a short table at a few periods, and its usage errors."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "sample_periods.py"
sys.path.insert(0, str(SCRIPT.parent))

import sample_periods  # noqa: E402


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--periods", "0.1,x"), "comma-separated numbers"),
        (("--sigmas", "0,0.1"), "positive numbers"),
        (("--estimators", "fixed,nope"), "unknown or unsupported estimators: nope"),
        (("--estimators", "pf"), "pf is not supported"),
        (("--tracks", "0"), "--tracks"),
        (("--periods", "20", "--duration", "30"), "a third of --duration"),
        (("--r-settings", "{bad"), "not JSON"),
        (("--r-settings", "[1]"), "a JSON object"),
        (("--r-settings", '{"nope": 1}'), "unexpected keyword argument 'nope'"),
        (("--r-settings", '{"min_noise_share": 2}'), "min_noise_share must be in [0, 1]"),
    ],
)
def test_usage_errors_are_one_line(args, message):
    out = _run(*args, "--eth-dir", "")
    assert out.returncode == 2 and message in out.stderr, out.stderr


def test_a_quick_table_scores_every_estimator_against_fixed_at_each_period():
    out = _run("--quick", "--periods", "0.1,0.4", "--estimators", "sdae,oracle")
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines() if line.strip().startswith("walkers")]
    assert [float(r[1]) for r in rows] == [0.1, 0.4]
    for r in rows:  # walkers, period, fixed's RMSE, then per estimator its ratio (and R for the network one)
        fixed_rmse, cells = float(r[2]), [float(v.rstrip("!")) for v in r[3:] if re.fullmatch(r"[0-9.]+!?", v)]
        fixed, sdae, sdae_r, oracle = cells  # ratios to fixed's RMSE, and sdae's R / sigma^2 after its ratio
        assert 0.02 < fixed_rmse < 0.2
        assert fixed == 1.0 and oracle == 1.0  # the reference, and the oracle R is the true (= fixed's) one
        assert 0.9 < sdae < 1.1 and 0.7 < sdae_r < 1.4  # measured 1.000 and 0.98-1.01


def test_walkers_are_seeded_and_sampled_at_the_period():
    a = sample_periods.walkers(3, 0.4, 12.0, np.random.default_rng(1))
    b = sample_periods.walkers(3, 0.4, 12.0, np.random.default_rng(1))
    for (ta, xa), (tb, xb) in zip(a.values(), b.values(), strict=True):
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_allclose(np.diff(ta), 0.4)
        speed = np.linalg.norm(np.diff(xa, axis=0), axis=1) / 0.4
        assert 0.2 < np.median(speed) < 2.5


def test_a_folder_without_eth_ucy_tables_is_one_line(tmp_path):
    out = _run("--quick", "--eth-dir", str(tmp_path))  # --quick drops the real rows: nothing to read
    assert out.returncode == 0
    out = _run("--periods", "1", "--sigmas", "0.1", "--tracks", "1", "--duration", "15", "--eth-dir", str(tmp_path))
    assert out.returncode == 1 and "no ETH/UCY track files" in out.stderr and "--eth-dir" in out.stderr
    assert "Traceback" not in out.stderr
    (tmp_path / "notes.txt").write_text("not a table\n")
    out = _run("--periods", "1", "--sigmas", "0.1", "--tracks", "1", "--duration", "15", "--eth-dir", str(tmp_path))
    assert out.returncode == 1 and "notes.txt" in out.stderr and "Traceback" not in out.stderr
