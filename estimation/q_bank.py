"""Adaptive process noise by a bank of filters over q (``TrackerSettings.adaptive_q = "bank"``).

Multiple-model adaptive estimation (Magill 1965; the static multiple-model estimator of Bar-Shalom, Li &
Kirubarajan 2001, Sec. 11.6) over the one unknown scale of the motion model's process noise: each track carries K
Kalman filters that share its measurements and R and differ only in that scale, q_j = q0 f_j with factors
f_j = f_lo, rho f_lo, rho^2 f_lo, ..., f_hi (``q_bank_factors``; the ratio rho is ``q_bank_ratio``). For the CV
model q is the white-acceleration PSD; for the unicycle EKF both of its PSDs (longitudinal and yaw acceleration)
take the factor, as the hindsight limit scales them (:mod:`estimation.hindsight`). A unicycle track starts as a CV
bank; when it becomes a unicycle filter, each member is converted on its own (``models.cv_to_unicycle``) and keeps
its weight. Filter j scores each update by its innovation log-likelihood

    l_j = -1/2 (ln det S_j + y_j^T S_j^-1 y_j),

and the track keeps the faded sum L_j <- a L_j + l_j with a = exp(-dt / tau) (``q_bank_memory_s``, a time, so the
memory is the same at any sample period; it lets the weights follow a target that changes its manner of motion).
The weights w_j = exp(L_j) / sum exp(L) make the track's estimate the moments of the mixture,

    x = sum_j w_j x_j,   P = sum_j w_j (P_j + (x_j - x)(x_j - x)^T),

(the unicycle heading: its weighted circular mean, and the offsets x_j - x wrapped), which is what association, the
R estimators and the outputs see, and its q for predicted paths is sum_j w_j q_j (the mixture's process-noise
growth: the q-weighted white-acceleration covariance is linear in q).

Why a bank and not a recursive law (``"matching"``, ``"whiteness"``): the likelihood weighs every innovation's size
and direction against each candidate's own S at once, and its optimum is that of one-step prediction under the
data. On the short ETH/UCY pedestrian tracks at 0.4 s (a median of 37 samples) and on straight or noise-free lines
that optimum lies far below where the innovations' lag-1 correlation vanishes, and no recursive law's setting
reached it (README, "A bank of filters over q"). The filters are not mixed between updates (no Markov switching,
unlike an IMM): each is an ordinary Kalman filter, so one that the data do not favour still tracks and can take the
weight back when the motion changes.

Members over the noise's colour (``q_bank_noise_correlations``): the likelihood above assumes white measurement
noise, and on coloured noise its optimum q is not the one of least error (blue noise: too low on the unicycle;
pink: far too high, its slow part taken for motion; README, "A bank over the noise's colour"). So the bank can
also hold one set of members over q per assumed lag-1 correlation phi of an AR(1) noise (per axis
v_k = phi v_(k-1) + xi_k), each updated by measurement differencing (:func:`coloured_noise_update`) with
R / kappa(phi) (kappa: the R estimator's ``colour_ratios``, how much of an AR(1) noise's variance it sees), and
weighed by the likelihood of its own, differenced, innovations: the likelihood then compares hypotheses about
motion and noise together. White noise keeps a lasting prior ``q_bank_white_prior``, and q one around q0
(``q_bank_prior_decades``, ``q_bank_nominal_weight``; :func:`bank_log_prior`).

Every function here works on stacked arrays of U tracks x K members; the online tracker
(:mod:`estimation.tracker`) and the offline lockstep filter (:mod:`estimation.trajectory_filter`) both call them, so
the two give the same numbers.
"""

from __future__ import annotations

import math

import numpy as np

from estimation import models
from estimation.kalman import _cv_f_q_batch, _inv_2x2, kalman_update, robust_factor_from_d2, robust_r_factor


def bank_factors(lowest: float, highest: float, ratio: float = 2.0) -> np.ndarray:
    """The members' q as multiples of q0 (K,): ``lowest``, ``ratio`` ``lowest``, ... up to ``highest``."""
    k = int(round(math.log(highest / lowest) / math.log(ratio)))
    return lowest * float(ratio) ** np.arange(k + 1)


def bank_members(settings) -> tuple[np.ndarray, np.ndarray]:
    """The members' q factors and assumed noise correlations phi, (M,) each: every factor at every phi.

    M = K J for K factors (:func:`bank_factors` of ``q_bank_factors``, ``q_bank_ratio``) and the J values of
    ``q_bank_noise_correlations``, phi-major (member j K + i has factor i and correlation j).
    """
    factors = bank_factors(*settings.q_bank_factors, settings.q_bank_ratio)
    phis = np.asarray(settings.q_bank_noise_correlations, dtype=float)
    return np.tile(factors, len(phis)), np.repeat(phis, len(factors))


def bank_log_prior(settings) -> np.ndarray | None:
    """The log of each member's lasting prior probability (M,) (:func:`bank_members`' order), or ``None``.

    ``None`` where every member has the same prior (the bank as before: white noise alone, ``q_bank_nominal_weight``
    1 and ``q_bank_prior_decades`` 0).

    White noise has the prior ``q_bank_white_prior``, every other correlation an equal share of the rest. Within one
    correlation the members' prior over q is a Gaussian in log10 (q / q0) of standard deviation
    ``q_bank_prior_decades`` (flat when 0), and the member nearest q0 has ``q_bank_nominal_weight`` times the
    prior it would have.
    """
    factors, phis = bank_members(settings)
    values = settings.q_bank_noise_correlations
    weight, decades = settings.q_bank_nominal_weight, settings.q_bank_prior_decades
    if len(values) == 1 and weight == 1.0 and decades == 0.0:
        return None
    k = len(phis) // len(values)  # members per correlation
    per_value = np.ones(len(phis))
    if len(values) > 1:
        white = settings.q_bank_white_prior
        per_value = np.where(phis == 0.0, white, (1.0 - white) / (len(values) - 1))
    if weight == 1.0 and decades == 0.0:
        return np.log(per_value / k)
    distance = np.abs(np.log(factors)).reshape(len(values), k)
    nominal = (distance == distance.min(axis=1, keepdims=True)).reshape(-1)
    share = np.where(nominal, weight, 1.0)
    if decades > 0.0:
        share = share * np.exp(-0.5 * (np.log10(factors) / decades) ** 2)
    share = share.reshape(len(values), k)
    return np.log(per_value * (share / share.sum(axis=1, keepdims=True)).reshape(-1))


def bank_prior_q(q: np.ndarray, log_prior: np.ndarray | None) -> np.ndarray | float:
    """The mixture's q, sum_j w_j q_j, under the members' prior weights (a new track's): q (K,) or (U, K)."""
    if log_prior is None:
        return q.mean(axis=-1) if q.ndim > 1 else float(q.mean())
    w = np.exp(log_prior - log_prior.max())
    w = w / w.sum()
    return q @ w if q.ndim > 1 else float(q @ w)


def bank_colour_groups(settings, phis: np.ndarray) -> np.ndarray | None:
    """Each member's correlation as a set label (K,), or ``None``.

    The labels where the held-back early updates weigh the noise colour (``q_bank_early_evidence = "colour"`` with
    several correlations); ``None`` otherwise.
    """
    if settings.q_bank_early_evidence != "colour" or len(settings.q_bank_noise_correlations) < 2:
        return None
    return np.unique(np.asarray(phis, dtype=float), return_inverse=True)[1]


def nominal_member(factors: np.ndarray, phis: np.ndarray) -> int:
    """Index of the member at q0 that assumes white noise (the nearest factor to 1 among the phi = 0 members)."""
    cost = np.abs(np.log2(factors)) + np.where(phis == 0.0, 0.0, np.inf)
    return int(np.argmin(cost))


def _memory(f: np.ndarray, p: np.ndarray, u: int, k: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """F P H^T (U, K, n, 2) and H P H^T (U, K, 2, 2) of the posteriors p (U K, n, n) about to be predicted by f."""
    return (f @ p[:, :, :2]).reshape(u, k, n, 2), p[:, :2, :2].reshape(u, k, 2, 2).copy()


# ----- CV members axis by axis ---------------------------------------------------------------------------------
# A CV member is born with a diagonal P, and F, Q act on each axis's (position, velocity) pair alone, so under a
# diagonal R (the SDAE's and every windowed estimator's) its P never gains a term between the x and y axes: it is two
# independent 2-state filters. The functions below do the prediction and the update on those pairs, each quantity a
# contiguous (2, M) array (row 0 the x axis, row 1 the y axis, one column per member): numpy's per-call cost is then
# about 1 us an operation, where the stacked 4x4 matrix products (and operations on (M, 2) column views) cost 4-50 us
# for the same M = 288 filters. They fall back to the matrices whenever any P or R of the batch has a cross-axis term.
# Hand-written: the arithmetic is the 2x2 expansion of the matrix equations (the same results to rounding; the tests
# compare both paths).
_CROSS_4 = np.array([1, 3, 4, 6, 9, 11, 12, 14])  # flat indices of the cross-axis entries of a 4x4 P ([x, y, vx, vy])
_P_ROWS = np.array([0, 5, 2, 7, 10, 15])  # flat indices of P_pos,pos, P_pos,vel, P_vel,vel (x axis, then y)


def _axis_separable(p: np.ndarray, r: np.ndarray | None = None) -> bool:
    """Whether every P (..., 4, 4) (and R (..., 2, 2)) has exact zeros between the axes (NaN counts as not)."""
    if p.reshape(-1, 16)[:, _CROSS_4].any():
        return False
    return r is None or bank_r_diagonal(r)


def bank_r_diagonal(r: np.ndarray) -> bool:
    """Whether every R (..., 2, 2) is diagonal (exact zeros off the diagonal; NaN counts as not)."""
    return not r.reshape(-1, 4)[:, 1:3].any()


def _axis_rows(xb: np.ndarray, pb: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """States (4, M) and per-axis covariance rows (6, M) (:data:`_P_ROWS`' order) of M separable members."""
    return np.ascontiguousarray(xb.reshape(m, 4).T), pb.reshape(m, 16).T[_P_ROWS]


def _axis_matrices(p00: np.ndarray, p01: np.ndarray, p11: np.ndarray) -> np.ndarray:
    """The 4x4 covariances (M, 4, 4) of per-axis rows (2, M) each: P_pos,pos, P_pos,vel, P_vel,vel."""
    out = np.zeros((16, p00.shape[1]))
    out[0:6:5], out[2:8:5], out[8:14:5], out[10:16:5] = p00, p01, p01, p11
    return np.ascontiguousarray(out.T).reshape(-1, 4, 4)


def _axis_states(pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """States (M, 4) [x, y, vx, vy] of position and velocity rows (2, M) each."""
    return np.ascontiguousarray(np.concatenate([pos, vel]).T)


def _axis_predict(xb, pb, dt_s, q, memory: bool):
    """:func:`bank_predict` of separable members, axis by axis: x = F x, P = F P F^T + Q per (position, velocity)."""
    u, k = q.shape
    m = u * k
    x, pr = _axis_rows(xb, pb, m)
    dt_s = np.asarray(dt_s, dtype=float)
    dt = float(dt_s[0]) if (dt_s == dt_s[0]).all() else np.repeat(dt_s, k)  # one dt: a scalar (the usual tick)
    qq = q.reshape(-1)
    p00, p01, p11 = pr[0:2], pr[2:4], pr[4:6]
    fp00 = p00 + dt * p01  # F P H^T: (F P)_pos,pos, and (F P)_pos,vel below
    fp01 = p01 + dt * p11
    p_out = _axis_matrices(fp00 + dt * fp01 + qq * (dt**3 / 3.0), fp01 + qq * (dt**2 / 2.0), p11 + qq * dt)
    x_out = _axis_states(x[0:2] + dt * x[2:4], x[2:4]).reshape(u, k, 4)
    if not memory:
        return x_out, p_out.reshape(u, k, 4, 4)
    fph = np.zeros((8, m))  # F P H^T (4, 2): entries (position_a, a) and (velocity_a, a) of the posterior's F P
    fph[0:4:3], fph[4:8:3] = fp00, p01
    hph = np.zeros((4, m))
    hph[0:4:3] = p00
    fph, hph = np.ascontiguousarray(fph.T).reshape(u, k, 4, 2), np.ascontiguousarray(hph.T).reshape(u, k, 2, 2)
    return x_out, p_out.reshape(u, k, 4, 4), fph, hph


def _axis_update(x, pr, z, r, settings, colour):
    """:func:`coloured_noise_update` (or, ``colour`` None, the white Joseph-form update) of separable members.

    Rows (:func:`_axis_rows`): x (4, M), P (6, M), z (2, M), R's diagonal (2, M); ``colour`` (phi (M,), vhat
    (2, M), (F P H^T)_pos and _vel (2, M) each, (H P H^T) (2, M)). Per axis, with the gain k = (k0, k1) on (position,
    velocity), A = I - k H = [[a, 0], [b, 1]] (a = 1 - k0, b = -k1) and the cross-covariance C = (c0, c1) =
    -phi F P H^T, the Joseph form with the cross terms A P A^T + r_n k k^T - A C k^T - k C^T A^T written out.
    Returns y, S's diagonal (2, M), the posterior states (M, 4) and covariances (M, 4, 4).
    """
    p00, p01, p11 = pr[0:2], pr[2:4], pr[4:6]
    pos = x[0:2]
    if colour is None:
        y, k0, k1, r_xi = z - pos, p00, p01, r
        base = p00
    else:
        phi, vhat, f0, f1, hph = colour
        c0, c1 = -phi * f0, -phi * f1
        phi2 = phi * phi
        r_xi = (1.0 - phi2) * r
        r_mem = phi2 * hph
        y = (z - phi * vhat) - pos
        k0, k1 = p00 + c0, p01 + c1  # P H^T + C, divided by S below
        base = p00 + (c0 + c0) + r_mem
    lam = robust_factor_from_d2((y * y / (base + r_xi)).sum(axis=0), settings)
    if lam is not None:
        r_xi = lam * r_xi
    s = base + r_xi
    k0, k1 = k0 / s, k1 / s
    a, b = 1.0 - k0, -k1
    bp = b * p00 + p01
    if colour is None:  # the Joseph form A P A^T + r k k^T
        q00 = a * a * p00 + r_xi * k0 * k0
        q01 = a * bp + r_xi * k0 * k1
        q11 = b * bp + (b * p01 + p11) + r_xi * k1 * k1
    else:
        r_n = r_xi + r_mem
        ac0, bc = a * c0, b * c0 + c1
        q00 = a * a * p00 + r_n * k0 * k0 - (ac0 * k0 + ac0 * k0)
        q01 = a * bp + r_n * k0 * k1 - (ac0 * k1 + bc * k0)
        q11 = b * bp + (b * p01 + p11) + r_n * k1 * k1 - (bc * k1 + bc * k1)
    return y, s, _axis_states(pos + k0 * y, x[2:4] + k1 * y), _axis_matrices(q00, q01, q11)


def bank_predict(xb: np.ndarray, pb: np.ndarray, dt_s: np.ndarray, q: np.ndarray, memory: bool = False,
                 separable: bool | None = None):  # fmt: skip
    """Members (U, K, 4), (U, K, 4, 4) predicted over each track's dt (U,) with their PSDs q (U, K).

    ``memory``: also return what the coloured-noise update needs of the posteriors just predicted,
    F P H^T (U, K, 4, 2) and H P H^T (U, K, 2, 2) (:func:`coloured_noise_update`). Members without cross-axis
    terms (all, under a diagonal R) are predicted axis by axis; ``separable`` says whether they are (a caller that
    knows it: the tracker), ``None`` checks.
    """
    if _axis_separable(pb) if separable is None else separable:
        return _axis_predict(xb, pb, dt_s, q, memory)
    return _matrix_predict(xb, pb, dt_s, q, memory)


def _matrix_predict(xb, pb, dt_s, q, memory: bool):
    """:func:`bank_predict` with the stacked 4x4 matrices (any P)."""
    u, k = q.shape
    f, qq = _cv_f_q_batch(np.repeat(np.asarray(dt_s, dtype=float), k).tolist(), q.reshape(-1))  # noqa: N806
    x = (f @ xb.reshape(u * k, 4, 1)).reshape(u, k, 4)
    p0 = pb.reshape(u * k, 4, 4)
    p = (f @ p0 @ np.swapaxes(f, -1, -2) + qq).reshape(u, k, 4, 4)
    return (x, p, *_memory(f, p0, u, k, 4)) if memory else (x, p)


def bank_unicycle_predict(xb, pb, dt_s, accel_psd, yaw_psd, memory: bool = False):
    """Unicycle members (U, K, 5), (U, K, 5, 5) predicted over each track's dt (U,) with PSDs (U, K) each.

    The EKF prediction of every member (``models.unicycle_predict_batch``'s f(x) and Jacobian F), Q from the
    member's own PSDs (``models.unicycle_process_noise_rows``). ``memory`` as :func:`bank_predict` (F the Jacobian).
    """
    u, k = accel_psd.shape
    x = xb.reshape(u * k, 5)
    dts = np.repeat(np.asarray(dt_s, dtype=float), k)
    x_next, f, _ = models.unicycle_predict_batch(x, dts, 0.0, 0.0)  # f(x) and F do not depend on the PSDs
    q = models.unicycle_process_noise_rows(x[:, 2], dts, accel_psd.reshape(-1), yaw_psd.reshape(-1))
    p0 = pb.reshape(u * k, 5, 5)
    p = f @ p0 @ np.swapaxes(f, -1, -2) + q
    out = x_next.reshape(u, k, 5), p.reshape(u, k, 5, 5)
    return (*out, *_memory(f, p0, u, k, 5)) if memory else out


def bank_to_unicycle(xb, pb, log_w, q, yaw_rate_sigma_radps: float):
    """One track's CV members (K, 4), (K, 4, 4) as unicycle members, each converted on its own, and their mixture.

    Returns the members (K, 5), (K, 5, 5) (``models.cv_to_unicycle`` of each, weights unchanged) and the mixture's
    x (5,), P (5, 5) under the log-weights ``log_w`` (K,) (``q`` (K,): the members' q, as :func:`bank_mixture`).
    """
    pairs = [models.cv_to_unicycle(x4, p4, yaw_rate_sigma_radps) for x4, p4 in zip(xb, pb, strict=True)]
    xu = np.array([x5 for x5, _ in pairs])
    pu = np.array([p5 for _, p5 in pairs])
    x, p, _, _ = bank_mixture(xu[None], pu[None], np.asarray(log_w)[None], np.asarray(q)[None])
    return xu, pu, x[0], p[0]


def coloured_noise_update(x, p, z, r, phi, vhat, fph, hph, h, eye, settings):  # noqa: PLR0913
    """Joseph-form update of stacked filters x (M, n, 1), P (M, n, n) whose measurement noise is AR(1).

    Per axis v_k = phi v_(k-1) + xi_k with Var v = R (the R estimators' marginal variance), so Var xi = (1 - phi^2) R.
    Measurement differencing (Bryson & Henrikson 1968; Simon 2006, Sec. 7.2): the filter's posterior residual
    vhat = z_(k-1) - H x_(k-1|k-1) (M, 2) estimates v_(k-1) with error H e_(k-1), so the corrected measurement
    z - phi vhat = H x_k + n_k has the noise n_k = xi_k - phi H e_(k-1), of covariance (1 - phi^2) R + phi^2 H P H^T
    and correlated with the prior's error F e_(k-1) + w by C = -phi F P H^T (``fph``, ``hph``: of the posterior
    before the prediction, :func:`bank_predict` ``memory``). Then S = H P H^T + R_n + H C + C^T H^T,
    K = (P H^T + C) S^-1 and the Joseph form with the cross terms,
    P_post = (I - KH) P (I - KH)^T + K R_n K^T - (I - KH) C K^T - K C^T (I - KH)^T.
    The same equations as the filter whose state carries the noise (checked in the tests), without its extra states.
    phi = 0 is the ordinary update. A robust update inflates the new noise's part, (1 - phi^2) R, by its lambda.
    Hand-written: filterpy's KalmanFilter has no correlated-noise update. Returns y, S, S^-1, x_post, P_post (not
    symmetrised), as :func:`estimation.kalman.kalman_update`.
    """
    ph = phi[:, None, None]
    zc = z - ph * vhat[:, :, None]
    c = -ph * fph
    r_xi = (1.0 - ph**2) * r
    r_mem = ph**2 * hph
    y = zc - x[:, :2]
    hc = c[:, :2]
    base = p[:, :2, :2] + hc + np.swapaxes(hc, -1, -2) + r_mem
    lam = robust_r_factor(y, base + r_xi, settings)
    if lam is not None:
        r_xi = lam[:, None, None] * r_xi
    s = base + r_xi
    s_inv = _inv_2x2(s)
    k = (p[:, :, :2] + c) @ s_inv
    ikh = eye - k @ h
    ikh_ck = ikh @ c @ np.swapaxes(k, -1, -2)
    p_post = (ikh @ p @ np.swapaxes(ikh, -1, -2) + k @ (r_xi + r_mem) @ np.swapaxes(k, -1, -2)
              - ikh_ck - np.swapaxes(ikh_ck, -1, -2))  # fmt: skip
    return y, s, s_inv, x + k @ y, p_post


def bank_update(xb, pb, z, r, h, eye, settings, colour=None, separable: bool | None = None):
    """Joseph-form update of every member (CV (U, K, 4) or unicycle (U, K, 5)) with its track's z (U, 2), R (U, 2, 2).

    ``colour``: ``None`` (white noise), or (phi (U, K), vhat (U, K, 2), F P H^T (U, K, n, 2), H P H^T (U, K, 2, 2),
    scale (K,)): each member's assumed noise correlation (0 where the track has no previous update to difference
    against), its memory of the last update, for :func:`coloured_noise_update`, and the factor its R takes (the
    inverse of the R estimator's ``colour_ratios`` at its phi: the marginal variance its hypothesis implies).
    ``separable``: whether every P has no cross-axis term (``None`` checks); with a diagonal R such members are
    updated axis by axis.
    Returns the posterior members (P symmetrised; a unicycle member's heading wrapped to [-pi, pi)), each member's
    innovation log-likelihood l (U, K) (constant dropped) and ok (U,): every member of the track finite.
    """
    if xb.shape[2] == 4 and (_axis_separable(pb, r) if separable is None else separable and bank_r_diagonal(r)):
        return _axis_bank_update(xb, pb, z, r, settings, colour)
    return _matrix_bank_update(xb, pb, z, r, h, eye, settings, colour)


def _matrix_bank_update(xb, pb, z, r, h, eye, settings, colour):
    """:func:`bank_update` with the stacked matrices (unicycle members, or any P and R)."""
    u, k, n = xb.shape
    x = xb.reshape(u * k, n, 1)
    p = pb.reshape(u * k, n, n)
    zz = np.repeat(z, k, axis=0).reshape(u * k, 2, 1)
    rr = np.repeat(r, k, axis=0)
    if colour is None:
        y, s, s_inv, _, x_post, p_post, _ = kalman_update(x, p, zz, rr, h, eye, settings)
    else:
        phi, vhat, fph, hph, scale = colour
        rr = rr * np.tile(scale, u)[:, None, None]
        y, s, s_inv, x_post, p_post = coloured_noise_update(
            x, p, zz, rr, phi.reshape(-1), vhat.reshape(u * k, 2), fph.reshape(u * k, n, 2), hph.reshape(u * k, 2, 2),
            h, eye, settings)  # fmt: skip
    p_post = 0.5 * (p_post + np.swapaxes(p_post, -1, -2))
    if n == 5:
        x_post[:, 2, 0] = models.wrap_angle(x_post[:, 2, 0])
    det = s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0]
    d2 = (np.swapaxes(y, -1, -2) @ s_inv @ y)[:, 0, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        loglik = (-0.5 * (np.log(det) + d2)).reshape(u, k)
    x_post, p_post = x_post.reshape(u, k, n), p_post.reshape(u, k, n, n)
    ok = np.isfinite(x_post).all(axis=(1, 2)) & np.isfinite(p_post).all(axis=(1, 2, 3)) & np.isfinite(loglik).all(1)
    return x_post, p_post, loglik, ok


def _axis_bank_update(xb, pb, z, r, settings, colour):
    """:func:`bank_update` of separable CV members under diagonal R (:func:`_axis_update`); the same outputs."""
    u, k, _ = xb.shape
    m = u * k
    x, pr = _axis_rows(xb, pb, m)
    zz = np.repeat(z.T, k, axis=1)
    axis_colour = None
    if colour is None:
        rr = np.repeat(r.reshape(-1, 4)[:, 0:4:3].T, k, axis=1)
    else:
        phi, vhat, fph, hph, scale = colour
        rr = (r.reshape(-1, 4)[:, 0:4:3].T[:, :, None] * scale).reshape(2, m)  # each member's R factor
        f = fph.reshape(m, 8).T[[0, 3, 4, 7]]  # (F P H^T)_pos,a and _vel,a rows
        axis_colour = (phi.reshape(-1), vhat.reshape(m, 2).T, f[0:2], f[2:4], hph.reshape(m, 4).T[0:4:3])
    y, s, x_post, p_post = _axis_update(x, pr, zz, rr, settings, axis_colour)
    with np.errstate(invalid="ignore", divide="ignore"):
        loglik = -0.5 * (np.log(s[0] * s[1]) + (y * y / s).sum(axis=0))
    x_post, p_post = x_post.reshape(u, k, 4), p_post.reshape(u, k, 4, 4)
    # one sum per member: any non-finite entry makes it non-finite (the filters' numbers are far from overflow)
    total = loglik + x_post.reshape(m, 4).sum(axis=1) + p_post.reshape(m, 16).sum(axis=1)
    return x_post, p_post, loglik.reshape(u, k), np.isfinite(total).reshape(u, k).all(axis=1)


def faded_log_weights(log_w: np.ndarray, loglik: np.ndarray, dt_s: np.ndarray, memory_s: float,
                      log_prior: np.ndarray | None = None, evidence: np.ndarray | None = None,
                      colour_groups: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """L (U, K) after an update: a L + l, a = exp(-dt / memory), shifted so each track's largest is 0.

    The shift leaves the weights unchanged. With a ``log_prior`` c (K,): a L + l + (1 - a) c, so the prior lasts
    (L - c is the faded likelihood sum). ``evidence`` (U,) bool: tracks whose update counts; the others add no l
    (``q_bank_evidence_after``: their L, the prior since birth, stays the prior; ``None``: all count).
    ``colour_groups`` (K,): with it, the tracks whose update does not count still weigh the noise correlations:
    every member of a correlation adds that set's marginal log-likelihood log sum_(i in set) w_i exp(l_i)
    - log sum_(i in set) w_i (``q_bank_early_evidence = "colour"``).
    """
    if evidence is not None and not evidence.all():
        held = 0.0 if colour_groups is None else _set_marginals(log_w, loglik, colour_groups)
        loglik = np.where(evidence[:, None], loglik, held)
    fade = np.exp(-np.maximum(np.asarray(dt_s, dtype=float), 0.0) / memory_s)
    out = fade[:, None] * log_w + loglik
    if log_prior is not None:
        out += (1.0 - fade)[:, None] * log_prior[None, :]
    return out - out.max(axis=1, keepdims=True)


def _set_marginals(log_w: np.ndarray, loglik: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """(U, K): each member's set's marginal log-likelihood under the weights within the set (log-sum-exp)."""
    from scipy.special import logsumexp  # scipy.special is loaded already (association's chi-square quantile)

    out = np.empty_like(loglik)
    for g in np.unique(groups).tolist():
        m = groups == g
        lw = log_w[:, m]
        out[:, m] = (logsumexp(lw + loglik[:, m], axis=1) - logsumexp(lw, axis=1))[:, None]
    return out


def bank_mixture(xb: np.ndarray, pb: np.ndarray, log_w: np.ndarray, q: np.ndarray):
    """Mixture moments of each track's members: x (U, n), P (U, n, n), the weighted q (U,) and the weights (U, K).

    CV members (n = 4) mix linearly; unicycle members (n = 5) too, but for the heading: its mean is the weighted
    circular mean and the spread term takes each member's heading offset from it wrapped to [-pi, pi).
    """
    w = np.exp(log_w - log_w.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    u, k, n = xb.shape
    x = (w[:, None, :] @ xb)[:, 0, :]
    if n == 5:
        theta = xb[:, :, 2]
        x[:, 2] = np.arctan2((w * np.sin(theta)).sum(axis=1), (w * np.cos(theta)).sum(axis=1))
    d = xb - x[:, None, :]
    if n == 5:
        d[:, :, 2] = models.wrap_angle(d[:, :, 2])
    p = (w[:, None, :] @ pb.reshape(u, k, n * n))[:, 0]
    p = p.reshape(u, n, n) + np.swapaxes(d * w[:, :, None], 1, 2) @ d
    p = 0.5 * (p + np.swapaxes(p, -1, -2))
    return x, p, (w * q).sum(axis=1), w
