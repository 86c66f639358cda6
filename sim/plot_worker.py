"""``episode.png`` drawn by a helper process that imports matplotlib while the episode runs.

Importing matplotlib costs about 0.4 s, and ``sdaenav run`` pays it after the episode, in front of the user, only
to draw one picture (issue 7's start-up bar: the whole process at most 2 s longer than its episode). A
:class:`PictureWorker` starts ``python -m sim.plot_worker`` beside the episode: the child imports
:mod:`sim.plots` and matplotlib on a core the episode does not use, then waits. When the episode ends the parent
sends it the ticks, and the child draws with the same :func:`sim.plots.plot_episode` (the same bytes as drawing
in-process, tested) and exits; the parent waits for it, so the file is there when the command returns.

The child is in a session of its own (the terminal's Ctrl-C reaches only the parent, which kills the child when it
gives up on the picture) and ends at end of input, so a parent that dies never leaves it behind. Anything that goes
wrong in the child (it could not start, crashed, or failed to draw) makes :meth:`PictureWorker.draw` return
``False`` with the reason, and the episode draws the picture itself.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

#: the project root, ahead of anything else on the child's path: it draws with this very code
_ROOT = str(Path(__file__).resolve().parent.parent)
#: the child's command line
COMMAND = (sys.executable, "-m", "sim.plot_worker")
#: how long the episode waits for its picture before drawing it itself [s] (a first matplotlib import that builds
#: its font cache takes seconds; a drawing takes about 0.3 s)
DRAW_TIMEOUT_S = 300.0


class PictureWorker:
    """One helper process that draws one episode's picture (start it early, :meth:`draw` once, then :meth:`close`)."""

    def __init__(self) -> None:
        """Start the child (it imports matplotlib at once); a failure to start leaves :attr:`error` set."""
        self.error: str | None = None
        self._proc: subprocess.Popen | None = None
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([_ROOT, *filter(None, [env.get("PYTHONPATH")])])
        try:
            self._proc = subprocess.Popen(
                list(COMMAND), stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE, env=env, start_new_session=True,
            )  # fmt: skip
        except OSError as exc:
            self.error = f"could not start the picture process: {exc}"

    def draw(self, ticks: list, scenario: Any, status: str, path: Path, robot_radius_m: float) -> bool:
        """Have the child write the picture to ``path``; ``True`` once it has, ``False`` (see :attr:`error`) if not.

        Any exception here (a Ctrl-C while waiting above all) kills the child first, so nothing writes ``path``
        after the caller has cleaned it up.
        """
        if self._proc is None:
            self.error = self.error or "the picture process was closed"
            return False
        payload = pickle.dumps((ticks, scenario, status, str(path), robot_radius_m), protocol=pickle.HIGHEST_PROTOCOL)
        try:
            _, err = self._proc.communicate(payload, timeout=DRAW_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.close()
            self.error = f"the picture process took longer than {DRAW_TIMEOUT_S:g} s"
            return False
        except BaseException:
            self.close()
            raise
        if self._proc.returncode == 0:
            return True
        lines = (err or b"").decode(errors="replace").strip().splitlines()
        last = lines[-1] if lines else "no message"
        self.error = f"the picture process failed (exit {self._proc.returncode}): {last}"
        return False

    def close(self) -> None:
        """End the child if it still runs (the picture is not wanted, or drawing it was given up)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.kill()
        for pipe in (proc.stdin, proc.stderr):
            try:
                pipe.close()
            except OSError:  # unwritten input of a killed child
                pass
        proc.wait()  # reap it


def main() -> int:
    """The child: import the drawing code, read one pickled picture request from stdin, draw it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what a Ctrl-C means
    # what plot_episode imports, paid here while the episode runs
    from matplotlib import figure, patches  # noqa: F401
    from matplotlib.backends import backend_agg  # noqa: F401

    from sim.plots import plot_episode

    data = sys.stdin.buffer.read()
    if not data:  # the parent closed the pipe without a request: no picture is wanted
        return 0
    ticks, scenario, status, path, robot_radius_m = pickle.loads(data)  # noqa: S301 (our own parent's data)
    plot_episode(ticks, scenario, status, Path(path), robot_radius_m)
    return 0


if __name__ == "__main__":
    sys.exit(main())
