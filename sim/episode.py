"""The episode loop: physics -> sensors -> detections -> estimator -> planner -> wheel commands.

``run_episode`` drives a :func:`sim.environment.make_environment` environment tick by tick, with the estimator
and the planner chosen by name, and writes the outputs documented in :mod:`sim.outputs` (and a Rerun
recording). Physics divergence and Ctrl-C end the episode with a status and flushed outputs, never a crash.
"""

from __future__ import annotations

import functools
import importlib.metadata
import math
import platform
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from dm_control.rl import control

from estimation.interfaces import EstimatorInput, ObstacleEstimator, ObstacleTruth
from estimation.registry import make_estimator
from planning.interfaces import Planner, PlanningProblem, RobotState
from planning.interrupts import deferred_interrupts
from planning.registry import make_planner
from sim.detection import DetectionSettings, detect_obstacles
from sim.environment import NavigationPhysics, NavigationTask, make_environment
from sim.outputs import EpisodeWriter, atomic_output, outputs_present
from sim.records import EventRecord, ScanRecord, TickRecord, contact_onsets
from sim.scenario import Scenario
from sim.world import static_shapes

STATUSES = ("reached", "collision", "timeout", "physics_diverged", "interrupted")
#: level of the event-log entry that ends an episode with each status
ENDING_LEVELS = {"reached": "INFO", "collision": "ERROR", "timeout": "WARN", "physics_diverged": "ERROR",
                 "interrupted": "WARN"}  # fmt: skip
PACKAGES = ("numpy", "scipy", "mujoco", "dm-control", "torch", "filterpy", "casadi", "rerun-sdk", "colorednoise")


@dataclass(frozen=True)
class EpisodeSettings:
    """How to run an episode (what to run is the :class:`Scenario`).

    Attributes:
        seed: seed of every random draw of the episode.
        estimator: estimator name (``None``: the scenario's).
        estimator_settings: settings of that estimator (``None``: the scenario's when the name is the scenario's).
        planner: planner name (``None``: the scenario's).
        out_dir: where outputs go (``None``: write nothing).
        record: write ``recording.rrd`` into ``out_dir``.
        plot: write ``episode.png`` (a top-down picture) into ``out_dir``.
        plot_in_background: draw that picture in a helper process started with the episode, which imports
            matplotlib (~0.4 s) while the episode runs (:mod:`sim.plot_worker`; ``sdaenav run`` does); the episode
            draws it itself if the helper fails. Off by default: a sweep's episodes draw no pictures.
        progress: show a progress bar.
        end_on_collision: stop at the first collision.
        detection: rangefinder detection settings (``None``: defaults for the scenario's obstacles).
    """

    seed: int = 0
    estimator: str | None = None
    estimator_settings: dict[str, Any] | None = None
    planner: str | None = None
    out_dir: Path | None = None
    record: bool = False
    plot: bool = False
    plot_in_background: bool = False
    progress: bool = False
    end_on_collision: bool = True
    detection: DetectionSettings | None = None


@dataclass
class EpisodeResult:
    """What an episode produced: status, metrics and the per-tick records."""

    status: str
    metrics: dict[str, Any]
    ticks: list[TickRecord] = field(default_factory=list)
    out_dir: Path | None = None


def planning_problem(scenario: Scenario, physics: NavigationPhysics, seed: int = 0) -> PlanningProblem:
    """The static planning problem of a scenario, with the robot's geometry from ``physics``.

    ``seed`` seeds the planner's own randomness (the PRM's samples).
    """
    r = scenario.robot
    a = scenario.arena
    circles, boxes = static_shapes(scenario)
    return PlanningProblem(
        start_m=r.start,
        goal_m=r.goal,
        goal_tolerance_m=r.goal_tolerance_m,
        arena_m=(a.x_min, a.x_max, a.y_min, a.y_max),
        static_circles=circles,
        static_boxes=boxes,
        robot_radius_m=physics.robot_radius_m,
        max_speed_mps=r.max_speed_mps,
        max_turn_rate_radps=r.max_turn_rate_radps,
        control_period_s=scenario.control_period_s,
        walls=a.walls,
        seed=seed,
        wheel_separation_m=physics.wheel_separation_m,
        max_wheel_speed_mps=physics.max_wheel_speed_mps,
    )


def _detection_settings(scenario: Scenario) -> DetectionSettings:
    """Detection with the obstacles' median radius; consecutive hits on one cylinder are at most 2 r_max apart."""
    radii = [o.radius_m for o in scenario.moving_obstacles]
    if not radii:
        return DetectionSettings()
    return DetectionSettings(assumed_radius_m=float(np.median(radii)), cluster_gap_m=2.0 * max(radii) + 0.05)


def _nominal_sigma(scenario: Scenario) -> float:
    """Nominal position sigma of a detection at mid range [m]: range noise and ray spacing, floored at 1 cm.

    A detected centre is off by the range noise along the ray and, across it, by where the rays happen to meet the
    cylinder: with rays d_theta apart at range rho, about uniform over rho d_theta (sigma rho d_theta / sqrt(12)).
    At 36 rays and 2.5 m that is 13 cm, far above a typical range sigma (2 cm); a filter told 2 cm gates out its
    own obstacle's detections, coasts and starts duplicate tracks (seen in closed-loop planning runs).
    """
    n = scenario.noise
    mid_range = 0.5 * scenario.sensor.max_range_m
    range_sigma = 0.0 if n.kind == "none" else n.sigma_m + n.sigma_per_m * mid_range
    across = mid_range * (2.0 * math.pi / scenario.sensor.num_rays) / math.sqrt(12.0)
    return max(0.01, math.hypot(range_sigma, across))


def _package_versions() -> dict[str, str]:
    """Versions of Python and the packages an episode's numbers depend on (a copy of the process's one reading)."""
    return dict(_read_package_versions())


@functools.cache
def _read_package_versions() -> dict[str, str]:
    """Read once per process: each summary re-reading ten packages' metadata cost 20-40 ms (a run writes two)."""
    out = {"python": platform.python_version()}
    for name in (*PACKAGES, "sdaenav"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


class EpisodeRunner:
    """One episode, tick by tick; :meth:`run` returns an :class:`EpisodeResult`."""

    def __init__(self, scenario: Scenario, settings: EpisodeSettings) -> None:
        """Build the environment, the estimator, the planner and the outputs."""
        self.scenario = scenario
        self.settings = settings
        self.env = make_environment(scenario, settings.seed, end_on_collision=settings.end_on_collision)
        self.physics: NavigationPhysics = self.env.physics
        self.task: NavigationTask = self.env.task
        est_name = settings.estimator or scenario.estimator.name
        est_cfg = settings.estimator_settings
        if est_cfg is None:
            est_cfg = scenario.estimator.settings if est_name == scenario.estimator.name else {}
        self.estimator: ObstacleEstimator = make_estimator(est_name, **est_cfg)
        plan_name = settings.planner or scenario.planner.name
        plan_cfg = scenario.planner.settings if plan_name == scenario.planner.name else {}
        self.planner: Planner = make_planner(plan_name, **plan_cfg)
        self.detection = settings.detection or _detection_settings(scenario)
        self.nominal_sigma_m = _nominal_sigma(scenario)
        self.writer = EpisodeWriter(settings.out_dir) if settings.out_dir is not None else None
        self.stage_s = dict.fromkeys(
            ("physics_and_sensing", "detection", "estimator", "planner", "outputs", "recording", "other"), 0.0
        )
        self._in_contact = False  # the robot touched something at the previous tick
        self.recorder = None
        if settings.record:
            if settings.out_dir is None:
                raise ValueError("recording needs an output directory (--out DIR)")
            from sim.recording import EpisodeRecorder

            self.recorder = EpisodeRecorder(
                Path(settings.out_dir) / "recording.rrd", scenario, self.physics.robot_radius_m,
                estimator=self.estimator.name, planner=self.planner.name,
            )  # fmt: skip
        self._picture_worker = None
        if settings.plot and settings.plot_in_background and settings.out_dir is not None:
            from sim.plot_worker import PictureWorker

            self._picture_worker = PictureWorker()

    # ---------------------------------------------------------------------------------------------------------
    def _truth(self) -> ObstacleTruth:
        t = self.physics.data.time
        sched = self.task.schedule
        return ObstacleTruth(
            ids=np.arange(len(self.scenario.moving_obstacles)),
            positions_m=self.physics.obstacle_positions(),
            velocities_mps=sched.velocities(t) if sched is not None else np.zeros((0, 2)),
            radii_m=self.physics.obstacle_radii(),
            future_positions=sched.positions_at if sched is not None else None,
        )

    def _ending(self, ts: Any) -> str | None:
        """The status the episode ends with after the coming tick, or ``None`` while it goes on."""
        if self.task.reached_goal(self.physics):
            return "reached"
        if self.task.collided and self.settings.end_on_collision:
            return "collision"
        if ts.last():
            return "timeout"
        return None

    def _episode_events(self, t_s: float, clearance_m: float, ending: str | None) -> tuple[EventRecord, ...]:
        """The loop's own events at this tick: a contact starting or ending, the end of the episode."""
        events = []
        in_contact = bool(clearance_m < 0.0)  # NaN: no contact
        if in_contact and not self._in_contact:
            events.append(
                EventRecord("episode", "ERROR", f"collision at t = {t_s:.2f} s (clearance {clearance_m:.3f} m)")
            )
        elif self._in_contact and not in_contact:
            events.append(EventRecord("episode", "INFO", f"contact over at t = {t_s:.2f} s"))
        self._in_contact = in_contact
        if ending is not None:
            goal = self.task.goal_distance(self.physics)
            text = f"episode ends: {ending} at t = {t_s:.2f} s, goal {goal:.2f} m away"
            events.append(EventRecord("episode", ENDING_LEVELS[ending], text))
        return tuple(events)

    def _tick(self, obs: dict[str, np.ndarray], clearance_m: float, events: tuple[EventRecord, ...] = ()) -> TickRecord:
        """Sense, estimate and plan for the current state; return the record (command and events inside)."""
        t = float(self.physics.data.time)
        pose = obs["pose"]
        hit = obs["hit"] > 0.5
        scan = ScanRecord(
            origin_m=pose[:2].copy(),
            angles_rad=self.physics.ray_angles_world(),
            ranges_m=obs["ranges"],
            hit=hit,
            max_range_m=self.scenario.sensor.max_range_m,
        )
        td = time.perf_counter()
        dets = detect_obstacles(scan.origin_m, scan.angles_rad, scan.ranges_m, hit, self.task.static_map,
                                self.detection)  # fmt: skip
        t_det = time.perf_counter()
        truth = self._truth()
        noise = self.scenario.noise
        t0 = time.perf_counter()
        tracks = self.estimator.step(
            EstimatorInput(
                t_s=t,
                detections_m=dets.centers_m,
                robot_xy_m=pose[:2].copy(),
                nominal_sigma_m=self.nominal_sigma_m,
                truth=truth,
                true_sigma_m=None if noise.kind == "none" else noise.sigma_m,
            )
        )
        predictions = self.estimator.predict_paths(
            tracks, self.planner.horizon_steps, self.scenario.control_period_s, t
        )
        t1 = time.perf_counter()
        v, w = obs["velocity"]
        cmd = self.planner.step(t, RobotState(pose[0], pose[1], pose[2], v, w), predictions)
        t2 = time.perf_counter()
        self.stage_s["detection"] += t_det - td
        self.stage_s["estimator"] += t1 - t0
        self.stage_s["planner"] += t2 - t1
        return TickRecord(
            t_s=t,
            pose=pose.copy(),
            v_mps=float(v),
            omega_radps=float(w),
            goal_dist_m=self.task.goal_distance(self.physics),
            min_clearance_m=clearance_m,
            estimator_ms=1e3 * (t1 - t0),
            planner_ms=1e3 * (t2 - t1),
            obstacle_ids=truth.ids,
            obstacle_names=tuple(o.name for o in self.scenario.moving_obstacles),
            obstacle_xy_m=truth.positions_m,
            obstacle_radii_m=truth.radii_m,
            scan=scan,
            detections_m=dets.centers_m,
            tracks=tracks,
            predictions=predictions,
            planned_path_m=cmd.planned_path_m,
            command=np.array([cmd.v_mps, cmd.omega_radps]),
            planner_status=cmd.status,
            detection_ms=1e3 * (t_det - td),
            replanned=bool(cmd.replanned),
            global_path_m=_copy_or_none(cmd.global_path_m),
            obstacle_discs_m=_copy_or_none(cmd.obstacle_discs_m),
            events=_planner_events(cmd.status, cmd.events) + events,
        )

    def _emit(self, rec: TickRecord) -> None:
        t0 = time.perf_counter()
        if self.writer is not None:
            self.writer.write_tick(rec)
        t1 = time.perf_counter()
        if self.recorder is not None:
            self.recorder.log_tick(rec)
        t2 = time.perf_counter()
        self.stage_s["outputs"] += t1 - t0
        self.stage_s["recording"] += t2 - t1

    def _loop(self, ticks: list[TickRecord], bar) -> str:
        """Tick until the episode ends; return its status (exceptions propagate to :meth:`run`)."""
        if self.recorder is not None:
            self.recorder.log_static()
        self.estimator.reset()
        self.planner.reset(planning_problem(self.scenario, self.physics, self.settings.seed))
        self._planner_ready = True
        ts = self.env.reset()
        clearance = self.task.last_clearance_m
        self._in_contact = False
        loop0, staged0 = time.perf_counter(), sum(self.stage_s.values())
        try:
            return self._ticks(ts, clearance, ticks, bar)
        finally:  # the loop's time outside the named stages: the records, the truth, the end checks, the bar
            staged = sum(self.stage_s.values()) - staged0
            self.stage_s["other"] += max(time.perf_counter() - loop0 - staged, 0.0)

    def _ticks(self, ts: Any, clearance: float, ticks: list[TickRecord], bar) -> str:
        """The loop proper: tick, emit, step, until the episode ends."""
        while True:
            if self._stop:  # Ctrl-C during the previous tick
                raise KeyboardInterrupt
            ending = self._ending(ts)
            events = self._episode_events(float(self.physics.data.time), clearance, ending)
            rec = self._tick(ts.observation, clearance, events)
            ticks.append(rec)
            self._emit(rec)
            if ending is not None:
                return ending
            t0 = time.perf_counter()
            ts = self.env.step(rec.command)
            self.stage_s["physics_and_sensing"] += time.perf_counter() - t0
            clearance = self.task.last_clearance_m
            if bar is not None:
                bar.update(1)

    def run(self) -> EpisodeResult:
        """Run to the goal, a collision, the time limit, a physics failure or Ctrl-C."""
        try:
            return self._run()
        finally:
            if self._picture_worker is not None:  # the picture drawn, given up or never wanted: end the helper
                self._picture_worker.close()

    def _run(self) -> EpisodeResult:
        """:meth:`run`, without ending the picture's helper process."""
        ticks: list[TickRecord] = []
        n_ticks = int(round(self.scenario.duration_s / self.scenario.control_period_s))
        bar = _progress_bar(n_ticks, self.scenario.name) if self.settings.progress else None
        wall0 = time.perf_counter()
        status = None
        self.interrupted_during = None  # "loop", "closing" or "picture" when a Ctrl-C ended the episode
        self._planner_ready = False
        try:
            with deferred_interrupts(raise_at=2) as self._stop:  # Ctrl-C ends the loop between ticks (a second: now)
                status = self._loop(ticks, bar)
        except control.PhysicsError:
            status = "physics_diverged"
        except KeyboardInterrupt:
            status, self.interrupted_during = "interrupted", "loop"
        finally:
            with deferred_interrupts() as late:  # a second Ctrl-C cannot cut the closing short
                if self.writer is not None:  # the records are the whole ticks in the CSVs, no more
                    del ticks[self.writer.ticks_written :]
                self._close_outputs(status, ticks, bar)
            wall = time.perf_counter() - wall0
        if late and status is not None and status != "interrupted":
            status, self.interrupted_during = "interrupted", "closing"
        with deferred_interrupts() as late:
            metrics = episode_metrics(ticks, self.scenario, self.task.collided, wall)
            n = max(len(ticks), 1)
            metrics["stage_ms_per_tick"] = {k: 1e3 * v / n for k, v in sorted(self.stage_s.items())}
            # a planner interrupted before its reset has no statistics yet (the MPC's need reset)
            metrics["planner_statistics"] = dict(self.planner.statistics()) if self._planner_ready else {}
            result = EpisodeResult(status, metrics, ticks, self.settings.out_dir)
            self._write_summary(result)  # before the picture: a Ctrl-C while plotting cannot lose it
        if self.writer is not None and self.settings.plot and not late:
            try:
                with atomic_output(Path(self.settings.out_dir) / "episode.png") as tmp:
                    self._draw_picture(ticks, status, tmp)
            except KeyboardInterrupt:
                late.count += 1
                self.interrupted_during = self.interrupted_during or "picture"
        while True:  # again, now with the picture; a Ctrl-C since the last summary makes the status say so
            if late and result.status != "interrupted":
                result.status, self.interrupted_during = "interrupted", self.interrupted_during or "closing"
            with deferred_interrupts() as late:
                self._write_summary(result)
            if not late or result.status == "interrupted":
                return result

    def _draw_picture(self, ticks: list[TickRecord], status: str | None, path: Path) -> None:
        """Write ``episode.png`` to ``path``: by the helper process if there is one, else (or if it fails) here."""
        worker, radius = self._picture_worker, self.physics.robot_radius_m
        if worker is not None:
            if worker.draw(ticks, self.scenario, status, path, radius):
                return
            warnings.warn(f"{worker.error}; the episode draws its picture itself", RuntimeWarning, stacklevel=2)
        from sim.plots import plot_episode

        plot_episode(ticks, self.scenario, status, path, radius)

    def _close_outputs(self, status: str | None, ticks: list[TickRecord], bar) -> None:
        """Close the progress bar, the CSVs and the recording (logging an ending the loop did not log)."""
        if bar is not None:
            bar.close()
        # closing writes the last buffered rows: its time belongs to the stage's cost per tick
        t0 = time.perf_counter()
        if self.writer is not None:
            self.writer.close()
        t1 = time.perf_counter()
        if self.recorder is not None:
            if status in ("physics_diverged", "interrupted"):  # the other endings were logged with their tick
                t_last = ticks[-1].t_s if ticks else 0.0
                self.recorder.log_event(
                    "episode", ENDING_LEVELS[status], f"episode ends: {status} after t = {t_last:.2f} s"
                )
            self.recorder.close()
        self.stage_s["outputs"] += t1 - t0
        self.stage_s["recording"] += time.perf_counter() - t1

    def _write_summary(self, result: EpisodeResult) -> None:
        """Write ``episode.json`` (when there is an output folder), listing the outputs that exist now."""
        if self.writer is None:
            return
        summary = {
            "scenario": self.scenario,
            "seed": self.settings.seed,
            "estimator": self.estimator.name,
            "planner": self.planner.name,
            "status": result.status,
            "metrics": result.metrics,
            "versions": _package_versions(),
            "outputs": outputs_present(self.settings.out_dir),
        }
        if result.status == "interrupted":
            summary["interrupted_during"] = self.interrupted_during
        self.writer.write_summary(summary)


def _progress_bar(total: int, name: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit="tick", leave=False, dynamic_ncols=True)


def _copy_or_none(points: np.ndarray | None) -> np.ndarray | None:
    """A float copy of a planner's array (planners may reuse theirs), or ``None``."""
    return None if points is None else np.array(points, dtype=float)


def _planner_events(status: str, messages: tuple[str, ...]) -> tuple[EventRecord, ...]:
    """The planner's messages as events: WARN for a fallback (by status or by the message), INFO for the rest."""
    return tuple(
        EventRecord(
            "planner", "WARN" if status == "fallback" or str(m).lower().startswith("fallback") else "INFO", str(m)
        )
        for m in messages
    )


def contact_metrics(times_s: np.ndarray, clearances_m: np.ndarray, period_s: float) -> dict[str, Any]:
    """``collisions`` (distinct contacts), ``first_collision_s`` (``None``: none) and ``time_in_contact_s``.

    ``time_in_contact_s`` counts the control periods whose clearance window had a contact (resolution one period).
    """
    contact = np.asarray(clearances_m, dtype=float) < 0.0
    onsets = contact_onsets(clearances_m)
    times = np.asarray(times_s, dtype=float)
    return {
        "collisions": int(np.count_nonzero(onsets)),
        "first_collision_s": float(times[onsets][0]) if onsets.any() else None,
        "time_in_contact_s": float(np.count_nonzero(contact) * period_s),
    }


def planner_metrics(ticks: list[TickRecord]) -> dict[str, Any]:
    """Planner compute time (median, 95th percentile, max per tick; total) and its status counts over the ticks."""
    planner_ms = np.array([r.planner_ms for r in ticks], dtype=float)
    compute_ms = planner_ms + np.array([r.estimator_ms + r.detection_ms for r in ticks], dtype=float)
    statuses = [r.planner_status for r in ticks]
    return {
        "planner_ms_median": float(np.median(planner_ms)),
        "planner_ms_p95": float(np.percentile(planner_ms, 95)),
        "planner_ms_max": float(np.max(planner_ms)),
        "planner_total_s": float(np.sum(planner_ms) * 1e-3),
        "compute_total_s": float(np.sum(compute_ms) * 1e-3),
        "fallbacks": statuses.count("fallback"),
        "waiting_ticks": statuses.count("waiting"),
        "replans": sum(bool(r.replanned) for r in ticks),
    }


def tracking_mot_metrics(ticks: list[TickRecord], max_range_m: float) -> dict[str, Any]:
    """CLEAR MOT, IDF1, duplicate-track and OSPA scores of the episode's tracks (NaN written as ``None``).

    An obstacle is scored at a tick only while some part of it is within the sensor's range ``max_range_m`` of the
    robot (it could be seen); tracks on obstacles out of range count neither way.
    """
    from estimation.mot_metrics import MotFrame, mot_metrics

    frames = []
    for r in ticks:
        xy = np.asarray(r.obstacle_xy_m, dtype=float).reshape(-1, 2)
        reach = np.linalg.norm(xy - np.asarray(r.pose[:2], dtype=float), axis=1) - np.asarray(r.obstacle_radii_m)
        tracks_xy = np.array([t.position_m[:2] for t in r.tracks], dtype=float).reshape(-1, 2)
        frames.append(MotFrame(r.obstacle_ids, xy, np.array([t.track_id for t in r.tracks], dtype=int), tracks_xy,
                               truth_counted=reach <= max_range_m))  # fmt: skip
    scores = mot_metrics(frames)
    return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in scores.items()}


def episode_metrics(ticks: list[TickRecord], scenario: Scenario, collided: bool, wall_s: float) -> dict[str, Any]:
    """Navigation, contact, planner and tracking metrics of an episode (JSON-friendly floats)."""
    if not ticks:
        return {"ticks": 0, "wall_time_s": wall_s}
    xy = np.array([r.pose[:2] for r in ticks])
    sim_t = ticks[-1].t_s
    clear = np.array([r.min_clearance_m for r in ticks])
    errs = np.concatenate([r.tracking_errors_m() for r in ticks])
    errs = errs[np.isfinite(errs)]
    goal_d = ticks[-1].goal_dist_m
    times = np.array([r.t_s for r in ticks])
    return {
        **contact_metrics(times, clear, scenario.control_period_s),
        **planner_metrics(ticks),
        "ticks": len(ticks),
        "sim_time_s": sim_t,
        "wall_time_s": wall_s,
        "real_time_factor": sim_t / wall_s if wall_s > 0 else math.inf,
        "reached_goal": bool(goal_d <= scenario.robot.goal_tolerance_m),
        "time_to_goal_s": sim_t if goal_d <= scenario.robot.goal_tolerance_m else None,
        "final_goal_dist_m": goal_d,
        "path_length_m": float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1))),
        "min_clearance_m": float(np.min(clear[np.isfinite(clear)])) if np.isfinite(clear).any() else None,
        "collided": bool(collided),
        "mean_estimator_ms": float(np.mean([r.estimator_ms for r in ticks])),
        "mean_planner_ms": float(np.mean([r.planner_ms for r in ticks])),
        "tracking_rmse_m": float(np.sqrt(np.mean(np.square(errs)))) if len(errs) else None,
        "detections_per_tick": float(np.mean([len(r.detections_m) for r in ticks])),
        "mot": tracking_mot_metrics(ticks, scenario.sensor.max_range_m),
    }


def run_episode(scenario: Scenario, settings: EpisodeSettings | None = None) -> EpisodeResult:
    """Run one episode of ``scenario`` (see :class:`EpisodeSettings`).

    A scenario with a ``[generator]`` is expanded with the episode's seed first, as ``sdaenav run`` does, so the
    same file and seed give the same episode from Python, the CLI and a sweep (an expanded scenario stays as it is).
    """
    from sim.generate import expand_generator

    settings = settings or EpisodeSettings(seed=scenario.seed)
    return EpisodeRunner(expand_generator(scenario, settings.seed), settings).run()
