"""Obstacle tracking: motion models, EKF tracker, R estimators, SDAE/DAE, metrics (pure numpy/torch)."""

#: The estimator of the shipped scenarios, ``sdaenav run`` and ``sdaenav track``, sweeps and the benchmarks' default
#: rows: the SDAE R with a bank of filters over the scale of the process noise q per track (constant-velocity
#: filters, or unicycle EKFs with ``motion_model="unicycle"``; ``estimation.registry``: ``sdae`` with
#: ``adaptive_q="bank"``, ``estimation.q_bank``), whose predicted paths take the mixture's mean with the covariance
#: of the bank's q0 member (``adaptive_q_predictions = "nominal-member"``), and whose members update with Huber's
#: robust weight (``robust_update = "huber"``) and assume white or AR(1) measurement noise of lag-1 correlation
#: -0.4 or 0.7 (``q_bank_noise_correlations``). Over the tracking benchmark's cells it is the closest tracker to the
#: hindsight limit (1.068 x on 2026-12-24, against 1.201 for the IMM with the SDAE R, 1.287 for the
#: whiteness-adapted ``sdae-aq`` and 1.347 for ``sdae``) and ahead of every
#: classical adaptive peer; in closed loop it plans as ``sdae-aq`` does within the loop's noise on unreported seeds
#: (README, "Which tracker is the default"). ``sdae`` stays the paper's SDAE-EKF (fixed process noise). Here, not in the
#: registry, so the command line reads it without numpy.
DEFAULT_ESTIMATOR = "sdae-bank"
#: The estimator ``sdaenav track`` runs unless told: the same as the episodes' since the bank's predictions were made
#: safe for the planner (session 15); kept as its own name for code that imports it.
DEFAULT_TRACK_ESTIMATOR = DEFAULT_ESTIMATOR
