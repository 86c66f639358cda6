"""Fixed-seed regression tests of the tracking benchmark (a few seconds).

Margins come from measurement (seeds 0-4, 20 s runs, white noise, sigma 0.1 m, on the CV filter's own model:
white acceleration of the filter's PSD, q = 0.02 m^2/s^3):

* nominal sigma 3x too high: ``sdae`` RMSE 22.1 % below the fixed-R KF (oracle: 23.3 %), 1.6 % above the oracle;
* nominal = true: the oracle-R KF's position ANEES is inside its 95 % chi-square bounds.

On the paper's noiseless constant-velocity lines the same comparison goes the other way (a fixed R 9x too large
also offsets the filter's too-large process noise), so the model-matched truth is the one that tests R.
"""

import csv
import math

import numpy as np
import pytest

from benchmarks import tracking_harness as bt
from estimation.metrics import chi2_average_bounds
from estimation.r_estimators import R_ESTIMATORS

SETTINGS = bt.BenchmarkSettings(seeds=5, duration_s=20.0, workers=1)
SEEDS = tuple(range(5))


def _sdae_available() -> bool:
    import estimation.sdae_r  # noqa: F401  (registers the network R estimators)

    return "sdae" in R_ESTIMATORS


def _run(cell: bt.Cell, keys: tuple[str, ...]) -> tuple[bt.ResultTable, tuple]:
    table = bt.ResultTable([bt.run_cell(cell, SETTINGS, [bt.ROW_BY_KEY[k] for k in keys])])
    return table, bt.ResultTable.key(cell)


def test_sdae_registered():
    assert _sdae_available(), "estimation.sdae_r does not register 'sdae' in R_ESTIMATORS"


def test_sdae_beats_fixed_when_nominal_is_three_times_too_high():
    if not _sdae_available():
        pytest.fail("the 'sdae' R estimator is not registered")
    cell = bt.Cell("wrong-nominal", "cv-white-accel", "white", 0.1, 0.3, SEEDS)
    table, key = _run(cell, ("sdae", "fixed", "oracle"))
    sdae, fixed, oracle = (table.mean(key, k, "rmse") for k in ("sdae", "fixed", "oracle"))
    assert sdae <= 0.85 * fixed, f"sdae RMSE {sdae:.4f} not 15 % below fixed {fixed:.4f} (measured 22 %)"
    assert sdae <= 1.05 * oracle, f"sdae RMSE {sdae:.4f} more than 5 % above oracle {oracle:.4f} (measured 1.6 %)"


def test_oracle_anees_inside_bounds():
    cell = bt.Cell("consistency", "cv-white-accel", "white", 0.1, 0.1, SEEDS)
    table, key = _run(cell, ("oracle",))
    anees = table.mean(key, "oracle", "anees")
    n_eff = len(SEEDS) * SETTINGS.n_steps // bt.NEES_DECORRELATION_STEPS
    lo, hi = chi2_average_bounds(2, n_eff)
    assert lo <= anees <= hi, f"oracle ANEES {anees:.3f} outside [{lo:.3f}, {hi:.3f}]"
    ratio = table.mean(key, "oracle", "rmse") / bt.consistency_pcrb_rmse(SETTINGS, 0.1)
    assert 0.93 < ratio < 1.07, f"oracle RMSE / PCRB {ratio:.3f}: the KF is efficient on its own model (measured 1.01)"


def test_same_seed_same_numbers():
    short = bt.BenchmarkSettings(seeds=1, duration_s=5.0, workers=1, pf_particles=200)
    cell = bt.Cell("matched", "unicycle", "pink", 0.05, 0.05, (3,))
    rows = [bt.ROW_BY_KEY[k] for k in ("fixed", "pf")]
    a, b = (bt.run_cell(cell, short, rows).records for _ in range(2))
    assert a == b
    assert len(a) == len(rows) * len(bt.METRICS)


def test_mean_interval_is_student_t():
    mean, half, n = bt.mean_interval([1.0, 2.0, 3.0, float("nan")])
    assert (mean, n) == (2.0, 3)
    assert half == pytest.approx(4.302653 * 1.0 / math.sqrt(3), rel=1e-6)


def _fake_results() -> list[bt.CellResult]:
    cells = [bt.Cell("matched", "linear", kind, 0.05, 0.05, (0, 1)) for kind in SETTINGS.noise_kinds]
    results = []
    for cell in cells:
        records = [(row.key, seed, m, 0.1 + seed) for row in bt.ROWS for seed in cell.seeds for m in bt.METRICS]
        results.append(bt.CellResult(cell, records))
    return results


def test_results_csv_is_tidy(tmp_path):
    path = bt.write_results_csv(tmp_path / "results.csv", _fake_results(), SETTINGS)
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == (
        "experiment",
        "motion",
        "noise",
        "sigma",
        "nominal",
        "estimator",
        "seed",
        "metric",
        "value",
    )
    assert len(rows) == 1 + len(SETTINGS.noise_kinds) * len(bt.ROWS) * 2 * len(bt.METRICS)
    assert rows[1][:5] == ["matched", "linear", "white", "0.05", "0.05"]


def test_paper_table_layout():
    table = bt.ResultTable(_fake_results())
    text = bt.paper_table(table, bt.ROWS, "linear", 0.05, SETTINGS.noise_kinds, "Table 2")
    lines = text.splitlines()
    header = [c.strip() for c in lines[2].strip("|").split("|")]
    assert header[:5] == ["Algorithm", "ISE white", "IAE white", "MAE white", "RMSE white"]
    assert header[-1] == "RMSE blue"
    assert len(header) == 1 + 4 * len(SETTINGS.noise_kinds)
    assert lines[3].startswith("|---|")
    labels = [line.split("|")[1].strip() for line in lines[4:]]
    assert labels == [row.label for row in bt.ROWS]
    assert "0.6 ± 6.4" in lines[4]  # mean of 0.1 and 1.1, t-interval half-width 12.706 * 0.5


# --------------------------------------------------------------------------------------------------------------
# Issue 7: the hindsight limit, maneuvering cells, ETH/UCY at 0.4 s, the prediction error a planner sees
# --------------------------------------------------------------------------------------------------------------


def test_hindsight_row_is_never_worse_than_the_fixed_row_and_its_ratio_is_one():
    short = bt.BenchmarkSettings(seeds=3, duration_s=10.0, workers=1, hindsight_refine_evaluations=6)
    cell = bt.Cell("maneuver", "turns", "white", 0.1, 0.1, (0, 1, 2))
    table = bt.ResultTable([bt.run_cell(cell, short, [bt.ROW_BY_KEY[k] for k in ("fixed", "hindsight")])])
    key = bt.ResultTable.key(cell)
    fixed, limit = (table.per_seed(key, k, "rmse") for k in ("fixed", "hindsight"))
    assert all(limit[s] <= fixed[s] + 1e-12 for s in cell.seeds)  # its search starts at the fixed row's (q, R)
    assert bt.hindsight_ratio(table, key, "hindsight") == 1.0
    text = bt.ratio_table(table, [bt.ROW_BY_KEY[k] for k in ("fixed", "hindsight")], [key])
    assert "| Hindsight-tuned KF (limit) | 1.000 | 1.000 |" in text
    assert bt.geometric_mean([2.0, 8.0, float("nan")]) == pytest.approx(4.0)


def test_maneuver_truths_turn_and_stop():
    short = bt.BenchmarkSettings(duration_s=30.0)
    speeds = {}
    for motion in bt.MANEUVER_MOTIONS:
        cell = bt.Cell("maneuver", motion, "white", 0.1, 0.1, (0,))
        truth = bt.simulated_truth(short, cell, 0)
        assert truth.shape == (short.n_steps, 2) and np.all(np.isfinite(truth))
        assert np.array_equal(truth, bt.simulated_truth(short, cell, 0))  # seeded
        assert not np.array_equal(truth, bt.simulated_truth(short, cell, 1))
        speeds[motion] = np.linalg.norm(np.diff(truth, axis=0), axis=1) / short.dt_s
        heading = np.unwrap(np.arctan2(*np.diff(truth, axis=0)[speeds[motion] > 0.05].T[::-1]))
        if motion == "stop-and-go":
            assert np.ptp(heading) < 1e-6  # a straight line
        else:
            assert np.ptp(heading) > 2.0  # turns through more than 115 degrees in 30 s
    assert np.mean(speeds["stop-and-go"] < 1e-9) > 0.15  # stands still a good part of the time
    assert 0.2 < np.median(speeds["figure-eight"]) < 1.6 and np.max(speeds["turns"]) < 1.6


def test_prediction_errors_of_constant_velocity_extrapolation():
    times = 0.1 * np.arange(60)
    truth = np.stack([0.5 * times, np.zeros_like(times)], axis=1)
    x = np.column_stack([truth, np.full(60, 0.5), np.full(60, 0.2)])  # exact position, vy off by 0.2 m/s
    result = bt.RunTrace(times, truth, x, np.zeros((60, 4, 4)), np.zeros((60, 2, 2)), np.zeros(60))
    errors = bt.prediction_errors(times, truth, result)
    assert errors["fde_1s"] == pytest.approx(0.2) and errors["fde_2s"] == pytest.approx(0.4)
    assert errors["ade_2s"] == pytest.approx(0.2 * 2.0 * np.mean(np.arange(1, 11) / 10))
    origins = bt.prediction_origins(times)
    assert origins[0] == 10 and times[origins[-1]] <= times[-1] - 2.0 and np.all(np.diff(origins) == 8)


def test_eth_ucy_at_04_s_reads_only_the_files_recorded_at_04_s(tmp_path):
    short = bt.BenchmarkSettings(eth_tracks=30)
    tracks = bt.eth_ucy_tracks(short, "eth-ucy-0.4")
    assert len(tracks) == 30 and "biwi_eth.txt" not in {name for name, _, _ in tracks}
    assert all(np.allclose(np.diff(t), 0.4) for _, t, _ in tracks)
    assert "biwi_eth.txt" in {p.name for p in bt.eth_ucy_files(short)}
    with pytest.raises(FileNotFoundError, match=r"set SDAENAV_DATA \(or --data-dir\) to the folder holding eth_ucy/"):
        bt.eth_ucy_tracks(bt.BenchmarkSettings(eth_dir=tmp_path))
    assert bt.eth_ucy_tracks(bt.BenchmarkSettings(eth_dir=tmp_path, eth_tracks=0)) == []


def test_a_bar_names_the_worst_cells_first_and_says_when_there_are_more():
    """The bar's detail lists the four largest ratios, worst first, and an ellipsis for the rest."""
    cells = [f"exp cell{k} {r:.3f}" for k, r in enumerate([1.03, 1.20, 1.05, 1.151, 1.04])]
    assert bt._worst_four(cells) == "exp cell1 1.200, exp cell3 1.151, exp cell2 1.050, exp cell4 1.040, ..."
    assert bt._worst_four(cells[:2]) == "exp cell1 1.200, exp cell0 1.030"


def test_issue_7_bars_judge_the_default_estimator_not_the_papers_sdae():
    """The limit bars read the row of ``DEFAULT_ESTIMATOR``: here it is at the limit, ``sdae`` far off."""
    from estimation import DEFAULT_ESTIMATOR

    rmse = {"hindsight": 1.0, DEFAULT_ESTIMATOR: 1.01, "fixed": 1.02, "sdae": 1.5}  # every other row 1.2
    cell = bt.Cell("matched", "linear", "white", 0.05, 0.05, (0, 1))
    records = [(row.key, seed, "rmse", rmse.get(row.key, 1.2) + 1e-3 * seed) for row in bt.ROWS for seed in (0, 1)]
    table = bt.ResultTable([bt.CellResult(cell, records)])
    limit = bt.bar_hindsight(table)
    assert limit.passed and DEFAULT_ESTIMATOR in limit.name
    peers = bt.bar_limit_peers(table, bt.ROWS)
    assert peers.passed and peers.detail.startswith(f"{DEFAULT_ESTIMATOR} 1.0")
    assert not bt.bar_hindsight(table, subject="sdae").passed  # the paper's sdae, 50 % above the limit
