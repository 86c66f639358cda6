"""Rerun recordings of episodes: the only module in sdaenav that calls ``rerun``.

An :class:`EpisodeRecorder` writes one ``.rrd`` file per episode from its own ``rr.RecordingStream`` (application
id ``sdaenav``; the recording id is derived from the scenario, estimator, planner and seed, so the same episode always
gets the same id and two runs of one scenario with different estimators are two recordings). A default blueprint
travels inside the file: a top-down map of ``world/**`` and the event log beside one time-series plot per unit.

The map is a 3D view looking straight down on the z = 0 plane (``world`` is right-handed, z up; the eye looks down
with +y up on screen): Rerun 0.41's 2D view always draws +y downwards and has no setting to turn it
(rerun-io/rerun#1387), and mirroring the entity with a scale (1, -1, 1) transform made the hover readout show
mirrored coordinates. Every position is logged as world (x, y) in metres, with a small z per layer (below) so that
overlapping layers draw in a fixed order; the hover readout shows world coordinates.

Entity tree (world frame, metres; every per-tick entity gets one row per control tick)::

    world                                 static: view coordinates (right-handed, z up)
    world/arena                           static: arena border (line strip)
    world/static/<name>                   static: box outline or cylinder circle of each static obstacle
    world/start, world/goal               static: start and goal markers; the goal's tolerance circle
    world/robot                           robot footprint circle + heading line
    world/robot/path                      trail of past robot positions (line strip, last ``trail_points``)
    world/rays/hits                       rays robot -> end point that hit static geometry (walls, static obstacles)
    world/rays/obstacle_hits              rays that hit a moving obstacle (end point within 10 cm of one)
    world/rays/misses                     rays robot -> max range that returned nothing
    world/obstacles/<name>/truth          circle of the true moving obstacle (its radius); <name> from the scenario
    world/obstacles/<name>/label          the obstacle's name, hanging just south of its circle
    world/detections                      detected obstacle centres (points)
    world/tracks/<id>/estimate            estimated centre, labelled "track <id>" (shown on hover and selection)
    world/tracks/<id>/covariance          95% ellipse of the position covariance, magnified to a visible size
    world/tracks/<id>/prediction          predicted path (line strip from the estimate)
    world/tracks/<id>/prediction/ellipses 95% ellipses of the prediction at 0.5, 1 and 2 s ahead (thin, faint)
    world/plan                            planned trajectory (line strip; empty when the planner gave none)
    world/plan/global                     the planner's global path: a row only when it changes
    world/plan/obstacle_discs             outline circles of the inflated obstacle discs the planner avoided
    world/events/episode                  markers: collisions (red, labelled) and the end of the episode
    world/events/planner                  markers where the planner re-planned (violet) or fell back (orange)
    world/events/tracks                   markers where tracks were born (track colour) and deleted (grey)
    metrics/clearance_m, metrics/zero_m   smallest footprint-to-obstacle gap since the previous tick [m]; zero line
    metrics/goal_dist_m                   distance to the goal [m]
    metrics/speed_mps                     measured forward speed [m/s]
    metrics/omega_radps                   measured turn rate [rad/s]
    tracking/error_m/<id>                 distance of track <id> to the obstacle it follows [m] (track colour)
    timing/estimator_ms, timing/planner_ms  wall times [ms]
    events/planner                        text log: the planner's messages (WARN: fallbacks; INFO: re-plans, ...)
    events/episode                        text log: contacts starting (ERROR) and ending, the end of the episode
    events/tracks                         text log: tracks born and deleted

Each track has one colour (from ``track_id``) in its estimate, ellipses, prediction, markers and error series;
track colours avoid the reds of collisions and the greys and yellows of the rays.

Timelines: ``sim_time`` (duration, seconds of simulation time; the blueprint's default) and ``tick`` (sequence,
control-tick index), both set before every tick's logging. Per-tick geometry, scalars and text-log entries are
buffered per entity and written with ``send_columns`` every ``flush_every_ticks`` ticks and on close (row-by-row
``log`` calls cost ~0.1 ms each in rerun 0.41, too slow for ~25 entities per tick); colours, radii and labels are
static, logged once per entity (never for text logs: a static level would override the level of every entry).
Event markers change rarely and are logged directly. The wall-clock ``log_time`` timeline is switched off so
recordings depend only on the episode. Tracks (and true obstacles) that disappear are cleared with a recursive
``rr.Clear`` so their ellipses do not linger.

Several recordings open in one viewer (``sdaenav view A.rrd B.rrd``, i.e. ``rerun A.rrd B.rrd``): they share the
application id and so the blueprint, and each is listed under its name "<estimator> | <planner> | <scenario> | seed
<n>"; selecting one in the recordings panel shows it in the same layout.

Reading back (rerun 0.41): ``rerun.chunk.RrdReader(path)`` lists the stores (``recordings()``, ``blueprints()``);
``reader.stream(store=...)`` iterates :class:`rerun.chunk.Chunk` objects (``entity_path``, ``num_rows``,
``is_static``, ``timeline_names``, ``to_record_batch()``). :func:`recording_summary` and :func:`entity_rows` wrap that.
"""

from __future__ import annotations

import functools
import math
import os
import shutil
import subprocess
import sys
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from estimation.interfaces import PredictedPath, TrackEstimate
from sim.records import TickRecord
from sim.scenario import Scenario, StaticObstacleSpec

APPLICATION_ID = "sdaenav"
#: namespace of the deterministic recording ids (uuid5 of "<scenario>/<seed>[/<estimator>/<planner>]")
RECORDING_NAMESPACE = uuid.UUID("6f1c0a52-3c1e-4d8e-9a57-5d2b7e0c8a11")
#: Mahalanobis radius of the 95% region of a 2D Gaussian: sqrt(chi2.ppf(0.95, 2)) = sqrt(-2 ln 0.05)
CHI2_95_2D_RADIUS = float(np.sqrt(-2.0 * np.log(0.05)))
#: vertices of every drawn circle and ellipse (closed: first == last)
CIRCLE_VERTICES = 33
#: an ellipse whose largest semi-axis is shorter than this is drawn magnified to it, shape and axes kept [m]
MIN_ELLIPSE_SEMI_AXIS_M = 0.15
#: look-ahead times of the prediction's ellipses [s] (those beyond the horizon are left out)
PREDICTION_ELLIPSE_TIMES_S = (0.5, 1.0, 2.0)
#: a ray end point this close to a moving obstacle's surface counts as a hit on that obstacle [m]
OBSTACLE_HIT_TOLERANCE_M = 0.10
#: an obstacle's label hangs from a point this far south of the obstacle's circle [m]
OBSTACLE_LABEL_OFFSET_M = 0.05
#: markers kept on the map per marker entity (planner and track events; the oldest go first)
MAX_MARKERS = 40
#: text-log entries printed by :func:`format_recording_summary` (the rest are counted)
MAX_SUMMARY_EVENTS = 30
#: the trail gets a new point only once the robot has moved this far [m]
TRAIL_MIN_STEP_M = 0.01
#: vertical field of view assumed for framing the top-down eye [deg] (Rerun's 3D eye)
EYE_FOV_Y_DEG = 55.0

#: z of each layer [m]: later layers draw over earlier ones in the top-down view
LAYER_Z_M = {
    "ground": 0.0,
    "rays": 0.005,
    "plan": 0.010,
    "truth": 0.020,
    "detections": 0.025,
    "prediction": 0.030,
    "estimate": 0.040,
    "robot": 0.050,
    "events": 0.060,
}

#: per-tick scalar series: entity -> (series name, colour)
SCALAR_SERIES = {
    "metrics/clearance_m": ("clearance [m]", (230, 80, 60)),
    "metrics/zero_m": ("zero", (128, 128, 128)),
    "metrics/goal_dist_m": ("goal distance [m]", (60, 140, 230)),
    "metrics/speed_mps": ("speed [m/s]", (60, 180, 90)),
    "metrics/omega_radps": ("turn rate [rad/s]", (180, 120, 220)),
    "timing/estimator_ms": ("estimator [ms]", (240, 160, 40)),
    "timing/planner_ms": ("planner [ms]", (40, 190, 190)),
}
#: one time-series view per unit: (title, entities, show legend)
PLOTS = (
    ("clearance [m]", ("metrics/clearance_m", "metrics/zero_m"), False),
    ("goal distance [m]", ("metrics/goal_dist_m",), False),
    ("speed [m/s]", ("metrics/speed_mps",), False),
    ("turn rate [rad/s]", ("metrics/omega_radps",), False),
    ("tracking error [m]", ("tracking/**",), True),
    ("compute time [ms]", ("timing/**",), True),
)

_ARENA_COLOR = (150, 150, 150)
_STATIC_COLOR = (120, 120, 120)
_ROBOT_COLOR = (60, 140, 230)
_TRAIL_COLOR = (60, 140, 230, 120)
_STATIC_HIT_COLOR = (110, 110, 110, 140)  # grey: walls and static obstacles
_OBSTACLE_HIT_COLOR = (235, 190, 0, 200)  # amber: the moving obstacles
_MISS_COLOR = (170, 170, 170, 45)  # faint
#: mid-luminance slate grey: readable on both the light and the dark viewer theme
_TRUTH_COLOR = (112, 128, 144)
_DETECTION_COLOR = (250, 220, 40)
_PLAN_COLOR = (60, 210, 90)
_GLOBAL_PATH_COLOR = (150, 90, 230)
#: light and translucent: the discs overlap the obstacles and tracks they come from
_DISC_COLOR = (240, 150, 150, 70)
_START_COLOR = (60, 140, 230)
_GOAL_COLOR = (60, 210, 90)
_COLLISION_COLOR = (220, 20, 20)
_REPLAN_COLOR = (150, 90, 230)
_FALLBACK_COLOR = (255, 140, 0)
_DELETED_COLOR = (128, 128, 128)
_LEVEL_COLORS = {"INFO": (60, 210, 90), "WARN": (255, 140, 0), "ERROR": (220, 20, 20)}
#: per-track colours, chosen by ``track_id % len``: no reds (collisions), greys or ambers (rays), blue (robot)
_TRACK_PALETTE = (
    (255, 127, 14),
    (148, 103, 189),
    (23, 190, 207),
    (227, 119, 194),
    (140, 86, 75),
    (188, 189, 34),
    (0, 128, 128),
    (106, 61, 154),
)

_UNIT_CIRCLE = np.stack(
    [np.cos(np.linspace(0.0, 2.0 * np.pi, CIRCLE_VERTICES)), np.sin(np.linspace(0.0, 2.0 * np.pi, CIRCLE_VERTICES))],
    axis=1,
)


# ---------------------------------------------------------------------------------------------------------
# Geometry (pure numpy)
# ---------------------------------------------------------------------------------------------------------


def circle_strip(center: np.ndarray, radius_m: float) -> np.ndarray:
    """(CIRCLE_VERTICES, 2) closed polyline of a circle of ``radius_m`` around ``center``."""
    return np.asarray(center, dtype=float)[None, :] + radius_m * _UNIT_CIRCLE


def circle_strips(centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(N, CIRCLE_VERTICES, 2) closed polylines of circles, centres (N, 2) and radii (N,), as circle_strip draws one."""
    return centers[:, None, :] + radii[:, None, None] * _UNIT_CIRCLE[None]


def box_strip(center: tuple[float, float], half_extents: tuple[float, float], yaw_rad: float) -> np.ndarray:
    """(5, 2) closed outline of a box with half extents ``half_extents`` rotated by ``yaw_rad`` about its centre."""
    hx, hy = half_extents
    corners = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy], [hx, hy]])
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return corners @ np.array([[c, s], [-s, c]]) + np.asarray(center, dtype=float)[None, :]


def covariance_ellipses(
    means: np.ndarray, covariances: np.ndarray, scale: float = CHI2_95_2D_RADIUS, min_semi_axis_m: float = 0.0
) -> np.ndarray:
    """(K, CIRCLE_VERTICES, 2) ellipses {m + scale * L u : |u| = 1} of K 2x2 covariances (95% region by default).

    With the eigen-decomposition P = V diag(lambda) V^T, the boundary of {x : (x - m)^T P^-1 (x - m) <= scale^2}
    is m + scale * V diag(sqrt(lambda)) u for unit vectors u. Negative eigenvalues (round-off) are clipped to 0.
    An ellipse whose largest semi-axis is below ``min_semi_axis_m`` is scaled up uniformly to it (same shape and
    orientation), so that a centimetre-sized uncertainty still reads as an ellipse.
    """
    means = np.asarray(means, dtype=float).reshape(-1, 2)
    covs = np.asarray(covariances, dtype=float).reshape(-1, 2, 2)
    covs = 0.5 * (covs + np.swapaxes(covs, 1, 2))
    eigvals, eigvecs = np.linalg.eigh(covs)
    semi_axes = scale * np.sqrt(np.clip(eigvals, 0.0, None))  # (K, 2), ascending
    largest = semi_axes[:, -1]
    magnify = np.where((largest < min_semi_axis_m) & (largest > 0), min_semi_axis_m / np.maximum(largest, 1e-12), 1.0)
    axes = eigvecs * (semi_axes * magnify[:, None])[:, None, :]  # (K, 2, 2): columns = semi-axes
    # L u for every vertex u, written out: einsum("kij,nj->kni") costs twice as much for two terms; adding onto
    # 0.0 first sums in einsum's order (0 + a0 u0) + a1 u1, so the numbers are einsum's to the bit (-0.0 included)
    u = _UNIT_CIRCLE[None, :, None, :]  # (1, N, 1, 2)
    a = axes[:, None, :, :]  # (K, 1, 2, 2)
    return means[:, None, :] + ((0.0 + a[..., 0] * u[..., 0]) + a[..., 1] * u[..., 1])


def track_color(track_id: int) -> tuple[int, int, int]:
    """The colour of track ``track_id`` in every element of the recording."""
    return _TRACK_PALETTE[int(track_id) % len(_TRACK_PALETTE)]


def prediction_steps(times_s: np.ndarray, t_s: float, ahead_s: Sequence[float] = PREDICTION_ELLIPSE_TIMES_S) -> list:
    """Indices of the predicted steps nearest to ``t_s + ahead_s`` (each within the horizon, each once)."""
    times = np.asarray(times_s, dtype=float)
    if times.size == 0:
        return []
    steps = []
    half_step = 0.5 * (times[1] - times[0]) if times.size > 1 else 0.0
    targets = t_s + np.asarray(ahead_s, dtype=float)
    nearest = np.argmin(np.abs(times[None, :] - targets[:, None]), axis=1).tolist()  # one argmin for all
    for target, k in zip(targets.tolist(), nearest, strict=True):
        if target > times[-1] + half_step:
            continue
        if k not in steps:
            steps.append(k)
    return steps


def classify_hits(ends_m: np.ndarray, hit: np.ndarray, obstacle_xy_m: np.ndarray, radii_m: np.ndarray) -> np.ndarray:
    """(R,) ray classes: 0 miss, 1 hit on static geometry, 2 hit on a moving obstacle (end point near its surface)."""
    hit = np.asarray(hit, dtype=bool)
    kind = hit.astype(np.int64)
    xy = np.asarray(obstacle_xy_m, dtype=float).reshape(-1, 2)
    if len(xy) and hit.any():
        d = ends_m[:, None, :] - xy[None, :, :]
        dx, dy = d[..., 0], d[..., 1]
        # np.linalg.norm(d, axis=2) written out (its sqrt of the sum of the two squares, to the bit), without its
        # Python overhead: this runs every recorded tick
        gap = np.sqrt(dx * dx + dy * dy) - np.asarray(radii_m, dtype=float)[None, :]
        kind[hit & (gap.min(axis=1) <= OBSTACLE_HIT_TOLERANCE_M)] = 2
    return kind


class _Trail:
    """The last ``capacity`` robot positions, appended in amortised O(1) without per-tick list conversion."""

    def __init__(self, capacity: int) -> None:
        self.capacity = max(int(capacity), 2)
        self._buf = np.empty((2 * self.capacity, 2))
        self._end = 0

    def append(self, x: float, y: float) -> None:
        """Add a position if it is at least ``TRAIL_MIN_STEP_M`` from the previous one."""
        if self._end and np.hypot(x - self._buf[self._end - 1, 0], y - self._buf[self._end - 1, 1]) < TRAIL_MIN_STEP_M:
            return
        if self._end == len(self._buf):  # keep the newest capacity - 1 points, then append
            self._buf[: self.capacity - 1] = self._buf[self._end - self.capacity + 1 : self._end]
            self._end = self.capacity - 1
        self._buf[self._end] = (x, y)
        self._end += 1

    def points(self) -> np.ndarray:
        """(n, 2) trail, oldest first (a view, n <= capacity)."""
        return self._buf[max(self._end - self.capacity, 0) : self._end]


# ---------------------------------------------------------------------------------------------------------
# Columnar buffers: per-tick rows of one entity, sent with one ``send_columns`` call per flush
# ---------------------------------------------------------------------------------------------------------

#: descriptors of the components the buffered rows fill (archetype, component name and type)
_SCALARS = rr.Scalars.descriptor_scalars()
_TEXT, _TEXT_LEVEL = rr.TextLog.descriptor_text(), rr.TextLog.descriptor_level()
_POSITIONS = rr.Points3D.descriptor_positions()
_STRIPS = rr.LineStrips3D.descriptor_strips()
#: arrow type of the ``LineStrips3D:strips`` component (list of non-null fixed-size-3 float32 lists)
_STRIPS_TYPE = pa.list_(pa.field("item", pa.list_(pa.field("item", pa.float32(), nullable=False), 3), nullable=False))


def _with_z(points: np.ndarray, z_m: float) -> np.ndarray:
    """(P, 3) float32 points: (x, y) with a constant z."""
    out = np.empty((len(points), 3), dtype=np.float32)
    out[:, :2] = points
    out[:, 2] = z_m
    return out


def _strips_array(points: np.ndarray, lengths: np.ndarray, z_m: float) -> pa.Array:
    """Arrow ``LineStrip3D`` array of strips given as concatenated points (P, 2) and per-strip lengths (S,)."""
    flat = pa.array(_with_z(points, z_m).reshape(-1))
    inner = pa.FixedSizeListArray.from_arrays(flat, type=_STRIPS_TYPE.value_type)
    offsets = pa.array(np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)]).astype(np.int32))
    return pa.ListArray.from_arrays(offsets, inner, type=_STRIPS_TYPE)


class _EntityColumns:
    """Rows of one entity (line strips, points, a scalar or text), one row per tick, waiting for ``send_columns``.

    Logging row by row costs ~0.1 ms per ``log`` call in rerun 0.41 (archetype construction and conversion);
    buffering and sending columns every few dozen ticks makes a tick cost tens of microseconds per entity.
    """

    def __init__(self, kind: str, z_m: float = 0.0) -> None:
        # "strips" | "points" | "scalar" | "text", or strips drawn at the flush from their parameters:
        # "ellipses" (rows of covariance ellipses: means (K, 2), covariances (K, 2, 2)) and "circles" (centres
        # (K, 2), radii (K,)). One batched covariance_ellipses / circle_strips per entity and flush instead of
        # one per tick: the same numbers (each ellipse and circle is computed on its own, whatever the batch).
        self.kind = kind
        self.z_m = z_m
        self._reset()

    def _reset(self) -> None:
        self.ticks: list[int] = []
        self.times_s: list[float] = []
        self.points: list[np.ndarray] = []  # per row: (P, 2) points
        self.strip_lengths: list[np.ndarray] = []  # per row: (S,) strip lengths (strips only)
        self.values: list[float] = []  # scalars only
        self.texts: list[tuple[str, str]] = []  # text only: (level, text)
        self.params: list[np.ndarray] = []  # ellipses: covariances (K, 2, 2); circles: radii (K,)

    def add(self, tick: int, t_s: float, points: Any, lengths: np.ndarray | None = None) -> None:
        self.ticks.append(tick)
        self.times_s.append(t_s)
        if self.kind == "scalar":
            self.values.append(float(points))
            return
        if self.kind == "text":
            self.texts.append(points)
            return
        if self.kind in ("ellipses", "circles"):
            points, params = points
            self.params.append(params)
        self.points.append(points)
        if self.kind == "strips":
            self.strip_lengths.append(np.empty(0, dtype=np.int64) if lengths is None else lengths)

    def _columns(self) -> list[rr.ComponentColumn]:
        """The rows as the component columns ``rr.<Archetype>.columns(...).partition(rows)`` makes, built directly.

        Each column is its archetype's descriptor over the component batch of all rows, cut into the rows: the same
        descriptors and arrow arrays as the archetypes' ``columns`` (a test compares them), for a third of the cost
        (those build an archetype instance and run its converters first).
        """
        if self.kind == "scalar":
            values = np.asarray(self.values, dtype=np.float64)
            return [rr.ComponentColumn(_SCALARS, rr.components.ScalarBatch(values))]
        if self.kind == "text":
            return [
                rr.ComponentColumn(_TEXT, rr.components.TextBatch([tx for _, tx in self.texts])),
                rr.ComponentColumn(_TEXT_LEVEL, rr.components.TextLogLevelBatch([lv for lv, _ in self.texts])),
            ]
        points = np.concatenate(self.points) if self.points else np.empty((0, 2))
        if self.kind == "points":
            rows = [len(p) for p in self.points]
            positions = rr.components.Position3DBatch(_with_z(points, self.z_m))
            return [rr.ComponentColumn(_POSITIONS, positions, lengths=rows)]
        if self.kind in ("ellipses", "circles"):
            rows = [len(p) for p in self.points]
            if self.kind == "ellipses":
                covs = np.concatenate(self.params) if self.params else np.empty((0, 2, 2))
                shapes = covariance_ellipses(points, covs, min_semi_axis_m=MIN_ELLIPSE_SEMI_AXIS_M)
            else:
                shapes = circle_strips(points, np.concatenate(self.params) if self.params else np.empty(0))
            lengths = np.full(len(shapes), CIRCLE_VERTICES, dtype=np.int64)
            strips = _strips_array(shapes.reshape(-1, 2), lengths, self.z_m)
            return [rr.ComponentColumn(_STRIPS, rr.components.LineStrip3DBatch(strips), lengths=rows)]
        rows = [len(n) for n in self.strip_lengths]
        strips = _strips_array(points, np.concatenate(self.strip_lengths), self.z_m)
        return [rr.ComponentColumn(_STRIPS, rr.components.LineStrip3DBatch(strips), lengths=rows)]

    def send(self, stream: rr.RecordingStream, entity: str, indexes_cache: dict | None = None) -> None:
        """Send the buffered rows; ``indexes_cache`` shares the time columns of entities with the same rows' times."""
        if not self.ticks:
            return
        key = (tuple(self.ticks), tuple(self.times_s))
        indexes = None if indexes_cache is None else indexes_cache.get(key)
        if indexes is None:
            indexes = [
                rr.TimeColumn("tick", sequence=np.asarray(self.ticks, dtype=np.int64)),
                rr.TimeColumn("sim_time", duration=np.asarray(self.times_s, dtype=np.float64)),
            ]
            if indexes_cache is not None:
                indexes_cache[key] = indexes
        stream.send_columns(entity, indexes=indexes, columns=self._columns())
        self._reset()


@functools.lru_cache(maxsize=256)
def _uniform_lengths(num_strips: int, vertices: int) -> np.ndarray:
    """Read-only (S,) lengths of S strips of V vertices each, shared by the rows that have them (cached).

    A row's lengths are only read (concatenated at the flush), and about ten rows a tick have such lengths: building
    each with np.full cost more than the rest of adding the row.
    """
    lengths = np.full(num_strips, vertices, dtype=np.int64)
    lengths.setflags(write=False)
    return lengths


def _as_strips(strips: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated points (a copy) and lengths of a list of (n_i, 2) polylines."""
    if not strips:
        return np.empty((0, 2)), np.empty(0, dtype=np.int64)
    if len(strips) == 1:  # most rows hold one strip: np.concatenate's copy and a shared lengths array
        return np.array(strips[0]), _uniform_lengths(1, len(strips[0]))
    return np.concatenate(strips), np.array([len(s) for s in strips], dtype=np.int64)


class _Markers:
    """Event markers of one map entity: points with a colour, radius and (possibly empty) label each."""

    def __init__(self, capacity: int | None) -> None:
        self.capacity = capacity
        self.xy: list[tuple[float, float]] = []
        self.colors: list[tuple[int, ...]] = []
        self.radii: list[float] = []
        self.labels: list[str] = []

    def add(self, xy: np.ndarray, color: tuple[int, ...], radius_m: float, label: str = "") -> None:
        self.xy.append((float(xy[0]), float(xy[1])))
        self.colors.append(color)
        self.radii.append(radius_m)
        self.labels.append(label)
        if self.capacity is not None and len(self.xy) > self.capacity:
            for items in (self.xy, self.colors, self.radii, self.labels):
                del items[0]

    def archetype(self) -> rr.Points3D:
        xyz = _with_z(np.array(self.xy, dtype=float).reshape(-1, 2), LAYER_Z_M["events"])
        return rr.Points3D(xyz, colors=self.colors, radii=self.radii, labels=self.labels, show_labels=True)


# ---------------------------------------------------------------------------------------------------------
# Recorder
# ---------------------------------------------------------------------------------------------------------


def recording_id_for(scenario: Scenario, estimator: str = "", planner: str = "") -> str:
    """Deterministic recording id of an episode: uuid5 of the scenario name, seed, estimator and planner."""
    key = f"{scenario.name}/{scenario.seed}" + (f"/{estimator}/{planner}" if estimator or planner else "")
    return str(uuid.uuid5(RECORDING_NAMESPACE, key))


def recording_name_for(scenario: Scenario, estimator: str = "", planner: str = "") -> str:
    """Name in the viewer's recordings panel: "<estimator> | <planner> | <scenario> | seed <n>".

    What tells side-by-side runs of one scenario apart comes first: the panel cuts long names short.
    """
    return " | ".join([*(p for p in (estimator, planner) if p), scenario.name, f"seed {scenario.seed}"])


def _top_down_eye(scenario: Scenario) -> rrb.EyeControls3D:
    """An eye straight above the arena's centre, +y up on screen, high enough to see the whole arena."""
    a = scenario.arena
    cx, cy = 0.5 * (a.x_min + a.x_max), 0.5 * (a.y_min + a.y_max)
    half = 0.55 * max(a.x_max - a.x_min, a.y_max - a.y_min)  # 10% margin
    height = half / np.tan(np.radians(0.5 * EYE_FOV_Y_DEG))
    return rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital,
        position=[cx, cy, height],
        look_target=[cx, cy, 0.0],
        eye_up=[0.0, 1.0, 0.0],
    )


def default_blueprint(scenario: Scenario) -> rrb.Blueprint:
    """Top-down map of ``world/**`` over the event log, beside one time-series plot per unit (time in seconds)."""
    world_view = rrb.Spatial3DView(
        name="world (top-down, x right, y up) [m]",
        origin="world",
        contents="world/**",
        eye_controls=_top_down_eye(scenario),
        line_grid=rrb.LineGrid3D(
            visible=True, spacing=1.0, plane=rr.components.Plane3D.XY, stroke_width=0.5, color=(128, 128, 128, 60)
        ),  # fmt: skip
    )
    plots = [
        rrb.TimeSeriesView(
            name=title,
            origin="/",
            contents=list(entities),
            plot_legend=rrb.PlotLegend(corner=rrb.components.Corner2D.RightTop, visible=legend),
        )
        for title, entities, legend in PLOTS
    ]
    left = rrb.Vertical(world_view, rrb.TextLogView(name="events", origin="events"), row_shares=[4, 1])
    layout = rrb.Horizontal(left, rrb.Vertical(*plots), column_shares=[3, 2])
    return rrb.Blueprint(layout, rrb.TimePanel(timeline="sim_time"), collapse_panels=False)


def _fixed_entity_styles() -> dict[str, Any]:
    """Style (static components) of the per-tick entities known before the first tick."""
    return {
        "world/robot": rr.LineStrips3D.from_fields(colors=_ROBOT_COLOR, radii=0.03),
        "world/robot/path": rr.LineStrips3D.from_fields(colors=_TRAIL_COLOR, radii=0.015),
        "world/rays/hits": rr.LineStrips3D.from_fields(colors=_STATIC_HIT_COLOR, radii=0.008),
        "world/rays/obstacle_hits": rr.LineStrips3D.from_fields(colors=_OBSTACLE_HIT_COLOR, radii=0.012),
        "world/rays/misses": rr.LineStrips3D.from_fields(colors=_MISS_COLOR, radii=0.004),
        "world/detections": rr.Points3D.from_fields(colors=_DETECTION_COLOR, radii=0.05),
        "world/plan": rr.LineStrips3D.from_fields(colors=_PLAN_COLOR, radii=0.03),
        "world/plan/global": rr.LineStrips3D.from_fields(colors=_GLOBAL_PATH_COLOR, radii=0.025),
        "world/plan/obstacle_discs": rr.LineStrips3D.from_fields(colors=_DISC_COLOR, radii=0.006),
    }


#: the layer of each per-tick entity kind, by the last part of its path
_LAYER_OF_LEAF = {"truth": "truth", "label": "truth", "estimate": "estimate", "covariance": "estimate",
                  "prediction": "prediction", "ellipses": "prediction", "detections": "detections"}  # fmt: skip


def _layer_z(entity: str) -> float:
    """The z of an entity's layer (see :data:`LAYER_Z_M`)."""
    parts = entity.split("/")
    if parts[1] == "robot":
        return LAYER_Z_M["robot"]
    if parts[1] in ("rays",):
        return LAYER_Z_M["rays"]
    if parts[1] == "plan":
        return LAYER_Z_M["plan"]
    return LAYER_Z_M[_LAYER_OF_LEAF.get(parts[-1], "ground")]


class EpisodeRecorder:
    """Writes one episode to an ``.rrd`` file; see the module docstring for the entity tree.

    Use as a context manager, or call :meth:`log_static` once, :meth:`log_tick` per control tick and
    :meth:`close` at the end (``log_static`` runs by itself before the first tick if it was not called).
    Per-tick geometry is buffered per entity and written with ``send_columns`` every ``flush_every_ticks``
    ticks and on :meth:`close`; styles (colours, radii, labels) are static, logged once per entity.
    """

    def __init__(
        self,
        path: Path,
        scenario: Scenario,
        robot_radius_m: float,
        recording_name: str = "",
        *,
        estimator: str = "",
        planner: str = "",
        trail_points: int = 600,
        flush_every_ticks: int = 250,
    ) -> None:
        """Open ``path`` for writing.

        Args:
            path: output ``.rrd`` file (parent directories are created).
            scenario: the episode's scenario (arena, static obstacles, start and goal; name and seed give the id).
            robot_radius_m: footprint radius drawn for the robot [m].
            recording_name: name shown in the viewer; defaults to :func:`recording_name_for`.
            estimator: the estimator's name (part of the recording's id and name).
            planner: the planner's name (part of the recording's id and name).
            trail_points: past robot positions kept in ``world/robot/path`` (bounds per-tick cost and file size).
            flush_every_ticks: buffered ticks are written to the file this often (and on close). Besides its rows'
                encoding a flush costs about 0.1 ms per entity (one ``send_columns`` each, ~50 entities, ~7 ms in
                all): every 100 ticks that was 0.07 ms a tick, a seventh of the recording's cost, every 250 (25 s
                of a 0.1 s tick) 0.03 ms. A killed process loses at most that many ticks of the recording: at the
                recording's 30-40x real time, the last 0.6-0.8 s of the run's wall time.
        """
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.scenario = scenario
        self.robot_radius_m = float(robot_radius_m)
        self.recording_name = recording_name or recording_name_for(scenario, estimator, planner)
        self.recording_id = recording_id_for(scenario, estimator, planner)
        self.flush_every_ticks = max(int(flush_every_ticks), 1)
        self._trail = _Trail(trail_points)
        self._tick = 0
        self._t_s = 0.0
        self._time_tick: int | None = None  # index of the tick being (or last) logged
        self._static_done = False
        self._closed = False
        self._columns: dict[str, _EntityColumns] = {}
        self._styled: set[str] = set()
        self._styled_tracks: set[int] = set()  # track ids whose five entity styles are logged
        self._obstacle_paths: dict[str, str] = {}  # obstacle name -> its entity path (styles logged)
        self._steps_cache: dict[tuple[bytes, float], list] = {}  # prediction_steps of this tick's horizons
        self._stream_tick: int | None = None  # the tick whose time the stream is set to (direct logs only)
        self._track_xy: dict[int, np.ndarray] = {}  # last position of every live track
        self._track_born_s: dict[int, float] = {}
        self._prediction_ids: set[int] = set()
        self._obstacle_names: set[str] = set()
        self._robot_xy = np.zeros(2)
        self._global_path: np.ndarray | None = None  # the last global path logged
        self._markers = {"episode": _Markers(None), "planner": _Markers(MAX_MARKERS), "tracks": _Markers(MAX_MARKERS)}
        self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id, send_properties=False)
        self._rec.set_log_time_enabled(False)
        self._rec.save(self.path, default_blueprint=default_blueprint(scenario))
        self._rec.send_recording_name(self.recording_name)

    # --- context manager ----------------------------------------------------------------------------------

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- static part --------------------------------------------------------------------------------------

    def log_static(self) -> None:
        """Log the view coordinates, arena, static obstacles, start and goal, entity styles and series styles."""
        if self._static_done:
            return
        self._static_done = True
        rec, s = self._rec, self.scenario
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        a = s.arena
        border = np.array([[a.x_min, a.y_min], [a.x_max, a.y_min], [a.x_max, a.y_max], [a.x_min, a.y_max]])
        rec.log("world/arena", rr.LineStrips3D([_with_z(np.vstack([border, border[:1]]), 0.0)], colors=_ARENA_COLOR,
                                               radii=0.03), static=True)  # fmt: skip
        for obstacle in s.static_obstacles:
            rec.log(
                f"world/static/{rr.escape_entity_path_part(obstacle.name)}",
                rr.LineStrips3D(
                    [_with_z(_static_outline(obstacle), 0.0)],
                    colors=_STATIC_COLOR,
                    radii=0.03,
                    labels=[obstacle.name],
                    show_labels=False,
                ),  # fmt: skip
                static=True,
            )
        z = LAYER_Z_M["events"]
        rec.log("world/start", rr.Points3D(_with_z(np.array([s.robot.start]), z), colors=_START_COLOR, radii=0.12,
                                           labels=["start"], show_labels=True), static=True)  # fmt: skip
        rec.log(
            "world/goal",
            rr.Points3D(
                _with_z(np.array([s.robot.goal]), z), colors=_GOAL_COLOR, radii=0.12, labels=["goal"], show_labels=True
            ),  # fmt: skip
            rr.LineStrips3D(
                [_with_z(circle_strip(np.array(s.robot.goal), s.robot.goal_tolerance_m), 0.0)],
                colors=_GOAL_COLOR,
                radii=0.015,
            ),  # fmt: skip
            static=True,
        )
        for entity, style in _fixed_entity_styles().items():
            self._style(entity, lambda style=style: style)
        for entity, (name, color) in SCALAR_SERIES.items():
            self._style(entity, lambda name=name, color=color: rr.SeriesLines(names=name, colors=color, widths=1.5))

    def _log_now(self, entity: str, archetype: Any) -> None:
        """Log ``archetype`` directly at the current tick (markers, clears): the stream's time is set first.

        Setting the stream's time costs ~5 us, and most ticks log nothing directly, so it is set here, only when
        it is not already the current tick's (the same times as setting it at the start of every tick).
        """
        if self._time_tick is not None and self._stream_tick != self._time_tick:
            self._rec.set_time("tick", sequence=self._time_tick)
            self._rec.set_time("sim_time", duration=self._t_s)
            self._stream_tick = self._time_tick
        self._rec.log(entity, archetype)

    def _style(self, entity: str, make_style: Callable[[], Any]) -> None:
        """Log the static style ``make_style()`` of ``entity`` the first time the entity is seen."""
        if entity not in self._styled:
            self._styled.add(entity)
            self._rec.log(entity, make_style(), static=True)

    # --- buffered rows ------------------------------------------------------------------------------------

    def _row(self, entity: str, kind: str) -> _EntityColumns:
        buf = self._columns.get(entity)
        if buf is None:
            z = _layer_z(entity) if kind in ("strips", "points", "ellipses", "circles") else 0.0
            buf = self._columns[entity] = _EntityColumns(kind, z)
        return buf

    def _strips(self, entity: str, strips: list[np.ndarray]) -> None:
        points, lengths = _as_strips(strips)  # np.concatenate copies, so views of caller arrays are safe
        self._row(entity, "strips").add(self._tick, self._t_s, points, lengths)

    def _ellipses(self, entity: str, means: np.ndarray, covariances: np.ndarray) -> None:
        """Covariance ellipses (95 %, at least MIN_ELLIPSE_SEMI_AXIS_M) of means (K, 2) and covariances (K, 2, 2).

        Drawn at the flush (:class:`_EntityColumns` kind ``ellipses``); copies, as the buffer outlives the tick.
        """
        row = self._row(entity, "ellipses")
        row.add(self._tick, self._t_s, (np.array(means, dtype=float), np.array(covariances, dtype=float)))

    def _circles(self, entity: str, centres: np.ndarray, radii: np.ndarray) -> None:
        """Circles of centres (K, 2) and radii (K,), drawn at the flush (kind ``circles``); copies."""
        self._row(entity, "circles").add(self._tick, self._t_s, (np.array(centres, dtype=float),
                                                                 np.array(radii, dtype=float)))  # fmt: skip

    def _segments(self, entity: str, segments: np.ndarray) -> None:
        """(S, 2, 2) two-point strips."""
        lengths = _uniform_lengths(len(segments), 2)
        self._row(entity, "strips").add(self._tick, self._t_s, segments.reshape(-1, 2), lengths)

    def _points(self, entity: str, points: np.ndarray) -> None:
        # a copy: the buffer outlives the tick and the caller may reuse its arrays
        self._row(entity, "points").add(self._tick, self._t_s, np.array(_xy(points)))

    def _scalar(self, entity: str, value: float) -> None:
        v = float(value)
        self._row(entity, "scalar").add(self._tick, self._t_s, v if math.isfinite(v) else np.nan)

    def _text(self, entity: str, level: str, text: str, tick: int | None = None) -> None:
        # no static style for text logs: a static level would override every row's own level
        self._row(entity, "text").add(self._tick if tick is None else tick, self._t_s, (str(level), str(text)))

    def flush(self) -> None:
        """Write every buffered row to the file (called every ``flush_every_ticks`` ticks and on close)."""
        indexes: dict = {}  # most entities have a row at every tick: one pair of time columns serves them all
        for entity, buf in self._columns.items():
            buf.send(self._rec, entity, indexes)

    # --- per tick -----------------------------------------------------------------------------------------

    def log_tick(self, rec: TickRecord) -> None:
        """Log everything of one control tick at ``sim_time = rec.t_s`` and ``tick`` = running tick index."""
        if self._closed:
            raise RuntimeError(f"EpisodeRecorder for {self.path} is closed")
        if not self._static_done:
            self.log_static()
        self._t_s = float(rec.t_s)
        self._time_tick = self._tick  # rows carry their own times; the stream's is set before a direct log
        self._steps_cache.clear()
        self._log_robot(rec)
        self._log_scan(rec)
        self._log_obstacles(rec)
        self._points("world/detections", rec.detections_m)
        self._log_tracks(rec.tracks, rec.predictions)
        self._log_tracking_errors(rec)
        self._log_plan(rec)
        for event in rec.events:
            self._event(event.source, event.level, event.text)
        if self._tick == 0:
            self._scalar("metrics/zero_m", 0.0)
        self._scalar("metrics/clearance_m", rec.min_clearance_m)
        self._scalar("metrics/goal_dist_m", rec.goal_dist_m)
        self._scalar("metrics/speed_mps", rec.v_mps)
        self._scalar("metrics/omega_radps", rec.omega_radps)
        self._scalar("timing/estimator_ms", rec.estimator_ms)
        self._scalar("timing/planner_ms", rec.planner_ms)
        self._tick += 1
        if self._tick % self.flush_every_ticks == 0:
            self.flush()

    def log_event(self, source: str, level: str, text: str) -> None:
        """Add a text-log entry under ``events/<source>`` at the last logged tick (e.g. how the episode ended)."""
        if self._closed:
            raise RuntimeError(f"EpisodeRecorder for {self.path} is closed")
        self._event(source, level, text, tick=max(self._tick - 1, 0))

    def _event(self, source: str, level: str, text: str, tick: int | None = None) -> None:
        """A text-log entry and, for the events that have a place, a marker on the map at the robot."""
        self._text(f"events/{source}", level, text, tick)
        marker = _event_marker(source, level, text, self._t_s)
        if marker is not None:
            color, radius_m, label = marker
            self._mark(source, self._robot_xy, color, radius_m, label)

    def _mark(self, group: str, xy: np.ndarray, color: tuple[int, ...], radius_m: float, label: str = "") -> None:
        markers = self._markers.setdefault(group, _Markers(MAX_MARKERS))
        markers.add(xy, color, radius_m, label)
        self._log_now(f"world/events/{group}", markers.archetype())

    def _log_plan(self, rec: TickRecord) -> None:
        """Planned trajectory and avoided discs every tick; the global path only at the ticks where it changes."""
        plan = [] if rec.planned_path_m is None or len(rec.planned_path_m) < 2 else [_xy(rec.planned_path_m)]
        self._strips("world/plan", plan)
        discs = np.asarray(rec.obstacle_discs_m if rec.obstacle_discs_m is not None else np.empty((0, 3)), dtype=float)
        discs = discs.reshape(-1, 3)
        self._circles("world/plan/obstacle_discs", discs[:, :2], discs[:, 2])
        # a command without a global path (a fallback, a wait) leaves the last one on screen
        if rec.global_path_m is None or len(rec.global_path_m) < 2:
            return
        path = _xy(rec.global_path_m)
        if self._global_path is not None and np.array_equal(path, self._global_path):
            return
        self._global_path = path.copy()
        self._strips("world/plan/global", [path])

    def _log_robot(self, rec: TickRecord) -> None:
        x, y, theta = (float(v) for v in rec.pose[:3])
        r = self.robot_radius_m
        centre = np.array([x, y])
        self._robot_xy = centre
        heading = np.array([centre, centre + 1.5 * r * np.array([np.cos(theta), np.sin(theta)])])
        self._strips("world/robot", [circle_strip(centre, r), heading])
        self._trail.append(x, y)
        trail = self._trail.points()
        self._strips("world/robot/path", [trail] if len(trail) >= 2 else [])

    def _log_scan(self, rec: TickRecord) -> None:
        scan = rec.scan
        ends = scan.endpoints()
        segments = np.empty((len(ends), 2, 2))  # (R, 2, 2): origin, end (filled in place: np.stack costs 7x more)
        segments[:, 0] = scan.origin_m
        segments[:, 1] = ends
        kind = classify_hits(ends, scan.hit, rec.obstacle_xy_m, rec.obstacle_radii_m)
        self._segments("world/rays/hits", segments[kind == 1])
        self._segments("world/rays/obstacle_hits", segments[kind == 2])
        self._segments("world/rays/misses", segments[kind == 0])

    def _log_obstacles(self, rec: TickRecord) -> None:
        names = set()
        # every obstacle's label point in one expression (its circle is drawn at the flush)
        xy = np.asarray(rec.obstacle_xy_m, dtype=float).reshape(-1, 2)
        radii = np.asarray(rec.obstacle_radii_m, dtype=float).reshape(-1)
        # the viewer hangs a label below its point: anchored just south of the circle, it never covers it
        labels = xy - np.stack([np.zeros(len(radii)), radii + OBSTACLE_LABEL_OFFSET_M], axis=1)
        for k, oid in enumerate(rec.obstacle_ids):
            name = rec.obstacle_names[k] if k < len(rec.obstacle_names) else str(int(oid))
            base = self._obstacle_paths.get(name)
            if base is None:
                base = self._obstacle_paths[name] = f"world/obstacles/{rr.escape_entity_path_part(name)}"
                self._style(f"{base}/truth", lambda: rr.LineStrips3D.from_fields(colors=_TRUTH_COLOR, radii=0.02))
                self._style(f"{base}/label", lambda name=name: rr.Points3D.from_fields(
                    colors=_TRUTH_COLOR, radii=0.01, labels=[name], show_labels=True))  # fmt: skip
            names.add(base)
            self._circles(f"{base}/truth", xy[k : k + 1], radii[k : k + 1])
            self._points(f"{base}/label", labels[k : k + 1])
        for gone in self._obstacle_names - names:
            self._log_now(gone, rr.Clear(recursive=True))
        self._obstacle_names = names

    def _style_track(self, tid: int) -> None:
        if tid in self._styled_tracks:
            return
        self._styled_tracks.add(tid)
        base, color = f"world/tracks/{tid}", track_color(tid)
        self._style(f"{base}/estimate", lambda: rr.Points3D.from_fields(
            colors=color, radii=0.05, labels=[f"track {tid}"], show_labels=False))  # fmt: skip
        self._style(f"{base}/covariance", lambda: rr.LineStrips3D.from_fields(colors=color, radii=0.02))
        self._style(f"{base}/prediction", lambda: rr.LineStrips3D.from_fields(colors=color + (150,), radii=0.012))
        self._style(f"{base}/prediction/ellipses", lambda: rr.LineStrips3D.from_fields(colors=color + (110,),
                                                                                        radii=0.008))  # fmt: skip

    def _log_tracks(self, tracks: list[TrackEstimate], predictions: list[PredictedPath]) -> None:
        positions = {int(tr.track_id): np.asarray(tr.position_m, dtype=float)[:2] for tr in tracks}
        # the ellipses are drawn at the flush, all of an entity's rows at once (kind "ellipses")
        for tr in tracks:
            tid = int(tr.track_id)
            self._style_track(tid)
            position = positions[tid][None, :]
            self._points(f"world/tracks/{tid}/estimate", position)
            self._ellipses(f"world/tracks/{tid}/covariance", position, np.asarray(tr.covariance)[None, :2, :2])
        predicted = set()
        for path in predictions:
            tid = int(path.track_id)
            predicted.add(tid)
            self._style_track(tid)
            means = _xy(path.means_m)
            steps = self._prediction_steps(path.times_s)
            # the predicted line starts at the current estimate, so a one-step horizon still draws a segment
            line = np.vstack([positions[tid], means]) if tid in positions else means
            self._strips(f"world/tracks/{tid}/prediction", [line] if len(line) >= 2 else [])
            self._ellipses(f"world/tracks/{tid}/prediction/ellipses", means[steps],
                           np.asarray(path.covariances)[steps])  # fmt: skip
        self._track_lifecycle(positions)
        self._clear_stale_predictions(set(positions), predicted)

    def _prediction_steps(self, times_s: np.ndarray) -> list:
        """:func:`prediction_steps` at this tick, once per distinct horizon (the tracks of a tick share theirs)."""
        times = np.asarray(times_s, dtype=float)
        key = (times.tobytes(), self._t_s)
        steps = self._steps_cache.get(key)
        if steps is None:
            steps = self._steps_cache[key] = prediction_steps(times, self._t_s)
        return list(steps)

    def _track_lifecycle(self, positions: dict[int, np.ndarray]) -> None:
        """Text-log entries and map markers for tracks born and deleted at this tick; clear the deleted ones."""
        for tid in sorted(set(positions) - set(self._track_xy)):
            x, y = positions[tid]
            self._text("events/tracks", "INFO", f"track {tid} born at ({x:.2f}, {y:.2f}) m")
            self._mark("tracks", positions[tid], track_color(tid), 0.07)
            self._track_born_s[tid] = self._t_s
        for tid in sorted(set(self._track_xy) - set(positions)):
            x, y = self._track_xy[tid]
            life_s = self._t_s - self._track_born_s.pop(tid, self._t_s)
            self._text("events/tracks", "INFO", f"track {tid} deleted at ({x:.2f}, {y:.2f}) m after {life_s:.1f} s")
            self._mark("tracks", self._track_xy[tid], _DELETED_COLOR, 0.07)
            self._log_now(f"world/tracks/{tid}", rr.Clear(recursive=True))
        self._track_xy = {tid: xy.copy() for tid, xy in positions.items()}

    def _clear_stale_predictions(self, track_ids: set[int], predicted_ids: set[int]) -> None:
        """Clear the predictions of live tracks that no longer have one."""
        for stale in (self._prediction_ids - predicted_ids) & track_ids:
            self._log_now(f"world/tracks/{stale}/prediction", rr.Clear(recursive=True))
        self._prediction_ids = predicted_ids

    def _log_tracking_errors(self, rec: TickRecord) -> None:
        """Distance of every track that follows an obstacle to that obstacle, one series per track."""
        for track, xy in zip(rec.obstacle_tracks, rec.obstacle_xy_m, strict=True):
            if track is None:
                continue
            tid = int(track.track_id)
            entity = f"tracking/error_m/{tid}"
            self._style(entity, lambda tid=tid: rr.SeriesLines(names=f"track {tid}", colors=track_color(tid),
                                                                widths=1.5))  # fmt: skip
            self._scalar(entity, float(np.linalg.norm(np.asarray(track.position_m)[:2] - xy)))

    # --- end ----------------------------------------------------------------------------------------------

    def close(self) -> None:
        """Flush everything and finalise the file (footer written); safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        if not self._static_done:
            self.log_static()
        if self._tick > 1:  # the zero line of the clearance plot spans the episode
            self._row("metrics/zero_m", "scalar").add(self._tick - 1, self._t_s, 0.0)
        self.flush()
        self._rec.flush()
        self._rec.disconnect()

    @property
    def ticks_logged(self) -> int:
        """Number of ticks logged so far."""
        return self._tick


def _event_marker(source: str, level: str, text: str, t_s: float) -> tuple[tuple[int, ...], float, str] | None:
    """Colour, radius [m] and label of the map marker of an event, or ``None`` for events without one."""
    lower = text.lower()
    if source == "episode":
        if lower.startswith("collision"):
            return _COLLISION_COLOR, 0.14, f"collision {t_s:.2f} s"
        if lower.startswith("episode ends:"):
            status = (lower.removeprefix("episode ends:").split() or ["end"])[0]
            # a collision ending sits on the collision's own marker: no second label there
            return (
                _LEVEL_COLORS.get(level, _DELETED_COLOR),
                0.12,
                "" if status == "collision" else f"{status} {t_s:.2f} s",
            )
        return None
    if source == "planner":
        if level == "WARN":
            return _FALLBACK_COLOR, 0.09, ""
        return _REPLAN_COLOR, 0.06, ""
    return None


def _xy(points: np.ndarray) -> np.ndarray:
    """(N, 2) float array of the first two columns (accepts empty input)."""
    a = np.asarray(points, dtype=float)
    if a.size == 0:
        return np.empty((0, 2))
    return a.reshape(-1, a.shape[-1])[:, :2]


def _static_outline(obstacle: StaticObstacleSpec) -> np.ndarray:
    if obstacle.shape == "box":
        return box_strip(obstacle.center, obstacle.size, obstacle.yaw_rad)
    return circle_strip(np.array(obstacle.center), obstacle.radius_m)


# Reading back and viewing
# ---------------------------------------------------------------------------------------------------------


def recording_summary(path: str | Path) -> dict[str, Any]:
    """Read an ``.rrd`` back: its ids, entity paths with row counts, tick and time span, and blueprint views.

    Returns:
        A dict with ``application_id``, ``recording_id``, ``entities`` (entity path without the leading ``/`` ->
        ``{"static_rows": n, "rows": m}`` where ``m`` counts rows on the ``sim_time`` timeline; internal
        ``__properties`` entities are left out), ``num_ticks`` (distinct values of the ``tick`` timeline),
        ``sim_time_s`` (``[first, last]`` or ``None``), ``timelines``, ``blueprint_views`` (view class
        identifiers of the embedded blueprint, e.g. ``["2D", "TimeSeries"]``; empty when there is none) and
        ``events``: every text-log entry as ``{"tick", "t_s", "entity", "level", "text"}``, in time order.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such recording")
    reader = RrdReader(p)
    stores = reader.recordings()
    if not stores:
        raise ValueError(f"{p}: the file holds no recording")
    entities: dict[str, dict[str, int]] = {}
    timelines: set[str] = set()
    ticks: set[int] = set()
    events: list[dict[str, Any]] = []
    t_min, t_max = np.inf, -np.inf
    name = None
    for chunk in reader.stream(store=stores[0]):
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            name = name or _recording_name(chunk.to_record_batch())
            continue
        counts = entities.setdefault(entity, {"static_rows": 0, "rows": 0})
        if chunk.is_static:
            counts["static_rows"] += chunk.num_rows
            continue
        names = chunk.timeline_names
        timelines.update(names)
        if "sim_time" not in names and "tick" not in names:
            continue
        counts["rows"] += chunk.num_rows
        batch = chunk.to_record_batch()
        if "tick" in names:
            ticks.update(batch.column("tick").to_pylist())
        if "sim_time" in names:
            ns = batch.column("sim_time").cast("int64").to_numpy()
            t_min, t_max = min(t_min, ns.min() * 1e-9), max(t_max, ns.max() * 1e-9)
        events.extend(_text_log_rows(entity, batch))
    events.sort(key=lambda e: (e["t_s"] if e["t_s"] is not None else -np.inf, e["entity"]))  # stable within a tick
    return {
        "path": str(p),
        "application_id": stores[0].application_id,
        "recording_id": stores[0].recording_id,
        "recording_name": name,
        "entities": dict(sorted(entities.items())),
        "num_ticks": len(ticks),
        "sim_time_s": [float(t_min), float(t_max)] if np.isfinite(t_min) else None,
        "timelines": sorted(timelines),
        "blueprint_views": _blueprint_views(reader),
        "events": events,
    }


def _recording_name(batch: pa.RecordBatch) -> str | None:
    """The recording's name from a ``__properties`` chunk (``None`` if it holds none)."""
    for col in batch.schema.names:
        if col.endswith(":name") and "RecordingInfo" in col:
            values = [v for v in batch.column(col).to_pylist() if v]
            if values:
                return values[0][0] if isinstance(values[0], list) else values[0]
    return None


def entity_rows(path: str | Path, entity: str, component: str, timeline: str = "tick") -> dict[Any, Any]:
    """One component of one entity read back from an ``.rrd``: ``{time on timeline: value}`` (static rows: key None).

    ``component`` is the column name, e.g. ``"Points3D:positions"``, ``"LineStrips3D:strips"``,
    ``"Scalars:scalars"``, ``"TextLog:text"``; ``entity`` has no leading ``/``.
    """
    rows: dict[Any, Any] = {}
    for chunk in RrdReader(Path(path)).stream().filter(content=entity):
        if chunk.entity_path != "/" + entity:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        values = batch.column(component).to_pylist()
        if chunk.is_static:
            rows[None] = values[-1]
        elif timeline in batch.schema.names:
            rows.update(zip(batch.column(timeline).to_pylist(), values, strict=True))
    return dict(sorted(rows.items(), key=lambda kv: (kv[0] is not None, kv[0] if kv[0] is not None else 0)))


def _text_log_rows(entity: str, batch: pa.RecordBatch) -> list[dict[str, Any]]:
    """The ``TextLog`` entries of one chunk's record batch (none if it holds no text)."""
    cols = batch.schema.names
    if "TextLog:text" not in cols:
        return []
    n = batch.num_rows
    ticks = batch.column("tick").to_pylist() if "tick" in cols else [None] * n
    times = batch.column("sim_time").cast("int64").to_pylist() if "sim_time" in cols else [None] * n
    levels = batch.column("TextLog:level").to_pylist() if "TextLog:level" in cols else [None] * n
    rows = []
    for tick, ns, level, texts in zip(ticks, times, levels, batch.column("TextLog:text").to_pylist(), strict=True):
        for k, text in enumerate(texts or []):
            lv = level[k] if level and k < len(level) else None
            rows.append({"tick": tick, "t_s": None if ns is None else ns * 1e-9, "entity": entity, "level": lv,
                         "text": text})  # fmt: skip
    return rows


def _blueprint_views(reader: RrdReader) -> list[str]:
    views: list[str] = []
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            if "ViewBlueprint:class_identifier" in batch.schema.names:
                for value in batch.column("ViewBlueprint:class_identifier").to_pylist():
                    views.extend(value if isinstance(value, list) else [value])
    return sorted(v for v in views if v)


def format_recording_summary(summary: dict[str, Any]) -> str:
    """Human-readable lines of a :func:`recording_summary` (for ``sdaenav view``)."""
    span = summary["sim_time_s"]
    span_txt = f"{span[0]:.2f}-{span[1]:.2f} s" if span else "no timed data"
    lines = [
        f"{summary['path']}: application {summary['application_id']}, recording {summary['recording_id']}"
        + (f" ({summary['recording_name']})" if summary.get("recording_name") else ""),
        f"{summary['num_ticks']} ticks, sim_time {span_txt}, blueprint views: "
        + (", ".join(summary["blueprint_views"]) or "none"),
    ]
    width = max((len(e) for e in summary["entities"]), default=0)
    for entity, counts in summary["entities"].items():
        kind = f"{counts['rows']} rows" if counts["rows"] else "static"
        lines.append(f"  {entity:<{width}}  {kind}")
    events = summary.get("events", [])
    if events:
        lines.append(
            f"{len(events)} events"
            + (f" (the first {MAX_SUMMARY_EVENTS}):" if len(events) > MAX_SUMMARY_EVENTS else ":")
        )
    for e in events[:MAX_SUMMARY_EVENTS]:
        t = "" if e["t_s"] is None else f"{e['t_s']:8.2f} s"
        lines.append(f"  {t}  {e['level'] or '':<5}  {e['entity']}: {e['text']}")
    return "\n".join(lines)


def _has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _viewer_executable() -> str | None:
    beside_python = Path(sys.executable).parent / "rerun"
    if beside_python.is_file() and os.access(beside_python, os.X_OK):
        return str(beside_python)
    return shutil.which("rerun")


def open_viewer(paths: str | Path | Sequence[str | Path]) -> str:
    """Open one or several recordings in one Rerun viewer when a display is available; otherwise say how.

    The recordings share the application id ``sdaenav`` and so the blueprint; the viewer lists each under its name
    (scenario, estimator, planner, seed) and shows the selected one. The viewer is started as a detached process
    (never waited for), so this returns at once either way.
    """
    files = [Path(paths)] if isinstance(paths, str | Path) else [Path(p) for p in paths]
    for p in files:
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such recording")
    names = " ".join(str(p) for p in files)
    how = (f"open {'it' if len(files) == 1 else 'them'} with `rerun {names}` on a machine with a display, or "
           f"`rerun --web-viewer {names}` to view {'it' if len(files) == 1 else 'them'} in a browser")  # fmt: skip
    if not _has_display():
        return f"no display available: {how}"
    exe = _viewer_executable()
    if exe is None:
        return f"the `rerun` viewer executable was not found: {how}"
    proc = subprocess.Popen(
        [exe, *(str(p) for p in files)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    return f"opened {names} in the Rerun viewer (pid {proc.pid})"
