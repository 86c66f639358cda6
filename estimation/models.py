"""Obstacle motion models for the tracker: pure functions, their Jacobians, process noise and measurement matrices.

Two models, both observed through their position (eq. 10 of Hassan & Saleem 2022 with H picking x, y):

* ``"cv"``, constant velocity, state [x, y, vx, vy] (m, m, m/s, m/s), driven by white acceleration noise;
* ``"unicycle"``, the paper's car model (eq. 7-8) for an obstacle whose inputs are unknown: the inputs
  v (speed) and omega (turn rate) join the state, which becomes [x, y, theta, v, omega]
  (m, m, rad, m/s, rad/s), and both follow random walks (white longitudinal and angular acceleration). With
  omega = 0 it moves in a straight line, otherwise on a circle (the coordinated-turn / CTRV model).

Every function here is pure (no state, no randomness); ``f`` functions accept batches of states along leading axes
(the particle filter propagates thousands at once), Jacobians take one state. Every Jacobian is checked against
central finite differences in ``tests/test_models.py``.
"""

from __future__ import annotations

import math

import numpy as np

MODELS = ("cv", "unicycle")  # names accepted wherever a motion model is chosen
#: motion models of the multi-target tracker: these two and the IMM of :mod:`estimation.imm` (cv, turn, stationary)
TRACKER_MODELS = (*MODELS, "imm")
STATE_DIM = {"cv": 4, "unicycle": 5}  # state dimension of each model
SMALL_TURN_RAD = 1e-3  # |omega dt| [rad] below which the turn terms use their Taylor series (no 0/0)
MAX_HEADING_VAR_RAD2 = np.pi**2  # cap on the heading variance when converting a slow CV state [rad^2]

#: position measurement matrix of the constant-velocity model: z = H x = [x, y]
H_CV = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
#: position measurement matrix of the unicycle model: z = H x = [x, y]
H_UNICYCLE = np.array([[1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0]])


def check_model(model: str, known: tuple[str, ...] = MODELS) -> str:
    """Return ``model`` if it is one of ``known`` (default the models of this module), else raise ``ValueError``."""
    if model not in known:
        raise ValueError(f"unknown motion model {model!r}; expected one of: {', '.join(known)}")
    return model


def measurement_matrix(model: str) -> np.ndarray:
    """The (2, n) position measurement matrix H of ``model`` (a fresh copy)."""
    return (H_CV if check_model(model) == "cv" else H_UNICYCLE).copy()


def wrap_angle(angle_rad):
    """Wrap angles to [-pi, pi) [rad]."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


# --------------------------------------------------------------------------------------------------------------
# Constant velocity
# --------------------------------------------------------------------------------------------------------------


def cv_transition(dt_s: float) -> np.ndarray:
    """State-transition matrix F of the constant-velocity model (it is also its Jacobian).

    x_{k+1} = F x_k with::

        F = | 1 0 dt 0  |
            | 0 1 0  dt |
            | 0 0 1  0  |
            | 0 0 0  1  |
    """
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt_s
    return f


def cv_motion(x: np.ndarray, dt_s: float) -> np.ndarray:
    """Constant-velocity motion x_{k+1} = F x_k for one state (4,) or a batch (..., 4)."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        return np.array([x[0] + dt_s * x[2], x[1] + dt_s * x[3], x[2], x[3]])
    out = x.copy()
    out[..., 0] += dt_s * x[..., 2]
    out[..., 1] += dt_s * x[..., 3]
    return out


def cv_process_noise(dt_s: float, accel_psd_m2ps3: float) -> np.ndarray:
    """Process noise Q of the constant-velocity model under continuous white acceleration of PSD q [m^2/s^3].

    Per axis, Q_axis = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] on (position, velocity); in the state order
    [x, y, vx, vy]::

        Q = q | dt^3/3  0       dt^2/2  0      |
              | 0       dt^3/3  0       dt^2/2 |
              | dt^2/2  0       dt      0      |
              | 0       dt^2/2  0       dt     |
    """
    a, b, c = dt_s**3 / 3.0, dt_s**2 / 2.0, dt_s
    q = accel_psd_m2ps3
    return np.array(
        [[q * a, 0.0, q * b, 0.0], [0.0, q * a, 0.0, q * b], [q * b, 0.0, q * c, 0.0], [0.0, q * b, 0.0, q * c]]
    )


# --------------------------------------------------------------------------------------------------------------
# Unicycle with unknown inputs (eq. 7-8 with v, omega in the state)
# --------------------------------------------------------------------------------------------------------------


def _turn_terms_scalar(w: float) -> tuple[float, float, float, float]:
    """s(w) = sin(w)/w, c(w) = (1 - cos w)/w and their derivatives ds/dw, dc/dw for one w (series near 0)."""
    if abs(w) < SMALL_TURN_RAD:
        w2 = w * w
        return (
            1.0 - w2 / 6.0 + w2 * w2 / 120.0,
            w / 2.0 - w * w2 / 24.0 + w * w2 * w2 / 720.0,
            -w / 3.0 + w * w2 / 30.0,
            0.5 - w2 / 8.0 + w2 * w2 / 144.0,
        )
    sin_w, cos_w = math.sin(w), math.cos(w)
    return sin_w / w, (1.0 - cos_w) / w, (w * cos_w - sin_w) / (w * w), (w * sin_w - (1.0 - cos_w)) / (w * w)


def _turn_terms(w):
    """Vectorised :func:`_turn_terms_scalar` (s, c only) over an array of w."""
    w = np.asarray(w, dtype=float)
    small = np.abs(w) < SMALL_TURN_RAD
    w_safe = np.where(small, 1.0, w)
    w2 = w * w
    s = np.where(small, 1.0 - w2 / 6.0 + w2 * w2 / 120.0, np.sin(w_safe) / w_safe)
    c = np.where(small, w / 2.0 - w * w2 / 24.0 + w * w2 * w2 / 720.0, (1.0 - np.cos(w_safe)) / w_safe)
    return s, c


def unicycle_motion(x: np.ndarray, dt_s: float) -> np.ndarray:
    """Unicycle (coordinated-turn) motion for one state (5,) or a batch (..., 5) of [x, y, theta, v, omega].

    Exact integration of x' = v cos(theta), y' = v sin(theta), theta' = omega with v, omega constant over dt.
    With w = omega dt, s(w) = sin(w)/w and c(w) = (1 - cos w)/w (both finite at w = 0: s -> 1, c -> 0)::

        x_{k+1}     = x + v dt (cos(theta) s(w) - sin(theta) c(w))   # = x + v/omega (sin(theta + w) - sin(theta))
        y_{k+1}     = y + v dt (sin(theta) s(w) + cos(theta) c(w))   # = y + v/omega (cos(theta) - cos(theta + w))
        theta_{k+1} = wrap(theta + w)
        v_{k+1}     = v
        omega_{k+1} = omega
    """
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:  # one state: scalar math is ~10x faster than the masked array form
        px, py, theta, v, omega = x.tolist()
        s, c, _, _ = _turn_terms_scalar(omega * dt_s)
        cos_t, sin_t = math.cos(theta), math.sin(theta)
        return np.array(
            [
                px + v * dt_s * (cos_t * s - sin_t * c),
                py + v * dt_s * (sin_t * s + cos_t * c),
                (theta + omega * dt_s + math.pi) % (2.0 * math.pi) - math.pi,
                v,
                omega,
            ]
        )
    theta, v, omega = x[..., 2], x[..., 3], x[..., 4]
    s, c = _turn_terms(omega * dt_s)
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    out = x.copy()
    out[..., 0] += v * dt_s * (cos_t * s - sin_t * c)
    out[..., 1] += v * dt_s * (sin_t * s + cos_t * c)
    out[..., 2] = wrap_angle(theta + omega * dt_s)
    return out


def unicycle_jacobian(x: np.ndarray, dt_s: float) -> np.ndarray:
    """Jacobian F = d f / d x of :func:`unicycle_motion` at one state x = [x, y, theta, v, omega].

    With A = cos(theta) s(w) - sin(theta) c(w), B = sin(theta) s(w) + cos(theta) c(w), w = omega dt and
    s', c' the derivatives of s(w) = sin(w)/w, c(w) = (1 - cos w)/w (series near w = 0, so omega -> 0 is smooth)::

        F = | 1 0 -v dt B   dt A   v dt^2 (cos(theta) s' - sin(theta) c') |
            | 0 1  v dt A   dt B   v dt^2 (sin(theta) s' + cos(theta) c') |
            | 0 0  1        0      dt                                      |
            | 0 0  0        1      0                                       |
            | 0 0  0        0      1                                       |
    """
    theta, v, omega = float(x[2]), float(x[3]), float(x[4])
    s, c, ds, dc = _turn_terms_scalar(omega * dt_s)
    cos_t, sin_t = math.cos(theta), math.sin(theta)
    a = cos_t * s - sin_t * c
    b = sin_t * s + cos_t * c
    vdt2 = v * dt_s**2
    return np.array(  # one nested-list build: several times cheaper than np.eye plus item assignments
        [
            [1.0, 0.0, -v * dt_s * b, dt_s * a, vdt2 * (cos_t * ds - sin_t * dc)],
            [0.0, 1.0, v * dt_s * a, dt_s * b, vdt2 * (sin_t * ds + cos_t * dc)],
            [0.0, 0.0, 1.0, 0.0, dt_s],
            [0.0, 0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 1.0],
        ]
    )


def unicycle_process_noise(
    x: np.ndarray, dt_s: float, accel_psd_m2ps3: float, yaw_accel_psd_rad2ps3: float
) -> np.ndarray:
    """Process noise Q of the unicycle model: white longitudinal and angular acceleration.

    Longitudinal acceleration of PSD q_a [m^2/s^3] drives the speed v and, integrated, the position along the
    heading u = (cos(theta), sin(theta)); angular acceleration of PSD q_alpha [rad^2/s^3] drives omega and theta.
    On the straight-line linearisation this gives (blocks on (pos, theta, v, omega))::

        Q[pos, pos] = q_a dt^3/3 u u^T    Q[pos, v] = q_a dt^2/2 u    Q[v, v] = q_a dt
        Q[theta, theta] = q_alpha dt^3/3  Q[theta, omega] = q_alpha dt^2/2  Q[omega, omega] = q_alpha dt

    which is positive semi-definite (a sum of two Kronecker-style products of PSD matrices).
    """
    theta = float(x[2])
    ux, uy = math.cos(theta), math.sin(theta)
    qa, qy = accel_psd_m2ps3, yaw_accel_psd_rad2ps3
    a3, a2, a1 = qa * dt_s**3 / 3.0, qa * dt_s**2 / 2.0, qa * dt_s
    y3, y2, y1 = qy * dt_s**3 / 3.0, qy * dt_s**2 / 2.0, qy * dt_s
    pxy = a3 * (ux * uy)
    return np.array(  # one nested-list build: several times cheaper than np.zeros, np.outer and slice assignments
        [
            [a3 * (ux * ux), pxy, 0.0, a2 * ux, 0.0],
            [pxy, a3 * (uy * uy), 0.0, a2 * uy, 0.0],
            [0.0, 0.0, y3, 0.0, y2],
            [a2 * ux, a2 * uy, 0.0, a1, 0.0],
            [0.0, 0.0, y2, 0.0, y1],
        ]
    )


_EYE5_FLAT = np.eye(5).ravel()
_F_FLAT = np.array([2, 3, 4, 7, 8, 9, 14])  # flat indices of the unicycle Jacobian's entries besides I
_Q_FLAT = np.array([0, 1, 5, 6, 3, 15, 8, 16, 18, 12, 14, 22, 24])  # flat indices of the non-zero Q entries


def unicycle_predict_batch(
    x: np.ndarray, dt_s, accel_psd_m2ps3: float, yaw_accel_psd_rad2ps3: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`unicycle_motion`, :func:`unicycle_jacobian` and :func:`unicycle_process_noise` of N states at once.

    Returns f(x) (N, 5), F (N, 5, 5) and Q (N, 5, 5) for states ``x`` (N, 5) and one ``dt_s`` or one per state, with
    the same numbers as the single-state functions (the same scalar arithmetic, one turn-term evaluation per state).
    For a handful of states scalar Python beats numpy's masked array form, whose per-call overhead dominates.
    """
    x = np.asarray(x, dtype=float).reshape(-1, 5)
    n = len(x)
    dts = [float(dt_s)] * n if np.ndim(dt_s) == 0 else np.asarray(dt_s, dtype=float).tolist()
    qa, qy = accel_psd_m2ps3, yaw_accel_psd_rad2ps3
    rows = []  # per state: f(x) (5), the Jacobian entries at _F_FLAT (7), the Q entries at _Q_FLAT (13)
    for (px, py, theta, v, omega), dt in zip(x.tolist(), dts, strict=True):
        s, c, ds, dc = _turn_terms_scalar(omega * dt)
        cos_t, sin_t = math.cos(theta), math.sin(theta)
        a = cos_t * s - sin_t * c
        b = sin_t * s + cos_t * c
        vdt, vdt2 = v * dt, v * dt**2
        a3, a2, y2 = qa * dt**3 / 3.0, qa * dt**2 / 2.0, qy * dt**2 / 2.0
        pxy = a3 * (cos_t * sin_t)
        rows.append(
            [px + vdt * a, py + vdt * b, (theta + omega * dt + math.pi) % (2.0 * math.pi) - math.pi, v, omega]
            + [
                -vdt * b,
                dt * a,
                vdt2 * (cos_t * ds - sin_t * dc),
                vdt * a,
                dt * b,
                vdt2 * (sin_t * ds + cos_t * dc),
                dt,
            ]
            + [a3 * (cos_t * cos_t), pxy, pxy, a3 * (sin_t * sin_t), a2 * cos_t, a2 * cos_t, a2 * sin_t, a2 * sin_t]
            + [qa * dt, qy * dt**3 / 3.0, y2, y2, qy * dt]
        )
    vals = np.array(rows).reshape(n, 25)
    f = np.empty((n, 25))
    f[:] = _EYE5_FLAT
    f[:, _F_FLAT] = vals[:, 5:12]
    q = np.zeros((n, 25))
    q[:, _Q_FLAT] = vals[:, 12:]
    return vals[:, :5], f.reshape(n, 5, 5), q.reshape(n, 5, 5)


def unicycle_process_noise_rows(
    theta: np.ndarray, dt_s, qa: np.ndarray, qy: np.ndarray, heading_cos_sin=None
) -> np.ndarray:
    """:func:`unicycle_process_noise` (U, 5, 5) of U rows with their own heading, dt and PSDs.

    ``dt_s``: one dt for all rows or one per row (U,); ``heading_cos_sin``: (cos, sin) of the headings when known.

    Written with the same products in the same order, and the powers of dt and the cos / sin of the heading taken
    in scalar Python as there (numpy's ``dt**3`` rounds differently), so every entry is the per-track filter's.
    """
    if np.ndim(dt_s) == 0:
        dt2, dt3 = float(dt_s) ** 2, float(dt_s) ** 3
    else:
        dts, inverse = np.unique(dt_s, return_inverse=True)
        dt2 = np.array([dt**2 for dt in dts.tolist()])[inverse]
        dt3 = np.array([dt**3 for dt in dts.tolist()])[inverse]
    ux, uy = cos_sin(theta) if heading_cos_sin is None else heading_cos_sin
    a3, a2, y2 = qa * dt3 / 3.0, qa * dt2 / 2.0, qy * dt2 / 2.0
    q = np.zeros((len(theta), 5, 5))
    q[:, 0, 0], q[:, 1, 1] = a3 * (ux * ux), a3 * (uy * uy)
    q[:, 0, 1] = q[:, 1, 0] = a3 * (ux * uy)
    q[:, 0, 3] = q[:, 3, 0] = a2 * ux
    q[:, 1, 3] = q[:, 3, 1] = a2 * uy
    q[:, 3, 3] = qa * dt_s
    q[:, 2, 2] = qy * dt3 / 3.0
    q[:, 2, 4] = q[:, 4, 2] = y2
    q[:, 4, 4] = qy * dt_s
    return q


def cos_sin(angle_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cos and sin of each angle from ``math`` (the per-track filter's functions, whatever numpy's SIMD does)."""
    values = [(math.cos(a), math.sin(a)) for a in angle_rad.tolist()]
    both = np.array(values).reshape(len(values), 2)
    return both[:, 0], both[:, 1]


# --------------------------------------------------------------------------------------------------------------
# Dispatch on the model name
# --------------------------------------------------------------------------------------------------------------


def motion(model: str, x: np.ndarray, dt_s: float) -> np.ndarray:
    """Propagate state(s) ``x`` of ``model`` by ``dt_s`` [s] (noise-free)."""
    return cv_motion(x, dt_s) if check_model(model) == "cv" else unicycle_motion(x, dt_s)


def motion_jacobian(model: str, x: np.ndarray, dt_s: float) -> np.ndarray:
    """Jacobian of :func:`motion` at one state ``x``."""
    return cv_transition(dt_s) if check_model(model) == "cv" else unicycle_jacobian(x, dt_s)


def process_noise(
    model: str, x: np.ndarray, dt_s: float, accel_psd_m2ps3: float, yaw_accel_psd_rad2ps3: float = 0.0
) -> np.ndarray:
    """Process noise Q of ``model`` over ``dt_s`` (``yaw_accel_psd_rad2ps3`` is used by the unicycle only)."""
    if check_model(model) == "cv":
        return cv_process_noise(dt_s, accel_psd_m2ps3)
    return unicycle_process_noise(x, dt_s, accel_psd_m2ps3, yaw_accel_psd_rad2ps3)


# --------------------------------------------------------------------------------------------------------------
# Conversions between the two state spaces
# --------------------------------------------------------------------------------------------------------------


def unicycle_to_cv(x: np.ndarray) -> np.ndarray:
    """Map a unicycle state [x, y, theta, v, omega] to [x, y, vx, vy] = [x, y, v cos(theta), v sin(theta)]."""
    return np.array([x[0], x[1], x[3] * np.cos(x[2]), x[3] * np.sin(x[2])])


def unicycle_to_cv_jacobian(x: np.ndarray) -> np.ndarray:
    """Jacobian (4, 5) of :func:`unicycle_to_cv`.

    ::

        J = | 1 0  0               0           0 |
            | 0 1  0               0           0 |
            | 0 0 -v sin(theta)    cos(theta)  0 |
            | 0 0  v cos(theta)    sin(theta)  0 |
    """
    theta, v = float(x[2]), float(x[3])
    j = np.zeros((4, 5))
    j[0, 0] = j[1, 1] = 1.0
    j[2, 2], j[2, 3] = -v * np.sin(theta), np.cos(theta)
    j[3, 2], j[3, 3] = v * np.cos(theta), np.sin(theta)
    return j


def to_position_velocity(model: str, x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position (2,), velocity (2,) and the (4, 4) covariance of [x, y, vx, vy] of a state of either model.

    For the unicycle the covariance is first-order: P_cv = J P J^T with J = :func:`unicycle_to_cv_jacobian`.
    """
    x = np.asarray(x, dtype=float).ravel()
    p = np.asarray(p, dtype=float)
    if check_model(model) == "cv":
        x4, p4 = x.copy(), p.copy()
    else:
        j = unicycle_to_cv_jacobian(x)
        x4, p4 = unicycle_to_cv(x), j @ p @ j.T
    p4 = 0.5 * (p4 + p4.T)
    return x4[:2], x4[2:], p4


def cv_to_unicycle_jacobian(x4: np.ndarray) -> np.ndarray:
    """Jacobian (4, 4) of [x, y, vx, vy] -> [x, y, theta, v] with theta = atan2(vy, vx), v = |(vx, vy)|.

    ::

        J = | 1 0  0          0         |
            | 0 1  0          0         |
            | 0 0 -vy / v^2   vx / v^2  |
            | 0 0  vx / v     vy / v    |

    At v = 0 the heading is undefined; its row is zero there and v takes the direction theta = 0.
    """
    vx, vy = float(x4[2]), float(x4[3])
    speed2 = vx * vx + vy * vy
    j = np.zeros((4, 4))
    j[0, 0] = j[1, 1] = 1.0
    if speed2 > 0.0:
        speed = np.sqrt(speed2)
        j[2, 2], j[2, 3] = -vy / speed2, vx / speed2
        j[3, 2], j[3, 3] = vx / speed, vy / speed
    else:
        j[3, 2] = 1.0
    return j


def cv_to_unicycle(x4: np.ndarray, p4: np.ndarray, yaw_rate_sigma_radps: float) -> tuple[np.ndarray, np.ndarray]:
    """Convert a CV state and covariance to a unicycle one with omega = 0 (how a unicycle track is started).

    Mean: theta = atan2(vy, vx), v = |(vx, vy)|, omega = 0; covariance J P J^T (J from
    :func:`cv_to_unicycle_jacobian`) with omega independent of variance ``yaw_rate_sigma_radps``^2. A slow target
    has an ill-defined heading: its variance is capped at pi^2 by scaling the heading row and column (a congruence,
    so the covariance stays positive semi-definite).
    """
    x4 = np.asarray(x4, dtype=float).ravel()
    j = cv_to_unicycle_jacobian(x4)
    p_polar = j @ np.asarray(p4, dtype=float) @ j.T
    var_theta = p_polar[2, 2]
    if var_theta > MAX_HEADING_VAR_RAD2 or var_theta == 0.0:
        scale = np.ones(4)
        scale[2] = np.sqrt(MAX_HEADING_VAR_RAD2 / var_theta) if var_theta > 0.0 else 0.0
        p_polar = p_polar * np.outer(scale, scale)
        if var_theta == 0.0:
            p_polar[2, 2] = MAX_HEADING_VAR_RAD2
    x5 = np.array([x4[0], x4[1], np.arctan2(x4[3], x4[2]), np.hypot(x4[2], x4[3]), 0.0])
    p5 = np.zeros((5, 5))
    p5[:4, :4] = 0.5 * (p_polar + p_polar.T)
    p5[4, 4] = yaw_rate_sigma_radps**2
    return x5, p5
