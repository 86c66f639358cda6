"""Simulation: MJCF world assembly, dm_control environment, sensing, episodes, recording and the CLI."""
