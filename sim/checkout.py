"""The repository checkout beside the installed packages: where ``sdaenav bench`` finds the benchmark harnesses.

The benchmark harnesses (``benchmarks/tracking_harness.py``) are not part of the installed library; they live in
the repository's ``benchmarks/`` folder, beside the tests. The CLI and the sweep workers (local processes or Ray
workers on the same file system) import them through :func:`benchmark_module`, which puts the checkout on
``sys.path`` when the package was installed in editable mode (``pip install -e .``, what ``make setup`` does).
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

#: the checkout holding this package (``sim/`` sits at its top level in an editable install)
CHECKOUT = Path(__file__).resolve().parents[1]


def benchmark_module(name: str) -> ModuleType:
    """``benchmarks.<name>`` of the checkout; ``RuntimeError`` (one line: what to do) when there is no checkout."""
    module = f"benchmarks.{name}"
    if module in sys.modules:
        return sys.modules[module]
    if not (CHECKOUT / "benchmarks" / f"{name}.py").is_file():
        raise RuntimeError(f"the benchmark harness {module} is not installed with the package: it lives in the "
                           "repository's benchmarks/ folder; run from a checkout (pip install -e .)")  # fmt: skip
    if str(CHECKOUT) not in sys.path:
        sys.path.insert(0, str(CHECKOUT))
    return importlib.import_module(module)
