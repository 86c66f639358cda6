"""The interface every measurement-noise (R) estimator implements.

The tracker gives each track its own estimator instance (built by a zero-argument factory), calls
:meth:`MeasurementNoiseEstimator.estimate` just before a Kalman update to get the R to use, and
:meth:`MeasurementNoiseEstimator.feedback` right after it, so adaptive estimators can learn from the
innovation and the posterior. Measurements are 2-D positions (H picks x, y from the state).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RContext:
    """What an R estimator may look at for one update of one track.

    Attributes:
        t_s: measurement time [s].
        z: (2,) measured position [m] (never NaN: missing measurements skip the update).
        z_pred: (2,) predicted measurement H x_prior [m].
        hph: (2, 2) H P_prior H^T [m^2].
        nominal_sigma_m: the sensor's datasheet sigma [m] (the prior of adaptive estimators).
        true_sigma_m: the true noise sigma [m] where the simulation knows it (oracle only), else ``None``.
        range_m: distance from the sensor to the measured point [m], or ``None``.
    """

    t_s: float
    z: np.ndarray
    z_pred: np.ndarray
    hph: np.ndarray
    nominal_sigma_m: float
    true_sigma_m: float | None = None
    range_m: float | None = None


class MeasurementNoiseEstimator(abc.ABC):
    """Chooses the measurement-noise covariance R of one track, update by update."""

    #: name under which the estimator is chosen (``--estimator NAME``)
    name: str = ""

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget everything learnt (a new track)."""

    @abc.abstractmethod
    def estimate(self, ctx: RContext) -> np.ndarray:
        """Return the (2, 2) symmetric positive-definite R for the update described by ``ctx``."""

    def feedback(self, ctx: RContext, residual: np.ndarray, p_post: np.ndarray) -> None:  # noqa: B027
        """Learn from the update just made: ``residual`` = z - H x_post, ``p_post`` = H P_post H^T (2, 2)."""
