"""Obstacle tracking: motion models, EKF tracker, R estimators, SDAE/DAE, metrics (pure numpy/torch)."""

#: The estimator of the shipped scenarios, ``sdaenav run`` and ``sdaenav track``, sweeps and the benchmarks' default
#: rows: the SDAE R with a bank of constant-velocity filters over the process noise q per track
#: (``estimation.registry``: ``sdae`` with ``adaptive_q="bank"``, ``estimation.q_bank``), whose predicted paths
#: take the mixture's mean with the covariance of the bank's q0 member (``adaptive_q_predictions =
#: "nominal-member"``). Over the tracking benchmark's cells it is the closest CV tracker to the hindsight limit
#: (1.205 x, against 1.288 for the whiteness-adapted ``sdae-aq`` and 1.352 for ``sdae``) and ahead of every classical
#: adaptive peer; in closed loop it plans as ``sdae-aq`` does within the loop's noise on unreported seeds (README,
#: "Which tracker is the default"). ``sdae`` stays the paper's SDAE-EKF (fixed process noise). Here, not in the
#: registry, so the command line reads it without numpy.
DEFAULT_ESTIMATOR = "sdae-bank"
#: The estimator ``sdaenav track`` runs unless told: the same as the episodes' since the bank's predictions were made
#: safe for the planner (session 15); kept as its own name for code that imports it.
DEFAULT_TRACK_ESTIMATOR = DEFAULT_ESTIMATOR
