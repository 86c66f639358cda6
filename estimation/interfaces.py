"""Typed interfaces between the episode loop and the obstacle estimators.

Pure numpy: nothing here (or anywhere in ``estimation/``) imports MuJoCo. The episode loop hands an estimator
one :class:`EstimatorInput` per control tick and receives a list of :class:`TrackEstimate`; planners consume
:class:`PredictedPath` objects made from those tracks.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from estimation.field_types import check_field_types


@dataclass(frozen=True)
class ObstacleTruth:
    """Ground truth of every moving obstacle at one instant (known to the simulation, not to a real robot).

    Attributes:
        ids: (N,) integer obstacle ids.
        positions_m: (N, 2) world-frame centres [m].
        velocities_mps: (N, 2) world-frame velocities [m/s].
        radii_m: (N,) obstacle radii [m].
        future_positions: ``times_s (K,) -> (K, N, 2)`` true centres at any times [m] (the simulation's motion
            schedule), for the true-future predictor; ``None`` where the future is not known.
    """

    ids: np.ndarray
    positions_m: np.ndarray
    velocities_mps: np.ndarray
    radii_m: np.ndarray
    future_positions: Callable[[np.ndarray], np.ndarray] | None = None


@dataclass(frozen=True)
class EstimatorInput:
    """Everything an estimator may use at one control tick.

    Attributes:
        t_s: simulation time [s].
        detections_m: (M, 2) world-frame obstacle-centre detections from this tick's scan [m]; M may be 0.
        robot_xy_m: (2,) robot position [m] (detection noise grows with distance from here).
        nominal_sigma_m: the sensor's datasheet position sigma [m] (prior for adaptive R estimators).
        truth: ground truth, for the ground-truth estimator and oracle R; ``None`` for real logs.
        true_sigma_m: the true detection noise level [m] where the simulation knows it, else ``None``.
    """

    t_s: float
    detections_m: np.ndarray
    robot_xy_m: np.ndarray
    nominal_sigma_m: float
    truth: ObstacleTruth | None = None
    true_sigma_m: float | None = None


@dataclass(frozen=True)
class TrackEstimate:
    """One obstacle track after the update of a tick.

    Attributes:
        track_id: stable integer id of the track.
        position_m: (2,) estimated centre [m].
        velocity_mps: (2,) estimated velocity [m/s].
        covariance: (4, 4) covariance of the state [x, y, vx, vy] (m, m/s units).
        measurement_cov: (2, 2) measurement-noise covariance R used at this tick, or ``None``.
        radius_m: radius the planner should assume [m].
        truth_id: id of the true obstacle this track follows, where known (ground truth, evaluation).
    """

    track_id: int
    position_m: np.ndarray
    velocity_mps: np.ndarray
    covariance: np.ndarray
    measurement_cov: np.ndarray | None = None
    radius_m: float = 0.3
    truth_id: int | None = None


@dataclass(frozen=True)
class PredictedPath:
    """Predicted centre of one track over a planner horizon.

    Attributes:
        track_id: id of the track the prediction comes from.
        times_s: (K,) absolute times of the predicted points [s].
        means_m: (K, 2) predicted centres [m].
        covariances: (K, 2, 2) predicted position covariances [m^2].
        radius_m: obstacle radius [m].
    """

    track_id: int
    times_s: np.ndarray
    means_m: np.ndarray
    covariances: np.ndarray
    radius_m: float


class ObstacleEstimator(abc.ABC):
    """Base class of everything that turns per-tick detections into obstacle tracks."""

    #: name under which the estimator is chosen from the CLI or a scenario file
    name: str = ""

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget every track (called at the start of an episode)."""

    @abc.abstractmethod
    def step(self, tick: EstimatorInput) -> list[TrackEstimate]:
        """Predict to ``tick.t_s``, associate and update with its detections; return the current tracks."""

    def predict_paths(self, tracks: list[TrackEstimate], horizon_steps: int, dt_s: float, t_s: float):
        """Constant-velocity prediction of every track over ``horizon_steps`` steps of ``dt_s``.

        Means follow x_k = x_0 + k dt v; covariances propagate the 4x4 state covariance through
        F = [[I, dt I], [0, I]] with no process noise added (estimators with a motion model override this).
        """
        return [constant_velocity_prediction(tr, horizon_steps, dt_s, t_s) for tr in tracks]


def constant_velocity_prediction(
    track: TrackEstimate, horizon_steps: int, dt_s: float, t_s: float, accel_psd: float = 0.0
) -> PredictedPath:
    """Predict one track with the constant-velocity model over ``horizon_steps`` steps of ``dt_s``.

    With T = k dt: x_k = F(T) x_0 and P_k = F(T) P_0 F(T)^T + Q(T), F(T) = [[I, T I], [0, I]] and the
    white-acceleration Q(T) = q [[T^3/3 I, T^2/2 I], [T^2/2 I, T I]] (``accel_psd`` q in m^2/s^3). The
    continuous model composes exactly, so this equals k repeated one-step predictions, computed in one go.
    """
    if horizon_steps < 1:
        raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
    tau = dt_s * np.arange(1, horizon_steps + 1)
    pos = np.asarray(track.position_m, dtype=float)
    vel = np.asarray(track.velocity_mps, dtype=float)
    p = np.asarray(track.covariance, dtype=float)
    pxx, pxv, pvv = p[:2, :2], p[:2, 2:], p[2:, 2:]
    means = pos[None, :] + tau[:, None] * vel[None, :]
    # position block of F P F^T: Pxx + T (Pxv + Pxv^T) + T^2 Pvv
    covs = pxx[None] + tau[:, None, None] * (pxv + pxv.T)[None] + (tau**2)[:, None, None] * pvv[None]
    covs = covs + (accel_psd * tau**3 / 3.0)[:, None, None] * np.eye(2)[None]
    return PredictedPath(track.track_id, t_s + tau, means, covs, track.radius_m)


@dataclass
class GroundTruthEstimator(ObstacleEstimator):
    """Returns the true obstacle states as tracks (zero covariance): the upper bound of any tracker.

    Attributes:
        position_var_m2: variance put on the diagonal of the reported covariance [m^2] (0 = exact).
    """

    position_var_m2: float = 0.0
    name: str = field(default="ground-truth", init=False)

    def __post_init__(self) -> None:
        """Refuse a setting of the wrong type, naming it."""
        check_field_types(self, f"{self.name} settings")

    def reset(self) -> None:
        """Nothing to forget: the truth has no memory."""

    def step(self, tick: EstimatorInput) -> list[TrackEstimate]:
        """Copy ``tick.truth`` into tracks; fails if the tick carries no truth."""
        if tick.truth is None:
            raise ValueError("the ground-truth estimator needs EstimatorInput.truth (simulation only)")
        cov = np.diag([self.position_var_m2] * 2 + [0.0, 0.0])
        tr = tick.truth
        return [
            TrackEstimate(
                track_id=int(i),
                position_m=tr.positions_m[k].copy(),
                velocity_mps=tr.velocities_mps[k].copy(),
                covariance=cov.copy(),
                measurement_cov=None,
                radius_m=float(tr.radii_m[k]),
                truth_id=int(i),
            )
            for k, i in enumerate(tr.ids)
        ]
