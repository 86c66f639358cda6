"""Kinematic motion models of the moving obstacles, and the schedule the MuJoCo Physics reads every step.

Every model answers ``state(t_s) -> (position (2,) [m], velocity (2,) [m/s])`` for any ``t_s >= 0`` (earlier
times are clamped to 0: before the episode an obstacle waits at its start). Models are deterministic given the
generator injected at construction; only ``random_acceleration`` draws from it.

- ``constant_velocity``: the paper's linear path, eq. 4: p(t) = p(0) + v t.
- ``unicycle``: x' = v cos th, y' = v sin th, th' = w with sinusoidal v(t) and w(t), integrated on a fine grid
  (th in closed form, x and y by Simpson's rule) and read back by cubic Hermite interpolation.
- ``circular``: p(t) = c + R [cos(phase + w t), sin(phase + w t)].
- ``random_acceleration``: discrete white acceleration (Bar-Shalom's DWNA: constant over each hold interval,
  independent between intervals, sigma per axis), speed capped, reflected at the walls inset by the radius.
- ``stop_and_go``: moves with ``velocity`` for ``go_s``, stands for ``stop_s``, repeats.
- ``trajectory`` / ``eth_ucy``: replay of a recorded track, linearly interpolated; outside the recording the
  obstacle holds the end position with zero velocity.

Gridded models (unicycle, random acceleration) precompute the episode duration plus a margin and extend their
grid deterministically, in fixed-size chunks, if asked about later times, so the answer for a time never
depends on what was asked before.
"""

from __future__ import annotations

import abc
import io
import math
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from estimation.interfaces import ObstacleTruth
from planning.geometry import StaticMap
from sim.scenario import Arena, MotionSpec, Scenario

GRID_DT_S = 0.01  # step of the integration grid of the gridded models [s]
CHUNK_STEPS = 1000  # gridded models grow in chunks of this many steps (10 s at GRID_DT_S)
HORIZON_MARGIN_S = 5.0  # precompute this far beyond the episode duration [s]
ETH_UCY_FRAME_ID_STEP = 10  # consecutive frame ids of one ETH/UCY track differ by 10: one row = one frame period
MAX_SCHEDULE_ROWS = 50_000  # the schedule table never has more rows than this (memory bound)

Tracks = dict[int, tuple[np.ndarray, np.ndarray]]


def _as_times(times_s: np.ndarray | float) -> np.ndarray:
    """Times as a 1-D float array, clamped to t >= 0."""
    t = np.atleast_1d(np.asarray(times_s, dtype=float))
    if t.ndim != 1:
        raise ValueError(f"times must be a scalar or a 1-D array, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("times must be finite")
    return np.maximum(t, 0.0)


class ObstacleMotion(abc.ABC):
    """Base class of every obstacle motion model: position and velocity as functions of time."""

    @abc.abstractmethod
    def states(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (T, 2) [m] and velocities (T, 2) [m/s] at the times (T,) [s] (negative times clamped to 0)."""

    def state(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position (2,) [m] and velocity (2,) [m/s] at time ``t_s`` [s]."""
        pos, vel = self.states(np.array([t_s], dtype=float))
        return pos[0], vel[0]


# ---------------------------------------------------------------------------------------------------------
# Closed-form models
# ---------------------------------------------------------------------------------------------------------


class ConstantVelocityMotion(ObstacleMotion):
    """Linear path of the paper, eq. 4: p(t) = p(t0) + v(t0) (t - t0), with t0 = 0."""

    def __init__(self, start_m: tuple[float, float], velocity_mps: tuple[float, float]) -> None:
        self.start_m = np.asarray(start_m, dtype=float)
        self.velocity_mps = np.asarray(velocity_mps, dtype=float)

    def states(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p(t) = p0 + v t; v(t) = v."""
        t = _as_times(times_s)
        pos = self.start_m[None, :] + t[:, None] * self.velocity_mps[None, :]
        return pos, np.broadcast_to(self.velocity_mps, pos.shape).copy()


class CircularMotion(ObstacleMotion):
    """Uniform circular motion: p(t) = c + R [cos(phi(t)), sin(phi(t))], phi(t) = phase + w t."""

    def __init__(self, center_m: tuple[float, float], radius_m: float, angular_speed_radps: float, phase_rad: float):
        if radius_m <= 0:
            raise ValueError(f"circle radius must be positive, got {radius_m}")
        self.center_m = np.asarray(center_m, dtype=float)
        self.radius_m = float(radius_m)
        self.angular_speed_radps = float(angular_speed_radps)
        self.phase_rad = float(phase_rad)

    def states(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """P = c + R (cos phi, sin phi); v = R w (-sin phi, cos phi)."""
        t = _as_times(times_s)
        phi = self.phase_rad + self.angular_speed_radps * t
        c, s = np.cos(phi), np.sin(phi)
        pos = self.center_m[None, :] + self.radius_m * np.stack([c, s], axis=1)
        vel = (self.radius_m * self.angular_speed_radps) * np.stack([-s, c], axis=1)
        return pos, vel


class StopAndGoMotion(ObstacleMotion):
    """Moves with ``velocity`` for ``go_s``, stands still for ``stop_s``, and repeats (moving from t = 0)."""

    def __init__(self, start_m: tuple[float, float], velocity_mps: tuple[float, float], go_s: float, stop_s: float):
        if go_s <= 0 or stop_s < 0:
            raise ValueError(f"stop_and_go needs go_s > 0 and stop_s >= 0, got {go_s}, {stop_s}")
        self.start_m = np.asarray(start_m, dtype=float)
        self.velocity_mps = np.asarray(velocity_mps, dtype=float)
        self.go_s = float(go_s)
        self.stop_s = float(stop_s)

    def states(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Moving time up to t: n go_s + min(t - n T, go_s) with T = go_s + stop_s, n = floor(t / T)."""
        t = _as_times(times_s)
        cycle = self.go_s + self.stop_s
        n = np.floor(t / cycle)
        into = t - n * cycle
        moving_time = n * self.go_s + np.minimum(into, self.go_s)
        pos = self.start_m[None, :] + moving_time[:, None] * self.velocity_mps[None, :]
        vel = np.where((into < self.go_s)[:, None], self.velocity_mps[None, :], 0.0)
        return pos, vel


# ---------------------------------------------------------------------------------------------------------
# Gridded models: precomputed on a uniform grid, read back by cubic Hermite interpolation
# ---------------------------------------------------------------------------------------------------------


def hermite_states(
    grid_pos: np.ndarray, grid_vel: np.ndarray, dt_s: float, times_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite interpolation of a uniform grid of positions and velocities (grid starts at t = 0).

    With s = (t - t_k) / dt in [0, 1): p = h00 p_k + h10 dt v_k + h01 p_k+1 + h11 dt v_k+1 and v = dp/dt, so the
    velocity is exactly the derivative of the interpolated position (exact for piecewise-quadratic motion).
    """
    u = times_s / dt_s
    k = np.clip(np.floor(u).astype(int), 0, len(grid_pos) - 2)
    s = (u - k)[:, None]
    p0, p1, v0, v1 = grid_pos[k], grid_pos[k + 1], grid_vel[k] * dt_s, grid_vel[k + 1] * dt_s
    s2, s3 = s * s, s * s * s
    pos = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * v0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * v1
    dpos_ds = (6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * v0 + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * v1
    return pos, dpos_ds / dt_s


def linear_states(grid_pos: np.ndarray, dt_s: float, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of a uniform grid of positions (grid starts at t = 0); velocity of the segment.

    The segment [t_k, t_k+1) gives v = (p_k+1 - p_k) / dt, the exact derivative of the interpolated position.
    """
    u = times_s / dt_s
    k = np.clip(np.floor(u).astype(int), 0, len(grid_pos) - 2)
    seg = grid_pos[k + 1] - grid_pos[k]
    return grid_pos[k] + (u - k)[:, None] * seg, seg / dt_s


class GriddedMotion(ObstacleMotion):
    """A motion integrated forward on a uniform grid of ``dt_s``; grows in chunks of ``CHUNK_STEPS`` on demand.

    Read back by cubic Hermite interpolation of positions and velocities (``hermite = True``, smooth motions) or
    by linear interpolation of positions with the segment's velocity (``hermite = False``).
    """

    hermite: bool = True

    def __init__(self, horizon_s: float, dt_s: float = GRID_DT_S) -> None:
        self.dt_s = float(dt_s)
        pos0, vel0 = self._initial_state()
        self._pos = [pos0[None, :]]
        self._vel = [vel0[None, :]]
        self._grid_pos = self._pos[0]
        self._grid_vel = self._vel[0]
        self._extend_to(horizon_s)

    @abc.abstractmethod
    def _initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at t = 0."""

    @abc.abstractmethod
    def _integrate_chunk(self, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Continue the integration by ``num_steps`` grid steps; return their (num_steps, 2) positions, velocities."""

    @property
    def grid_end_s(self) -> float:
        """Last time covered by the grid [s]."""
        return (len(self._grid_pos) - 1) * self.dt_s

    def _extend_to(self, t_s: float) -> None:
        while self.grid_end_s < t_s:
            pos, vel = self._integrate_chunk(CHUNK_STEPS)
            self._pos.append(pos)
            self._vel.append(vel)
            self._grid_pos = np.concatenate(self._pos)
            self._grid_vel = np.concatenate(self._vel)

    def states(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolation of the grid (extended first if a time lies at or beyond its end)."""
        t = _as_times(times_s)
        if t.size and t.max() >= self.grid_end_s:
            self._extend_to(float(t.max()) + self.dt_s)
        if self.hermite:
            return hermite_states(self._grid_pos, self._grid_vel, self.dt_s, t)
        return linear_states(self._grid_pos, self.dt_s, t)


class UnicycleMotion(GriddedMotion):
    """Unicycle kinematics with sinusoidal speed and turn rate.

    x' = v(t) cos th, y' = v(t) sin th, th' = w(t), with
    v(t) = speed + speed_amplitude sin(2 pi t / speed_period) and
    w(t) = turn_rate + turn_rate_amplitude sin(2 pi t / turn_rate_period).
    The heading has the closed form th(t) = th0 + turn_rate t + turn_rate_amplitude P / (2 pi) (1 - cos(2 pi t / P))
    (P = turn_rate_period), so x and y are quadratures, integrated by Simpson's rule on the grid (this is exactly
    what RK4 does for a right-hand side that depends on t alone; error O(dt^4)).
    """

    def __init__(
        self,
        start_m: tuple[float, float],
        heading_rad: float,
        speed: tuple[float, float, float],
        turn_rate: tuple[float, float, float],
        horizon_s: float,
        dt_s: float = GRID_DT_S,
    ) -> None:
        """``speed`` and ``turn_rate`` are (mean, amplitude, period_s) triples in m/s and rad/s."""
        if speed[2] <= 0 or turn_rate[2] <= 0:
            raise ValueError("unicycle speed and turn-rate periods must be positive")
        self._start = np.array([start_m[0], start_m[1]], dtype=float)
        self.heading_rad = float(heading_rad)
        self.speed = tuple(float(v) for v in speed)
        self.turn_rate = tuple(float(v) for v in turn_rate)
        self._xy_end = self._start.copy()  # position at the end of the grid
        self._steps_done = 0
        super().__init__(horizon_s, dt_s)

    def velocity_at(self, t_s: np.ndarray) -> np.ndarray:
        """(T, 2) exact velocity v(t) (cos th(t), sin th(t)) at the times (T,) [s]."""
        v0, va, vp = self.speed
        w0, wa, wp = self.turn_rate
        v = v0 + va * np.sin(2 * np.pi * t_s / vp)
        th = self.heading_rad + w0 * t_s + wa * wp / (2 * np.pi) * (1 - np.cos(2 * np.pi * t_s / wp))
        return np.stack([v * np.cos(th), v * np.sin(th)], axis=-1)

    def _initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self._start.copy(), self.velocity_at(np.zeros(1))[0]

    def _integrate_chunk(self, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
        h = self.dt_s
        nodes = (self._steps_done + np.arange(num_steps + 1)) * h
        vel_nodes = self.velocity_at(nodes)
        vel_mid = self.velocity_at(nodes[:-1] + h / 2)
        steps = h / 6 * (vel_nodes[:-1] + 4 * vel_mid + vel_nodes[1:])
        pos = self._xy_end[None, :] + np.cumsum(steps, axis=0)
        self._xy_end = pos[-1].copy()
        self._steps_done += num_steps
        return pos, vel_nodes[1:]


class RandomAccelerationMotion(GriddedMotion):
    """Seeded random walk in velocity: white acceleration, speed cap, reflection at the inset arena walls.

    The acceleration (ax, ay) ~ N(0, accel_sigma^2 I) is held constant over each ``accel_hold_s`` interval
    (discrete white noise acceleration) and integrated on the grid by semi-implicit Euler:
    v_k+1 = cap(v_k + a dt), p_k+1 = p_k + v_k+1 dt, where cap scales a speed above ``max_speed`` back to it.
    A position beyond a wall (inset by the obstacle radius) is mirrored back inside, and the velocity and
    acceleration components normal to that wall flip sign. With ``blocks`` (the static shapes), the obstacle's
    disc bounces off them the same way: a centre closer than ``radius_m`` to a block is put back on that
    distance along the block's outward normal, and the velocity and acceleration components into the block flip
    sign (a kinematic body does not drive through a solid one, where the sensor could not see it). Positions are
    interpolated linearly, so the speed never exceeds ``max_speed`` and the centre never leaves the inset arena.
    """

    hermite = False

    def __init__(
        self,
        start_m: tuple[float, float],
        velocity_mps: tuple[float, float],
        accel_sigma_mps2: float,
        max_speed_mps: float,
        bounds_m: tuple[float, float, float, float],
        rng: np.random.Generator,
        horizon_s: float,
        accel_hold_s: float = 0.1,
        dt_s: float = GRID_DT_S,
        blocks: StaticMap | None = None,
        radius_m: float = 0.0,
    ) -> None:
        """``bounds_m``: (x_min, x_max, y_min, y_max) of the centre (walls inset by the radius); ``blocks``: shapes.

        ``blocks`` are static shapes without walls that the disc of ``radius_m`` bounces off.
        """
        x_lo, x_hi, y_lo, y_hi = bounds_m
        if not (x_lo < x_hi and y_lo < y_hi):
            raise ValueError(f"random_acceleration: the arena inset by the obstacle radius is empty: {bounds_m}")
        if not (x_lo <= start_m[0] <= x_hi and y_lo <= start_m[1] <= y_hi):
            raise ValueError(
                f"random_acceleration: start {tuple(start_m)} lies outside the arena inset by the obstacle radius "
                f"(x in [{x_lo:g}, {x_hi:g}], y in [{y_lo:g}, {y_hi:g}])"
            )
        if accel_sigma_mps2 < 0 or max_speed_mps <= 0:
            raise ValueError("random_acceleration needs accel_sigma_mps2 >= 0 and max_speed_mps > 0")
        self.bounds_m = (float(x_lo), float(x_hi), float(y_lo), float(y_hi))
        self.accel_sigma_mps2 = float(accel_sigma_mps2)
        self.max_speed_mps = float(max_speed_mps)
        self._hold_steps = max(1, round(accel_hold_s / dt_s))
        self._rng = rng
        self._p = [float(start_m[0]), float(start_m[1])]
        self._v = self._capped([float(velocity_mps[0]), float(velocity_mps[1])])
        self._a = [0.0, 0.0]
        self._step_index = 0
        self._blocks = blocks if blocks is not None and blocks.num_shapes else None
        self._radius_m = float(radius_m)
        # a bounding circle per block (centre, squared reach), to skip the exact distance when far from every one
        reach_m = self._radius_m + max_speed_mps * dt_s
        self._reach = [] if self._blocks is None else _bounding_circles(self._blocks, reach_m)
        super().__init__(horizon_s, dt_s)

    def _capped(self, v: list[float]) -> list[float]:
        speed = math.hypot(v[0], v[1])
        if speed > self.max_speed_mps:
            return [v[0] * self.max_speed_mps / speed, v[1] * self.max_speed_mps / speed]
        return v

    def _initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self._p), np.array(self._v)

    def _reflect(self, axis: int) -> None:
        lo, hi = self.bounds_m[2 * axis], self.bounds_m[2 * axis + 1]
        p = self._p[axis]
        if lo <= p <= hi:
            return
        p = 2 * lo - p if p < lo else 2 * hi - p
        self._p[axis] = min(max(p, lo), hi)  # a step longer than the box would need several mirrors
        self._v[axis] = -self._v[axis]
        self._a[axis] = -self._a[axis]

    def _bounce_off_blocks(self) -> None:
        x, y = self._p
        if not any((x - cx) ** 2 + (y - cy) ** 2 < reach2 for cx, cy, reach2 in self._reach):
            return
        d, g = self._blocks.shape_distances(np.array([[x, y]]))
        k = int(np.argmin(d[0]))
        gap = float(d[0, k]) - self._radius_m
        if gap >= 0.0:
            return
        nx, ny = float(g[0, k, 0]), float(g[0, k, 1])
        x, y = x - gap * nx, y - gap * ny
        lo_x, hi_x, lo_y, hi_y = self.bounds_m
        self._p = [min(max(x, lo_x), hi_x), min(max(y, lo_y), hi_y)]  # a block against a wall: the wall wins
        for vec in (self._v, self._a):
            into = vec[0] * nx + vec[1] * ny
            if into < 0.0:
                vec[0], vec[1] = vec[0] - 2.0 * into * nx, vec[1] - 2.0 * into * ny

    def _integrate_chunk(self, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
        # Draw the accelerations of every hold interval that starts in this chunk, in order.
        starts = [i for i in range(num_steps) if (self._step_index + i) % self._hold_steps == 0]
        draws = self._rng.standard_normal((len(starts), 2)) * self.accel_sigma_mps2
        draw_of_step = dict(zip(starts, draws, strict=True))
        h = self.dt_s
        out = np.empty((num_steps, 4))
        for i in range(num_steps):
            if i in draw_of_step:
                self._a = [float(draw_of_step[i][0]), float(draw_of_step[i][1])]
            self._v = self._capped([self._v[0] + self._a[0] * h, self._v[1] + self._a[1] * h])
            self._p = [self._p[0] + self._v[0] * h, self._p[1] + self._v[1] * h]
            self._reflect(0)
            self._reflect(1)
            if self._reach:
                self._bounce_off_blocks()
            out[i] = (*self._p, *self._v)
        self._step_index += num_steps
        return out[:, :2], out[:, 2:]


# ---------------------------------------------------------------------------------------------------------
# Replays of recorded tracks
# ---------------------------------------------------------------------------------------------------------


class ReplayMotion(ObstacleMotion):
    """Replay of a recorded track: linear interpolation in time, velocity of the interpolation segment.

    t = 0 is the track's first sample plus ``time_offset_s``; ``offset_m`` is added to every position. Before the
    first and after the last sample the obstacle holds that end position with zero velocity.
    """

    def __init__(
        self,
        times_s: np.ndarray,
        positions_m: np.ndarray,
        offset_m: tuple[float, float] = (0.0, 0.0),
        time_offset_s: float = 0.0,
    ) -> None:
        t = np.asarray(times_s, dtype=float)
        xy = np.asarray(positions_m, dtype=float)
        if t.ndim != 1 or t.size == 0 or xy.shape != (t.size, 2):
            raise ValueError(f"a replay needs times (T,) and positions (T, 2), got {t.shape} and {xy.shape}")
        if np.any(np.diff(t) <= 0):
            raise ValueError("replay times must be strictly increasing")
        self.times_s = t - t[0] - float(time_offset_s)  # episode time of every sample
        self.positions_m = xy + np.asarray(offset_m, dtype=float)[None, :]
        seg_dt = np.diff(self.times_s)
        self._seg_vel = np.diff(self.positions_m, axis=0) / seg_dt[:, None] if t.size > 1 else np.zeros((0, 2))

    def states(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linear interpolation; the segment [t_k, t_k+1) gives the velocity; zero outside the recording."""
        t = _as_times(times_s)
        ts, xy = self.times_s, self.positions_m
        pos = np.stack([np.interp(t, ts, xy[:, 0]), np.interp(t, ts, xy[:, 1])], axis=1)
        vel = np.zeros_like(pos)
        if ts.size > 1:
            k = np.searchsorted(ts, t, side="right") - 1
            inside = (k >= 0) & (k < ts.size - 1)
            vel[inside] = self._seg_vel[k[inside]]
        return pos, vel


def _parse_float(text: str, where: str, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{where}: column '{column}' must be a number, got {text.strip()!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{where}: column '{column}' must be finite, got {text.strip()!r}")
    return value


def _parse_id(text: str, where: str, column: str) -> int:
    value = _parse_float(text, where, column)
    if value != int(value):
        raise ValueError(f"{where}: column '{column}' must be an integer id, got {text.strip()!r}")
    return int(value)


def _group_tracks(rows: list[tuple[float, int, float, float, int]], path: Path) -> Tracks:
    """Group (t, id, x, y, line) rows by id, sort each by time and reject duplicate times."""
    if not rows:
        raise ValueError(f"{path}: no data rows")
    by_id: dict[int, list[tuple[float, float, float, int]]] = {}
    for t, track, x, y, line in rows:
        by_id.setdefault(track, []).append((t, x, y, line))
    tracks: Tracks = {}
    for track, samples in sorted(by_id.items()):
        samples.sort(key=lambda r: (r[0], r[3]))
        for a, b in zip(samples[:-1], samples[1:], strict=True):
            if a[0] == b[0]:
                raise ValueError(f"{path}: lines {a[3]} and {b[3]}: id {track} has two rows at time {a[0]:g}")
        arr = np.array([s[:3] for s in samples], dtype=float)
        tracks[track] = (arr[:, 0], arr[:, 1:3])
    return tracks


def _read_text(path: Path) -> str:
    """The whole file as text; a missing file, a folder or binary data is a ``ValueError`` naming the file."""
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ValueError(f"{path}: no such trajectory file") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory, expected a trajectory file") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a UTF-8 text file") from None


MAX_EXACT_ID = 2**53  # ids beyond this do not survive a float64 (the fast path leaves them to the exact one)


def _fast_tracks(
    text: str, delimiter: str | None, to_time: Callable[[np.ndarray], np.ndarray], skip_rows: int = 0
) -> Tracks | None:
    """Parse rows ``a, id, x, y`` with numpy's C reader and group them by id; ``None`` on anything irregular.

    A million rows take about a second (the line-by-line reader takes 20 s and 400 MB). Any row the fast path
    cannot take as it is (a malformed or non-finite cell, a fractional or huge id, two rows of one id at one
    time, no rows) makes it give up, and the exact reader then names the line that is wrong. The text goes to
    numpy as UTF-8 bytes: a ``StringIO`` of it would hold 4 bytes per character (120 MB for 10^6 rows).
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": an empty body is handled below
            data = np.loadtxt(io.BytesIO(text.encode("utf-8")), delimiter=delimiter, comments=None, dtype=float,
                              ndmin=2, skiprows=skip_rows)  # fmt: skip
    except ValueError:
        return None
    if data.shape[0] == 0 or data.shape[1] != 4 or not np.all(np.isfinite(data)):
        return None
    ids = data[:, 1]
    if np.any(ids != np.round(ids)) or np.any(np.abs(ids) > MAX_EXACT_ID):
        return None
    times = to_time(data[:, 0])
    order = np.lexsort((times, ids))  # by id, then time (stable: equal times keep file order)
    ids, times, xy = ids[order], times[order], data[order, 2:4]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    same_track = ids[1:] == ids[:-1]
    if np.any(same_track & (np.diff(times) <= 0)):
        return None
    bounds = np.r_[starts, len(ids)]
    return {int(ids[a]): (times[a:b].copy(), xy[a:b].copy()) for a, b in zip(bounds[:-1], bounds[1:], strict=True)}


def read_trajectory_csv(path: str | Path) -> Tracks:
    """Read a trajectory CSV with header exactly ``t,id,x,y`` (s, -, m, m) into {id: (t (T,), xy (T, 2))}.

    Rows of each id are sorted by time; blank lines are skipped. A malformed line, or two rows of one id at the
    same time, raises ``ValueError`` naming the file and the line number.
    """
    p = Path(path)
    text = _read_text(p)
    header = text[: text.find("\n")] if "\n" in text else text
    if [c.strip() for c in header.split(",")] != ["t", "id", "x", "y"]:
        raise ValueError(f"{p}:1: expected the header 't,id,x,y', got {header.rstrip(chr(13))!r}")
    fast = _fast_tracks(text, ",", lambda t: t, skip_rows=1)
    if fast is not None:
        return fast
    lines = text.splitlines()
    rows = []
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cells = line.split(",")
        where = f"{p}:{number}"
        if len(cells) != 4:
            raise ValueError(f"{where}: expected 4 comma-separated values t,id,x,y, got {len(cells)}: {line!r}")
        t = _parse_float(cells[0], where, "t")
        track = _parse_id(cells[1], where, "id")
        rows.append((t, track, _parse_float(cells[2], where, "x"), _parse_float(cells[3], where, "y"), number))
    return _group_tracks(rows, p)


def read_eth_ucy(path: str | Path, frame_period_s: float, frame_id_step: int = ETH_UCY_FRAME_ID_STEP) -> Tracks:
    """Read an ETH/UCY text file (``frame ped x y``, tab separated, no header) into {ped: (t (T,), xy (T, 2))}.

    Consecutive frame ids of a track differ by ``frame_id_step`` (10 in every published file) and those rows
    are ``frame_period_s`` apart (0.4 s; 0.667 s for biwi_eth), so t = frame / frame_id_step * frame_period_s.
    A malformed line raises ``ValueError`` naming the file and the line number.
    """
    if frame_period_s <= 0 or frame_id_step <= 0:
        raise ValueError(f"frame_period_s and frame_id_step must be positive, got {frame_period_s}, {frame_id_step}")
    p = Path(path)
    text = _read_text(p)
    fast = _fast_tracks(text, None, lambda frame: frame / frame_id_step * frame_period_s)
    if fast is not None:
        return fast
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        cells = line.split()
        where = f"{p}:{number}"
        if len(cells) != 4:
            raise ValueError(f"{where}: expected 4 tab-separated values 'frame ped x y', got {len(cells)}: {line!r}")
        frame = _parse_float(cells[0], where, "frame")
        track = _parse_id(cells[1], where, "ped")
        x, y = _parse_float(cells[2], where, "x"), _parse_float(cells[3], where, "y")
        rows.append((frame / frame_id_step * frame_period_s, track, x, y, number))
    return _group_tracks(rows, p)


# ---------------------------------------------------------------------------------------------------------
# Factory and schedule
# ---------------------------------------------------------------------------------------------------------


def _replay(spec: MotionSpec, scenario: Scenario, reader: Callable[[Path], Tracks]) -> ReplayMotion:
    path = scenario.resolve_path(spec.file)
    tracks = reader(path)
    if spec.track_id not in tracks:
        known = ", ".join(str(k) for k in list(tracks)[:10]) + (", ..." if len(tracks) > 10 else "")
        raise ValueError(f"{path}: no track with id {spec.track_id} (ids in the file: {known})")
    t, xy = tracks[spec.track_id]
    return ReplayMotion(t, xy, spec.offset, spec.time_offset_s)


def _bounding_circles(blocks: StaticMap, margin_m: float) -> list[tuple[float, float, float]]:
    """(x, y, squared reach) per shape of ``blocks`` (no walls): a circle around it widened by ``margin_m``."""
    out = [(c.center_m[0], c.center_m[1], (c.radius_m + margin_m) ** 2) for c in blocks.circles]
    out += [(b.center_m[0], b.center_m[1], (math.hypot(*b.half_extents_m) + margin_m) ** 2) for b in blocks.boxes]
    return [(float(x), float(y), float(r2)) for x, y, r2 in out]


def inset_bounds(arena: Arena, radius_m: float) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) that the centre of an obstacle of ``radius_m`` may reach inside the arena."""
    return (arena.x_min + radius_m, arena.x_max - radius_m, arena.y_min + radius_m, arena.y_max - radius_m)


def make_motion(spec: MotionSpec, scenario: Scenario, radius_m: float, rng: np.random.Generator) -> ObstacleMotion:
    """Build the motion model named by ``spec.model``; files are resolved relative to the scenario file."""
    horizon_s = scenario.duration_s + HORIZON_MARGIN_S
    m = spec.model
    if m == "constant_velocity":
        return ConstantVelocityMotion(spec.start, spec.velocity)
    if m == "unicycle":
        speed = (spec.speed_mps, spec.speed_amplitude_mps, spec.speed_period_s)
        turn = (spec.turn_rate_radps, spec.turn_rate_amplitude_radps, spec.turn_rate_period_s)
        return UnicycleMotion(spec.start, spec.heading_rad, speed, turn, horizon_s)
    if m == "circular":
        return CircularMotion(spec.center, spec.circle_radius_m, spec.angular_speed_radps, spec.phase_rad)
    if m == "random_acceleration":
        from sim.world import static_shapes

        bounds = inset_bounds(scenario.arena, radius_m)
        return RandomAccelerationMotion(
            spec.start, spec.velocity, spec.accel_sigma_mps2, spec.max_speed_mps, bounds, rng, horizon_s,
            accel_hold_s=scenario.control_period_s, blocks=StaticMap(None, *static_shapes(scenario)), radius_m=radius_m,
        )  # fmt: skip
    if m == "stop_and_go":
        return StopAndGoMotion(spec.start, spec.velocity, spec.go_s, spec.stop_s)
    if m == "trajectory":
        return _replay(spec, scenario, read_trajectory_csv)
    if m == "eth_ucy":
        return _replay(spec, scenario, lambda path: read_eth_ucy(path, spec.frame_period_s))
    raise ValueError(f"unknown motion model {m!r}")


class MotionSchedule:
    """All moving obstacles of an episode, tabulated for cheap per-physics-step look-ups.

    Every motion is sampled once on a uniform table (step ``table_dt_s``, the physics timestep by default) over
    the episode plus a margin; ``positions(t)`` and ``velocities(t)`` blend two table rows linearly (exact at the
    table's times, errors ~ a dt^2 / 8 in between). Times beyond the table fall back to the motion models.
    """

    def __init__(
        self,
        motions: list[ObstacleMotion],
        radii_m: list[float],
        names: list[str],
        horizon_s: float,
        table_dt_s: float,
        bounds_m: tuple[float, float, float, float] | None = None,
    ) -> None:
        """Tabulate ``motions``; with ``bounds_m`` (x_min, x_max, y_min, y_max) obstacles stay inside the arena.

        An obstacle whose model would take it through a wall stops at the wall (its centre is clamped to the
        arena inset by its radius) and the clamped velocity component is zero: walls stop kinematic obstacles.
        """
        if not (len(motions) == len(radii_m) == len(names)):
            raise ValueError("motions, radii and names must have the same length")
        self.motions = list(motions)
        self.radii = np.asarray(radii_m, dtype=float)
        self.names = list(names)
        self.ids = np.arange(len(motions))
        num_rows = int(math.ceil(horizon_s / table_dt_s)) + 1
        if num_rows > MAX_SCHEDULE_ROWS:
            num_rows = MAX_SCHEDULE_ROWS
            table_dt_s = horizon_s / (num_rows - 1)
        self.table_dt_s = float(table_dt_s)
        self._inv_dt = 1.0 / self.table_dt_s
        times = np.arange(num_rows) * self.table_dt_s
        pos = np.zeros((num_rows, len(motions), 2))
        vel = np.zeros((num_rows, len(motions), 2))
        for j, motion in enumerate(self.motions):
            pos[:, j], vel[:, j] = motion.states(times)
        self._lo = self._hi = None
        if bounds_m is not None:
            x_lo, x_hi, y_lo, y_hi = bounds_m
            self._lo = np.column_stack([x_lo + self.radii, y_lo + self.radii])  # (N, 2)
            self._hi = np.column_stack([x_hi - self.radii, y_hi - self.radii])
            pos, vel = self._clamp(pos, vel)
        self._pos, self._dpos = pos[:-1], np.diff(pos, axis=0)
        self._vel, self._dvel = vel[:-1], np.diff(vel, axis=0)
        self._last_row = num_rows - 1

    @classmethod
    def from_scenario(cls, scenario: Scenario, rng: np.random.Generator, table_dt_s: float | None = None):
        """One motion per moving obstacle, each with its own child generator (``rng.spawn``).

        Child i depends only on ``rng``'s seed and i, so adding an obstacle at the end leaves the others' motion
        unchanged. Spawning advances ``rng``'s spawn counter: pass a fresh generator for reproducible results.
        """
        specs = scenario.moving_obstacles
        children = rng.spawn(len(specs)) if specs else []
        motions = [make_motion(o.motion, scenario, o.radius_m, c) for o, c in zip(specs, children, strict=True)]
        dt = scenario.physics_timestep_s if table_dt_s is None else table_dt_s
        a = scenario.arena
        bounds = (a.x_min, a.x_max, a.y_min, a.y_max) if a.walls else None
        return cls(
            motions, [o.radius_m for o in specs], [o.name for o in specs], scenario.duration_s + HORIZON_MARGIN_S, dt,
            bounds,
        )  # fmt: skip

    def __len__(self) -> int:
        """Number of moving obstacles."""
        return len(self.motions)

    def _clamp(self, pos: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clamp positions (..., N, 2) into the arena; zero the velocity components that were clamped."""
        if self._lo is None:
            return pos, vel
        clamped = np.clip(pos, self._lo, self._hi)
        return clamped, np.where(clamped != pos, 0.0, vel)

    def _exact(self, t_s: float, which: int) -> np.ndarray:
        pos = np.zeros((len(self.motions), 2))
        vel = np.zeros((len(self.motions), 2))
        for j, motion in enumerate(self.motions):
            pos[j], vel[j] = motion.state(t_s)
        return self._clamp(pos, vel)[which]

    def _lookup(self, t_s: float, which: int) -> np.ndarray:
        """Row blend of the position (``which`` 0) or velocity (1) table at ``t_s``; the models beyond it."""
        table, step = (self._pos, self._dpos) if which == 0 else (self._vel, self._dvel)
        u = t_s * self._inv_dt
        if u < 0.0:
            return table[0].copy()
        k = int(u)
        if k >= self._last_row:
            return self._exact(t_s, which)
        return table[k] + (u - k) * step[k]

    def positions(self, t_s: float) -> np.ndarray:
        """(N, 2) obstacle centres at time ``t_s`` [m]."""
        return self._lookup(t_s, 0)

    def positions_at(self, times_s: np.ndarray) -> np.ndarray:
        """(T, N, 2) obstacle centres at each of ``times_s`` (T,) [m]: :meth:`positions` vectorised over time."""
        times = np.asarray(times_s, dtype=float).reshape(-1)
        u = np.maximum(times * self._inv_dt, 0.0)
        k = u.astype(int)
        inside = k < self._last_row
        if inside.all():  # the usual case (every physics step of a tick): the same blend without the masks
            return self._pos[k] + (u - k)[:, None, None] * self._dpos[k]
        out = np.empty((len(times), len(self.motions), 2))
        ki = k[inside]
        out[inside] = self._pos[ki] + (u[inside] - ki)[:, None, None] * self._dpos[ki]
        for i in np.flatnonzero(~inside):
            out[i] = self._exact(float(times[i]), 0)
        return out

    def velocities(self, t_s: float) -> np.ndarray:
        """(N, 2) obstacle velocities at time ``t_s`` [m/s]."""
        return self._lookup(t_s, 1)

    def truth(self, t_s: float) -> ObstacleTruth:
        """Ground truth of every obstacle at ``t_s`` for the estimators and the metrics."""
        return ObstacleTruth(self.ids.copy(), self.positions(t_s), self.velocities(t_s), self.radii.copy())
