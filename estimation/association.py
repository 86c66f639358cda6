"""Data association of the tracker: chi-square gating and global-nearest-neighbour assignment.

Each track-detection pair is gated with a chi-square test on the Mahalanobis distance d^2 = y^T S^-1 y,
y = z - H x^-, S = H P^- H^T + R (R: the track's last R), threshold chi2.ppf(p, 2) (:func:`gate_threshold`);
the pairs inside the gate are assigned by ``scipy.optimize.linear_sum_assignment`` on the negative log-likelihood
d^2 + ln det S. Everything is computed on stacked priors (tracks x detections arrays).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.special import chdtri  # chi2 quantiles without importing scipy.stats (~0.5 s)

OUT_OF_GATE_COST = 1e9  # assignment cost of a pair outside the gate (finite: linear_sum_assignment needs it)


def gate_threshold(probability: float) -> float:
    """The chi-square (2 dof) quantile d^2 at ``probability``: chi2.ppf(p, 2)."""
    return float(chdtri(2, 1.0 - probability))


def _stacked_gate_costs(z_pred: np.ndarray, s_mat: np.ndarray, detections: np.ndarray, gate_d2: float) -> np.ndarray:
    """(T, M) negative log-likelihood costs of T tracks and M detections; pairs outside the gate: OUT_OF_GATE_COST.

    From stacked z_pred (T, 2) and S = H P H^T + R (T, 2, 2): d2_ij = y_ij^T S_i^-1 y_ij with y_ij = z_j - z_pred_i
    and the closed-form 2x2 inverse, cost d2_ij + ln det S_i; computed as (M, T) on per-track vectors, transposed.
    """
    a, b, c, d = s_mat.reshape(-1, 4).T.copy()  # S = [[a, b], [c, d]] per track, (T,) each
    det = a * d - b * c
    y0 = detections[:, 0, None] - z_pred[:, 0]  # (M, T)
    y1 = detections[:, 1, None] - z_pred[:, 1]
    d2 = (y0 * y0 * d - y0 * y1 * (b + c) + y1 * y1 * a) / det
    return np.where(d2 <= gate_d2, d2 + np.log(det), OUT_OF_GATE_COST).T


def associate(
    z_pred: np.ndarray, s_mat: np.ndarray, detections: np.ndarray, gate_d2: float
) -> tuple[list[tuple[int, int]], list[int]]:
    """Gate and assign (GNN) T tracks at priors z_pred (T, 2), S (T, 2, 2) and M detections (M, 2).

    Returns (track index, detection index) pairs and the unassigned detection indices (see
    :func:`_stacked_gate_costs`).
    """
    if len(z_pred) == 0 or len(detections) == 0:
        return [], list(range(len(detections)))
    costs = _stacked_gate_costs(z_pred, s_mat, detections, gate_d2)
    rows, cols = linear_sum_assignment(costs)
    inside = (costs[rows, cols] < OUT_OF_GATE_COST).tolist()
    pairs = [(i, j) for i, j, ok in zip(rows.tolist(), cols.tolist(), inside, strict=True) if ok]
    used = {j for _, j in pairs}
    return pairs, [j for j in range(len(detections)) if j not in used]


def _finite_detections(detections_m) -> np.ndarray:
    """Detections as an (M, 2) float array with every non-finite row dropped."""
    det = np.array(detections_m, dtype=float).reshape(-1, 2)
    finite = np.isfinite(det)
    return det if finite.all() else det[finite.all(axis=1)]
