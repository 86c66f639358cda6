"""benchmarks/q_r_grid.py: the scaled R, the grid's output, and its refusals."""

import numpy as np
import pytest

from benchmarks import q_r_grid
from estimation.r_base import RContext
from estimation.r_estimators import FixedR


def test_scaled_r_is_the_inner_r_times_the_scale():
    ctx = RContext(0.0, np.zeros(2), np.zeros(2), np.eye(2), nominal_sigma_m=0.1)
    scaled = q_r_grid.ScaledR(FixedR(), 0.5)
    np.testing.assert_allclose(scaled.estimate(ctx), 0.5 * FixedR().estimate(ctx))


def test_the_grid_prints_both_optima_and_the_unscaled_point_is_the_fixed_filter(capsys):
    args = ["--cell", "matched:linear:white:0.1", "--seeds", "100:2", "--estimator", "fixed",
            "--q-factors", "1/4,1", "--r-scales", "1/2,1"]  # fmt: skip
    assert q_r_grid.main(args) == 0
    out = capsys.readouterr().out
    assert "likelihood's best: q / q0 = " in out and "RMSE's best:" in out
    rows = [line.split() for line in out.splitlines() if line.strip().startswith(("0.25 ", "1 "))]
    assert len(rows) == 2 and all(len(r) == 7 for r in rows)  # q, then "RMSE / loglik" per scale
    rmse = {float(r[0]): (float(r[1]), float(r[4])) for r in rows}
    assert all(0.0 < v < 0.2 for pair in rmse.values() for v in pair)
    # on a straight line q0 is already more than the motion needs: halving R (a higher gain) makes the filter worse
    assert rmse[1.0][1] < rmse[1.0][0]


BAD = [["--seeds", "0:5"], ["--cell", "matched:linear:white"], ["--cell", "eth-ucy:pedestrian:white:0.1"],
       ["--q-factors", "0,1"], ["--estimator", "nope"], ["--r-scales", "1/0"], ["--cell", "matched:nomotion:white:0.1"],
       ["--cell", "matched:linear:purple:0.1"], ["--cell", "nope:linear:white:0.1"],
       ["--cell", "matched:pedestrian:white:0.1"]]  # fmt: skip


@pytest.mark.parametrize("args", BAD)
def test_bad_arguments_are_one_line_and_exit_2(args, capsys):
    assert q_r_grid.main(args) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
