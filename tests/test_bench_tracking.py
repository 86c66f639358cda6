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

import pytest

from estimation import bench_tracking as bt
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
