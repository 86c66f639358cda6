"""A gauge of the machine's momentary speed, printed beside timings that move with it.

These machines are shared: the same code's timings move by about 2x within a session. A bare Python loop of
5e6 additions printed before and after a timing says which kind of moment it was (on this project's machine
0.29-0.46 s at quick moments, 0.8-1.3 s at slow ones); the README's Speed figures quote it.
"""

from __future__ import annotations

import time

GAUGE_ADDITIONS = 5_000_000


def bare_loop_s(n: int = GAUGE_ADDITIONS) -> float:
    """Wall time [s] of a bare Python loop of ``n`` additions (the machine's momentary speed)."""
    t = time.perf_counter()
    total = 0
    for i in range(n):
        total += i
    return time.perf_counter() - t


def gauge_line(label: str = "machine") -> str:
    """One line for a benchmark's output: the bare loop's time now."""
    return f"{label}: a bare loop of {GAUGE_ADDITIONS:,} additions takes {bare_loop_s():.2f} s (the machine's speed)"
