"""Obstacle tracking: motion models, EKF tracker, R estimators, SDAE/DAE, metrics (pure numpy/torch)."""
