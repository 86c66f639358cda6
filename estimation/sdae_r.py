"""Measurement-noise (R) estimators driven by a trained (stacked) denoising autoencoder.

Each estimator keeps the last W measurements of its own track (W = the network's window), denoises that
window with the network (S_nf = net(S_n), Algorithm 2) and turns the residual d = S_nf - S_n into R:

- ``sdae-paper`` / ``dae-paper``: eq. 15 literally, R = diag(dx^2, dy^2) from the newest sample alone.
- ``sdae`` / ``dae``: a calibrated, time-averaged estimate (see :class:`SdaeR`); ``sdae`` is the project default.

Sample period. A network trained on windows sampled every 0.1 s reads the 4x larger motion between samples
0.4 s apart as noise (its R comes out about 20x too large on ETH/UCY pedestrians), and even a network 1.4x from a
track's period gives an R up to 1.5x off at low noise. So every estimator holds one network per training period
(:data:`estimation.sdae_checkpoint.PERIOD_CHECKPOINT_FILES`: 0.1, 0.14, 0.2, 0.28, 0.4, 0.57 and 0.8 s), and
each track picks its own when its first window is full: the network whose period is nearest, on a log scale, to
the median spacing of that window's measurement times (a warning, once, for a period more than
``MAX_LONGER_PERIOD_RATIO`` = 1.2x longer than its network's, above 0.96 s, or ``MAX_PERIOD_RATIO`` = 2x
shorter, below 0.05 s). An explicit ``checkpoint`` is the one network of the estimator, used at every period
(with the same warning).

The network runs in numpy from weights copied out of the checkpoint once: a forward pass of a 20-wide MLP on a
single window costs a few microseconds in numpy against tens in torch, whose per-call overhead dominates at
this size. Loaded networks are cached per checkpoint file (path and modification time), so the eight
estimators of eight tracks read the file once. For many tracks at once (offline filtering of a large log) each
estimator has a batched twin (``estimator.batched()``) that runs one forward pass over the (U, 2W) windows of all
the tracks updating at a step.
"""

from __future__ import annotations

import functools
import hashlib
import json
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from estimation.r_base import BatchNoiseEstimator, BatchRContext, MeasurementNoiseEstimator, RContext
from estimation.r_estimators import register_r_estimator
from estimation.sdae_checkpoint import (  # no torch needed
    MAX_LONGER_PERIOD_RATIO,
    MAX_PERIOD_RATIO,
    REFERENCE_PERIOD_S,
    CheckpointError,
    default_checkpoint_path,
    default_checkpoint_paths,
    nearest_period,
    read_inference_checkpoint,
)
from estimation.training_data import POLYNOMIAL_DEGREE, Normalisation, polynomial_projection

R_FLOOR_M2 = 1e-6  # smallest variance put on the diagonal of R, keeps it positive definite [m^2] (1 mm std)


class WindowDenoiser:
    """A trained denoiser ready for single-window inference in numpy, with its residual calibration.

    The normalisation is folded into the weights once, so a residual costs three small matrix products:
    with c = M s (s the flattened window, M subtracting the window's mean, newest sample or least-squares curve:
    :class:`estimation.training_data.Normalisation`) and the identity
    sigmoid(a) = (1 + tanh(a / 2)) / 2, every hidden layer becomes t_k = tanh(A_k t_{k-1} + a_k) and the
    residual d = scale * net(c / scale) - c = A_out t_last + a_out - M s (same numbers as the torch model).

    Args:
        layers: (weight, bias) per layer, input to output (sigmoid on all but the last).
        normalisation: input normalisation of the network.
        window: positions per window W.
        calibration_sigma_m: (K,) noise sigmas of the residual calibration [m], or ``None``.
        calibration_mean_sq_m2: (K,) expected mean squared window residual at each sigma [m^2], or ``None``.
        path: checkpoint file the network came from.
        sample_period_s: sample period of the windows the network was trained on [s].
    """

    def __init__(
        self,
        layers: list[tuple[np.ndarray, np.ndarray]],
        normalisation: Normalisation,
        window: int,
        calibration_sigma_m: np.ndarray | None = None,
        calibration_mean_sq_m2: np.ndarray | None = None,
        path: Path | None = None,
        sample_period_s: float = REFERENCE_PERIOD_S,
    ):
        self.layers = layers
        self.normalisation = normalisation
        self.window = window
        self.path = path
        self.sample_period_s = float(sample_period_s)
        self._fold(layers, normalisation, window)
        self._log_var: np.ndarray | None = None
        self._log_g: np.ndarray | None = None
        if calibration_sigma_m is not None and calibration_mean_sq_m2 is not None:
            g = np.maximum.accumulate(np.maximum(np.asarray(calibration_mean_sq_m2, float), 1e-30))
            self._log_g = np.log(g) + 1e-9 * np.arange(g.size)  # strictly increasing
            self._log_var = 2.0 * np.log(np.asarray(calibration_sigma_m, float))

    def _fold(self, layers, normalisation: Normalisation, window: int) -> None:
        """Precompute the centring matrix M and the tanh-form weights (see the class docstring)."""
        n = 2 * window
        pick = np.zeros((n, n))
        if normalisation.center == "last":
            pick[:, -2:] = np.tile(np.eye(2), (window, 1))
        elif normalisation.center in POLYNOMIAL_DEGREE:  # s interleaves x and y per sample
            pick[:] = np.kron(polynomial_projection(window, POLYNOMIAL_DEGREE[normalisation.center]), np.eye(2))
        else:
            pick[:] = np.tile(np.eye(2), (window, window)) / window
        self._center = np.eye(n) - pick
        mat_in, bias_in = self._center / normalisation.scale_m, np.zeros(n)  # the layer's input is mat_in s + bias_in
        self._hidden = []
        for w, b in layers[:-1]:
            self._hidden.append((0.5 * w @ mat_in, 0.5 * (w @ bias_in + b)))  # t = tanh(pre-activation / 2)
            mat_in, bias_in = 0.5 * np.eye(w.shape[0]), np.full(w.shape[0], 0.5)  # h = t / 2 + 1 / 2
        w, b = layers[-1]
        self._out = (normalisation.scale_m * w @ mat_in, normalisation.scale_m * (w @ bias_in + b))

    def residual(self, window_m: np.ndarray) -> np.ndarray:
        """Residual d = S_nf - S_n (W, 2) [m] of one window of measured positions (W, 2), oldest first."""
        s = window_m.reshape(-1)
        t = s
        for a, b in self._hidden:
            t = np.tanh(a @ t + b)
        a, b = self._out
        return (a @ t + b - self._center @ s).reshape(self.window, 2)

    def residual_batch(self, windows_m: np.ndarray) -> np.ndarray:
        """Residuals (U, W, 2) [m] of U windows (U, W, 2), one forward pass over the stacked batch.

        Each product is a stack of matrix-vector products (the weights broadcast over the batch), which numpy
        computes window by window exactly as :meth:`residual` does (a matrix-matrix product would sum in another
        order and differ in the last bits).
        """
        s = windows_m.reshape(len(windows_m), -1, 1)
        t = s
        for a, b in self._hidden:
            t = np.tanh(a @ t + b[:, None])
        a, b = self._out
        return (a @ t + b[:, None] - self._center @ s).reshape(len(windows_m), self.window, 2)

    def denoise(self, window_m: np.ndarray) -> np.ndarray:
        """S_nf (W, 2) [m]: the denoised window of measured positions (W, 2)."""
        return window_m + self.residual(window_m)

    def variance_from_residual(self, mean_sq_m2: np.ndarray) -> np.ndarray:
        """Noise variance [m^2] whose expected mean squared window residual is ``mean_sq_m2`` (calibrated).

        Log-log interpolation of the checkpoint's white-noise curve E[d^2](sigma); beyond its ends the variance
        scales in proportion. Without a calibration the residual is taken at face value.
        """
        return np.exp(self.log_variance_from_residual(np.log(np.maximum(mean_sq_m2, 1e-30))))

    def log_variance_from_residual(self, log_mean_sq: np.ndarray) -> np.ndarray:
        """:meth:`variance_from_residual` in log space: log sigma^2 from log E[d^2] (natural logs, any shape)."""
        q = np.asarray(log_mean_sq, dtype=float)
        if self._log_g is None:
            return q
        g, v = self._log_g, self._log_var
        inside = np.interp(q, g, v)  # the piecewise-linear log-log curve, inverted; beyond its ends slope 1
        return np.where(q <= g[0], v[0] + (q - g[0]), np.where(q >= g[-1], v[-1] + (q - g[-1]), inside))

    def log_variances_and_weights(
        self, mean_sq_m2: np.ndarray, min_noise_share: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated log sigma^2 of mean squared residuals (any shape), and the weight in [0, 1] each deserves.

        The calibration curve starts at E[d^2] = m^2 for a tiny noise: the motion the network leaves in its
        residual (about 1 cm at 0.1 s, 6 cm at 0.8 s). Of a residual E, the share that is noise's is then
        1 - m^2 / E, which is also the local slope d ln E / d ln sigma^2 of a curve m^2 + c sigma^2; the delta
        method makes the spread of the inverted ln sigma^2 grow as 1 / slope^2. So a residual counts fully while
        noise is at least ``min_noise_share`` of it and with weight (share / min_noise_share)^2 below (0 at or
        under m^2, where the network cannot tell noise from its own motion floor). Uncalibrated: weight 1.
        """
        q = np.log(np.maximum(mean_sq_m2, 1e-30))
        if self._log_g is None or min_noise_share <= 0.0:
            return self.log_variance_from_residual(q), np.ones_like(q)
        g0 = self._log_g[0]
        share = -np.expm1(g0 - np.maximum(q, g0))  # 0 at or below g0
        weight = np.where(share >= min_noise_share, 1.0, (share / min_noise_share) ** 2)
        return self.log_variance_from_residual(q), weight


@functools.lru_cache(maxsize=64)  # 3 kinds x 7 periods are shipped; room for users' own files
def _cached_denoiser(path: str, mtime_ns: int) -> WindowDenoiser:
    """Load a checkpoint into a :class:`WindowDenoiser` (cached per file path and modification time)."""
    ckpt = read_inference_checkpoint(path)
    calib = ckpt.calibration
    return WindowDenoiser(
        ckpt.layers,
        ckpt.normalisation,
        ckpt.window,
        None if calib is None else np.asarray(calib.sigma_m),
        None if calib is None else np.asarray(calib.mean_sq_residual_m2),
        Path(path),
        ckpt.sample_period_s,
    )


def _file_key(path: Path) -> tuple[str, int]:
    """(resolved path, modification time) of a checkpoint file: the key of the per-file cache."""
    try:
        mtime = path.stat().st_mtime_ns
    except OSError:
        mtime = -1  # let read_inference_checkpoint raise its CheckpointError
    return str(path.resolve()), mtime


def load_denoiser(checkpoint: str | Path | None = None, kind: str = "sdae") -> WindowDenoiser:
    """The denoiser of ``checkpoint`` (default: the shipped 0.1 s checkpoint of ``kind``), loaded once per file."""
    path = Path(checkpoint) if checkpoint is not None else default_checkpoint_path(kind)
    return _cached_denoiser(*_file_key(path))


def window_period_s(times_s: np.ndarray) -> float:
    """Sample period [s] of a window of measurement times: the median spacing (a missed detection is one gap)."""
    return float(np.median(np.diff(times_s)))


class PeriodNetworks:
    """The denoisers of one estimator, one per training sample period, and the rule giving each track its own.

    Args:
        denoisers: the networks (any order), all with the same window W and distinct periods.
    """

    def __init__(self, denoisers: list[WindowDenoiser]):
        self.denoisers = tuple(sorted(denoisers, key=lambda d: d.sample_period_s))
        self.periods_s = tuple(d.sample_period_s for d in self.denoisers)
        files = ", ".join(str(d.path) for d in self.denoisers)
        if len({d.window for d in self.denoisers}) != 1:
            raise CheckpointError(f"checkpoints {files}: networks of one estimator must share one window length")
        if len(set(self.periods_s)) != len(self.periods_s):
            raise CheckpointError(f"checkpoints {files}: two networks trained at the same sample period")
        self.window = self.denoisers[0].window
        self.reference_index = nearest_period(self.periods_s, REFERENCE_PERIOD_S)
        self.reference = self.denoisers[self.reference_index]
        self._warned: set[int] = set()

    def index_for(self, times_s: np.ndarray) -> int:
        """Index of the network for a track whose first full window was measured at ``times_s`` (W,) [s]."""
        period = window_period_s(times_s)
        index = nearest_period(self.periods_s, period)
        ratio = period / self.periods_s[index] if period > 0 else 1.0
        off = max(ratio, 1.0 / ratio)
        limit = MAX_LONGER_PERIOD_RATIO if ratio > 1.0 else MAX_PERIOD_RATIO
        if off > limit * (1.0 + 1e-9) and index not in self._warned:
            self._warned.add(index)
            warnings.warn(
                f"SDAE: tracks sampled every {period:.3g} s are {off:.3g}x from the nearest "
                f"network (trained at {', '.join(f'{p:g}' for p in self.periods_s)} s); using the "
                f"{self.periods_s[index]:g} s one, whose R may be far off (`sdaenav train --period {period:.3g}` "
                "trains a network at that period, `--checkpoint FILE` runs it)",
                stacklevel=3,
            )
        return index


@functools.lru_cache(maxsize=16)
def _cached_networks(files: tuple[tuple[str, int], ...]) -> PeriodNetworks:
    """The :class:`PeriodNetworks` of these checkpoint files (cached per file paths and modification times)."""
    return PeriodNetworks([_cached_denoiser(path, mtime) for path, mtime in files])


def load_networks(checkpoint: str | Path | None = None, kind: str = "sdae") -> PeriodNetworks:
    """The network of ``checkpoint`` alone or, by default, the shipped networks of ``kind`` at every period."""
    paths = [Path(checkpoint)] if checkpoint is not None else list(default_checkpoint_paths(kind).values())
    return _cached_networks(tuple(_file_key(path) for path in paths))


class _WindowedR(MeasurementNoiseEstimator):
    """Keeps the last W measurements of the track and their times (fed by :meth:`estimate`).

    ``denoiser`` is the track's network: the reference (0.1 s) one until the first window is full, then the one
    :meth:`PeriodNetworks.index_for` picks for that window's times.
    """

    default_kind = "sdae"

    def __init__(self, checkpoint: str | Path | None = None):
        self.networks = load_networks(checkpoint, self.default_kind)
        self.denoiser = self.networks.reference
        self._buffer = np.zeros((self.networks.window, 2))
        self._times = np.zeros(self.networks.window)
        self._count = 0

    def reset(self) -> None:
        """Forget the measurement window and the track's network (a new track)."""
        self._count = 0
        self.denoiser = self.networks.reference

    def _push(self, ctx: RContext) -> np.ndarray | None:
        """Append ``ctx.z``; return the full window (W, 2), oldest first, or ``None`` while fewer than W are known."""
        self._buffer[:-1] = self._buffer[1:]
        self._buffer[-1] = ctx.z
        self._times[:-1] = self._times[1:]
        self._times[-1] = ctx.t_s
        self._count += 1
        window = self.networks.window
        if self._count == window:  # the first full window fixes the track's network
            self.denoiser = self.networks.denoisers[self.networks.index_for(self._times)]
        return self._buffer if self._count >= window else None


class _BatchWindowedR(BatchNoiseEstimator):
    """Keeps the last W measurements of each of N tracks in a (N, W, 2) array, their times and each track's network.

    ``_net`` (N,) is the index into ``networks.denoisers`` of each track's network, fixed when its window first fills
    (as :class:`_WindowedR` does).
    """

    def __init__(self, networks: PeriodNetworks):
        self.networks = networks
        self.reset(0)

    def _fresh_state(self, n_tracks: int) -> dict[str, np.ndarray]:
        """Empty windows, the reference network."""
        window = self.networks.window
        return {
            "_buffer": np.zeros((n_tracks, window, 2)),
            "_times": np.zeros((n_tracks, window)),
            "_count": np.zeros(n_tracks, dtype=np.int64),
            "_net": np.full(n_tracks, self.networks.reference_index, dtype=np.int64),
        }

    def _push(self, rows: np.ndarray, ctx: BatchRContext) -> tuple[np.ndarray, np.ndarray]:
        """Append ctx.z (U, 2) to the windows of ``rows``; return the windows (U, W, 2) and which are full (U,)."""
        buf, times = self._buffer[rows], self._times[rows]
        buf[:, :-1], times[:, :-1] = buf[:, 1:], times[:, 1:]
        buf[:, -1], times[:, -1] = ctx.z, ctx.t_s
        self._buffer[rows], self._times[rows] = buf, times
        count = self._count[rows] + 1
        self._count[rows] = count
        window = self.networks.window
        first = count == window
        if first.any():  # the first full window fixes the track's network
            self._net[rows[first]] = [self.networks.index_for(t) for t in times[first]]
        return buf, count >= window

    def _residuals(self, rows: np.ndarray, windows: np.ndarray) -> tuple[np.ndarray, list[WindowDenoiser]]:
        """Residuals (U, W, 2) of full windows of tracks ``rows``, each through its own network; and the networks."""
        nets = self._net[rows]
        denoisers = [self.networks.denoisers[i] for i in nets.tolist()]
        if np.all(nets == nets[0]):
            return denoisers[0].residual_batch(windows), denoisers
        out = np.empty_like(windows)
        for i in np.unique(nets).tolist():
            mine = nets == i
            out[mine] = self.networks.denoisers[i].residual_batch(windows[mine])
        return out, denoisers


class PaperSdaeR(_WindowedR):
    """Eq. 15 / Algorithm 2 literally: d = S_nf - S_n at the newest sample, R = diag(dx^2, dy^2).

    While fewer than W measurements are known, R = nominal_sigma^2 I. The diagonal is floored at
    ``floor_m2`` so R stays positive definite.

    Args:
        checkpoint: checkpoint file (default: the shipped SDAE).
        floor_m2: smallest diagonal entry of R [m^2].
    """

    name = "sdae-paper"

    def __init__(self, checkpoint: str | Path | None = None, floor_m2: float = R_FLOOR_M2):
        super().__init__(checkpoint)
        self.floor_m2 = floor_m2

    def estimate(self, ctx: RContext) -> np.ndarray:
        """R from the squared residual of the newest measurement."""
        window = self._push(ctx)
        if window is None:
            return np.eye(2) * ctx.nominal_sigma_m**2
        d = self.denoiser.residual(window)[-1]
        return np.diag(np.maximum(d * d, self.floor_m2))

    def batched(self) -> BatchPaperSdaeR:
        """The batched twin (same network and settings)."""
        return BatchPaperSdaeR(self.networks, self.floor_m2)


class BatchPaperSdaeR(_BatchWindowedR):
    """:class:`PaperSdaeR` for N tracks: one forward pass over the full windows of the tracks updating."""

    def __init__(self, networks: PeriodNetworks, floor_m2: float = R_FLOOR_M2):
        super().__init__(networks)
        self.floor_m2 = floor_m2

    def estimate(self, rows: np.ndarray, ctx: BatchRContext) -> np.ndarray:
        """R from the squared residual of each track's newest measurement (nominal while its window fills)."""
        windows, full = self._push(rows, ctx)
        var = ctx.nominal_sigma_m**2
        out = np.zeros((len(rows), 2, 2))
        out[:, 0, 0] = out[:, 1, 1] = var
        if full.any():
            every = bool(full.all())
            d = self._residuals(rows if every else rows[full], windows if every else windows[full])[0][:, -1]
            dd = np.maximum(d * d, self.floor_m2)
            out[full, 0, 0], out[full, 1, 1] = dd[:, 0], dd[:, 1]
        return out


class PaperDaeR(PaperSdaeR):
    """:class:`PaperSdaeR` with the one-hidden-layer DAE (the paper's "Kalman filter using DAE")."""

    name = "dae-paper"
    default_kind = "dae"


MIN_NOISE_SHARE = 0.5  # SdaeR's default: a residual counts fully while noise is at least half of it
MIN_DOF = 4.0  # smallest nu the correction takes (a factor nu / (nu - 2) of at most 2)
DOF_HORIZON_WINDOWS = 400  # windows after which the effective dof of the forgetting average is taken as converged


@functools.lru_cache(maxsize=32)
def _log_precision_corrections(window: int, center: str, forgetting: float, axes: int) -> np.ndarray:
    """ln(nu_m / (nu_m - 2)) for m = 1 .. DOF_HORIZON_WINDOWS windows averaged: the precision correction of SdaeR.

    A read-only array (cached: one table per network shape and settings).

    Model (white noise, the network's residual taken as the centred window: d = -(I - P) n per axis, which the
    calibration's E[d^2] / sigma^2 ~ 1 - 3 / W bears out): a window's q_i = n_i^T G n_i / W with G = I - P the
    centring's complement (idempotent), so E q = sigma^2 tr(G) / W and, windows i and i + k sharing W - k samples,
    cov(q_i, q_(i+k)) = 2 sigma^4 sum_(u,v >= k) G[u, v] G[v - k, u - k] / W^2. The forgetting average of m windows
    then has the variance of a scaled chi-square with nu_m = 2 (E qbar)^2 / var(qbar) degrees of freedom (x ``axes``
    pooled axes). An estimate s2 ~ sigma^2 chi2_nu / nu is unbiased for sigma^2 but not for the precision the
    filter uses: E[1 / s2] = nu / (nu - 2) / sigma^2 (the posterior mean of sigma^2 under a flat prior on
    ln sigma^2 is nu / (nu - 2) s2, the variance of the Student-t predictive). nu_1 = W - 3 = 7 for one 10-sample
    window under quadratic centring, nu ~ 20 in steady state at forgetting 0.9.
    """
    if center in POLYNOMIAL_DEGREE:
        proj = polynomial_projection(window, POLYNOMIAL_DEGREE[center])
    elif center == "last":
        proj = np.zeros((window, window))
        proj[:, -1] = 1.0
    else:
        proj = np.full((window, window), 1.0 / window)
    g = np.eye(window) - proj
    g = g.T @ g
    mean = np.trace(g) / window
    lag_cov = np.array([2.0 * np.sum(g[k:, k:] * g[: window - k, : window - k].T) for k in range(window)]) / window**2
    # the m windows' weights are lambda^j, j = 0 .. m - 1 (the newest 1): their sum is s1[m - 1], the sum of their
    # squares s2[m - 1], and the sum of the products of weights k windows apart lambda^k s2[m - 1 - k]
    powers = forgetting ** np.arange(DOF_HORIZON_WINDOWS)
    s1, s2 = np.cumsum(powers), np.cumsum(powers**2)
    var = lag_cov[0] * s2
    for k in range(1, min(window, DOF_HORIZON_WINDOWS)):
        var[k:] += 2.0 * lag_cov[k] * forgetting**k * s2[: DOF_HORIZON_WINDOWS - k]
    nu = np.maximum(axes * 2.0 * mean**2 * s1**2 / var, MIN_DOF)
    table = np.log(nu / (nu - 2.0))
    table.setflags(write=False)
    return table


def _fused_variances(log_prior, w0: float, n, log_variance, weight, floor: float) -> np.ndarray:
    """exp((w0 ln nominal^2 + w N ln sigma2) / (w0 + w N)), floored: the prior and N windows of weight w each.

    Per track and axis: ``log_prior`` (U, 1) w0 ln nominal^2, ``n`` (U, 1) the windows' forgetting weight N,
    ``log_variance`` and ``weight`` (U, 2). With weight 1 (or no prior) N is not scaled.
    """
    if w0 > 0.0:
        n = np.where(weight != 1.0, n * weight, n)
    return np.maximum(np.exp((log_prior + n * log_variance) / (w0 + n)), floor)


def _log_corrections(est: SdaeR | BatchSdaeR, denoiser: WindowDenoiser, counts: np.ndarray) -> np.ndarray | float:
    """ln(nu / (nu - 2)) of each track's forgetting average after ``counts`` (U,) measurements (count - W + 1 windows).

    0 when ``est.precision_correction`` is off.
    """
    if not est.precision_correction:
        return 0.0
    axes = 2 if est.isotropic else 1
    table = _log_precision_corrections(denoiser.window, denoiser.normalisation.center, est.forgetting, axes)
    return table[np.minimum(np.asarray(counts) - denoiser.window, len(table) - 1)]


def _sdae_variances(est: SdaeR | BatchSdaeR, denoiser: WindowDenoiser, nominal_var, n, sums, counts) -> np.ndarray:
    """R's diagonal (U, 2) of tracks sharing ``denoiser``: steps 3-6 of :class:`SdaeR` on the forgetting sums.

    ``nominal_var`` (U,) nominal sigma^2, ``n`` (U,) the windows' forgetting weight, ``sums`` (U, 2) the forgetting
    sums of the windows' mean squared residuals, ``counts`` (U,) the measurements each track has had.
    """
    w0, floor = est.prior_weight, est.floor_m2
    log_prior = (w0 * np.log(np.maximum(nominal_var, floor)))[:, None]
    n = np.asarray(n, dtype=float)[:, None]
    log_variance, weight = denoiser.log_variances_and_weights(sums / n, est.min_noise_share)
    log_c = _log_corrections(est, denoiser, counts)
    if np.ndim(log_c):
        log_c = log_c[:, None]
    return _fused_variances(log_prior, w0, n, log_variance + log_c, weight, floor)


class SdaeR(_WindowedR):
    """Calibrated, time-averaged SDAE estimate of R (``sdae``; the R of the default ``sdae-bank`` too).

    Why not eq. 15: one squared difference is a one-sample variance estimate (chi-square with 1 dof, spread
    ~140 % of its mean), and the denoiser's residual is biased: low where the net fits part of the noise,
    high at small noise where it leaves part of the motion. So, per axis:

    1. q_t = mean over the W samples of the window of d^2 (W samples instead of one);
    2. an exponentially forgetting average qbar_t = sum_i lambda^(t-i) q_i / sum_i lambda^(t-i) (memory
       ~1 / (1 - lambda) updates), so R follows a drifting noise level with a lag of that order;
    3. bias correction: sigma2_t = g^-1(qbar_t), where g(sigma) = E[q | sigma] is the net's residual curve
       measured on held-out white-noise windows at train time and stored in the checkpoint;
    4. a weak prior at the nominal sigma, worth ``prior_weight`` windows, combined in log space (a variance is
       a scale, its uncertainty multiplicative): log R = (w0 log nominal^2 + N_t log sigma2_t) / (w0 + N_t),
       N_t = sum_i lambda^(t-i) (<= 1 / (1 - lambda)). An arithmetic blend would let a nominal sigma 5x too
       large double R at steady state; here it moves R by a factor (nominal^2 / sigma^2)^(w0 / (w0 + N));
    5. N_t counts less where the averaged residual is mostly the network's own motion floor (its share of noise
       under ``min_noise_share``), so the prior takes over where the network cannot resolve the noise;
    6. precision correction (``precision_correction``): sigma2_t is unbiased for the variance, but it is an
       average of about nu_t chi-square degrees of freedom (nu ~ 7 for the first window, ~20 in steady state at
       lambda 0.9: the windows overlap), so its inverse, the precision the filter weighs a measurement with, runs
       high by nu_t / (nu_t - 2) (~11 % in steady state, a harmonic mean of R / sigma^2 of ~0.90 measured), and
       P with it: the filter claimed too little uncertainty where its model is right (ANEES 2.16 and 2.21
       against the true R's 1.98 and 2.04 on the ``cv-white-accel`` consistency cells, selection seeds 100-119;
       1.99 and 2.05 with the correction). So sigma2_t is scaled by nu_t / (nu_t - 2) before step 4
       (:func:`_log_precision_corrections`: the unbiased-precision, or Student-t predictive, variance); the mean
       R / sigma^2 is then ~1.09 and the mean sigma^2 / R ~1.0 on white noise.

    While fewer than W measurements are known, R = nominal_sigma^2 I. ``isotropic`` pools both axes (the
    noise of a rangefinder's obstacle centre is rarely isotropic, so by default each axis has its own R).

    Args:
        checkpoint: checkpoint file (default: the shipped SDAE).
        forgetting: lambda in (0, 1) of the time average.
        prior_weight: weight of the nominal sigma, in windows (0 = no prior).
        isotropic: one variance for both axes.
        floor_m2: smallest diagonal entry of R [m^2].
        min_noise_share: the windows' weight N_t counts in full while noise is at least this share of the
            residual, and less below (:meth:`WindowDenoiser.log_variance_and_weight`), so a network whose
            residual is mostly its own motion floor (long sample periods, low noise) yields to the prior instead
            of inverting a flat curve to an R at the floor. 0 turns it off.
        precision_correction: scale the windows' estimate by nu_t / (nu_t - 2) (step 6); ``False`` is the
            plain (variance-unbiased) estimate.
    """

    name = "sdae"

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        forgetting: float = 0.9,
        # one window, not half: at 0.5 a low first-window estimate (~2 mm for 20 mm noise) collapsed R, the
        # track's P followed and the next detection fell outside the gate (a split track); 1.0 is neutral in
        # bench tracking (geometric mean RMSE / hindsight 1.352 vs 1.353)
        prior_weight: float = 1.0,
        isotropic: bool = False,
        floor_m2: float = R_FLOOR_M2,
        min_noise_share: float = MIN_NOISE_SHARE,
        precision_correction: bool = True,
    ):
        if not 0.0 < forgetting < 1.0:
            raise ValueError(f"forgetting must be in (0, 1), got {forgetting}")
        if prior_weight < 0:
            raise ValueError(f"prior_weight must be >= 0 windows, got {prior_weight}")
        if not 0.0 <= min_noise_share <= 1.0:
            raise ValueError(f"min_noise_share must be in [0, 1], got {min_noise_share}")
        if not isinstance(precision_correction, bool):
            raise ValueError(f"precision_correction must be true or false, got {precision_correction!r}")
        super().__init__(checkpoint)
        self.forgetting = forgetting
        self.prior_weight = prior_weight
        self.isotropic = isotropic
        self.floor_m2 = floor_m2
        self.min_noise_share = min_noise_share
        self.precision_correction = precision_correction
        self._sum = np.zeros(2)
        self._weight = 0.0

    def reset(self) -> None:
        """Forget the window and the time average (a new track)."""
        super().reset()
        self._sum = np.zeros(2)
        self._weight = 0.0

    def estimate(self, ctx: RContext) -> np.ndarray:
        """R from the calibrated, forgetting average of the window residuals, shrunk to the nominal sigma."""
        nominal_var = ctx.nominal_sigma_m**2
        window = self._push(ctx)
        if window is None:
            return np.eye(2) * nominal_var
        d = self.denoiser.residual(window)
        q = np.einsum("ij,ij->j", d, d) / self.denoiser.window
        if self.isotropic:
            q[:] = q.mean()
        self._sum = self.forgetting * self._sum + q
        self._weight = n = self.forgetting * self._weight + 1.0
        var = _sdae_variances(self, self.denoiser, np.array([nominal_var]), np.array([n]), self._sum[None],
                              np.array([self._count]))[0]  # fmt: skip
        return np.array([[var[0], 0.0], [0.0, var[1]]])

    def batched(self) -> BatchSdaeR:
        """The batched twin (same network and settings)."""
        return BatchSdaeR(self.networks, self.forgetting, self.prior_weight, self.isotropic, self.floor_m2,
                          self.min_noise_share, self.precision_correction)  # fmt: skip


class BatchSdaeR(_BatchWindowedR):
    """:class:`SdaeR` for N tracks: windows, forgetting sums (N, 2) and weights (N,) in arrays, one forward pass."""

    def __init__(
        self,
        networks: PeriodNetworks,
        forgetting: float = 0.9,
        prior_weight: float = 1.0,
        isotropic: bool = False,
        floor_m2: float = R_FLOOR_M2,
        min_noise_share: float = MIN_NOISE_SHARE,
        precision_correction: bool = True,
    ):
        super().__init__(networks)
        self.forgetting = forgetting
        self.prior_weight = prior_weight
        self.isotropic = isotropic
        self.floor_m2 = floor_m2
        self.min_noise_share = min_noise_share
        self.precision_correction = precision_correction

    def _fresh_state(self, n_tracks: int) -> dict[str, np.ndarray]:
        """Empty windows and time averages."""
        return {**super()._fresh_state(n_tracks), "_sum": np.zeros((n_tracks, 2)), "_weight": np.zeros(n_tracks)}

    def estimate(self, rows: np.ndarray, ctx: BatchRContext) -> np.ndarray:
        """:meth:`SdaeR.estimate` for each listed track."""
        nominal_var = ctx.nominal_sigma_m**2
        windows, full = self._push(rows, ctx)
        out = np.zeros((len(rows), 2, 2))
        out[:, 0, 0] = out[:, 1, 1] = nominal_var
        if not full.any():
            return out
        every = bool(full.all())
        ready = rows if every else rows[full]
        d, denoisers = self._residuals(ready, windows if every else windows[full])
        q = np.einsum("uij,uij->uj", d, d) / self.networks.window
        if self.isotropic:
            q[:] = q.mean(axis=1, keepdims=True)
        total = self.forgetting * self._sum[ready] + q
        n = self.forgetting * self._weight[ready] + 1.0
        self._sum[ready], self._weight[ready] = total, n
        counts = self._count[ready]
        nominal = nominal_var[full]
        if all(d is denoisers[0] for d in denoisers):  # the usual case: every track on one network
            var = _sdae_variances(self, denoisers[0], nominal, n, total, counts)
        else:
            var = np.empty((len(ready), 2))
            for denoiser in {id(d): d for d in denoisers}.values():
                mine = np.array([d is denoiser for d in denoisers])
                var[mine] = _sdae_variances(self, denoiser, nominal[mine], n[mine], total[mine], counts[mine])
        out[full, 0, 0], out[full, 1, 1] = var[:, 0], var[:, 1]
        return out

    def colour_ratio_key(self) -> tuple:
        """The settings the colour ratios depend on (besides the networks)."""
        return (self.forgetting, self.prior_weight, self.isotropic, self.floor_m2, self.min_noise_share,
                self.precision_correction)  # fmt: skip

    def colour_ratios(self, phis: np.ndarray) -> np.ndarray:
        """Measured, not assumed: this estimator's mean R on AR(1) noise of each phi over its mean R on white noise.

        The network sees each window with its trend (mean or curve) taken out, so of coloured noise it sees mostly
        the high frequencies: of AR(1) noise of phi = 0.7 about 0.375 of the variance, of phi = -0.4 about 1.15
        times it (1/f noise: R / sigma^2 0.42 for pink, 1.35 for blue, 0.02 for brown on straight lines).
        One ratio per distinct phi, shared by every member that assumes it (until the evening of 2026-12-24 each
        member had its own draw, ~5 % apart), measured on standing targets at the reference period with the
        nominal sigma the true one, through the estimator itself (its forgetting average, precision correction and
        prior at the nominal included: the R the members are given): read from the store for the shipped networks,
        else measured once per process and settings (:func:`_colour_ratio_table`, 0.1-0.3 s).
        """
        key = self.colour_ratio_key()
        phis = np.asarray(phis, dtype=float)
        distinct = coloured_correlations(phis)
        out = np.ones(len(phis))
        for value, ratio in zip(distinct, _colour_ratio_table(self.networks, key, distinct), strict=True):
            out[phis == value] = ratio  # one ratio per correlation, whatever number of members assume it
        return out


def coloured_correlations(phis) -> tuple[float, ...]:
    """The distinct non-zero correlations among ``phis``, sorted: the ones a colour-ratio table is measured for."""
    return tuple(sorted({float(v) for v in np.asarray(phis, dtype=float).tolist()} - {0.0}))


#: colour-ratio series: tracks per correlation (white included), samples, their sigma [m], the first sample averaged
#: (windows full, prior settled) and the generator's seed (fixed: the same table in every process)
COLOUR_RATIO_SERIES = 64
COLOUR_RATIO_SAMPLES = 160
COLOUR_RATIO_SIGMA_M = 0.1
COLOUR_RATIO_FROM = 50
COLOUR_RATIO_SEED = 20261224
_COLOUR_RATIOS: dict[tuple, tuple[PeriodNetworks, np.ndarray]] = {}
#: the ratios of the shipped networks for the registered estimators, as :func:`_measure_colour_ratios` gives them
#: (to the bit: JSON keeps every float's repr), so that a process need not spend 0.1-0.3 s measuring them; keyed by
#: the reference checkpoint's SHA-256, the settings, the correlations and the series above (any change of one is a
#: miss, measured as before); rewritten by :func:`refresh_colour_ratio_store`, checked by ``tests/test_sdae.py``
COLOUR_RATIO_STORE = Path(__file__).resolve().parent / "checkpoints" / "colour_ratios.json"


def _colour_ratio_table(networks: PeriodNetworks, key: tuple, phis: tuple[float, ...]) -> np.ndarray:
    """The ratios (J,) of the distinct non-zero correlations ``phis`` (:meth:`BatchSdaeR.colour_ratios`).

    For the estimator with ``networks`` and settings ``key``: from the process's cache, else from the store of the
    shipped networks (:data:`COLOUR_RATIO_STORE`), else measured (:func:`_measure_colour_ratios`).
    """
    cached = _COLOUR_RATIOS.get((id(networks), key, phis))
    if cached is not None and cached[0] is networks:
        return cached[1]
    name = _store_key(networks, key, phis)
    stored = _stored_colour_ratios().get(name) if name is not None else None
    ratios = np.array(stored, dtype=float) if stored is not None else _measure_colour_ratios(networks, key, phis)
    _COLOUR_RATIOS[(id(networks), key, phis)] = (networks, ratios)
    return ratios


def _store_key(networks: PeriodNetworks, key: tuple, phis: tuple[float, ...]) -> str | None:
    """The store's key of one table (``None`` for a network without a file or settings JSON cannot spell)."""
    path = networks.reference.path
    if path is None or not Path(path).is_file():
        return None
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    series = [COLOUR_RATIO_SERIES, COLOUR_RATIO_SAMPLES, COLOUR_RATIO_SIGMA_M, COLOUR_RATIO_FROM, COLOUR_RATIO_SEED]
    try:
        return json.dumps([digest, list(key), list(phis), series])
    except TypeError:
        return None


@functools.lru_cache(maxsize=1)
def _stored_colour_ratios() -> dict[str, list[float]]:
    """The store's tables (empty when its file is missing)."""
    try:
        return json.loads(COLOUR_RATIO_STORE.read_text())["tables"]
    except FileNotFoundError:
        return {}


def refresh_colour_ratio_store() -> Path:
    """Measure and write the ratios of every shipped network kind for the registered ``sdae-bank``'s correlations.

    Run after retraining the shipped checkpoints: ``python -c "from estimation.sdae_r import
    refresh_colour_ratio_store as r; r()"``. Returns the file written.
    """
    from estimation.registry import VARIANT_SETTINGS

    phis = coloured_correlations(VARIANT_SETTINGS["sdae-bank"]["q_bank_noise_correlations"])
    tables = {}
    for cls in (SdaeR, SgdSdaeR, DaeR):
        est = cls().batched()
        key = est.colour_ratio_key()
        tables[_store_key(est.networks, key, phis)] = _measure_colour_ratios(est.networks, key, phis).tolist()
    COLOUR_RATIO_STORE.write_text(json.dumps({"tables": tables}, indent=1) + "\n")
    _stored_colour_ratios.cache_clear()
    return COLOUR_RATIO_STORE


def _measure_colour_ratios(networks: PeriodNetworks, key: tuple, phis: tuple[float, ...]) -> np.ndarray:
    """Measure :func:`_colour_ratio_table`'s ratios: standing targets in AR(1) noise through the estimator itself."""
    n = COLOUR_RATIO_SERIES
    rng = np.random.default_rng(COLOUR_RATIO_SEED)
    phi = np.repeat(np.asarray((0.0, *phis)), n)[:, None]  # white first: the reference
    xi = rng.standard_normal((COLOUR_RATIO_SAMPLES, len(phi), 2))
    v = np.empty_like(xi)
    v[0] = xi[0]
    for k in range(1, COLOUR_RATIO_SAMPLES):  # unit-variance AR(1) per axis, stationary from the first sample
        v[k] = phi * v[k - 1] + np.sqrt(1.0 - phi**2) * xi[k]
    est = BatchSdaeR(networks, *key)
    rows = np.arange(len(phi))
    est.reset(len(rows))
    sigma = COLOUR_RATIO_SIGMA_M
    nominal = np.full(len(rows), sigma)
    hph = np.zeros((len(rows), 2, 2))
    total = np.zeros(len(rows))
    dt = networks.reference.sample_period_s
    for k in range(COLOUR_RATIO_SAMPLES):
        z = sigma * v[k]
        r = est.estimate(rows, BatchRContext(np.full(len(rows), k * dt), z, z, hph, nominal))
        if k >= COLOUR_RATIO_FROM:
            total += r[:, 0, 0] + r[:, 1, 1]
    means = total.reshape(-1, n).mean(axis=1)
    return means[1:] / means[0]


class DaeR(SdaeR):
    """:class:`SdaeR` with the one-hidden-layer DAE checkpoint (the paper's "Kalman filter using DAE")."""

    name = "dae"
    default_kind = "dae"


class SgdSdaeR(SdaeR):
    """:class:`SdaeR` with the SDAE trained by SGD with momentum (the paper's Fig. 10 comparison)."""

    name = "sdae-sgd"
    default_kind = "sdae-sgd"


#: estimator name -> factory(**settings) of one track's estimator
SDAE_R_ESTIMATORS: dict[str, Callable[..., MeasurementNoiseEstimator]] = {
    cls.name: cls for cls in (SdaeR, PaperSdaeR, DaeR, PaperDaeR, SgdSdaeR)
}

for _name, _factory in SDAE_R_ESTIMATORS.items():
    register_r_estimator(_name, _factory)
