"""The MuJoCo world: every scenario compiles and steps cleanly, elements are named, rangefinders are exact."""

import math

import mujoco
import numpy as np
import pytest
from conftest import SCENARIO_DIR
from dm_control.rl import control

from sim.detection import detect_obstacles
from sim.environment import make_environment, make_physics
from sim.generate import expand_generator
from sim.scenario import load_scenario, scenario_from_dict

SCENARIOS = sorted(SCENARIO_DIR.glob("*.toml"))
OBJ_TYPES = {
    "body": mujoco.mjtObj.mjOBJ_BODY,
    "joint": mujoco.mjtObj.mjOBJ_JOINT,
    "geom": mujoco.mjtObj.mjOBJ_GEOM,
    "site": mujoco.mjtObj.mjOBJ_SITE,
    "sensor": mujoco.mjtObj.mjOBJ_SENSOR,
    "actuator": mujoco.mjtObj.mjOBJ_ACTUATOR,
    "light": mujoco.mjtObj.mjOBJ_LIGHT,
}


def one_cylinder_scenario(x, y, radius=0.3, num_rays=36, moving=False):
    data = {
        "name": "probe",
        "arena": {"x_min": -8.0, "x_max": 8.0, "y_min": -8.0, "y_max": 8.0, "walls": False},
        "robot": {"start": [0.0, 0.0], "goal": [5.0, 5.0]},
        "sensor": {"num_rays": num_rays, "max_range_m": 5.0},
    }
    if moving:
        data["moving_obstacles"] = [
            {"name": "probe", "radius_m": radius, "motion": {"model": "constant_velocity", "start": [x, y]}}
        ]
    else:
        data["static_obstacles"] = [{"name": "probe", "shape": "cylinder", "center": [x, y], "radius_m": radius}]
    return scenario_from_dict(data, "probe")


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_scenario_compiles_and_steps_one_second_without_warnings(path):
    scenario = expand_generator(load_scenario(path), seed=0)
    env = make_environment(scenario, seed=0)
    ts = env.reset()
    for _ in range(int(round(1.0 / scenario.control_period_s))):
        ts = env.step(np.array([0.5, 0.2]))
        for value in ts.observation.values():
            assert np.all(np.isfinite(value))
    warnings = {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(env.physics.data.warning)}
    assert not any(warnings.values()), warnings
    assert env.physics.data.time == pytest.approx(1.0)


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_every_element_is_named(path):
    model = make_physics(expand_generator(load_scenario(path), seed=0)).model.ptr
    for kind, obj in OBJ_TYPES.items():
        count = {"body": model.nbody, "joint": model.njnt, "geom": model.ngeom, "site": model.nsite,
                 "sensor": model.nsensor, "actuator": model.nu, "light": model.nlight}[kind]  # fmt: skip
        first = 1 if kind == "body" else 0  # body 0 is the world
        unnamed = [i for i in range(first, count) if not mujoco.mj_id2name(model, obj, i)]
        assert not unnamed, f"unnamed {kind}s: {unnamed}"


@pytest.mark.parametrize("num_rays", [8, 36, 360])
def test_rangefinder_reads_analytic_distance_to_a_cylinder(num_rays):
    # the cylinder sits on ray k of the ring; the ray starts at the robot centre, so range = distance - radius
    for distance, k in [(1.0, 0), (2.5, num_rays // 4), (4.2, num_rays // 2)]:
        ang = 2 * math.pi * k / num_rays
        scenario = one_cylinder_scenario(distance * math.cos(ang), distance * math.sin(ang), num_rays=num_rays)
        env = make_environment(scenario, seed=0)
        env.reset()
        ranges, hit = env.physics.rangefinder_ranges()
        origin = env.physics.robot_pose()[:2]
        centre = np.array([distance * math.cos(ang), distance * math.sin(ang)])
        expected = np.linalg.norm(centre - origin) - 0.3
        assert hit[k]
        assert abs(ranges[k] - expected) < 1e-3
        # misses are reported at max range and flagged, never as -1
        assert np.all(ranges[~hit] == scenario.sensor.max_range_m)
        assert np.all(ranges >= 0)


@pytest.mark.parametrize("num_rays", [36, 360])
@pytest.mark.parametrize("distance", [0.8, 1.5, 2.2, 3.0])
@pytest.mark.parametrize("bearing", [0.3, 2.0, -2.6])
def test_noise_free_detections_within_5cm_out_to_3m(distance, bearing, num_rays):
    from sim.episode import _detection_settings

    radius = 0.35
    x, y = distance * math.cos(bearing), distance * math.sin(bearing)
    scenario = one_cylinder_scenario(x, y, radius=radius, moving=True, num_rays=num_rays)
    env = make_environment(scenario, seed=0)
    ts = env.reset()
    phys, task = env.physics, env.task
    d = detect_obstacles(ts.observation["pose"][:2], phys.ray_angles_world(), ts.observation["ranges"],
                         ts.observation["hit"] > 0.5, task.static_map, _detection_settings(scenario))  # fmt: skip
    assert len(d.centers_m) == 1
    err = np.linalg.norm(d.centers_m[0] - phys.obstacle_positions()[0])
    if d.num_hits[0] >= 2:
        assert err < 0.05
    else:
        # One ray cannot fix the bearing: the centre may sit anywhere its neighbours missed (at 3 m with 36 rays
        # about +-3.3 degrees, 0.17 m sideways); that bound is below the radius.
        assert num_rays == 36
        assert err < radius


def test_environment_follows_dm_env_and_moves_the_robot():
    scenario = load_scenario(SCENARIO_DIR / "paper_scenario3.toml")
    env = make_environment(scenario, seed=0)
    spec = env.action_spec()
    assert spec.shape == (2,)
    ts = env.reset()
    assert ts.first()
    obs_spec = env.observation_spec()
    assert set(obs_spec) == set(ts.observation)
    for _ in range(20):
        ts = env.step(np.array([0.8, 0.0]))
    pose = env.physics.robot_pose()
    assert pose[0] > 0.8  # drove forward along +x
    assert abs(pose[1] - 5.0) < 0.1
    v, w = env.physics.robot_velocity()
    assert 0.6 < v <= 0.85
    assert ts.reward == pytest.approx(-0.01)


def test_obstacles_follow_their_schedule_at_every_physics_step():
    scenario = load_scenario(SCENARIO_DIR / "paper_scenario1.toml")
    env = make_environment(scenario, seed=0)
    env.reset()
    for _ in range(7):
        env.step(np.zeros(2))
    t = env.physics.data.time
    np.testing.assert_allclose(env.physics.obstacle_positions(), env.task.schedule.positions(t), atol=1e-9)


def test_contact_with_an_obstacle_is_a_collision():
    scenario = one_cylinder_scenario(1.2, 0.0, radius=0.3, moving=True)
    env = make_environment(scenario, seed=0)
    ts = env.reset()
    while not ts.last():
        ts = env.step(np.array([0.8, 0.0]))
    assert env.task.collided
    assert ts.discount == 0.0
    assert env.task.last_clearance_m < 0.0


def test_the_footprint_encloses_every_collision_geom_of_the_robot():
    """The clearance metric uses the footprint radius: no wheel or caster may reach an obstacle before it does."""
    physics = make_physics(one_cylinder_scenario(3.0, 3.0))
    model = physics.model
    chassis = model.name2id("chassis", "body")
    footprint = physics.robot_radius_m
    reach = []
    for g in range(model.ngeom):
        body = model.geom_bodyid[g]
        if model.body_rootid[body] != chassis or model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            continue
        offset = model.geom_pos[g, :2] + (model.body_pos[body, :2] if body != chassis else 0.0)
        size = model.geom_size[g]
        extent = math.hypot(size[0], size[1]) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX else size[0]
        reach.append(float(np.hypot(*offset)) + float(extent))
    assert len(reach) >= 4  # chassis, two wheels, caster
    assert max(reach) <= footprint + 1e-9


def test_divergence_raises_physics_error():
    env = make_environment(load_scenario(SCENARIO_DIR / "paper_scenario3.toml"), seed=0)
    env.reset()
    with pytest.raises(control.PhysicsError):
        env.step(np.array([np.nan, 0.0]))
