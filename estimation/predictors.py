"""Obstacle predictors that bracket the trackers for planning: the true future (the limit) and raw detections.

- ``ground-truth-future``: the tracks are the true current states (as ``ground-truth``) and the predicted paths
  are the obstacles' true future centres, read from the simulation's motion schedule through
  :attr:`ObstacleTruth.future_positions`, with zero covariance. No predictor can do better: it is the upper
  bound of planning with predictions.
- ``raw-cv``: constant-velocity extrapolation of the raw detections, no filter. Each tick's detections are
  associated with the tracks' previous detections by global nearest neighbour inside a gate
  (``scipy.optimize.linear_sum_assignment``); the velocity is the finite difference of the last two detections
  of a track; an unmatched detection starts a track with a new id, reported once it has ``min_detections``
  (default 2: once it has a velocity, so a one-off clutter detection never reaches the planner); a track is
  dropped after more than ``max_misses`` ticks in a row without a detection and coasts at its velocity until
  then. It is what a planner gets without any tracking.

Uncertainty of ``raw-cv`` (per axis; detections z_k = p_k + w_k with independent w_k ~ N(0, sigma^2) and
dt = t_k - t_j the time since the track's previous detection z_j)::

    position  p = z_k                Var p = sigma^2
    velocity  v = (z_k - z_j) / dt   Var v = 2 sigma^2 / dt^2,  Cov(p, v) = Cov(w_k, (w_k - w_j) / dt) = sigma^2 / dt

so a prediction T ahead, p + T v, has the variance sigma^2 (1 + 2 T / dt + 2 T^2 / dt^2): an honest, quickly
growing uncertainty. sigma is the sensor's nominal sigma (``EstimatorInput.nominal_sigma_m``) unless set.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from estimation.field_types import check_field_types
from estimation.interfaces import (
    EstimatorInput,
    GroundTruthEstimator,
    ObstacleEstimator,
    ObstacleTruth,
    PredictedPath,
    TrackEstimate,
    constant_velocity_prediction,
)

GATE_M = 0.5  # largest distance between a track's previous detection and this tick's [m] (5 m/s at 0.1 s)
OUT_OF_GATE_COST = 1e9  # assignment cost of a pair outside the gate (finite: linear_sum_assignment needs it)
FIRST_SPEED_SIGMA_MPS = 1.0  # velocity sigma of a track seen once (its velocity is unknown) [m/s]
RAW_RADIUS_M = 0.3  # radius reported for every raw track [m] (detections carry none; the tracker's default)


# ---------------------------------------------------------------------------------------------------------
# Pure functions
# ---------------------------------------------------------------------------------------------------------


def finite_difference_covariance(sigma_m: float, dt_s: float) -> np.ndarray:
    """(4, 4) covariance of [x, y, vx, vy] = [z_k, (z_k - z_j) / dt] for independent detection noise sigma.

    Per axis: Var p = sigma^2, Var v = 2 sigma^2 / dt^2, Cov(p, v) = sigma^2 / dt (the axes are independent).
    """
    var = sigma_m**2
    block = np.array([[var, var / dt_s], [var / dt_s, 2.0 * var / dt_s**2]])
    return np.kron(block, np.eye(2))


def first_sighting_covariance(sigma_m: float, speed_sigma_mps: float) -> np.ndarray:
    """(4, 4) covariance of a track seen once: position sigma^2, velocity ``speed_sigma_mps``^2, uncorrelated."""
    return np.diag([sigma_m**2] * 2 + [speed_sigma_mps**2] * 2)


def extrapolate_state(
    position_m: np.ndarray, velocity_mps: np.ndarray, covariance: np.ndarray, tau_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity state [x, y, vx, vy] and covariance ``tau_s`` later: x' = F x, P' = F P F^T.

    F = [[I, tau I], [0, I]]; no process noise (the raw predictor claims nothing beyond the finite difference).
    """
    f = np.eye(4)
    f[0, 2] = f[1, 3] = tau_s
    x = np.concatenate([position_m, velocity_mps])
    return f @ x, f @ covariance @ f.T


def nearest_neighbour_pairs(previous_m: np.ndarray, detections_m: np.ndarray, gate_m: float) -> list[tuple[int, int]]:
    """(track index, detection index) pairs of the global nearest-neighbour assignment within ``gate_m``.

    Minimises the summed distance over one-to-one pairs (Hungarian algorithm); pairs farther than ``gate_m``
    are left unassigned.
    """
    if len(previous_m) == 0 or len(detections_m) == 0:
        return []
    dist = np.linalg.norm(previous_m[:, None, :] - detections_m[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(np.where(dist <= gate_m, dist, OUT_OF_GATE_COST))
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if dist[r, c] <= gate_m]


def _finite_rows(points_m: np.ndarray) -> np.ndarray:
    """(M, 2) float rows of ``points_m`` with every non-finite row dropped (accepts empty input)."""
    pts = np.asarray(points_m, dtype=float).reshape(-1, 2)
    return pts[np.all(np.isfinite(pts), axis=1)]


# ---------------------------------------------------------------------------------------------------------
# The true future
# ---------------------------------------------------------------------------------------------------------


@dataclass
class GroundTruthFutureEstimator(GroundTruthEstimator):
    """True current states as tracks and true future centres as predictions (zero covariance): the planning limit.

    Needs :attr:`ObstacleTruth.future_positions` (the episode loop fills it from the motion schedule). Tracks it
    did not make itself (no true obstacle with their id) are predicted with constant velocity.

    Attributes:
        position_var_m2: variance on the diagonal of the reported and predicted position covariances [m^2].
    """

    name: str = field(default="ground-truth-future", init=False)
    _truth: ObstacleTruth | None = field(default=None, init=False, repr=False)

    def reset(self) -> None:
        """Forget the last tick's truth."""
        self._truth = None

    def step(self, tick: EstimatorInput) -> list[TrackEstimate]:
        """Copy the true states into tracks and keep the truth (with its future) for :meth:`predict_paths`."""
        if tick.truth is None or tick.truth.future_positions is None:
            raise ValueError("the ground-truth-future estimator needs EstimatorInput.truth.future_positions")
        self._truth = tick.truth
        return super().step(tick)

    def predict_paths(
        self, tracks: list[TrackEstimate], horizon_steps: int, dt_s: float, t_s: float
    ) -> list[PredictedPath]:
        """The true centres at t_s + k dt, k = 1..``horizon_steps``, of every track's obstacle."""
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
        truth = self._truth
        index = {} if truth is None else {int(i): k for k, i in enumerate(truth.ids)}
        times = t_s + dt_s * np.arange(1, horizon_steps + 1)
        known = [int(tr.track_id) in index for tr in tracks]
        future = truth.future_positions(times) if any(known) else None  # (K, N, 2), one schedule look-up
        cov = np.broadcast_to(self.position_var_m2 * np.eye(2), (horizon_steps, 2, 2))
        paths = []
        for tr, ok in zip(tracks, known, strict=True):
            if not ok:
                paths.append(constant_velocity_prediction(tr, horizon_steps, dt_s, t_s))
                continue
            means = np.array(future[:, index[int(tr.track_id)]], dtype=float)
            paths.append(PredictedPath(tr.track_id, times.copy(), means, cov.copy(), tr.radius_m))
        return paths


# ---------------------------------------------------------------------------------------------------------
# Raw constant velocity
# ---------------------------------------------------------------------------------------------------------


@dataclass
class _RawTrack:
    """One raw track: its last detection, the finite-difference velocity and how it was obtained."""

    track_id: int
    z_m: np.ndarray  # last detection [m]
    t_s: float  # time of the last detection [s]
    velocity_mps: np.ndarray
    dt_s: float | None = None  # time between the last two detections [s]; None: seen once
    misses: int = 0  # ticks in a row without a detection
    detections: int = 1


@dataclass
class RawCvEstimator(ObstacleEstimator):
    """Constant-velocity extrapolation of raw detections (finite-difference velocity, no filter).

    Attributes:
        gate_m: a detection continues a track only within this distance of the track's previous detection [m].
        max_misses: a track survives this many ticks in a row without a detection, then it is dropped [ticks].
        min_detections: a track is reported once it has this many detections (1: from its first, at zero
            velocity with ``first_speed_sigma_mps``) [detections].
        position_sigma_m: detection sigma of the covariances [m]; ``None``: the tick's ``nominal_sigma_m``.
        first_speed_sigma_mps: velocity sigma of a track seen once (its velocity is reported as zero) [m/s].
        radius_m: obstacle radius reported for every track [m].
    """

    gate_m: float = GATE_M
    max_misses: int = 1
    min_detections: int = 2
    position_sigma_m: float | None = None
    first_speed_sigma_mps: float = FIRST_SPEED_SIGMA_MPS
    radius_m: float = RAW_RADIUS_M
    name: str = field(default="raw-cv", init=False)
    _tracks: list[_RawTrack] = field(default_factory=list, init=False, repr=False)
    _next_id: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        """Check the settings (types first)."""
        check_field_types(self, f"{self.name} settings")
        if not self.gate_m > 0.0:
            raise ValueError(f"gate_m must be > 0, got {self.gate_m}")
        if self.max_misses < 0:
            raise ValueError(f"max_misses must be >= 0, got {self.max_misses}")
        if self.min_detections < 1:
            raise ValueError(f"min_detections must be >= 1, got {self.min_detections}")

    def reset(self) -> None:
        """Forget every track and restart the ids at 0."""
        self._tracks = []
        self._next_id = 0

    def step(self, tick: EstimatorInput) -> list[TrackEstimate]:
        """Associate the detections with the previous ones, difference the matched, start tracks on the rest."""
        t = float(tick.t_s)
        dets = _finite_rows(tick.detections_m)
        previous = np.array([tr.z_m for tr in self._tracks]).reshape(-1, 2)
        pairs = nearest_neighbour_pairs(previous, dets, self.gate_m)
        matched_tracks = {k for k, _ in pairs}
        for k, m in pairs:
            tr = self._tracks[k]
            dt = t - tr.t_s
            if dt <= 0.0:  # a repeated time stamp carries no velocity information: keep the track as it is
                continue
            tr.velocity_mps, tr.dt_s = (dets[m] - tr.z_m) / dt, dt
            tr.z_m, tr.t_s, tr.misses, tr.detections = dets[m].copy(), t, 0, tr.detections + 1
        for k, tr in enumerate(self._tracks):
            if k not in matched_tracks:
                tr.misses += 1
        self._tracks = [tr for tr in self._tracks if tr.misses <= self.max_misses]
        for m in sorted(set(range(len(dets))) - {m for _, m in pairs}):
            self._tracks.append(_RawTrack(self._next_id, dets[m].copy(), t, np.zeros(2)))
            self._next_id += 1
        sigma = float(tick.nominal_sigma_m if self.position_sigma_m is None else self.position_sigma_m)
        return [self._estimate(tr, t, sigma) for tr in self._tracks if tr.detections >= self.min_detections]

    def _estimate(self, tr: _RawTrack, t_s: float, sigma_m: float) -> TrackEstimate:
        """The track extrapolated to ``t_s`` (a track missed at this tick coasts on its velocity)."""
        if tr.dt_s is None:
            cov = first_sighting_covariance(sigma_m, self.first_speed_sigma_mps)
        else:
            cov = finite_difference_covariance(sigma_m, tr.dt_s)
        x, p = extrapolate_state(tr.z_m, tr.velocity_mps, cov, t_s - tr.t_s)
        return TrackEstimate(
            track_id=tr.track_id,
            position_m=x[:2],
            velocity_mps=x[2:],
            covariance=p,
            measurement_cov=sigma_m**2 * np.eye(2),
            radius_m=self.radius_m,
        )
