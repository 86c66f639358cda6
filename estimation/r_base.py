"""The interface every measurement-noise (R) estimator implements.

The tracker gives each track its own estimator instance (built by a zero-argument factory), calls
:meth:`MeasurementNoiseEstimator.estimate` just before a Kalman update to get the R to use, and
:meth:`MeasurementNoiseEstimator.feedback` right after it, so adaptive estimators can learn from the
innovation and the posterior. Measurements are 2-D positions (H picks x, y from the state).

Many tracks at once (offline filtering of a large log, :mod:`estimation.trajectory_filter`): a
:class:`BatchNoiseEstimator` holds the state of N tracks' estimators in stacked arrays (row n = track n) and
answers the updates of any subset of them in one call, with the same numbers as N separate instances.
:meth:`MeasurementNoiseEstimator.batched` gives the batched twin of an estimator (same settings);
estimators without one get :class:`PerTrackBatch`, which loops over N per-track instances.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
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

    def batched(self) -> BatchNoiseEstimator | None:
        """The batched twin of this estimator (same settings, fresh state), or ``None`` when it has none."""
        return None


@dataclass(frozen=True)
class BatchRContext:
    """What the R estimators of U tracks may look at for one update each (row u: :class:`RContext` of track u).

    Attributes:
        t_s: (U,) measurement times [s].
        z: (U, 2) measured positions [m] (finite).
        z_pred: (U, 2) predicted measurements H x_prior [m].
        hph: (U, 2, 2) H P_prior H^T [m^2].
        nominal_sigma_m: (U,) the sensor's datasheet sigma [m].
        true_sigma_m: (U,) true noise sigma [m], or ``None`` where unknown.
        range_m: (U,) distance from the sensor to the measured point [m], or ``None``.
    """

    t_s: np.ndarray
    z: np.ndarray
    z_pred: np.ndarray
    hph: np.ndarray
    nominal_sigma_m: np.ndarray
    true_sigma_m: np.ndarray | None = None
    range_m: np.ndarray | None = None

    def take(self, keep: np.ndarray) -> BatchRContext:
        """The rows ``keep`` (a mask or indices) as a new batch context."""
        values = (self.t_s, self.z, self.z_pred, self.hph, self.nominal_sigma_m, self.true_sigma_m, self.range_m)
        return BatchRContext(*(None if v is None else v[keep] for v in values))

    def row(self, u: int) -> RContext:
        """The single-track context of row ``u`` (own copies of its arrays)."""
        return RContext(
            float(self.t_s[u]),
            self.z[u].copy(),
            self.z_pred[u].copy(),
            self.hph[u].copy(),
            float(self.nominal_sigma_m[u]),
            None if self.true_sigma_m is None else float(self.true_sigma_m[u]),
            None if self.range_m is None else float(self.range_m[u]),
        )


class BatchNoiseEstimator(abc.ABC):
    """The R estimators of N tracks in stacked arrays; each call serves the tracks listed in ``rows``.

    ``rows`` (U,) are distinct track indices in [0, N); ``ctx`` row u belongs to track ``rows[u]``. A call for
    track n changes only row n of the state, exactly as :meth:`MeasurementNoiseEstimator.estimate` /
    :meth:`~MeasurementNoiseEstimator.feedback` would change track n's own instance. The state is the arrays named
    by :meth:`_fresh_state` (first axis: the track), so :meth:`reset`, :meth:`restart` (a new track in a row that
    held another) and :meth:`resize` (more rows) are written once, here.
    """

    n_tracks: int = 0

    @abc.abstractmethod
    def _fresh_state(self, n_tracks: int) -> dict[str, np.ndarray]:
        """Attribute name -> state array of ``n_tracks`` fresh tracks (first axis: the track)."""

    def reset(self, n_tracks: int) -> None:
        """Start N fresh tracks (forget everything)."""
        self.n_tracks = int(n_tracks)
        for name, value in self._fresh_state(self.n_tracks).items():
            setattr(self, name, value)

    def restart(self, rows: np.ndarray) -> None:
        """Forget the tracks ``rows`` (their rows now hold new tracks)."""
        rows = np.asarray(rows, dtype=np.int64)
        for name, value in self._fresh_state(len(rows)).items():
            getattr(self, name)[rows] = value

    def resize(self, n_tracks: int) -> None:
        """Hold ``n_tracks`` rows (at least the current count): existing rows keep their state, new ones are fresh."""
        extra = int(n_tracks) - self.n_tracks
        if extra <= 0:
            return
        for name, value in self._fresh_state(extra).items():
            setattr(self, name, np.concatenate([getattr(self, name), value]))
        self.n_tracks = int(n_tracks)

    @abc.abstractmethod
    def estimate(self, rows: np.ndarray, ctx: BatchRContext) -> np.ndarray:
        """The (U, 2, 2) R of the updates of tracks ``rows`` described by ``ctx``."""

    def feedback(self, rows: np.ndarray, ctx: BatchRContext, residual: np.ndarray, p_post: np.ndarray) -> None:  # noqa: B027
        """Learn from the updates just made: ``residual`` (U, 2) = z - H x_post, ``p_post`` (U, 2, 2) = H P_post H^T."""

    def colour_ratios(self, phis: np.ndarray) -> np.ndarray:
        """This estimator's mean R on AR(1) noise of lag-1 correlation phi (J,), over its mean R on white noise.

        How far its R falls from the marginal variance when the noise is coloured; a bank member that assumes phi
        divides R by it (``TrackerSettings.q_bank_noise_correlations``). Ones here: the R is taken for the marginal
        variance (``fixed``, ``oracle``; the innovation-based estimators, whose bias on coloured noise depends on the
        filter, are not modelled). :class:`estimation.sdae_r.BatchSdaeR` measures its own.
        """
        return np.ones(len(phis))


class PerTrackBatch(BatchNoiseEstimator):
    """The batched interface over one per-track estimator per track (for estimators without a batched twin).

    Args:
        factory: zero-argument factory of a fresh per-track estimator.
    """

    def __init__(self, factory: Callable[[], MeasurementNoiseEstimator]):
        self.factory = factory
        self.estimators: list[MeasurementNoiseEstimator] = []

    def _fresh_state(self, n_tracks: int) -> dict[str, np.ndarray]:
        """No arrays: the state is in the instances."""
        return {}

    def _fresh(self) -> MeasurementNoiseEstimator:
        """A new, reset per-track estimator."""
        est = self.factory()
        est.reset()
        return est

    def reset(self, n_tracks: int) -> None:
        """N fresh (reset) per-track estimators."""
        self.n_tracks = int(n_tracks)
        self.estimators = [self._fresh() for _ in range(self.n_tracks)]

    def restart(self, rows: np.ndarray) -> None:
        """New instances for ``rows``."""
        for n in np.asarray(rows).tolist():
            self.estimators[n] = self._fresh()

    def resize(self, n_tracks: int) -> None:
        """Append fresh instances up to ``n_tracks``."""
        self.estimators += [self._fresh() for _ in range(int(n_tracks) - self.n_tracks)]
        self.n_tracks = max(self.n_tracks, int(n_tracks))

    def estimate(self, rows: np.ndarray, ctx: BatchRContext) -> np.ndarray:
        """Ask each track's estimator in turn."""
        out = np.empty((len(rows), 2, 2))
        for u, n in enumerate(np.asarray(rows).tolist()):
            out[u] = self.estimators[n].estimate(ctx.row(u))
        return out

    def feedback(self, rows: np.ndarray, ctx: BatchRContext, residual: np.ndarray, p_post: np.ndarray) -> None:
        """Feed each track's estimator in turn."""
        for u, n in enumerate(np.asarray(rows).tolist()):
            self.estimators[n].feedback(ctx.row(u), residual[u].copy(), p_post[u].copy())


def batch_estimator(
    estimator: MeasurementNoiseEstimator, factory: Callable[[], MeasurementNoiseEstimator]
) -> BatchNoiseEstimator:
    """The batched twin of ``estimator``, or a :class:`PerTrackBatch` of ``factory``'s instances when it has none."""
    twin = estimator.batched()
    return twin if twin is not None else PerTrackBatch(factory)
