"""Per-tick records of an episode: what the loop hands to the CSV writers and to the recorder."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimation.interfaces import PredictedPath, TrackEstimate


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
        d = np.stack([np.cos(self.angles_rad), np.sin(self.angles_rad)], axis=1)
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
        detection_truth_ids: (M,) id of the true obstacle nearest to each detection (-1 if none within 1 m).
        tracks: estimator output.
        predictions: predicted paths over the planner horizon.
        planned_path_m: (K, 2) planned path, or ``None``.
        command: (2,) commanded v [m/s] and omega [rad/s].
        planner_status: the planner's status word.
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
    detection_truth_ids: np.ndarray
    tracks: list[TrackEstimate] = field(default_factory=list)
    predictions: list[PredictedPath] = field(default_factory=list)
    planned_path_m: np.ndarray | None = None
    command: np.ndarray = field(default_factory=lambda: np.zeros(2))
    planner_status: str = "ok"
