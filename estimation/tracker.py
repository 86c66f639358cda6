"""Multi-obstacle EKF tracker: track lifecycle over stacked Kalman filters, with pluggable R estimators.

One tick of :class:`EkfTracker` reads top to bottom:

1. predict every track to the tick time with its motion model (``"cv"`` or ``"unicycle"``, see
   :mod:`estimation.models`, or the IMM of :mod:`estimation.imm`), one stacked batch per model;
2. gate each track-detection pair and assign them (:mod:`estimation.association`: chi-square gate on the
   Mahalanobis distance, global nearest neighbour on d^2 + ln det S), confirmed tracks first, then tentative
   ones on the leftover detections;
3. ask the R estimator of all updating tracks at once (one :class:`~estimation.r_base.BatchNoiseEstimator`
   call, the same numbers as one estimator instance per track) and update them in one Joseph-form batch
   (:mod:`estimation.kalman`);
4. leftover detections start tentative tracks; a tentative track is confirmed after ``confirm_hits`` hits in its
   first ``confirm_window`` ticks (else dropped); tracks coast (covariance grows by Q) when missed and are
   deleted ``delete_after_s`` after their last update.

Non-finite detections are dropped before anything else, so NaN/inf never reaches a filter. Only confirmed tracks
are returned. A unicycle track starts life as a constant-velocity filter: its heading and speed are unobservable
from a single position, so after ``unicycle_init_updates`` updates the CV state is converted
(``models.cv_to_unicycle``).

With ``motion_model="imm"`` every track is the interacting multiple model of :mod:`estimation.imm` (constant
velocity, coordinated turn, near-stationary on [x, y, vx, vy, omega]), stacked like the others: per-mode states
(C, 3, 5), covariances (C, 3, 5, 5) and mode probabilities (C, 3), one mixing, predict and update per tick
(filterpy's ``IMMEstimator`` equations, :mod:`estimation.kalman`); the slot's x and P hold the combined estimate,
which gating, association, hand-over, the R estimators and the outputs see. Its paths are the IMM mixture
prediction (``estimation.imm.predict_path``); with ``imm_prediction_covariance="cv"`` the mixture's means with the
covariance of a constant-velocity propagation of the combined posterior (the CV tracker's ``_cv_paths``).

The module is one idea of four: the Kalman maths are in :mod:`estimation.kalman`, association in
:mod:`estimation.association`, offline filtering of recorded trajectories (:func:`filter_trajectory`,
:func:`~estimation.trajectory_filter.filter_trajectories`) in :mod:`estimation.trajectory_filter`; their names
are re-exported here, where other code imports them from.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from estimation import imm_models, models  # imm_models, not imm: an episode never imports filterpy
from estimation.association import (  # noqa: F401 - re-exported
    OUT_OF_GATE_COST,
    _finite_detections,
    _stacked_gate_costs,
    associate,
    gate_threshold,
)
from estimation.interfaces import (
    EstimatorInput,
    ObstacleEstimator,
    PredictedPath,
    TrackEstimate,
    constant_velocity_prediction,
)
from estimation.kalman import (  # noqa: F401 - re-exported
    _H_I,
    KalmanTrackFilter,
    TrackerSettings,
    _adapted_predictions,
    _cv_f_q_batch,
    _cv_paths,
    _groups,
    _inv_2x2,
    _joseph_update,
    _safe_r,
    _stacked_states,
    _unicycle_paths,
    _unicycle_states_to_cv,
    adapted_accel_psd,
    filter_states,
    gaussian_likelihood_2d,
    imm_combine,
    imm_mix,
    imm_mixing_probabilities,
    kalman_update,
    predict_filter_paths,
    predict_filters,
    safe_r_batch,
    update_filters,
)
from estimation.q_bank import (
    bank_colour_groups,
    bank_log_prior,
    bank_members,
    bank_mixture,
    bank_predict,
    bank_prior_q,
    bank_r_diagonal,
    bank_to_unicycle,
    bank_unicycle_predict,
    bank_update,
    faded_log_weights,
    nominal_member,
)
from estimation.r_base import BatchNoiseEstimator, BatchRContext, MeasurementNoiseEstimator, batch_estimator
from estimation.r_estimators import DEFAULT_FLOOR_M2, R_ESTIMATORS, make_r_estimator
from estimation.trajectory_filter import (  # noqa: F401 - re-exported
    BatchFilterResult,
    FilterResult,
    filter_trajectories,
    filter_trajectory,
)

# --------------------------------------------------------------------------------------------------------------
# Multi-obstacle tracker
# --------------------------------------------------------------------------------------------------------------

N_IMM_MODES = 3  # modes of the IMM (estimation.imm.MODES: cv, ct, stationary)
IMM_BIRTH_DT_S = 0.1  # step of the mode transition matrix a new IMM track starts with [s] (as ImmTrackFilter)


@functools.lru_cache(maxsize=32)
def _imm_step_constants(dt_s: float, settings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read-only F (3, 5, 5), Q (3, 5, 5) and M (3, 3) of the IMM's modes over ``dt_s`` (cached: ticks share dt).

    F of the coordinated turn is a placeholder (its Jacobian at the zero state): it depends on each track's mean.
    """
    zero = np.zeros(imm_models.STATE_DIM)
    f = np.array([imm_models.mode_motion(mode, zero, dt_s)[1] for mode in imm_models.MODES])
    q = np.array([imm_models.process_noise(mode, dt_s, settings) for mode in imm_models.MODES])
    m = imm_models.transition_matrix(dt_s, settings)
    for arr in (f, q, m):
        arr.setflags(write=False)
    return f, q, m


@dataclass(frozen=True)
class ObstacleTrack:
    """A snapshot of one track of :class:`EkfTracker` (the tracker itself holds every track in stacked arrays).

    Attributes:
        track_id: stable id once confirmed, ``None`` while tentative.
        model: the filter's current motion model (a unicycle track starts as ``"cv"``; ``"imm"`` for an IMM).
        x: (n,) state in that model (an IMM's combined estimate of [x, y, vx, vy, omega]).
        P: (n, n) its covariance.
        last_r: R used at the last update (also the R of the gate) [m^2].
        last_update_s: time of the last update (or birth) [s].
        born_s: time of birth [s].
        hits: per tick since birth (up to ``confirm_window``), whether a detection was assigned.
    """

    track_id: int | None
    model: str
    x: np.ndarray
    P: np.ndarray  # noqa: N815 - filterpy's name
    last_r: np.ndarray
    last_update_s: float
    born_s: float
    hits: tuple[bool, ...]

    @property
    def confirmed(self) -> bool:
        """Whether the track has been confirmed (has an id)."""
        return self.track_id is not None


class EkfTracker(ObstacleEstimator):
    """Multi-obstacle EKF tracker: gating, GNN association, per-track R estimates, M-of-N birth, timed deletion.

    Every track is a row ("slot") of stacked arrays: state x (C, 5, 1) and covariance P (C, 5, 5) (a CV track uses
    the leading 4 x 4 block; an IMM track holds its combined estimate there and its modes in ``_xm``, ``_Pm``,
    ``_mu``), filter time, last R, bookkeeping; ``_order`` lists the live slots in track order (the
    order of birth, which association ties and outputs follow). The R estimates of all tracks come from one
    :class:`~estimation.r_base.BatchNoiseEstimator` (row = slot) per tick. Slots of deleted tracks are reused.

    Args:
        settings: tracker settings (motion model, process noise, gate, birth and deletion).
        r_factory: zero-argument factory of the R estimator of one track; default the fixed (nominal) R. Its
            batched twin (``estimator.batched()``) serves all tracks; without one, one instance per track.
    """

    name = "ekf"

    def __init__(
        self,
        settings: TrackerSettings | None = None,
        r_factory: Callable[[], MeasurementNoiseEstimator] | None = None,
    ):
        self.settings = settings or TrackerSettings()
        self._is_imm = self.settings.motion_model == "imm"  # every track is an IMM
        if self._is_imm:
            self.imm_settings = self.settings.imm_settings or imm_models.ImmSettings()
            self.imm_prediction_settings = self.settings.imm_prediction_settings or self.imm_settings
            self._imm_ct = imm_models.MODES.index("ct")
        self.r_factory = r_factory or (lambda: make_r_estimator("fixed"))
        self.gate_d2 = gate_threshold(self.settings.gate_probability)  # chi2.ppf(p, 2)
        self.handover_d2 = gate_threshold(self.settings.handover_probability)
        self.r_batch = batch_estimator(self.r_factory(), self.r_factory)
        self._wants_feedback = type(self.r_batch).feedback is not BatchNoiseEstimator.feedback
        self.reset()

    # ----- slots --------------------------------------------------------------------------------------------
    def reset(self, capacity: int = 8) -> None:
        """Forget every track and restart the id counter (``capacity``: slots allocated up front)."""
        n, w = int(capacity), self.settings.confirm_window
        self.x = np.zeros((n, 5, 1))  # filterpy's names: x, P per slot; R of the last update in last_r
        self.P = np.zeros((n, 5, 5))
        self._unicycle = np.zeros(n, dtype=bool)
        self._t = np.zeros(n)
        self._n_updates = np.zeros(n, dtype=np.int64)
        self._q_psd = np.zeros(n)  # acceleration PSD in force per slot (adapted with adaptive_q) [m^2/s^3]
        self._u_prev = np.zeros((n, 2))  # whitened innovation of the slot's last update (adaptive_q "whiteness")
        self.last_r = np.zeros((n, 2, 2))
        self._last_update = np.zeros(n)
        self._born = np.zeros(n)
        self._hits = np.zeros((n, w), dtype=bool)
        self._n_hits = np.zeros(n, dtype=np.int64)  # ticks since birth (entries of the hits list)
        self._track_id = np.full(n, -1, dtype=np.int64)  # -1: tentative
        self._used = np.zeros(n, dtype=bool)
        m = N_IMM_MODES  # IMM per slot: per-mode x and P, mode probabilities mu, cbar, and the last step's M
        self._xm, self._Pm = np.zeros((n, m, 5)), np.zeros((n, m, 5, 5))
        self._mu, self._cbar, self._M = np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, m, m))
        # adaptive_q "bank" per slot: members (K of them, 0 otherwise) and their faded log-likelihoods
        s = self.settings
        self._bank = s.adaptive_q == "bank"
        factors, self._bank_phi = bank_members(s)
        self._bank_q = s.accel_psd_m2ps3 * factors if self._bank else np.zeros(0)
        self._bank_yaw_q = s.yaw_accel_psd_rad2ps3 * factors if self._bank else np.zeros(0)
        k = len(self._bank_q)
        # the white-noise member at q0 (TrackerSettings checks there is one), whose covariance "nominal-member"
        # predicts with
        self._nominal_member = nominal_member(factors, self._bank_phi) if k else -1
        # members that assume correlated noise: as estimation.trajectory_filter's lockstep (vhat, F P H^T, H P H^T
        # of the last posterior; fresh: updated at its last tick, ready: at the tick being updated)
        self._coloured = self._bank and bool(np.any(self._bank_phi != 0.0))
        kc = k if self._coloured else 0
        self._log_prior = bank_log_prior(s) if self._bank else None
        self._colour_groups = bank_colour_groups(s, self._bank_phi) if self._bank else None
        self._birth_q = bank_prior_q(self._bank_q, self._log_prior) if self._bank else 0.0
        self._vhat, self._fph, self._hph = np.zeros((n, kc, 2)), np.zeros((n, kc, 5, 2)), np.zeros((n, kc, 2, 2))
        self._fresh, self._ready = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        self._xb, self._Pb, self._log_w = np.zeros((n, k, 4)), np.zeros((n, k, 4, 4)), np.zeros((n, k))
        # the CV members have no term between the x and y axes (born diagonal, F and Q per axis) while every R has
        # been diagonal: then q_bank filters them axis by axis without checking; the first R with a correlation
        # between the axes ends it for good (until reset)
        self._separable = True
        # a unicycle track's members after its CV start (q_bank_unicycle; otherwise it leaves the bank there)
        self._bank_uni = self._bank and s.q_bank_unicycle and s.motion_model == "unicycle"
        ku = k if self._bank_uni else 0
        self._xu, self._Pu = np.zeros((n, ku, 5)), np.zeros((n, ku, 5, 5))
        self._order: list[int] = []
        self._next_id = 0
        self.r_batch.reset(n)
        # each member's R factor: the marginal variance its phi implies over the R estimator's (colour_ratios)
        self._r_scale = 1.0 / np.asarray(self.r_batch.colour_ratios(self._bank_phi)) if self._coloured else None

    def _new_slot(self) -> int:
        """A free slot (growing every array when none is left), its R estimator row restarted."""
        free = np.flatnonzero(~self._used)
        if free.size == 0:
            old = len(self._used)
            grow = max(old, 1)
            for name in ("x", "P", "_unicycle", "_t", "_n_updates", "_q_psd", "_u_prev", "last_r", "_last_update",
                         "_born", "_hits", "_n_hits", "_track_id", "_used", "_xm", "_Pm", "_mu", "_cbar",
                         "_M", "_xb", "_Pb", "_log_w", "_xu", "_Pu", "_vhat", "_fph", "_hph", "_fresh",
                         "_ready"):  # fmt: skip
                arr = getattr(self, name)
                pad = np.full((grow, *arr.shape[1:]), -1 if name == "_track_id" else 0, dtype=arr.dtype)
                setattr(self, name, np.concatenate([arr, pad]))
            self.r_batch.resize(old + grow)
            free = np.array([old])
        slot = int(free[0])
        self._used[slot] = True
        self.r_batch.restart(np.array([slot]))
        return slot

    @property
    def tracks(self) -> list[ObstacleTrack]:
        """Snapshots of every live track (tentative ones too), in track order."""
        out = []
        for slot in self._order:
            n = 5 if self._unicycle[slot] or self._is_imm else 4
            model = "imm" if self._is_imm else "unicycle" if self._unicycle[slot] else "cv"
            tid = int(self._track_id[slot])
            out.append(ObstacleTrack(
                None if tid < 0 else tid, model, self.x[slot, :n, 0].copy(),
                self.P[slot, :n, :n].copy(), self.last_r[slot].copy(), float(self._last_update[slot]),
                float(self._born[slot]), tuple(self._hits[slot, : self._n_hits[slot]].tolist()),
            ))  # fmt: skip
        return out

    # ----- one tick -----------------------------------------------------------------------------------------
    def step(self, tick: EstimatorInput) -> list[TrackEstimate]:
        """Predict to ``tick.t_s``, associate and update with its detections; return the confirmed tracks."""
        t = float(tick.t_s)
        detections = _finite_detections(tick.detections_m)
        order = np.array(self._order, dtype=np.int64)
        self._predict(order, t)
        z_pred, hph = self.x[order, :2, 0], self.P[order, :2, :2]
        s_gate = hph + self.last_r[order]
        is_confirmed = self._track_id[order] >= 0
        confirmed, tentative = np.flatnonzero(is_confirmed), np.flatnonzero(~is_confirmed)
        pairs, free = associate(z_pred[confirmed], s_gate[confirmed], detections, self.gate_d2)
        assigned = {int(confirmed[i]): j for i, j in pairs}  # track index -> detection index
        pairs_t, free_t = associate(z_pred[tentative], s_gate[tentative], detections[free], self.gate_d2)
        assigned.update({int(tentative[i]): free[j] for i, j in pairs_t})
        self._update(order, sorted(assigned.items()), detections, z_pred, hph, tick)
        if tentative.size:
            slots = order[tentative]
            hit = np.array([int(i) in assigned for i in tentative.tolist()])
            count = self._n_hits[slots]
            room = count < self.settings.confirm_window
            self._hits[slots[room], count[room]] = hit[room]
            self._n_hits[slots] += 1
        self._confirm_and_delete(t)
        for j in free_t:
            self._birth(detections[free[j]], tick)
        if free_t:  # without births the second pass would change nothing
            self._confirm_and_delete(t)
        return self.estimates(tick)

    def _predict(self, order: np.ndarray, t: float) -> None:
        """Predict the live slots not yet at ``t``: x = f(x, dt), P = F P F^T + Q, one batch per motion model.

        Constant velocity: filterpy's linear predict with F and Q cached per dt (one F for all when every track
        shares dt, the usual case). Unicycle: the EKF prediction, the mean through f and P through its Jacobian F.
        """
        slots = order[t - self._t[order] > 0.0]
        if slots.size == 0:
            return
        if self._is_imm:
            self._predict_imm(slots, t)
            self._t[slots] = t
            return
        s = self.settings
        uni = self._unicycle[slots]
        any_uni = bool(uni.any())
        cv = slots[~uni] if any_uni else slots
        if self._coloured:  # the tracks updated at their last tick difference at this one
            self._ready[slots] = self._fresh[slots]
            self._fresh[slots] = False
        if cv.size and self._bank:  # every member by its own q
            q = np.broadcast_to(self._bank_q, (len(cv), len(self._bank_q)))
            out = bank_predict(self._xb[cv], self._Pb[cv], t - self._t[cv], q, self._coloured, self._separable)
            if self._coloured:  # F P H^T, H P H^T of the posteriors just predicted, for the differenced update
                self._fph[cv, :, :4], self._hph[cv] = out[2:]
            self._xb[cv], self._Pb[cv] = out[:2]
        # The track itself: a bank track's x, P are its members' mixture, and the mixture of the predicted members
        # is the mixture predicted with its own q (sum_j w_j q_j, in _q_psd): F is linear and shared, Q linear in q
        # and the weights do not change (bank_mixture's moments, predicted; equal to rounding)
        if cv.size:
            psd = self._q_psd[cv] if s.adaptive_q != "off" else s.accel_psd_m2ps3  # each track's own q, adapted
            dts = (t - self._t[cv]).tolist()
            F, Q = _cv_f_q_batch(dts, psd)  # noqa: N806 - filterpy's names
            self.x[cv, :4] = F @ self.x[cv, :4]
            self.P[cv, :4, :4] = F @ self.P[cv, :4, :4] @ F.swapaxes(-1, -2) + Q
        if any_uni and self._bank_uni:
            un = slots[uni]
            shape = (len(un), len(self._bank_q))
            q = np.broadcast_to(self._bank_q, shape)
            out = bank_unicycle_predict(
                self._xu[un],
                self._Pu[un],
                t - self._t[un],
                q,
                np.broadcast_to(self._bank_yaw_q, shape),
                memory=self._coloured,
            )
            xu, pu = out[:2]
            if self._coloured:
                self._fph[un], self._hph[un] = out[2:]
            self._xu[un], self._Pu[un] = xu, pu
            self.x[un, :, 0], self.P[un], _, _ = bank_mixture(xu, pu, self._log_w[un], q)
        elif any_uni:
            un = slots[uni]
            dts = (t - self._t[un]).tolist()
            x, F, Q = models.unicycle_predict_batch(self.x[un, :, 0], dts, s.accel_psd_m2ps3, s.yaw_accel_psd_rad2ps3)
            self.x[un] = x[:, :, None]
            self.P[un] = F @ self.P[un] @ F.swapaxes(-1, -2) + Q
        self._t[slots] = t

    def _predict_imm(self, slots: np.ndarray, t: float) -> None:
        """IMM prediction of ``slots`` to ``t``: mix the modes, predict each with its model, combine (filterpy's).

        As ``estimation.imm.ImmTrackFilter.predict``: M of this step's dt, cbar and omega from the posterior mode
        probabilities, the mixed initial conditions, x = f(x), P = F P F^T + Q per mode (the coordinated turn an
        EKF, F its Jacobian at the mixed mean), and the combined prior weighted by the (unchanged) mu.
        """
        ct = self._imm_ct
        dts = (t - self._t[slots]).tolist()
        if len(set(dts)) == 1:  # the usual case: every track was last predicted at the previous tick
            consts = _imm_step_constants(dts[0], self.imm_settings)
            F, Q, M = (np.broadcast_to(c, (len(dts), *c.shape)) for c in consts)  # noqa: N806 - filterpy's names
            F = F.copy()  # noqa: N806 - the turn's block is filled per track below
        else:
            consts = [_imm_step_constants(dt, self.imm_settings) for dt in dts]  # (F, Q, M) per slot, cached per dt
            F, Q, M = (np.array([c[i] for c in consts]) for i in range(3))  # noqa: N806
        cbar, omega = imm_mixing_probabilities(self._mu[slots], M)
        x0, P0 = imm_mix(omega, self._xm[slots], self._Pm[slots])  # noqa: N806
        x = (F @ x0[..., None])[..., 0]
        for n, dt in enumerate(dts):  # the coordinated turn is nonlinear: its own motion and Jacobian per track
            x[n, ct], F[n, ct] = imm_models.ct_motion_and_jacobian(x0[n, ct], dt)
        P = F @ P0 @ F.swapaxes(-1, -2) + Q  # noqa: N806
        self._xm[slots], self._Pm[slots], self._cbar[slots], self._M[slots] = x, P, cbar, M
        xc, pc = imm_combine(self._mu[slots], x, P)
        self.x[slots, :, 0], self.P[slots] = xc, pc

    def _update_imm(self, slots: np.ndarray, z: np.ndarray, r: np.ndarray) -> np.ndarray:
        """IMM update of ``slots`` with z (U, 2) and R (U, 2, 2): every mode (Joseph form), then mu; returns ok (U,).

        As filterpy's ``IMMEstimator.update``: each mode's Kalman update with the same z and R, mu = cbar L / sum,
        cbar and omega again from the new mu (with the last step's M), and the combined posterior. A slot with any
        non-finite result keeps its prior.
        """
        u, m = len(slots), N_IMM_MODES
        H, I = _H_I["unicycle"]  # noqa: N806, E741 - filterpy's names (H picks x, y of a 5-state)
        x, P = self._xm[slots].reshape(u * m, 5, 1), self._Pm[slots].reshape(u * m, 5, 5)  # noqa: N806
        zz, rr = np.repeat(z, m, axis=0).reshape(-1, 2, 1), np.repeat(r, m, axis=0)
        y, S, _, _, x_post, P_post = _joseph_update(x, P, zz, rr, H, I)  # noqa: N806
        mu = self._cbar[slots] * gaussian_likelihood_2d(y[..., 0], S).reshape(u, m)
        mu /= mu.sum(axis=1, keepdims=True)
        x_post, P_post = x_post.reshape(u, m, 5), P_post.reshape(u, m, 5, 5)  # noqa: N806
        ok = np.isfinite(x_post).all(axis=(1, 2)) & np.isfinite(P_post).all(axis=(1, 2, 3)) & np.isfinite(mu).all(1)
        good = slots[ok]
        self._xm[good], self._Pm[good], self._mu[good] = x_post[ok], P_post[ok], mu[ok]
        self._cbar[good] = imm_mixing_probabilities(mu[ok], self._M[good])[0]
        xc, pc = imm_combine(mu[ok], x_post[ok], P_post[ok])
        self.x[good, :, 0], self.P[good] = xc, pc
        return ok

    def _update(self, order, updates, detections, z_pred, hph, tick: EstimatorInput) -> None:
        """Update each (track index, detection index) with R from one call of the batch estimator for all.

        Then one Joseph-form update per motion model, then the estimators' feedback (residual, H P^+ H^T).

        ``z_pred`` (N, 2) and ``hph`` (N, 2, 2) are the priors of all N tracks, H x and H P H^T.
        """
        if not updates:
            return
        rows = np.array([i for i, _ in updates], dtype=np.int64)
        z = detections[[j for _, j in updates]]
        slots = order[rows]
        ctx = self._context(z, z_pred[rows], hph[rows], tick)
        r = safe_r_batch(self.r_batch.estimate(slots, ctx), self.last_r[slots])
        uni = self._unicycle[slots]
        if self._is_imm:
            ok = self._update_imm(slots, z, r)
        elif not uni.any() or uni.all():  # one motion model (always so for a CV tracker): one batch
            ok = self._joseph(slots, z, r, "unicycle" if uni[0] else "cv")
        else:
            ok = np.zeros(len(slots), dtype=bool)
            for model, part in (("cv", np.flatnonzero(~uni)), ("unicycle", np.flatnonzero(uni))):
                ok[part] = self._joseph(slots[part], z[part], r[part], model)
        every = bool(ok.all())
        good = slots if every else slots[ok]
        self.last_r[good] = r if every else r[ok]
        self._last_update[good] = float(tick.t_s)
        self._n_updates[good] += 1
        if self.settings.motion_model == "unicycle":
            self._start_unicycles(good)
        if good.size and self._wants_feedback:
            sub = ctx if every else ctx.take(ok)
            self.r_batch.feedback(good, sub, sub.z - self.x[good, :2, 0], self.P[good, :2, :2])  # z - H x_post

    def _context(self, z: np.ndarray, z_pred: np.ndarray, hph: np.ndarray, tick: EstimatorInput) -> BatchRContext:
        """The R contexts of updates with measurements ``z`` (U, 2) of tracks at priors z_pred (U, 2), hph (U, 2, 2)."""
        n = len(z)
        robot = np.asarray(tick.robot_xy_m, dtype=float).ravel()
        ranges = None
        if robot.size >= 2 and np.all(np.isfinite(robot[:2])):
            ranges = np.hypot(z[:, 0] - robot[0], z[:, 1] - robot[1])
        true_sigma = None if tick.true_sigma_m is None else np.full(n, float(tick.true_sigma_m))
        return BatchRContext(np.full(n, float(tick.t_s)), z, z_pred, hph, np.full(n, float(tick.nominal_sigma_m)),
                             true_sigma, ranges)  # fmt: skip

    def _joseph(self, slots: np.ndarray, z: np.ndarray, r: np.ndarray, model: str) -> np.ndarray:
        """Joseph-form update of ``slots`` (one motion model); a non-finite result keeps the prior. Returns ok (U,)."""
        if self._bank and (model == "cv" or self._bank_uni):
            return self._bank_update(slots, z, r, model)
        n = models.STATE_DIM[model]
        H, I = _H_I[model]  # noqa: N806, E741 - filterpy's names
        x, P = self.x[slots, :n], self.P[slots, :n, :n]  # noqa: N806
        s = self.settings
        y, S, _, K, x_post, P_post, _ = kalman_update(x, P, z.reshape(-1, 2, 1), r, H, I, s)  # noqa: N806
        P_post = 0.5 * (P_post + P_post.swapaxes(-1, -2))  # noqa: N806
        if s.adaptive_q != "off" and model == "cv":  # dt since the last update; rows that fail are not written
            q, u = adapted_accel_psd(self._q_psd[slots], s.accel_psd_m2ps3, K, S, y, self._u_prev[slots],
                                     self._t[slots] - self._last_update[slots], s)  # fmt: skip
            ok_q = np.isfinite(x_post).all(axis=(1, 2)) & np.isfinite(P_post).all(axis=(1, 2)) & np.isfinite(q)
            self._q_psd[slots[ok_q]], self._u_prev[slots[ok_q]] = q[ok_q], u[ok_q]
        if model == "unicycle":
            x_post[:, 2, 0] = models.wrap_angle(x_post[:, 2, 0])
        if np.isfinite(x_post).all() and np.isfinite(P_post).all():  # the usual case: every update accepted
            self.x[slots, :n], self.P[slots, :n, :n] = x_post, P_post
            return np.ones(len(slots), dtype=bool)
        ok = np.isfinite(x_post).all(axis=(1, 2)) & np.isfinite(P_post).all(axis=(1, 2))
        self.x[slots[ok], :n], self.P[slots[ok], :n, :n] = x_post[ok], P_post[ok]
        return ok

    def _bank_update(self, slots: np.ndarray, z: np.ndarray, r: np.ndarray, model: str) -> np.ndarray:
        """The ``"bank"`` update of ``slots`` of one model (:mod:`estimation.q_bank`): every member, the mixture."""
        H, I = _H_I[model]  # noqa: N806, E741 - filterpy's names
        xs, ps = (self._xb, self._Pb) if model == "cv" else (self._xu, self._Pu)
        n = models.STATE_DIM[model]
        colour = None
        if self._coloured:
            phi = np.where(self._ready[slots, None], self._bank_phi[None, :], 0.0)
            colour = (phi, self._vhat[slots], self._fph[slots, :, :n], self._hph[slots], self._r_scale)
        separable = None
        if model == "cv":
            self._separable = separable = self._separable and bank_r_diagonal(r)
        xb, pb, loglik, ok = bank_update(xs[slots], ps[slots], z, r, H, I, self.settings, colour, separable)
        good = slots
        if not ok.all():  # the rare track with a non-finite member keeps its prior
            good, xb, pb, loglik, z = slots[ok], xb[ok], pb[ok], loglik[ok], z[ok]
        if self._coloured:  # each member's posterior residual, the noise estimate the next update differences with
            self._vhat[good] = z[:, None, :] - xb[:, :, :2]
            self._fresh[good], self._ready[good] = True, False
        held = self.settings.q_bank_evidence_after  # updates whose evidence is held back (_n_updates: before this)
        evidence = self._n_updates[good] >= held if held else None
        log_w = faded_log_weights(self._log_w[good], loglik, self._t[good] - self._last_update[good],
                                  self.settings.q_bank_memory_s, self._log_prior, evidence,
                                  self._colour_groups)  # fmt: skip
        xs[good], ps[good], self._log_w[good] = xb, pb, log_w
        q = np.broadcast_to(self._bank_q, (len(good), len(self._bank_q)))
        self.x[good, :n, 0], self.P[good, :n, :n], self._q_psd[good], _ = bank_mixture(xb, pb, log_w, q)
        return ok

    def _start_unicycles(self, slots: np.ndarray) -> None:
        """Convert the CV filters of a unicycle tracker to unicycle ones after ``unicycle_init_updates`` updates."""
        s = self.settings
        due = ~self._unicycle[slots] & (self._n_updates[slots] >= s.unicycle_init_updates)
        for slot in slots[due].tolist():
            if self._bank_uni:  # every member converted on its own; the track is their mixture
                self._xu[slot], self._Pu[slot], x5, p5 = bank_to_unicycle(
                    self._xb[slot], self._Pb[slot], self._log_w[slot], self._bank_q, s.init_yaw_rate_sigma_radps
                )
            else:
                x5, p5 = models.cv_to_unicycle(self.x[slot, :4, 0], self.P[slot, :4, :4], s.init_yaw_rate_sigma_radps)
            self.x[slot, :, 0], self.P[slot] = x5, p5
            self._unicycle[slot] = True

    def _birth(self, z: np.ndarray, tick: EstimatorInput) -> None:
        """Start a tentative track at detection ``z`` (position variance = nominal sigma^2)."""
        var = max(float(tick.nominal_sigma_m) ** 2, DEFAULT_FLOOR_M2)
        v_var = self.settings.init_speed_sigma_mps**2
        slot = self._new_slot()
        t = float(tick.t_s)
        self.x[slot] = 0.0
        self.x[slot, :2, 0] = z
        self.P[slot] = 0.0
        self.P[slot, :4, :4] = np.diag([var, var, v_var, v_var])
        self._unicycle[slot], self._t[slot], self._n_updates[slot] = False, t, 0
        self._q_psd[slot], self._u_prev[slot] = self.settings.accel_psd_m2ps3, 0.0
        if self._bank:  # every member starts from the birth prior, with equal weights
            self._xb[slot], self._Pb[slot] = self.x[slot, :4, 0], self.P[slot, :4, :4]
            self._log_w[slot] = 0.0 if self._log_prior is None else self._log_prior
            self._q_psd[slot] = self._birth_q  # the mixture's q under the members' prior weights
            if self._coloured:
                self._fresh[slot] = self._ready[slot] = False
        self.last_r[slot] = var * np.eye(2)
        self._last_update[slot] = self._born[slot] = t
        self._hits[slot] = False
        self._hits[slot, 0], self._n_hits[slot] = True, 1
        self._track_id[slot] = -1
        self._order.append(slot)
        if self._is_imm:
            self._birth_imm(slot, var)

    def _birth_imm(self, slot: int, pos_var_m2: float) -> None:
        """Start the IMM of a new track at the slot's position, as ``estimation.imm.ImmTrackFilter`` does."""
        s = self.imm_settings
        self.P[slot] = np.diag([pos_var_m2, pos_var_m2, s.init_speed_sigma_mps**2, s.init_speed_sigma_mps**2,
                                s.init_yaw_rate_sigma_radps**2])  # fmt: skip
        self._xm[slot], self._Pm[slot] = self.x[slot, :, 0], self.P[slot]
        mu = np.asarray(s.initial_mode_probabilities, dtype=float)
        self._mu[slot] = mu / mu.sum()
        self._M[slot] = imm_models.transition_matrix(IMM_BIRTH_DT_S, s)
        self._cbar[slot] = self._mu[slot] @ self._M[slot]

    # ----- lifecycle ----------------------------------------------------------------------------------------
    def _confirm_and_delete(self, t_s: float) -> None:
        """Confirm tentative tracks with enough hits (or hand them to a coasting track), drop failed and stale ones."""
        s = self.settings
        slots = np.array(self._order, dtype=np.int64)
        tentative = self._track_id[slots] < 0
        due = tentative & (self._hits[slots].sum(axis=1) >= s.confirm_hits) if tentative.any() else tentative
        if due.any():
            kept = np.array(self._confirm(due.tolist(), t_s), dtype=np.int64)
        else:  # nothing changes during the pass: one array expression
            alive = t_s - self._last_update[slots] <= s.delete_after_s
            if tentative.any():
                alive &= ~(tentative & (self._n_hits[slots] >= s.confirm_window))  # failed tentative tracks go
            kept = slots[alive]
        kept = kept[~self._superseded(kept, t_s)]
        self._order = kept.tolist()
        self._used[:] = False
        self._used[kept] = True

    def _keep(self, slot: int, t_s: float) -> bool:
        """Whether a track stays: not a tentative one past its window, updated within ``delete_after_s``."""
        failed = self._track_id[slot] < 0 and self._n_hits[slot] >= self.settings.confirm_window
        return bool(not failed and t_s - self._last_update[slot] <= self.settings.delete_after_s)

    def _confirm(self, due: list[bool], t_s: float) -> list[int]:
        """One pass in track order: due tentative tracks get ids or are handed over; returns the slots kept.

        A hand-over moves the heir's id, birth time and hits into the new track's slot, which takes the heir's
        place (in the order still to be visited, or among the tracks already kept); the new track's own place goes.
        """
        order = list(self._order)
        kept: list[int] = []
        for pos, is_due in enumerate(due):
            slot = order[pos]
            if is_due and self._track_id[slot] < 0:
                heir_pos = self._coasting_track_at(order, slot, t_s)
                if heir_pos is not None:
                    heir = order[heir_pos]
                    self._track_id[slot], self._born[slot] = self._track_id[heir], self._born[heir]
                    self._hits[slot], self._n_hits[slot] = self._hits[heir], self._n_hits[heir]
                    order[heir_pos] = slot  # the coasting track lives on with the new track's state (and its id)
                    kept = [slot if k == heir else k for k in kept]
                    continue
                self._track_id[slot] = self._next_id
                self._next_id += 1
            if self._keep(slot, t_s):
                kept.append(slot)
        return kept

    def _gate_d2_matrix(self, slots: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(tracks, points) squared Mahalanobis distances of positions (M, 2) from tracks ``slots``, each in its gate.

        The gate of a track is S = H P H^T + R (its last R); y^T S^-1 y written out with the closed-form inverse.
        """
        si = _inv_2x2(self.P[slots, :2, :2] + self.last_r[slots])  # (T, 2, 2)
        y0 = points[None, :, 0] - self.x[slots, 0, 0][:, None]  # (T, M)
        y1 = points[None, :, 1] - self.x[slots, 1, 0][:, None]
        a0 = y0 * si[:, 0, 0, None] + y1 * si[:, 1, 0, None]  # y^T S^-1, then its product with y
        a1 = y0 * si[:, 0, 1, None] + y1 * si[:, 1, 1, None]
        return a0 * y0 + a1 * y1

    def _superseded(self, slots: np.ndarray, t_s: float) -> np.ndarray:
        """Per kept slot: a confirmed track, missed this tick, with an updated confirmed track inside its gate.

        The gate is the one at ``handover_probability``. The updated track holds the detections the coasting one
        would need: two tracks on one obstacle, of which the coasting one only drifts on a stale velocity until
        ``delete_after_s``; it goes now.
        """
        out = np.zeros(len(slots), dtype=bool)
        if self.handover_d2 <= 0.0 or len(slots) < 2:
            return out
        updated = self._last_update[slots] >= t_s
        if updated.all():  # the usual tick: no track missed, none superseded
            return out
        confirmed = self._track_id[slots] >= 0
        fresh, stale = confirmed & updated, confirmed & ~updated
        if not (fresh.any() and stale.any()):
            return out
        d2 = self._gate_d2_matrix(slots[stale], self.x[slots[fresh], :2, 0])  # (stale, fresh)
        out[stale] = (d2 < self.handover_d2).any(axis=1)
        return out

    def _coasting_track_at(self, order: list[int], new: int, t_s: float) -> int | None:
        """The position in ``order`` of the confirmed track, missed this tick, whose own gate holds track ``new``.

        The gate is the one at ``handover_probability``; the nearest such track wins (gate distance); ``None`` if
        there is none. A confirmed track that coasts on a stale velocity loses its obstacle's detections, which
        start a second track on the same obstacle; when that one is confirmed, the coasting track takes its state
        instead, so the obstacle keeps one track and its id (without this, about 5-10 % of obstacle-ticks in the
        paper's scenarios had a duplicate track for up to ``delete_after_s``).
        """
        slots = np.array(order, dtype=np.int64)
        coasting = np.flatnonzero((self._track_id[slots] >= 0) & (self._last_update[slots] < t_s))
        if coasting.size == 0:
            return None
        d2 = self._gate_d2_matrix(slots[coasting], self.x[new, :2, 0][None])[:, 0]
        inside = d2 < self.handover_d2
        if not inside.any():
            return None
        return int(coasting[np.flatnonzero(inside)[np.argmin(d2[inside])]])  # the nearest; the first on a tie

    # ----- outputs ------------------------------------------------------------------------------------------
    def _states(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States [x, y, vx, vy] (N, 4) and covariances (N, 4, 4) of ``slots`` (unicycle: first-order J P J^T)."""
        x4, p4 = self.x[slots, :4, 0], self.P[slots, :4, :4]
        uni = self._unicycle[slots]
        if uni.any():
            x4[uni], p4[uni] = _unicycle_states_to_cv(self.x[slots[uni], :, 0], self.P[slots[uni]])
        return x4, 0.5 * (p4 + p4.swapaxes(-1, -2))

    def estimates(self, tick: EstimatorInput | None = None) -> list[TrackEstimate]:
        """The confirmed tracks as :class:`TrackEstimate` (truth ids matched by distance when ``tick`` has truth)."""
        slots = np.array(self._order, dtype=np.int64)
        slots = slots[self._track_id[slots] >= 0]
        x4, p4 = self._states(slots)
        truth_ids = self._match_truth(x4[:, :2], tick)
        radius = self.settings.radius_m
        ids = self._track_id[slots].tolist()
        r = self.last_r[slots]
        return [
            TrackEstimate(tid, x4[k, :2], x4[k, 2:], p4[k], r[k], radius, truth_ids[k]) for k, tid in enumerate(ids)
        ]

    def _match_truth(self, positions: np.ndarray, tick: EstimatorInput | None) -> list[int | None]:
        """Per position (N, 2), the id of the nearest true obstacle within ``truth_match_m``, else ``None``."""
        if len(positions) == 0 or tick is None or tick.truth is None or len(tick.truth.ids) == 0:
            return [None] * len(positions)
        truth = np.asarray(tick.truth.positions_m, dtype=float)
        dx, dy = truth[:, 0] - positions[:, 0, None], truth[:, 1] - positions[:, 1, None]
        dist = np.sqrt(dx * dx + dy * dy)  # (tracks, truths), np.linalg.norm's arithmetic
        inside = (dist.min(axis=1) <= self.settings.truth_match_m).tolist()
        ids = np.asarray(tick.truth.ids).tolist()
        return [int(ids[k]) if ok else None for k, ok in zip(dist.argmin(axis=1).tolist(), inside, strict=True)]

    def _imm_paths(
        self, slots: np.ndarray, first: np.ndarray, horizon_steps: int, dt_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """IMM mixture paths (N, K, 2), (N, K, 2, 2) of ``slots`` at ``first`` + k dt_s after each slot's time.

        ``estimation.imm.predict_path`` of each track's per-mode posterior (each mode by its own model, combined
        with the current mode probabilities), with the process noise of ``imm_prediction_settings``.
        """
        steps = dt_s * np.arange(horizon_steps)
        out = []
        for n, slot in enumerate(slots.tolist()):
            posterior = imm_models.ImmSnapshot(
                float(self._t[slot]), self._xm[slot], self._Pm[slot], self._mu[slot], self.imm_prediction_settings
            )
            out.append(imm_models.predict_path(posterior, first[n] + steps))
        return np.array([m for m, _ in out]), np.array([c for _, c in out])

    def _imm_prediction(self, slots, first, horizon_steps: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Means and covariances of the IMM slots' paths (the mixture's, or a CV tracker's in their place).

        ``imm_prediction_means`` and ``imm_prediction_covariance`` ``"cv"``: that part is the CV prediction of the
        combined posterior (:func:`_cv_paths`); with both, the mixture prediction is not computed.
        """
        s = self.settings
        cv_means, cv_covs = s.imm_prediction_means == "cv", s.imm_prediction_covariance == "cv"
        if cv_means or cv_covs:
            cv = _cv_paths(self.x[slots, :4, 0], self.P[slots, :4, :4], first, horizon_steps, dt_s, s)
            if cv_means and cv_covs:  # nothing of the mixture prediction (scalar Python per track) is used
                return cv
        mixture = self._imm_paths(slots, first, horizon_steps, dt_s)
        return (cv[0] if cv_means else mixture[0]), (cv[1] if cv_covs else mixture[1])

    def predict_paths(
        self, tracks: list[TrackEstimate], horizon_steps: int, dt_s: float, t_s: float
    ) -> list[PredictedPath]:
        """Predicted means and position covariances of ``tracks`` over the horizon, with this tracker's model and Q.

        Tracks this tracker does not hold (e.g. made elsewhere) fall back to the constant-velocity prediction
        with the same acceleration PSD. The held ones are predicted in one batch per motion model (closed form over
        the horizon for CV, step by step for the unicycle; :func:`predict_filter_paths` does the same for filters);
        IMM tracks by the IMM's mixture prediction, whose covariances ``imm_prediction_covariance="cv"`` (and means
        ``imm_prediction_means="cv"``) replaces by those of the CV prediction (``accel_psd_m2ps3``) of each track's
        combined [x, y, vx, vy] and covariance. A bank track with ``adaptive_q_predictions="nominal-member"`` is
        predicted from the mixture's mean with the covariance of its member at q0.
        """
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
        order = np.array(self._order, dtype=np.int64)
        ids = self._track_id[order]
        by_id = dict(zip(ids[ids >= 0].tolist(), order[ids >= 0].tolist(), strict=True))
        held = [k for k, est in enumerate(tracks) if est.track_id in by_id]
        paths: list[PredictedPath | None] = [None] * len(tracks)
        if held:
            slots = np.array([by_id[tracks[k].track_id] for k in held], dtype=np.int64)
            times = t_s + dt_s * np.arange(1, horizon_steps + 1)
            means = np.empty((len(slots), horizon_steps, 2))
            covs = np.empty((len(slots), horizon_steps, 2, 2))
            first = np.maximum(float(times[0]) - self._t[slots], 0.0)  # a filter may sit before t_s
            uni = self._unicycle[slots]
            if self._is_imm:
                parts = []  # every track an IMM: the mixture prediction
                means[:], covs[:] = self._imm_prediction(slots, first, horizon_steps, dt_s)
            else:
                parts = [(False, slice(None))] if not uni.any() else [(False, ~uni), (True, uni)]
            for is_uni, part in parts:
                n, predict = (5, _unicycle_paths) if is_uni else (4, _cv_paths)
                sl = slots[part]
                if sl.size:
                    q = (self._q_psd[sl],) if not is_uni and _adapted_predictions(self.settings) else ()
                    p_sl = self.P[sl, :n, :n]
                    if self.settings.adaptive_q_predictions == "nominal-member" and (self._bank_uni or not is_uni):
                        p_sl = (self._Pu if is_uni else self._Pb)[sl, self._nominal_member]  # bank only (settings)
                    means[part], covs[part] = predict(self.x[sl, :n, 0], p_sl, first[part],
                                                      horizon_steps, dt_s, self.settings, *q)  # fmt: skip
            covs = 0.5 * (covs + covs.swapaxes(-1, -2))
            for n, k in enumerate(held):
                est = tracks[k]
                paths[k] = PredictedPath(est.track_id, times.copy(), means[n], covs[n], est.radius_m)
        for k, est in enumerate(tracks):
            if paths[k] is None:
                paths[k] = constant_velocity_prediction(est, horizon_steps, dt_s, t_s, self.settings.accel_psd_m2ps3)
        return paths


def tracker_settings_names() -> list[str]:
    """Names of the :class:`TrackerSettings` fields (what :func:`make_tracker` accepts besides ``r_settings``)."""
    return [f.name for f in fields(TrackerSettings)]


def make_tracker(r_name: str, r_settings: dict | None = None, **settings) -> EkfTracker:
    """An :class:`EkfTracker` whose tracks use the R estimator ``r_name`` (a key of ``R_FACTORIES``).

    Args:
        r_name: R estimator name (``fixed``, ``oracle``, ``sage-husa``, ``innovation``, ``vb``, or one registered
            later, such as the SDAE ones).
        r_settings: keyword settings of the R estimator.
        **settings: :class:`TrackerSettings` fields.
    """
    unknown = set(settings) - set(tracker_settings_names())
    if unknown:
        raise ValueError(f"unknown tracker settings {sorted(unknown)}; expected some of {tracker_settings_names()}")
    r_settings = dict(r_settings or {})
    make_r_estimator(r_name, **r_settings)  # fail now on a bad name or setting

    def factory() -> MeasurementNoiseEstimator:
        """A fresh R estimator for a new track."""
        return make_r_estimator(r_name, **r_settings)

    tracker = EkfTracker(TrackerSettings(**settings), factory)
    tracker.name = f"ekf-{r_name}"
    return tracker


#: R estimator factories by name (the same dict as ``r_estimators.R_ESTIMATORS``, so later registrations show)
R_FACTORIES = R_ESTIMATORS
