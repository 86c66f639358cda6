"""Tracking benchmark: the paper's Tables 2-3 and Figs. 9c, 10, 12, plus where adaptive R must earn its place.

Every experiment runs the single-target filter of :func:`estimation.tracker.filter_trajectory` over simulated
(or real, ETH/UCY) trajectories with added noise, once per row of :data:`ROWS`, on the same noisy data:

* ``matched``        the paper's setting: the nominal sigma given to the filters is the true one. Motions
  ``linear`` (constant velocity, Table 2, CV Kalman filter) and ``unicycle`` / ``circular`` (Table 3, unicycle
  EKF); noise kinds white, pink, brown, blue (unit-variance coloured noise of :mod:`estimation.noise`, scaled by
  sigma) at every level of ``sigmas_m``.
* ``wrong-nominal``  white noise, nominal sigma 3x above and 3x below the true one (linear and unicycle).
* ``drift``          white noise whose sigma ramps linearly from ``drift_sigma_m[0]`` to ``drift_sigma_m[1]`` over
  the run; the nominal sigma is fixed at ``drift_nominal_m``; the oracle gets the true sigma per step.
* ``consistency``    the filter's own model (constant velocity driven by white acceleration of the filter's PSD,
  initial velocity from the filter's prior) under white noise, nominal = true: the one setting where ANEES has a
  textbook target (2 for the position) and bounds.
* ``eth-ucy``        real pedestrian tracks (ETH/UCY, at their native frame period) with white and pink noise.
* ``maneuver``       what a planner meets: piecewise coordinated turns, a figure-of-eight and stop-and-go motion,
  CV Kalman filter, nominal sigma ``maneuver_nominal_m`` and a true sigma of 1, 1/3 and 3 times it.
* ``eth-ucy-0.4``    the ETH/UCY tracks of the files recorded at 0.4 s (every file but ``biwi_eth.txt``), at that
  period, white noise: the period the SDAE was not trained at.
* ``heavy-tails``    linear motion and piecewise turns (CV Kalman filter) under Student-t noise (3 degrees of
  freedom) and white noise with 5 % clutter outliers (:func:`estimation.noise.heavy_tailed_noise`), nominal = sigma
  of the bulk: where a robust update (``TrackerSettings.robust_update``) has to earn its place.

Rows: the filters of :data:`ROWS`, plus ``hindsight`` (:mod:`estimation.hindsight`: the same Kalman filter with q
and the R scale tuned on the truth of the very run, the limit every other row is measured against as RMSE /
hindsight), the interacting-multiple-model filters ``imm`` / ``imm-sdae`` (:mod:`estimation.imm`) and rows with
their own filter settings (``EstimatorRow.tracker_overrides``): ``sdae-aq`` / ``fixed-aq`` adapt q per track
(``adaptive_q="whiteness"``), ``sdae-aq-huber`` adds the Huber update (``robust_update="huber"``), ``sdae-bank`` /
``fixed-bank`` run a bank of filters over q per track (``adaptive_q="bank"``, :mod:`estimation.q_bank`).

Metrics per run (:func:`estimation.metrics.tracking_metrics`): ISE, IAE (eq. 20-21), MAE, RMSE of the position,
the position ANEES, and the prediction error a planner sees (:func:`prediction_errors`): ADE and FDE of the path
predicted 1 s and 2 s ahead from the filter state every ``PREDICTION_EVERY_S`` (constant velocity from the state,
or the IMM's own mixture prediction). Summaries are the mean over seeds (tracks, for ETH/UCY) with a two-sided 95 %
Student-t interval, mean +- t_{0.975, n-1} s / sqrt(n).

Determinism: every random draw of run ``seed`` of an experiment comes from
``np.random.SeedSequence(base_seed, spawn_key=(experiment, motion, seed, purpose, ...))``: one trajectory per
(experiment, motion, seed), one unit-variance noise draw per noise kind (scaled by each sigma level), one
generator per particle-filter run; every row of a cell sees the same noisy data.
"""

from __future__ import annotations

import csv
import math
import os
import time
import warnings
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy import stats

from benchmarks.markdown import markdown_document, markdown_table
from estimation import DEFAULT_ESTIMATOR, models
from estimation.metrics import chi2_average_bounds, pcrb_position_rmse, tracking_metrics
from estimation.noise import (
    CLUTTER_PROBABILITY,
    CLUTTER_RADIUS_SIGMAS,
    HEAVY_TAILED_KINDS,
    STUDENT_T_DOF,
    colored_noise,
    heavy_tailed_noise,
)
from estimation.r_base import MeasurementNoiseEstimator
from estimation.r_estimators import R_ESTIMATORS
from estimation.registry import VARIANT_SETTINGS
from estimation.tracker import TrackerSettings, filter_trajectory
from sim.scenario import DATA_DIR_ENV  # folder holding eth_ucy/ (`make` sets it to ../shared/data; or --data-dir)

ETH_UCY_SOURCE = "the Trajectron++ repository, experiments/pedestrians/raw/raw/all_data"  # where to get the files
NEES_DECORRELATION_STEPS = 10  # NEES of the CV filter decorrelates over ~4-7 ticks (measured): ANEES bounds use T / 10
PREDICTION_HORIZONS_S = (1.0, 2.0)  # horizons of the ADE/FDE metrics [s]
PREDICTION_POINTS = 10  # points per horizon at which ADE averages the displacement (evenly spaced in (0, H]) [-]
PREDICTION_EVERY_S = 0.8  # a prediction starts from the filter state every this long (every k-th step) [s]
PREDICTION_WARMUP_S = 1.0  # no prediction from the first second of a track (a planner sees confirmed tracks) [s]
PREDICTION_METRICS = tuple(f"{m}_{h:g}s" for h in PREDICTION_HORIZONS_S for m in ("ade", "fde"))
FILTER_METRICS = ("ise", "iae", "mae", "rmse", "anees")  # the filtering metrics (the drift table's columns)
METRICS = (*FILTER_METRICS, *PREDICTION_METRICS)  # metric names of results.csv
TABLE_METRICS = ("ise", "iae", "mae", "rmse")  # columns per noise kind in Tables 2 and 3
METRIC_LABELS = {"ise": "ISE", "iae": "IAE", "mae": "MAE", "rmse": "RMSE", "anees": "ANEES"}
CSV_HEADER = ("experiment", "motion", "noise", "sigma", "nominal", "estimator", "seed", "metric", "value")

#: spawn-key codes of the experiments and motions (part of every seed: changing them changes every number)
EXPERIMENT_CODES = {"matched": 1, "wrong-nominal": 2, "drift": 3, "consistency": 4, "eth-ucy": 5, "maneuver": 6,
                    "eth-ucy-0.4": 7, "heavy-tails": 8}  # fmt: skip
MOTION_CODES = {"linear": 1, "unicycle": 2, "circular": 3, "cv-white-accel": 4, "pedestrian": 5, "turns": 6,
                "figure-eight": 7, "stop-and-go": 8}  # fmt: skip
ETH_EXPERIMENTS = ("eth-ucy", "eth-ucy-0.4")  # experiments on the ETH/UCY tracks (the seed is the track index)
MANEUVER_MOTIONS = ("turns", "figure-eight", "stop-and-go")  # motions of the maneuver experiment (CV filter)
NOISE_CODES = {"white": 0, "pink": 1, "brown": 2, "blue": 3, "student-t": 4, "clutter": 5}
#: clean trajectory generator (``training_data.clean_trajectories``) and filter model of each simulated motion
MOTION_SOURCES = {"linear": ("constant-velocity", "cv"), "unicycle": ("unicycle", "unicycle"),
                  "circular": ("circular", "unicycle")}  # fmt: skip


@dataclass(frozen=True)
class EstimatorRow:
    """One row of the tables: a filter (EKF or particle filter) with an R estimator.

    Attributes:
        label: row label in the tables (the paper's names where it has one).
        key: short name used in ``results.csv`` and the plots.
        r_name: registered R estimator name (``estimation.r_estimators.R_ESTIMATORS``).
        method: ``"ekf"``, ``"pf"``, ``"hindsight"`` (:mod:`estimation.hindsight`, R from ``r_name`` is unused)
            or ``"imm"`` (:mod:`estimation.imm` with the R estimator ``r_name``).
        tracker_overrides: (field, value) pairs of :class:`TrackerSettings` this row sets over the cell's filter
            settings (``"ekf"`` rows: e.g. adaptive Q, the robust update).
    """

    label: str
    key: str
    r_name: str
    method: str = "ekf"
    tracker_overrides: tuple[tuple[str, object], ...] = ()


#: the default tracker's filter over the TrackerSettings defaults: the registered ``sdae-bank``'s settings but for
#: how the planner's paths are made, which tracking does not score
BANK_OVERRIDES = tuple((k, v) for k, v in VARIANT_SETTINGS["sdae-bank"].items() if k != "adaptive_q_predictions")

ROWS: tuple[EstimatorRow, ...] = (
    EstimatorRow("SDAE-EKF (Adam)", "sdae", "sdae"),
    EstimatorRow("SDAE-EKF (SGD)", "sdae-sgd", "sdae-sgd"),
    EstimatorRow("SDAE-EKF (paper eq. 15)", "sdae-paper", "sdae-paper"),
    EstimatorRow("Conventional KF", "fixed", "fixed"),
    EstimatorRow("Particle filter", "pf", "fixed", "pf"),
    EstimatorRow("DAE-KF", "dae", "dae"),
    EstimatorRow("DAE-KF (paper eq. 15)", "dae-paper", "dae-paper"),
    EstimatorRow("Oracle-R KF", "oracle", "oracle"),
    EstimatorRow("Sage-Husa KF", "sage-husa", "sage-husa"),
    EstimatorRow("Innovation-based KF", "innovation", "innovation"),
    EstimatorRow("Variational-Bayes KF", "vb", "vb"),
    EstimatorRow("Hindsight-tuned KF (limit)", "hindsight", "fixed", "hindsight"),
    EstimatorRow("IMM (CV/CT/stationary)", "imm", "fixed", "imm"),
    EstimatorRow("IMM with SDAE R", "imm-sdae", "sdae", "imm"),
    EstimatorRow("SDAE-EKF, adaptive Q", "sdae-aq", "sdae", tracker_overrides=(("adaptive_q", "whiteness"),)),
    EstimatorRow(
        "SDAE-EKF, adaptive Q, Huber update",
        "sdae-aq-huber",
        "sdae",
        tracker_overrides=(("adaptive_q", "whiteness"), ("robust_update", "huber")),
    ),
    EstimatorRow("Conventional KF, adaptive Q", "fixed-aq", "fixed", tracker_overrides=(("adaptive_q", "whiteness"),)),
    EstimatorRow("SDAE-EKF, bank over q, Huber update", "sdae-bank", "sdae", tracker_overrides=BANK_OVERRIDES),
    EstimatorRow("Conventional KF, bank over q, Huber update", "fixed-bank", "fixed", tracker_overrides=BANK_OVERRIDES),
)  # new rows go at the end: a row's index is part of the particle filter's seed
ROW_BY_KEY = {row.key: row for row in ROWS}
#: rows run only in the paper's own settings (matched, ETH/UCY): the particle filter uses the fixed nominal R, so
#: elsewhere it would repeat the conventional KF at several times the cost; dae-paper only feeds Fig. 9c
PAPER_ONLY_KEYS = ("pf", "dae-paper")
PAPER_EXPERIMENTS = ("matched", "eth-ucy")
CLASSICAL_PEERS = ("sage-husa", "innovation", "vb")  # the classical adaptive peers of the drift bar
LIMIT_PEERS = ("sage-husa", "innovation", "vb", "imm")  # the classical adaptive peers of the hindsight bar
ADAPTIVE_KEYS = ("sdae", "sdae-sgd", "sdae-paper", "dae", "dae-paper", "sage-husa", "innovation", "vb")


def use_data_dir(folder: Path) -> None:
    """Read the ETH/UCY files from ``folder/eth_ucy`` (``--data-dir``): sets ``$SDAENAV_DATA``, which the sweep workers
    inherit. ``NotADirectoryError`` (one line, for a usage error) when ``folder`` is not a folder."""
    if not folder.is_dir():
        raise NotADirectoryError(f"--data-dir: {folder} is not a folder (it should hold eth_ucy/)")
    os.environ[DATA_DIR_ENV] = str(folder.resolve())


def default_eth_dir() -> Path | None:
    """``$SDAENAV_DATA/eth_ucy``, or ``None`` when the variable is unset."""
    root = os.environ.get(DATA_DIR_ENV)
    return Path(root) / "eth_ucy" if root else None


@dataclass(frozen=True)
class BenchmarkSettings:
    """What the tracking benchmark runs.

    Attributes:
        seeds: Monte Carlo runs per cell.
        duration_s: length of every simulated trajectory [s].
        dt_s: sample period of the simulated trajectories [s].
        noise_kinds: noise kinds of the matched experiment.
        sigmas_m: true noise sigma levels [m].
        nonlinear_motions: motions of Table 3.
        nominal_factors: nominal sigma / true sigma of the wrong-nominal experiment.
        wrong_nominal_motions: motions of the wrong-nominal experiment (``cv-white-accel``: the CV filter's own model).
        drift_motions: motions of the drift experiment.
        drift_sigma_m: (start, end) of the linear sigma ramp of the drift experiment [m].
        drift_nominal_m: nominal sigma of the drift experiment [m].
        eth_tracks: ETH/UCY tracks used (spread over the files).
        eth_min_samples: shortest ETH/UCY track used [samples].
        eth_noise_kinds: noise kinds added to the ETH/UCY tracks.
        eth_sigma_m: sigma of the noise added to the ETH/UCY tracks [m].
        eth_chunk: ETH/UCY tracks per work unit.
        eth_dir: folder of the ETH/UCY text files (default ``$SDAENAV_DATA/eth_ucy``).
        eth_native_period_s: frame period of the files of the ``eth-ucy-0.4`` experiment [s].
        eth04_noise_kinds: noise kinds added to the tracks of the ``eth-ucy-0.4`` experiment.
        maneuver_motions: motions of the maneuver experiment.
        maneuver_nominal_m: nominal sigma of the maneuver experiment [m].
        maneuver_sigma_factors: true sigma / nominal sigma of the maneuver experiment.
        heavy_tail_motions: motions of the heavy-tails experiment.
        heavy_tail_noise_kinds: noise kinds of the heavy-tails experiment (:data:`estimation.noise.HEAVY_TAILED_KINDS`).
        heavy_tail_sigma_m: sigma (of the unit-variance noise; nominal the same) of the heavy-tails experiment [m].
        hindsight_refine_evaluations: most filter runs of the hindsight row's Nelder-Mead refinement.
        pf_particles: particles of the particle-filter row.
        tracker: filter settings (process noise, priors) of every row.
        matched_accel_psd_m2ps3: white-acceleration PSD of the ``cv-white-accel`` truth and of its filters
            [m^2/s^3] (small enough that speeds stay in the 0.2-1.5 m/s range the networks were trained on).
        matched_speed_sigma_mps: sigma of each initial velocity component of that truth, and the filters'
            velocity prior there [m/s].
        base_seed: entropy of every seed sequence.
        workers: worker processes (1 = run in this process).
        fig12_sigma_m: true sigma of the Fig. 12 run [m].
        horizon_s: prediction horizon of Fig. 12 [s].
    """

    seeds: int = 20
    duration_s: float = 30.0
    dt_s: float = 0.1
    noise_kinds: tuple[str, ...] = ("white", "pink", "brown", "blue")
    sigmas_m: tuple[float, ...] = (0.05, 0.2)
    nonlinear_motions: tuple[str, ...] = ("unicycle", "circular")
    nominal_factors: tuple[float, ...] = (3.0, 1.0 / 3.0)
    wrong_nominal_motions: tuple[str, ...] = ("linear", "unicycle", "cv-white-accel")
    drift_motions: tuple[str, ...] = ("linear", "unicycle")
    drift_sigma_m: tuple[float, float] = (0.03, 0.3)
    drift_nominal_m: float = 0.1
    eth_tracks: int = 240
    eth_min_samples: int = 20
    eth_noise_kinds: tuple[str, ...] = ("white", "pink")
    eth_sigma_m: float = 0.1
    eth_chunk: int = 50
    eth_dir: Path | None = field(default_factory=default_eth_dir)
    eth_native_period_s: float = 0.4
    eth04_noise_kinds: tuple[str, ...] = ("white",)
    maneuver_motions: tuple[str, ...] = MANEUVER_MOTIONS
    maneuver_nominal_m: float = 0.1
    maneuver_sigma_factors: tuple[float, ...] = (1.0, 1.0 / 3.0, 3.0)
    heavy_tail_motions: tuple[str, ...] = ("linear", "turns")
    heavy_tail_noise_kinds: tuple[str, ...] = HEAVY_TAILED_KINDS
    heavy_tail_sigma_m: float = 0.1
    hindsight_refine_evaluations: int = 24
    pf_particles: int = 500
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    matched_accel_psd_m2ps3: float = 0.02
    matched_speed_sigma_mps: float = 0.6
    base_seed: int = 2022
    workers: int = field(default_factory=lambda: min(2, os.cpu_count() or 1))
    fig12_sigma_m: float = 0.05
    horizon_s: float = 1.5

    @classmethod
    def quick(cls, **overrides) -> BenchmarkSettings:
        """A small version: 5 seeds, 20 s runs, one sigma level (0.1 m), no circular path, 40 ETH/UCY tracks.

        The hindsight row refines with 6 Nelder-Mead runs instead of 24 (its RMSE about 1 % above the full search's).
        """
        values = dict(
            seeds=5,
            hindsight_refine_evaluations=6,
            duration_s=20.0,
            sigmas_m=(0.1,),
            fig12_sigma_m=0.1,
            nonlinear_motions=("unicycle",),
            eth_tracks=40,
            eth_chunk=20,
        )
        return cls(**(values | overrides))

    @property
    def n_steps(self) -> int:
        """Samples per simulated trajectory."""
        return int(round(self.duration_s / self.dt_s))


@dataclass(frozen=True)
class Cell:
    """One condition of an experiment, run for every seed (or ETH/UCY track) and every row.

    Attributes:
        experiment: key of :data:`EXPERIMENT_CODES`.
        motion: key of :data:`MOTION_CODES`.
        noise: noise kind.
        sigma_m: true sigma [m] (the ramp start for ``drift``).
        nominal_m: nominal sigma given to the filters [m].
        seeds: seeds (track indices for ``eth-ucy``) run in this cell.
        trace: keep the per-step filter output of these seeds (for the plots).
    """

    experiment: str
    motion: str
    noise: str
    sigma_m: float
    nominal_m: float
    seeds: tuple[int, ...]
    trace: tuple[int, ...] = ()

    def sigma_label(self, settings: BenchmarkSettings) -> str:
        """The ``sigma`` column of results.csv (``"0.03-0.3"`` for the drift ramp)."""
        if self.experiment == "drift":
            return f"{settings.drift_sigma_m[0]:g}-{settings.drift_sigma_m[1]:g}"
        return f"{self.sigma_m:g}"


@dataclass(frozen=True)
class RunTrace:
    """Per-step output of one run kept for the plots.

    Attributes:
        times_s: (T,) times [s].
        truth_m: (T, 2) true positions [m].
        x: (T, 4) filter state [x, y, vx, vy].
        P: (T, 4, 4) its covariance.
        R: (T, 2, 2) R used at each update [m^2].
        true_sigma_m: (T,) true noise sigma [m].
    """

    times_s: np.ndarray
    truth_m: np.ndarray
    x: np.ndarray
    P: np.ndarray  # noqa: N815 - the covariance's usual name
    R: np.ndarray  # noqa: N815
    true_sigma_m: np.ndarray


@dataclass
class CellResult:
    """What one cell returns: tidy records and the traces asked for.

    Attributes:
        cell: the cell.
        records: (estimator key, seed, metric, value) per run and metric.
        traces: {(estimator key, seed): RunTrace}.
        seconds: wall time of the cell [s].
        cpu_seconds: CPU time of the cell's process [s] (the wall time without other processes' share).
    """

    cell: Cell
    records: list[tuple[str, int, str, float]]
    traces: dict[tuple[str, int], RunTrace] = field(default_factory=dict)
    seconds: float = 0.0
    cpu_seconds: float = 0.0


@dataclass(frozen=True)
class BarVerdict:
    """One acceptance bar of the benchmark, measured (nothing is tuned to pass it).

    Attributes:
        name: what the bar demands.
        passed: whether every condition of the bar holds.
        detail: the figures behind the verdict.
    """

    name: str
    passed: bool
    detail: str

    def line(self) -> str:
        """``PASS``/``FAIL`` line with the figures."""
        return f"{'PASS' if self.passed else 'FAIL'}  {self.name}: {self.detail}"


@dataclass
class BenchmarkReport:
    """Result of :func:`run_tracking_benchmark`.

    Attributes:
        out_dir: output folder.
        tables: markdown tables by name (``table2``, ``table3``, ``wrong_nominal``, ``drift``, ``consistency``,
            ``eth_ucy``, ``ordering``, ``bars``).
        tables_md: the whole of ``tables.md``.
        bars: the bar verdicts.
        paths: written files by name (``tables``, ``csv``, and one per figure).
        rows: the rows that ran.
        missing_rows: rows skipped because their R estimator is not available, with the reason.
        elapsed_s: wall time of the benchmark [s].
        settings: what ran.
        cell_seconds: summed wall time of the cells of each experiment [s] (over all workers).
        cell_cpu_seconds: summed CPU time of the cells of each experiment [s].
        limit_bars: the bars against the hindsight limit and on ETH/UCY at 0.4 s (issue 7).
    """

    out_dir: Path
    tables: dict[str, str]
    tables_md: str
    bars: list[BarVerdict]
    paths: dict[str, Path]
    rows: list[EstimatorRow]
    missing_rows: dict[str, str]
    elapsed_s: float
    settings: BenchmarkSettings
    cell_seconds: dict[str, float] = field(default_factory=dict)
    cell_cpu_seconds: dict[str, float] = field(default_factory=dict)
    limit_bars: list[BarVerdict] = field(default_factory=list)


# --------------------------------------------------------------------------------------------------------------
# Estimators
# --------------------------------------------------------------------------------------------------------------


def _network_factories() -> dict[str, Callable[..., MeasurementNoiseEstimator]]:
    """The SDAE/DAE R estimator factories (importing ``estimation.sdae_r`` registers them where it does)."""
    try:
        import estimation.sdae_r as sdae_r
    except ImportError:
        return {}
    return dict(getattr(sdae_r, "SDAE_R_ESTIMATORS", {}))


def r_estimator_factory(name: str) -> Callable[..., MeasurementNoiseEstimator]:
    """The factory of the R estimator ``name``: the registry first, then the SDAE module's own table.

    Raises ``KeyError`` for an unknown name.
    """
    if name not in R_ESTIMATORS:
        network = _network_factories()
        if name in R_ESTIMATORS:
            return R_ESTIMATORS[name]
        if name in network:
            return network[name]
        raise KeyError(name)
    return R_ESTIMATORS[name]


def available_rows(rows: Sequence[EstimatorRow] = ROWS) -> tuple[list[EstimatorRow], dict[str, str]]:
    """The rows whose R estimator can be built here, and the reason each other row cannot."""
    ok, missing = [], {}
    for row in rows:
        try:
            r_estimator_factory(row.r_name)()
        except Exception as exc:  # noqa: BLE001 - a missing checkpoint or module skips the row, with its reason
            missing[row.key] = f"{type(exc).__name__}: {exc}"
            continue
        ok.append(row)
    return ok, missing


# --------------------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------------------


def seed_sequence(base_seed: int, experiment: str, motion: str, seed: int, *purpose: int) -> np.random.SeedSequence:
    """The seed sequence of one draw: (experiment, motion, seed) plus a purpose path (0 truth, 1 noise, 2 PF)."""
    key = (EXPERIMENT_CODES[experiment], MOTION_CODES[motion], int(seed), *map(int, purpose))
    return np.random.SeedSequence(base_seed, spawn_key=key)


def _rng(settings: BenchmarkSettings, cell: Cell, seed: int, *purpose: int) -> np.random.Generator:
    """Generator of ``purpose`` for ``seed`` of ``cell``."""
    return np.random.default_rng(seed_sequence(settings.base_seed, cell.experiment, cell.motion, seed, *purpose))


def cv_white_acceleration_trajectory(
    n_steps: int, dt_s: float, accel_psd_m2ps3: float, speed_sigma_mps: float, rng: np.random.Generator
) -> np.ndarray:
    """Positions (n, 2) of x_{k+1} = F x_k + w_k, w_k ~ N(0, Q(dt)) (the CV filter's own model), v_0 ~ N(0, s^2 I)."""
    f = models.cv_transition(dt_s)
    chol = np.linalg.cholesky(models.cv_process_noise(dt_s, accel_psd_m2ps3) + 1e-18 * np.eye(4))
    kicks = rng.standard_normal((n_steps, 4)) @ chol.T
    x = np.zeros((n_steps, 4))
    x[0, 2:] = speed_sigma_mps * rng.standard_normal(2)
    for k in range(1, n_steps):
        x[k] = f @ x[k - 1] + kicks[k]
    return x[:, :2]


def tracker_settings_for(cell: Cell, settings: BenchmarkSettings) -> TrackerSettings:
    """Filter settings of ``cell``: the benchmark's, with the truth's own PSD and prior for ``cv-white-accel``."""
    if cell.motion != "cv-white-accel":
        return settings.tracker
    return replace(
        settings.tracker,
        accel_psd_m2ps3=settings.matched_accel_psd_m2ps3,
        init_speed_sigma_mps=settings.matched_speed_sigma_mps,
    )


def piecewise_turn_trajectory(n_steps: int, dt_s: float, rng: np.random.Generator) -> np.ndarray:
    """Positions (n, 2) of piecewise coordinated turns: constant speed, a new turn rate every 2-5 s.

    Speed U(0.5, 1.5) m/s; each segment is straight (probability 1/3) or turns at +-U(0.3, 1.0) rad/s; integrated
    exactly per step (:func:`estimation.models.unicycle_motion`, state [x, y, theta, v, omega]).
    """
    x = np.array([*rng.uniform(-5.0, 5.0, 2), rng.uniform(-math.pi, math.pi), rng.uniform(0.5, 1.5), 0.0])
    out = np.empty((n_steps, 2))
    segment_end_s = 0.0
    for k in range(n_steps):
        if k * dt_s >= segment_end_s:
            segment_end_s += rng.uniform(2.0, 5.0)
            turning = rng.uniform() >= 1.0 / 3.0
            x[4] = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.0) if turning else 0.0
        out[k] = x[:2]
        x = models.unicycle_motion(x, dt_s)
    return out


def figure_eight_trajectory(n_steps: int, dt_s: float, rng: np.random.Generator) -> np.ndarray:
    """Positions (n, 2) on a figure-of-eight (lemniscate of Gerono) p = c + A Rot(a) [sin(phi), sin(phi) cos(phi)].

    A U(3, 5) m, phi = phi0 + w t with w U(0.15, 0.25) rad/s (speeds about 0.3-1.4 m/s), random rotation a.
    """
    amplitude, w = rng.uniform(3.0, 5.0), rng.uniform(0.15, 0.25)
    phi = rng.uniform(0.0, 2.0 * math.pi) + w * dt_s * np.arange(n_steps)
    a = rng.uniform(-math.pi, math.pi)
    local = amplitude * np.stack([np.sin(phi), np.sin(phi) * np.cos(phi)], axis=1)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return rng.uniform(-5.0, 5.0, 2) + local @ rot.T


def stop_and_go_trajectory(n_steps: int, dt_s: float, rng: np.random.Generator) -> np.ndarray:
    """Positions (n, 2) of ``sim.motion.StopAndGoMotion``: U(0.5, 1.5) m/s for U(2, 4) s, then standing U(1, 3) s."""
    from sim.motion import StopAndGoMotion

    heading, speed = rng.uniform(-math.pi, math.pi), rng.uniform(0.5, 1.5)
    velocity = (speed * math.cos(heading), speed * math.sin(heading))
    motion = StopAndGoMotion(tuple(rng.uniform(-5.0, 5.0, 2)), velocity, rng.uniform(2.0, 4.0), rng.uniform(1.0, 3.0))
    return motion.states(dt_s * np.arange(n_steps))[0]


MANEUVER_TRUTHS = {"turns": piecewise_turn_trajectory, "figure-eight": figure_eight_trajectory,
                   "stop-and-go": stop_and_go_trajectory}  # fmt: skip


def simulated_truth(settings: BenchmarkSettings, cell: Cell, seed: int) -> np.ndarray:
    """The clean trajectory (T, 2) of ``seed`` for the motion of ``cell``."""
    from estimation.training_data import clean_trajectories

    rng = _rng(settings, cell, seed, 0)
    if cell.motion in MANEUVER_TRUTHS:
        return MANEUVER_TRUTHS[cell.motion](settings.n_steps, settings.dt_s, rng)
    if cell.motion == "cv-white-accel":
        trk = tracker_settings_for(cell, settings)
        return cv_white_acceleration_trajectory(
            settings.n_steps, settings.dt_s, trk.accel_psd_m2ps3, trk.init_speed_sigma_mps, rng
        )
    generator, _ = MOTION_SOURCES[cell.motion]
    return clean_trajectories(generator, 1, settings.n_steps, rng, dt_s=settings.dt_s)[0]


def true_sigma_series(settings: BenchmarkSettings, cell: Cell, n_steps: int) -> np.ndarray:
    """True noise sigma per step (T,) [m]: constant, or the linear ramp of the drift experiment."""
    if cell.experiment == "drift":
        return np.linspace(*settings.drift_sigma_m, n_steps)
    return np.full(n_steps, cell.sigma_m)


def unit_noise(settings: BenchmarkSettings, cell: Cell, seed: int, n_steps: int) -> np.ndarray:
    """Unit-variance noise (T, 2) of the cell's kind, independent per axis (same for every sigma level)."""
    rng = _rng(settings, cell, seed, 1, NOISE_CODES[cell.noise])
    if cell.noise in HEAVY_TAILED_KINDS:
        return heavy_tailed_noise(cell.noise, n_steps, rng)
    return colored_noise(cell.noise, (2, n_steps), rng).T


def eth_ucy_files(settings: BenchmarkSettings, frame_period_s: float | None = None) -> list[Path]:
    """The ETH/UCY text files of ``settings.eth_dir`` (only those recorded at ``frame_period_s`` when given).

    Raises ``FileNotFoundError`` (one line: where to get the data) when there are none.
    """
    from estimation.training_data import eth_ucy_frame_period_s

    folder = settings.eth_dir
    files = sorted(Path(folder).glob("*.txt")) if folder is not None else []
    if frame_period_s is not None:
        files = [f for f in files if abs(eth_ucy_frame_period_s(f) - frame_period_s) < 1e-9]
    if not files:
        where = f"in {folder}" if folder is not None else f"({DATA_DIR_ENV} is unset)"
        raise FileNotFoundError(f"no ETH/UCY track files (*.txt) {where}: set {DATA_DIR_ENV} (or --data-dir) to "
                                f"the folder holding eth_ucy/ (files 'frame ped x y': {ETH_UCY_SOURCE})")  # fmt: skip
    return files


def eth_ucy_tracks(
    settings: BenchmarkSettings, experiment: str = "eth-ucy"
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The ETH/UCY tracks of ``experiment``: (file name, times (n,), positions (n, 2)), spread evenly over the files.

    Every track with at least ``eth_min_samples`` samples is eligible; each file contributes up to
    ceil(eth_tracks / n_files) tracks drawn at random (seeded), and the pool is cut to ``eth_tracks``. ``eth-ucy``
    reads every file at its own frame period, ``eth-ucy-0.4`` only the files recorded at ``eth_native_period_s``.
    No tracks when ``eth_tracks`` is 0; ``FileNotFoundError`` when the files are missing.
    """
    from estimation.training_data import read_eth_ucy

    if settings.eth_tracks <= 0:
        return []
    period = settings.eth_native_period_s if experiment == "eth-ucy-0.4" else None
    files = eth_ucy_files(settings, period)
    rng = np.random.default_rng(seed_sequence(settings.base_seed, experiment, "pedestrian", 0, 9))
    quota = math.ceil(settings.eth_tracks / len(files))
    pool = []
    for path in files:
        tracks = [(path.name, t, xy) for t, xy in read_eth_ucy(path).values() if len(t) >= settings.eth_min_samples]
        pool.extend(tracks[i] for i in sorted(rng.permutation(len(tracks))[:quota]))
    keep = sorted(rng.permutation(len(pool))[: settings.eth_tracks])
    return [pool[i] for i in keep]


# --------------------------------------------------------------------------------------------------------------
# Running a cell
# --------------------------------------------------------------------------------------------------------------


def filter_model(cell: Cell) -> str:
    """Motion model of the filters of ``cell``: the unicycle EKF for the nonlinear motions, else CV."""
    return MOTION_SOURCES[cell.motion][1] if cell.motion in MOTION_SOURCES else "cv"


def run_row(
    row: EstimatorRow,
    times_s: np.ndarray,
    measurements_m: np.ndarray,
    model: str,
    nominal_m: float,
    true_sigma_m: np.ndarray,
    settings: BenchmarkSettings,
    pf_rng: np.random.Generator | None = None,
    tracker: TrackerSettings | None = None,
    truth_m: np.ndarray | None = None,
):
    """Filter one noisy series with ``row``; returns the :class:`estimation.tracker.FilterResult`.

    The ``hindsight`` row needs ``truth_m`` (T, 2): it tunes its q and R scale on it.
    """
    from estimation.pf import PfSettings

    if row.method == "hindsight":
        from estimation.hindsight import HindsightSettings, hindsight_filter

        if truth_m is None:
            raise ValueError("the hindsight row needs the truth (truth_m)")
        search = HindsightSettings(refine_evaluations=settings.hindsight_refine_evaluations)
        return hindsight_filter(times_s, measurements_m, truth_m, model, nominal_m, tracker or settings.tracker,
                                search).result  # fmt: skip
    if row.method == "imm":
        from estimation.imm import filter_trajectory_imm

        return filter_trajectory_imm(times_s, measurements_m, r_estimator_factory(row.r_name)(),
                                     nominal_sigma_m=nominal_m, true_sigma_m=true_sigma_m,
                                     snapshot_steps=prediction_origins(times_s))  # fmt: skip
    tracker = tracker or settings.tracker
    if row.tracker_overrides:
        tracker = replace(tracker, **dict(row.tracker_overrides))
    return filter_trajectory(
        times_s,
        measurements_m,
        model,
        r_estimator_factory(row.r_name)(),
        tracker,
        nominal_sigma_m=nominal_m,
        true_sigma_m=true_sigma_m,
        method=row.method,
        pf_settings=PfSettings(n_particles=settings.pf_particles),
        rng=pf_rng,
    )


def position_nees(err_m: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """NEES e^T P^-1 e (T,) of position errors (T, 2) and covariances (T, 2, 2); +inf where P is singular.

    A particle filter whose particles have collapsed onto one point claims zero uncertainty: its NEES is infinite,
    and is reported so rather than regularised away.
    """
    a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det = a * d - b * b
    singular = ~(det > 1e-12 * np.square(a + d))
    safe = np.where(singular, 1.0, det)
    ex, ey = err_m[:, 0], err_m[:, 1]
    nees = (d * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / safe
    return np.where(singular, np.inf, nees)


def prediction_origins(times_s: np.ndarray) -> tuple[int, ...]:
    """Steps a prediction starts from: every k-th step (k dt ~ ``PREDICTION_EVERY_S``) after the warm-up.

    Only steps with the whole longest horizon inside the run count (the truth must be known there).
    """
    times = np.asarray(times_s, dtype=float)
    if len(times) < 2:
        return ()
    dt = float(np.median(np.diff(times)))
    every = max(1, int(round(PREDICTION_EVERY_S / dt)))
    first = int(np.searchsorted(times, times[0] + PREDICTION_WARMUP_S - 1e-9))
    last_t = times[-1] - max(PREDICTION_HORIZONS_S) + 1e-9
    return tuple(k for k in range(first, len(times), every) if times[k] <= last_t)


def prediction_errors(times_s: np.ndarray, truth_m: np.ndarray, result) -> dict[str, float]:
    """ADE and FDE [m] of the predicted path ``PREDICTION_HORIZONS_S`` ahead, averaged over the prediction origins.

    From each origin step k the path is predicted at ``PREDICTION_POINTS`` evenly spaced lead times in (0, H]: with
    the filter's own mixture (``result.snapshots``, the IMM) where it has one, else by constant velocity from the
    state [x, y, vx, vy]. The truth between samples is linearly interpolated. ADE is the mean displacement over the
    lead times, FDE the displacement at H. NaN when no origin has the whole horizon inside the run.
    """
    times, truth = np.asarray(times_s, dtype=float), np.asarray(truth_m, dtype=float)
    snapshots = getattr(result, "snapshots", None) or {}
    errors: dict[str, list[float]] = {m: [] for m in PREDICTION_METRICS}
    for k in prediction_origins(times):
        if not np.all(np.isfinite(result.x[k])):
            continue
        for horizon in PREDICTION_HORIZONS_S:
            lead = horizon * np.arange(1, PREDICTION_POINTS + 1) / PREDICTION_POINTS
            if k in snapshots:
                from estimation.imm import predict_path

                means = predict_path(snapshots[k], lead)[0]
            else:
                means = result.x[k, :2] + lead[:, None] * result.x[k, 2:4]
            t = times[k] + lead
            true_xy = np.stack([np.interp(t, times, truth[:, 0]), np.interp(t, times, truth[:, 1])], axis=1)
            dist = np.linalg.norm(means - true_xy, axis=1)
            errors[f"ade_{horizon:g}s"].append(float(np.mean(dist)))
            errors[f"fde_{horizon:g}s"].append(float(dist[-1]))
    return {m: float(np.mean(v)) if v else math.nan for m, v in errors.items()}


def run_metrics(times_s: np.ndarray, truth_m: np.ndarray, result) -> dict[str, float]:
    """ISE, IAE, MAE, RMSE, position ANEES (+inf if the filter ever claims a singular P), ADE/FDE of one run."""
    est = result.x[:, :2]
    m = tracking_metrics(times_s, truth_m, est)
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(result.P[:, :2, :2].reshape(len(est), 4)), axis=1)
    nees = position_nees(est[ok] - truth_m[ok], result.P[ok][:, :2, :2])
    anees = float(np.mean(nees)) if nees.size else math.nan
    out = {"ise": m["ise"], "iae": m["iae"], "mae": m["mae"], "rmse": m["rmse"], "anees": anees}
    return out | prediction_errors(times_s, truth_m, result)


def _run_series(cell, seed, times, truth, sigma, settings, rows, out: CellResult) -> None:
    """Add noise of the cell to ``truth`` and run every row on it; append records (and traces) to ``out``."""
    z = truth + sigma[:, None] * unit_noise(settings, cell, seed, len(times))
    model = filter_model(cell)
    for i, row in enumerate(rows):
        pf_rng = _rng(settings, cell, seed, 2, NOISE_CODES[cell.noise], i, round(1e6 * cell.nominal_m))
        pf_rng = pf_rng if row.method == "pf" else None
        res = run_row(
            row, times, z, model, cell.nominal_m, sigma, settings, pf_rng, tracker_settings_for(cell, settings), truth
        )
        for metric, value in run_metrics(times, truth, res).items():
            out.records.append((row.key, seed, metric, float(value)))
        if seed in cell.trace:
            out.traces[(row.key, seed)] = RunTrace(times, truth, res.x, res.P, res.R, sigma)


def rows_for(experiment: str, rows: Sequence[EstimatorRow]) -> list[EstimatorRow]:
    """The rows that run in ``experiment`` (:data:`PAPER_ONLY_KEYS` only in :data:`PAPER_EXPERIMENTS`)."""
    return [r for r in rows if experiment in PAPER_EXPERIMENTS or r.key not in PAPER_ONLY_KEYS]


def run_cell(cell: Cell, settings: BenchmarkSettings, rows: Sequence[EstimatorRow]) -> CellResult:
    """Run every row of the cell's experiment (:func:`rows_for`) over every seed (or ETH/UCY track) of ``cell``."""
    t0, cpu0 = time.perf_counter(), time.process_time()
    rows = rows_for(cell.experiment, rows)
    out = CellResult(cell, [])
    if cell.experiment in ETH_EXPERIMENTS:
        tracks = eth_ucy_tracks(settings, cell.experiment)
        for seed in cell.seeds:
            _, times, truth = tracks[seed]
            sigma = np.full(len(times), cell.sigma_m)
            _run_series(cell, seed, times, truth, sigma, settings, rows, out)
    else:
        times = np.arange(settings.n_steps) * settings.dt_s
        sigma = true_sigma_series(settings, cell, settings.n_steps)
        for seed in cell.seeds:
            _run_series(cell, seed, times, simulated_truth(settings, cell, seed), sigma, settings, rows, out)
    out.seconds = time.perf_counter() - t0
    out.cpu_seconds = time.process_time() - cpu0
    return out


def _matched_and_wrong_cells(settings: BenchmarkSettings, seeds: tuple[int, ...]) -> list[Cell]:
    """Cells of the matched (Tables 2-3) and wrong-nominal experiments; seed 0 of the Fig. 12 cells is traced."""
    cells = []
    for motion in ("linear", *settings.nonlinear_motions):
        for sigma in settings.sigmas_m:
            for kind in settings.noise_kinds:
                fig12 = motion == "linear" and kind == "white" and sigma == settings.fig12_sigma_m
                cells.append(Cell("matched", motion, kind, sigma, sigma, seeds, (0,) if fig12 else ()))
    for motion in settings.wrong_nominal_motions:
        for sigma in settings.sigmas_m:
            for factor in settings.nominal_factors:
                trace = (0,) if motion == "linear" and sigma == settings.fig12_sigma_m else ()
                cells.append(Cell("wrong-nominal", motion, "white", sigma, factor * sigma, seeds, trace))
    return cells


def make_cells(settings: BenchmarkSettings, n_eth_tracks: int, n_eth04_tracks: int = 0) -> list[Cell]:
    """Every cell of the benchmark, in table order (ETH/UCY tracks in chunks of ``eth_chunk``)."""
    seeds = tuple(range(settings.seeds))
    cells = _matched_and_wrong_cells(settings, seeds)
    for motion in settings.drift_motions:
        cells.append(Cell("drift", motion, "white", settings.drift_sigma_m[0], settings.drift_nominal_m, seeds, seeds))
    for sigma in settings.sigmas_m:
        cells.append(Cell("consistency", "cv-white-accel", "white", sigma, sigma, seeds))
    step = settings.eth_chunk
    chunks = [tuple(range(i, min(i + step, n_eth_tracks))) for i in range(0, n_eth_tracks, step)]
    for kind in settings.eth_noise_kinds:
        for chunk in chunks:
            cells.append(Cell("eth-ucy", "pedestrian", kind, settings.eth_sigma_m, settings.eth_sigma_m, chunk))
    nominal = settings.maneuver_nominal_m
    for motion in settings.maneuver_motions:
        for factor in settings.maneuver_sigma_factors:
            cells.append(Cell("maneuver", motion, "white", round(factor * nominal, 12), nominal, seeds))
    chunks = [tuple(range(i, min(i + step, n_eth04_tracks))) for i in range(0, n_eth04_tracks, step)]
    for kind in settings.eth04_noise_kinds:
        for chunk in chunks:
            cells.append(Cell("eth-ucy-0.4", "pedestrian", kind, settings.eth_sigma_m, settings.eth_sigma_m, chunk))
    for motion in settings.heavy_tail_motions:
        for kind in settings.heavy_tail_noise_kinds:
            sigma = settings.heavy_tail_sigma_m
            cells.append(Cell("heavy-tails", motion, kind, sigma, sigma, seeds))
    return cells


def cell_unit_settings(cell: Cell, settings: BenchmarkSettings, row: EstimatorRow, seed: int) -> dict:
    """The sweep unit (``sim.sweep_units``, kind ``tracking``) of one row and seed of ``cell``.

    Benchmark and filter settings enter only where they differ from the defaults, so a unit's id is the same
    whatever settings object it came from.
    """
    from dataclasses import fields

    from sim.sweep_units import TRACKING_BENCH_FIELDS

    unit = {"experiment": cell.experiment, "motion": cell.motion, "noise": cell.noise, "sigma_m": cell.sigma_m,
            "nominal_m": cell.nominal_m, "estimator": row.key, "seed": int(seed)}  # fmt: skip
    defaults = BenchmarkSettings()
    for name in TRACKING_BENCH_FIELDS:
        value = getattr(settings, name)
        if value != getattr(defaults, name):
            unit[name] = str(Path(value).resolve()) if isinstance(value, Path) else _plain(value)
    for f in fields(TrackerSettings):
        value = getattr(settings.tracker, f.name)
        if value != getattr(defaults.tracker, f.name):
            unit[f"tracker.{f.name}"] = _plain(value)
    return unit


def _plain(value):
    return list(value) if isinstance(value, tuple) else value


def _run_cells(
    cells: list[Cell], settings: BenchmarkSettings, rows, progress: bool, sweep_dir: Path | None = None
) -> list[CellResult]:
    """Run ``cells`` on the sweep runner (``sim.sweep``: one unit per row and seed, ``settings.workers`` processes).

    The units' rows land in ``sweep_dir`` (``results.parquet``, ``results.csv``; a fresh folder every run, since a
    code change keeps the units' ids) and come back as the cells' records (and, for the traced seeds, the per-step
    series of the plots), in cell order; a failed unit raises.
    """
    import shutil
    import tempfile

    from sim.sweep import make_spec, run_sweep

    points, owners = [], []
    for i, cell in enumerate(cells):
        for seed in cell.seeds:
            for row in rows_for(cell.experiment, rows):
                unit = cell_unit_settings(cell, settings, row, seed)
                points.append(unit | {"record": ["trace"]} if seed in cell.trace else unit)  # the plots' series
                owners.append((i, row.key, seed))
    spec = make_spec("bench_tracking", "tracking", points, check=False)  # valid by construction
    folder = Path(sweep_dir) if sweep_dir is not None else Path(tempfile.mkdtemp(prefix="bench_tracking_"))
    shutil.rmtree(folder, ignore_errors=True)
    run = run_sweep(spec, folder, workers=settings.workers, progress=progress)
    by_id = {r["unit_id"]: r for r in run.rows}
    results = [CellResult(cell, []) for cell in cells]
    for unit, (i, key, seed) in zip(spec.units, owners, strict=True):
        row = by_id.get(unit.unit_id, {"status": "failed", "error": "no result"})
        if row["status"] != "ok":
            raise RuntimeError(f"tracking run {key} seed {seed} of {cells[i]} failed: {row['error']}")
        results[i].records += [(key, seed, metric, float(row[metric])) for metric in METRICS]
        results[i].seconds += row["unit_wall_s"]
        results[i].cpu_seconds += row.get("unit_cpu_s", row["unit_wall_s"])
        if seed in cells[i].trace:
            series = [np.asarray(row[f"trace_{k}"], dtype=float) for k in ("times_s", "truth_m", "x", "P", "R")]
            results[i].traces[(key, seed)] = RunTrace(*series, np.asarray(row["trace_true_sigma_m"], dtype=float))
    if sweep_dir is None:
        shutil.rmtree(folder, ignore_errors=True)
    return results


# --------------------------------------------------------------------------------------------------------------
# Summaries
# --------------------------------------------------------------------------------------------------------------


def mean_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float, int]:
    """Mean, half-width of its two-sided Student-t interval and count of the non-NaN ``values`` (inf: no interval)."""
    v = np.asarray(values, dtype=float)
    v = v[~np.isnan(v)]
    if np.any(np.isinf(v)):
        return float(np.mean(v)), math.nan, int(v.size)
    if v.size == 0:
        return math.nan, math.nan, 0
    if v.size == 1:
        return float(v[0]), math.nan, 1
    half = stats.t.ppf(0.5 + confidence / 2, v.size - 1) * np.std(v, ddof=1) / math.sqrt(v.size)
    return float(np.mean(v)), float(half), int(v.size)


CellKey = tuple[str, str, str, float, float]  # (experiment, motion, noise, sigma, nominal)


class ResultTable:
    """All per-run values, indexed by cell, estimator and metric."""

    def __init__(self, results: Sequence[CellResult]):
        self.values: dict[tuple[CellKey, str, str], dict[int, float]] = defaultdict(dict)
        self.traces: dict[tuple[CellKey, str, int], RunTrace] = {}
        self.cells: dict[CellKey, Cell] = {}
        for res in results:
            key = self.key(res.cell)
            self.cells[key] = res.cell
            for est, seed, metric, value in res.records:
                self.values[(key, est, metric)][seed] = value
            for (est, seed), trace in res.traces.items():
                self.traces[(key, est, seed)] = trace

    @staticmethod
    def key(cell: Cell) -> CellKey:
        """The cell key of ``cell`` (ETH/UCY chunks share one key)."""
        return (cell.experiment, cell.motion, cell.noise, round(cell.sigma_m, 9), round(cell.nominal_m, 9))

    def per_seed(self, key: CellKey, est: str, metric: str) -> dict[int, float]:
        """{seed: value} of one cell, estimator and metric (empty when absent)."""
        return self.values.get((key, est, metric), {})

    def summary(self, key: CellKey, est: str, metric: str) -> tuple[float, float, int]:
        """Mean, 95 % half-width and count over seeds."""
        return mean_interval(list(self.per_seed(key, est, metric).values()))

    def mean(self, key: CellKey, est: str, metric: str) -> float:
        """Mean over seeds (NaN when absent)."""
        return self.summary(key, est, metric)[0]

    def paired_difference(self, key: CellKey, a: str, b: str, metric: str) -> tuple[float, float, int]:
        """Mean and 95 % half-width of a - b over the seeds both have (paired)."""
        va, vb = self.per_seed(key, a, metric), self.per_seed(key, b, metric)
        common = sorted(set(va) & set(vb))
        return mean_interval([va[s] - vb[s] for s in common])


def fmt_value(mean: float, half: float) -> str:
    """``mean ± half`` with three significant digits (``n/a`` when missing)."""
    if not math.isfinite(mean):
        return "n/a"
    if not math.isfinite(half):
        return f"{mean:.3g}"
    return f"{mean:.3g} ± {half:.2g}"


def write_results_csv(path: Path, results: Sequence[CellResult], settings: BenchmarkSettings) -> Path:
    """Write the tidy long-format ``results.csv`` (one row per run and metric) and return its path."""
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CSV_HEADER)
        for res in results:
            c = res.cell
            prefix = (c.experiment, c.motion, c.noise, c.sigma_label(settings), f"{c.nominal_m:g}")
            for est, seed, metric, value in res.records:
                writer.writerow((*prefix, est, seed, metric, f"{value:.6g}"))
    return path


def paper_table(table: ResultTable, rows, motion: str, sigma: float, kinds: Sequence[str], caption: str) -> str:
    """Table 2/3 layout: rows x (ISE, IAE, MAE, RMSE per noise kind) of the matched experiment."""
    header = ["Algorithm"] + [f"{METRIC_LABELS[m]} {kind}" for kind in kinds for m in TABLE_METRICS]
    body = []
    for row in rows:
        cells = []
        for kind in kinds:
            key = ("matched", motion, kind, round(sigma, 9), round(sigma, 9))
            cells += [fmt_value(*table.summary(key, row.key, m)[:2]) for m in TABLE_METRICS]
        body.append([row.label, *cells])
    return f"**{caption}**\n\n" + markdown_table(header, body)


def wrong_nominal_table(table: ResultTable, rows, settings: BenchmarkSettings, metric: str) -> str:
    """Rows x (motion, sigma, nominal factor) of the wrong-nominal experiment for one metric."""
    keys, header = [], ["Algorithm"]
    for motion in settings.wrong_nominal_motions:
        for sigma in settings.sigmas_m:
            for factor in settings.nominal_factors:
                keys.append(("wrong-nominal", motion, "white", round(sigma, 9), round(factor * sigma, 9)))
                header.append(f"{motion} σ={sigma:g} nominal={factor * sigma:.3g}")
    body = [[row.label] + [fmt_value(*table.summary(k, row.key, metric)[:2]) for k in keys] for row in rows]
    return markdown_table(header, body)


def drift_table(table: ResultTable, rows, settings: BenchmarkSettings) -> str:
    """Rows x (ISE, IAE, MAE, RMSE, ANEES) per motion of the drift experiment."""
    header, keys = ["Algorithm"], []
    for motion in settings.drift_motions:
        keys.append(("drift", motion, "white", round(settings.drift_sigma_m[0], 9), round(settings.drift_nominal_m, 9)))
        header += [f"{METRIC_LABELS[m]} {motion}" for m in FILTER_METRICS]
    body = [
        [row.label] + [fmt_value(*table.summary(k, row.key, m)[:2]) for k in keys for m in FILTER_METRICS]
        for row in rows
    ]
    return markdown_table(header, body)


def consistency_pcrb_rmse(settings: BenchmarkSettings, sigma_m: float) -> float:
    """The posterior Cramer-Rao bound on the position RMSE over a run of the consistency experiment [m].

    The model is known there: white acceleration of PSD ``matched_accel_psd_m2ps3``, R = sigma^2 I, and after the
    first measurement a position variance sigma^2 and a velocity variance ``matched_speed_sigma_mps``^2 (the
    filters' start). The bound per step is :func:`estimation.metrics.pcrb_position_rmse`; over the run,
    sqrt(mean of its squares), like the RMSE.
    """
    times = settings.dt_s * np.arange(settings.n_steps)
    v_var = settings.matched_speed_sigma_mps**2
    initial = np.diag([sigma_m**2, sigma_m**2, v_var, v_var])
    bound = pcrb_position_rmse(times, settings.matched_accel_psd_m2ps3, sigma_m**2 * np.eye(2), initial)
    return float(np.sqrt(np.mean(np.square(bound))))


def consistency_table(table: ResultTable, rows, settings: BenchmarkSettings) -> str:
    """Rows x sigma: position ANEES (with its 95 % chi-square bounds), RMSE and RMSE / PCRB of the matched model."""
    header, body = ["Algorithm"], []
    n_eff = max(1, settings.n_steps // NEES_DECORRELATION_STEPS) * settings.seeds
    lo, hi = chi2_average_bounds(2, n_eff)
    pcrb = {sigma: consistency_pcrb_rmse(settings, sigma) for sigma in settings.sigmas_m}
    for sigma in settings.sigmas_m:
        header += [f"ANEES σ={sigma:g}", f"RMSE σ={sigma:g}", f"RMSE / PCRB σ={sigma:g}"]
    for row in rows:
        cells = []
        for sigma in settings.sigmas_m:
            key = ("consistency", "cv-white-accel", "white", round(sigma, 9), round(sigma, 9))
            mean = table.mean(key, row.key, "anees")
            flag = "in" if lo <= mean <= hi else ("low" if mean < lo else "HIGH")
            cells += [
                f"{mean:.3g} ({flag})" if math.isfinite(mean) else "n/a",
                fmt_value(*table.summary(key, row.key, "rmse")[:2]),
                fmt_ratio(table.mean(key, row.key, "rmse") / pcrb[sigma]),
            ]
        body.append([row.label, *cells])
    note = (
        f"Target 2 (position, 2 dof); 95 % bounds [{lo:.3f}, {hi:.3f}] from chi2 with {n_eff} samples "
        f"(seeds x T / {NEES_DECORRELATION_STEPS}: NEES decorrelates over ~{NEES_DECORRELATION_STEPS} ticks). "
        "'low' = conservative (P too large), 'HIGH' = overconfident. PCRB: the posterior Cramer-Rao bound on the "
        "position RMSE of this model (" + ", ".join(f"{v:.4f} m at σ={k:g}" for k, v in pcrb.items()) + "); the "
        "hindsight row can go below it, being tuned on each run's own truth."
    )
    return markdown_table(header, body) + "\n\n" + note


def eth_table(table: ResultTable, rows, settings: BenchmarkSettings) -> str:
    """Rows x (ISE, IAE, MAE, RMSE per noise kind) on the ETH/UCY tracks."""
    header = ["Algorithm"] + [f"{METRIC_LABELS[m]} {k}" for k in settings.eth_noise_kinds for m in TABLE_METRICS]
    body = []
    for row in rows:
        cells = []
        for kind in settings.eth_noise_kinds:
            key = ("eth-ucy", "pedestrian", kind, round(settings.eth_sigma_m, 9), round(settings.eth_sigma_m, 9))
            cells += [fmt_value(*table.summary(key, row.key, m)[:2]) for m in TABLE_METRICS]
        body.append([row.label, *cells])
    return markdown_table(header, body)


def maneuver_keys(settings: BenchmarkSettings) -> list[CellKey]:
    """Cell keys of the maneuver experiment (motion x true sigma factor)."""
    nominal = round(settings.maneuver_nominal_m, 9)
    return [
        ("maneuver", motion, "white", round(factor * settings.maneuver_nominal_m, 9), nominal)
        for motion in settings.maneuver_motions
        for factor in settings.maneuver_sigma_factors
    ]


def heavy_tail_keys(settings: BenchmarkSettings) -> list[CellKey]:
    """Cell keys of the heavy-tails experiment (motion x noise kind)."""
    sigma = round(settings.heavy_tail_sigma_m, 9)
    kinds = settings.heavy_tail_noise_kinds
    return [("heavy-tails", m, k, sigma, sigma) for m in settings.heavy_tail_motions for k in kinds]


def eth_keys(settings: BenchmarkSettings, experiment: str = "eth-ucy") -> list[CellKey]:
    """Cell keys of an ETH/UCY experiment (one per noise kind)."""
    kinds = settings.eth_noise_kinds if experiment == "eth-ucy" else settings.eth04_noise_kinds
    sigma = round(settings.eth_sigma_m, 9)
    return [(experiment, "pedestrian", kind, sigma, sigma) for kind in kinds]


def cell_label(key: CellKey) -> str:
    """Short column label of a cell: motion, noise, true and nominal sigma (the experiment is the table's)."""
    _, motion, noise, sigma, nominal = key
    return f"{motion} {noise} σ={sigma:.3g}" + ("" if sigma == nominal else f" nom={nominal:.3g}")


def fmt_ratio(value: float) -> str:
    """A ratio with three decimals (``n/a`` when missing)."""
    return f"{value:.3f}" if math.isfinite(value) else "n/a"


def hindsight_ratio(table: ResultTable, key: CellKey, est: str) -> float:
    """Mean RMSE of ``est`` over mean RMSE of ``hindsight`` in one cell (NaN when either is missing)."""
    limit = table.mean(key, "hindsight", "rmse")
    return table.mean(key, est, "rmse") / limit if limit > 0 else math.nan


def geometric_mean(values: Sequence[float]) -> float:
    """Geometric mean of the finite positive ``values`` (NaN when there are none)."""
    v = np.asarray([x for x in values if math.isfinite(x) and x > 0], dtype=float)
    return float(np.exp(np.mean(np.log(v)))) if v.size else math.nan


def ratio_table(table: ResultTable, rows, keys: Sequence[CellKey]) -> str:
    """Rows x cells: RMSE / hindsight RMSE (ratio of the means over seeds), and their geometric mean per row."""
    keys = [k for k in keys if k in table.cells]
    header = ["Algorithm", *(cell_label(k) for k in keys), "geo. mean"]
    body = []
    for row in rows:
        ratios = [hindsight_ratio(table, k, row.key) for k in keys]
        body.append([row.label, *map(fmt_ratio, ratios), fmt_ratio(geometric_mean(ratios))])
    return "**RMSE / hindsight** (1 = the limit)\n\n" + markdown_table(header, body)


def metric_table(table: ResultTable, rows, keys: Sequence[CellKey], metric: str) -> str:
    """Rows x cells of one metric (mean ± 95 % t-interval over seeds)."""
    keys = [k for k in keys if k in table.cells]
    header = ["Algorithm", *(cell_label(k) for k in keys)]
    body = [[row.label] + [fmt_value(*table.summary(k, row.key, metric)[:2]) for k in keys] for row in rows]
    return markdown_table(header, body)


def prediction_table(table: ResultTable, rows, key: CellKey) -> str:
    """Rows x (RMSE, ADE and FDE at each horizon) of one cell: the filtering error beside what a planner sees."""
    metrics = ("rmse", *PREDICTION_METRICS)
    labels = ["RMSE"] + [f"{m[:3].upper()} {m.split('_')[1]}" for m in PREDICTION_METRICS]
    body = [[row.label] + [fmt_value(*table.summary(key, row.key, m)[:2]) for m in metrics] for row in rows]
    return f"**{key[0]}: {cell_label(key)}**\n\n" + markdown_table(["Algorithm", *labels], body)


def experiment_group(key: CellKey) -> str:
    """The group of a cell in the limit summary (matched cells split by filter model)."""
    if key[0] == "matched":
        return "matched-cv" if key[1] == "linear" else "matched-unicycle"
    return key[0]


def limit_summary_table(table: ResultTable, rows) -> str:
    """Rows x experiment groups: geometric mean of RMSE / hindsight over the group's cells; overall; worst cell."""
    groups: dict[str, list[CellKey]] = defaultdict(list)
    for key in table.cells:
        groups[experiment_group(key)].append(key)
    header = ["Algorithm", *groups, "all cells", "worst cell"]
    body = []
    for row in rows:
        per = {g: [hindsight_ratio(table, k, row.key) for k in keys] for g, keys in groups.items()}
        every = [(hindsight_ratio(table, k, row.key), k) for k in table.cells]
        finite = [(r, k) for r, k in every if math.isfinite(r)]
        worst = max(finite) if finite else (math.nan, None)
        worst_text = f"{worst[0]:.3f} ({worst[1][0]} {cell_label(worst[1])})" if worst[1] else "n/a"
        body.append([row.label, *(fmt_ratio(geometric_mean(v)) for v in per.values()),
                     fmt_ratio(geometric_mean([r for r, _ in every])), worst_text])  # fmt: skip
    note = ("Geometric mean over the cells of each group of (mean RMSE / mean hindsight RMSE); rows that run only in "
            "the paper's experiments (particle filter, DAE-KF eq. 15) average over those cells only.")  # fmt: skip
    return markdown_table(header, body) + "\n\n" + note


#: the paper's claimed orderings (a better than b), checked cell by cell on ISE
PAPER_CLAIMS = (
    ("sdae", "fixed"), ("sdae", "pf"), ("sdae", "dae"), ("sdae", "sdae-sgd"), ("dae", "fixed"), ("pf", "fixed"),
    ("sdae-paper", "fixed"), ("sdae-paper", "dae-paper"),
)  # fmt: skip


def ordering_table(table: ResultTable, rows, metric: str = "ise") -> str:
    """Per experiment and claimed pair: cells where a is significantly better / tied / significantly worse than b."""
    present = {row.key for row in rows}
    groups: dict[str, list[CellKey]] = defaultdict(list)
    for key in table.cells:
        group = key[0] if key[0] != "matched" else f"matched-{key[1]}"
        groups[group].append(key)
    header = ["claim (paired 95 % t on " + METRIC_LABELS[metric] + ")"] + list(groups)
    body = []
    for a, b in PAPER_CLAIMS:
        if a not in present or b not in present:
            continue
        line = [f"{ROW_BY_KEY[a].label} < {ROW_BY_KEY[b].label}"]
        for keys in groups.values():
            better = worse = tied = 0
            for key in keys:
                mean, half, _ = table.paired_difference(key, a, b, metric)
                if not math.isfinite(half):
                    continue
                better += mean + half < 0
                worse += mean - half > 0
                tied += abs(mean) <= half
            line.append(f"{better}/{tied}/{worse}" if better + tied + worse else "–")
        body.append(line)
    note = "Each entry: cells where the claim holds significantly / no significant difference / the reverse holds."
    return markdown_table(header, body) + "\n\n" + note


# --------------------------------------------------------------------------------------------------------------
# Bars
# --------------------------------------------------------------------------------------------------------------


def _wrong_nominal_keys(settings: BenchmarkSettings, factor: float | None = None) -> list[CellKey]:
    """Cell keys of the wrong-nominal experiment (all factors, or one)."""
    keys = []
    for motion in settings.wrong_nominal_motions:
        for sigma in settings.sigmas_m:
            for f in settings.nominal_factors if factor is None else (factor,):
                keys.append(("wrong-nominal", motion, "white", round(sigma, 9), round(f * sigma, 9)))
    return keys


def _cell_name(key: CellKey) -> str:
    """Short name of a wrong-nominal or drift cell for the bar lines."""
    return f"{key[1]} σ={key[3]:g} nom={key[4]:.3g}"


def bar_oracle_match(table: ResultTable, settings: BenchmarkSettings, tolerance: float = 0.10) -> BarVerdict:
    """Bar: sdae RMSE within ``tolerance`` of the oracle's with the nominal sigma 3x too high and 3x too low."""
    parts, ok = [], True
    for key in _wrong_nominal_keys(settings):
        excess = table.mean(key, "sdae", "rmse") / table.mean(key, "oracle", "rmse") - 1.0
        ok &= bool(excess <= tolerance)
        parts.append(f"{_cell_name(key)} {100 * excess:+.1f}%")
    name = f"sdae RMSE within {100 * tolerance:.0f}% of oracle (white, nominal 3x off both ways; sdae/oracle - 1)"
    return BarVerdict(name, ok and bool(parts), "; ".join(parts) or "no data")


def bar_fixed_gain(table: ResultTable, settings: BenchmarkSettings, gain: float = 0.35) -> BarVerdict:
    """Bar: sdae RMSE at least ``gain`` below the fixed-R KF's where the true sigma is 3x below nominal."""
    parts, ok = [], True
    for key in _wrong_nominal_keys(settings, factor=3.0):
        fixed = table.mean(key, "fixed", "rmse")
        reduction = 1.0 - table.mean(key, "sdae", "rmse") / fixed
        oracle = 1.0 - table.mean(key, "oracle", "rmse") / fixed
        ok &= bool(reduction >= gain)
        parts.append(f"{_cell_name(key)} {-100 * reduction:+.1f}% (oracle {-100 * oracle:+.1f}%)")
    name = f"sdae RMSE >= {100 * gain:.0f}% below fixed (white, true sigma 3x below nominal; sdae/fixed - 1)"
    return BarVerdict(name, ok and bool(parts), "; ".join(parts) or "no data")


def bar_drift(table: ResultTable, settings: BenchmarkSettings) -> BarVerdict:
    """Bar: under the drifting noise level sdae has a lower mean RMSE than every classical adaptive peer."""
    parts, ok = [], True
    for motion in settings.drift_motions:
        key = ("drift", motion, "white", round(settings.drift_sigma_m[0], 9), round(settings.drift_nominal_m, 9))
        sdae = table.mean(key, "sdae", "rmse")
        figures = []
        for peer in CLASSICAL_PEERS:
            peer_rmse = table.mean(key, peer, "rmse")
            diff, half, _ = table.paired_difference(key, "sdae", peer, "rmse")
            ok &= bool(sdae < peer_rmse)
            sig = "sig." if math.isfinite(half) and abs(diff) > half else "n.s."
            figures.append(f"{peer} {peer_rmse:.4f} ({sig})")
        parts.append(f"{motion}: sdae {sdae:.4f} vs " + ", ".join(figures))
    return BarVerdict("drift: sdae RMSE below sage-husa, innovation, vb", ok and bool(parts), "; ".join(parts))


def _worst_four(cells: list[str]) -> str:
    """The four cells with the largest ratio (each text ends in its ratio), worst first, with "..." if more."""
    worst = sorted(cells, key=lambda t: -float(t.split()[-1]))
    return ", ".join(worst[:4]) + (", ..." if len(worst) > 4 else "")


def bar_hindsight(
    table: ResultTable, tolerance: float = 0.05, fixed_slack: float = 0.02, subject: str = DEFAULT_ESTIMATOR
) -> BarVerdict:
    """Bar (issue 7): ``subject`` (the default estimator's row) within ``tolerance`` of hindsight in every cell, never
    ``fixed_slack`` worse than fixed."""
    over, behind = [], []
    for key in table.cells:
        ratio = hindsight_ratio(table, key, subject)
        vs_fixed = table.mean(key, subject, "rmse") / table.mean(key, "fixed", "rmse")
        if not ratio <= 1.0 + tolerance:
            over.append(f"{key[0]} {cell_label(key)} {ratio:.3f}")
        if not vs_fixed <= 1.0 + fixed_slack:
            behind.append(f"{key[0]} {cell_label(key)} {vs_fixed:.3f}")
    name = (f"{subject} RMSE within {100 * tolerance:.0f}% of hindsight in every cell and never more than "
            f"{100 * fixed_slack:.0f}% above fixed")  # fmt: skip
    detail = (f"{len(over)}/{len(table.cells)} cells above hindsight +{100 * tolerance:.0f}%"
              + (f" (worst: {_worst_four(over)})" if over else "")
              + f"; {len(behind)} cells above fixed +{100 * fixed_slack:.0f}%"
              + (f" (worst: {_worst_four(behind)})" if behind else ""))  # fmt: skip
    return BarVerdict(name, not over and not behind and bool(table.cells), detail)


def bar_limit_peers(table: ResultTable, rows, subject: str = DEFAULT_ESTIMATOR) -> BarVerdict:
    """Bar (issue 7): ``subject``'s geometric mean of RMSE / hindsight over all cells below every classical adaptive
    peer."""
    ran = {r.key for r in rows}
    score = {k: geometric_mean([hindsight_ratio(table, c, k) for c in table.cells]) for k in (subject, *LIMIT_PEERS)}
    peers = [k for k in LIMIT_PEERS if k in ran]
    ok = all(score[subject] < score[k] for k in peers) and bool(peers) and subject in ran
    detail = f"{subject} {score[subject]:.3f} vs " + ", ".join(f"{k} {score[k]:.3f}" for k in peers)
    return BarVerdict(f"geometric mean of RMSE / hindsight: {subject} below " + ", ".join(peers), ok, detail)


def bar_eth_native(
    table: ResultTable, settings: BenchmarkSettings, gain: float = 0.10, subject: str = DEFAULT_ESTIMATOR
) -> BarVerdict:
    """Bar (issue 7): on ETH/UCY at 0.4 s ``subject``'s RMSE and 2 s FDE at least ``gain`` below the fixed-R
    filter's."""
    parts, ok = [], True
    fde = f"fde_{max(PREDICTION_HORIZONS_S):g}s"
    for key in eth_keys(settings, "eth-ucy-0.4"):
        if key not in table.cells:
            continue
        for metric in ("rmse", fde):
            change = table.mean(key, subject, metric) / table.mean(key, "fixed", metric) - 1.0
            ok &= bool(change <= -gain)
            parts.append(f"{key[2]} {METRIC_LABELS.get(metric, metric.upper())} {100 * change:+.1f}%")
    name = f"ETH/UCY at 0.4 s: {subject} RMSE and 2 s FDE >= {100 * gain:.0f}% below fixed ({subject}/fixed - 1)"
    return BarVerdict(name, ok and bool(parts), "; ".join(parts) or "no data")


def limit_bars_of(table: ResultTable, rows, settings: BenchmarkSettings, subject: str) -> list[BarVerdict]:
    """Issue 7's three bars for ``subject``: the hindsight limit per cell, the peers, ETH/UCY at 0.4 s.

    The benchmark reports them for the default (``DEFAULT_ESTIMATOR``, episodes' and ``sdaenav track``'s alike).
    """
    return [bar_hindsight(table, subject=subject), bar_limit_peers(table, rows, subject),
            bar_eth_native(table, settings, subject=subject)]  # fmt: skip


# --------------------------------------------------------------------------------------------------------------
# Plots
# --------------------------------------------------------------------------------------------------------------


def _plt():
    """matplotlib.pyplot on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _ise_panel(ax, table: ResultTable, settings: BenchmarkSettings, keys: Sequence[str], motion: str, sigma: float):
    """Bars of the ISE per noise kind of the rows ``keys`` in one (motion, sigma) cell group."""
    width = 0.8 / len(keys)
    for j, est in enumerate(keys):
        cell_stats = [
            table.summary(("matched", motion, k, round(sigma, 9), round(sigma, 9)), est, "ise")
            for k in settings.noise_kinds
        ]
        means = np.array([c[0] for c in cell_stats])
        halves = np.nan_to_num(np.array([c[1] for c in cell_stats]))
        x = np.arange(len(settings.noise_kinds)) + (j - (len(keys) - 1) / 2) * width
        ax.bar(x, means, width, yerr=halves, capsize=3, color=f"C{j}", label=ROW_BY_KEY[est].label)
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(settings.noise_kinds)), settings.noise_kinds)
    ax.set_title(f"{motion} motion, σ = {sigma:g} m", fontsize=10)
    ax.set_ylabel("ISE [m² s]")
    ax.grid(axis="y", which="both", alpha=0.3)


def plot_ise_bars(table: ResultTable, settings: BenchmarkSettings, keys: Sequence[str], title: str, path: Path) -> Path:
    """ISE per noise kind (bars with 95 % intervals) of the rows ``keys``, one panel per (motion, sigma)."""
    plt = _plt()
    motions = ("linear", *settings.nonlinear_motions)
    n_cols = len(settings.sigmas_m)
    fig, axes = plt.subplots(len(motions), n_cols, figsize=(max(7.0, 5.4 * n_cols), 3.3 * len(motions) + 1.2))
    axes = np.asarray(axes).reshape(len(motions), n_cols)
    for r, motion in enumerate(motions):
        for c, sigma in enumerate(settings.sigmas_m):
            _ise_panel(axes[r][c], table, settings, keys, motion, sigma)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, len(keys)), fontsize=9, frameon=False)
    fig.suptitle(f"{title}\nmean over {settings.seeds} seeds, 95 % t-intervals; nominal σ = true σ", fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def predicted_path(trace: RunTrace, k0: int, horizon_steps: int, dt_s: float, accel_psd: float):
    """Means (K, 2) and position covariances (K, 2, 2) of the CV prediction from step ``k0`` over the horizon."""
    f, q = models.cv_transition(dt_s), models.cv_process_noise(dt_s, accel_psd)
    x, p = trace.x[k0].copy(), trace.P[k0].copy()
    means, covs = np.empty((horizon_steps, 2)), np.empty((horizon_steps, 2, 2))
    for k in range(horizon_steps):
        x, p = f @ x, f @ p @ f.T + q
        means[k], covs[k] = x[:2], p[:2, :2]
    return means, covs


def _ellipse(ax, mean, cov, colour, n_sigma: float = 2.4477) -> None:
    """Draw the 95 % (2-dof) ellipse of ``cov`` at ``mean``."""
    from matplotlib.patches import Ellipse

    val, vec = np.linalg.eigh(cov)
    angle = math.degrees(math.atan2(vec[1, 1], vec[0, 1]))
    w, h = 2 * n_sigma * np.sqrt(np.maximum(val[::-1], 0))
    ax.add_patch(Ellipse(mean, w, h, angle=angle, fill=False, color=colour, lw=0.8, alpha=0.7))


def running_rms(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing root-mean-square of ``values`` (T,) over ``window`` samples (fewer at the start)."""
    sq = np.concatenate([[0.0], np.cumsum(np.square(values))])
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return np.sqrt((sq[idx] - sq[lo]) / (idx - lo))


FIG12_COLOURS = {"sdae": "tab:blue", "fixed": "tab:red", "oracle": "tab:green"}


def _uncertainty_panels(ax_t, ax_p, traces: dict[str, RunTrace], settings: BenchmarkSettings, label: str) -> None:
    """One column of Fig. 12: uncertainty over time (top) and the predicted path with ellipses (bottom)."""
    steps = int(round(settings.horizon_s / settings.dt_s))
    k0 = settings.n_steps // 2
    every = max(1, steps // 3)
    for est, tr in traces.items():
        colour, name = FIG12_COLOURS[est], ROW_BY_KEY[est].label
        err = np.linalg.norm(tr.x[:, :2] - tr.truth_m, axis=1)
        ax_t.plot(tr.times_s, np.sqrt(tr.P[:, 0, 0] + tr.P[:, 1, 1]), color=colour, lw=1.6, label=f"{name}")
        ax_t.plot(tr.times_s, running_rms(err, int(round(1.0 / settings.dt_s))), color=colour, lw=0.8, ls="--")
        means, covs = predicted_path(tr, k0, steps, settings.dt_s, settings.tracker.accel_psd_m2ps3)
        sd_end = math.sqrt(np.trace(covs[-1]))
        ax_p.plot(means[:, 0], means[:, 1], color=colour, label=f"{name} (sqrt tr P = {sd_end:.2f} m at the end)")
        for k in range(every - 1, steps, every):
            _ellipse(ax_p, means[k], covs[k], colour)
    truth = next(iter(traces.values())).truth_m
    ax_p.plot(truth[k0 : k0 + steps + 1, 0], truth[k0 : k0 + steps + 1, 1], "k:", lw=1.6, label="true future path")
    ax_t.set_yscale("log")
    ax_t.set_xlabel("t [s]")
    ax_t.set_ylabel("[m]")
    ax_t.set_title(f"{label}: sqrt(tr P_pos) (solid), 1 s running RMS error (dashed)", fontsize=10)
    ax_t.legend(fontsize=8)
    ax_t.grid(alpha=0.3, which="both")
    ax_p.set_aspect("equal", adjustable="datalim")
    times = ", ".join(f"{(k + 1) * settings.dt_s:g}" for k in range(every - 1, steps, every))
    ax_p.set_title(f"{label}: prediction from t = {k0 * settings.dt_s:g} s, 95 % ellipses at {times} s", fontsize=10)
    ax_p.set_xlabel("x [m]")
    ax_p.set_ylabel("y [m]")
    ax_p.legend(fontsize=7, loc="best")
    ax_p.grid(alpha=0.3)


def plot_uncertainty(table: ResultTable, settings: BenchmarkSettings, path: Path) -> Path | None:
    """Fig. 12: sqrt(trace P_pos) over time and the predicted-path 95 % ellipses, SDAE-EKF vs conventional KF."""
    sigma = settings.fig12_sigma_m
    panels = [("matched", sigma, "nominal σ = true σ"), ("wrong-nominal", 3.0 * sigma, "nominal σ = 3x true σ")]
    columns = []
    for exp, nominal, label in panels:
        cell = (exp, "linear", "white", round(sigma, 9), round(nominal, 9))
        traces = {k: table.traces[(cell, k, 0)] for k in FIG12_COLOURS if (cell, k, 0) in table.traces}
        if traces:
            columns.append((traces, label))
    if not columns:
        return None
    plt = _plt()
    fig, axes = plt.subplots(2, len(columns), figsize=(6.2 * len(columns), 9), squeeze=False)
    for c, (traces, label) in enumerate(columns):
        _uncertainty_panels(axes[0][c], axes[1][c], traces, settings, label)
    fig.suptitle(f"Fig. 12 analogue: linear motion, white noise, true σ = {sigma:g} m, seed 0 (CV KF, q = "
                 f"{settings.tracker.accel_psd_m2ps3:g} m²/s³)")  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


DRIFT_GROUPS = (
    ("network R", ("sdae", "sdae-sgd", "dae", "sdae-paper")),
    ("classical adaptive R", ("sage-husa", "innovation", "vb")),
)  # the two panels of each motion in drift.png


def _drift_panel(ax, table: ResultTable, settings: BenchmarkSettings, key: CellKey, keys: Sequence[str]) -> bool:
    """Median and quartiles over seeds of mean(diag R) over time for ``keys``, with the true and nominal sigma^2."""
    drawn = None
    for j, est in enumerate(keys):
        runs = [table.traces[(key, est, s)] for s in range(settings.seeds) if (key, est, s) in table.traces]
        if not runs:
            continue
        r_diag = np.array([0.5 * (tr.R[:, 0, 0] + tr.R[:, 1, 1]) for tr in runs])
        with warnings.catch_warnings():  # no R before the first update: all-NaN columns are expected
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(r_diag, axis=0)
            q1, q3 = np.nanpercentile(r_diag, [25, 75], axis=0)
        style = "--" if est.endswith("paper") else ("-", "-.", ":")[j % 3]
        lw = max(2.4 - 0.5 * j, 1.0)  # overlapping curves stay visible: earlier ones wider, different dashes
        ax.plot(runs[0].times_s, med, style, color=f"C{j}", lw=lw, label=ROW_BY_KEY[est].label)
        ax.fill_between(runs[0].times_s, q1, q3, color=f"C{j}", alpha=0.15, lw=0)
        drawn = runs[0]
    if drawn is None:
        return False
    ax.plot(drawn.times_s, drawn.true_sigma_m**2, "k", lw=2.2, label="true σ² (oracle)")
    ax.axhline(settings.drift_nominal_m**2, color="grey", ls=":", lw=1.5, label="nominal σ² (fixed R)")
    lo = 0.1 * float(np.min(drawn.true_sigma_m)) ** 2
    hi = 5.0 * max(float(np.max(drawn.true_sigma_m)), settings.drift_nominal_m) ** 2
    ax.set_ylim(lo, hi)
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("R (mean of diagonal) [m²]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="lower right")
    return True


def plot_drift(table: ResultTable, settings: BenchmarkSettings, rows, path: Path) -> Path | None:
    """R estimate (mean of its diagonal; median and quartiles over seeds) over time vs the true sigma^2."""
    plt = _plt()
    ran = {r.key for r in rows}
    motions = settings.drift_motions
    fig, axes = plt.subplots(len(motions), 2, figsize=(13, 4.4 * len(motions)), squeeze=False)
    drawn = False
    for r, motion in enumerate(motions):
        key = ("drift", motion, "white", round(settings.drift_sigma_m[0], 9), round(settings.drift_nominal_m, 9))
        for c, (group, keys) in enumerate(DRIFT_GROUPS):
            drawn |= _drift_panel(axes[r][c], table, settings, key, [k for k in keys if k in ran])
            axes[r][c].set_title(f"{motion} motion, {group}", fontsize=10)
    fig.suptitle(
        f"Drifting noise, σ {settings.drift_sigma_m[0]:g} -> {settings.drift_sigma_m[1]:g} m (white): R over time, "
        f"median and quartiles over {settings.seeds} seeds (values below the axis are clipped)",
        fontsize=11,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path if drawn else None


# --------------------------------------------------------------------------------------------------------------
# The benchmark
# --------------------------------------------------------------------------------------------------------------


def build_tables(table: ResultTable, rows, settings: BenchmarkSettings, bars: list[BarVerdict]) -> dict[str, str]:
    """Every markdown table of the report by name."""
    kinds = settings.noise_kinds
    t2 = [
        paper_table(table, rows, "linear", s, kinds, f"Table 2 (linear motion, CV KF), σ = {s:g} m")
        for s in settings.sigmas_m
    ]
    t3 = [
        paper_table(table, rows, m, s, kinds, f"Table 3 (nonlinear motion: {m}, unicycle EKF), σ = {s:g} m")
        for m in settings.nonlinear_motions
        for s in settings.sigmas_m
    ]
    side = rows_for("wrong-nominal", rows)
    wrong = "**RMSE [m]**\n\n" + wrong_nominal_table(table, side, settings, "rmse")
    wrong += "\n\n**ANEES (position; target 2 only for cv-white-accel, where the model matches)**\n\n"
    wrong += wrong_nominal_table(table, side, settings, "anees")
    groups = {k: [key for key in table.cells if experiment_group(key) == k] for k in ("matched-cv", "matched-unicycle")}
    drift_keys = [key for key in table.cells if key[0] == "drift"]
    consistency_keys = [key for key in table.cells if key[0] == "consistency"]
    maneuver = "**RMSE [m]**\n\n" + metric_table(table, side, maneuver_keys(settings), "rmse")
    maneuver += "\n\n**ANEES (position)**\n\n" + metric_table(table, side, maneuver_keys(settings), "anees")
    eth04 = "**RMSE [m]**\n\n" + metric_table(table, rows, eth_keys(settings, "eth-ucy-0.4"), "rmse")
    heavy = "**RMSE [m]**\n\n" + metric_table(table, side, heavy_tail_keys(settings), "rmse")
    heavy += "\n\n**ANEES (position)**\n\n" + metric_table(table, side, heavy_tail_keys(settings), "anees")
    nominal = round(settings.maneuver_nominal_m, 9)
    predicted = [("maneuver", m, "white", nominal, nominal) for m in settings.maneuver_motions]
    predicted += eth_keys(settings, "eth-ucy-0.4")[:1] + eth_keys(settings)[:1]
    return {
        "table2": "\n\n".join(t2) + "\n\n" + ratio_table(table, rows, groups["matched-cv"]),
        "table3": "\n\n".join(t3) + "\n\n" + ratio_table(table, rows, groups["matched-unicycle"]),
        "wrong_nominal": wrong + "\n\n" + ratio_table(table, side, _wrong_nominal_keys(settings)),
        "drift": drift_table(table, side, settings) + "\n\n" + ratio_table(table, side, drift_keys),
        "consistency": consistency_table(table, side, settings) + "\n\n" + ratio_table(table, side, consistency_keys),
        "eth_ucy": eth_table(table, rows, settings) + "\n\n" + ratio_table(table, rows, eth_keys(settings)),
        "maneuver": maneuver + "\n\n" + ratio_table(table, side, maneuver_keys(settings)),
        "eth_ucy_04": eth04 + "\n\n" + ratio_table(table, rows, eth_keys(settings, "eth-ucy-0.4")),
        "heavy_tails": heavy + "\n\n" + ratio_table(table, side, heavy_tail_keys(settings)),
        "prediction": "\n\n".join(prediction_table(table, rows, k) for k in predicted if k in table.cells),
        "limit": limit_summary_table(table, rows),
        "ordering": ordering_table(table, rows),
        "bars": "\n".join(f"- {b.line()}" for b in bars),
    }


def _tables_markdown(
    tables: dict[str, str], settings: BenchmarkSettings, rows, missing: dict[str, str], n_eth: int, elapsed_s: float
) -> str:
    """The whole of ``tables.md``."""
    s = settings
    intro = [
        "# Tracking benchmark (Hassan & Saleem 2022, Tables 2-3, with honest peers)",
        "",
        f"{s.seeds} seeds per cell, {s.duration_s:g} s runs at {s.dt_s:g} s; cells show mean ± half-width of the "
        "two-sided 95 % Student-t interval over seeds. ISE [m² s], IAE [m s], MAE and RMSE [m] of the position. "
        f"Filters: CV KF (linear) or unicycle EKF (nonlinear), acceleration PSD {s.tracker.accel_psd_m2ps3:g} m²/s³; "
        f"particle filter with {s.pf_particles} particles and the fixed nominal R (run, like DAE-KF (paper eq. 15), "
        "in Tables 2-3 and ETH/UCY only). Every row of a cell filters the same noisy data. "
        f"`cv-white-accel`: constant velocity driven by white acceleration of PSD {s.matched_accel_psd_m2ps3:g} "
        "m²/s³, filtered with that same PSD (the filter's own model). "
        f"Run time {elapsed_s:.0f} s.",
    ]
    if missing:
        intro += [
            "",
            "Rows skipped (R estimator not available): " + "; ".join(f"`{k}` ({v})" for k, v in missing.items()),
        ]
    sections = [
        ("Acceptance bars", tables["bars"]),
        ("Table 2: linear motion (nominal σ = true σ)", tables["table2"]),
        ("Table 3: nonlinear motion (nominal σ = true σ)", tables["table3"]),
        ("Wrong nominal σ (white noise; nominal 3x above / below the true σ)", tables["wrong_nominal"]),
        (
            f"Drifting noise level (white, σ {s.drift_sigma_m[0]:g} -> {s.drift_sigma_m[1]:g} m linearly; "
            f"nominal {s.drift_nominal_m:g} m)",
            tables["drift"],
        ),
        (
            "Consistency (the CV filter's own model: white acceleration, white noise, nominal = true)",
            tables["consistency"],
        ),
        (
            f"ETH/UCY pedestrians ({n_eth} tracks >= {s.eth_min_samples} samples at their native frame period; "
            f"added noise σ = {s.eth_sigma_m:g} m; mean ± 95 % t over tracks; CV KF)",
            tables["eth_ucy"],
        ),
        (
            f"Maneuvering targets (CV KF; nominal σ {s.maneuver_nominal_m:g} m, true σ "
            + ", ".join(f"{f:.3g}x" for f in s.maneuver_sigma_factors)
            + " of it; white noise)",
            tables["maneuver"],
        ),
        (
            f"ETH/UCY pedestrians at their own {s.eth_native_period_s:g} s period (every file recorded at it; CV KF)",
            tables["eth_ucy_04"],
        ),
        (
            f"Heavy tails and outliers (CV KF; Student-t noise, {STUDENT_T_DOF:g} dof, and white noise with "
            f"{100 * CLUTTER_PROBABILITY:g} % clutter outliers within {CLUTTER_RADIUS_SIGMAS:g} σ; σ = nominal = "
            f"{s.heavy_tail_sigma_m:g} m)",
            tables["heavy_tails"],
        ),
        (
            "Prediction error a planner sees: ADE / FDE [m] of the path predicted "
            + " and ".join(f"{h:g} s" for h in PREDICTION_HORIZONS_S)
            + f" ahead, from the filter state every {PREDICTION_EVERY_S:g} s (constant velocity; the IMM rows: their "
            "own mixture)",
            tables["prediction"],
        ),
        ("Against the hindsight limit (RMSE / hindsight, geometric mean per experiment)", tables["limit"]),
        ("The paper's orderings, cell by cell (ISE)", tables["ordering"]),
    ]
    return markdown_document(intro, sections)


def run_tracking_benchmark(
    out_dir: str | Path,
    quick: bool = False,
    seeds: int | None = None,
    progress: bool = True,
    settings: BenchmarkSettings | None = None,
    workers: int | None = None,
) -> BenchmarkReport:
    """Run the tracking benchmark and write ``tables.md``, ``results.csv`` and the figures into ``out_dir``.

    Args:
        out_dir: output folder (created).
        quick: the small version (:meth:`BenchmarkSettings.quick`).
        seeds: seeds per cell, overriding the settings.
        progress: show a progress bar over cells.
        settings: full settings (``quick``, ``seeds`` and ``workers`` still apply on top).
        workers: worker processes, overriding the settings.
    """
    t0 = time.perf_counter()
    settings = settings or (BenchmarkSettings.quick() if quick else BenchmarkSettings())
    if seeds is not None:
        settings = replace(settings, seeds=int(seeds))
    if workers is not None:
        settings = replace(settings, workers=int(workers))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, missing = available_rows()
    n_eth, n_eth04 = (len(eth_ucy_tracks(settings, e)) for e in ETH_EXPERIMENTS)
    results = _run_cells(make_cells(settings, n_eth, n_eth04), settings, rows, progress, out / "sweep")
    table = ResultTable(results)
    bars = [bar_oracle_match(table, settings), bar_fixed_gain(table, settings), bar_drift(table, settings)]
    ran = {r.key for r in rows}
    limit_bars = limit_bars_of(table, rows, settings, DEFAULT_ESTIMATOR) if DEFAULT_ESTIMATOR in ran else []
    paths = {"csv": write_results_csv(out / "results.csv", results, settings)}
    sdae_dae = [k for k in ("sdae", "dae", "sdae-paper", "dae-paper") if k in ran]
    adam_sgd = [k for k in ("sdae", "sdae-sgd", "fixed") if k in ran]
    figures = {
        "fig9c": plot_ise_bars(
            table, settings, sdae_dae, "Fig. 9c analogue: SDAE vs DAE", out / "fig9c_sdae_vs_dae.png"
        ),
        "fig10": plot_ise_bars(
            table, settings, adam_sgd, "Fig. 10 analogue: Adam vs SGD", out / "fig10_adam_vs_sgd.png"
        ),
        "fig12": plot_uncertainty(table, settings, out / "fig12_uncertainty.png"),
        "drift": plot_drift(table, settings, rows, out / "drift.png"),
    }
    paths |= {k: v for k, v in figures.items() if v is not None}
    elapsed = time.perf_counter() - t0
    tables = build_tables(table, rows, settings, bars + limit_bars)
    text = _tables_markdown(tables, settings, rows, missing, n_eth, elapsed)
    paths["tables"] = out / "tables.md"
    paths["tables"].write_text(text)
    wall, cpu = defaultdict(float), defaultdict(float)
    for res in results:
        wall[res.cell.experiment] += res.seconds
        cpu[res.cell.experiment] += res.cpu_seconds
    return BenchmarkReport(
        out, tables, text, bars, paths, rows, missing, elapsed, settings, dict(wall), dict(cpu), limit_bars
    )
