"""Scenario files: every shipped file loads; invalid files give one-line messages naming file and field."""

import dataclasses
import re
import subprocess
import sys

import pytest
from conftest import MINIMAL_SCENARIO_TOML, REPO, SCENARIO_DIR

from sim.generate import expand_generator
from sim.scenario import ScenarioError, load_scenario

VALID = MINIMAL_SCENARIO_TOML

BAD = [
    ("duration_s = 5.0", "duration_s = -1.0", "duration_s", "positive"),
    ("duration_s = 5.0", 'duration_s = "long"', "duration_s", "a number"),
    ('model = "constant_velocity"', 'model = "teleport"', "moving_obstacles[0].motion.model", "one of"),
    ("start = [3.0, 0.0]", "start = [3.0]", "moving_obstacles[0].motion.start", "pair of numbers"),
    ("radius_m = 0.3", "radius_m = 0.0", "moving_obstacles[0].radius_m", "radius"),
    ("goal = [5.0, 5.0]", "goal = [50.0, 5.0]", "robot.goal", "inside the arena"),
    ('name = "t"', 'name = "t"\nspeed = 3', "speed", "one of the fields"),
    ('name = "a"', 'nom = "a"', "moving_obstacles[0].nom", "one of the fields"),
    ("[robot]", "[noise]\nkind = 'purple'\n[robot]", "noise.kind", "white"),
    ("[robot]", "[sensor]\nnum_rays = 0\n[robot]", "sensor.num_rays", "integer in"),
    ('model = "constant_velocity"', 'model = "trajectory"\nfile = "missing.csv"', "moving_obstacles[0].motion.file",
     "existing file"),
]  # fmt: skip


@pytest.mark.parametrize("path", sorted(SCENARIO_DIR.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_scenarios_load(path):
    s = load_scenario(path)
    assert s.description
    assert expand_generator(s, 0).moving_obstacles


def test_the_valid_base_loads(tmp_path):
    p = tmp_path / "ok.toml"
    p.write_text(VALID)
    assert load_scenario(p).moving_obstacles[0].motion.start == (3.0, 0.0)


@pytest.mark.parametrize(("old", "new", "field", "expected"), BAD, ids=[b[2] for b in BAD])
def test_invalid_files_name_file_and_field(tmp_path, old, new, field, expected):
    p = tmp_path / "bad.toml"
    assert old in VALID
    p.write_text(VALID.replace(old, new, 1))
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    msg = str(err.value)
    assert str(p) in msg
    assert f"'{field}'" in msg
    assert expected in msg
    assert "\n" not in msg


def test_not_toml_and_missing_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("name = [unclosed")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "nope.toml")


def test_cli_reports_an_invalid_file_in_one_line_without_traceback(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(VALID.replace("duration_s = 5.0", "duration_s = -1.0"))
    proc = subprocess.run([sys.executable, "-m", "sim.cli", "run", str(p)], capture_output=True, text=True,
                          cwd=REPO, timeout=120)  # fmt: skip
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1
    assert "duration_s" in lines[0] and str(p) in lines[0]


def test_random_generator_is_seeded_and_keeps_start_and_goal_clear():
    s = load_scenario(SCENARIO_DIR / "random_crossing.toml")
    a, b, c = expand_generator(s, 1), expand_generator(s, 1), expand_generator(s, 2)
    assert a == b
    assert a.moving_obstacles != c.moving_obstacles
    assert len(a.moving_obstacles) == s.generator.num_obstacles
    import math

    for o in a.moving_obstacles:
        assert math.dist(o.motion.start, s.robot.start) >= s.generator.keep_out_m
        assert math.dist(o.motion.start, s.robot.goal) >= s.generator.keep_out_m


@pytest.mark.parametrize("path", sorted(SCENARIO_DIR.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_obstacle_paths_keep_clear_of_static_obstacles_and_walls(path):
    import numpy as np

    from sim.motion import MotionSchedule
    from sim.world import static_map

    s = expand_generator(load_scenario(path), 0)
    sched = MotionSchedule.from_scenario(s, np.random.default_rng(0))
    walls_only = static_map(s.with_overrides(static_obstacles=()))
    statics = static_map(s.with_overrides(arena=dataclasses.replace(s.arena, walls=False)))
    pos = sched.positions_at(np.arange(0.0, s.duration_s, 0.05))
    for k, o in enumerate(s.moving_obstacles):
        assert walls_only.signed_distance(pos[:, k]).min() >= o.radius_m - 1e-9, o.name  # walls stop obstacles
        if o.motion.model != "random_acceleration":  # random ones only reflect at the walls
            assert statics.signed_distance(pos[:, k]).min() > o.radius_m, o.name


@pytest.mark.parametrize("shape", ["box", "cylinder"])
def test_static_distance_matches_the_planners_static_map(shape):
    # the load-time start/goal check uses its own small distance; the planners' StaticMap is the reference
    import numpy as np

    from planning.geometry import StaticBox, StaticCircle, StaticMap
    from sim.scenario import StaticObstacleSpec, static_distance_m

    rng = np.random.default_rng(7)
    for _ in range(20):
        center, yaw = tuple(rng.uniform(-3, 3, 2)), float(rng.uniform(-4, 4))
        size, radius = tuple(rng.uniform(0.1, 1.5, 2)), float(rng.uniform(0.1, 1.5))
        spec = StaticObstacleSpec("o", shape, center, size=size, radius_m=radius, yaw_rad=yaw)
        ref = StaticMap(boxes=[StaticBox(center, size, yaw)]) if shape == "box" else StaticMap(
            circles=[StaticCircle(center, radius)])  # fmt: skip
        points = rng.uniform(-6, 6, (50, 2))
        expected = np.maximum(ref.signed_distance(points), 0.0)
        got = [static_distance_m(spec, (float(x), float(y))) for x, y in points]
        np.testing.assert_allclose(got, expected, atol=1e-9)


def test_a_data_path_says_how_to_point_at_the_data_when_the_variable_is_unset(monkeypatch, tmp_path):
    monkeypatch.delenv("SDAENAV_DATA", raising=False)
    with pytest.raises(ScenarioError, match=r"set SDAENAV_DATA \(unset\) to the folder that holds eth_ucy/"):
        load_scenario(SCENARIO_DIR / "eth_ucy_zara01.toml")
    (tmp_path / "eth_ucy").mkdir()
    monkeypatch.setenv("SDAENAV_DATA", str(tmp_path))
    with pytest.raises(ScenarioError, match=re.escape(f"set SDAENAV_DATA (now {str(tmp_path)!r})")):
        load_scenario(SCENARIO_DIR / "eth_ucy_zara01.toml")  # the variable is set, the file is not there
