"""Obstacle motion models: derivatives, closed forms, reproducibility, replays of recorded tracks."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import ETH_UCY_DIR
from scipy.integrate import solve_ivp

from sim.motion import (
    MotionSchedule,
    ObstacleMotion,
    RandomAccelerationMotion,
    make_motion,
    read_eth_ucy,
    read_trajectory_csv,
)
from sim.scenario import Arena, MotionSpec, MovingObstacleSpec, Scenario

DURATION_S = 20.0

CSV_TEXT = """t,id,x,y
1.0,7,0.0,0.0
0.0,3,1.0,2.0
2.0,7,2.0,1.0
1.5,3,1.5,2.5
4.0,7,2.0,3.0
3.0,3,1.5,3.5
"""


def scenario_with(*motions: MotionSpec, arena: Arena | None = None, duration_s: float = DURATION_S) -> Scenario:
    obstacles = tuple(MovingObstacleSpec(f"obstacle{i}", 0.3, m) for i, m in enumerate(motions))
    return Scenario(name="test", duration_s=duration_s, arena=arena or Arena(), moving_obstacles=obstacles)


def build(spec: MotionSpec, seed: int = 0, arena: Arena | None = None) -> ObstacleMotion:
    return make_motion(spec, scenario_with(spec, arena=arena), 0.3, np.random.default_rng(seed))


@pytest.fixture
def track_csv(tmp_path: Path) -> Path:
    path = tmp_path / "tracks.csv"
    path.write_text(CSV_TEXT)
    return path


def model_specs(csv_path: Path) -> dict[str, tuple[MotionSpec, np.ndarray]]:
    """One spec per model with times [s] away from its velocity discontinuities."""
    smooth_times = np.linspace(0.05, DURATION_S - 0.05, 57)
    return {
        "constant_velocity": (MotionSpec("constant_velocity", start=(1.0, 2.0), velocity=(0.4, -0.3)), smooth_times),
        "unicycle": (
            MotionSpec(
                "unicycle",
                start=(1.0, 1.0),
                heading_rad=0.3,
                speed_mps=0.8,
                speed_amplitude_mps=0.3,
                speed_period_s=7.0,
                turn_rate_radps=0.2,
                turn_rate_amplitude_radps=0.5,
                turn_rate_period_s=5.0,
            ),  # fmt: skip
            smooth_times,
        ),
        "circular": (
            MotionSpec("circular", center=(5.0, 5.0), circle_radius_m=2.0, angular_speed_radps=-0.7, phase_rad=1.0),
            smooth_times,
        ),
        "random_acceleration": (
            MotionSpec("random_acceleration", start=(5.0, 5.0), velocity=(0.5, 0.2), accel_sigma_mps2=0.5),
            smooth_times + 0.0031,  # off the 10 ms grid, where the velocity steps
        ),
        "stop_and_go": (
            MotionSpec("stop_and_go", start=(0.0, 0.0), velocity=(0.5, 0.25), go_s=3.0, stop_s=2.0),
            np.array([0.5, 1.7, 2.9, 3.5, 4.2, 6.0, 7.9, 8.4, 9.6, 12.3]),
        ),
        "trajectory": (
            MotionSpec("trajectory", file=str(csv_path), track_id=7, offset=(1.0, -1.0)),
            np.array([0.3, 0.9, 1.4, 2.2, 2.9]),
        ),
        "eth_ucy": (
            MotionSpec("eth_ucy", file=str(ETH_UCY_DIR / "crowds_zara01.txt"), track_id=1, frame_period_s=0.4),
            np.arange(0.2, 8.0, 0.4) + 0.05,
        ),
    }


@pytest.mark.parametrize(
    "model",
    ["constant_velocity", "unicycle", "circular", "random_acceleration", "stop_and_go", "trajectory", "eth_ucy"],
)
def test_velocity_is_derivative_of_position(model: str, track_csv: Path) -> None:
    spec, times = model_specs(track_csv)[model]
    motion = build(spec)
    h = 1e-5
    pos_plus, _ = motion.states(times + h)
    pos_minus, _ = motion.states(times - h)
    _, vel = motion.states(times)
    np.testing.assert_allclose((pos_plus - pos_minus) / (2 * h), vel, atol=1e-6)
    # state() agrees with states()
    p, v = motion.state(float(times[1]))
    np.testing.assert_allclose(p, motion.states(times[1:2])[0][0])
    np.testing.assert_allclose(v, vel[1])


def test_constant_velocity_is_eq4() -> None:
    p0, v0 = np.array([1.0, 2.0]), np.array([0.4, -0.3])
    motion = build(MotionSpec("constant_velocity", start=tuple(p0), velocity=tuple(v0)))
    t = np.linspace(0.0, 30.0, 101)
    pos, vel = motion.states(t)
    np.testing.assert_allclose(pos, p0 + v0 * t[:, None], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(vel, np.tile(v0, (len(t), 1)))


def test_circular_stays_on_circle() -> None:
    motion = build(
        MotionSpec("circular", center=(5.0, 4.0), circle_radius_m=1.5, angular_speed_radps=0.8, phase_rad=0.5)
    )
    pos, vel = motion.states(np.linspace(0.0, 40.0, 500))
    np.testing.assert_allclose(np.hypot(pos[:, 0] - 5.0, pos[:, 1] - 4.0), 1.5, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(vel, axis=1), 1.5 * 0.8, atol=1e-12)
    np.testing.assert_allclose(pos[0], [5.0 + 1.5 * np.cos(0.5), 4.0 + 1.5 * np.sin(0.5)])


def test_unicycle_matches_independent_integration() -> None:
    spec = model_specs(Path("unused"))["unicycle"][0]
    motion = build(spec)

    def rhs(t: float, x: np.ndarray) -> list[float]:
        v = spec.speed_mps + spec.speed_amplitude_mps * np.sin(2 * np.pi * t / spec.speed_period_s)
        w = spec.turn_rate_radps + spec.turn_rate_amplitude_radps * np.sin(2 * np.pi * t / spec.turn_rate_period_s)
        return [v * np.cos(x[2]), v * np.sin(x[2]), w]

    t_eval = np.linspace(0.0, DURATION_S, 203)
    ref = solve_ivp(rhs, (0.0, DURATION_S), [*spec.start, spec.heading_rad], t_eval=t_eval, rtol=1e-11, atol=1e-12)
    pos, _ = motion.states(t_eval)
    np.testing.assert_allclose(pos, ref.y[:2].T, atol=1e-6)
    # beyond the precomputed horizon the grid grows and stays accurate
    late = np.array([DURATION_S + 30.0])
    ref_late = solve_ivp(rhs, (0.0, late[0]), [*spec.start, spec.heading_rad], rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(motion.states(late)[0][0], ref_late.y[:2, -1], atol=1e-6)


def random_walk(seed: int, arena: Arena) -> ObstacleMotion:
    spec = MotionSpec("random_acceleration", start=(1.0, 1.0), velocity=(0.8, 0.3), accel_sigma_mps2=1.0,
                      max_speed_mps=1.0)  # fmt: skip
    return build(spec, seed=seed, arena=arena)


def test_random_acceleration_reproducible_bounded_and_capped() -> None:
    arena = Arena(x_min=0.0, x_max=3.0, y_min=0.0, y_max=2.5)
    times = np.linspace(0.0, DURATION_S, 4001)
    pos_a, vel_a = random_walk(3, arena).states(times)
    pos_b, vel_b = random_walk(3, arena).states(times)
    pos_c, _ = random_walk(4, arena).states(times)
    np.testing.assert_array_equal(pos_a, pos_b)
    np.testing.assert_array_equal(vel_a, vel_b)
    assert np.abs(pos_a - pos_c).max() > 0.1
    r = 0.3
    assert pos_a[:, 0].min() >= arena.x_min + r - 1e-9 and pos_a[:, 0].max() <= arena.x_max - r + 1e-9
    assert pos_a[:, 1].min() >= arena.y_min + r - 1e-9 and pos_a[:, 1].max() <= arena.y_max - r + 1e-9
    assert np.linalg.norm(vel_a, axis=1).max() <= 1.0 + 1e-9
    # in a small arena for 20 s it must have bounced off a wall
    margin = np.minimum.reduce([pos_a[:, 0] - r, arena.x_max - r - pos_a[:, 0], pos_a[:, 1] - r,
                                arena.y_max - r - pos_a[:, 1]])  # fmt: skip
    assert margin.min() < 0.02


@pytest.mark.parametrize("shape", ["box", "circle"])
def test_random_acceleration_bounces_off_static_blocks(shape) -> None:
    """Aimed straight at a block, the disc never enters it and comes back (no noise: a pure bounce)."""
    from planning.geometry import StaticBox, StaticCircle, StaticMap

    block = StaticBox((5.0, 5.0), (1.0, 0.5), 0.3) if shape == "box" else StaticCircle((5.0, 5.0), 0.8)
    blocks = StaticMap(None, *(((), (block,)) if shape == "box" else ((block,), ())))
    kwargs = {"accel_sigma_mps2": 0.0, "max_speed_mps": 1.0, "bounds_m": (0.3, 9.7, 0.3, 9.7), "radius_m": 0.3}
    motion = RandomAccelerationMotion((2.0, 5.0), (0.8, 0.0), rng=np.random.default_rng(0), horizon_s=10.0,
                                      blocks=blocks, **kwargs)  # fmt: skip
    pos, vel = motion.states(np.linspace(0.0, 5.0, 501))  # the block is met at about 2.4 s, the wall behind at 7 s
    assert blocks.signed_distance(pos).min() >= 0.3 - 1e-6  # the disc touches at most
    assert vel[0, 0] > 0 and vel[-1, 0] < 0  # it came back
    speed = np.linalg.norm(vel, axis=1)  # the grid step of the bounce itself is shorter
    assert speed.max() <= 0.8 + 1e-9 and speed[-1] == pytest.approx(0.8)  # an elastic bounce
    # with noise too, in a small arena with the block in the middle, for a long time
    noisy = RandomAccelerationMotion((2.0, 2.0), (0.8, 0.3), rng=np.random.default_rng(4), horizon_s=60.0,
                                     blocks=blocks, **{**kwargs, "accel_sigma_mps2": 1.0})  # fmt: skip
    pos, _ = noisy.states(np.linspace(0.0, 60.0, 6001))
    assert blocks.signed_distance(pos).min() >= 0.3 - 1e-6
    assert blocks.signed_distance(pos).min() < 0.35  # it did meet the block


def test_random_acceleration_independent_of_query_order_and_duration() -> None:
    bounds = (0.3, 9.7, 0.3, 9.7)
    kwargs = {"accel_sigma_mps2": 0.5, "max_speed_mps": 1.2, "bounds_m": bounds}
    short = RandomAccelerationMotion((5.0, 5.0), (0.1, 0.0), rng=np.random.default_rng(9), horizon_s=5.0, **kwargs)
    long = RandomAccelerationMotion((5.0, 5.0), (0.1, 0.0), rng=np.random.default_rng(9), horizon_s=40.0, **kwargs)
    times = np.array([33.0, 1.0, 17.5])
    np.testing.assert_allclose(short.states(times)[0], long.states(times)[0], rtol=0, atol=1e-12)


def test_stop_and_go_stops() -> None:
    spec = MotionSpec("stop_and_go", start=(0.0, 0.0), velocity=(0.5, 0.0), go_s=3.0, stop_s=2.0)
    motion = build(spec)
    stopped = np.linspace(3.05, 4.95, 20)
    pos, vel = motion.states(stopped)
    np.testing.assert_array_equal(vel, 0.0)
    np.testing.assert_allclose(pos, [[1.5, 0.0]] * len(stopped))
    _, vel_go = motion.states(np.array([0.5, 5.5, 10.2]))
    np.testing.assert_allclose(vel_go, [[0.5, 0.0]] * 3)
    np.testing.assert_allclose(motion.state(10.0 + 1.0)[0], [0.5 * (2 * 3.0 + 1.0), 0.0])


def test_trajectory_replay_matches_file(track_csv: Path) -> None:
    tracks = read_trajectory_csv(track_csv)
    assert sorted(tracks) == [3, 7]
    np.testing.assert_array_equal(tracks[3][0], [0.0, 1.5, 3.0])
    np.testing.assert_array_equal(tracks[7][1], [[0.0, 0.0], [2.0, 1.0], [2.0, 3.0]])
    motion = build(MotionSpec("trajectory", file=str(track_csv), track_id=7, offset=(1.0, -1.0)))
    pos, vel = motion.states(np.array([0.0, 1.0, 3.0]))  # file times 1, 2, 4
    np.testing.assert_allclose(pos, [[1.0, -1.0], [3.0, 0.0], [3.0, 2.0]])
    np.testing.assert_allclose(motion.state(0.5)[1], [2.0, 1.0])
    after_p, after_v = motion.states(np.array([3.5, 100.0]))
    np.testing.assert_allclose(after_p, [[3.0, 2.0]] * 2)
    np.testing.assert_array_equal(after_v, 0.0)
    shifted = build(MotionSpec("trajectory", file=str(track_csv), track_id=3, time_offset_s=1.5))
    np.testing.assert_allclose(shifted.state(0.0)[0], [1.5, 2.5])
    np.testing.assert_allclose(shifted.state(1.5)[0], [1.5, 3.5])


@pytest.mark.parametrize(("name", "period_s", "ped"), [("crowds_zara01.txt", 0.4, 1), ("biwi_eth.txt", 0.667, 2)])
def test_eth_ucy_replay_matches_file(name: str, period_s: float, ped: int) -> None:
    path = ETH_UCY_DIR / name
    raw = np.loadtxt(path)
    rows = raw[raw[:, 1] == ped]
    spec = MotionSpec("eth_ucy", file=str(path), track_id=ped, frame_period_s=period_s, offset=(0.5, 0.25))
    motion = build(spec)
    times = (rows[:, 0] - rows[0, 0]) / 10.0 * period_s  # one row per 10 frame ids, frame_period_s apart
    pos, _ = motion.states(times)
    np.testing.assert_allclose(pos, rows[:, 2:4] + [0.5, 0.25], atol=1e-12)
    np.testing.assert_allclose(motion.state(times[-1] + 5.0)[1], 0.0)


def test_eth_ucy_speeds_are_walking_speeds() -> None:
    """With the frame periods of the README, the median moving speed is a pedestrian's (about 1.2-1.5 m/s)."""
    for name, period_s, expected in [("biwi_eth.txt", 0.667, 1.49), ("crowds_zara01.txt", 0.4, 1.17)]:
        tracks = read_eth_ucy(ETH_UCY_DIR / name, period_s)
        speeds = np.concatenate([np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(t) for t, xy in tracks.values()])
        assert abs(np.median(speeds[speeds > 0.2]) - expected) < 0.1


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("t,id,x,y\n0,1,0,0\n1,1,0,0\n2,1,zero,0\n", r"tracks\.csv:4: column 'x' must be a number"),
        ("t,id,x,y\n0,1,0,0\n1,1,0\n", r"tracks\.csv:3: expected 4 comma-separated values"),
        ("t,id,x,y\n0,1.5,0,0\n", r"tracks\.csv:2: column 'id' must be an integer"),
        ("t,id,x,y\n0,1,0,nan\n", r"tracks\.csv:2: column 'y' must be finite"),
        ("time,id,x,y\n0,1,0,0\n", r"tracks\.csv:1: expected the header 't,id,x,y'"),
        ("t,id,x,y\n0,1,0,0\n1,1,0,0\n0,1,2,2\n", r"tracks\.csv: lines 2 and 4: id 1 has two rows at time 0"),
        ("t,id,x,y\n", r"tracks\.csv: no data rows"),
    ],
)
def test_malformed_csv_names_the_line(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "tracks.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_trajectory_csv(path)


def test_malformed_eth_ucy_and_unknown_track(tmp_path: Path, track_csv: Path) -> None:
    path = tmp_path / "peds.txt"
    path.write_text("0\t1\t1.0\t2.0\n10\t1\t1.5\n")
    with pytest.raises(ValueError, match=r"peds\.txt:2: expected 4 tab-separated values"):
        read_eth_ucy(path, 0.4)
    with pytest.raises(ValueError, match=r"tracks\.csv: no track with id 99"):
        build(MotionSpec("trajectory", file=str(track_csv), track_id=99))


def test_schedule_matches_models_and_spawns_independent_generators(track_csv: Path) -> None:
    specs = {name: spec for name, (spec, _) in model_specs(track_csv).items()}
    walk = specs.pop("random_acceleration")
    scenario = scenario_with(walk, *specs.values())
    # without walls the table must reproduce the models exactly (walls would stop some of them)
    scenario = dataclasses.replace(scenario, arena=dataclasses.replace(scenario.arena, walls=False))
    schedule = MotionSchedule.from_scenario(scenario, np.random.default_rng(5))
    assert len(schedule) == 7 and list(schedule.ids) == list(range(7))
    assert schedule.names[0] == "obstacle0" and schedule.radii.shape == (7,)
    for k in (0, 1, 777, 4321, 9999):
        t = k * scenario.physics_timestep_s
        truth = np.array([m.state(t)[0] for m in schedule.motions])
        np.testing.assert_allclose(schedule.positions(t), truth, atol=1e-9)
        np.testing.assert_allclose(schedule.velocities(t), [m.state(t)[1] for m in schedule.motions], atol=1e-9)
    # between table rows the linear blend stays within micrometres; beyond the table the models answer
    t_mid = 3.0001
    np.testing.assert_allclose(schedule.positions(t_mid), [m.state(t_mid)[0] for m in schedule.motions], atol=1e-6)
    t_late = DURATION_S + 60.0
    np.testing.assert_allclose(schedule.positions(t_late), [m.state(t_late)[0] for m in schedule.motions])
    truth = schedule.truth(1.0)
    assert truth.positions_m.shape == (7, 2) and truth.ids.shape == (7,)
    # one more obstacle leaves the first one's random motion unchanged
    more = MotionSchedule.from_scenario(scenario_with(walk, *specs.values(), walk), np.random.default_rng(5))
    np.testing.assert_array_equal(more.positions(12.3)[:7], schedule.positions(12.3))
    other_seed = MotionSchedule.from_scenario(scenario, np.random.default_rng(6))
    assert np.abs(other_seed.positions(12.3)[0] - schedule.positions(12.3)[0]).max() > 1e-3


def test_vectorised_schedule_lookup_matches_the_scalar_one():
    from sim.scenario import scenario_from_dict

    s = scenario_from_dict(
        {
            "name": "v",
            "duration_s": 2.0,
            "moving_obstacles": [
                {"name": "a", "radius_m": 0.3, "motion": {"model": "unicycle", "start": [1.0, 1.0], "speed_mps": 0.7,
                                                           "turn_rate_radps": 0.3}},
                {"name": "b", "radius_m": 0.3, "motion": {"model": "random_acceleration", "start": [5.0, 5.0]}},
            ],
        },
        "v",
    )  # fmt: skip
    sched = MotionSchedule.from_scenario(s, np.random.default_rng(0))
    times = np.array([0.0, 0.0011, 0.5, 1.2345, 1.999, 2.7, 30.0])
    np.testing.assert_allclose(sched.positions_at(times), [sched.positions(t) for t in times], atol=1e-12)


def test_walls_stop_kinematic_obstacles():
    from sim.scenario import scenario_from_dict

    s = scenario_from_dict(
        {
            "name": "w",
            "duration_s": 20.0,
            "arena": {"x_min": 0.0, "x_max": 10.0, "y_min": 0.0, "y_max": 10.0},
            "robot": {"start": [1.0, 1.0], "goal": [9.0, 9.0]},
            "moving_obstacles": [
                {"name": "a", "radius_m": 0.5, "motion": {"model": "constant_velocity", "start": [5.0, 5.0],
                                                           "velocity": [1.0, 0.2]}},
            ],
        },
        "w",
    )  # fmt: skip
    sched = MotionSchedule.from_scenario(s, np.random.default_rng(0))
    times = np.arange(0.0, 25.0, 0.05)
    pos = sched.positions_at(times)[:, 0]
    assert pos[:, 0].max() == pytest.approx(9.5)  # stopped at the east wall, one radius inside
    assert pos[:, 1].max() <= 9.5
    np.testing.assert_allclose(sched.velocities(10.0)[0], [0.0, 0.2])  # slides along the wall in y
    np.testing.assert_allclose(sched.positions(30.0)[0], [9.5, 9.5])  # beyond the table, clamped too
    np.testing.assert_allclose(sched.velocities(30.0)[0], [0.0, 0.0])
