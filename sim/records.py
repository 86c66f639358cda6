"""Per-tick records of an episode: what the loop hands to the CSV writers and to the recorder."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from estimation.interfaces import PredictedPath, TrackEstimate

MATCH_GATE_M = 1.0  # a detection or track counts for an obstacle only within this distance [m]
#: levels of an :class:`EventRecord` (the Rerun text-log levels they are recorded with)
EVENT_LEVELS = ("INFO", "WARN", "ERROR")


def match_to_truth(points: np.ndarray, truth_xy: np.ndarray, gate_m: float = MATCH_GATE_M) -> np.ndarray:
    """For every true obstacle, the index of its matched point (-1 if none), one-to-one within ``gate_m``."""
    out = -np.ones(len(truth_xy), dtype=int)
    if len(points) == 0 or len(truth_xy) == 0:
        return out
    cost = np.linalg.norm(truth_xy[:, None, :] - points[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] <= gate_m
    out[rows[ok]] = cols[ok]
    return out


def match_tracks(tracks: list[TrackEstimate], ids: np.ndarray, truth_xy: np.ndarray) -> list[TrackEstimate | None]:
    """The track of every true obstacle: by ``truth_id`` where the estimator knows it, else nearest in the gate."""
    by_truth = {t.truth_id: t for t in tracks if t.truth_id is not None}
    if by_truth:
        return [by_truth.get(int(i)) for i in ids]
    pts = np.array([t.position_m for t in tracks]).reshape(-1, 2)
    idx = match_to_truth(pts, truth_xy)
    return [tracks[j] if j >= 0 else None for j in idx]


def contact_onsets(clearances_m: np.ndarray) -> np.ndarray:
    """(T,) True at the ticks where a contact starts: clearance < 0 at this tick and not at the previous one.

    A tick's clearance is the smallest gap over the physics steps since the previous tick, so a contact that
    lasts several ticks counts once, and one that ends and starts again counts twice. NaN counts as no contact.
    """
    contact = np.asarray(clearances_m, dtype=float) < 0.0
    return contact & ~np.concatenate([[False], contact[:-1]])


@dataclass(frozen=True)
class EventRecord:
    """One message for the recording's event log.

    Attributes:
        source: who saw it: ``"planner"`` (the planner's own ``PlannerCommand.events``) or ``"episode"`` (the loop:
            contacts, the goal, the end of the episode).
        level: one of :data:`EVENT_LEVELS`.
        text: the message.
    """

    source: str
    level: str
    text: str

    def __post_init__(self) -> None:
        """Reject an unknown level."""
        if self.level not in EVENT_LEVELS:
            raise ValueError(f"event level must be one of {EVENT_LEVELS}, got {self.level!r}")


@dataclass(frozen=True)
class ScanRecord:
    """One rangefinder scan in the world frame.

    Attributes:
        origin_m: (2,) ray origin (the robot centre) [m].
        angles_rad: (R,) world-frame ray directions [rad].
        ranges_m: (R,) measured ranges [m] (noisy; equal to ``max_range_m`` where ``hit`` is False).
        hit: (R,) True where the ray returned a valid reading.
        max_range_m: sensor range [m].
    """

    origin_m: np.ndarray
    angles_rad: np.ndarray
    ranges_m: np.ndarray
    hit: np.ndarray
    max_range_m: float

    def endpoints(self) -> np.ndarray:
        """(R, 2) world-frame end point of every ray (at max range for misses)."""
        d = np.empty((len(self.angles_rad), 2))  # filled in place: np.stack's Python costs more than the maths
        d[:, 0] = np.cos(self.angles_rad)
        d[:, 1] = np.sin(self.angles_rad)
        return self.origin_m[None, :] + self.ranges_m[:, None] * d


@dataclass(frozen=True)
class TickRecord:
    """Everything that happened at one control tick.

    Attributes:
        t_s: simulation time [s].
        pose: (3,) robot x [m], y [m], theta [rad].
        v_mps: measured forward speed [m/s].
        omega_radps: measured turn rate [rad/s].
        goal_dist_m: distance from the robot centre to the goal [m].
        min_clearance_m: smallest footprint-to-obstacle gap since the previous tick [m] (< 0 means overlap).
        estimator_ms: wall time of the estimator at this tick [ms].
        planner_ms: wall time of the planner at this tick [ms].
        obstacle_ids: (N,) ids of the moving obstacles.
        obstacle_names: names of the moving obstacles, in the order of ``obstacle_ids``.
        obstacle_xy_m: (N, 2) true obstacle centres [m].
        obstacle_radii_m: (N,) obstacle radii [m].
        scan: the scan of this tick.
        detections_m: (M, 2) detected obstacle centres [m].
        tracks: estimator output.
        predictions: predicted paths over the planner horizon.
        planned_path_m: (K, 2) planned path, or ``None``.
        command: (2,) commanded v [m/s] and omega [rad/s].
        planner_status: the planner's status word ("ok", "fallback", "reached", "waiting").
        detection_ms: wall time of obstacle detection from the scan at this tick [ms].
        replanned: the planner changed its global path at this tick.
        global_path_m: (L, 2) the global path the planner follows, or ``None``.
        obstacle_discs_m: (M, 3) obstacle discs (x, y, inflated radius) [m] the planner avoided, or ``None``.
        events: messages of this tick for the event log (the planner's, then the loop's).
        obstacle_detection: (N,) derived: index into ``detections_m`` of the detection matched to each obstacle
            (-1: none within 1 m), one-to-one.
        obstacle_tracks: derived: the track following each obstacle (``None``: untracked), see :func:`match_tracks`.
    """

    t_s: float
    pose: np.ndarray
    v_mps: float
    omega_radps: float
    goal_dist_m: float
    min_clearance_m: float
    estimator_ms: float
    planner_ms: float
    obstacle_ids: np.ndarray
    obstacle_names: tuple[str, ...]
    obstacle_xy_m: np.ndarray
    obstacle_radii_m: np.ndarray
    scan: ScanRecord
    detections_m: np.ndarray
    tracks: list[TrackEstimate] = field(default_factory=list)
    predictions: list[PredictedPath] = field(default_factory=list)
    planned_path_m: np.ndarray | None = None
    command: np.ndarray = field(default_factory=lambda: np.zeros(2))
    planner_status: str = "ok"
    detection_ms: float = 0.0
    replanned: bool = False
    global_path_m: np.ndarray | None = None
    obstacle_discs_m: np.ndarray | None = None
    events: tuple[EventRecord, ...] = ()
    obstacle_detection: np.ndarray = field(init=False, repr=False)
    obstacle_tracks: tuple[TrackEstimate | None, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        """Match detections and tracks to the true obstacles once, for the outputs, metrics and plots."""
        object.__setattr__(self, "obstacle_detection", match_to_truth(self.detections_m, self.obstacle_xy_m))
        matched = match_tracks(self.tracks, self.obstacle_ids, self.obstacle_xy_m)
        object.__setattr__(self, "obstacle_tracks", tuple(matched))

    def tracking_errors_m(self) -> np.ndarray:
        """(N,) distance from each true obstacle to its track [m] (NaN where untracked)."""
        return np.array(
            [np.nan if tr is None else float(np.linalg.norm(tr.position_m - xy))
             for tr, xy in zip(self.obstacle_tracks, self.obstacle_xy_m, strict=True)]
        )  # fmt: skip
