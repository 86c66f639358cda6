"""Kalman maths of the tracker: the per-target filter (filterpy's names and equations) and stacked batches of it.

:class:`KalmanTrackFilter` is one target's (extended) Kalman filter in a ``filterpy.kalman.KalmanFilter``
container (x, P, F, Q, R, H); :func:`predict_filters` / :func:`update_filters` run many of them as stacked arrays
(the Joseph-form update :func:`_joseph_update`), :func:`predict_filter_paths` propagates them over a horizon.
:func:`_safe_r` / :func:`safe_r_batch` make an estimator's R symmetric positive definite before an update.
Behind settings (default off): per-track adaptive process noise (:func:`whiteness_accel_psd`,
:func:`matched_accel_psd`) and a robust update (:func:`robust_r_factor`, :func:`kalman_update`).
:class:`TrackerSettings` are the settings of the filter and of the tracker built on it (:mod:`estimation.tracker`).
"""

from __future__ import annotations

import contextlib
import functools
import math
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from estimation import models
from estimation.field_types import check_field_types
from estimation.imm_models import ImmSettings
from estimation.r_estimators import DEFAULT_FLOOR_M2, clip_to_floor, clip_to_floor_batch

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter


ADAPTIVE_Q_METHODS = ("off", "matching", "whiteness", "bank")  # values of TrackerSettings.adaptive_q
ADAPTIVE_Q_PREDICTIONS = ("adapted", "nominal", "nominal-member")  # values of TrackerSettings.adaptive_q_predictions
ROBUST_UPDATES = ("off", "huber", "student-t")  # values of TrackerSettings.robust_update
EARLY_EVIDENCE = ("none", "colour")  # values of TrackerSettings.q_bank_early_evidence
IMM_PREDICTION_COVARIANCES = ("mixture", "cv")  # values of TrackerSettings.imm_prediction_covariance
IMM_PREDICTION_MEANS = ("mixture", "cv")  # values of TrackerSettings.imm_prediction_means
MEASUREMENT_DIM = 2  # m, the dimension of z (position) [-]


@dataclass(frozen=True)
class TrackerSettings:
    """Settings of the EKF tracker and of :func:`filter_trajectory`.

    Attributes:
        motion_model: ``"cv"`` (constant velocity), ``"unicycle"`` (coordinated turn, eq. 7-8) or ``"imm"`` (the
            interacting multiple model of :mod:`estimation.imm`: constant velocity, coordinated turn and
            near-stationary; its own process noises, ``accel_psd_m2ps3`` then only serves foreign tracks and the
            ``"cv"`` prediction covariance, ``imm_prediction_covariance``).
        accel_psd_m2ps3: PSD q of the white (longitudinal) acceleration noise [m^2/s^3].
        yaw_accel_psd_rad2ps3: PSD of the white angular acceleration noise, unicycle only [rad^2/s^3].
        gate_probability: probability mass of the chi-square validation gate (2 dof).
        handover_probability: a newly confirmed track inside this chi-square gate (2 dof) of a confirmed track that
            missed its detection this tick is handed to that track instead of getting a new id (0: never).
        confirm_hits: hits needed to confirm a tentative track.
        confirm_window: ticks since birth within which those hits must come, else the tentative track is dropped.
        delete_after_s: a track is deleted when this long without an update [s].
        init_speed_sigma_mps: prior sigma of each velocity component of a new track [m/s].
        init_yaw_rate_sigma_radps: prior sigma of omega when a unicycle track is started [rad/s].
        unicycle_init_updates: updates a unicycle track spends as a CV filter before conversion.
        radius_m: obstacle radius reported in every :class:`TrackEstimate` [m].
        truth_match_m: a confirmed track takes the id of the nearest true obstacle within this distance [m].
        imm_settings: settings of the IMM (``motion_model="imm"``): an ``estimation.imm.ImmSettings``, a table of
            its fields (as a scenario's ``[estimator]`` table gives it) or ``None`` for its defaults.
        imm_prediction_settings: IMM settings whose process noise the predicted paths use (``predict_paths``), in
            the same forms; ``None``: those of the filter. The mixture prediction ignores mode switches within the
            horizon and motion outside the three models, so a planner may want it wider than the filter's own.
        imm_prediction_covariance: the position covariance of the IMM's predicted paths (``predict_paths``; the
            means are the mixture's either way): ``"mixture"``, the mixture's own (each mode's covariance plus the
            spread of the mode means); or ``"cv"``, the constant-velocity propagation of the combined posterior
            [x, y, vx, vy] covariance with ``accel_psd_m2ps3``, the covariance a CV tracker of these settings
            predicts from that state (:func:`_cv_paths`). Other motion models ignore it.
        imm_prediction_means: the means of the IMM's predicted paths: ``"mixture"``, the mixture prediction's;
            or ``"cv"``, constant-velocity extrapolation of the combined posterior (the IMM filters, the paths are
            a CV tracker's from its state). Other motion models ignore it.
        adaptive_q: ``"off"`` (the fixed ``accel_psd_m2ps3``), ``"matching"``, ``"whiteness"`` or ``"bank"``: each
            constant-velocity track adapts its own acceleration PSD q, by covariance matching of its velocity
            corrections (:func:`matched_accel_psd`), by driving the lag-1 correlation of its whitened innovations
            to zero (:func:`whiteness_accel_psd`), or by a bank of CV filters over q weighted by their faded
            innovation likelihoods (:mod:`estimation.q_bank`; the track is the bank's mixture); the predicted paths
            use each track's q. Unicycle tracks keep the fixed PSDs, but for the ``"bank"``, whose members scale
            both unicycle PSDs by their factor (their predicted paths use the fixed PSDs). ``"bank"`` runs in the
            tracker and in :func:`~estimation.trajectory_filter.filter_trajectories` (and ``filter_trajectory``,
            through it), not in a lone :class:`KalmanTrackFilter`.
        adaptive_q_time_constant_s: time constant of the fading-memory average of the matching [s].
        adaptive_q_min_factor: lower bound of the adapted q, as a multiple of ``accel_psd_m2ps3`` [-] (0.05 and
            the gain 2 were chosen on selection seeds and tracks, see the README; before, 0.25 and 1).
        adaptive_q_max_factor: upper bound of the adapted q, as a multiple of ``accel_psd_m2ps3`` [-].
        adaptive_q_whiteness_gain: gain kappa of the ``"whiteness"`` law: ln q moves by kappa per time constant at a
            lag-1 correlation of one [-].
        q_bank_factors: the lowest and highest q of the ``"bank"`` members, as multiples of ``accel_psd_m2ps3``;
            the members lie a factor ``q_bank_ratio`` apart between them [-] (chosen on selection cells, see the
            README; the registered ``sdae-bank`` reaches down to 2^-20 under a prior over q,
            ``estimation.registry.VARIANT_SETTINGS``).
        q_bank_ratio: the factor between neighbouring members' q in the ``"bank"`` [-].
        q_bank_unicycle: whether a unicycle track keeps its ``"bank"`` after its CV start (each member converted to
            the unicycle EKF, both PSDs scaled by its factor); ``False``: the bank's mixture becomes one unicycle
            EKF with the fixed PSDs, as before 2026-12-24.
        q_bank_noise_correlations: the lag-1 correlations phi of the measurement noise that the ``"bank"``'s members
            assume, one set of members over q per value (AR(1) noise v_k = phi v_(k-1) + xi_k per axis, the update
            by measurement differencing, :mod:`estimation.q_bank`); 0 is white noise and must be among them [-].
        q_bank_white_prior: prior probability of white noise among the ``q_bank_noise_correlations`` (the others
            share the rest equally); a lasting prior, the members' log-weights keep its log under the fading [-].
        q_bank_nominal_weight: lasting prior weight of the ``"bank"``'s member at q0 (per noise correlation) over each
            other member's; 1: all equally probable [-].
        q_bank_prior_decades: standard deviation of the ``"bank"``'s lasting prior over log10 (q / q0), a Gaussian
            (per noise correlation; 0: flat over the members) [decades].
        q_bank_memory_s: time constant of the fading of the members' log-likelihoods in the ``"bank"`` [s].
        q_bank_evidence_after: a track's first updates whose innovations are no evidence about q: the members are
            updated, their weights stay at the prior. A windowed R estimator (the SDAE's) gives the nominal R until
            its first window is full, and an innovation scored under a nominal R that is off says as much about R
            as about q (a nominal 3x too low: the members with a high q, whose S is largest, take the weight; on
            straight lines 29 % more error over the first quarter of a 30 s run than with the nominal right, README
            "Holding back a track's first updates"); 0: every update counts [updates].
        q_bank_early_evidence: what those first updates still weigh: ``"none"``, nothing (the weights stay at the
            prior); ``"colour"``, the noise correlations (each correlation's members move together by that set's
            marginal likelihood, their weights over q within it unchanged).
        adaptive_q_predictions: the q of an adaptive track's predicted paths (``predict_paths``, the planner's
            input): ``"adapted"``, the track's own (adapted, or the bank's weighted) q; or ``"nominal"``,
            ``accel_psd_m2ps3``: the track's state comes from the adaptation, the uncertainty it is extrapolated
            with is the nominal model's (a planner's margin for a change of motion within the horizon); or, for
            the ``"bank"`` only, ``"nominal-member"``: the mixture's mean with the covariance of the bank's member
            at q0 (an ordinary filter of the nominal model beside the others), both extrapolated with q0. The
            mixture's own covariance shrinks when the weight sits on low-q members, and the planner's margins with
            it (README, "Which tracker is the default").
        robust_update: ``"off"`` (Gaussian), ``"huber"`` or ``"student-t"``: the update inflates R by a factor of the
            innovation's Mahalanobis distance (:func:`robust_r_factor`), Joseph form kept.
        robust_huber_threshold: Mahalanobis distance d = sqrt(y^T S^-1 y) beyond which Huber inflates R by d / c [-]
            (3.0 since 2026-12-24, about the 2-D innovation's 99 % point, sqrt(chi2_2(0.99)) = 3.03: a Gaussian
            innovation exceeds it 1.1 % of the time, against 4.4 % at the 1-D habit of 2.5; chosen on selection
            cells, README "A robust update in the default").
        robust_student_dof: degrees of freedom nu of the Student-t measurement noise [-].
    """

    motion_model: str = "cv"
    accel_psd_m2ps3: float = 0.5
    yaw_accel_psd_rad2ps3: float = 0.5
    gate_probability: float = 0.99
    handover_probability: float = 0.9999
    confirm_hits: int = 3
    confirm_window: int = 5
    delete_after_s: float = 1.0
    init_speed_sigma_mps: float = 1.5
    init_yaw_rate_sigma_radps: float = 0.5
    unicycle_init_updates: int = 3
    radius_m: float = 0.3
    truth_match_m: float = 1.0
    imm_settings: ImmSettings | dict | None = None
    imm_prediction_settings: ImmSettings | dict | None = None
    imm_prediction_covariance: str = "mixture"
    imm_prediction_means: str = "mixture"
    adaptive_q: str = "off"
    adaptive_q_time_constant_s: float = 2.0
    adaptive_q_min_factor: float = 0.05
    adaptive_q_max_factor: float = 16.0
    adaptive_q_whiteness_gain: float = 2.0
    q_bank_factors: tuple[float, float] = (4.0**-6, 4.0)
    q_bank_memory_s: float = 10.0
    q_bank_ratio: float = 4.0
    q_bank_unicycle: bool = True
    q_bank_noise_correlations: tuple[float, ...] = (0.0,)
    q_bank_white_prior: float = 0.95
    q_bank_nominal_weight: float = 1.0
    q_bank_prior_decades: float = 0.0
    q_bank_evidence_after: int = 0
    q_bank_early_evidence: str = "none"
    adaptive_q_predictions: str = "adapted"
    robust_update: str = "off"
    robust_huber_threshold: float = 3.0
    robust_student_dof: float = 4.0

    def __post_init__(self):
        check_field_types(self, "tracker settings")  # the [estimator.imm_settings] tables too
        models.check_model(self.motion_model, models.TRACKER_MODELS)
        for name in ("imm_settings", "imm_prediction_settings"):
            if isinstance(getattr(self, name), dict):
                object.__setattr__(self, name, _imm_settings_from_table(getattr(self, name)))  # frozen: set once
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"gate_probability must be in (0, 1), got {self.gate_probability}")
        if not 0.0 <= self.handover_probability < 1.0:
            raise ValueError(f"handover_probability must be in [0, 1), got {self.handover_probability}")
        if not 1 <= self.confirm_hits <= self.confirm_window:
            raise ValueError(f"need 1 <= confirm_hits <= confirm_window, got {self.confirm_hits}/{self.confirm_window}")
        if self.delete_after_s <= 0.0 or self.accel_psd_m2ps3 < 0.0 or self.yaw_accel_psd_rad2ps3 < 0.0:
            raise ValueError("delete_after_s must be > 0 and the noise PSDs >= 0")
        self._check_adaptive()

    def _check_adaptive(self) -> None:
        """Validate the adaptive-Q, robust-update and IMM prediction settings."""
        if self.adaptive_q not in ADAPTIVE_Q_METHODS:
            raise ValueError(f"adaptive_q must be one of {ADAPTIVE_Q_METHODS}, got {self.adaptive_q!r}")
        if self.adaptive_q != "off" and self.motion_model == "imm":
            raise ValueError("adaptive_q: the IMM has its own process noises; use motion_model 'cv' or 'unicycle'")
        if self.robust_update != "off" and self.motion_model == "imm":
            raise ValueError("robust_update: not in the IMM (estimation.imm's offline filter has none); use 'cv' or "
                             "'unicycle'")  # fmt: skip
        if not (self.adaptive_q_time_constant_s > 0.0 and 0.0 < self.adaptive_q_min_factor <= 1.0
                <= self.adaptive_q_max_factor):  # fmt: skip
            raise ValueError("need adaptive_q_time_constant_s > 0 and 0 < adaptive_q_min_factor <= 1 <= max_factor")
        self._check_bank()
        if self.robust_update not in ROBUST_UPDATES:
            raise ValueError(f"robust_update must be one of {ROBUST_UPDATES}, got {self.robust_update!r}")
        if not (self.robust_huber_threshold > 0.0 and self.robust_student_dof > 0.0):
            raise ValueError("robust_huber_threshold and robust_student_dof must be > 0")
        if self.imm_prediction_covariance not in IMM_PREDICTION_COVARIANCES:
            raise ValueError(f"imm_prediction_covariance must be one of {IMM_PREDICTION_COVARIANCES}, "
                             f"got {self.imm_prediction_covariance!r}")  # fmt: skip
        if self.imm_prediction_means not in IMM_PREDICTION_MEANS:
            raise ValueError(f"imm_prediction_means must be one of {IMM_PREDICTION_MEANS}, "
                             f"got {self.imm_prediction_means!r}")  # fmt: skip

    def _check_bank(self) -> None:
        """Validate the ``"bank"`` settings and what ``adaptive_q_predictions`` asks of them."""
        object.__setattr__(self, "q_bank_factors", tuple(float(f) for f in self.q_bank_factors))  # a TOML list too
        lo, hi = self.q_bank_factors
        if not (math.isfinite(hi) and 0.0 < lo <= hi <= 2.0**30 * lo and self.q_bank_memory_s > 0.0):
            raise ValueError(f"need 0 < q_bank_factors[0] <= q_bank_factors[1] <= 2^30 q_bank_factors[0] and "
                             f"q_bank_memory_s > 0, got {self.q_bank_factors} and {self.q_bank_memory_s}")  # fmt: skip
        if not (math.isfinite(self.q_bank_ratio) and 1.0 < self.q_bank_ratio <= 2.0**10):
            raise ValueError(f"need 1 < q_bank_ratio <= 1024, got {self.q_bank_ratio}")
        phis = tuple(float(v) for v in self.q_bank_noise_correlations)
        object.__setattr__(self, "q_bank_noise_correlations", phis)  # a TOML list too
        if not (phis and 0.0 in phis and len(set(phis)) == len(phis) and all(-1.0 < v < 1.0 for v in phis)):
            raise ValueError(f"q_bank_noise_correlations: need distinct values in (-1, 1), 0 among them, got {phis}")
        if not 0.0 < self.q_bank_white_prior <= 1.0 or (self.q_bank_white_prior == 1.0 and len(phis) > 1):
            raise ValueError(f"q_bank_white_prior: need 0 < p < 1 (or 1 with white noise alone), got "
                             f"{self.q_bank_white_prior}")  # fmt: skip
        if not (math.isfinite(self.q_bank_nominal_weight) and self.q_bank_nominal_weight > 0.0):
            raise ValueError(f"q_bank_nominal_weight: need a finite weight > 0, got {self.q_bank_nominal_weight}")
        if not (math.isfinite(self.q_bank_prior_decades) and self.q_bank_prior_decades >= 0.0):
            raise ValueError(f"q_bank_prior_decades: need a finite width >= 0 (0: a flat prior), got "
                             f"{self.q_bank_prior_decades}")  # fmt: skip
        if self.q_bank_evidence_after < 0:
            raise ValueError(f"q_bank_evidence_after: need a count of updates >= 0, got {self.q_bank_evidence_after}")
        if self.q_bank_early_evidence not in EARLY_EVIDENCE:
            raise ValueError(f"q_bank_early_evidence must be one of {EARLY_EVIDENCE}, "
                             f"got {self.q_bank_early_evidence!r}")  # fmt: skip
        steps_to_q0 = -math.log(lo) / math.log(self.q_bank_ratio)  # the member at q0 is this many ratios above lo
        if self.adaptive_q_predictions not in ADAPTIVE_Q_PREDICTIONS:
            raise ValueError(f"adaptive_q_predictions must be one of {ADAPTIVE_Q_PREDICTIONS}, "
                             f"got {self.adaptive_q_predictions!r}")  # fmt: skip
        if self.adaptive_q_predictions == "nominal-member" and (
            self.adaptive_q != "bank" or not (lo <= 1.0 <= hi and abs(steps_to_q0 - round(steps_to_q0)) < 1e-9)
        ):
            raise ValueError(f"adaptive_q_predictions 'nominal-member' needs adaptive_q 'bank' with a member at q0 "
                             f"(q_bank_factors[0] a power of q_bank_ratio at most 1, [1] at least 1), got adaptive_q "
                             f"{self.adaptive_q!r}, q_bank_factors {self.q_bank_factors}, q_bank_ratio "
                             f"{self.q_bank_ratio}")  # fmt: skip


def _imm_settings_from_table(table: dict) -> ImmSettings:
    """``estimation.imm.ImmSettings`` from a table of its fields (a TOML array arrives as a list)."""
    fields = dict(table)
    if "initial_mode_probabilities" in fields:
        fields["initial_mode_probabilities"] = tuple(fields["initial_mode_probabilities"])
    return ImmSettings(**fields)


def _safe_r(r: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """The estimator's R made symmetric PD; a malformed or non-finite R falls back to ``fallback``.

    Same result as ``clip_to_floor(r, DEFAULT_FLOOR_M2)``, whose eigen-decomposition is skipped when the closed-form
    smallest eigenvalue of the symmetrised 2x2 R is clearly above the floor (the R is then returned symmetrised).
    """
    r = np.asarray(r, dtype=float)
    if r.shape != (2, 2):
        return fallback.copy()
    (r00, r01), (r10, r11) = r.tolist()
    if not (math.isfinite(r00) and math.isfinite(r01) and math.isfinite(r10) and math.isfinite(r11)):
        return fallback.copy()
    off = 0.5 * (r01 + r10)
    mid, half = 0.5 * (r00 + r11), 0.5 * (r00 - r11)
    lam_min = mid - math.sqrt(half * half + off * off)
    margin = 1e-9 * (abs(r00) + abs(r11) + abs(off)) + 1e-6 * DEFAULT_FLOOR_M2  # >> closed-form rounding error
    if lam_min > DEFAULT_FLOOR_M2 + margin:
        return np.array([[0.5 * (r00 + r00), off], [off, 0.5 * (r11 + r11)]])  # clip_to_floor's 0.5 (R + R^T)
    return clip_to_floor(r, DEFAULT_FLOOR_M2)


def safe_r_batch(r: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """:func:`_safe_r` of a stack (U, 2, 2): symmetric PD R; a non-finite R takes ``fallback``.

    Where the closed-form smallest eigenvalue is clearly above the floor, R is only symmetrised (0.5 (R + R^T),
    the same numbers as the per-track function); elsewhere it is projected on the floor
    (:func:`~estimation.r_estimators.clip_to_floor_batch`), as the per-track function does.
    """
    r = np.asarray(r, dtype=float)
    r4 = r.reshape(-1, 4)
    diagonal = r4[:, ::3]
    if (r4[:, 1:3] == 0.0).all() and ((diagonal >= 2.0 * DEFAULT_FLOOR_M2) & (diagonal <= 1.0)).all():
        # the usual R (diagonal, variances in [2 floor, 1 m^2]): the closed-form test below surely passes
        # (lam_min = min variance, margin <= 2e-9 m^2), so the result is 0.5 (R + R^T), found with 4 operations
        return 0.5 * (r + r.swapaxes(-1, -2))
    r00, r01, r10, r11 = r4.T
    finite = np.isfinite(r00) & np.isfinite(r01) & np.isfinite(r10) & np.isfinite(r11)
    every_finite = bool(finite.all())
    with contextlib.nullcontext() if every_finite else np.errstate(invalid="ignore"):
        off = 0.5 * (r01 + r10)
        mid, half = 0.5 * (r00 + r11), 0.5 * (r00 - r11)
        lam_min = mid - np.sqrt(half * half + off * off)
        margin = 1e-9 * (np.abs(r00) + np.abs(r11) + np.abs(off)) + 1e-6 * DEFAULT_FLOOR_M2
        clear = lam_min > DEFAULT_FLOOR_M2 + margin  # False where not finite
    sym = 0.5 * (r + r.swapaxes(-1, -2))
    if every_finite and clear.all():
        return sym
    out = np.array(fallback, dtype=float, copy=True)
    out[clear] = sym[clear]
    clip = finite & ~clear
    if clip.any():
        out[clip] = clip_to_floor_batch(r[clip], DEFAULT_FLOOR_M2)
    return out


@functools.lru_cache(maxsize=32)
def _cv_f_q(dt_s: float, accel_psd_m2ps3: float) -> tuple[np.ndarray, np.ndarray]:
    """Read-only F and Q of the constant-velocity model over ``dt_s`` (cached: every track of a tick shares dt)."""
    f, q = models.cv_transition(dt_s), models.cv_process_noise(dt_s, accel_psd_m2ps3)
    f.setflags(write=False)
    q.setflags(write=False)
    return f, q


def _cv_f_q_batch(dts, accel_psd_m2ps3) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of the CV model for a batch of dts (N,), shared when the dts are equal, else stacked.

    One read-only (4, 4) pair when every dt is the same (the usual case: every track was last predicted at the
    previous tick), else (N, 4, 4) arrays built from one cached pair (:func:`_cv_f_q`) per distinct dt.
    ``accel_psd_m2ps3`` is one PSD, or one per row (N,) (adaptive q): then Q = q_i Q(dt_i, 1), (N, 4, 4).
    """
    dts = np.asarray(dts, dtype=float)
    per_row = np.ndim(accel_psd_m2ps3) > 0
    psd = 1.0 if per_row else accel_psd_m2ps3
    if (dts == dts[0]).all():
        f, q = _cv_f_q(float(dts[0]), psd)
    else:
        distinct, inverse = np.unique(dts, return_inverse=True)
        pairs = [_cv_f_q(dt, psd) for dt in distinct.tolist()]
        f, q = np.array([f for f, _ in pairs])[inverse], np.array([q for _, q in pairs])[inverse]
    if per_row:
        q = np.asarray(accel_psd_m2ps3, dtype=float)[:, None, None] * q
    return f, q


_ADJ_SIGN = np.array([[1.0, -1.0], [-1.0, 1.0]])
_EYE2 = np.eye(2)
_EYE2.setflags(write=False)


def _inv_2x2(s: np.ndarray) -> np.ndarray:
    """Closed-form inverse of a stack (..., 2, 2) of 2x2 matrices (``np.linalg.inv`` costs several times more)."""
    det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
    return s[..., ::-1, ::-1].swapaxes(-1, -2) * _ADJ_SIGN / det[..., None, None]  # adjugate / det


class KalmanTrackFilter:
    """The (extended) Kalman filter of one target, held in a ``filterpy.kalman.KalmanFilter`` (x, P, F, Q, R, H).

    Prediction: x = f(x, dt), P = F P F^T + Q with F the (CV: exact, unicycle: Jacobian) transition. Update: the
    standard Kalman update in the Joseph form P = (I - KH) P (I - KH)^T + K R K^T, so P stays symmetric PSD even
    with an adaptive, suboptimal R (H is linear for both models).

    Both are written out (:func:`predict_filters`, :func:`update_filters`) on the filterpy container rather than
    calling ``KalmanFilter.predict`` / ``update``: with 4x4 and 2x2 matrices filterpy's generic machinery (reshaping
    z, ``np.linalg.inv`` of S, prior and posterior copies, ``deepcopy(z)``) costs several times the arithmetic, and a
    tracker step runs it for every track; written out, the tracker also runs all its tracks in one stacked batch.
    The equations and the attributes they leave behind (x, P, F, Q, R, y, S, SI, K) are filterpy's.
    """

    def __init__(self, z: np.ndarray, t_s: float, pos_var_m2: float, settings: TrackerSettings):
        if settings.adaptive_q == "bank":
            raise ValueError("adaptive_q='bank' is a bank of filters per track: use the tracker or "
                             "estimation.trajectory_filter.filter_trajectories, not one KalmanTrackFilter")  # fmt: skip
        self.settings = settings
        self.model = "cv"
        self.t_s = float(t_s)
        self.t_update_s = float(t_s)  # time of the last update (or birth): the dt of the adaptive-Q matching
        self.q_psd = float(settings.accel_psd_m2ps3)  # acceleration PSD in force (adapted with adaptive_q) [m^2/s^3]
        self.u_prev = np.zeros(2)  # whitened innovation of the last update (adaptive_q "whiteness")
        self.n_updates = 0
        v_var = settings.init_speed_sigma_mps**2
        self.kf = self._new_kf(
            "cv", np.array([z[0], z[1], 0.0, 0.0]), np.diag([pos_var_m2, pos_var_m2, v_var, v_var]), pos_var_m2
        )

    @staticmethod
    def _new_kf(model: str, x: np.ndarray, p: np.ndarray, r_var: float) -> KalmanFilter:
        """A filterpy KalmanFilter for ``model`` holding state ``x`` and covariance ``p``."""
        from filterpy.kalman import KalmanFilter  # here: filterpy's package import pulls in scipy.stats (~0.3 s)

        n = models.STATE_DIM[model]
        kf = KalmanFilter(dim_x=n, dim_z=2)
        kf.x = np.asarray(x, dtype=float).reshape(n, 1)
        kf.P = np.asarray(p, dtype=float).copy()
        kf.H = models.measurement_matrix(model)
        kf.R = r_var * np.eye(2)
        return kf

    @property
    def x(self) -> np.ndarray:
        """Current state (n,) in the filter's own model."""
        return self.kf.x.ravel()

    @property
    def P(self) -> np.ndarray:  # noqa: N802 - filterpy's name
        """Current state covariance (n, n)."""
        return self.kf.P

    def predict(self, t_s: float) -> None:
        """Predict to ``t_s`` (no-op when ``t_s`` is not after the filter's time)."""
        predict_filters([self], t_s)

    def predicted_measurement(self) -> tuple[np.ndarray, np.ndarray]:
        """z_pred = H x (2,) and H P H^T (2, 2) at the current (prior) state (H picks the position)."""
        return self.kf.x[:2, 0].copy(), self.kf.P[:2, :2].copy()

    def update(self, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Kalman update with measurement ``z`` and covariance ``r``; returns (y, S), or ``None`` if rejected.

        A non-finite result (which a finite z and PD R cannot produce, but a pathological P could) leaves the
        filter at its prior, so a bad update never corrupts the track.
        """
        return update_filters([self], [z], [r])[0]

    def _after_update(self, r: np.ndarray) -> None:
        """Bookkeeping of an accepted update: wrap the heading, keep R, count; start the unicycle filter when due."""
        if self.model == "unicycle":
            self.kf.x[2, 0] = models.wrap_angle(self.kf.x[2, 0])
        self.kf.R = r
        self.n_updates += 1
        if self.settings.motion_model == "unicycle" and self.model == "cv":
            if self.n_updates >= self.settings.unicycle_init_updates:
                x5, p5 = models.cv_to_unicycle(self.x, self.P, self.settings.init_yaw_rate_sigma_radps)
                self.kf = self._new_kf("unicycle", x5, p5, float(np.mean(np.diag(r))))
                self.model = "unicycle"

    def position_velocity(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (2,), velocity (2,) and the (4, 4) covariance of [x, y, vx, vy]."""
        return filter_states([self])[0]

    def predict_path(self, horizon_steps: int, dt_s: float, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Times (K,), means (K, 2) and position covariances (K, 2, 2) at t_s + k dt_s, k = 1..K (with Q)."""
        times, means, covs = predict_filter_paths([self], horizon_steps, dt_s, t_s)
        return times, means[0], covs[0]


def _groups(filters: list[KalmanTrackFilter]) -> list[list[int]]:
    """Indices of ``filters`` grouped by motion model and settings (each group runs as one stacked batch)."""
    groups: dict[tuple[str, int], list[int]] = {}
    for i, flt in enumerate(filters):
        groups.setdefault((flt.model, id(flt.settings)), []).append(i)
    return list(groups.values())


def predict_filters(filters: list[KalmanTrackFilter], t_s: float) -> None:
    """Predict every filter to ``t_s`` (those not before ``t_s`` stay): x = f(x, dt), P = F P F^T + Q, stacked.

    Constant velocity: filterpy's linear predict (alpha = 1) with F and Q cached per dt. Unicycle: the EKF
    prediction, the mean through f itself and P through its Jacobian F (filterpy would propagate the mean with F x).
    """
    t = float(t_s)
    todo = [flt for flt in filters if t - flt.t_s > 0.0]
    for idx in _groups(todo):
        group = [todo[i] for i in idx]
        s = group[0].settings
        dts = [t - flt.t_s for flt in group]
        x = np.array([flt.kf.x for flt in group])  # (N, n, 1)
        if group[0].model == "cv":
            # each filter's own q when it adapts: Q = q_i Q(dt, 1)
            psd = np.array([flt.q_psd for flt in group]) if s.adaptive_q != "off" else s.accel_psd_m2ps3
            F, Q = _cv_f_q_batch(dts, psd)  # filterpy's names
            Fs = [F] * len(group) if F.ndim == 2 else list(F)  # a shared F is read-only, shared by the group
            Qs = [Q] * len(group) if Q.ndim == 2 else list(Q)
            x = F @ x
        else:
            x, F, Q = models.unicycle_predict_batch(x[:, :, 0], dts, s.accel_psd_m2ps3, s.yaw_accel_psd_rad2ps3)
            x, Fs, Qs = x[:, :, None], list(F), list(Q)
        P = F @ np.array([flt.kf.P for flt in group]) @ F.swapaxes(-1, -2) + Q
        for flt, f, q, xi, pi in zip(group, Fs, Qs, x, P, strict=True):
            flt.kf.F, flt.kf.Q, flt.kf.x, flt.kf.P = f, q, xi, pi
            flt.t_s = t


def update_filters(filters: list[KalmanTrackFilter], zs, rs) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Kalman-update each filter with its measurement z (2,) and covariance R (2, 2), stacked per model.

    Per filter, (y, S) of the update, or ``None`` where the result was non-finite (that filter keeps its prior).
    With ``robust_update`` S holds the inflated R (:func:`kalman_update`; the filter's ``kf.R`` keeps the given R);
    with ``adaptive_q`` a CV filter's ``q_psd`` is matched (:func:`matched_accel_psd`).
    """
    results: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(filters)
    z_all = np.asarray(zs, dtype=float).reshape(-1, 2, 1)
    r_all = np.asarray(rs, dtype=float).reshape(-1, 2, 2)
    for idx in _groups(filters):
        group = [filters[i] for i in idx]
        kf0 = group[0].kf
        R = r_all[idx]
        x = np.array([flt.kf.x for flt in group])
        P = np.array([flt.kf.P for flt in group])
        settings = group[0].settings
        y, S, SI, K, x_post, P_post, _ = kalman_update(x, P, z_all[idx], R, kf0.H, kf0._I, settings)
        ok = (np.isfinite(x_post).all(axis=(1, 2)) & np.isfinite(P_post).all(axis=(1, 2))).tolist()
        P_post = 0.5 * (P_post + P_post.swapaxes(-1, -2))
        q_new = None
        if settings.adaptive_q != "off" and group[0].model == "cv":
            q_old, u_prev = np.array([flt.q_psd for flt in group]), np.array([flt.u_prev for flt in group])
            dts = np.array([flt.t_s - flt.t_update_s for flt in group])
            q_new, u_new = adapted_accel_psd(q_old, settings.accel_psd_m2ps3, K, S, y, u_prev, dts, settings)
            q_new = q_new.tolist()
        for n, (i, flt) in enumerate(zip(idx, group, strict=True)):
            if ok[n]:
                kf = flt.kf
                kf.y, kf.S, kf.SI, kf.K, kf.x, kf.P = y[n], S[n], SI[n], K[n], x_post[n], P_post[n]
                results[i] = y[n, :, 0], S[n]
                flt.t_update_s = flt.t_s
                if q_new is not None:
                    flt.q_psd, flt.u_prev = q_new[n], u_new[n]
                flt._after_update(R[n])
    return results


def _joseph_update(x, P, z, R, H, I):  # noqa: E741 - textbook names
    """Stacked Kalman update (filterpy's equations): y, S, S^-1, K, x_post, P_post (Joseph form, not symmetrised).

    y = z - H x, S = H P H^T + R, K = P H^T S^-1, x_post = x + K y, P_post = (I - KH) P (I - KH)^T + K R K^T,
    with H x = x[:2] and P H^T = P[:, :2] (H picks the position) and the closed-form 2x2 inverse of S.
    """
    y = z - x[:, :2]
    PHT = P[:, :, :2]
    S = PHT[:, :2] + R
    SI = _inv_2x2(S)
    K = PHT @ SI
    I_KH = I - K @ H
    P_post = I_KH @ P @ I_KH.swapaxes(-1, -2) + K @ R @ K.swapaxes(-1, -2)
    return y, S, SI, K, x + K @ y, P_post


def robust_r_factor(y: np.ndarray, S: np.ndarray, settings: TrackerSettings) -> np.ndarray | None:  # noqa: N803
    """Per update, the factor lambda (U,) that inflates R (R -> lambda R) in a robust update; ``None`` when off.

    With d^2 = y^T S^-1 y the squared Mahalanobis distance of the innovation y (U, 2, 1) in S = H P H^T + R
    (U, 2, 2), one pass of the iteratively reweighted update (the Gaussian update with a weight w = 1 / lambda on
    the measurement):

    * Huber (Karlgaard & Schaub's Huber-based filter, weight min(1, c / d)): lambda = max(1, d / c);
    * Student-t noise of nu degrees of freedom (the EM / variational weight of Roth et al. 2013 and Piche et al.
      2012, from the prior residual): lambda = (nu + d^2) / (nu + m), m = 2.

    An innovation in the bulk (d <= c for Huber; d^2 ~ m for Student-t) keeps lambda near 1; an outlier's weight
    falls as 1 / d (Huber) or 1 / d^2 (Student-t), so it moves the state little and P stays large.
    """
    if settings.robust_update == "off":
        return None
    return robust_factor_from_d2((y.swapaxes(-1, -2) @ _inv_2x2(S) @ y)[:, 0, 0], settings)


def robust_factor_from_d2(d2: np.ndarray, settings: TrackerSettings) -> np.ndarray | None:
    """:func:`robust_r_factor` from the squared Mahalanobis distances d^2 (U,) themselves; ``None`` when off."""
    if settings.robust_update == "off":
        return None
    d2 = np.maximum(d2, 0.0)
    if settings.robust_update == "huber":
        return np.maximum(1.0, np.sqrt(d2) / settings.robust_huber_threshold)
    nu = settings.robust_student_dof
    return (nu + d2) / (nu + MEASUREMENT_DIM)


def kalman_update(x, P, z, R, H, I, settings: TrackerSettings):  # noqa: N803, E741 - textbook names
    """:func:`_joseph_update` with the robust R of ``settings`` (:func:`robust_r_factor`); also returns that R.

    Robust update off: exactly :func:`_joseph_update` with R. On: R_eff = lambda R from the prior innovation, then
    the same Joseph-form update with R_eff (so P stays symmetric PSD whatever lambda is).
    """
    if settings.robust_update != "off":
        y = z - x[:, :2]
        lam = robust_r_factor(y, P[:, :2, :2] + R, settings)
        R = lam[:, None, None] * R  # noqa: N806
    return (*_joseph_update(x, P, z, R, H, I), R)


def whitened_innovation(y: np.ndarray, S: np.ndarray) -> np.ndarray:  # noqa: N803
    """Whitened innovations u = L^-1 y (U, 2) of y (U, 2, 1), S = L L^T (closed-form Cholesky factor of each S)."""
    l00 = np.sqrt(S[:, 0, 0])
    l10 = S[:, 1, 0] / l00
    l11 = np.sqrt(np.maximum(S[:, 1, 1] - l10 * l10, 1e-300))
    u0 = y[:, 0, 0] / l00
    return np.stack([u0, (y[:, 1, 0] - l10 * u0) / l11], axis=1)


def whiteness_accel_psd(
    q_psd: np.ndarray, q0_psd, u: np.ndarray, u_prev: np.ndarray, dt_s: np.ndarray, settings: TrackerSettings
) -> np.ndarray:
    """Adapted PSDs q (U,) of CV tracks from the whiteness of their innovations (Mehra's optimality test).

    The innovations of the optimal filter are white, E[u_k . u_{k-1}] = 0 for the whitened innovations u; a gain
    too small for the target (q too low: the track lags a maneuver) makes consecutive innovations positively
    correlated, a gain too large (q too high, or R too small) negatively. Since in steady state the CV gain depends
    on q / R only, driving the lag-1 correlation to zero finds the gain of the least error whatever the error of R:

        ln q_k = ln q_{k-1} + kappa (1 - a) (u_k . u_{k-1}) / m,   a = exp(-dt / tau), m = 2,

    clipped to [min_factor, max_factor] q0 (``u_prev`` is zero before a track's first update: no step).
    """
    dt = np.maximum(np.asarray(dt_s, dtype=float), 1e-9)
    fade = -np.expm1(-dt / settings.adaptive_q_time_constant_s)
    corr = (u * u_prev).sum(axis=1) / MEASUREMENT_DIM
    q = q_psd * np.exp(settings.adaptive_q_whiteness_gain * fade * np.clip(corr, -3.0, 3.0))
    return np.clip(q, settings.adaptive_q_min_factor * q0_psd, settings.adaptive_q_max_factor * q0_psd)


def adapted_accel_psd(q_psd, q0_psd, K, S, y, u_prev, dt_s, settings: TrackerSettings):  # noqa: N803
    """(q after the update (U,), whitened innovations u (U, 2)) by the ``adaptive_q`` method of ``settings``."""
    u = whitened_innovation(y, S)
    if settings.adaptive_q == "whiteness":
        return whiteness_accel_psd(q_psd, q0_psd, u, u_prev, dt_s, settings), u
    return matched_accel_psd(q_psd, q0_psd, K, S, y, dt_s, settings), u


def matched_accel_psd(
    q_psd: np.ndarray,
    q0_psd: np.ndarray | float,
    K: np.ndarray,  # noqa: N803
    S: np.ndarray,  # noqa: N803
    y: np.ndarray,
    dt_s: np.ndarray,
    settings: TrackerSettings,
) -> np.ndarray:
    """Adapted white-acceleration PSDs q (U,) [m^2/s^3] of CV tracks after an update, by covariance matching.

    The method: covariance matching of the process noise (Mohamed & Schwarz 1999; Akhlaghi et al. 2017,
    Q_k = a Q_{k-1} + (1 - a) K d d^T K^T) projected on the CV family Q = q Q(dt, 1) through its velocity block.
    For the constant-velocity model the velocity block of F P F^T is P_vv, so the covariance the filter expects of
    its velocity correction dv = K_v y over the dt since the last update is

        E[dv dv^T] = (K S K^T)_vv = (P^-_vv - P^+_vv), which in steady state is Q_vv = q dt I;

    one update's estimate of q is then the used q plus the excess of the observed correction over the expected one,
    q_hat = q + (|dv|^2 - tr (K S K^T)_vv) / (2 dt) (unbiased also while P is still converging), and q is its
    fading-memory average q_k = a q_{k-1} + (1 - a) q_hat with a = exp(-dt / tau), tau =
    ``adaptive_q_time_constant_s`` (a time, so the memory is the same at any sample period), clipped to
    [min_factor, max_factor] q0. At its fixed point the corrections are as large as the filter predicts them
    (NIS-consistent in the direction the velocity is corrected): a maneuver (corrections larger than expected)
    raises q, a target moving straighter than the model lowers it.

    Args:
        q_psd: (U,) PSD in force (the one used by the prediction before this update) [m^2/s^3].
        q0_psd: nominal PSD (scalar or (U,)) that the bounds multiply [m^2/s^3].
        K: (U, n, 2) Kalman gains of the update (rows 2, 3: the velocity).
        S: (U, 2, 2) innovation covariances of the update (with the R it used).
        y: (U, 2, 1) innovations.
        dt_s: (U,) time since each track's previous update (or birth) [s].
        settings: the tracker settings (time constant and bounds).
    """
    kv = K[:, 2:4, :]
    dv = (kv @ y)[:, :, 0]
    expected = ((kv @ S) * kv).sum(axis=(1, 2))  # tr(K_v S K_v^T)
    observed = (dv * dv).sum(axis=1)
    dt = np.maximum(np.asarray(dt_s, dtype=float), 1e-9)
    fade = -np.expm1(-dt / settings.adaptive_q_time_constant_s)  # 1 - a
    q = q_psd + fade * (observed - expected) / (2.0 * dt)
    return np.clip(q, settings.adaptive_q_min_factor * q0_psd, settings.adaptive_q_max_factor * q0_psd)


def filter_states(filters: list[KalmanTrackFilter]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per filter: position (2,), velocity (2,) and the (4, 4) covariance of [x, y, vx, vy]."""
    x4, p4 = _stacked_states(filters)
    return list(zip(x4[:, :2], x4[:, 2:], p4, strict=True))


def _stacked_states(filters: list[KalmanTrackFilter]) -> tuple[np.ndarray, np.ndarray]:
    """States [x, y, vx, vy] (N, 4) and their covariances (N, 4, 4) of N filters, computed per model in one batch.

    For the unicycle the covariance is first-order, J P J^T (as :func:`estimation.models.to_position_velocity`).
    """
    x4, p4 = np.empty((len(filters), 4)), np.empty((len(filters), 4, 4))
    for idx in _groups(filters):
        group = [filters[i] for i in idx]
        x = np.array([flt.kf.x[:, 0] for flt in group])
        p = np.array([flt.kf.P for flt in group])
        if group[0].model == "unicycle":
            x, p = _unicycle_states_to_cv(x, p)
        x4[idx], p4[idx] = x, p
    return x4, 0.5 * (p4 + p4.swapaxes(-1, -2))


def _unicycle_states_to_cv(x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`estimation.models.unicycle_to_cv` and J P J^T of a batch of unicycle states (N, 5), (N, 5, 5)."""
    theta, v = x[:, 2], x[:, 3]
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    j = np.zeros((len(x), 4, 5))
    j[:, 0, 0] = j[:, 1, 1] = 1.0
    j[:, 2, 2], j[:, 2, 3], j[:, 3, 2], j[:, 3, 3] = -v * sin_t, cos_t, v * cos_t, sin_t
    x4 = np.empty((len(x), 4))
    x4[:, :2], x4[:, 2], x4[:, 3] = x[:, :2], v * cos_t, v * sin_t
    return x4, j @ p @ j.swapaxes(-1, -2)


def predict_filter_paths(
    filters: list[KalmanTrackFilter], horizon_steps: int, dt_s: float, t_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (K,), means (N, K, 2) and position covariances (N, K, 2, 2) of N filters at t_s + k dt_s, k = 1..K.

    Every filter is first predicted from its own time to t_s + dt_s (no step when it is already there or later),
    then by dt_s per point, adding Q at every step. The filters are processed in one batch per motion model.
    """
    if horizon_steps < 1:
        raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
    times = t_s + dt_s * np.arange(1, horizon_steps + 1)
    means = np.empty((len(filters), horizon_steps, 2))
    covs = np.empty((len(filters), horizon_steps, 2, 2))
    for idx in _groups(filters):
        group = [filters[i] for i in idx]
        x = np.array([flt.kf.x[:, 0] for flt in group])
        p = np.array([flt.kf.P for flt in group])
        first = np.maximum(float(times[0]) - np.array([flt.t_s for flt in group]), 0.0)  # may sit before t_s
        if group[0].model == "cv":
            q = np.array([flt.q_psd for flt in group]) if _adapted_predictions(group[0].settings) else None
            means[idx], covs[idx] = _cv_paths(x, p, first, horizon_steps, dt_s, group[0].settings, q)
        else:
            means[idx], covs[idx] = _unicycle_paths(x, p, first, horizon_steps, dt_s, group[0].settings)
    covs = 0.5 * (covs + covs.swapaxes(-1, -2))
    return times, means, covs


def _adapted_predictions(settings: TrackerSettings) -> bool:
    """Whether predicted paths use each track's own q (adaptive Q with ``adaptive_q_predictions="adapted"``)."""
    return settings.adaptive_q != "off" and settings.adaptive_q_predictions == "adapted"


def _cv_paths(x, p, first, horizon_steps, dt_s, settings, accel_psd=None):
    """Constant-velocity paths of a batch, in closed form over the horizon.

    With T the time from the filter to a point, k one-step predictions compose exactly (white acceleration):
    x(T) = F(T) x, P(T) = F(T) P F(T)^T + Q(T), whose position block is
    Pxx + T (Pxv + Pvx) + T^2 Pvv + q T^3/3 I. ``accel_psd``: one q per row (N,) (adapted), else the settings' q.
    """
    q = settings.accel_psd_m2ps3 if accel_psd is None else np.asarray(accel_psd, dtype=float)[:, None]
    tau = first[:, None] + dt_s * np.arange(horizon_steps)[None, :]  # (N, K)
    means = x[:, None, :2] + tau[..., None] * x[:, None, 2:]
    cross = p[:, :2, 2:] + p[:, 2:, :2]
    covs = (
        p[:, None, :2, :2]
        + tau[..., None, None] * cross[:, None]
        + (tau**2)[..., None, None] * p[:, None, 2:, 2:]
        + (q * tau**3 / 3.0)[..., None, None] * _EYE2
    )
    return means, covs


def _unicycle_paths(x, p, first, horizon_steps, dt_s, settings):
    """Unicycle paths of a batch: EKF propagation step by step (F and Q at each step's prior state)."""
    means = np.empty((len(x), horizon_steps, 2))
    covs = np.empty((len(x), horizon_steps, 2, 2))
    qa, qy = settings.accel_psd_m2ps3, settings.yaw_accel_psd_rad2ps3
    for k in range(horizon_steps):
        x, f, q = models.unicycle_predict_batch(x, first if k == 0 else dt_s, qa, qy)
        p = f @ p @ f.swapaxes(-1, -2) + q
        means[:, k], covs[:, k] = x[:, :2], p[:, :2, :2]
    return means, covs


#: H and I of the Kalman update per motion model (read-only)
_H_I = {m: (models.measurement_matrix(m), np.eye(models.STATE_DIM[m])) for m in models.STATE_DIM}
for _h, _i in _H_I.values():
    _h.setflags(write=False)
    _i.setflags(write=False)


# --------------------------------------------------------------------------------------------------------------
# Stacked IMM: filterpy's IMMEstimator equations for N targets of m modes at once (estimation.imm holds the models)
# --------------------------------------------------------------------------------------------------------------


def imm_mixing_probabilities(mu: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
    """Predicted mode probabilities cbar (N, m) and mixing weights omega (N, m, m) of mu (N, m), M (N, m, m).

    filterpy's ``IMMEstimator._compute_mixing_probabilities``: cbar_j = sum_i mu_i M_ij,
    omega_ij = M_ij mu_i / cbar_j (the weight of mode i in the initial condition of mode j).
    """
    cbar = (mu[:, None, :] @ M)[:, 0]  # matmul: about 40 % cheaper than einsum on these small stacks
    return cbar, M * mu[:, :, None] / cbar[:, None, :]


def imm_mix(omega: np.ndarray, xm: np.ndarray, Pm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
    """Mixed initial conditions (N, m, n), (N, m, n, n) of per-mode states xm (N, m, n) and covariances Pm.

    filterpy's ``IMMEstimator.predict`` before the mode predictions: x0_j = sum_i omega_ij x_i,
    P0_j = sum_i omega_ij ((x_i - x0_j)(x_i - x0_j)^T + P_i).
    """
    n, m, k = xm.shape
    w = omega.swapaxes(1, 2)  # (N, j, i)
    x0 = w @ xm
    d = xm[:, None, :, :] - x0[:, :, None, :]  # (N, j, i, n): x_i - x0_j
    spread = (d * w[..., None]).swapaxes(-1, -2) @ d  # sum_i omega_ij d d^T, (N, j, n, n)
    return x0, (w @ Pm.reshape(n, m, k * k)).reshape(n, m, k, k) + spread


def imm_combine(mu: np.ndarray, xm: np.ndarray, Pm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
    """Combined estimate x (N, n) and P (N, n, n) of the modes: x = sum_j mu_j x_j, P = sum_j mu_j (P_j + d d^T).

    filterpy's ``IMMEstimator._compute_state_estimate`` with d = x_j - x.
    """
    n, m, k = xm.shape
    x = (mu[:, None, :] @ xm)[:, 0]
    d = xm - x[:, None, :]
    spread = (d * mu[..., None]).swapaxes(-1, -2) @ d  # sum_j mu_j d d^T
    return x, (mu[:, None, :] @ Pm.reshape(n, m, k * k)).reshape(n, k, k) + spread


def gaussian_likelihood_2d(y: np.ndarray, S: np.ndarray) -> np.ndarray:  # noqa: N803
    """N(y; 0, S) of 2-D innovations y (..., 2) with covariances S (..., 2, 2), floored at the smallest float.

    The closed form of ``estimation.imm.ModeFilter.likelihood`` (the floor keeps the mode probabilities defined).
    """
    det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
    y0, y1 = y[..., 0], y[..., 1]
    d2 = (S[..., 1, 1] * y0 * y0 - (S[..., 0, 1] + S[..., 1, 0]) * y0 * y1 + S[..., 0, 0] * y1 * y1) / det
    return np.maximum(np.exp(-0.5 * d2) / (2.0 * math.pi * np.sqrt(det)), sys.float_info.min)
