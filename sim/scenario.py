"""Scenario files (TOML): schema as frozen dataclasses, validated on load.

Every error is a :class:`ScenarioError` whose message names the file, the field (as a dotted path such as
``moving_obstacles[1].motion.velocity``) and what was expected, so the CLI can print one line and exit.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

NOISE_KINDS = ("none", "white", "pink", "brown", "blue")
#: spectral exponent alpha of each noise kind (power ~ 1/f^alpha)
NOISE_ALPHA = {"white": 0.0, "pink": 1.0, "brown": 2.0, "blue": -1.0}

GENERATOR_KINDS = ("none", "crossing_flows", "mixed")

# Limits of physically meaningful values (a file outside them is refused on load, naming the field)
MAX_DURATION_S = 3600.0  # longest episode [s] (36,000 control ticks at 0.1 s)
MIN_PHYSICS_TIMESTEP_S = 1e-4  # below this a run takes hours for no accuracy gain [s]
MAX_PHYSICS_TIMESTEP_S = 0.01  # above this the wheel contacts and motors are unstable [s]
MAX_CONTROL_PERIOD_S = 1.0  # slowest control tick [s]
MAX_PHYSICS_STEPS = 2_000_000  # duration_s / physics_timestep_s at most (about 1 h of wall time)
MAX_COORDINATE_M = 1000.0  # every position and arena bound within +-1 km [m]
MAX_SPEED_MPS = 20.0  # fastest obstacle speed or velocity component [m/s]
MAX_RATE_RADPS = 20.0  # fastest turn or angular rate [rad/s]
MAX_SIGMA_M = 10.0  # largest range-noise sigma [m]
MAX_SEED = 2**63 - 1  # seeds are non-negative 64-bit integers
MAX_ANGLE_RAD = 1000.0  # headings, yaws and phases within +-1000 rad (beyond, float angles lose precision)
MIN_OBSTACLE_RADIUS_M = 0.05  # a thinner moving obstacle slips between the rangefinder's rays [m]
MIN_SIZE_M = 0.01  # smallest static half extent or radius [m]
DATA_DIR_ENV = "SDAENAV_DATA"  # folder of data a scenario names as ${SDAENAV_DATA}/... (e.g. eth_ucy/*.txt)
DATA_DIR_PLACEHOLDER = "${" + DATA_DIR_ENV + "}"
ROBOT_CLEARANCE_M = 0.3  # start and goal keep the robot footprint (0.265 m) plus a little out of static obstacles

MOTION_MODELS = (
    "constant_velocity",
    "unicycle",
    "circular",
    "random_acceleration",
    "stop_and_go",
    "trajectory",
    "eth_ucy",
)


class ScenarioError(ValueError):
    """A scenario file (or scenario value) that does not satisfy the schema."""


@dataclass(frozen=True)
class Arena:
    """Rectangular arena [m]; walls are placed on its border."""

    x_min: float = -2.0
    x_max: float = 14.0
    y_min: float = -2.0
    y_max: float = 12.0
    walls: bool = True


@dataclass(frozen=True)
class RobotSpec:
    """Robot start pose and goal.

    Attributes:
        start: start position (x, y) [m].
        start_heading_rad: start heading [rad].
        goal: goal position (x, y) [m].
        goal_tolerance_m: goal reached within this distance [m].
        max_speed_mps: forward speed limit [m/s].
        max_turn_rate_radps: turn-rate limit [rad/s].
    """

    start: tuple[float, float] = (0.0, 0.0)
    start_heading_rad: float = 0.0
    goal: tuple[float, float] = (10.0, 10.0)
    goal_tolerance_m: float = 0.3
    max_speed_mps: float = 1.0
    max_turn_rate_radps: float = 2.0


@dataclass(frozen=True)
class SensorSpec:
    """Rangefinder ring: ``num_rays`` rays evenly over 360 degrees, ray 0 along the robot's heading."""

    num_rays: int = 36
    max_range_m: float = 5.0


@dataclass(frozen=True)
class NoiseSpec:
    """Range noise.

    Attributes:
        kind: one of ``none, white, pink, brown, blue``.
        sigma_m: standard deviation of the range noise at zero range [m].
        sigma_per_m: growth of the standard deviation per metre of range [m/m].
        dropout_prob: probability that a ray returns nothing (a miss) at a tick.
    """

    kind: str = "none"
    sigma_m: float = 0.0
    sigma_per_m: float = 0.0
    dropout_prob: float = 0.0


@dataclass(frozen=True)
class StaticObstacleSpec:
    """A static obstacle: ``shape`` box (``size`` = half extents) or cylinder (``radius_m``)."""

    name: str
    shape: str
    center: tuple[float, float]
    size: tuple[float, float] = (0.5, 0.5)
    radius_m: float = 0.5
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class MotionSpec:
    """Motion model of a moving obstacle and its parameters (unused parameters keep their defaults).

    Attributes:
        model: one of ``constant_velocity, unicycle, circular, random_acceleration, stop_and_go, trajectory,
            eth_ucy``.
        start: start position (x, y) [m] (constant_velocity, unicycle, random_acceleration, stop_and_go).
        velocity: velocity (vx, vy) [m/s] (constant_velocity, stop_and_go; initial for random_acceleration).
        heading_rad: initial heading [rad] (unicycle).
        speed_mps: mean speed [m/s] (unicycle).
        speed_amplitude_mps: amplitude of the sinusoidal speed variation [m/s] (unicycle).
        speed_period_s: period of the speed variation [s] (unicycle).
        turn_rate_radps: mean turn rate [rad/s] (unicycle).
        turn_rate_amplitude_radps: amplitude of the sinusoidal turn-rate variation [rad/s] (unicycle).
        turn_rate_period_s: period of the turn-rate variation [s] (unicycle).
        center: circle centre (x, y) [m] (circular).
        circle_radius_m: circle radius [m] (circular).
        angular_speed_radps: angular speed on the circle [rad/s], sign gives the direction (circular).
        phase_rad: angle of the start point on the circle [rad] (circular).
        accel_sigma_mps2: standard deviation of the random acceleration [m/s^2] (random_acceleration).
        max_speed_mps: speed cap [m/s] (random_acceleration).
        go_s: duration of each moving phase [s] (stop_and_go).
        stop_s: duration of each stopped phase [s] (stop_and_go).
        file: trajectory file, relative to the scenario file (trajectory: CSV ``t,id,x,y``; eth_ucy: text).
        track_id: id of the trajectory in the file (trajectory, eth_ucy).
        frame_period_s: seconds per frame of an ETH/UCY file (0.4; 0.667 for biwi_eth) (eth_ucy).
        offset: shift added to replayed positions (x, y) [m] (trajectory, eth_ucy).
        time_offset_s: the replay starts this far into the recording [s] (trajectory, eth_ucy).
    """

    model: str
    start: tuple[float, float] = (0.0, 0.0)
    velocity: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0
    speed_mps: float = 0.5
    speed_amplitude_mps: float = 0.0
    speed_period_s: float = 10.0
    turn_rate_radps: float = 0.0
    turn_rate_amplitude_radps: float = 0.0
    turn_rate_period_s: float = 10.0
    center: tuple[float, float] = (0.0, 0.0)
    circle_radius_m: float = 1.0
    angular_speed_radps: float = 0.5
    phase_rad: float = 0.0
    accel_sigma_mps2: float = 0.3
    max_speed_mps: float = 1.2
    go_s: float = 3.0
    stop_s: float = 2.0
    file: str = ""
    track_id: int = 1
    frame_period_s: float = 0.4
    offset: tuple[float, float] = (0.0, 0.0)
    time_offset_s: float = 0.0


@dataclass(frozen=True)
class MovingObstacleSpec:
    """A moving obstacle: a cylinder of ``radius_m`` [m] following ``motion``."""

    name: str
    radius_m: float
    motion: MotionSpec


@dataclass(frozen=True)
class GeneratorSpec:
    """Seeded random obstacles (and, for ``mixed``, start, goal and static blocks) added at run time (``sim.generate``).

    Attributes:
        kind: ``crossing_flows`` (constant-velocity obstacles stream across the start-goal line from both sides),
            ``mixed`` (a random start and goal, obstacles with mixed motion models, sometimes static blocks) or
            ``none``.
        num_obstacles: how many obstacles to generate (for ``mixed``: the most).
        num_obstacles_min: the fewest obstacles ``mixed`` generates (the count is uniform in
            [num_obstacles_min, num_obstacles]).
        speed_min_mps: slowest obstacle speed [m/s].
        speed_max_mps: fastest obstacle speed [m/s].
        radius_min_m: smallest obstacle radius [m].
        radius_max_m: largest obstacle radius [m].
        keep_out_m: no obstacle starts, and no static block lies, closer than this to the robot's start or goal [m].
        static_prob: probability that a ``mixed`` scenario has static blocks.
        num_static_min: the fewest static blocks when there are any.
        num_static_max: the most static blocks.
        static_size_min_m: smallest half extent of a box, or radius of a cylinder [m].
        static_size_max_m: largest half extent of a box, or radius of a cylinder [m].
        start_goal_min_dist_m: ``mixed`` draws a start and a goal at least this far apart [m].
    """

    kind: str = "none"
    num_obstacles: int = 0
    num_obstacles_min: int = 0
    speed_min_mps: float = 0.3
    speed_max_mps: float = 1.0
    radius_min_m: float = 0.25
    radius_max_m: float = 0.4
    keep_out_m: float = 2.0
    static_prob: float = 0.0
    num_static_min: int = 1
    num_static_max: int = 4
    static_size_min_m: float = 0.3
    static_size_max_m: float = 1.0
    start_goal_min_dist_m: float = 8.0


@dataclass(frozen=True)
class ComponentSpec:
    """A component chosen by name with its settings (estimator, planner)."""

    name: str
    settings: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Scenario:
    """A complete episode description.

    Attributes:
        name: short identifier.
        description: one line for ``sdaenav scenarios``.
        duration_s: episode length [s].
        control_period_s: time between control ticks [s].
        physics_timestep_s: MuJoCo timestep [s].
        seed: default seed (the CLI's ``--seed`` overrides it).
        arena, robot, sensor, noise, generator: see their classes.
        static_obstacles, moving_obstacles: obstacle lists.
        estimator, planner: components chosen by name.
        source: file the scenario was read from (for relative paths and messages).
    """

    name: str
    description: str = ""
    duration_s: float = 30.0
    control_period_s: float = 0.1
    physics_timestep_s: float = 0.002
    seed: int = 0
    arena: Arena = field(default_factory=Arena)
    robot: RobotSpec = field(default_factory=RobotSpec)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    generator: GeneratorSpec = field(default_factory=GeneratorSpec)
    static_obstacles: tuple[StaticObstacleSpec, ...] = ()
    moving_obstacles: tuple[MovingObstacleSpec, ...] = ()
    estimator: ComponentSpec = field(default_factory=lambda: ComponentSpec("ground-truth"))
    planner: ComponentSpec = field(default_factory=lambda: ComponentSpec("go-to-goal"))
    source: str = ""

    def with_overrides(self, **changes: Any) -> Scenario:
        """Copy with top-level fields replaced (re-validated)."""
        out = replace(self, **changes)
        validate_scenario(out)
        return out

    def resolve_path(self, relative: str) -> Path:
        """Resolve a path written in the scenario file: ``${SDAENAV_DATA}`` expanded, then relative to the file.

        The placeholder stays as it is when the variable is unset, so the file is missing (and validation says why).
        """
        text = str(relative)
        root = os.environ.get(DATA_DIR_ENV)
        if DATA_DIR_PLACEHOLDER in text and root:
            text = text.replace(DATA_DIR_PLACEHOLDER, root)
        p = Path(text)
        if p.is_absolute() or not self.source:
            return p
        return Path(self.source).parent / p


# ---------------------------------------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------------------------------------

_NESTED = {
    "arena": Arena,
    "robot": RobotSpec,
    "sensor": SensorSpec,
    "noise": NoiseSpec,
    "generator": GeneratorSpec,
}


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters (a 400-digit integer stays readable)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _fail(where: str, path: str, expected: str, got: Any = None) -> ScenarioError:
    got_txt = "" if got is None else f", got {_short(got)}"
    return ScenarioError(f"{where}: field '{path}': expected {expected}{got_txt}")


def _finite(value: int | float) -> bool:
    """A finite number that converts to float (a huge integer would raise ``OverflowError``)."""
    return abs(value) <= 1e300 and math.isfinite(value)


def _coerce(value: Any, annotation: str, where: str, path: str) -> Any:
    """Convert a TOML value to the dataclass field type named by ``annotation``."""
    if annotation == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _fail(where, path, "a number", value)
        if not _finite(value):
            raise _fail(where, path, "a finite number", value)
        return float(value)
    if annotation == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(where, path, "an integer", value)
        return int(value)
    if annotation == "str":
        if not isinstance(value, str):
            raise _fail(where, path, "a string", value)
        return value
    if annotation == "bool":
        if not isinstance(value, bool):
            raise _fail(where, path, "true or false", value)
        return value
    if annotation == "tuple[float, float]":
        return _coerce_pair(value, where, path)
    raise AssertionError(f"unsupported annotation {annotation}")


def _coerce_pair(value: Any, where: str, path: str) -> tuple[float, float]:
    """A TOML array of two finite numbers as an (x, y) tuple."""
    if (
        not isinstance(value, list)
        or len(value) != 2
        or any(isinstance(v, bool) or not isinstance(v, int | float) for v in value)
    ):
        raise _fail(where, path, "a pair of numbers [x, y]", value)
    if not all(_finite(v) for v in value):
        raise _fail(where, path, "a pair of finite numbers [x, y]", value)
    return (float(value[0]), float(value[1]))


def _build(cls: type, table: Any, where: str, path: str, skip: tuple[str, ...] = ()) -> Any:
    """Build dataclass ``cls`` from a TOML table, rejecting unknown keys and wrong types."""
    if not isinstance(table, dict):
        raise _fail(where, path, "a table", table)
    known = {f.name: f for f in fields(cls) if f.name not in skip}
    unknown = sorted(set(table) - set(known))
    if unknown:
        prefix = f"{path}." if path else ""
        raise _fail(where, prefix + unknown[0], f"one of the fields {', '.join(sorted(known))}")
    kwargs = {}
    for name, value in table.items():
        sub = f"{path}.{name}" if path else name
        kwargs[name] = _coerce(value, str(known[name].type), where, sub)
    try:
        return cls(**kwargs)
    except TypeError:
        missing = [
            f.name
            for f in fields(cls)
            if f.name not in kwargs and f.name not in skip and f.default is MISSING and f.default_factory is MISSING
        ]
        raise _fail(where, f"{path}.{missing[0]}" if missing else path, "a value (required)") from None


def _component(table: Any, where: str, path: str, default: str) -> ComponentSpec:
    if table is None:
        return ComponentSpec(default)
    if not isinstance(table, dict):
        raise _fail(where, path, "a table with 'name' and optional settings", table)
    name = table.get("name", default)
    if not isinstance(name, str):
        raise _fail(where, f"{path}.name", "a string", name)
    return ComponentSpec(name, {k: v for k, v in table.items() if k != "name"})


def scenario_from_dict(data: dict[str, Any], where: str = "<scenario>") -> Scenario:
    """Build and validate a :class:`Scenario` from a parsed TOML document."""
    top_skip = (
        "arena", "robot", "sensor", "noise", "generator", "static_obstacles", "moving_obstacles",
        "estimator", "planner", "source",
    )  # fmt: skip
    flat = {k: v for k, v in data.items() if k not in top_skip}
    if "source" in data:
        raise _fail(where, "source", "no such field in a file (it is set on load)")
    base = _build(Scenario, flat, where, "", skip=top_skip)
    nested = {key: _build(cls, data.get(key, {}), where, key) for key, cls in _NESTED.items()}

    statics = data.get("static_obstacles", [])
    if not isinstance(statics, list):
        raise _fail(where, "static_obstacles", "an array of tables [[static_obstacles]]", statics)
    static_specs = tuple(_build(StaticObstacleSpec, s, where, f"static_obstacles[{i}]") for i, s in enumerate(statics))

    movers = data.get("moving_obstacles", [])
    if not isinstance(movers, list):
        raise _fail(where, "moving_obstacles", "an array of tables [[moving_obstacles]]", movers)
    moving_specs = []
    for i, m in enumerate(movers):
        path = f"moving_obstacles[{i}]"
        if not isinstance(m, dict):
            raise _fail(where, path, "a table", m)
        if "motion" not in m:
            raise _fail(where, f"{path}.motion", "a [moving_obstacles.motion] table (required)")
        motion = _build(MotionSpec, m["motion"], where, f"{path}.motion")
        rest = {k: v for k, v in m.items() if k != "motion"}
        extra = sorted(set(rest) - {"name", "radius_m"})
        if extra:
            raise _fail(where, f"{path}.{extra[0]}", "one of the fields motion, name, radius_m")
        for key in ("name", "radius_m"):
            if key not in rest:
                raise _fail(where, f"{path}.{key}", "a value (required)")
        moving_specs.append(
            MovingObstacleSpec(
                name=_coerce(rest["name"], "str", where, f"{path}.name"),
                radius_m=_coerce(rest["radius_m"], "float", where, f"{path}.radius_m"),
                motion=motion,
            )
        )

    scenario = replace(
        base,
        **nested,
        static_obstacles=static_specs,
        moving_obstacles=tuple(moving_specs),
        estimator=_component(data.get("estimator"), where, "estimator", "ground-truth"),
        planner=_component(data.get("planner"), where, "planner", "go-to-goal"),
        source=where,
    )
    validate_scenario(scenario)
    validate_motion_files(scenario)
    _validate_components(scenario, where)
    return scenario


def _validate_components(s: Scenario, where: str) -> None:
    """The ``[estimator]`` and ``[planner]`` tables name registered components with plain finite settings."""
    from estimation.registry import estimator_names
    from planning.registry import planner_names

    validate_component_settings(s.estimator, estimator_names(), where, "estimator")
    validate_component_settings(s.planner, planner_names(), where, "planner")


def read_scenario_data(path: str | Path) -> dict[str, Any]:
    """The parsed TOML document of a scenario file; a missing or unreadable file raises :class:`ScenarioError`."""
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise ScenarioError(f"{where}: no such scenario file")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{where}: not a UTF-8 text file") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; every problem raises :class:`ScenarioError` naming file and field.

    With overrides, a generator expanded and a shipped scenario found by name: :func:`sim.config.resolve_scenario`.
    """
    return scenario_from_dict(read_scenario_data(path), str(Path(path)))


# ---------------------------------------------------------------------------------------------------------
# Validation of values (types were checked while parsing)
# ---------------------------------------------------------------------------------------------------------


def _check(ok: bool, where: str, path: str, expected: str, got: Any = None) -> None:
    if not ok:
        raise _fail(where, path, expected, got)


def _inside(a: Arena, xy: tuple[float, float]) -> bool:
    return a.x_min <= xy[0] <= a.x_max and a.y_min <= xy[1] <= a.y_max


def validate_scenario(s: Scenario) -> None:
    """Check values and cross-field rules; raise :class:`ScenarioError` on the first violation."""
    w = s.source or "<scenario>"
    _check(bool(s.name.strip()), w, "name", "a non-empty string", s.name)
    _check(0 <= s.seed <= MAX_SEED, w, "seed", f"an integer in [0, {MAX_SEED}]", s.seed)
    _validate_timing(s, w)
    _validate_arena_and_robot(s, w)
    _check(1 <= s.sensor.num_rays <= 2048, w, "sensor.num_rays", "an integer in [1, 2048]", s.sensor.num_rays)
    _check(0.5 <= s.sensor.max_range_m <= 100.0, w, "sensor.max_range_m", "a range in [0.5, 100] m",
           s.sensor.max_range_m)  # fmt: skip
    n = s.noise
    _check(n.kind in NOISE_KINDS, w, "noise.kind", f"one of {', '.join(NOISE_KINDS)}", n.kind)
    _check(0 <= n.sigma_m <= MAX_SIGMA_M, w, "noise.sigma_m", f"a sigma in [0, {MAX_SIGMA_M:g}] m", n.sigma_m)
    _check(0 <= n.sigma_per_m <= 1.0, w, "noise.sigma_per_m", "a growth in [0, 1] m/m", n.sigma_per_m)
    _check(0 <= n.dropout_prob < 1, w, "noise.dropout_prob", "a probability in [0, 1)", n.dropout_prob)
    _validate_generator(s.generator, s.arena, w)
    names: set[str] = set()
    for i, o in enumerate(s.static_obstacles):
        _validate_static(o, s.arena, names, w, f"static_obstacles[{i}]")
    _validate_clear_of_statics(s, w)
    for i, m in enumerate(s.moving_obstacles):
        p = f"moving_obstacles[{i}]"
        _check(bool(m.name) and m.name not in names, w, f"{p}.name", "a unique non-empty name", m.name)
        names.add(m.name)
        _check(MIN_OBSTACLE_RADIUS_M <= m.radius_m <= 2.0, w, f"{p}.radius_m",
               f"a radius in [{MIN_OBSTACLE_RADIUS_M}, 2] m", m.radius_m)  # fmt: skip
        _validate_motion(m.motion, s, m.radius_m, w, f"{p}.motion")


def _validate_timing(s: Scenario, w: str) -> None:
    """Duration, physics timestep and control period: positive, physically meaningful, and a bounded run."""
    _check(0 < s.duration_s <= MAX_DURATION_S, w, "duration_s", f"a positive duration of at most {MAX_DURATION_S:g} s",
           s.duration_s)  # fmt: skip
    _check(s.duration_s >= s.control_period_s, w, "duration_s", "a duration of at least one control_period_s",
           s.duration_s)  # fmt: skip
    dt = s.physics_timestep_s
    _check(MIN_PHYSICS_TIMESTEP_S <= dt <= MAX_PHYSICS_TIMESTEP_S, w, "physics_timestep_s",
           f"a timestep in [{MIN_PHYSICS_TIMESTEP_S:g}, {MAX_PHYSICS_TIMESTEP_S:g}] s", dt)  # fmt: skip
    _check(dt <= s.control_period_s <= MAX_CONTROL_PERIOD_S, w, "control_period_s",
           f"a period in [physics_timestep_s, {MAX_CONTROL_PERIOD_S:g}] s", s.control_period_s)  # fmt: skip
    ratio = s.control_period_s / dt
    _check(
        abs(ratio - round(ratio)) < 1e-6,
        w, "control_period_s", "an integer multiple of physics_timestep_s", s.control_period_s,
    )  # fmt: skip
    steps = s.duration_s / dt
    _check(steps <= MAX_PHYSICS_STEPS, w, "duration_s",
           f"at most {MAX_PHYSICS_STEPS:,} physics steps (duration_s / physics_timestep_s = {steps:,.0f})",
           s.duration_s)  # fmt: skip


def _validate_arena_and_robot(s: Scenario, w: str) -> None:
    """Arena bounds, and the robot's start, goal and limits inside it."""
    a = s.arena
    for key in ("x_min", "x_max", "y_min", "y_max"):
        value = getattr(a, key)
        _check(abs(value) <= MAX_COORDINATE_M, w, f"arena.{key}", f"a coordinate within +-{MAX_COORDINATE_M:g} m",
               value)  # fmt: skip
    _check(a.x_max - a.x_min >= 1.0, w, "arena.x_max", "x_max at least 1 m above x_min", a.x_max)
    _check(a.y_max - a.y_min >= 1.0, w, "arena.y_max", "y_max at least 1 m above y_min", a.y_max)
    r = s.robot
    _check(_inside(a, r.start), w, "robot.start", "a point inside the arena", list(r.start))
    _check(_inside(a, r.goal), w, "robot.goal", "a point inside the arena", list(r.goal))
    _check(0.01 <= r.goal_tolerance_m <= 5.0, w, "robot.goal_tolerance_m", "a distance in [0.01, 5] m",
           r.goal_tolerance_m)  # fmt: skip
    _check(0.01 <= r.max_speed_mps <= 2.0, w, "robot.max_speed_mps", "a speed in [0.01, 2] m/s", r.max_speed_mps)
    _check(0.01 <= r.max_turn_rate_radps <= MAX_RATE_RADPS, w, "robot.max_turn_rate_radps",
           f"a rate in [0.01, {MAX_RATE_RADPS:g}] rad/s", r.max_turn_rate_radps)  # fmt: skip
    _check(abs(r.start_heading_rad) <= MAX_ANGLE_RAD, w, "robot.start_heading_rad",
           f"an angle within +-{MAX_ANGLE_RAD:g} rad", r.start_heading_rad)  # fmt: skip
    margin = 0.35  # the robot footprint (0.265 m) plus a little room, from every wall [m]
    for key, xy in (("robot.start", r.start), ("robot.goal", r.goal)):
        ok = a.x_min + margin <= xy[0] <= a.x_max - margin and a.y_min + margin <= xy[1] <= a.y_max - margin
        _check(ok, w, key, f"a point at least {margin} m inside the arena walls", list(xy))


def _validate_static(o: StaticObstacleSpec, a: Arena, names: set[str], w: str, p: str) -> None:
    """One static obstacle: shape, unique name, centre in the arena, positive size no larger than the arena."""
    _check(o.shape in ("box", "cylinder"), w, f"{p}.shape", "'box' or 'cylinder'", o.shape)
    _check(bool(o.name) and o.name not in names, w, f"{p}.name", "a unique non-empty name", o.name)
    names.add(o.name)
    _check(_inside(a, o.center), w, f"{p}.center", "a point inside the arena", list(o.center))
    _check(abs(o.yaw_rad) <= MAX_ANGLE_RAD, w, f"{p}.yaw_rad", f"an angle within +-{MAX_ANGLE_RAD:g} rad", o.yaw_rad)
    span = max(a.x_max - a.x_min, a.y_max - a.y_min)
    if o.shape == "box":
        _check(MIN_SIZE_M <= min(o.size) and max(o.size) <= span, w, f"{p}.size",
               f"half extents in [{MIN_SIZE_M}, {span:g}] m", list(o.size))  # fmt: skip
    else:
        _check(MIN_SIZE_M <= o.radius_m <= span, w, f"{p}.radius_m", f"a radius in [{MIN_SIZE_M}, {span:g}] m",
               o.radius_m)  # fmt: skip


def static_distance_m(o: StaticObstacleSpec, xy: tuple[float, float]) -> float:
    """Distance from the point ``xy`` to the static obstacle ``o`` [m] (0 inside it).

    Box: the point in the box frame (rotated by -yaw), then the norm of its excess over the half extents.
    """
    dx, dy = xy[0] - o.center[0], xy[1] - o.center[1]
    if o.shape == "cylinder":
        return max(0.0, math.hypot(dx, dy) - o.radius_m)
    c, s = math.cos(o.yaw_rad), math.sin(o.yaw_rad)
    u, v = c * dx + s * dy, -s * dx + c * dy
    return math.hypot(max(0.0, abs(u) - o.size[0]), max(0.0, abs(v) - o.size[1]))


def _validate_clear_of_statics(s: Scenario, w: str) -> None:
    """The robot's start and goal leave its footprint out of every static obstacle."""
    for key, xy in (("robot.start", s.robot.start), ("robot.goal", s.robot.goal)):
        for i, o in enumerate(s.static_obstacles):
            _check(static_distance_m(o, xy) >= ROBOT_CLEARANCE_M, w, key,
                   f"a point at least {ROBOT_CLEARANCE_M} m from static_obstacles[{i}] ({o.name!r})",
                   list(xy))  # fmt: skip


def _validate_generator(g: GeneratorSpec, a: Arena, w: str) -> None:
    """Values of the ``[generator]`` table (``start_goal_min_dist_m`` must fit in the arena for ``mixed``)."""
    _check(g.kind in GENERATOR_KINDS, w, "generator.kind", f"one of {', '.join(GENERATOR_KINDS)}", g.kind)
    _check(0 <= g.num_obstacles <= 200, w, "generator.num_obstacles", "an integer in [0, 200]", g.num_obstacles)
    _check(0 <= g.num_obstacles_min <= g.num_obstacles, w, "generator.num_obstacles_min",
           "an integer in [0, num_obstacles]", g.num_obstacles_min)  # fmt: skip
    _check(0 < g.speed_min_mps <= g.speed_max_mps, w, "generator.speed_max_mps", "speeds 0 < min <= max [m/s]",
           g.speed_max_mps)  # fmt: skip
    _check(MIN_OBSTACLE_RADIUS_M <= g.radius_min_m <= g.radius_max_m <= 2.0, w, "generator.radius_max_m",
           f"radii {MIN_OBSTACLE_RADIUS_M} <= min <= max <= 2 m", g.radius_max_m)  # fmt: skip
    half_diagonal = 0.5 * math.hypot(a.x_max - a.x_min, a.y_max - a.y_min)
    _check(0 <= g.keep_out_m <= half_diagonal, w, "generator.keep_out_m",
           f"a distance in [0, {half_diagonal:.1f}] m (half the arena's diagonal)", g.keep_out_m)  # fmt: skip
    _check(0.0 <= g.static_prob <= 1.0, w, "generator.static_prob", "a probability in [0, 1]", g.static_prob)
    _check(0 <= g.num_static_min <= g.num_static_max <= 20, w, "generator.num_static_max",
           "counts 0 <= num_static_min <= num_static_max <= 20", g.num_static_max)  # fmt: skip
    _check(MIN_SIZE_M <= g.static_size_min_m <= g.static_size_max_m <= 5.0, w, "generator.static_size_max_m",
           f"sizes {MIN_SIZE_M} <= min <= max <= 5 m", g.static_size_max_m)  # fmt: skip
    if g.kind == "mixed":
        # start and goal are drawn 1 m inside the walls (sim.generate.START_GOAL_WALL_MARGIN_M)
        span = math.hypot(a.x_max - a.x_min - 2.0, a.y_max - a.y_min - 2.0)
        _check(0 <= g.start_goal_min_dist_m < 0.9 * span, w, "generator.start_goal_min_dist_m",
               f"a distance in [0, {0.9 * span:.1f}) m (90% of the arena's diagonal 1 m inside the walls)",
               g.start_goal_min_dist_m)  # fmt: skip


def _validate_motion(mo: MotionSpec, s: Scenario, radius_m: float, w: str, p: str) -> None:
    """Values of one obstacle's motion: the model's own parameters, speeds and rates bounded, positions in reach."""
    _check(mo.model in MOTION_MODELS, w, f"{p}.model", f"one of {', '.join(MOTION_MODELS)}", mo.model)
    for key in ("start", "center", "offset"):
        xy = getattr(mo, key)
        _check(max(abs(xy[0]), abs(xy[1])) <= MAX_COORDINATE_M, w, f"{p}.{key}",
               f"coordinates within +-{MAX_COORDINATE_M:g} m", list(xy))  # fmt: skip
    _check(max(abs(mo.velocity[0]), abs(mo.velocity[1])) <= MAX_SPEED_MPS, w, f"{p}.velocity",
           f"components within +-{MAX_SPEED_MPS:g} m/s", list(mo.velocity))  # fmt: skip
    for key in ("speed_mps", "speed_amplitude_mps", "max_speed_mps"):
        _check(abs(getattr(mo, key)) <= MAX_SPEED_MPS, w, f"{p}.{key}", f"a speed within +-{MAX_SPEED_MPS:g} m/s",
               getattr(mo, key))  # fmt: skip
    for key in ("heading_rad", "phase_rad"):
        _check(abs(getattr(mo, key)) <= MAX_ANGLE_RAD, w, f"{p}.{key}", f"an angle within +-{MAX_ANGLE_RAD:g} rad",
               getattr(mo, key))  # fmt: skip
    for key in ("turn_rate_radps", "turn_rate_amplitude_radps", "angular_speed_radps"):
        _check(abs(getattr(mo, key)) <= MAX_RATE_RADPS, w, f"{p}.{key}", f"a rate within +-{MAX_RATE_RADPS:g} rad/s",
               getattr(mo, key))  # fmt: skip
    if mo.model == "unicycle":
        _check(mo.speed_period_s > 0, w, f"{p}.speed_period_s", "a positive period [s]", mo.speed_period_s)
        _check(mo.turn_rate_period_s > 0, w, f"{p}.turn_rate_period_s", "a positive period [s]",
               mo.turn_rate_period_s)  # fmt: skip
    elif mo.model == "circular":
        _check(0 < mo.circle_radius_m <= MAX_COORDINATE_M, w, f"{p}.circle_radius_m", "a positive radius [m]",
               mo.circle_radius_m)  # fmt: skip
    elif mo.model == "random_acceleration":
        _validate_random_acceleration(mo, s.arena, radius_m, w, p)
    elif mo.model == "stop_and_go":
        _check(mo.go_s > 0, w, f"{p}.go_s", "a positive duration [s]", mo.go_s)
        _check(mo.stop_s >= 0, w, f"{p}.stop_s", "a non-negative duration [s]", mo.stop_s)
    elif mo.model in ("trajectory", "eth_ucy"):
        _check(bool(mo.file), w, f"{p}.file", "a path to a trajectory file")
        _check(s.resolve_path(mo.file).is_file(), w, f"{p}.file", _existing_file_hint(mo.file), mo.file)
        _check(0 <= mo.time_offset_s <= 1e6, w, f"{p}.time_offset_s", "a time in [0, 1e6] s", mo.time_offset_s)
        if mo.model == "eth_ucy":
            _check(0 < mo.frame_period_s <= 60.0, w, f"{p}.frame_period_s", "a period in (0, 60] s",
                   mo.frame_period_s)  # fmt: skip


def _existing_file_hint(file: str) -> str:
    """What a missing data file should be; for ``${SDAENAV_DATA}`` paths, how to point the variable at the data."""
    if DATA_DIR_PLACEHOLDER not in file:
        return "an existing file"
    root = os.environ.get(DATA_DIR_ENV)
    where = f"(now {root!r})" if root else "(unset)"
    return (f"an existing file: set {DATA_DIR_ENV} {where} to the folder that holds eth_ucy/ (the ETH/UCY "
            "pedestrian data, not part of this project; `make` sets it to ../shared/data)")  # fmt: skip


def _validate_random_acceleration(mo: MotionSpec, a: Arena, radius_m: float, w: str, p: str) -> None:
    """Random acceleration: sigma and speed cap, and (with walls) a start inside the walls, where it reflects."""
    _check(0 <= mo.accel_sigma_mps2 <= 100.0, w, f"{p}.accel_sigma_mps2", "a sigma in [0, 100] m/s^2",
           mo.accel_sigma_mps2)  # fmt: skip
    _check(mo.max_speed_mps > 0, w, f"{p}.max_speed_mps", "a positive speed [m/s]", mo.max_speed_mps)
    if a.walls:
        x, y = mo.start
        ok = a.x_min + radius_m <= x <= a.x_max - radius_m and a.y_min + radius_m <= y <= a.y_max - radius_m
        _check(ok, w, f"{p}.start", "a point inside the arena walls (inset by the radius)", list(mo.start))


def validate_motion_files(s: Scenario) -> None:
    """Read every file a motion replays, as the episode will: a bad file or a missing track id is an error.

    The message names the scenario file and the field, then the data file and its line (the reader's words).
    """
    from sim.motion import read_eth_ucy, read_trajectory_csv  # here: sim.motion imports this module

    w = s.source or "<scenario>"
    for i, m in enumerate(s.moving_obstacles):
        mo, p = m.motion, f"moving_obstacles[{i}].motion"
        if mo.model not in ("trajectory", "eth_ucy"):
            continue
        path = s.resolve_path(mo.file)
        try:
            tracks = read_trajectory_csv(path) if mo.model == "trajectory" else read_eth_ucy(path, mo.frame_period_s)
        except ValueError as exc:
            raise ScenarioError(f"{w}: field '{p}.file': {exc}") from None
        known = ", ".join(str(k) for k in list(tracks)[:10]) + (", ..." if len(tracks) > 10 else "")
        _check(mo.track_id in tracks, w, f"{p}.track_id", f"an id in {mo.file} ({known})", mo.track_id)


def validate_component_settings(table: ComponentSpec, known_names: list[str], w: str, path: str) -> None:
    """A ``[planner]`` / ``[estimator]`` table: a registered name, and settings of plain finite values.

    Whether each setting is one the component takes, of the right type, is checked when it is built (the factory
    registry and the settings dataclass name the setting); here a value that no component could use is refused.
    """
    _check(table.name in known_names, w, f"{path}.name", f"one of {', '.join(known_names)}", table.name)
    for key, value in table.settings.items():
        _check_plain_value(value, w, f"{path}.{key}")


def _check_plain_value(value: Any, w: str, path: str) -> None:
    """A setting value: a finite number, string, bool, or a list / table of those."""
    if isinstance(value, dict):
        for key, item in value.items():
            _check_plain_value(item, w, f"{path}.{key}")
    elif isinstance(value, list):
        for k, item in enumerate(value):
            _check_plain_value(item, w, f"{path}[{k}]")
    elif isinstance(value, float):
        _check(math.isfinite(value), w, path, "a finite number", value)
    elif isinstance(value, int) and not isinstance(value, bool):
        _check(abs(value) <= 2**63, w, path, "an integer within 64 bits", value)
    else:
        _check(isinstance(value, str | bool), w, path, "a number, string, true/false, or an array of them", value)
