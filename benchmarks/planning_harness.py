"""Planning benchmark: the paper's Table 4 on its scenarios, and a seeded random benchmark of planner x predictor.

Two experiments, every episode a full closed loop (``sim.episode.run_episode``: MuJoCo, rangefinders, detection,
the predictor, the planner) that goes on after a contact (``end_on_collision=False``), so an episode ends at the
goal or at the scenario's time limit:

* ``paper``: every planner with the default predictor (``estimation.DEFAULT_ESTIMATOR``, ``sdae-bank``) on
  ``paper_scenario1/2/3`` (``paper_seeds`` seeds each) and on ``narrow_passage`` (``narrow_seeds`` seeds:
  "robustness in narrow passages" is k of n reached without a collision). Reported beside the paper's Table 4
  (computation time in MATLAB, robustness yes/no).
* ``random``: ``episodes`` scenarios of ``random_mixed`` (``sim.generate``, kind ``mixed``), episode seeds
  0..episodes-1 (planner tuning uses seeds 1000-1999, so the two never meet). Grid: the sweep planner (``mpc``) with
  every predictor (``ground-truth-future``, ``ground-truth``, ``sdae-bank``, ``sdae-aq`` (the earlier default),
  ``sdae`` (the paper's SDAE-EKF, fixed q), ``fixed``, ``raw-cv``), and every other planner with ``sdae-bank``.
  Every cell of a seed runs the same scenario, so cells are compared pairwise (McNemar's exact test on the
  discordant seeds).

An episode is a pure function of its :class:`Trial` (scenario file, seed, planner, predictor, duration), run in
worker processes; an episode that raises becomes a ``failed`` row with its error text and the benchmark goes on.
Success = reached the goal without any contact; collision = any contact; timeout = not at the goal by the time
limit (a collided episode that later reaches the goal is a collision, not a success). Rates carry 95 % Wilson
intervals. Path length and time to goal are means over the successful episodes; planner time per tick is the
median and 95th percentile over every tick of a cell; planner time per episode is the mean over its episodes.

Outputs: ``tables.md``, ``results.csv`` (one row per episode, every setting and metric a column), the paths of every
planner on the paper scenarios (``fig11_scenario1_paths.png``, ``fig13_scenario2_paths.png``,
``fig14_scenario3_paths.png``, ``narrow_passage_paths.png``) and ``success_vs_obstacles.png``.

Not part of the installed library: ``sdaenav bench planning`` imports this harness from the checkout
(``sim.checkout.benchmark_module("planning_harness")``); ``benchmarks/bench_planning.py`` is its script.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import json
import math
import os
import time
import traceback
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from benchmarks.markdown import markdown_document, markdown_table
from estimation import DEFAULT_ESTIMATOR
from sim.config import SCENARIO_DIR

PAPER_SCENARIOS = ("paper_scenario1", "paper_scenario2", "paper_scenario3")
NARROW_SCENARIO = "narrow_passage"
RANDOM_SCENARIO = "random_mixed"
#: planners the benchmark knows how to label, in table order (any other registered planner follows them)
KNOWN_PLANNERS = ("mpc", "prm", "hybrid-astar", "apf", "decision", "dwa", "go-to-goal")
#: predictors of the sweep, best information first
PREDICTORS = tuple(dict.fromkeys(("ground-truth-future", "ground-truth", DEFAULT_ESTIMATOR, "sdae-aq", "sdae", "fixed",
                                  "raw-cv")))  # fmt: skip
TUNING_SEEDS = (1000, 1999)  # planner tuning uses these episode seeds (inclusive); the benchmark never does
CONFIDENCE = 0.95  # of every interval
TIMING_COLUMNS = ("planner_ms_median", "planner_ms_p95", "planner_ms_max", "planner_total_s", "wall_time_s")

PLANNER_LABELS = {
    "mpc": "Proposed: PRM + MPC",
    "prm": "PRM (re-planning, no MPC)",
    "hybrid-astar": "Hybrid A*",
    "apf": "Artificial potential field",
    "decision": "Decision algorithm (Xidias 2021)",
    "dwa": "Dynamic window (DWA)",
    "go-to-goal": "Go-to-goal (obstacle-blind)",
    "orca": "ORCA (reciprocal velocity obstacles)",
}
PREDICTOR_LABELS = {
    "ground-truth-future": "true future (the limit)",
    "ground-truth": "true state, CV prediction",
    "sdae-bank": "SDAE-EKF, bank of filters over q (default)",
    "sdae-aq": "SDAE-EKF, whiteness-adapted Q",
    "sdae": "SDAE-EKF (paper: fixed q)",
    "fixed": "conventional KF (fixed R)",
    "raw-cv": "raw detections, CV",
}
#: file and caption of the paths figure of each shipped scenario
PATH_FIGURES = {
    "paper_scenario1": ("fig11_scenario1_paths.png", "Fig. 11 analogue: paper scenario 1"),
    "paper_scenario2": ("fig13_scenario2_paths.png", "Fig. 13 analogue: paper scenario 2"),
    "paper_scenario3": ("fig14_scenario3_paths.png", "Fig. 14 analogue: paper scenario 3"),
    "narrow_passage": ("narrow_passage_paths.png", "Narrow passage"),
}


@dataclass(frozen=True)
class PaperFigure:
    """One row of the paper's Table 4.

    Attributes:
        label: the paper's row label.
        planner: our planner of that algorithm.
        scenario: the scenario the row is about.
        computation_s: the paper's computation time (MATLAB 2020a) [s].
        narrow_robust: the paper's "robustness in narrow passages".
    """

    label: str
    planner: str
    scenario: str
    computation_s: float
    narrow_robust: bool


PAPER_TABLE4 = (
    PaperFigure("Proposed method (scenario 3)", "mpc", "paper_scenario3", 104.643, True),
    PaperFigure("Decision algorithm (scenario 3)", "decision", "paper_scenario3", 247.867, True),
    PaperFigure("Proposed method (scenario 2)", "mpc", "paper_scenario2", 64.342, True),
    PaperFigure("Hybrid A star (scenario 2)", "hybrid-astar", "paper_scenario2", 78.249, True),
    PaperFigure("Artificial potential field (scenario 2)", "apf", "paper_scenario2", 68.214, False),
)


@dataclass(frozen=True)
class Bar:
    """An acceptance bar, as data; :data:`BAR_CHECKS` measures it on the random benchmark.

    Attributes:
        name: what the bar demands, as printed.
        check: key of :data:`BAR_CHECKS`.
        threshold: the number the check compares with (a rate, or points for ``within_points``).
        planner: the planner under test.
        predictor: its predictor.
        reference: the other side of a comparison (a predictor for ``within_points``, a planner for
            ``time_at_most``).
    """

    name: str
    check: str
    threshold: float = 0.0
    planner: str = "mpc"
    predictor: str = DEFAULT_ESTIMATOR
    reference: str = ""


DEFAULT_BARS = (
    Bar(f"mpc+{DEFAULT_ESTIMATOR} success >= 97%", "success_at_least", 0.97),
    Bar(f"mpc+{DEFAULT_ESTIMATOR} collision-free >= 98%", "collision_free_at_least", 0.98),
    Bar(f"mpc+{DEFAULT_ESTIMATOR} success within 2 points of ground-truth-future", "within_points", 0.02,
        reference="ground-truth-future"),
    Bar(f"mpc+{DEFAULT_ESTIMATOR} success ahead of every baseline planner (with {DEFAULT_ESTIMATOR})",
        "ahead_of_baselines"),
    Bar("mpc planner time per episode <= hybrid-astar's", "time_at_most", reference="hybrid-astar"),
)  # fmt: skip


@dataclass(frozen=True)
class PlanningBenchSettings:
    """What the planning benchmark runs.

    Attributes:
        episodes: random scenarios (episode seeds 0..episodes-1).
        paper_seeds: seeds (0..paper_seeds-1) per paper scenario and planner.
        narrow_seeds: seeds (0..narrow_seeds-1) on the narrow passage per planner.
        planners: planners to run (``None``: every registered one); names not registered are skipped with a note.
        predictors: predictors of the sweep; names not registered are skipped with a note.
        sweep_planner: the planner run with every predictor.
        baseline_predictor: the predictor of every other run.
        max_duration_s: cap on every scenario's duration [s] (``None``: the scenario's own).
        workers: worker processes (1: run in this process).
        bars: the acceptance bars.
        obstacle_bins: edges of the obstacle-count bins of the success plot (a bin is [edge_i, edge_i+1)).
        scenario_dir: folder of the scenario files.
    """

    episodes: int = 100
    paper_seeds: int = 3
    narrow_seeds: int = 10
    planners: tuple[str, ...] | None = None
    predictors: tuple[str, ...] = PREDICTORS
    sweep_planner: str = "mpc"
    baseline_predictor: str = DEFAULT_ESTIMATOR
    max_duration_s: float | None = None
    workers: int = field(default_factory=lambda: min(2, os.cpu_count() or 1))
    bars: tuple[Bar, ...] = DEFAULT_BARS
    obstacle_bins: tuple[int, ...] = (3, 5, 7, 9, 11, 13)
    scenario_dir: Path = SCENARIO_DIR

    @classmethod
    def quick(cls, **overrides: Any) -> PlanningBenchSettings:
        """A handful of episodes: 2 random scenarios, one seed per paper scenario, episodes capped at 8 s."""
        values: dict[str, Any] = dict(episodes=2, paper_seeds=1, narrow_seeds=1, max_duration_s=8.0)
        return cls(**(values | overrides))

    @classmethod
    def for_run(cls, quick: bool, **overrides: Any) -> PlanningBenchSettings:
        """The settings of a ``--quick`` run or of the full one, with ``overrides`` (the command lines' flags)."""
        return cls.quick(**overrides) if quick else cls(**overrides)

    def scenario_file(self, name: str) -> Path:
        """The file of the scenario called ``name``."""
        return self.scenario_dir / f"{name}.toml"


@dataclass(frozen=True)
class Trial:
    """One episode of the benchmark: a pure function of these fields.

    Attributes:
        experiment: ``paper`` or ``random``.
        scenario: path of the scenario file.
        seed: episode seed (obstacle motion, noise, generated scenario, the planner's own randomness).
        planner: planner name.
        predictor: estimator (predictor) name.
        duration_s: scenario duration override [s] (``None``: the file's).
        keep_trace: return the robot's and obstacles' paths (for the figures).
    """

    experiment: str
    scenario: str
    seed: int
    planner: str
    predictor: str
    duration_s: float | None = None
    keep_trace: bool = False

    @property
    def scenario_name(self) -> str:
        """The scenario file's stem."""
        return Path(self.scenario).stem

    @property
    def trial_id(self) -> str:
        """Stable id: a hash of the configuration (the scenario by name, not by path)."""
        config = [self.experiment, self.scenario_name, self.seed, self.planner, self.predictor, self.duration_s]
        return hashlib.sha1(json.dumps(config).encode()).hexdigest()[:12]


@dataclass(frozen=True)
class EpisodeTrace:
    """The paths of one episode, for the figures.

    Attributes:
        robot_xy_m: (T, 2) robot positions per tick [m].
        obstacles_xy_m: (T, N, 2) true obstacle centres per tick [m].
        obstacle_radii_m: (N,) obstacle radii [m].
        first_collision_xy_m: robot position at its first contact [m], or ``None``.
    """

    robot_xy_m: np.ndarray
    obstacles_xy_m: np.ndarray
    obstacle_radii_m: np.ndarray
    first_collision_xy_m: np.ndarray | None = None


@dataclass
class TrialResult:
    """What one episode returns: its results.csv row, its planner times per tick, and its paths when asked.

    Attributes:
        trial: the trial.
        row: the ``results.csv`` row (column -> value).
        planner_ms: (T,) planner wall time per tick [ms].
        trace: the paths, when ``trial.keep_trace``.
    """

    trial: Trial
    row: dict[str, Any]
    planner_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    trace: EpisodeTrace | None = None

    @property
    def ok(self) -> bool:
        """The episode ran (whatever its outcome)."""
        return self.row["status"] != "failed"


@dataclass(frozen=True)
class BarVerdict:
    """One acceptance bar, measured.

    Attributes:
        name: what the bar demands.
        passed: whether it holds; ``None`` when it could not be measured (a cell did not run).
        detail: the figures behind the verdict.
    """

    name: str
    passed: bool | None
    detail: str

    def line(self) -> str:
        """``PASS`` / ``FAIL`` / ``N/A`` line with the figures."""
        word = "N/A " if self.passed is None else ("PASS" if self.passed else "FAIL")
        return f"{word}  {self.name}: {self.detail}"


@dataclass
class PlanningBenchReport:
    """Result of :func:`run_planning_benchmark`.

    Attributes:
        out_dir: output folder.
        tables: markdown tables by name (``bars``, ``table4``, ``paper``, ``narrow``, ``random``, ``paired``,
            ``obstacles``, ``failed``).
        tables_md: the whole of ``tables.md``.
        bars: the bar verdicts.
        paths: written files by name (``tables``, ``csv`` and one per figure).
        results: every episode's result, in trial order.
        planners: the planners that ran.
        predictors: the predictors that ran.
        missing: skipped planners and predictors with the reason.
        elapsed_s: wall time of the benchmark [s].
        settings: what ran.
    """

    out_dir: Path
    tables: dict[str, str]
    tables_md: str
    bars: list[BarVerdict]
    paths: dict[str, Path]
    results: list[TrialResult]
    planners: list[str]
    predictors: list[str]
    missing: dict[str, str]
    elapsed_s: float
    settings: PlanningBenchSettings

    @property
    def failed(self) -> list[TrialResult]:
        """The episodes that raised."""
        return [r for r in self.results if not r.ok]


# --------------------------------------------------------------------------------------------------------------
# Trials
# --------------------------------------------------------------------------------------------------------------


def available_components(settings: PlanningBenchSettings) -> tuple[list[str], list[str], dict[str, str]]:
    """The planners and predictors that can run here, and why each asked-for other one cannot."""
    from estimation.registry import estimator_names
    from planning.registry import planner_names

    registered = planner_names()
    wanted = settings.planners
    if wanted is None:
        wanted = tuple(KNOWN_PLANNERS) + tuple(n for n in registered if n not in KNOWN_PLANNERS)
    planners, missing = [], {}
    for name in wanted:
        reason = "not registered" if name not in registered else _cannot_build(name)
        if reason:
            missing[f"planner {name}"] = reason
        else:
            planners.append(name)
    estimators = set(estimator_names())
    needed = list(dict.fromkeys((settings.baseline_predictor, *settings.predictors)))
    predictors = [p for p in needed if p in estimators]
    missing |= {f"predictor {p}": "not registered" for p in needed if p not in estimators}
    return planners, predictors, missing


def _cannot_build(planner: str) -> str:
    """Why a registered planner cannot be built here (a missing optional extra, ...), or ``""``."""
    from planning.registry import make_planner

    try:
        make_planner(planner)
    except Exception as exc:  # noqa: BLE001 - the reason goes into the report's notes
        return f"{type(exc).__name__}: {exc}"
    return ""


def random_grid(settings: PlanningBenchSettings, planners: Sequence[str], predictors: Sequence[str]):
    """(planner, predictor) cells of the random benchmark: the sweep planner x predictors, the rest x baseline."""
    cells = []
    if settings.sweep_planner in planners:
        cells += [(settings.sweep_planner, p) for p in predictors]
    if settings.baseline_predictor in predictors:
        cells += [(p, settings.baseline_predictor) for p in planners if p != settings.sweep_planner]
    return list(dict.fromkeys(cells))


def make_trials(settings: PlanningBenchSettings, planners: Sequence[str], predictors: Sequence[str]) -> list[Trial]:
    """Every episode of the benchmark, paper scenarios first (seed 0 of each keeps its paths for the figures)."""
    trials = []
    duration = settings.max_duration_s
    base = settings.baseline_predictor
    if base in predictors:
        for name in (*PAPER_SCENARIOS, NARROW_SCENARIO):
            seeds = settings.narrow_seeds if name == NARROW_SCENARIO else settings.paper_seeds
            path = str(settings.scenario_file(name))
            trials += [
                Trial("paper", path, seed, planner, base, _capped_duration(path, duration), keep_trace=seed == 0)
                for seed in range(seeds)
                for planner in planners
            ]
    path = str(settings.scenario_file(RANDOM_SCENARIO))
    grid = random_grid(settings, planners, predictors)
    trials += [
        Trial("random", path, seed, planner, predictor, _capped_duration(path, duration))
        for seed in range(settings.episodes)
        for planner, predictor in grid
    ]
    return trials


@functools.lru_cache(maxsize=32)
def _load(path: str):
    """The scenario file (parsed once per process)."""
    from sim.scenario import load_scenario

    return load_scenario(path)


def _capped_duration(path: str, cap_s: float | None) -> float | None:
    """``cap_s`` where it shortens the scenario, else ``None`` (the file's duration)."""
    if cap_s is None:
        return None
    return cap_s if cap_s < _load(path).duration_s else None


# --------------------------------------------------------------------------------------------------------------
# One episode (runs in a worker process)
# --------------------------------------------------------------------------------------------------------------


def trial_scenario(trial: Trial):
    """The scenario a trial runs: the file, its duration override, its generator expanded with the seed."""
    from sim.config import resolve_scenario

    overrides = {} if trial.duration_s is None else {"duration_s": trial.duration_s}
    return resolve_scenario(trial.scenario, trial.seed, overrides=overrides)[0]


def _first_contact_tick(ticks) -> int | None:
    """Index of the first tick whose clearance window had a contact (``None``: no contact)."""
    for k, rec in enumerate(ticks):
        if rec.min_clearance_m < 0.0:
            return k
    return None


def _percentile(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def episode_row(trial: Trial, scenario, result) -> dict[str, Any]:
    """The results.csv row of one episode; planning metrics are read with ``.get`` and recomputed when absent."""
    m = result.metrics
    ticks = result.ticks
    planner_ms = np.array([r.planner_ms for r in ticks], dtype=float)
    statuses = [r.planner_status for r in ticks]
    first = _first_contact_tick(ticks)
    collided = bool(m.get("collided", False))
    reached = result.status == "reached"
    return {
        **_trial_columns(trial),
        "num_obstacles": len(scenario.moving_obstacles),
        "num_static": len(scenario.static_obstacles),
        "start_goal_dist_m": math.dist(scenario.robot.start, scenario.robot.goal),
        "duration_s": scenario.duration_s,
        "status": result.status,
        "success": reached and not collided,
        "collided": collided,
        "timed_out": result.status == "timeout",
        "collisions": m.get("collisions"),
        "first_collision_s": m.get("first_collision_s", None if first is None else ticks[first].t_s),
        "time_to_goal_s": m.get("time_to_goal_s"),
        "path_length_m": m.get("path_length_m"),
        "min_clearance_m": m.get("min_clearance_m"),
        "final_goal_dist_m": m.get("final_goal_dist_m"),
        "ticks": len(ticks),
        "sim_time_s": m.get("sim_time_s"),
        "fallbacks": m.get("fallbacks", statuses.count("fallback")),
        "waiting_ticks": m.get("waiting_ticks", statuses.count("waiting")),
        "replans": m.get("replans", sum(bool(getattr(r, "replanned", False)) for r in ticks)),
        "tracking_rmse_m": m.get("tracking_rmse_m"),
        "planner_ms_median": _percentile(planner_ms, 50),
        "planner_ms_p95": _percentile(planner_ms, 95),
        "planner_ms_max": float(planner_ms.max()) if len(planner_ms) else None,
        "planner_total_s": float(planner_ms.sum()) * 1e-3,
        "wall_time_s": m.get("wall_time_s"),
        "error": "",
    }


def _trial_columns(trial: Trial) -> dict[str, Any]:
    return {
        "trial_id": trial.trial_id,
        "experiment": trial.experiment,
        "scenario": trial.scenario_name,
        "seed": trial.seed,
        "planner": trial.planner,
        "predictor": trial.predictor,
    }


def failed_row(trial: Trial, error: BaseException | str) -> dict[str, Any]:
    """The row of an episode that raised: its settings, status ``failed`` and the error text (or the exception's)."""
    row = dict.fromkeys(CSV_COLUMNS)
    row |= _trial_columns(trial)
    if isinstance(error, BaseException):
        frames = traceback.extract_tb(error.__traceback__)
        where = f" (at {'/'.join(Path(frames[-1].filename).parts[-2:])}:{frames[-1].lineno})" if frames else ""
        error = f"{type(error).__name__}: {error}{where}"
    text = error.replace("\n", " ")
    row |= {"status": "failed", "success": False, "collided": False, "timed_out": False, "error": text[:500]}
    return row


def _trace(result) -> EpisodeTrace:
    ticks = result.ticks
    first = _first_contact_tick(ticks)
    return EpisodeTrace(
        robot_xy_m=np.array([r.pose[:2] for r in ticks]).reshape(-1, 2),
        obstacles_xy_m=np.array([r.obstacle_xy_m for r in ticks]),
        obstacle_radii_m=np.asarray(ticks[0].obstacle_radii_m if ticks else []),
        first_collision_xy_m=None if first is None else np.asarray(ticks[first].pose[:2]).copy(),
    )


def run_trial(trial: Trial) -> TrialResult:
    """Run one episode (no outputs, no recording, going on after contacts); an exception becomes a failed row."""
    from sim.episode import EpisodeSettings, run_episode

    try:
        scenario = trial_scenario(trial)
        settings = EpisodeSettings(seed=trial.seed, estimator=trial.predictor, planner=trial.planner,
                                   end_on_collision=False)  # fmt: skip
        result = run_episode(scenario, settings)
        planner_ms = np.array([r.planner_ms for r in result.ticks], dtype=float)
        trace = _trace(result) if trial.keep_trace else None
        return TrialResult(trial, episode_row(trial, scenario, result), planner_ms, trace)
    except Exception as exc:  # noqa: BLE001 - any failure of one episode is that episode's row, never the run's end
        return TrialResult(trial, failed_row(trial, exc))


def trial_unit_settings(trial: Trial) -> dict[str, Any]:
    """The sweep unit (``sim.sweep_units``, kind ``episode``) of a trial: per-tick planner times, paths if kept."""
    record = ["planner_ms", "paths"] if trial.keep_trace else ["planner_ms"]
    unit = {"scenario": trial.scenario, "seed": trial.seed, "planner": trial.planner, "estimator": trial.predictor,
            "stop_on_collision": False, "record": record}  # fmt: skip
    if trial.duration_s is not None:
        unit["duration_s"] = trial.duration_s
    return unit


def trial_result(trial: Trial, unit_row: dict[str, Any]) -> TrialResult:
    """The :class:`TrialResult` of a trial from its sweep row (the same row :func:`episode_row` makes)."""
    if unit_row["status"] != "ok":
        return TrialResult(trial, failed_row(trial, unit_row.get("error") or "failed"))
    planner_ms = np.asarray(unit_row["tick_planner_ms"], dtype=float)
    same = ("num_obstacles", "num_static", "start_goal_dist_m", "success", "collided", "timed_out", "collisions",
            "first_collision_s", "time_to_goal_s", "path_length_m", "min_clearance_m", "final_goal_dist_m", "ticks",
            "sim_time_s", "fallbacks", "waiting_ticks", "replans", "tracking_rmse_m", "wall_time_s")  # fmt: skip
    row = {**_trial_columns(trial), **{k: unit_row.get(k) for k in same}}
    row |= {
        "duration_s": unit_row["scenario_duration_s"],
        "status": unit_row["outcome"],
        "planner_ms_median": _percentile(planner_ms, 50),
        "planner_ms_p95": _percentile(planner_ms, 95),
        "planner_ms_max": float(planner_ms.max()) if len(planner_ms) else None,
        "planner_total_s": float(planner_ms.sum()) * 1e-3,
        "error": "",
    }
    trace = None
    if trial.keep_trace:
        robot = np.asarray(unit_row["path_robot_xy_m"], dtype=float).reshape(-1, 2)
        first = unit_row.get("first_contact_xy_m")
        trace = EpisodeTrace(robot, np.asarray(unit_row["path_obstacles_xy_m"], dtype=float).reshape(len(robot), -1, 2),
                             np.asarray(unit_row["obstacle_radii_m"], dtype=float),
                             None if first is None else np.asarray(first, dtype=float))  # fmt: skip
    return TrialResult(trial, {c: row.get(c) for c in CSV_COLUMNS}, planner_ms, trace)


def run_trials(
    trials: Sequence[Trial],
    workers: int,
    progress: bool = True,
    runner: Callable[[Trial], TrialResult] | None = None,
    sweep_dir: Path | None = None,
) -> list[TrialResult]:
    """Run every trial on the sweep runner (``sim.sweep``, ``workers`` processes), results in trial order.

    Each trial is an ``episode`` unit; its rows land in ``sweep_dir`` (a fresh folder every run: a code change keeps
    the units' ids). A unit that raises, or whose worker died, is a failed row. A custom ``runner`` runs every trial
    in this process instead.
    """
    import shutil
    import tempfile

    from sim.sweep import make_spec, run_sweep

    if runner is not None:
        return [runner(trial) for trial in trials]
    points = [trial_unit_settings(t) for t in trials]
    keys = [json.dumps(p, sort_keys=True) for p in points]
    unique = list(dict.fromkeys(keys))  # two trials with the same settings are one unit
    spec = make_spec("bench_planning", "episode", [json.loads(k) for k in unique], check=False)
    folder = Path(sweep_dir) if sweep_dir is not None else Path(tempfile.mkdtemp(prefix="bench_planning_"))
    shutil.rmtree(folder, ignore_errors=True)
    run = run_sweep(spec, folder, workers=workers, progress=progress)
    by_id = {r["unit_id"]: r for r in run.rows}
    unit_of = {key: unit for key, unit in zip(unique, spec.units, strict=True)}
    if sweep_dir is None:
        shutil.rmtree(folder, ignore_errors=True)
    missing = {"status": "failed", "error": "no result"}
    return [trial_result(t, by_id.get(unit_of[k].unit_id, missing)) for t, k in zip(trials, keys, strict=True)]


# --------------------------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (``(nan, nan)`` for n = 0)."""
    if n == 0:
        return math.nan, math.nan
    ci = stats.binomtest(successes, n).proportion_ci(confidence, method="wilson")
    return float(ci.low), float(ci.high)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts b and c (binomial test, p = 1/2)."""
    if b + c == 0:
        return 1.0
    return float(stats.binomtest(b, b + c, 0.5).pvalue)


@dataclass(frozen=True)
class CellSummary:
    """Summary of the episodes of one (planner, predictor) cell of one experiment (and scenario).

    Attributes:
        n: episodes that ran.
        failed: episodes that raised.
        successes: reached without contact.
        collisions: with any contact.
        timeouts: not at the goal in time.
        path_length_m: mean path length over the successes [m].
        time_to_goal_s: mean time to the goal over the successes [s].
        tick_median_ms: median planner time per tick over every tick [ms].
        tick_p95_ms: 95th percentile of the planner time per tick [ms].
        episode_planner_s: mean planner time per episode [s].
    """

    n: int
    failed: int
    successes: int
    collisions: int
    timeouts: int
    path_length_m: float
    time_to_goal_s: float
    tick_median_ms: float
    tick_p95_ms: float
    episode_planner_s: float

    def rate(self, what: str) -> float:
        """Fraction of ``successes``, ``collisions`` or ``timeouts`` (nan without episodes)."""
        return getattr(self, what) / self.n if self.n else math.nan


def _mean(values: Sequence[Any]) -> float:
    v = [float(x) for x in values if x is not None]
    return float(np.mean(v)) if v else math.nan


def summarise(results: Sequence[TrialResult]) -> CellSummary:
    """The :class:`CellSummary` of a group of episodes."""
    ran = [r for r in results if r.ok]
    wins = [r.row for r in ran if r.row["success"]]
    ticks = np.concatenate([r.planner_ms for r in ran]) if ran else np.zeros(0)
    return CellSummary(
        n=len(ran),
        failed=len(results) - len(ran),
        successes=len(wins),
        collisions=sum(bool(r.row["collided"]) for r in ran),
        timeouts=sum(bool(r.row["timed_out"]) for r in ran),
        path_length_m=_mean([w["path_length_m"] for w in wins]),
        time_to_goal_s=_mean([w["time_to_goal_s"] for w in wins]),
        tick_median_ms=float(np.median(ticks)) if len(ticks) else math.nan,
        tick_p95_ms=float(np.percentile(ticks, 95)) if len(ticks) else math.nan,
        episode_planner_s=_mean([r.row["planner_total_s"] for r in ran]),
    )


class ResultIndex:
    """The episodes grouped by (experiment, scenario, planner, predictor), with per-seed look-ups."""

    def __init__(self, results: Sequence[TrialResult]):
        self.groups: dict[tuple[str, str, str, str], list[TrialResult]] = defaultdict(list)
        for res in results:
            t = res.trial
            self.groups[(t.experiment, t.scenario_name, t.planner, t.predictor)].append(res)

    def cell(self, experiment: str, scenario: str, planner: str, predictor: str) -> list[TrialResult]:
        """The episodes of one cell (empty when it did not run)."""
        return self.groups.get((experiment, scenario, planner, predictor), [])

    def summary(self, experiment: str, scenario: str, planner: str, predictor: str) -> CellSummary | None:
        """The cell's summary, ``None`` when it did not run."""
        cell = self.cell(experiment, scenario, planner, predictor)
        return summarise(cell) if cell else None

    def random(self, planner: str, predictor: str) -> CellSummary | None:
        """Summary of a cell of the random benchmark."""
        return self.summary("random", RANDOM_SCENARIO, planner, predictor)

    def seed_rows(self, planner: str, predictor: str) -> dict[int, dict[str, Any]]:
        """{seed: row} of the episodes of a random cell that ran."""
        return {r.trial.seed: r.row for r in self.cell("random", RANDOM_SCENARIO, planner, predictor) if r.ok}

    def paired(self, a: tuple[str, str], b: tuple[str, str], column: str) -> list[tuple[bool, bool]]:
        """(a, b) values of a boolean column on the random seeds where both cells ran."""
        va, vb = self.seed_rows(*a), self.seed_rows(*b)
        return [(bool(va[s][column]), bool(vb[s][column])) for s in sorted(set(va) & set(vb))]


# --------------------------------------------------------------------------------------------------------------
# Bars
# --------------------------------------------------------------------------------------------------------------


def _pct(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{100 * x:.1f}%"


def _not_run(bar: Bar, *cells: tuple[str, str]) -> BarVerdict:
    names = ", ".join(f"{p}+{q}" for p, q in cells)
    return BarVerdict(bar.name, None, f"not measured: {names} did not run")


def _check_rate_at_least(bar: Bar, index: ResultIndex, what: str) -> BarVerdict:
    s = index.random(bar.planner, bar.predictor)
    if s is None or s.n == 0:
        return _not_run(bar, (bar.planner, bar.predictor))
    count = s.successes if what == "successes" else s.n - s.collisions
    rate = count / s.n
    lo, hi = wilson_interval(count, s.n)
    return BarVerdict(bar.name, rate >= bar.threshold, f"{count}/{s.n} = {_pct(rate)} [{_pct(lo)}, {_pct(hi)}]")


def _check_within_points(bar: Bar, index: ResultIndex) -> BarVerdict:
    pairs = index.paired((bar.planner, bar.predictor), (bar.planner, bar.reference), "success")
    if not pairs:
        return _not_run(bar, (bar.planner, bar.predictor), (bar.planner, bar.reference))
    ours, ref = (np.mean([p[k] for p in pairs]) for k in (0, 1))
    b = sum(x and not y for x, y in pairs)
    c = sum(y and not x for x, y in pairs)
    detail = (f"{_pct(ours)} vs {_pct(ref)} on {len(pairs)} paired seeds, gap {100 * (ref - ours):+.1f} points "
              f"(McNemar exact p = {mcnemar_exact(b, c):.3g})")  # fmt: skip
    return BarVerdict(bar.name, bool(ref - ours <= bar.threshold + 1e-12), detail)


def _check_ahead(bar: Bar, index: ResultIndex) -> BarVerdict:
    ours = index.random(bar.planner, bar.predictor)
    others = {
        planner: s
        for (exp, _, planner, predictor) in index.groups
        if exp == "random" and predictor == bar.predictor and planner != bar.planner
        and (s := index.random(planner, predictor)) is not None and s.n
    }  # fmt: skip
    if ours is None or ours.n == 0 or not others:
        return _not_run(bar, (bar.planner, bar.predictor), ("baselines", bar.predictor))
    behind = [p for p, s in others.items() if s.rate("successes") >= ours.rate("successes")]
    figures = ", ".join(f"{p} {_pct(s.rate('successes'))}" for p, s in others.items())
    return BarVerdict(bar.name, not behind, f"{_pct(ours.rate('successes'))} vs {figures}")


def _check_time_at_most(bar: Bar, index: ResultIndex) -> BarVerdict:
    ours = index.random(bar.planner, bar.predictor)
    ref = index.random(bar.reference, bar.predictor)
    if ours is None or ref is None or not ours.n or not ref.n:
        return _not_run(bar, (bar.planner, bar.predictor), (bar.reference, bar.predictor))
    detail = (f"{ours.episode_planner_s:.2f} s vs {ref.episode_planner_s:.2f} s per episode (per tick median "
              f"{ours.tick_median_ms:.1f} vs {ref.tick_median_ms:.1f} ms)")  # fmt: skip
    return BarVerdict(bar.name, ours.episode_planner_s <= ref.episode_planner_s, detail)


#: check name -> function(bar, index) -> verdict
BAR_CHECKS: dict[str, Callable[[Bar, ResultIndex], BarVerdict]] = {
    "success_at_least": lambda bar, index: _check_rate_at_least(bar, index, "successes"),
    "collision_free_at_least": lambda bar, index: _check_rate_at_least(bar, index, "collision_free"),
    "within_points": _check_within_points,
    "ahead_of_baselines": _check_ahead,
    "time_at_most": _check_time_at_most,
}


def evaluate_bars(bars: Sequence[Bar], index: ResultIndex) -> list[BarVerdict]:
    """Measure every bar on the random benchmark."""
    return [BAR_CHECKS[bar.check](bar, index) for bar in bars]


# --------------------------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------------------------


def _num(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{digits}g}"


def _rate_ci(count: int, n: int) -> str:
    if n == 0:
        return "n/a"
    lo, hi = wilson_interval(count, n)
    return f"{100 * count / n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def _label(planner: str) -> str:
    return PLANNER_LABELS.get(planner, planner)


def table4(index: ResultIndex, predictor: str) -> str:
    """The paper's Table 4 rows with our figures beside them."""
    rows = []
    for fig in PAPER_TABLE4:
        s = index.summary("paper", fig.scenario, fig.planner, predictor)
        narrow = index.summary("paper", NARROW_SCENARIO, fig.planner, predictor)
        ours = "not run" if s is None else f"{_num(s.episode_planner_s)} s"
        success = "not run" if s is None else f"{s.successes}/{s.n}"
        robust = "not run" if narrow is None else f"{narrow.successes}/{narrow.n}"
        rows.append([fig.label, f"{fig.computation_s:.1f}", "yes" if fig.narrow_robust else "no", f"`{fig.planner}`",
                     ours, success, robust])  # fmt: skip
    header = ["Paper row", "paper: time [s] (MATLAB)", "paper: narrow passages", "ours", "ours: planner time per "
              "episode", "ours: success", "ours: narrow passage success"]  # fmt: skip
    return markdown_table(header, rows)


def paper_table(index: ResultIndex, planners: Sequence[str], predictor: str) -> str:
    """Every planner on every paper scenario (and the narrow passage)."""
    rows = []
    for name in (*PAPER_SCENARIOS, NARROW_SCENARIO):
        for planner in planners:
            s = index.summary("paper", name, planner, predictor)
            if s is None:
                continue
            rows.append([name, _label(planner), f"{s.successes}/{s.n}", f"{s.collisions}/{s.n}",
                         f"{s.timeouts}/{s.n}", _num(s.episode_planner_s),
                         f"{_num(s.tick_median_ms)} / {_num(s.tick_p95_ms)}", _num(s.path_length_m),
                         _num(s.time_to_goal_s), s.failed])  # fmt: skip
    header = ["scenario", "planner", "success", "collision", "timeout", "planner time per episode [s]",
              "per tick median / p95 [ms]", "path length [m]", "time to goal [s]", "failed"]  # fmt: skip
    return markdown_table(header, rows)


def random_table(index: ResultIndex, grid: Sequence[tuple[str, str]]) -> str:
    """Every cell of the random benchmark: rates with Wilson intervals, path, time, planner cost."""
    rows = []
    for planner, predictor in grid:
        s = index.random(planner, predictor)
        if s is None:
            continue
        rates = [_rate_ci(k, s.n) for k in (s.successes, s.collisions, s.timeouts)]
        cost = [f"{_num(s.tick_median_ms)} / {_num(s.tick_p95_ms)}", _num(s.episode_planner_s)]
        rows.append([_label(planner), f"`{predictor}`", s.n, *rates, _num(s.path_length_m), _num(s.time_to_goal_s),
                     *cost, s.failed])  # fmt: skip
    header = ["planner", "predictor", "n", "success [95% CI]", "collision [95% CI]", "timeout [95% CI]",
              "path length [m]", "time to goal [s]", "planner ms per tick median / p95", "planner s per episode",
              "failed"]  # fmt: skip
    return markdown_table(header, rows)


def paired_rows(index: ResultIndex, planner: str, reference: str, predictors: Sequence[str]) -> list[dict[str, Any]]:
    """``planner`` + each predictor against ``planner`` + ``reference``, all on the seeds where every one of them ran.

    Each entry: the predictor and, for ``success`` and ``collided``, the number of seeds, the reference's and the
    other's rate, the discordant counts b (only the reference) and c (only the other) and McNemar's exact p.
    """
    rows = {p: index.seed_rows(planner, p) for p in dict.fromkeys((reference, *predictors))}
    others = [p for p in rows if p != reference and rows[p]]
    if not rows[reference] or not others:
        return []
    common = sorted(set(rows[reference]).intersection(*(rows[p] for p in others)))
    if not common:
        return []
    out = []
    for pred in others:
        entry: dict[str, Any] = {"predictor": pred}
        for column in ("success", "collided"):
            ref = np.array([bool(rows[reference][s][column]) for s in common])
            other = np.array([bool(rows[pred][s][column]) for s in common])
            b, c = int(np.sum(ref & ~other)), int(np.sum(other & ~ref))
            entry[column] = {"n": len(common), "ref": float(ref.mean()), "other": float(other.mean()), "b": b, "c": c,
                             "p": mcnemar_exact(b, c)}  # fmt: skip
        out.append(entry)
    return out


def paired_table(entries: Sequence[dict[str, Any]], planner: str, reference: str) -> str:
    """Markdown of :func:`paired_rows` (empty without entries)."""
    if not entries:
        return ""
    rows = []
    for e in entries:
        s, c = e["success"], e["collided"]
        rows.append([f"{planner}+{e['predictor']}", s["n"], f"{_pct(s['other'])} vs {_pct(s['ref'])}",
                     f"{100 * (s['other'] - s['ref']):+.1f}", f"{s['c']} / {s['b']}", f"{s['p']:.3g}",
                     f"{_pct(c['other'])} vs {_pct(c['ref'])}", f"{100 * (c['other'] - c['ref']):+.1f}",
                     f"{c['p']:.3g}"])  # fmt: skip
    header = ["cell", "paired seeds", f"success vs {planner}+{reference}", "difference [points]",
              "only this / only reference succeeded", "McNemar exact p", "collision rate", "difference [points]",
              "McNemar exact p"]  # fmt: skip
    return markdown_table(header, rows)


def _difference_phrase(e: dict[str, Any], column: str, reference: str) -> str:
    """``reference - other: +x points, p = ..., (not) significant`` of one paired entry."""
    s = e[column]
    verdict = "significant at 5 %" if s["p"] < 0.05 else "not significant"
    return f"{reference} - {e['predictor']}: {100 * (s['ref'] - s['other']):+.1f} points, p = {s['p']:.2g}, {verdict}"


def tracking_sentence(entries: Sequence[dict[str, Any]], planner: str, reference: str) -> str:
    """One sentence: how much better planning gets with better tracking, from the paired comparison."""
    by = {e["predictor"]: e for e in entries}
    if not by:
        return f"No paired comparison: {planner} did not run with more than one predictor."
    first = next(iter(by.values()))
    n, ref_rate, ref_collided = first["success"]["n"], first["success"]["ref"], first["collided"]["ref"]
    parts = [
        f"On the same {n} random scenarios (the seeds where every predictor ran) {planner} succeeds in "
        f"{_pct(ref_rate)} of them with `{reference}`"
    ]
    for pred in ("fixed", "raw-cv", "ground-truth"):
        if pred in by:
            parts.append(f"{_pct(by[pred]['success']['other'])} with `{pred}` "
                         f"({_difference_phrase(by[pred], 'success', reference)})")  # fmt: skip
    text = ", ".join(parts)
    if "ground-truth-future" in by:
        e = by["ground-truth-future"]
        gap = 100 * (e["success"]["other"] - e["success"]["ref"])
        text += (f"; with the true future (the limit) it succeeds in {_pct(e['success']['other'])}: perfect "
                 f"prediction would add {gap:+.1f} points (p = {e['success']['p']:.2g})")  # fmt: skip
    collisions = ", ".join(f"`{p}` {_pct(e['collided']['other'])}" for p, e in by.items())
    return f"{text}. Collision rates: `{reference}` {_pct(ref_collided)}, {collisions}."


def obstacle_bins_of(results: Sequence[TrialResult], edges: Sequence[int]) -> dict[tuple[int, int], list]:
    """Episodes grouped into obstacle-count bins [edge_i, edge_i+1)."""
    bins: dict[tuple[int, int], list] = {(lo, hi): [] for lo, hi in zip(edges[:-1], edges[1:], strict=True)}
    for r in results:
        if not r.ok:
            continue
        for lo, hi in bins:
            if lo <= r.row["num_obstacles"] < hi:
                bins[(lo, hi)].append(r)
    return bins


def obstacle_table(index: ResultIndex, grid: Sequence[tuple[str, str]], edges: Sequence[int]) -> str:
    """Success k/n of every random cell per obstacle-count bin."""
    header = ["planner", "predictor"] + [f"{lo}-{hi - 1} obstacles" for lo, hi in zip(edges[:-1], edges[1:],
                                                                                      strict=True)]  # fmt: skip
    rows = []
    for planner, predictor in grid:
        cell = index.cell("random", RANDOM_SCENARIO, planner, predictor)
        if not cell:
            continue
        bins = obstacle_bins_of(cell, edges)
        rows.append([_label(planner), f"`{predictor}`"] + [
            f"{sum(r.row['success'] for r in b)}/{len(b)}" for b in bins.values()
        ])  # fmt: skip
    return markdown_table(header, rows)


def failed_table(results: Sequence[TrialResult], limit: int = 30) -> str:
    """The failed episodes (the first ``limit``) with their error text."""
    failed = [r for r in results if not r.ok]
    if not failed:
        return "None."
    rows = [[r.row["trial_id"], r.row["experiment"], r.row["scenario"], r.row["seed"], r.row["planner"],
             r.row["predictor"], r.row["error"].replace("|", "/")] for r in failed[:limit]]  # fmt: skip
    more = f"\n\n({len(failed) - limit} more in results.csv)" if len(failed) > limit else ""
    return markdown_table(["trial", "experiment", "scenario", "seed", "planner", "predictor", "error"], rows) + more


# --------------------------------------------------------------------------------------------------------------
# results.csv
# --------------------------------------------------------------------------------------------------------------

CSV_COLUMNS = (
    "trial_id", "experiment", "scenario", "seed", "planner", "predictor", "num_obstacles", "num_static",
    "start_goal_dist_m", "duration_s", "status", "success", "collided", "timed_out", "collisions",
    "first_collision_s", "time_to_goal_s", "path_length_m", "min_clearance_m", "final_goal_dist_m", "ticks",
    "sim_time_s", "fallbacks", "waiting_ticks", "replans", "tracking_rmse_m", "planner_ms_median", "planner_ms_p95",
    "planner_ms_max", "planner_total_s", "wall_time_s", "error",
)  # fmt: skip


def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float | np.floating):
        return f"{float(value):.6g}"
    return str(value)


def write_results_csv(path: Path, results: Sequence[TrialResult]) -> Path:
    """Write the tidy ``results.csv``: one row per episode, every setting and metric a column."""
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CSV_COLUMNS)
        for res in results:
            writer.writerow([_csv_value(res.row.get(c)) for c in CSV_COLUMNS])
    return path


# --------------------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------------------


def _plt():
    """matplotlib.pyplot on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_map(ax, scenario) -> None:
    """Arena border, static boxes and cylinders, start and goal."""
    from matplotlib.patches import Circle, Rectangle

    a = scenario.arena
    ax.add_patch(Rectangle((a.x_min, a.y_min), a.x_max - a.x_min, a.y_max - a.y_min, fill=False, lw=1.5))
    for o in scenario.static_obstacles:
        if o.shape == "box":
            ax.add_patch(Rectangle((o.center[0] - o.size[0], o.center[1] - o.size[1]), 2 * o.size[0], 2 * o.size[1],
                                   angle=np.degrees(o.yaw_rad), rotation_point="center", color="0.55"))  # fmt: skip
        else:
            ax.add_patch(Circle(o.center, o.radius_m, color="0.55"))
    ax.plot(*scenario.robot.start, "ks", ms=7, label="start")
    ax.plot(*scenario.robot.goal, "k*", ms=13, label="goal")
    ax.set_xlim(a.x_min - 0.3, a.x_max + 0.3)
    ax.set_ylim(a.y_min - 0.3, a.y_max + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _draw_obstacles(ax, trace: EpisodeTrace) -> None:
    """Obstacles' true tracks: a line, a faint disc at the start and a disc where they are at the end."""
    from matplotlib.patches import Circle

    for k in range(trace.obstacles_xy_m.shape[1] if trace.obstacles_xy_m.ndim == 3 else 0):
        xy, r = trace.obstacles_xy_m[:, k], float(trace.obstacle_radii_m[k])
        ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", lw=0.9, ls="--", alpha=0.8,
                label="obstacle tracks" if k == 0 else None)  # fmt: skip
        ax.add_patch(Circle(xy[0], r, color="tab:blue", alpha=0.15))
        ax.add_patch(Circle(xy[-1], r, color="tab:blue", alpha=0.4))


def plot_paths(scenario, traces: dict[str, tuple[EpisodeTrace, dict[str, Any]]], title: str, path: Path) -> Path:
    """Top-down paths of every planner on one scenario (obstacle tracks of the longest episode), as Figs. 11-14."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.5, 7.0))
    _draw_map(ax, scenario)
    longest = max(traces.values(), key=lambda tr: len(tr[0].robot_xy_m))[0]
    _draw_obstacles(ax, longest)
    for j, (planner, (trace, row)) in enumerate(traces.items()):
        outcome = "reached" if row["success"] else ("collision" if row["collided"] else row["status"])
        when = f" {row['time_to_goal_s']:.1f} s" if row["success"] and row["time_to_goal_s"] is not None else ""
        colour = f"C{(j + 1) % 10}"
        ax.plot(trace.robot_xy_m[:, 0], trace.robot_xy_m[:, 1], color=colour, lw=2.0,
                label=f"{_label(planner)}: {outcome}{when}")  # fmt: skip
        if trace.first_collision_xy_m is not None:
            ax.plot(*trace.first_collision_xy_m, "x", color=colour, ms=11, mew=2.5)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="best", framealpha=0.85)
    ax.grid(alpha=0.25)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _success_panel(ax, index: ResultIndex, cells: Sequence[tuple[str, str]], edges: Sequence[int], label) -> int:
    """Success rate per obstacle-count bin with 95 % Wilson bars, one line per cell; returns the lines drawn."""
    centres = np.array([(lo + hi - 1) / 2 for lo, hi in zip(edges[:-1], edges[1:], strict=True)])
    drawn = 0
    for j, cell_key in enumerate(cells):
        cell = index.cell("random", RANDOM_SCENARIO, *cell_key)
        if not cell:
            continue
        bins = list(obstacle_bins_of(cell, edges).values())
        ks = np.array([sum(bool(r.row["success"]) for r in b) for b in bins])
        ns = np.array([len(b) for b in bins])
        rate = np.where(ns > 0, ks / np.maximum(ns, 1), np.nan)
        ci = np.array([wilson_interval(int(k), int(n)) for k, n in zip(ks, ns, strict=True)])
        err = np.abs(np.vstack([rate - ci[:, 0], ci[:, 1] - rate]))
        x = centres + 0.15 * (j - (len(cells) - 1) / 2)  # side by side, so the bars do not hide each other
        ax.errorbar(x, 100 * rate, yerr=100 * err, fmt="o-", capsize=3, lw=1.4, ms=4, label=label(*cell_key))
        drawn += 1
    ax.set_xticks(centres, [f"{lo}-{hi - 1}" for lo, hi in zip(edges[:-1], edges[1:], strict=True)])
    ax.set_xlabel("moving obstacles in the scenario")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    if drawn:
        ax.legend(fontsize=7, loc="best")
    return drawn


def plot_success_vs_obstacles(
    index: ResultIndex, settings: PlanningBenchSettings, planners: Sequence[str], predictors: Sequence[str], path: Path
) -> Path | None:
    """Success rate against the number of moving obstacles: every planner (left), the sweep planner's predictors."""
    plt = _plt()
    base, sweep = settings.baseline_predictor, settings.sweep_planner
    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 5.2), sharey=True)
    drawn = _success_panel(left, index, [(p, base) for p in planners], settings.obstacle_bins,
                           lambda p, _: _label(p))  # fmt: skip
    drawn += _success_panel(right, index, [(sweep, p) for p in predictors], settings.obstacle_bins,
                            lambda _, q: f"{sweep} + {q}: {PREDICTOR_LABELS.get(q, q)}")  # fmt: skip
    if not drawn:
        plt.close(fig)
        return None
    left.set_ylabel("success (reached, no contact) [%]")
    left.set_title(f"every planner with `{base}`", fontsize=10)
    right.set_title(f"`{sweep}` with every predictor", fontsize=10)
    fig.suptitle("Random mixed scenarios: success against obstacle count (95 % Wilson intervals)", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def path_figures(results: Sequence[TrialResult], settings: PlanningBenchSettings, out: Path) -> dict[str, Path]:
    """One paths figure per shipped scenario, from the episodes that kept their trace."""
    by_scenario: dict[str, dict[str, tuple[EpisodeTrace, dict[str, Any]]]] = defaultdict(dict)
    files: dict[str, str] = {}
    for r in results:
        if r.trace is not None and r.ok:
            by_scenario[r.trial.scenario_name][r.trial.planner] = (r.trace, r.row)
            files[r.trial.scenario_name] = r.trial.scenario
    paths = {}
    for name, traces in by_scenario.items():
        fname, caption = PATH_FIGURES.get(name, (f"{name}_paths.png", name))
        first = next(iter(traces.values()))[1]
        title = f"{caption} (seed {first['seed']}, predictor {first['predictor']}); x: first contact"
        paths[f"paths_{name}"] = plot_paths(_load(files[name]), traces, title, out / fname)
    return paths


# --------------------------------------------------------------------------------------------------------------
# The benchmark
# --------------------------------------------------------------------------------------------------------------


def build_tables(index: ResultIndex, results, settings: PlanningBenchSettings, planners, predictors, bars) -> dict:
    """Every markdown table of the report by name."""
    grid = random_grid(settings, planners, predictors)
    base = settings.baseline_predictor
    entries = paired_rows(index, settings.sweep_planner, base, predictors)
    narrow = [[_label(p), f"{s.successes}/{s.n}", s.collisions, s.timeouts]
              for p in planners if (s := index.summary("paper", NARROW_SCENARIO, p, base)) is not None]  # fmt: skip
    return {
        "bars": "\n".join(f"- {b.line()}" for b in bars),
        "table4": table4(index, base),
        "paper": paper_table(index, planners, base),
        "narrow": markdown_table(["planner", "reached without contact", "collided", "timed out"], narrow),
        "random": random_table(index, grid),
        "paired": "\n\n".join(
            t
            for t in (
                paired_table(entries, settings.sweep_planner, base),
                tracking_sentence(entries, settings.sweep_planner, base),
            )
            if t
        ),  # fmt: skip
        "obstacles": obstacle_table(index, grid, settings.obstacle_bins),
        "failed": failed_table(results),
    }


def _seeds_text(n: int) -> str:
    return "seed 0" if n == 1 else f"seeds 0-{n - 1}"


def _tables_markdown(tables: dict[str, str], settings: PlanningBenchSettings, missing: dict[str, str],
                     results: Sequence[TrialResult], elapsed_s: float) -> str:  # fmt: skip
    """The whole of ``tables.md``."""
    s = settings
    n_failed = sum(not r.ok for r in results)
    cap = "" if s.max_duration_s is None else f" Episodes capped at {s.max_duration_s:g} s (quick look)."
    intro = [
        "# Planning benchmark (Hassan & Saleem 2022, Table 4, and a seeded random benchmark)",
        "",
        f"{len(results)} episodes ({n_failed} failed) in {elapsed_s:.0f} s on {s.workers} worker process(es). "
        "Full closed loop (MuJoCo, rangefinders, detection, predictor, planner); an episode goes on after a contact "
        "and ends at the goal or the time limit. Success = reached without any contact; collision = any contact; "
        "timeout = not at the goal in time. Rates with 95 % Wilson intervals; path length and time to goal are "
        "means over successes; planner time per tick is pooled over every tick of a cell. Paper scenarios: "
        f"{_seeds_text(s.paper_seeds)}, narrow passage: {_seeds_text(s.narrow_seeds)}, with `{s.baseline_predictor}`. "
        f"Random benchmark: `{RANDOM_SCENARIO}` with episode {_seeds_text(s.episodes)} (planner tuning uses seeds "
        f"{TUNING_SEEDS[0]}-{TUNING_SEEDS[1]}: never the same scenarios).{cap}",
    ]
    if missing:
        intro += ["", "Skipped (not available here): " + "; ".join(f"{k} ({v})" for k, v in missing.items()) + "."]
    sections = [
        ("Acceptance bars (random benchmark)", tables["bars"]),
        ("Table 4 of the paper beside ours", tables["table4"]),
        ("Paper scenarios, every planner", tables["paper"]),
        ("Robustness in narrow passages (`narrow_passage`, k of n seeds)", tables["narrow"]),
        ("Random benchmark (`random_mixed`)", tables["random"]),
        ("How much better planning gets with better tracking (paired, same seeds)", tables["paired"]),
        ("Success against obstacle count (random benchmark)", tables["obstacles"]),
        ("Failed episodes", tables["failed"]),
    ]
    return markdown_document(intro, sections)


def run_planning_benchmark(
    out_dir: str | Path,
    settings: PlanningBenchSettings | None = None,
    progress: bool = True,
    runner: Callable[[Trial], TrialResult] | None = None,
    extra_trials: Sequence[Trial] = (),
) -> PlanningBenchReport:
    """Run the planning benchmark and write ``tables.md``, ``results.csv`` and the figures into ``out_dir``.

    Args:
        out_dir: output folder (created).
        settings: what to run (default: the full benchmark).
        progress: show a progress bar over episodes.
        runner: a function that runs one trial, in this process (default: the sweep runner's workers).
        extra_trials: more trials to run and report (tests use this to inject a failing one).
    """
    t0 = time.perf_counter()
    settings = settings or PlanningBenchSettings()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    planners, predictors, missing = available_components(settings)
    if settings.sweep_planner not in planners:
        missing[f"predictor sweep with {settings.sweep_planner}"] = f"{settings.sweep_planner} does not run"
    trials = make_trials(settings, planners, predictors) + list(extra_trials)
    results = run_trials(trials, settings.workers, progress, runner, out / "sweep")
    index = ResultIndex(results)
    bars = evaluate_bars(settings.bars, index)
    paths = {"csv": write_results_csv(out / "results.csv", results)}
    paths |= path_figures(results, settings, out)
    fig = plot_success_vs_obstacles(index, settings, planners, predictors, out / "success_vs_obstacles.png")
    if fig is not None:
        paths["success_vs_obstacles"] = fig
    elapsed = time.perf_counter() - t0
    tables = build_tables(index, results, settings, planners, predictors, bars)
    text = _tables_markdown(tables, settings, missing, results, elapsed)
    paths["tables"] = out / "tables.md"
    paths["tables"].write_text(text)
    return PlanningBenchReport(out, tables, text, bars, paths, results, planners, predictors, missing, elapsed,
                               replace(settings))  # fmt: skip
