"""Benchmarks of the checkout: scripts that print their figures, and the harnesses ``sdaenav bench`` runs.

Not part of the installed library (``pyproject.toml`` installs ``sim``, ``estimation`` and ``planning``): the
benchmark code lives beside the tests, in the repository. ``sim.checkout.benchmark_module`` imports a harness from
here for the CLI and the sweep workers.
"""
