"""The fast paths of a control tick give the numbers of the plain ones: physics loop and pose reads."""

import math

import mujoco
import numpy as np
import pytest
from conftest import SCENARIO_DIR

from sim.environment import make_environment
from sim.scenario import load_scenario, scenario_from_dict


def _crossing_scenario(speed_mps: float):
    """The robot parked at the origin; one small obstacle crossing it along +x at ``speed_mps``."""
    data = {
        "name": "crossing",
        "arena": {"x_min": -8.0, "x_max": 8.0, "y_min": -8.0, "y_max": 8.0, "walls": False},
        "robot": {"start": [0.0, 0.0], "goal": [5.0, 5.0]},
        "moving_obstacles": [
            {
                "name": "fast",
                "radius_m": 0.1,
                "motion": {"model": "constant_velocity", "start": [-1.0, 0.0], "velocity": [speed_mps, 0.0]},
            },
        ],  # fmt: skip
    }
    return scenario_from_dict(data, "crossing")


def _plain_tick(model, data, centres, rows, nstep):
    """One tick the straightforward way: obstacles placed and MuJoCo stepped with its sensors on at every step."""
    xy = np.empty((nstep, 2))
    for k in range(nstep):
        data.mocap_pos[rows, :2] = centres[k]
        mujoco.mj_step(model, data)
        xy[k] = data.qpos[:2]
    mujoco.mj_forward(model, data)
    return xy


def test_a_tick_equals_the_plain_loop_bit_for_bit():
    """The tick's rollout (sensors off, then one mj_forward) gives the sensors-on Python loop's state and clearance."""
    scenario = load_scenario(SCENARIO_DIR / "paper_scenario1.toml")
    env = make_environment(scenario, seed=4)
    env.reset()
    physics = env.physics
    model, data = physics.model.ptr, physics.data.ptr
    reference = mujoco.MjData(model)
    nstep = int(round(scenario.control_period_s / scenario.physics_timestep_s))
    rows = np.array(physics._mocap_ids)
    for tick in range(30):
        mujoco.mj_copyData(reference, model, data)
        centres = env.task.schedule.positions_at(reference.time + model.opt.timestep * np.arange(1, nstep + 1))
        env.step(np.array([0.6, 0.4 * math.sin(tick)]))
        reference.ctrl[:] = data.ctrl  # the command of this tick
        xy = _plain_tick(model, reference, centres, rows, nstep)
        d = centres - xy[:, None, :]
        gaps = np.minimum(physics._static_map.signed_distance(xy),
                          np.min(np.hypot(d[..., 0], d[..., 1]) - physics.obstacle_radii(), axis=1))  # fmt: skip
        assert env.task.last_clearance_m == float(np.min(gaps)) - physics.robot_radius_m
        for field in ("qpos", "qvel", "act", "mocap_pos", "qacc_warmstart", "sensordata"):
            np.testing.assert_array_equal(getattr(data, field), getattr(reference, field), err_msg=field)
        assert data.time == reference.time


def test_pose_and_velocity_reads_match_the_named_joint():
    env = make_environment(load_scenario(SCENARIO_DIR / "paper_scenario3.toml"), seed=0)
    env.reset()
    for _ in range(5):
        env.step(np.array([0.7, 0.5]))
    physics = env.physics
    q, qv = physics.named.data.qpos["root"], physics.named.data.qvel["root"]
    yaw = math.atan2(2.0 * (q[3] * q[6] + q[4] * q[5]), 1.0 - 2.0 * (q[5] * q[5] + q[6] * q[6]))
    np.testing.assert_array_equal(physics.robot_pose(), [q[0], q[1], yaw])
    np.testing.assert_array_equal(physics.robot_velocity(), [qv[0] * math.cos(yaw) + qv[1] * math.sin(yaw), qv[5]])
    half, r = 0.5 * physics.wheel_separation_m, physics.wheel_radius_m
    physics.set_unicycle_command(0.4, -0.9)
    np.testing.assert_array_equal(
        [physics.named.data.ctrl["left_wheel"], physics.named.data.ctrl["right_wheel"]],
        [(0.4 + 0.9 * half) / r, (0.4 - 0.9 * half) / r],
    )


def test_a_contact_between_physics_steps_is_a_collision():
    """An obstacle that passes through the robot within one tick, clear of it at both ends, still collides."""
    env = make_environment(_crossing_scenario(20.0), seed=0)
    env.reset()
    assert env.physics.footprint_clearance() > 0.5
    env.step(np.zeros(2))  # the obstacle goes from x = -1 to x = +1 during this tick
    assert env.physics.obstacle_positions()[0, 0] == pytest.approx(1.0)
    assert env.physics.footprint_clearance() > 0.5  # clear at the end of the tick ...
    assert env.task.collided  # ... but it went through the robot on the way
    assert env.task.last_clearance_m < 0.0
