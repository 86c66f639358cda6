"""Obstacle tracking: motion models, EKF tracker, R estimators, SDAE/DAE, metrics (pure numpy/torch)."""

#: The estimator of the shipped scenarios, ``sdaenav track``, sweeps and the benchmarks' default rows: the SDAE R
#: with adaptive process noise (``estimation.registry``: ``sdae`` with ``adaptive_q="whiteness"``). Over the
#: tracking benchmark's cells it is 5 % closer to the hindsight limit than ``sdae`` and ahead of every classical
#: adaptive peer; in closed loop the two plan alike within the loop's noise on unreported seeds (README, "Which
#: tracker is the default"). ``sdae`` stays the paper's SDAE-EKF (fixed process noise). Here, not in the registry,
#: so the command line reads it without numpy.
DEFAULT_ESTIMATOR = "sdae-aq"
#: The estimator ``sdaenav track`` runs unless told: the SDAE R with a bank of filters over q per track
#: (``adaptive_q="bank"``). It is the best tracker of the tracking benchmark's CV filters (1.205 x the hindsight limit
#: against 1.288), but in closed loop the planner did worse with it (README, "Which tracker is the default"), so
#: episodes keep ``DEFAULT_ESTIMATOR``.
DEFAULT_TRACK_ESTIMATOR = "sdae-bank"
