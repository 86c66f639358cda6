"""The units of work of a sweep: one closed-loop episode, or one single-target tracking run.

A unit is a pure function of one flat, picklable settings dict (JSON values only): the same settings give the
same metrics in any process, on any backend. :func:`run_unit` runs one unit under a wall-clock time budget and
turns every fault (an exception, diverged physics, the budget running out) into a ``failed`` row with its error
text, so a sweep always gets one row per unit.

Episode settings (``kind = "episode"``):

* ``scenario``: a scenario file, or the name of one in ``scenarios/``; ``seed``: the episode seed.
* ``estimator`` / ``planner``: component names (a name other than the scenario's drops the scenario's settings of
  that component, as ``sdaenav run`` does); ``noise``: ``KIND:SIGMA`` (``white:0.05``, ``none``).
* ``stop_on_collision``: end at the first contact (default ``true``; the planning benchmark uses ``false``).
* ``record``: extra columns, a list of :data:`EPISODE_RECORDS` (``planner_ms``: per-tick planner times,
  ``paths``: robot and obstacle paths).
* any other key is a scenario field by its dotted TOML path: ``duration_s``, ``noise.sigma_m``,
  ``robot.max_speed_mps``, ``generator.num_obstacles``, ``planner.horizon_steps``, ``estimator.r_settings``, ...

Tracking settings (``kind = "tracking"``), the tracking benchmark's run (``benchmarks.tracking_harness``):
``experiment`` (``matched``, ``wrong-nominal``, ``drift``, ``consistency``, ``eth-ucy``, ``maneuver``,
``eth-ucy-0.4``), ``motion``, ``noise``
(a kind), ``sigma_m``, ``nominal_m`` (default: ``nominal_factor``, default 1, times ``sigma_m``), ``estimator``
(a row key: ``sdae``, ``fixed``, ``pf``, ...), ``seed`` (the ETH/UCY track index for ``eth-ucy``), and optionally
any field of :data:`TRACKING_BENCH_FIELDS` (``duration_s``, ``pf_particles``, ``eth_dir``, ...) and
``tracker.<field>`` of the filter: the same noisy data and the same numbers as the benchmark's cell. ``record =
["trace"]`` adds the per-step series (``trace_times_s``, ``trace_truth_m``, ``trace_x``, ``trace_P``, ``trace_R``,
``trace_true_sigma_m``) for plots.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import re
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from sim.checkout import benchmark_module

ERROR_TEXT_CHARS = 500  # error text kept in a failed row [characters]
BUDGET_REPEAT_S = 1.0  # after the budget, the alarm fires again this often until the unit gives up [s]
#: episode settings that are not scenario fields
EPISODE_KEYS = ("scenario", "seed", "estimator", "planner", "noise", "stop_on_collision", "record")
#: what an episode unit can record beyond its metrics (setting ``record``, a list): per-tick planner wall times
#: (``tick_planner_ms``) and the robot's and obstacles' paths (``path_robot_xy_m``, ``path_obstacles_xy_m``,
#: ``obstacle_radii_m``, ``first_contact_xy_m``)
EPISODE_RECORDS = ("planner_ms", "paths")
#: columns measured in wall-clock time: they differ between runs and machines, so equality checks and ``compare``
#: leave them out
TIMING_COLUMNS = (
    "wall_time_s", "unit_wall_s", "worker_overhead_s", "real_time_factor", "planner_ms_median", "planner_ms_p95",
    "planner_ms_max", "planner_total_s", "compute_total_s", "mean_planner_ms", "mean_estimator_ms", "finished_at",
    "worker", "unit_cpu_s",
)  # fmt: skip
TIMING_PATTERN = re.compile(r"(^|_)(ms|wall)(_|$)")  # planner_ms_p95, solve_ms_max, ...: measured in wall time


def is_timing_column(name: str) -> bool:
    """Whether a column is a wall-clock measurement (left out of equality checks and ``compare``)."""
    return name in TIMING_COLUMNS or TIMING_PATTERN.search(name) is not None


class UnitError(ValueError):
    """A unit's settings are wrong (an unknown field or name): raised before any unit runs."""


class TimeBudgetExceeded(BaseException):  # noqa: N818 - reads as the event it is, like KeyboardInterrupt
    """The unit ran past its wall-clock budget.

    A ``BaseException``, so that a component's ``except Exception`` (a solver's fallback) cannot swallow it.
    """


# --------------------------------------------------------------------------------------------------------------
# Episode units
# --------------------------------------------------------------------------------------------------------------


def scenario_file(name: str, spec_dir: Path | None = None) -> Path:
    """A scenario given as a path (absolute, relative to the spec's folder, or to the cwd) or as a shipped name."""
    from sim.config import find_scenario
    from sim.scenario import ScenarioError

    try:
        return find_scenario(name, spec_dir)
    except ScenarioError as exc:
        raise UnitError(str(exc)) from None


def episode_scenario(settings: dict[str, Any]):
    """The scenario an episode unit runs: file, component names, noise and field overrides, generator expanded."""
    from sim.config import resolve_scenario

    overrides = {k: v for k, v in settings.items() if k not in EPISODE_KEYS}
    scenario, _ = resolve_scenario(
        settings["scenario"], int(settings["seed"]), estimator=settings.get("estimator"),
        planner=settings.get("planner"), noise=None if settings.get("noise") is None else str(settings["noise"]),
        overrides=overrides,
    )  # fmt: skip
    return scenario


def check_episode_settings(settings: dict[str, Any]) -> None:
    """Raise :class:`UnitError` naming the field when an episode unit cannot be built (checked before a sweep)."""
    from estimation.registry import estimator_names
    from planning.registry import planner_names
    from sim.scenario import ScenarioError

    for key in ("scenario", "seed"):
        if key not in settings:
            raise UnitError(f"episode unit: {key!r} is required")
    unknown = sorted(set(settings.get("record", ())) - set(EPISODE_RECORDS))
    if unknown:
        raise UnitError(f"record: unknown {unknown[0]!r}; expected some of: {', '.join(EPISODE_RECORDS)}")
    if not isinstance(settings["seed"], int) or settings["seed"] < 0:
        raise UnitError(f"seed: expected a non-negative integer, got {settings['seed']!r}")
    for key, names in (("estimator", estimator_names()), ("planner", planner_names())):
        name = settings.get(key)
        if name is not None and name not in names:
            raise UnitError(f"{key}: unknown {name!r}; expected one of: {', '.join(names)}")
    try:
        episode_scenario(settings)
    except (ScenarioError, ValueError) as exc:
        raise UnitError(str(exc)) from None


def episode_metrics_row(scenario, result) -> dict[str, Any]:
    """The metric columns of one episode (outcome, navigation, contact, planner, tracking, timing)."""
    m = result.metrics
    collided = bool(m.get("collided", False))
    columns = (
        "reached_goal", "time_to_goal_s", "path_length_m", "final_goal_dist_m", "min_clearance_m", "collisions",
        "first_collision_s", "time_in_contact_s", "fallbacks", "waiting_ticks", "replans", "tracking_rmse_m",
        "detections_per_tick", "ticks", "sim_time_s", "wall_time_s", "real_time_factor", "planner_ms_median",
        "planner_ms_p95", "planner_ms_max", "planner_total_s", "compute_total_s", "mean_planner_ms",
        "mean_estimator_ms",
    )  # fmt: skip
    row = {
        "outcome": result.status,
        "success": result.status == "reached" and not collided,
        "collided": collided,
        "timed_out": result.status == "timeout",
        "num_obstacles": len(scenario.moving_obstacles),
        "num_static": len(scenario.static_obstacles),
        "start_goal_dist_m": math.dist(scenario.robot.start, scenario.robot.goal),
        "scenario_duration_s": scenario.duration_s,
    }
    row |= {k: _json_number(m.get(k)) for k in columns}
    stats = m.get("planner_statistics") or {}
    row |= {f"planner_stat_{k}": _json_number(v) for k, v in sorted(stats.items()) if _is_scalar(v)}
    return row


def _is_scalar(value: Any) -> bool:
    return value is None or isinstance(value, bool | int | float | str) or hasattr(value, "item")


def _json_number(value: Any) -> Any:
    """Plain Python numbers (numpy scalars would not round-trip through JSON)."""
    if hasattr(value, "item"):
        return value.item()
    return value


def run_episode_unit(settings: dict[str, Any]) -> dict[str, Any]:
    """Run one closed-loop episode (no outputs, no recording); diverged physics raises ``RuntimeError``."""
    from sim.episode import EpisodeSettings, run_episode

    scenario = episode_scenario(settings)
    episode = EpisodeSettings(seed=int(settings["seed"]),
                              end_on_collision=bool(settings.get("stop_on_collision", True)))  # fmt: skip
    result = run_episode(scenario, episode)
    if result.status == "interrupted":  # Ctrl-C in this process: the sweep stops, the unit is not a result
        raise KeyboardInterrupt
    if result.status == "physics_diverged":
        t_s = result.ticks[-1].t_s if result.ticks else 0.0
        raise RuntimeError(f"episode ended {result.status} at t = {t_s:.2f} s")
    row = episode_metrics_row(scenario, result)
    record = settings.get("record", ())
    if "planner_ms" in record:
        row["tick_planner_ms"] = [float(r.planner_ms) for r in result.ticks]
    if "paths" in record:
        row |= episode_paths(result.ticks)
    return row


def episode_paths(ticks) -> dict[str, Any]:
    """The robot's path, the obstacles' true paths and radii, and where the robot was at its first contact."""
    first = next((r for r in ticks if r.min_clearance_m < 0.0), None)
    return {
        "path_robot_xy_m": [[float(r.pose[0]), float(r.pose[1])] for r in ticks],
        "path_obstacles_xy_m": [[[float(x), float(y)] for x, y in r.obstacle_xy_m] for r in ticks],
        "obstacle_radii_m": [float(v) for v in (ticks[0].obstacle_radii_m if ticks else [])],
        "first_contact_xy_m": None if first is None else [float(first.pose[0]), float(first.pose[1])],
    }


# --------------------------------------------------------------------------------------------------------------
# Tracking units
# --------------------------------------------------------------------------------------------------------------

TRACKING_KEYS = ("experiment", "motion", "noise", "sigma_m", "nominal_m", "nominal_factor", "estimator", "seed",
                 "record")  # fmt: skip
#: fields of ``benchmarks.tracking_harness.BenchmarkSettings`` a tracking unit may set (``tracker.<field>`` too)
TRACKING_BENCH_FIELDS = (
    "duration_s", "dt_s", "base_seed", "eth_dir", "eth_tracks", "eth_min_samples", "pf_particles", "drift_sigma_m",
    "drift_nominal_m", "matched_accel_psd_m2ps3", "matched_speed_sigma_mps", "eth_native_period_s",
    "hindsight_refine_evaluations",
)  # fmt: skip


def tracking_bench_settings(settings: dict[str, Any]):
    """The ``BenchmarkSettings`` of a tracking unit: the defaults with the unit's benchmark and tracker fields."""
    from dataclasses import fields, replace

    bt = benchmark_module("tracking_harness")

    tracker_names = {f.name for f in fields(bt.TrackerSettings)}
    changes: dict[str, Any] = {}
    tracker: dict[str, Any] = {}
    for key, value in settings.items():
        if key in TRACKING_KEYS:
            continue
        if key.startswith("tracker.") and key.removeprefix("tracker.") in tracker_names:
            tracker[key.removeprefix("tracker.")] = value
        elif key in TRACKING_BENCH_FIELDS:
            changes[key] = tuple(value) if isinstance(value, list) else value
        else:
            raise UnitError(f"tracking unit: unknown field {key!r}; expected some of: "
                            f"{', '.join(TRACKING_KEYS + TRACKING_BENCH_FIELDS)}, tracker.<field>")  # fmt: skip
    if "eth_dir" in changes:
        changes["eth_dir"] = Path(changes["eth_dir"])
    bench = bt.BenchmarkSettings(workers=1, **changes)
    return replace(bench, tracker=replace(bench.tracker, **tracker)) if tracker else bench


def _tracking_setup(settings: dict[str, Any]):
    """The benchmark settings, cell, row index and estimator row of a tracking unit."""
    bt = benchmark_module("tracking_harness")

    bench = tracking_bench_settings(settings)
    experiment, motion = settings["experiment"], settings["motion"]
    if experiment not in bt.EXPERIMENT_CODES or motion not in bt.MOTION_CODES:
        raise UnitError(f"tracking unit: unknown experiment {experiment!r} or motion {motion!r}")
    if settings["noise"] not in bt.NOISE_CODES:
        raise UnitError(f"tracking unit: unknown noise kind {settings['noise']!r}")
    sigma = float(settings["sigma_m"])
    nominal = float(settings.get("nominal_m", float(settings.get("nominal_factor", 1.0)) * sigma))
    cell = bt.Cell(experiment, motion, settings["noise"], sigma, nominal, (int(settings["seed"]),))
    rows = bt.rows_for(experiment, bt.ROWS)
    keys = [r.key for r in rows]
    if settings["estimator"] not in keys:
        raise UnitError(f"estimator: unknown {settings['estimator']!r} in {experiment}; expected one of: "
                        f"{', '.join(keys)}")  # fmt: skip
    return bench, cell, keys.index(settings["estimator"]), rows[keys.index(settings["estimator"])]


def check_tracking_settings(settings: dict[str, Any]) -> None:
    """Raise :class:`UnitError` naming the field when a tracking unit cannot be built (checked before a sweep)."""
    for key in ("experiment", "motion", "noise", "sigma_m", "estimator", "seed"):
        if key not in settings:
            raise UnitError(f"tracking unit: {key!r} is required")
    unknown = sorted(set(settings.get("record", ())) - {"trace"})
    if unknown:
        raise UnitError(f"record: unknown {unknown[0]!r}; a tracking unit records only 'trace'")
    bt = benchmark_module("tracking_harness")

    bench, cell, _, _ = _tracking_setup(settings)
    if cell.experiment in bt.ETH_EXPERIMENTS and not any(Path(bench.eth_dir or "").glob("*.txt")):
        raise UnitError(f"eth_dir: no ETH/UCY files (*.txt) in {bench.eth_dir}; point eth_dir (relative to the "
                        "spec's folder) at a copy of the ETH/UCY text files (frame ped x y)")  # fmt: skip


def _eth_ucy_tracks(bench, experiment: str = "eth-ucy"):
    """The benchmark's ETH/UCY tracks, read once per process (every eth-ucy unit of a worker shares them)."""
    return _eth_ucy_tracks_cached(bench.eth_dir, bench.eth_tracks, bench.eth_min_samples, bench.base_seed,
                                  bench.eth_native_period_s, experiment)  # fmt: skip


@functools.lru_cache(maxsize=4)
def _eth_ucy_tracks_cached(eth_dir: Path, eth_tracks: int, eth_min_samples: int, base_seed: int, period_s: float,
                           experiment: str):  # fmt: skip
    bt = benchmark_module("tracking_harness")

    settings = bt.BenchmarkSettings(eth_dir=eth_dir, eth_tracks=eth_tracks, eth_min_samples=eth_min_samples,
                                    base_seed=base_seed, eth_native_period_s=period_s, workers=1)  # fmt: skip
    return bt.eth_ucy_tracks(settings, experiment)


@functools.lru_cache(maxsize=8)
def _simulated_truth(bench, experiment: str, motion: str, seed: int):
    """The benchmark's clean trajectory, made once for the rows of a seed that one worker runs in a row."""
    bt = benchmark_module("tracking_harness")

    return bt.simulated_truth(bench, bt.Cell(experiment, motion, "white", 0.0, 0.0, (seed,)), seed)


@functools.lru_cache(maxsize=8)
def _unit_noise(bench, experiment: str, motion: str, noise: str, seed: int, n_steps: int):
    """The benchmark's unit-variance noise of a seed and kind (shared by every row and sigma level)."""
    bt = benchmark_module("tracking_harness")

    return bt.unit_noise(bench, bt.Cell(experiment, motion, noise, 0.0, 0.0, (seed,)), seed, n_steps)


def run_tracking_unit(settings: dict[str, Any]) -> dict[str, Any]:
    """One filter over one noisy series: the tracking benchmark's data and row, for one seed (or track)."""
    import numpy as np

    bt = benchmark_module("tracking_harness")

    bench, cell, row_index, row = _tracking_setup(settings)
    seed = cell.seeds[0]
    if cell.experiment in bt.ETH_EXPERIMENTS:
        tracks = _eth_ucy_tracks(bench, cell.experiment)
        if seed >= len(tracks):
            raise ValueError(f"ETH/UCY track {seed}: only {len(tracks)} tracks in {bench.eth_dir}")
        _, times, truth = tracks[seed]
        sigma = np.full(len(times), cell.sigma_m)
    else:
        times = np.arange(bench.n_steps) * bench.dt_s
        sigma = bt.true_sigma_series(bench, cell, bench.n_steps)
        truth = _simulated_truth(bench, cell.experiment, cell.motion, seed)
    # the same noise and particle-filter stream as the benchmark's _run_series for this row
    z = truth + sigma[:, None] * _unit_noise(bench, cell.experiment, cell.motion, cell.noise, seed, len(times))
    pf_rng = bt._rng(bench, cell, seed, 2, bt.NOISE_CODES[cell.noise], row_index, round(1e6 * cell.nominal_m))
    result = bt.run_row(row, times, z, bt.filter_model(cell), cell.nominal_m, sigma, bench,
                        pf_rng if row.method == "pf" else None, bt.tracker_settings_for(cell, bench),
                        truth)  # fmt: skip
    row = {k: float(v) for k, v in bt.run_metrics(times, truth, result).items()}
    if settings.get("record"):
        series = {"times_s": times, "truth_m": truth, "x": result.x, "P": result.P, "R": result.R,
                  "true_sigma_m": sigma}  # fmt: skip
        row |= {f"trace_{k}": np.asarray(v, dtype=float).tolist() for k, v in series.items()}
    return row


# --------------------------------------------------------------------------------------------------------------
# Running one unit
# --------------------------------------------------------------------------------------------------------------

UNIT_KINDS: dict[str, tuple[Callable[[dict], dict], Callable[[dict], None]]] = {
    "episode": (run_episode_unit, check_episode_settings),
    "tracking": (run_tracking_unit, check_tracking_settings),
}


@contextlib.contextmanager
def time_budget(seconds: float | None) -> Iterator[None]:
    """Raise :class:`TimeBudgetExceeded` in this thread after ``seconds`` of wall time (SIGALRM; main thread only).

    Elsewhere (a thread, a platform without ``setitimer``) the budget is left to the caller (the Ray driver
    cancels a task past its deadline).
    """
    usable = (seconds is not None and seconds > 0 and hasattr(signal, "setitimer")
              and threading.current_thread() is threading.main_thread())  # fmt: skip
    if not usable:
        yield
        return

    def _expired(signum, frame):
        raise TimeBudgetExceeded(f"time budget of {seconds:g} s exceeded")

    previous = signal.signal(signal.SIGALRM, _expired)
    signal.setitimer(signal.ITIMER_REAL, seconds, BUDGET_REPEAT_S)  # repeats in case a handler swallowed it
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def error_text(error: BaseException) -> str:
    """``Type: message (at folder/file.py:line)`` on one line, cut to :data:`ERROR_TEXT_CHARS`."""
    frames = traceback.extract_tb(error.__traceback__)
    where = f" (at {'/'.join(Path(frames[-1].filename).parts[-2:])}:{frames[-1].lineno})" if frames else ""
    return f"{type(error).__name__}: {error}{where}".replace("\n", " ")[:ERROR_TEXT_CHARS]


def run_unit(unit: dict[str, Any]) -> dict[str, Any]:
    """Run one unit (``{"unit_id", "kind", "settings", "time_budget_s"}``); return its row, ``failed`` on any fault.

    The row holds the unit's id, ``status`` (``ok`` / ``failed``), ``error`` (empty when ok), the metrics, the
    worker's wall time for the unit and, for episodes, its overhead beyond the episode's own stepping.
    """
    t0, cpu0 = time.perf_counter(), time.process_time()
    runner, _ = UNIT_KINDS[unit["kind"]]
    row: dict[str, Any] = {"unit_id": unit["unit_id"], "status": "ok", "error": ""}
    try:
        with time_budget(unit.get("time_budget_s")):
            row |= runner(dict(unit["settings"]))
    except (Exception, TimeBudgetExceeded) as exc:  # noqa: BLE001 - any fault of a unit is its row, not the sweep's end
        row |= {"status": "failed", "error": error_text(exc)}
    wall = time.perf_counter() - t0
    row["unit_wall_s"] = wall
    row["unit_cpu_s"] = time.process_time() - cpu0
    if isinstance(row.get("wall_time_s"), float):
        row["worker_overhead_s"] = wall - row["wall_time_s"]
    row["finished_at"] = time.time()
    row["worker"] = os.getpid()
    return row


def run_units(tasks: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Run a chunk of units one after the other (one round trip to a worker for many small units)."""
    return [run_unit(task) for task in tasks]


def needs_network(task: dict[str, Any]) -> bool:
    """Whether a unit may use the SDAE/DAE networks (its estimator, or its scenario's, is one of them)."""
    from estimation.registry import runs_network
    from sim.scenario import read_scenario_data

    settings = task["settings"]
    name = settings.get("estimator")
    if name is None and task["kind"] == "episode":
        with contextlib.suppress(Exception):  # an unreadable file fails the unit itself, with the reason
            name = read_scenario_data(settings["scenario"]).get("estimator", {}).get("name")
    return name is None or runs_network(name)


def load_heavy_modules(network: bool = True, episodes: bool = True) -> None:
    """Import what the units need, once per process: MuJoCo (``episodes``) or the tracking benchmark, the network.

    ``episodes``: MuJoCo, dm_control and the registries, else the tracking benchmark; ``network``: the SDAE network.
    Torch (imported with the network, now or by a later unit) runs one thread: one worker per core.
    """
    os.environ.setdefault("MUJOCO_GL", "disable")
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # read by torch when it is first imported
    if episodes:
        import sim.episode  # noqa: F401  (MuJoCo, dm_control, the estimators' and planners' registries)
    else:
        benchmark_module("tracking_harness")
    from estimation.registry import estimator_names, make_estimator

    if network and "sdae" in estimator_names():
        with contextlib.suppress(Exception):  # a missing checkpoint fails the sdae units themselves, with the reason
            make_estimator("sdae")  # loads the network once; later units hit its cache
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def warm_worker(network: bool = True, episodes: bool = True) -> None:
    """Once per pool worker process: :func:`load_heavy_modules`, SIGINT ignored, SIGTERM when the parent dies.

    Ctrl-C is the main process's to handle: a worker ignores SIGINT (it would end its episode as
    ``interrupted``, a row that is not a result) and, on Linux, gets SIGTERM when its parent dies (so a killed
    sweep leaves no orphans).
    """
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: hand-written, the stdlib has no wrapper
    load_heavy_modules(network, episodes)
