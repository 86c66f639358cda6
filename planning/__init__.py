"""Planning: global paths, MPC and baselines behind one planner interface (pure numpy/casadi)."""
