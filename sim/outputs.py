"""Episode outputs in ``--out DIR``: ``robot.csv``, ``obstacles.csv`` and ``episode.json`` (tidy, documented).

Columns (also in the README):

``robot.csv``, one row per control tick:
``t,x,y,theta,v,omega,goal_dist,min_clearance,cmd_v,cmd_omega,planner_status,replanned,estimator_ms,planner_ms``:

- ``t`` [s] simulation time; ``x``, ``y`` [m], ``theta`` [rad] robot pose; ``v`` [m/s], ``omega`` [rad/s] measured
  forward speed and turn rate; ``goal_dist`` [m] robot centre to goal;
- ``min_clearance`` [m] smallest footprint-to-obstacle-or-wall gap over the physics steps since the previous
  tick (< 0: contact);
- ``cmd_v`` [m/s], ``cmd_omega`` [rad/s] the planner's command at this tick; ``planner_status`` its status word
  (``ok``, ``fallback``, ``reached``, ``waiting``); ``replanned`` 1 where the planner changed its global path, else 0;
- ``estimator_ms``, ``planner_ms`` [ms] wall time of the estimator and the planner (last, as they differ from run
  to run while everything before them is reproducible).

``obstacles.csv``, one row per moving obstacle per tick:
``t,id,true_x,true_y,det_x,det_y,est_x,est_y,est_vx,est_vy,P_xx,P_xy,P_yy,R_xx,R_yy``; the detection and
estimate columns are empty where the obstacle was not detected or not tracked, R where the estimator sets none.

``episode.json``: the scenario as run, seed, estimator, planner, ``status`` (``reached``, ``collision``, ``timeout``,
``physics_diverged`` or ``interrupted``, then also ``interrupted_during``: ``start-up``, ``loop``, ``closing`` or
``picture``), the metrics (``ticks`` counts the rows of ``robot.csv``) and ``outputs``, the files of
:data:`EPISODE_OUTPUTS` this run wrote (a re-run first removes those an earlier run left, see
:func:`clear_stale_outputs`).

Interruptions and faults: the CSVs hold whole ticks only (each tick's rows are written and flushed together, and
on close the files are cut back to the last whole tick); ``episode.json`` and the picture are written to a
temporary file and renamed, so a killed process leaves either the old file, the new one, or none, never half
of one. A Ctrl-C while the outputs are being finished is remembered
(:func:`planning.interrupts.deferred_interrupts`), not raised.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import IO, Any

import numpy as np

from sim.records import TickRecord

ROBOT_COLUMNS = (
    "t", "x", "y", "theta", "v", "omega", "goal_dist", "min_clearance", "cmd_v", "cmd_omega", "planner_status",
    "replanned", "estimator_ms", "planner_ms",
)  # fmt: skip
OBSTACLE_COLUMNS = (
    "t", "id", "true_x", "true_y", "det_x", "det_y", "est_x", "est_y", "est_vx", "est_vy",
    "P_xx", "P_xy", "P_yy", "R_xx", "R_yy",
)  # fmt: skip
#: every file an episode may write into its output folder (the only ones it lists or clears as its own)
EPISODE_OUTPUTS = ("episode.json", "robot.csv", "obstacles.csv", "episode.png", "recording.rrd")
TEMP_SUFFIX = ".part"  # a file being written ends in this until it is renamed into place


class OutputPathError(ValueError):
    """An output path that cannot be written (its message names the path and why)."""


def check_output_dir(path: str | Path) -> Path:
    """Create the folder ``path`` (and parents) and check that a file can be written in it, before any work."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputPathError(f"{p}: exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".sdaenav-write-test-{os.getpid()}{TEMP_SUFFIX}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise OutputPathError(f"{p}: cannot write there ({exc.strerror or exc})") from None
    return p


def check_output_file(path: str | Path) -> Path:
    """Check that the file ``path`` can be written (its folder is created), before any work."""
    p = Path(path)
    if p.is_dir():
        raise OutputPathError(f"{p}: is a directory, expected a file name")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputPathError(f"{p}: exists and is not writable")
    check_output_dir(p.parent)
    return p


def clear_stale_outputs(out_dir: str | Path) -> list[str]:
    """Remove the episode outputs (and half-written temporaries) an earlier run left in ``out_dir``; their names."""
    p = Path(out_dir)
    if not p.is_dir():
        return []
    stale = [p / name for name in EPISODE_OUTPUTS if (p / name).is_file()]
    stale += sorted(f for f in p.glob(f"*{TEMP_SUFFIX}*") if f.is_file())
    for f in stale:
        f.unlink()
    return [f.name for f in stale]


def outputs_present(out_dir: str | Path) -> list[str]:
    """The episode outputs that exist in ``out_dir`` (other files there are not this run's)."""
    p = Path(out_dir)
    return [name for name in EPISODE_OUTPUTS if (p / name).is_file()]


def temporary_path(path: Path) -> Path:
    """Where ``path`` is written before the rename: same folder and suffix (so writers that read it still work)."""
    return path.with_name(f"{path.stem}{TEMP_SUFFIX}{path.suffix}")


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write; on success rename it to ``path``, on any exception delete it."""
    final = Path(path)
    tmp = temporary_path(final)
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` by write-then-rename (a reader never sees half a file)."""
    with atomic_output(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def _fmt(value: float | None) -> str:
    """Fixed, platform-independent text for a number (empty for missing)."""
    if value is None or not math.isfinite(value):
        return ""
    return f"{value:.6g}"


class EpisodeWriter:
    """Streams the per-tick CSV files (whole ticks only) and writes ``episode.json`` by write-then-rename.

    Attributes:
        out_dir: the output folder.
        ticks_written: ticks whose rows are complete in both CSV files.
    """

    def __init__(self, out_dir: Path) -> None:
        """Create ``out_dir`` and open both CSV files with their header rows."""
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._robot_f: IO[bytes] = open(self.out_dir / "robot.csv", "wb")  # noqa: SIM115
        self._obs_f: IO[bytes] = open(self.out_dir / "obstacles.csv", "wb")  # noqa: SIM115
        self._buf = io.StringIO()
        self._csv = csv.writer(self._buf, lineterminator="\n")
        self._robot_bytes = self._write(self._robot_f, [ROBOT_COLUMNS])
        self._obs_bytes = self._write(self._obs_f, [OBSTACLE_COLUMNS])
        self.ticks_written = 0

    def _write(self, f: IO[bytes], rows: list) -> int:
        """Write ``rows`` as CSV text in one call and flush; the number of bytes written."""
        self._buf.seek(0)
        self._buf.truncate()
        self._csv.writerows(rows)
        data = self._buf.getvalue().encode("utf-8")
        f.write(data)
        f.flush()
        return len(data)

    def write_tick(self, rec: TickRecord) -> None:
        """Append the rows of one tick; it counts as written only once both files have it."""
        x, y, th = rec.pose
        state = [_fmt(v) for v in (rec.t_s, x, y, th, rec.v_mps, rec.omega_radps, rec.goal_dist_m, rec.min_clearance_m,
                                   rec.command[0], rec.command[1])]  # fmt: skip
        plan = [rec.planner_status, "1" if rec.replanned else "0"]
        robot_row = [*state, *plan, _fmt(rec.estimator_ms), _fmt(rec.planner_ms)]
        det_idx = rec.obstacle_detection
        obs_rows = []
        for k, oid in enumerate(rec.obstacle_ids):
            det = rec.detections_m[det_idx[k]] if det_idx[k] >= 0 else (None, None)
            tr = rec.obstacle_tracks[k]
            est = [None] * 9
            if tr is not None:
                p = tr.covariance
                r = tr.measurement_cov
                est = [*tr.position_m, *tr.velocity_mps, p[0, 0], p[0, 1], p[1, 1]]
                est += [r[0, 0], r[1, 1]] if r is not None else [None, None]
            obs_rows.append(
                [_fmt(rec.t_s), str(int(oid)), _fmt(rec.obstacle_xy_m[k, 0]), _fmt(rec.obstacle_xy_m[k, 1]),
                 _fmt(det[0]), _fmt(det[1]), *[_fmt(v) for v in est]]
            )  # fmt: skip
        robot_bytes = self._robot_bytes + self._write(self._robot_f, [robot_row])
        obs_bytes = self._obs_bytes + self._write(self._obs_f, obs_rows)
        # one assignment commits the tick: an interrupt before it leaves bytes that close() cuts off
        self._robot_bytes, self._obs_bytes, self.ticks_written = robot_bytes, obs_bytes, self.ticks_written + 1

    def close(self) -> None:
        """Cut both CSV files back to the last whole tick, flush and close them (idempotent)."""
        for f, size in ((self._robot_f, self._robot_bytes), (self._obs_f, self._obs_bytes)):
            if not f.closed:
                f.flush()
                f.truncate(size)
                f.close()

    def write_summary(self, summary: dict[str, Any]) -> Path:
        """Write ``episode.json`` (see :func:`write_episode_summary`)."""
        return write_episode_summary(self.out_dir, summary)


def write_episode_summary(out_dir: str | Path, summary: dict[str, Any]) -> Path:
    """Write ``out_dir/episode.json`` (sorted keys, numbers rounded for stable text) by write-then-rename."""
    text = json.dumps(_jsonable(summary), indent=2, sort_keys=True) + "\n"
    return write_text_atomic(Path(out_dir) / "episode.json", text)


def _jsonable(obj: Any) -> Any:
    """Convert dataclasses, tuples, numpy scalars and arrays and non-finite floats into plain JSON values."""
    if hasattr(obj, "__dataclass_fields__"):
        return _jsonable(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic | np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, float):
        return round(obj, 9) if math.isfinite(obj) else None
    return obj
