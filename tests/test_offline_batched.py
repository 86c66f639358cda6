"""``track_all``: the lockstep batches write the per-id filter's estimates.csv, streamed or not, in any batch size."""

import numpy as np
import pytest

import estimation.sdae_r  # noqa: F401 - registers the network R estimators
from estimation import DEFAULT_ESTIMATOR
from estimation.offline import (
    ESTIMATE_COLUMNS,
    TrackOutput,
    add_noise,
    estimate_lines,
    offline_estimator_names,
    track_all,
    write_estimates,
)
from estimation.r_estimators import make_r_estimator
from estimation.registry import VARIANT_R_NAMES, VARIANT_SETTINGS
from estimation.tracker import TrackerSettings, filter_trajectory

CHEAP = ["fixed", "oracle", "sage-husa", "innovation", "vb", "sdae", "sdae-paper", "dae", "dae-paper", "sdae-sgd",
         "sdae-aq"]  # fmt: skip
NOMINAL_M, TRUE_M = 0.1, 0.08


@pytest.fixture(scope="module")
def log():
    """Truth and noisy measurements of 9 ids (300 rows): different lengths, start times and periods, a gap."""
    rng = np.random.default_rng(5)
    truth = {}
    for i, (n, period_s) in enumerate([(40, 0.1), (25, 0.1), (60, 0.4), (1, 0.1), (33, 0.2), (50, 0.1), (30, 0.1),
                                       (35, 0.05), (26, 0.1)]):  # fmt: skip
        t = rng.uniform(0.0, 2.0) + period_s * np.arange(n)
        truth[10 * i + 3] = (t, rng.uniform(-5, 5, 2) + np.outer(t, rng.uniform(-1, 1, 2)))
    meas = add_noise(truth, "white", TRUE_M, rng)
    meas[13][1][5:9] = np.nan
    return truth, meas


def per_id_csv(meas, name, path):
    """estimates.csv written from one filter_trajectory call per id (the reference)."""
    out = TrackOutput(name)
    for i, (t, z) in sorted(meas.items()):
        if len(t) >= 2:
            r_estimator = make_r_estimator(VARIANT_R_NAMES.get(name, name))
            settings = TrackerSettings(**VARIANT_SETTINGS.get(name, {}))  # sdae-aq: adaptive_q="whiteness"
            out.estimates[i] = filter_trajectory(t, z, "cv", r_estimator, settings, nominal_sigma_m=NOMINAL_M,
                                                 true_sigma_m=TRUE_M)  # fmt: skip
    write_estimates(path, out)
    return path.read_text()


def numbers(text):
    """The CSV body as a float array (empty fields NaN)."""
    rows = [[float(c) if c else np.nan for c in line.split(",")] for line in text.splitlines()[1:]]
    return np.array(rows)


@pytest.mark.parametrize("name", CHEAP)
def test_batched_estimates_equal_the_per_id_filter(tmp_path, log, name):
    truth, meas = log
    reference = per_id_csv(meas, name, tmp_path / "ref.csv")
    out = track_all(meas, name, NOMINAL_M, truth=truth, true_sigma_m=TRUE_M, estimates_path=tmp_path / "est.csv",
                    batch_rows=120)  # several batches  # fmt: skip
    got = (tmp_path / "est.csv").read_text()
    assert got.splitlines()[0] == ",".join(ESTIMATE_COLUMNS)
    a, b = numbers(got), numbers(reference)
    assert a.shape == b.shape and a.shape[0] > 290
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=0)
    assert out.num_filtered == 8 and out.estimates == {} and out.metrics["num_tracks"] == 8


def test_the_default_estimator_is_tracked_offline_with_its_adaptive_process_noise(log):
    truth, meas = log
    assert DEFAULT_ESTIMATOR in offline_estimator_names()
    default = track_all(meas, DEFAULT_ESTIMATOR, NOMINAL_M, truth=truth, true_sigma_m=TRUE_M)
    paper = track_all(meas, "sdae", NOMINAL_M, truth=truth, true_sigma_m=TRUE_M)
    # the same SDAE R and start, another q once the whiteness test has innovations to read: the states part
    assert default.estimates.keys() == paper.estimates.keys()
    for i, mine in default.estimates.items():
        np.testing.assert_array_equal(mine.x[0], paper.estimates[i].x[0])
    assert not all(np.allclose(mine.x, paper.estimates[i].x) for i, mine in default.estimates.items())


def test_streamed_and_kept_outputs_agree_and_batch_size_does_not_matter(tmp_path, log):
    truth, meas = log
    kept = track_all(meas, "sdae", NOMINAL_M, truth=truth)
    write_estimates(tmp_path / "kept.csv", kept)
    streamed = track_all(meas, "sdae", NOMINAL_M, truth=truth, estimates_path=tmp_path / "s.csv", batch_rows=1)
    one_batch = track_all(meas, "sdae", NOMINAL_M, truth=truth, estimates_path=tmp_path / "b.csv")
    text = (tmp_path / "kept.csv").read_text()
    assert text == (tmp_path / "s.csv").read_text() == (tmp_path / "b.csv").read_text()
    assert sorted(kept.estimates) == [3, 13, 23, 43, 53, 63, 73, 83]
    for key in ("pooled_rmse", "mean_rmse", "mean_nis_mean"):
        assert streamed.metrics[key] == pytest.approx(kept.metrics[key], rel=1e-12)
        assert one_batch.metrics[key] == pytest.approx(kept.metrics[key], rel=1e-12)
    assert kept.metrics["pooled_rmse"] < 0.9 * np.sqrt(2.0) * TRUE_M  # below the raw 2-D measurement error


def test_pf_keeps_the_per_id_path_and_unicycle_is_batched(tmp_path, log):
    truth, meas = log
    small = {i: meas[i] for i in (3, 13)}
    pf = track_all(small, "pf", NOMINAL_M, truth=truth, seed=4)
    again = track_all(small, "pf", NOMINAL_M, truth=truth, seed=4)
    np.testing.assert_array_equal(pf.estimates[3].x, again.estimates[3].x)
    assert pf.estimates[3].method == "pf"
    uni = track_all(meas, "sdae", NOMINAL_M, truth=truth, model="unicycle", batch_rows=100)
    for i, (t, z) in meas.items():
        if len(t) >= 2:
            single = filter_trajectory(t, z, "unicycle", make_r_estimator("sdae"), nominal_sigma_m=NOMINAL_M)
            np.testing.assert_allclose(uni.estimates[i].x, single.x, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(uni.estimates[i].P, single.P, rtol=1e-9, atol=1e-12)
    assert uni.estimates[13].model == "unicycle" and np.isfinite(uni.metrics["pooled_rmse"])


def test_estimate_lines_leave_non_finite_fields_empty(log):
    _, meas = log
    t, z = meas[3]
    res = filter_trajectory(t, z, "cv", nominal_sigma_m=NOMINAL_M)
    lines = estimate_lines(3, res).splitlines()
    assert len(lines) == len(t)
    first = lines[0].split(",")
    assert first[1] == "3" and first[-2:] == ["", ""]  # no update at the first sample: R is blank
    assert "nan" not in "".join(lines) and "inf" not in "".join(lines)


def test_progress_bar_goes_to_stderr_when_asked(tmp_path, log, capsys):
    truth, meas = log
    track_all(meas, "fixed", NOMINAL_M, estimates_path=tmp_path / "e.csv", progress=True)
    err = capsys.readouterr().err
    assert "track" in err and "100%" in err
    track_all(meas, "fixed", NOMINAL_M, estimates_path=tmp_path / "e.csv", progress=False)
    assert capsys.readouterr().err == ""


def test_cli_track_progress_flag(tmp_path, log, capsys):
    from sim.cli import main

    truth, _ = log
    traj = tmp_path / "traj.csv"
    traj.write_text("t,id,x,y\n" + "".join(f"{t},{i},{x},{y}\n" for i, (ts, xy) in truth.items()
                                           for t, (x, y) in zip(ts, xy, strict=True)))  # fmt: skip
    assert main(["track", "--trajectory", str(traj), "--estimator", "fixed", "--out", str(tmp_path / "a"),
                 "--progress"]) == 0  # fmt: skip
    assert "100%" in capsys.readouterr().err
    assert main(["track", "--trajectory", str(traj), "--estimator", "fixed", "--out", str(tmp_path / "b"),
                 "--no-progress"]) == 0  # fmt: skip
    assert "100%" not in capsys.readouterr().err
    assert (tmp_path / "a" / "estimates.csv").read_text() == (tmp_path / "b" / "estimates.csv").read_text()
