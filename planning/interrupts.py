"""Ctrl-C deferred to a safe point: the episode loop between ticks, the outputs while they are written, a solver call.

A C++ solver that checks for interrupts (CasADi's IPOPT interface) catches the ``KeyboardInterrupt`` Python's
default handler raises inside it and returns a failed solve instead, so the run would go on; FATROP's does not
stop at all. Within :func:`deferred_interrupts` a Ctrl-C is only counted, and the caller raises at its own
safe point.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


class InterruptFlag:
    """Whether a Ctrl-C arrived while interrupts were deferred (see :func:`deferred_interrupts`)."""

    def __init__(self) -> None:
        """No interrupt yet."""
        self.count = 0

    def __bool__(self) -> bool:
        """True once a Ctrl-C arrived."""
        return self.count > 0


@contextlib.contextmanager
def deferred_interrupts(raise_at: int | None = None) -> Iterator[InterruptFlag]:
    """Within the block a Ctrl-C (SIGINT) is counted in the yielded flag instead of raising ``KeyboardInterrupt``.

    Used while the outputs are finished, so a second Ctrl-C cannot cut ``episode.json`` short; around the
    episode loop, which checks the flag between ticks; and around each MPC solve, which raises after the solver
    returns (a Ctrl-C inside a solver would otherwise be swallowed by it). With ``raise_at`` the Ctrl-C of that
    count raises at once (a second press when one tick hangs). The block runs as it is outside the main thread
    (where Python delivers no signals) and where SIGINT has a handler other than Python's default: a process that
    ignores Ctrl-C (a pool worker whose parent handles it) or handles it its own way keeps doing so, and so does
    an enclosing block (the episode loop's flag counts a Ctrl-C inside one of its solves).
    """
    flag = InterruptFlag()
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield flag
        return

    def remember(signum, frame) -> None:  # noqa: ARG001 - the signal handler's signature
        flag.count += 1
        if raise_at is not None and flag.count >= raise_at:
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, remember)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)
