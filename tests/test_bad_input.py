"""A corpus of bad inputs through the real CLI: every one is refused in one line naming the file, field or flag.

Each case writes small files into ``tmp_path`` and calls :func:`sim.cli.main` in-process (no episode runs: every
refusal comes before any work). Property tests feed random values to the scenario loader and the trajectory
readers: they either load, with finite numbers, or refuse with a ``ValueError``, never anything else.
"""

import math
import string

import numpy as np
import pytest
from conftest import MINIMAL_SCENARIO_TOML
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim.cli import main
from sim.motion import read_eth_ucy, read_trajectory_csv
from sim.scenario import ScenarioError, scenario_from_dict

BASE = MINIMAL_SCENARIO_TOML
REPLAY = BASE.replace('model = "constant_velocity"\nstart = [3.0, 0.0]', 'model = "trajectory"\nfile = "traj.csv"')
ETH = BASE.replace('model = "constant_velocity"\nstart = [3.0, 0.0]', 'model = "eth_ucy"\nfile = "eth.txt"')
GOOD_CSV = "t,id,x,y\n0,1,3,0\n1,1,3,1\n"
BOX = '[[static_obstacles]]\nname = "b"\nshape = "box"\ncenter = [5.2, 5.3]\nsize = [0.5, 0.5]\nyaw_rad = 0.7\n'

#: scenario cases: (id, scenario text, {data file: text or bytes}, the field the message must name)
SCENARIOS = [
    ("nan-velocity", BASE.replace("start = [3.0, 0.0]", "start = [3.0, 0.0]\nvelocity = [nan, 0.0]"), {},
     "moving_obstacles[0].motion.velocity"),
    ("inf-start", BASE.replace("start = [3.0, 0.0]", "start = [inf, 0.0]"), {}, "moving_obstacles[0].motion.start"),
    ("huge-velocity", BASE.replace("start = [3.0, 0.0]", "start = [3.0, 0.0]\nvelocity = [1e6, 0.0]"), {},
     "motion.velocity"),
    ("timestep-1s", BASE.replace("duration_s = 5.0", "duration_s = 5.0\nphysics_timestep_s = 1.0\n"
                                 "control_period_s = 1.0"), {}, "physics_timestep_s"),
    ("timestep-1e-7", BASE.replace("duration_s = 5.0", "duration_s = 5.0\nphysics_timestep_s = 1e-7"), {},
     "physics_timestep_s"),
    ("duration-1e9", BASE.replace("duration_s = 5.0", "duration_s = 1e9"), {}, "duration_s"),
    ("too-many-steps", BASE.replace("duration_s = 5.0", "duration_s = 3000.0\nphysics_timestep_s = 0.0001\n"
                                    "control_period_s = 0.1"), {}, "duration_s"),
    ("huge-int", BASE.replace("duration_s = 5.0", f"duration_s = {10**400}"), {}, "duration_s"),
    ("slow-control", BASE.replace("duration_s = 5.0", "duration_s = 5.0\ncontrol_period_s = 5.0"), {},
     "control_period_s"),
    ("seed-huge", BASE.replace("duration_s = 5.0", "duration_s = 5.0\nseed = 99999999999999999999"), {}, "seed"),
    ("seed-negative", BASE.replace("duration_s = 5.0", "duration_s = 5.0\nseed = -3"), {}, "seed"),
    ("sigma-huge", BASE + '[noise]\nkind = "white"\nsigma_m = 1e300\n', {}, "noise.sigma_m"),
    ("sigma-inf", BASE + '[noise]\nkind = "white"\nsigma_m = inf\n', {}, "noise.sigma_m"),
    ("arena-huge", BASE + "[arena]\nx_max = 1e300\n", {}, "arena.x_max"),
    ("start-in-cylinder", BASE + '[[static_obstacles]]\nname = "c"\nshape = "cylinder"\ncenter = [0.3, 0.0]\n'
     "radius_m = 0.5\n", {}, "robot.start"),
    ("goal-in-yawed-box", BASE + BOX, {}, "robot.goal"),
    ("random-start-outside-walls", BASE.replace('model = "constant_velocity"\nstart = [3.0, 0.0]',
                                                'model = "random_acceleration"\nstart = [30.0, 0.0]'), {},
     "moving_obstacles[0].motion.start"),
    ("replay-empty-file", REPLAY, {"traj.csv": ""}, "moving_obstacles[0].motion.file"),
    ("replay-header-only", REPLAY, {"traj.csv": "t,id,x,y\n"}, "moving_obstacles[0].motion.file"),
    ("replay-text-number", REPLAY, {"traj.csv": "t,id,x,y\n0,1,three,0\n"}, "moving_obstacles[0].motion.file"),
    ("replay-nan", REPLAY, {"traj.csv": "t,id,x,y\n0,1,nan,0\n"}, "moving_obstacles[0].motion.file"),
    ("replay-missing-id", REPLAY.replace('file = "traj.csv"', 'file = "traj.csv"\ntrack_id = 7'),
     {"traj.csv": GOOD_CSV}, "moving_obstacles[0].motion.track_id"),
    ("replay-binary", REPLAY, {"traj.csv": bytes(range(256)) * 4}, "moving_obstacles[0].motion.file"),
    ("replay-directory", REPLAY.replace("traj.csv", "."), {}, "moving_obstacles[0].motion.file"),
    ("eth-bad-line", ETH, {"eth.txt": "0\t1\t2.0\n"}, "moving_obstacles[0].motion.file"),
    ("eth-missing-ped", ETH, {"eth.txt": "0\t5\t1.0\t2.0\n10\t5\t1.1\t2.0\n"}, "moving_obstacles[0].motion.track_id"),
    ("planner-unknown", BASE + '[planner]\nname = "teleport"\n', {}, "planner.name"),
    ("planner-unknown-key", BASE + '[planner]\nname = "go-to-goal"\nwarp = 3\n', {}, "planner"),
    ("planner-wrong-type", BASE + '[planner]\nname = "go-to-goal"\nheading_gain = "high"\n', {}, "planner"),
    ("planner-nan", BASE + '[planner]\nname = "mpc"\nrisk = nan\n', {}, "planner.risk"),
    ("planner-mpc-wrong-type", BASE + '[planner]\nname = "mpc"\nsafety_margin_m = "x"\n', {},
     "planner': invalid MPC settings: safety_margin_m"),
    ("planner-roadmap-wrong-type", BASE + '[planner]\nname = "mpc"\n[planner.roadmap]\nnum_samples = "many"\n', {},
     "roadmap.num_samples"),
    ("estimator-bool-for-int", BASE + '[estimator]\nname = "fixed"\nconfirm_hits = true\n', {},
     "estimator': invalid tracker settings: confirm_hits"),
    ("estimator-unknown", BASE + '[estimator]\nname = "crystal-ball"\n', {}, "estimator.name"),
    ("estimator-unknown-key", BASE + '[estimator]\nname = "fixed"\nfoo = 1\n', {}, "estimator"),
    ("estimator-inf", BASE + '[estimator]\nname = "fixed"\naccel_psd_m2ps3 = inf\n', {}, "estimator.accel_psd_m2ps3"),
    ("estimator-date", BASE + '[estimator]\nname = "fixed"\nwhen = 1979-05-27\n', {}, "estimator.when"),
    ("not-toml", "name = [unclosed", {}, "not valid TOML"),
    ("not-utf8", b"name = '\xff\xfe'", {}, "UTF-8"),
]  # fmt: skip


def _write(tmp_path, name: str, content: str | bytes) -> str:
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return str(path)


def _refused(argv: list[str], capsys) -> str:
    """Run the CLI; assert exit 2 and one line on stderr (no traceback); return that line."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


@pytest.mark.parametrize(("text", "files", "field"), [c[1:] for c in SCENARIOS], ids=[c[0] for c in SCENARIOS])
def test_a_bad_scenario_is_refused_naming_file_and_field(tmp_path, capsys, text, files, field):
    for name, content in files.items():
        _write(tmp_path, name, content)
    path = _write(tmp_path, "bad.toml", text)
    line = _refused(["run", path, "--no-record", "--no-plot", "--out", str(tmp_path / "o")], capsys)
    assert path in line and field in line
    assert not (tmp_path / "o" / "episode.json").exists()


def _dae_checkpoint(tmp_path, change=None) -> str:
    """The shipped DAE checkpoint, copied (``change`` edits its payload first)."""
    from estimation.sdae_checkpoint import default_checkpoint_path, read_payload, write_payload

    payload = read_payload(default_checkpoint_path("dae"))
    payload["state_dict"] = {k: v.copy() for k, v in payload["state_dict"].items()}
    if change is not None:
        change(payload)
    return str(write_payload(payload, tmp_path / "ckpt.pt"))


def _nan_weight(payload):
    payload["state_dict"]["encoders.0.weight"][0, 0] = float("nan")


def _zero_weights(payload):
    payload["state_dict"]["encoders.0.weight"][:] = 0.0


def _zero_scale(payload):
    payload["normalisation"]["scale_m"] = 0.0


def _nan_calibration(payload):
    payload["calibration"]["sigma_m"][3] = float("nan")


TRAJ = "t,id,x,y\n" + "".join(f"{0.1 * k:.1f},0,{0.05 * k:.3f},0\n" for k in range(30))

#: flag cases: (id, argv with {tmp} for the folder and {traj} for a good trajectory file, the flag or file named)
FLAGS = [
    ("run-seed-negative", ["run", "paper_scenario3", "--seed", "-1"], "--seed"),
    ("run-seed-huge", ["run", "paper_scenario3", "--seed", str(2**70)], "--seed"),
    ("run-seed-text", ["run", "paper_scenario3", "--seed", "abc"], "--seed"),
    ("run-duration-nan", ["run", "paper_scenario3", "--duration", "nan"], "--duration"),
    ("run-duration-inf", ["run", "paper_scenario3", "--duration", "inf"], "--duration"),
    ("run-duration-1e9", ["run", "paper_scenario3", "--duration", "1e9"], "--duration"),
    ("run-noise-inf", ["run", "paper_scenario3", "--noise", "white:inf"], "--noise"),
    ("run-noise-nan", ["run", "paper_scenario3", "--noise", "white:nan"], "--noise"),
    ("run-noise-huge", ["run", "paper_scenario3", "--noise", "white:1e6"], "--noise"),
    ("run-out-is-a-file", ["run", "paper_scenario3", "--out", "{tmp}/file.txt"], "--out"),
    ("run-out-under-a-file", ["run", "paper_scenario3", "--out", "{tmp}/file.txt/sub"], "--out"),
    ("run-planner-unknown", ["run", "paper_scenario3", "--planner", "teleport"], "--planner"),
    ("track-frame-period-nan", ["track", "--trajectory", "{traj}", "--frame-period", "nan"], "--frame-period"),
    ("track-frame-period-negative", ["track", "--trajectory", "{traj}", "--frame-period", "-1"], "--frame-period"),
    ("track-nominal-sigma-inf", ["track", "--trajectory", "{traj}", "--nominal-sigma", "inf"], "--nominal-sigma"),
    ("track-nominal-sigma-nan", ["track", "--trajectory", "{traj}", "--nominal-sigma", "nan"], "--nominal-sigma"),
    ("track-nominal-sigma-zero", ["track", "--trajectory", "{traj}", "--nominal-sigma", "0"], "--nominal-sigma"),
    ("track-seed-negative", ["track", "--trajectory", "{traj}", "--seed", "-5"], "--seed"),
    ("track-seed-huge", ["track", "--trajectory", "{traj}", "--seed", str(2**80)], "--seed"),
    ("track-noise-inf", ["track", "--trajectory", "{traj}", "--noise", "white:inf"], "--noise"),
    ("track-truth-with-trajectory", ["track", "--trajectory", "{traj}", "--truth", "{traj}"], "--truth"),
    ("track-out-is-a-file", ["track", "--trajectory", "{traj}", "--out", "{tmp}/file.txt"], "--out"),
    ("track-empty-file", ["track", "--trajectory", "{tmp}/empty.csv"], "empty.csv"),
    ("track-nan-file", ["track", "--trajectory", "{tmp}/nan.csv"], "nan.csv"),
    ("track-missing-file", ["track", "--measurements", "{tmp}/nope.csv"], "nope.csv"),
    ("track-eth-header-csv", ["track", "--trajectory", "{traj}", "--format", "eth-ucy"], "traj.csv"),
    ("track-checkpoint-of-another-kind", ["track", "--trajectory", "{traj}", "--estimator", "sdae", "--checkpoint",
                                          "{ckpt}"], "kind"),
    ("train-seed-negative", ["train", "--seed", "-1", "--out", "{tmp}/c.pt"], "--seed"),
    ("train-out-is-a-directory", ["train", "--out", "{tmp}"], "--out"),
    ("train-out-under-a-file", ["train", "--out", "{tmp}/file.txt/c.pt"], "--out"),
    ("train-epochs-zero", ["train", "--epochs", "0", "--out", "{tmp}/c.pt"], "--epochs"),
    ("train-hidden-zero", ["train", "--hidden", "0", "--out", "{tmp}/c.pt"], "--hidden"),
    ("train-hidden-huge", ["train", "--hidden", "100000", "--out", "{tmp}/c.pt"], "--hidden"),
    ("train-hidden-text", ["train", "--hidden", "wide", "--out", "{tmp}/c.pt"], "--hidden"),
    ("train-period-zero", ["train", "--period", "0", "--out", "{tmp}/c.pt"], "--period"),
    ("train-period-nan", ["train", "--period", "nan", "--out", "{tmp}/c.pt"], "--period"),
    ("bench-seeds-one", ["bench", "tracking", "--seeds", "1", "--out", "{tmp}/b"], "--seeds"),
    ("bench-out-is-a-file", ["bench", "tracking", "--out", "{tmp}/file.txt"], "--out"),
    ("bench-episodes-zero", ["bench", "planning", "--episodes", "0"], "--episodes"),
    ("bench-workers-huge", ["bench", "planning", "--workers", "1000"], "--workers"),
    ("bench-tracking-workers-zero", ["bench", "tracking", "--workers", "0", "--out", "{tmp}/b"], "--workers"),
    ("bench-unknown-planner", ["bench", "planning", "--planners", "teleport"], "--planners"),
    ("view-not-a-recording", ["view", "{tmp}/file.txt"], "file.txt"),
    ("view-missing", ["view", "{tmp}/none.rrd"], "none.rrd"),
    ("unknown-command", ["fly"], "invalid choice"),
]  # fmt: skip


@pytest.mark.parametrize("argv,needle", [c[1:] for c in FLAGS], ids=[c[0] for c in FLAGS])
def test_a_bad_flag_or_data_file_is_refused_naming_it(tmp_path, capsys, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)  # default output folders land here
    names = {"tmp": str(tmp_path), "traj": _write(tmp_path, "traj.csv", TRAJ)}
    _write(tmp_path, "file.txt", "just text")
    _write(tmp_path, "empty.csv", "")
    _write(tmp_path, "nan.csv", "t,id,x,y\n0,0,nan,0\n")
    if any("{ckpt}" in a for a in argv):
        names["ckpt"] = _dae_checkpoint(tmp_path)
    line = _refused([a.format(**names) for a in argv], capsys)
    assert needle in line


@pytest.mark.parametrize("change", [_nan_weight, _zero_weights, _zero_scale, _nan_calibration],
                         ids=lambda f: f.__name__)  # fmt: skip
def test_a_damaged_checkpoint_is_refused_at_load(tmp_path, capsys, change):
    ckpt = _dae_checkpoint(tmp_path, change)
    traj = _write(tmp_path, "traj.csv", TRAJ)
    line = _refused(["track", "--trajectory", traj, "--estimator", "dae", "--checkpoint", ckpt, "--out",
                     str(tmp_path / "o")], capsys)  # fmt: skip
    assert "ckpt.pt" in line
    assert not (tmp_path / "o" / "estimates.csv").exists()


def test_train_checks_its_output_before_training(tmp_path, capsys, monkeypatch):
    import estimation.sdae

    def no_training(*args, **kwargs):
        raise AssertionError("trained before checking the output path")

    monkeypatch.setattr(estimation.sdae, "train_sdae", no_training)
    (tmp_path / "blocker").write_text("a file where a folder should be")
    line = _refused(["train", "--epochs", "1", "--out", str(tmp_path / "blocker" / "c.pt")], capsys)
    assert "blocker" in line


# ---------------------------------------------------------------------------------------------------------
# Property tests: random values never give anything but a load or a ValueError naming the place
# ---------------------------------------------------------------------------------------------------------

NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.booleans(),
    st.text(max_size=4),
)
FIELDS = [("duration_s",), ("physics_timestep_s",), ("control_period_s",), ("seed",), ("robot", "goal_tolerance_m"),
          ("robot", "max_speed_mps"), ("noise", "sigma_m"), ("arena", "x_max"), ("sensor", "num_rays"),
          ("moving_obstacles", "radius_m"), ("motion", "speed_mps"), ("motion", "accel_sigma_mps2")]  # fmt: skip
PAIR_FIELDS = [("robot", "start"), ("robot", "goal"), ("motion", "start"), ("motion", "velocity")]


def _document(path: tuple[str, ...], value, model: str = "random_acceleration") -> dict:
    doc = {
        "name": "p",
        "robot": {"start": [0.0, 0.0], "goal": [5.0, 5.0]},
        "moving_obstacles": [{"name": "a", "radius_m": 0.3, "motion": {"model": model, "start": [3.0, 0.0]}}],
    }
    if path[0] == "motion":
        doc["moving_obstacles"][0]["motion"][path[1]] = value
    elif path[0] == "moving_obstacles":
        doc["moving_obstacles"][0][path[1]] = value
    elif len(path) == 2:
        doc.setdefault(path[0], {})[path[1]] = value
    else:
        doc[path[0]] = value
    return doc


def _all_finite(scenario) -> bool:
    values = [scenario.duration_s, scenario.physics_timestep_s, *scenario.robot.start, *scenario.robot.goal]
    for o in scenario.moving_obstacles:
        values += [o.radius_m, *o.motion.start, *o.motion.velocity, o.motion.speed_mps, o.motion.accel_sigma_mps2]
    return all(math.isfinite(v) for v in values)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(field=st.sampled_from(FIELDS + PAIR_FIELDS), value=st.one_of(NUMBERS, st.lists(NUMBERS, max_size=3)))
def test_the_scenario_loader_loads_finite_values_or_names_the_field(field, value):
    try:
        scenario = scenario_from_dict(_document(field, value), "prop.toml")
    except ScenarioError as exc:
        msg = str(exc)
        assert msg.startswith("prop.toml: ") and "\n" not in msg
        return
    assert _all_finite(scenario)


CELL = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-5, 5).map(str),
    st.text(alphabet=string.printable, max_size=5),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rows=st.lists(st.lists(CELL, min_size=1, max_size=5), max_size=6), eth=st.booleans())
def test_the_trajectory_readers_give_finite_tracks_or_a_value_error(tmp_path, rows, eth):
    sep = "\t" if eth else ","
    header = "" if eth else "t,id,x,y\n"
    path = tmp_path / ("data.txt" if eth else "data.csv")
    path.write_text(header + "\n".join(sep.join(r) for r in rows) + "\n", encoding="utf-8")
    try:
        tracks = read_eth_ucy(path, 0.4) if eth else read_trajectory_csv(path)
    except ValueError as exc:
        assert str(path) in str(exc)
        return
    for times, xy in tracks.values():
        assert np.all(np.isfinite(times)) and np.all(np.isfinite(xy))
        assert np.all(np.diff(times) > 0)


DETECTION = st.floats(min_value=-1e6, max_value=1e6) | st.sampled_from([math.nan, math.inf, -math.inf, 1e300])


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # detections of 1e300 m overflow the gate's arithmetic
@settings(max_examples=40, deadline=None)
@given(
    name=st.sampled_from(["fixed", "sage-husa", "sdae"]),
    frames=st.lists(st.lists(st.tuples(DETECTION, DETECTION), max_size=4), min_size=1, max_size=25),
)
def test_the_tracker_never_returns_a_non_finite_track(name, frames):
    from estimation.interfaces import EstimatorInput
    from estimation.registry import make_estimator

    tracker = make_estimator(name)
    tracker.reset()
    for k, dets in enumerate(frames):
        tracks = tracker.step(EstimatorInput(0.1 * k, np.array(dets, dtype=float).reshape(-1, 2), np.zeros(2), 0.1))
        for tr in tracks:
            assert np.all(np.isfinite(tr.position_m)) and np.all(np.isfinite(tr.velocity_mps))
            assert np.all(np.isfinite(tr.covariance))


ROW = st.tuples(
    st.integers(0, 400).map(lambda k: k / 4),  # time [s] (or ETH/UCY frame)
    st.integers(-3, 3),  # id
    st.floats(-50, 50, allow_nan=False).map(lambda v: round(v, 3)),
    st.floats(-50, 50, allow_nan=False).map(lambda v: round(v, 3)),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rows=st.lists(ROW, min_size=1, max_size=40, unique_by=lambda r: (r[0], r[1])), eth=st.booleans())
def test_the_fast_readers_agree_with_a_plain_grouping(tmp_path, rows, eth):
    # valid files take numpy's reader: the result is the rows grouped by id and sorted by time
    path = tmp_path / "ok.txt"
    if eth:
        path.write_text("".join(f"{t}\t{i}\t{x}\t{y}\n" for t, i, x, y in rows))
        tracks = read_eth_ucy(path, 0.4)
    else:
        path.write_text("t,id,x,y\n" + "".join(f"{t},{i},{x},{y}\n" for t, i, x, y in rows))
        tracks = read_trajectory_csv(path)
    assert sorted(tracks) == sorted({r[1] for r in rows})
    for track_id, (times, xy) in tracks.items():
        mine = sorted(r for r in rows if r[1] == track_id)
        expected_t = [t / 10 * 0.4 for t, *_ in mine] if eth else [t for t, *_ in mine]
        np.testing.assert_allclose(times, expected_t, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(xy, [[x, y] for _, _, x, y in mine])
