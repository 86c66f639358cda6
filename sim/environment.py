"""The dm_control side of sdaenav: a ``Physics`` subclass, a navigation ``Task`` and the ``Environment`` factory.

``NavigationPhysics`` is the only code in the project that reads or writes MuJoCo arrays, and it does so
through element names. ``NavigationTask`` reads state only through its methods, so RL users get a standard
``dm_env`` interface: ``env = make_environment(scenario, seed)``, ``ts = env.reset()``, ``env.step([v, omega])``.
"""

from __future__ import annotations

import collections
import math

import mujoco as _mujoco
import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from dm_env import specs

from planning.geometry import StaticMap
from sim.motion import MotionSchedule
from sim.noise import RangeNoise
from sim.scenario import Scenario
from sim.world import build_mjcf, moving_body_name, ray_angles_body, ray_sensor_name
from sim.world import static_map as scenario_static_map


class NavigationPhysics(mujoco.Physics):
    """Physics with named accessors for the robot, its rangefinders and the mocap obstacles.

    Besides stepping MuJoCo, :meth:`step` moves every moving obstacle to its scheduled position before each
    physics step and checks the robot footprint against every obstacle after it (minimum clearance and a
    collision flag, both kept until :meth:`take_clearance` reads them).
    """

    def configure(self, scenario: Scenario, schedule: MotionSchedule | None, static_map: StaticMap) -> None:
        """Look up every element the simulation needs by name; attach the obstacle schedule and static map."""
        model = self.model
        self._ray_adr = np.array(
            [model.sensor_adr[model.name2id(ray_sensor_name(i), "sensor")] for i in range(scenario.sensor.num_rays)]
        )
        self._ray_angles = np.array(ray_angles_body(scenario.sensor.num_rays))
        self._max_range_m = scenario.sensor.max_range_m
        body_ids = [model.name2id(moving_body_name(o.name), "body") for o in scenario.moving_obstacles]
        self._mocap_ids = np.array([model.body_mocapid[b] for b in body_ids], dtype=int)
        self._obstacle_radii = np.array([o.radius_m for o in scenario.moving_obstacles], dtype=float)
        self._obstacle_radii_list = self._obstacle_radii.tolist()
        self._schedule = schedule
        self._static_map = static_map
        self._robot_radius_m = self.robot_radius_m
        root = model.name2id("root", "joint")
        self._root_qpos = int(model.jnt_qposadr[root])
        self._root_dof = int(model.jnt_dofadr[root])
        # the drive geometry and actuator indices, read once: by name they cost ~10 us per control tick
        self._wheel_radius = self.wheel_radius_m
        self._half_separation = 0.5 * self.wheel_separation_m
        self._wheel_ctrl = (model.name2id("left_wheel", "actuator"), model.name2id("right_wheel", "actuator"))
        # the obstacles' rows of mocap_pos as one slice when they are consecutive (a view: no fancy indexing)
        ids = self._mocap_ids
        consecutive = len(ids) > 0 and np.array_equal(ids, np.arange(ids[0], ids[0] + len(ids)))
        self._mocap_rows = slice(int(ids[0]), int(ids[0]) + len(ids)) if consecutive else ids
        self._rollout_cache: dict[int, _RolloutBuffers] = {}  # per step count, sized for this model
        self.reset_clearance()

    # ----- robot ---------------------------------------------------------------------------------------------
    @property
    def robot_radius_m(self) -> float:
        """Radius of the robot footprint [m] (the chassis collision cylinder)."""
        return float(self.named.model.geom_size["chassis_collision"][0])

    @property
    def wheel_radius_m(self) -> float:
        """Wheel radius [m]."""
        return float(self.named.model.geom_size["left_wheel_collision"][0])

    @property
    def max_wheel_speed_mps(self) -> float:
        """Fastest rim speed of a wheel [m/s]: the wheel actuators' velocity limit times the wheel radius."""
        return float(self.named.model.actuator_ctrlrange["left_wheel"][1]) * self.wheel_radius_m

    @property
    def wheel_separation_m(self) -> float:
        """Distance between the wheel centres [m]."""
        return float(self.named.model.body_pos["left_wheel"][1] - self.named.model.body_pos["right_wheel"][1])

    def robot_pose(self) -> np.ndarray:
        """Robot (x [m], y [m], heading [rad]) from the free joint ``root``."""
        a = self._root_qpos
        px, py, _, w, x, y, z = self.data.qpos[a : a + 7].tolist()
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return np.array([px, py, yaw])

    def set_robot_pose(self, x_m: float, y_m: float, heading_rad: float) -> None:
        """Place the robot at rest on the floor at (x, y) facing ``heading_rad``."""
        q = self.named.data.qpos["root"]
        q[0], q[1] = x_m, y_m
        q[3:7] = [math.cos(heading_rad / 2), 0.0, 0.0, math.sin(heading_rad / 2)]
        self.named.data.qvel["root"][:] = 0.0

    def robot_velocity(self) -> np.ndarray:
        """Robot forward speed [m/s] (along the heading) and turn rate [rad/s]."""
        b = self._root_dof
        vx, vy, _, _, _, wz = self.data.qvel[b : b + 6].tolist()
        th = float(self.robot_pose()[2])
        return np.array([vx * math.cos(th) + vy * math.sin(th), wz])

    def set_wheel_speeds(self, left_radps: float, right_radps: float) -> None:
        """Velocity set points of the wheel actuators [rad/s]."""
        ctrl, (left, right) = self.data.ctrl, self._wheel_ctrl
        ctrl[left] = left_radps
        ctrl[right] = right_radps

    def set_unicycle_command(self, v_mps: float, omega_radps: float) -> None:
        """Wheel set points of a unicycle command: w_l,r = (v -/+ omega L / 2) / r_wheel [rad/s]."""
        half, r = self._half_separation, self._wheel_radius
        self.set_wheel_speeds((v_mps - omega_radps * half) / r, (v_mps + omega_radps * half) / r)

    # ----- sensors -------------------------------------------------------------------------------------------
    def rangefinder_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free ranges of the ring [m] and a hit mask.

        MuJoCo reports -1 when a ray meets nothing; such rays and readings beyond the sensor range are misses,
        reported as ``max_range_m`` with ``hit=False``, so no -1 reaches the geometry downstream.
        """
        raw = self.data.sensordata[self._ray_adr]
        hit = (raw >= 0.0) & (raw <= self._max_range_m)
        return np.where(hit, raw, self._max_range_m), hit

    def ray_angles_world(self) -> np.ndarray:
        """World-frame direction of every ray [rad]."""
        return self._ray_angles + self.robot_pose()[2]

    # ----- obstacles -----------------------------------------------------------------------------------------
    def obstacle_positions(self) -> np.ndarray:
        """(N, 2) centres of the moving obstacles [m] as placed in MuJoCo."""
        return self.data.mocap_pos[self._mocap_ids, :2].copy()

    def obstacle_radii(self) -> np.ndarray:
        """(N,) radii of the moving obstacles [m]."""
        return self._obstacle_radii

    def place_obstacles(self, t_s: float) -> None:
        """Move every moving obstacle to its scheduled position at time ``t_s``."""
        if self._schedule is not None and len(self._mocap_ids):
            self.data.mocap_pos[self._mocap_rows, :2] = self._schedule.positions(t_s)

    # ----- clearance -----------------------------------------------------------------------------------------
    def footprint_clearance(self) -> float:
        """Smallest gap between the robot footprint and any obstacle or wall right now [m] (< 0: overlap)."""
        x, y = self.data.qpos[self._root_qpos : self._root_qpos + 2]
        gap = float(self._static_map.signed_distance(np.array([[x, y]]))[0])
        for (ox, oy), r in zip(
            self.data.mocap_pos[self._mocap_ids, :2].tolist(), self._obstacle_radii_list, strict=True
        ):
            gap = min(gap, math.hypot(ox - x, oy - y) - r)
        return gap - self._robot_radius_m

    def reset_clearance(self) -> None:
        """Start a new clearance window at the current state."""
        self._window_clearance = math.inf
        self._window_collided = False

    def take_clearance(self) -> tuple[float, bool]:
        """Minimum clearance [m] and collision flag over the physics steps since the last call; resets both."""
        out = (self._window_clearance, self._window_collided)
        self.reset_clearance()
        return out

    def step(self, nstep: int = 1) -> None:
        """Advance ``nstep`` physics steps, moving the obstacles and checking clearance at every one.

        The ``nstep`` steps run in one call of MuJoCo's ``rollout`` (C, on this thread): the obstacles' mocap
        positions for every step come from one vectorised schedule look-up and enter as the rollout's per-step
        controls beside the (constant) wheel commands, and the rollout returns the state after each step, from
        which the clearance of every step is computed after the call. The same ``mj_step`` calls on the same
        state as a Python loop that sets ``mocap_pos`` and steps (bit-equal, tested), without the loop's Python
        per step (measured: 0.81 -> 0.77 ms a tick of paper scenario 1, raw calls 0.60 ms). Sensor evaluation
        is off inside the rollout; a final ``mj_forward`` computes the sensors once for the state the tick ends
        in. dm_control's divergence check wraps the call and raises ``PhysicsError`` as usual.
        """
        model, data = self.model.ptr, self.data.ptr
        moving = self._schedule is not None and len(self._mocap_ids) > 0
        buf = self._rollout_buffers(nstep)
        _mujoco.mj_getState(model, data, buf.state0[0], buf.state_spec)
        controls = buf.control[0]
        controls[:, : model.nu] = data.ctrl
        if model.nmocap:
            buf.mocap[:] = data.mocap_pos  # bodies the schedule does not move keep their place
        centres = None
        if moving:
            centres = self._schedule.positions_at(data.time + model.opt.timestep * np.arange(1, nstep + 1))
            buf.mocap[:, self._mocap_rows, :2] = centres
        buf.warmstart[0] = data.qacc_warmstart
        sensor_bit = int(_mujoco.mjtDisableBit.mjDSBL_SENSOR)
        flags = model.opt.disableflags
        with self.check_invalid_state():
            # Sensors are read once per tick: casting every ray at every physics step would cost more than the
            # physics itself (36 rays x 50 steps per tick), so they are off in the rollout and on for mj_forward.
            model.opt.disableflags = flags | sensor_bit
            try:
                buf.runner.rollout([model], [data], nstep, buf.control_spec, buf.state0, buf.warmstart,
                                   buf.control, buf.states, None, None)  # fmt: skip
            finally:
                model.opt.disableflags = flags
            _mujoco.mj_forward(model, data)
        robot_xy = buf.robot_xy
        gaps = self._static_map.signed_distance(robot_xy)
        if moving:
            d = centres - robot_xy[:, None, :]
            gaps = np.minimum(gaps, np.min(np.hypot(d[..., 0], d[..., 1]) - self._obstacle_radii, axis=1))
        gap = float(np.min(gaps)) - self._robot_radius_m
        self._window_clearance = min(self._window_clearance, gap)
        self._window_collided = self._window_collided or gap < 0.0

    def _rollout_buffers(self, nstep: int) -> _RolloutBuffers:
        """The rollout's arrays for ``nstep`` steps (made once per step count and kept)."""
        if nstep not in self._rollout_cache:
            self._rollout_cache[nstep] = _RolloutBuffers(self.model.ptr, nstep, self._root_qpos)
        return self._rollout_cache[nstep]


class _RolloutBuffers:
    """Preallocated inputs and outputs of one ``nstep``-step call of ``mujoco.rollout`` (one batch row).

    ``control`` (1, nstep, nu + 3 nmocap) holds each step's ``ctrl`` then ``mocap_pos`` (``mocap`` is a view of the
    latter as (nstep, nmocap, 3)); ``states`` (1, nstep, nstate) receives the full physics state after each step,
    and ``robot_xy`` (nstep, 2) is a view of the robot's root position in it.
    """

    def __init__(self, model: _mujoco.MjModel, nstep: int, root_qpos: int) -> None:
        from mujoco import _rollout  # the C++ runner behind mujoco.rollout, called without its Python checks

        spec = _mujoco.mjtState
        self.state_spec = int(spec.mjSTATE_FULLPHYSICS)
        self.control_spec = int(spec.mjSTATE_CTRL) | (int(spec.mjSTATE_MOCAP_POS) if model.nmocap else 0)
        nstate = _mujoco.mj_stateSize(model, self.state_spec)
        ncontrol = _mujoco.mj_stateSize(model, self.control_spec)
        self.runner = _rollout.Rollout(nthread=0)
        self.state0 = np.zeros((1, nstate))
        self.warmstart = np.zeros((1, model.nv))
        self.control = np.zeros((1, nstep, ncontrol))
        self.mocap = self.control[0, :, model.nu :].reshape(nstep, model.nmocap, 3)
        self.states = np.zeros((1, nstep, nstate))
        # the full physics state starts with time (1 number), then qpos
        first = _mujoco.mj_stateSize(model, int(spec.mjSTATE_TIME)) + root_qpos
        self.robot_xy = self.states[0, :, first : first + 2]


class NavigationTask(control.Task):
    """Drive the robot from its start to its goal among the scenario's obstacles.

    Action: [v (m/s), omega (rad/s)], clipped to the robot's limits and turned into wheel speeds.
    Observation: ``ranges`` (noisy, m), ``hit`` (1 where a ray returned), ``pose`` (x, y, heading),
    ``velocity`` (v, omega) and ``goal`` (x, y). Reward: +1 on reaching the goal, -1 on a collision,
    -0.01 per tick otherwise. The episode ends at the goal, at a collision or at the time limit.
    """

    def __init__(self, scenario: Scenario, rng: np.random.Generator, end_on_collision: bool = True) -> None:
        """Keep the scenario and the generator all episode randomness is drawn from."""
        self._scenario = scenario
        self._rng = rng
        self._end_on_collision = end_on_collision
        self._num_ticks = int(round(scenario.duration_s / scenario.control_period_s)) + 2
        self._static_map = scenario_static_map(scenario)
        self.schedule: MotionSchedule | None = None
        self._noise: RangeNoise | None = None
        self._tick = 0
        self.collided = False
        self.last_clearance_m = math.inf

    @property
    def scenario(self) -> Scenario:
        """The scenario this task runs."""
        return self._scenario

    @property
    def static_map(self) -> StaticMap:
        """Known static geometry (walls and static obstacles)."""
        return self._static_map

    def initialize_episode(self, physics: NavigationPhysics) -> None:
        """Place robot and obstacles; draw this episode's obstacle motion and sensor noise."""
        s = self._scenario
        motion_rng, noise_rng = self._rng.spawn(2)
        self.schedule = MotionSchedule.from_scenario(s, motion_rng)
        self._noise = RangeNoise(s.noise, s.sensor.num_rays, s.sensor.max_range_m, self._num_ticks, noise_rng)
        physics.configure(s, self.schedule, self._static_map)
        physics.set_robot_pose(s.robot.start[0], s.robot.start[1], s.robot.start_heading_rad)
        physics.place_obstacles(0.0)
        physics.set_wheel_speeds(0.0, 0.0)
        physics.forward()
        physics.reset_clearance()
        self._tick = 0
        self.collided = False
        self.last_clearance_m = physics.footprint_clearance()

    def action_spec(self, physics: NavigationPhysics) -> specs.BoundedArray:
        """[v, omega] within the robot's speed and turn-rate limits."""
        r = self._scenario.robot
        return specs.BoundedArray(
            (2,),
            np.float64,
            minimum=[-r.max_speed_mps, -r.max_turn_rate_radps],
            maximum=[r.max_speed_mps, r.max_turn_rate_radps],
            name="v_omega",
        )

    def before_step(self, action, physics: NavigationPhysics) -> None:
        """Unicycle command to wheel speeds: w_l,r = (v -/+ omega L / 2) / r_wheel."""
        r = self._scenario.robot
        # min/max on floats: np.clip's result (NaN passes through either way) at a tenth of its cost
        v = min(max(float(action[0]), -r.max_speed_mps), r.max_speed_mps)
        w = min(max(float(action[1]), -r.max_turn_rate_radps), r.max_turn_rate_radps)
        physics.set_unicycle_command(v, w)

    def after_step(self, physics: NavigationPhysics) -> None:
        """Collect the clearance of the physics steps just taken."""
        self._tick += 1
        gap, collided = physics.take_clearance()
        self.last_clearance_m = gap
        self.collided = self.collided or collided

    def get_observation(self, physics: NavigationPhysics) -> collections.OrderedDict:
        """Noisy ranges with their hit mask, robot pose and velocity, and the goal."""
        ranges, hit = physics.rangefinder_ranges()
        ranges, hit = self._noise.apply(self._tick, ranges, hit)
        obs = collections.OrderedDict()
        obs["ranges"] = ranges
        obs["hit"] = hit.astype(np.float64)
        obs["pose"] = physics.robot_pose()
        obs["velocity"] = physics.robot_velocity()
        obs["goal"] = np.array(self._scenario.robot.goal, dtype=float)
        return obs

    def goal_distance(self, physics: NavigationPhysics) -> float:
        """Distance from the robot centre to the goal [m]."""
        x, y, _ = physics.robot_pose()
        gx, gy = self._scenario.robot.goal
        return math.hypot(gx - x, gy - y)

    def reached_goal(self, physics: NavigationPhysics) -> bool:
        """True once the robot centre is within the goal tolerance."""
        return self.goal_distance(physics) <= self._scenario.robot.goal_tolerance_m

    def get_reward(self, physics: NavigationPhysics) -> float:
        """+1 at the goal, -1 on collision, -0.01 otherwise."""
        if self.reached_goal(physics):
            return 1.0
        if self.collided:
            return -1.0
        return -0.01

    def get_termination(self, physics: NavigationPhysics):
        """Terminate (discount 0) at the goal, or at a collision when ``end_on_collision``."""
        if self.reached_goal(physics) or (self._end_on_collision and self.collided):
            return 0.0
        return None


def make_physics(scenario: Scenario) -> NavigationPhysics:
    """Compile the scenario's MJCF into a :class:`NavigationPhysics`."""
    root = build_mjcf(scenario)
    return NavigationPhysics.from_xml_string(root.to_xml_string(), root.get_assets())


def make_environment(scenario: Scenario, seed: int | None = None, end_on_collision: bool = True) -> control.Environment:
    """A ``dm_env`` environment for ``scenario``: one ``step`` is one control period.

    Args:
        scenario: the scenario to run.
        seed: seed of all episode randomness (obstacle motion, sensor noise); defaults to ``scenario.seed``.
        end_on_collision: end the episode at the first collision.
    """
    seed = scenario.seed if seed is None else seed
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    physics = make_physics(scenario)
    task = NavigationTask(scenario, rng, end_on_collision=end_on_collision)
    n_sub = int(round(scenario.control_period_s / scenario.physics_timestep_s))
    return control.Environment(physics, task, time_limit=scenario.duration_s, n_sub_steps=n_sub, flat_observation=False)
