"""Classical measurement-noise (R) estimators: the peers the SDAE-tuned R is measured against.

Each class is a :class:`~estimation.r_base.MeasurementNoiseEstimator` (one instance per track, built by a
zero-argument factory) and is registered by name in :data:`R_ESTIMATORS`:

* ``fixed``      R = sigma_nominal^2 I: the paper's "conventional Kalman filter".
* ``oracle``     R = sigma_true^2 I where the simulation knows it (else nominal): the practical limit.
* ``sage-husa``  Sage-Husa adaptive R with a forgetting factor b.
* ``innovation`` Mohamed & Schwarz (1999) adaptive R from a sliding window of residuals (default) or innovations.
* ``vb``         Sarkka & Nummenmaa (2009) variational-Bayes adaptive R (inverse-gamma per axis).

Adaptive estimators start from the nominal sigma of the first :class:`~estimation.r_base.RContext` they see and
never return anything below their floor (default (1e-4 m)^2 per axis), so every R is symmetric positive definite.

Each has a batched twin (``estimator.batched()``, a :class:`~estimation.r_base.BatchNoiseEstimator`) holding the
state of N tracks in stacked arrays, for the offline filter of many tracks at once; the twin's equations are the
per-track ones written on arrays, and ``tests/test_batched_filtering.py`` checks both give the same numbers.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np

from estimation.factories import FactoryRegistry
from estimation.r_base import BatchNoiseEstimator, BatchRContext, MeasurementNoiseEstimator, RContext

DEFAULT_FLOOR_M2 = 1e-8  # smallest variance any estimator returns, (1e-4 m)^2 [m^2]


def clip_to_floor(r: np.ndarray, floor_m2: float) -> np.ndarray:
    """Symmetrise ``r`` and raise its eigenvalues to at least ``floor_m2`` (projection onto the PD cone)."""
    r = 0.5 * (np.asarray(r, dtype=float) + np.asarray(r, dtype=float).T)
    if not np.all(np.isfinite(r)):
        return floor_m2 * np.eye(2)
    eigval, eigvec = np.linalg.eigh(r)
    if eigval[0] >= floor_m2:
        return r
    clipped = (eigvec * np.maximum(eigval, floor_m2)) @ eigvec.T
    return 0.5 * (clipped + clipped.T)


def clip_to_floor_batch(r: np.ndarray, floor_m2: float) -> np.ndarray:
    """:func:`clip_to_floor` of a stack (U, 2, 2): symmetrise, raise eigenvalues below ``floor_m2`` (same numbers)."""
    r = 0.5 * (np.asarray(r, dtype=float) + np.asarray(r, dtype=float).swapaxes(-1, -2))
    out = r.copy()
    bad = ~np.isfinite(r).all(axis=(1, 2))
    out[bad] = floor_m2 * np.eye(2)
    good = np.flatnonzero(~bad)
    if good.size:
        eigval, eigvec = np.linalg.eigh(r[good])
        low = eigval[:, 0] < floor_m2
        if low.any():
            vec = eigvec[low]
            clipped = (vec * np.maximum(eigval[low], floor_m2)[:, None, :]) @ vec.swapaxes(-1, -2)
            out[good[low]] = 0.5 * (clipped + clipped.swapaxes(-1, -2))
    return out


def _diag_batch(diagonal: np.ndarray) -> np.ndarray:
    """(U, 2, 2) diagonal matrices from their diagonals (U, 2)."""
    out = np.zeros((len(diagonal), 2, 2))
    out[:, 0, 0], out[:, 1, 1] = diagonal[:, 0], diagonal[:, 1]
    return out


def _isotropic_batch(sigma_m: np.ndarray, floor_m2: float) -> np.ndarray:
    """:func:`_isotropic` of (U,) sigmas: (U, 2, 2)."""
    var = np.maximum(np.asarray(sigma_m, dtype=float) ** 2, floor_m2)
    out = np.zeros((len(var), 2, 2))
    out[:, 0, 0] = out[:, 1, 1] = var
    return out


def _isotropic(sigma_m: float, floor_m2: float) -> np.ndarray:
    """sigma^2 I (2, 2), at least ``floor_m2`` on the diagonal."""
    return max(float(sigma_m) ** 2, floor_m2) * np.eye(2)


class FixedR(MeasurementNoiseEstimator):
    """R = sigma^2 I with sigma the nominal (datasheet) sigma, or ``sigma_m`` when given: the conventional KF.

    Args:
        sigma_m: fixed sigma [m] overriding the nominal one from the context; ``None`` uses the nominal.
        floor_m2: smallest variance returned [m^2].
    """

    name = "fixed"

    def __init__(self, sigma_m: float | None = None, floor_m2: float = DEFAULT_FLOOR_M2):
        self.sigma_m = sigma_m
        self.floor_m2 = floor_m2

    def reset(self) -> None:
        """Nothing to forget."""

    def estimate(self, ctx: RContext) -> np.ndarray:
        """sigma^2 I."""
        sigma = ctx.nominal_sigma_m if self.sigma_m is None else self.sigma_m
        return _isotropic(sigma, self.floor_m2)

    def batched(self) -> BatchFixedR:
        """The batched twin."""
        return BatchFixedR(self.sigma_m, self.floor_m2)


class BatchFixedR(BatchNoiseEstimator):
    """:class:`FixedR` for N tracks (stateless)."""

    def __init__(self, sigma_m: float | None = None, floor_m2: float = DEFAULT_FLOOR_M2):
        self.sigma_m = sigma_m
        self.floor_m2 = floor_m2

    def _fresh_state(self, n_tracks: int) -> dict[str, np.ndarray]:
        """Stateless."""
        return {}

    def estimate(self, rows: np.ndarray, ctx: BatchRContext) -> np.ndarray:
        """sigma^2 I per update."""
        sigma = ctx.nominal_sigma_m if self.sigma_m is None else np.full(len(rows), float(self.sigma_m))
        return _isotropic_batch(sigma, self.floor_m2)


class OracleR(MeasurementNoiseEstimator):
    """R = sigma_true^2 I where the simulation knows the true noise level, else the nominal sigma^2 I.

    Args:
        floor_m2: smallest variance returned [m^2].
    """

    name = "oracle"

    def __init__(self, floor_m2: float = DEFAULT_FLOOR_M2):
        self.floor_m2 = floor_m2

    def reset(self) -> None:
        """Nothing to forget."""

    def estimate(self, ctx: RContext) -> np.ndarray:
        """True sigma^2 I (nominal when unknown)."""
        sigma = ctx.nominal_sigma_m if ctx.true_sigma_m is None else ctx.true_sigma_m
        return _isotropic(sigma, self.floor_m2)

    def batched(self) -> BatchOracleR:
        """The batched twin."""
        return BatchOracleR(self.floor_m2)


class BatchOracleR(BatchNoiseEstimator):
    """:class:`OracleR` for N tracks (stateless)."""

    def __init__(self, floor_m2: float = DEFAULT_FLOOR_M2):
        self.floor_m2 = floor_m2

    def _fresh_state(self, n_tracks: int) -> dict[str, np.ndarray]:
        """Stateless."""
        return {}

    def estimate(self, rows: np.ndarray, ctx: BatchRContext) -> np.ndarray:
        """True sigma^2 I per update (nominal where unknown)."""
        sigma = ctx.nominal_sigma_m if ctx.true_sigma_m is None else ctx.true_sigma_m
        return _isotropic_batch(sigma, self.floor_m2)


class SageHusaR(MeasurementNoiseEstimator):
    """Sage-Husa adaptive R with forgetting factor b, per axis (R diagonal, as for every estimator here).

    With the innovation e_k = z_k - H x_k^- (known before the update) and d_k = (1 - b) / (1 - b^(k+1)), for
    each axis i::

        r_k,i = (1 - d_k) r_k-1,i + d_k (e_k,i^2 - [H P_k^- H^T]_ii)

    d_k starts at 1/(k+1)-like weights and tends to 1 - b (effective memory ~ 1/(1 - b) updates). The bracket is
    negative when an innovation is small next to the prior spread (typical of the first updates, while the prior
    is wide); an axis whose update would fall below the floor keeps its previous value. Two other safeguards were
    measured and rejected (seeds 1000-1009, disjoint from the benchmark's): the full-matrix update with its
    eigenvalues clipped at the floor drives R to the floor at the first update (ANEES in the thousands), and
    skipping the whole full-matrix update whenever it is indefinite (e e^T is rank one, so e e^T - H P H^T is
    indefinite whenever H P H^T is large) freezes R for long when the nominal sigma is too low.
    R_0 = sigma_nominal^2 I.

    Args:
        forgetting: b in (0, 1); 0.97 remembers ~33 updates.
        floor_m2: smallest diagonal entry of R [m^2].
    """

    name = "sage-husa"

    def __init__(self, forgetting: float = 0.97, floor_m2: float = DEFAULT_FLOOR_M2):
        if not 0.0 < forgetting < 1.0:
            raise ValueError(f"forgetting must be in (0, 1), got {forgetting}")
        self.forgetting = forgetting
        self.floor_m2 = floor_m2
        self.reset()

    def reset(self) -> None:
        """Forget R and the update count."""
        self._r: np.ndarray | None = None
        self._k = 0

    def estimate(self, ctx: RContext) -> np.ndarray:
        """Blend the previous R with this innovation's moment estimate, axis by axis."""
        if self._r is None:
            self._r = np.full(2, max(ctx.nominal_sigma_m**2, self.floor_m2))
        b = self.forgetting
        self._k += 1
        d = (1.0 - b) / (1.0 - b ** (self._k + 1))
        e = np.asarray(ctx.z, dtype=float) - np.asarray(ctx.z_pred, dtype=float)
        candidate = (1.0 - d) * self._r + d * (e * e - np.diag(np.asarray(ctx.hph, dtype=float)))
        self._r = np.where(candidate >= self.floor_m2, candidate, self._r)
        return np.diag(self._r)

    def batched(self) -> BatchSageHusaR:
        """The batched twin."""
        return BatchSageHusaR(self.forgetting, self.floor_m2)


class BatchSageHusaR(BatchNoiseEstimator):
    """:class:`SageHusaR` for N tracks: R diagonals (N, 2) and update counts (N,) in arrays."""

    def __init__(self, forgetting: float = 0.97, floor_m2: float = DEFAULT_FLOOR_M2):
        self.forgetting = forgetting
        self.floor_m2 = floor_m2
        self.reset(0)

    def _fresh_state(self, n_tracks: int) -> dict[str, np.ndarray]:
        """R diagonals (unset), started flags, update counts."""
        return {
            "_r": np.full((n_tracks, 2), np.nan),
            "_started": np.zeros(n_tracks, dtype=bool),
            "_k": np.zeros(n_tracks, dtype=np.int64),
        }

    def estimate(self, rows: np.ndarray, ctx: BatchRContext) -> np.ndarray:
        """The per-axis blend of :meth:`SageHusaR.estimate`, for each listed track."""
        new = rows[~self._started[rows]]
        if new.size:
            first = ~self._started[rows]
            var0 = np.maximum(ctx.nominal_sigma_m[first] ** 2, self.floor_m2)
            self._r[new] = var0[:, None]
            self._started[new] = True
        b = self.forgetting
        self._k[rows] += 1
        d = np.array([(1.0 - b) / (1.0 - b ** (k + 1)) for k in self._k[rows].tolist()])[:, None]  # as SageHusaR
        e = ctx.z - ctx.z_pred
        r_old = self._r[rows]
        candidate = (1.0 - d) * r_old + d * (e * e - np.diagonal(ctx.hph, axis1=1, axis2=2))
        r_new = np.where(candidate >= self.floor_m2, candidate, r_old)
        self._r[rows] = r_new
        return _diag_batch(r_new)


class InnovationR(MeasurementNoiseEstimator):
    """Mohamed & Schwarz (1999) adaptive R from a sliding window of N updates.

    ``variant="residual"`` (default) uses the residuals r_j = z_j - H x_j^+ of the last N updates::

        R = C_r + H P^+ H^T,   C_r = (1/N) sum_j r_j r_j^T

    which is positive definite by construction (C_r PSD, H P^+ H^T PD) and exact in expectation for an optimal
    filter (E[r r^T] = R S^-1 R and R S^-1 R + H P^+ H^T = R). ``variant="innovation"`` uses the innovations
    v_j = z_j - H x_j^- including the current one::

        R = C_v - H P^- H^T,   C_v = (1/N) sum_j v_j v_j^T

    which can go indefinite and is clipped at the floor. Until the window holds ``min_samples`` entries the
    nominal sigma^2 I is returned.

    Args:
        window: N, the number of updates averaged.
        variant: ``"residual"`` or ``"innovation"``.
        min_samples: entries needed before the estimate replaces the nominal R.
        floor_m2: smallest eigenvalue of R [m^2].
    """

    name = "innovation"

    def __init__(
        self, window: int = 30, variant: str = "residual", min_samples: int = 5, floor_m2: float = DEFAULT_FLOOR_M2
    ):
        if variant not in ("residual", "innovation"):
            raise ValueError(f"variant must be 'residual' or 'innovation', got {variant!r}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window = window
        self.variant = variant
        self.min_samples = max(1, min(min_samples, window))
        self.floor_m2 = floor_m2
        self.reset()

    def reset(self) -> None:
        """Empty the window."""
        self._outer: deque[np.ndarray] = deque(maxlen=self.window)
        self._last_hpph: np.ndarray | None = None

    def estimate(self, ctx: RContext) -> np.ndarray:
        """Windowed covariance estimate (nominal until the window has ``min_samples`` entries)."""
        if self.variant == "innovation":
            v = np.asarray(ctx.z, dtype=float) - np.asarray(ctx.z_pred, dtype=float)
            self._outer.append(np.outer(v, v))
            if len(self._outer) < self.min_samples:
                return _isotropic(ctx.nominal_sigma_m, self.floor_m2)
            return clip_to_floor(np.mean(self._outer, axis=0) - np.asarray(ctx.hph, dtype=float), self.floor_m2)
        if len(self._outer) < self.min_samples or self._last_hpph is None:
            return _isotropic(ctx.nominal_sigma_m, self.floor_m2)
        return clip_to_floor(np.mean(self._outer, axis=0) + self._last_hpph, self.floor_m2)

    def feedback(self, ctx: RContext, residual: np.ndarray, p_post: np.ndarray) -> None:
        """Store the residual z - H x^+ and H P^+ H^T of the update just made (residual variant)."""
        if self.variant != "residual":
            return
        r = np.asarray(residual, dtype=float)
        if np.all(np.isfinite(r)) and np.all(np.isfinite(p_post)):
            self._outer.append(np.outer(r, r))
            self._last_hpph = np.asarray(p_post, dtype=float).copy()

    def batched(self) -> BatchInnovationR:
        """The batched twin."""
        return BatchInnovationR(self.window, self.variant, self.min_samples, self.floor_m2)


class BatchInnovationR(BatchNoiseEstimator):
    """:class:`InnovationR` for N tracks: each track's window is a ring buffer (N, window, 2, 2) of outer products."""

    def __init__(
        self, window: int = 30, variant: str = "residual", min_samples: int = 5, floor_m2: float = DEFAULT_FLOOR_M2
    ):
        self.window = window
        self.variant = variant
        self.min_samples = max(1, min(min_samples, window))
        self.floor_m2 = floor_m2
        self.reset(0)

    def _fresh_state(self, n_tracks: int) -> dict[str, np.ndarray]:
        """Empty windows (``_count``: entries ever pushed; the ring slot is count % window), no H P^+ H^T yet."""
        return {
            "_outer": np.zeros((n_tracks, self.window, 2, 2)),
            "_count": np.zeros(n_tracks, dtype=np.int64),
            "_last_hpph": np.full((n_tracks, 2, 2), np.nan),
            "_has_hpph": np.zeros(n_tracks, dtype=bool),
        }

    def _push(self, rows: np.ndarray, v: np.ndarray) -> None:
        """Append the outer products v v^T (U, 2, 2) to the windows of ``rows``."""
        self._outer[rows, self._count[rows] % self.window] = v[:, :, None] * v[:, None, :]
        self._count[rows] += 1

    def _window_mean(self, rows: np.ndarray) -> np.ndarray:
        """Mean of each listed window's entries (U, 2, 2), summed oldest first as :class:`InnovationR` does.

        A window not yet full holds its entries in slots 0..count-1 and zeros after them (adding zeros is exact).
        """
        count = self._count[rows]
        start = np.where(count >= self.window, count % self.window, 0)
        chronological = (start[:, None] + np.arange(self.window)) % self.window
        held = np.minimum(count, self.window).astype(float)
        return self._outer[rows[:, None], chronological].sum(axis=1) / held[:, None, None]

    def estimate(self, rows: np.ndarray, ctx: BatchRContext) -> np.ndarray:
        """:meth:`InnovationR.estimate` for each listed track."""
        nominal = _isotropic_batch(ctx.nominal_sigma_m, self.floor_m2)
        if self.variant == "innovation":
            self._push(rows, ctx.z - ctx.z_pred)
            ready = np.minimum(self._count[rows], self.window) >= self.min_samples
            if ready.any():
                nominal[ready] = clip_to_floor_batch(self._window_mean(rows[ready]) - ctx.hph[ready], self.floor_m2)
            return nominal
        ready = (np.minimum(self._count[rows], self.window) >= self.min_samples) & self._has_hpph[rows]
        if ready.any():
            est = self._window_mean(rows[ready]) + self._last_hpph[rows[ready]]
            nominal[ready] = clip_to_floor_batch(est, self.floor_m2)
        return nominal

    def feedback(self, rows: np.ndarray, ctx: BatchRContext, residual: np.ndarray, p_post: np.ndarray) -> None:
        """Store each residual z - H x^+ and H P^+ H^T (residual variant; non-finite ones are skipped)."""
        if self.variant != "residual":
            return
        ok = np.isfinite(residual).all(axis=1) & np.isfinite(p_post).all(axis=(1, 2))
        rows = rows[ok]
        self._push(rows, residual[ok])
        self._last_hpph[rows] = p_post[ok]
        self._has_hpph[rows] = True


class VariationalBayesR(MeasurementNoiseEstimator):
    """Sarkka & Nummenmaa (2009) variational-Bayes adaptive R: diagonal, inverse-gamma per axis.

    Each variance sigma_i^2 ~ InvGamma(alpha_i, beta_i). Per update, from the prior measurement moments
    (z_pred = H m^-, hph = H P^- H^T)::

        alpha^- = rho alpha,  beta^- = rho beta                    # forgetting (dynamics of the variances)
        alpha   = alpha^- + 1/2
        repeat n times:
            R     = diag(beta / alpha)
            S     = hph + R;  G = hph S^-1                         # G = H K
            Hm    = z_pred + G (z - z_pred)                         # H m^+
            HPH+  = hph - G hph                                     # H P^+ H^T
            beta  = beta^- + 1/2 (z - Hm)^2 + 1/2 diag(HPH+)

    and the R returned (and used by the tracker's update) is diag(beta / alpha) of the last iteration. The prior is
    alpha_0 = ``prior_strength``, beta_0 = alpha_0 sigma_nominal^2. The steady state alpha = 1/(2 (1 - rho)) sets
    the memory (rho = 0.97: ~17 effective updates of evidence).

    Args:
        forgetting: rho in (0, 1].
        iterations: fixed-point iterations per update.
        prior_strength: alpha_0 (pseudo-observations worth of belief in the nominal sigma, halved).
        floor_m2: smallest variance per axis [m^2].
    """

    name = "vb"

    def __init__(
        self,
        forgetting: float = 0.97,
        iterations: int = 5,
        prior_strength: float = 1.0,
        floor_m2: float = DEFAULT_FLOOR_M2,
    ):
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting}")
        self.forgetting = forgetting
        self.iterations = max(1, int(iterations))
        self.prior_strength = prior_strength
        self.floor_m2 = floor_m2
        self.reset()

    def reset(self) -> None:
        """Forget the inverse-gamma parameters."""
        self._alpha: np.ndarray | None = None
        self._beta: np.ndarray | None = None

    def estimate(self, ctx: RContext) -> np.ndarray:
        """Run the VB fixed-point iterations for this measurement and return diag(beta / alpha)."""
        if self._alpha is None:
            var0 = max(ctx.nominal_sigma_m**2, self.floor_m2)
            self._alpha = np.full(2, float(self.prior_strength))
            self._beta = self._alpha * var0
        alpha_prior = self.forgetting * self._alpha
        beta_prior = self.forgetting * self._beta
        alpha = alpha_prior + 0.5
        beta = beta_prior.copy()
        z = np.asarray(ctx.z, dtype=float)
        z_pred = np.asarray(ctx.z_pred, dtype=float)
        hph = np.asarray(ctx.hph, dtype=float)
        for _ in range(self.iterations):
            r = np.diag(np.maximum(beta / alpha, self.floor_m2))
            gain = hph @ np.linalg.inv(hph + r)
            hm = z_pred + gain @ (z - z_pred)
            hph_post = hph - gain @ hph
            beta = beta_prior + 0.5 * (z - hm) ** 2 + 0.5 * np.diag(hph_post)
        self._alpha, self._beta = alpha, beta
        return np.diag(np.maximum(beta / alpha, self.floor_m2))

    def batched(self) -> BatchVariationalBayesR:
        """The batched twin."""
        return BatchVariationalBayesR(self.forgetting, self.iterations, self.prior_strength, self.floor_m2)


class BatchVariationalBayesR(BatchNoiseEstimator):
    """:class:`VariationalBayesR` for N tracks: inverse-gamma parameters alpha, beta (N, 2) in arrays."""

    def __init__(
        self,
        forgetting: float = 0.97,
        iterations: int = 5,
        prior_strength: float = 1.0,
        floor_m2: float = DEFAULT_FLOOR_M2,
    ):
        self.forgetting = forgetting
        self.iterations = max(1, int(iterations))
        self.prior_strength = prior_strength
        self.floor_m2 = floor_m2
        self.reset(0)

    def _fresh_state(self, n_tracks: int) -> dict[str, np.ndarray]:
        """Inverse-gamma parameters (unset until the first update) and started flags."""
        return {
            "_alpha": np.full((n_tracks, 2), np.nan),
            "_beta": np.full((n_tracks, 2), np.nan),
            "_started": np.zeros(n_tracks, dtype=bool),
        }

    def estimate(self, rows: np.ndarray, ctx: BatchRContext) -> np.ndarray:
        """The fixed-point iterations of :meth:`VariationalBayesR.estimate`, all listed tracks at once."""
        first = ~self._started[rows]
        if first.any():
            var0 = np.maximum(ctx.nominal_sigma_m[first] ** 2, self.floor_m2)
            self._alpha[rows[first]] = float(self.prior_strength)
            self._beta[rows[first]] = float(self.prior_strength) * var0[:, None]
            self._started[rows[first]] = True
        alpha_prior = self.forgetting * self._alpha[rows]
        beta_prior = self.forgetting * self._beta[rows]
        alpha = alpha_prior + 0.5
        beta = beta_prior.copy()
        innovation = (ctx.z - ctx.z_pred)[:, :, None]
        for _ in range(self.iterations):
            r = _diag_batch(np.maximum(beta / alpha, self.floor_m2))
            gain = ctx.hph @ np.linalg.inv(ctx.hph + r)
            hm = ctx.z_pred + (gain @ innovation)[:, :, 0]
            hph_post = ctx.hph - gain @ ctx.hph
            beta = beta_prior + 0.5 * (ctx.z - hm) ** 2 + 0.5 * np.diagonal(hph_post, axis1=1, axis2=2)
        self._alpha[rows], self._beta[rows] = alpha, beta
        return _diag_batch(np.maximum(beta / alpha, self.floor_m2))


#: R estimators by name; each value is a factory taking the estimator's keyword settings (other modules, such as
#: the SDAE estimators, add theirs with :func:`register_r_estimator`)
R_REGISTRY: FactoryRegistry[MeasurementNoiseEstimator] = FactoryRegistry(
    "R estimator",
    {"fixed": FixedR, "oracle": OracleR, "sage-husa": SageHusaR, "innovation": InnovationR, "vb": VariationalBayesR},
)
#: the name -> factory dict of :data:`R_REGISTRY` (the same object: later registrations show here)
R_ESTIMATORS: dict[str, Callable[..., MeasurementNoiseEstimator]] = R_REGISTRY.factories

#: names of the classical estimators defined in this module (the contract test runs each of them)
CLASSICAL_R_ESTIMATORS: tuple[str, ...] = tuple(R_ESTIMATORS)

register_r_estimator = R_REGISTRY.register
r_estimator_names = R_REGISTRY.names
make_r_estimator = R_REGISTRY.make


def r_factory(name: str, **settings) -> Callable[[], MeasurementNoiseEstimator]:
    """A zero-argument factory of fresh ``name`` estimators (what the tracker needs: one instance per track)."""
    make_r_estimator(name, **settings)  # fail now, not at the first track, on a bad name or setting

    def factory() -> MeasurementNoiseEstimator:
        """A fresh estimator."""
        return make_r_estimator(name, **settings)

    return factory
