"""``sdaenav track``: trajectories and sensor logs in, estimates and metrics out."""

import csv
import json
import math

import numpy as np
import pytest
from conftest import ETH_UCY_DIR

from sim.cli import main


def write_truth(path, n=120, ids=(0, 1), drop=()):
    rows = ["t,id,x,y"]
    for i in ids:
        for k in range(n):
            if (i, k) in drop:
                continue
            t = 0.1 * k
            rows.append(f"{t:.1f},{i},{0.6 * t + 2 * i:.5f},{math.sin(0.4 * t) - i:.5f}")
    path.write_text("\n".join(rows) + "\n")


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_trajectory_with_added_noise_gives_estimates_and_metrics(tmp_path, capsys):
    write_truth(tmp_path / "truth.csv")
    out = tmp_path / "out"
    argv = ["track", "--trajectory", str(tmp_path / "truth.csv"), "--noise", "white:0.1", "--estimator", "fixed",
            "--seed", "4", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    rows = read(out / "estimates.csv")
    assert list(rows[0]) == ["t", "id", "x", "y", "vx", "vy", "P_xx", "P_xy", "P_yy", "R_xx", "R_yy"]
    assert len(rows) == 240
    metrics = json.loads((out / "metrics.json").read_text())["metrics"]
    assert metrics["num_tracks"] == 2
    assert 0.0 < metrics["pooled_rmse"] < 0.1  # filtered below the 0.1 m noise
    assert "pooled RMSE" in capsys.readouterr().out
    # same seed, same numbers
    assert main(argv[:-1] + [str(tmp_path / "again")]) == 0
    assert (tmp_path / "again" / "estimates.csv").read_text() == (out / "estimates.csv").read_text()


def test_measurement_log_with_missing_rows_is_filtered_across_the_gaps(tmp_path):
    write_truth(tmp_path / "truth.csv")
    rng = np.random.default_rng(0)
    drop = {(0, k) for k in range(40, 60)} | {(1, 7)}
    write_truth(tmp_path / "meas_clean.csv", drop=drop)
    lines = (tmp_path / "meas_clean.csv").read_text().splitlines()
    noisy = [lines[0]]
    for line in lines[1:]:
        t, i, x, y = line.split(",")
        noisy.append(f"{t},{i},{float(x) + 0.05 * rng.normal():.5f},{float(y) + 0.05 * rng.normal():.5f}")
    (tmp_path / "meas.csv").write_text("\n".join(noisy) + "\n")
    out = tmp_path / "out"
    assert main(["track", "--measurements", str(tmp_path / "meas.csv"), "--truth", str(tmp_path / "truth.csv"),
                 "--nominal-sigma", "0.05", "--estimator", "sage-husa", "--out", str(out)]) == 0  # fmt: skip
    rows = read(out / "estimates.csv")
    assert len(rows) == 240 - len(drop)  # one row per measurement time per track
    assert not any(r["id"] == "0" and 4.0 <= float(r["t"]) < 6.0 for r in rows)
    assert json.loads((out / "metrics.json").read_text())["metrics"]["pooled_rmse"] < 0.15


def test_eth_ucy_recording_with_its_frame_period(tmp_path):
    out = tmp_path / "out"
    argv = ["track", "--trajectory", str(ETH_UCY_DIR / "uni_examples.txt"), "--format", "eth-ucy",
            "--frame-period", "0.4", "--noise", "white:0.1", "--estimator", "fixed", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    metrics = json.loads((out / "metrics.json").read_text())["metrics"]
    assert metrics["num_tracks"] > 50
    assert metrics["pooled_rmse"] < 0.15


@pytest.mark.parametrize(
    ("content", "needle"),
    [("t,id,x,y\n0,0,1,1\n0.1,0,oops,1\n", ":3:"), ("time,x,y\n0,1,1\n", ":1:"), ("t,id,x,y\n0,0,1\n", ":2:")],
)
def test_malformed_file_names_the_line(tmp_path, capsys, content, needle):
    (tmp_path / "bad.csv").write_text(content)
    assert main(["track", "--measurements", str(tmp_path / "bad.csv"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "bad.csv" in err[0]


def test_unknown_estimator_is_a_usage_error(tmp_path, capsys):
    write_truth(tmp_path / "truth.csv")
    assert main(["track", "--trajectory", str(tmp_path / "truth.csv"), "--estimator", "tea-leaves"]) == 2
    assert "--estimator" in capsys.readouterr().err


def write_line(path, n=150, speed=0.8):
    """One id walking a straight line at constant speed, sampled at 0.1 s."""
    rows = ["t,id,x,y"] + [f"{0.1 * k:.1f},0,{speed * 0.1 * k:.5f},{0.3 * speed * 0.1 * k:.5f}" for k in range(n)]
    path.write_text("\n".join(rows) + "\n")


@pytest.mark.parametrize("estimator", ["fixed", "sdae-aq", "pf"])
def test_accel_psd_sets_the_motion_models_process_noise(tmp_path, estimator):
    write_line(tmp_path / "line.csv", n=150 if estimator != "pf" else 40)
    rmse = {}
    for q in (None, "0.01"):
        out = tmp_path / f"out-{q}"
        argv = ["track", "--trajectory", str(tmp_path / "line.csv"), "--noise", "white:0.1", "--estimator", estimator,
                "--seed", "2", "--out", str(out), *(["--accel-psd", q] if q else [])]  # fmt: skip
        assert main(argv) == 0
        doc = json.loads((out / "metrics.json").read_text())
        assert doc["config"]["accel_psd"] == (None if q is None else float(q))
        rmse[q] = doc["metrics"]["pooled_rmse"]
    estimates = [(tmp_path / f"out-{q}" / "estimates.csv").read_text() for q in (None, "0.01")]
    assert estimates[0] != estimates[1]
    if estimator != "pf":  # the 500-particle filter impoverishes with a small q (measured: 0.095 against 0.090 m)
        # a straight walker: the default q = 0.5 m^2/s^3 follows the noise more than a q 50x smaller does
        assert rmse["0.01"] < 0.9 * rmse[None]


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "1e5"])
def test_a_bad_accel_psd_is_one_line_naming_the_flag(tmp_path, capsys, value):
    write_line(tmp_path / "line.csv")
    argv = ["track", "--trajectory", str(tmp_path / "line.csv"), "--accel-psd", value, "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--accel-psd" in err[0]
    assert not (tmp_path / "o" / "estimates.csv").exists()


def test_the_default_estimator_is_the_bank_of_filters_over_q(tmp_path):
    from estimation import DEFAULT_TRACK_ESTIMATOR

    write_line(tmp_path / "line.csv", n=60)
    assert main(["track", "--trajectory", str(tmp_path / "line.csv"), "--out", str(tmp_path / "o")]) == 0
    doc = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert doc["estimator"] == DEFAULT_TRACK_ESTIMATOR == "sdae-bank"
