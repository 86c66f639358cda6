"""Metric regression baselines (issue 8, part 7): small fixed-seed sweeps whose stored results live under
tests/baselines/; each test runs its spec again and fails with the `sweep compare` table when a metric regresses
beyond the spec's [compare] tolerance. Refresh a baseline on purpose (and commit results.parquet + sweep.json):

    rm -rf tests/baselines/tracking && sdaenav sweep sweeps/baseline_tracking.toml --out tests/baselines/tracking
    rm -rf tests/baselines/planning && sdaenav sweep sweeps/baseline_planning.toml --out tests/baselines/planning
"""

import pytest
from conftest import REPO

from sim import sweep, sweep_stats


@pytest.mark.parametrize("name", ["tracking", "planning"])
def test_metrics_have_not_regressed_from_the_stored_baseline(name, tmp_path):
    spec = sweep.load_spec(REPO / "sweeps" / f"baseline_{name}.toml")
    sweep.run_sweep(spec, tmp_path / name, workers=1, progress=False)
    base = sweep_stats.load_results(REPO / "tests" / "baselines" / name)
    result = sweep_stats.compare_results(base, sweep_stats.load_results(tmp_path / name))
    assert result.changes, "no metric was compared"
    assert not result.regressed, sweep_stats.comparison_table(result) + "\n" + "\n".join(result.problems)
