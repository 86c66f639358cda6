"""Simulation speed: physics steps per second, control-tick cost by stage, real-time factors and scaling.

Run: ``make bench`` or ``.venv/bin/python benchmarks/bench_sim.py [--quick]``. Prints its figures; asserts
nothing (the bar, scenario 1 with recording at least 20x real time, is reported against).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from sim.environment import make_environment  # noqa: E402
from sim.episode import EpisodeSettings, run_episode  # noqa: E402
from sim.generate import expand_generator  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.world import SCENE_XML  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIO1 = REPO / "scenarios" / "paper_scenario1.toml"
RT_BAR = 20.0  # scenario 1 with recording must run at least this many times faster than real time
TICK_RATIO_BAR = 2.5  # a tick without the planner costs at most this many times its raw mj_step calls
RECORDING_BAR_MS = 0.5  # recording adds at most this much per tick [ms]
RAW_READINGS = 5  # readings of the raw-physics reference of the tick ratio


def raw_steps_per_second(n: int = 20000) -> float:
    """Bare ``mj_step`` of the robot scene (no obstacles, no Python work per step)."""
    m = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    d = mujoco.MjData(m)
    d.ctrl[:] = [5.0, 5.0]
    t = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    return n / (time.perf_counter() - t)


def env_steps_per_second(scenario, n_ticks: int = 200) -> float:
    """Physics steps per second through the environment (obstacles moved, clearance checked each step)."""
    env = make_environment(scenario, seed=0, end_on_collision=False)
    env.reset()
    sub = int(round(scenario.control_period_s / scenario.physics_timestep_s))
    t = time.perf_counter()
    for _ in range(n_ticks):
        env.physics.step(sub)
    return n_ticks * sub / (time.perf_counter() - t)


def raw_tick_ms(scenario, n_ticks: int = 200) -> float:
    """Wall time [ms] of one tick's bare ``mj_step`` calls on the scenario's own model, sensors off.

    The reference of the tick-cost ratio: the same compiled model the episode steps (robot, obstacles, rays),
    with nothing but MuJoCo in the loop.
    """
    env = make_environment(scenario, seed=0, end_on_collision=False)
    env.reset()
    model, data = env.physics.model.ptr, env.physics.data.ptr
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    data.ctrl[:] = 5.0
    sub = int(round(scenario.control_period_s / scenario.physics_timestep_s))
    t = time.perf_counter()
    for _ in range(n_ticks * sub):
        mujoco.mj_step(model, data)
    return 1e3 * (time.perf_counter() - t) / n_ticks


def episode(scenario, record: bool, repeats: int, estimator: str | None = None, planner: str = "go-to-goal") -> dict:
    """Median real-time factor and stage costs of full episodes (go-to-goal; the scenario's estimator by default)."""
    rtf, stages = [], []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            res = run_episode(scenario, EpisodeSettings(seed=1, out_dir=Path(tmp), record=record, estimator=estimator,
                                                        planner=planner, end_on_collision=False))  # fmt: skip
        rtf.append(res.metrics["real_time_factor"])
        stages.append(res.metrics["stage_ms_per_tick"])
    med = {k: statistics.median(s[k] for s in stages) for k in stages[0]}
    return {"rtf": statistics.median(rtf), "stages": med, "ticks": res.metrics["ticks"]}


def recorder_replay_ms(scenario, replays: int = 15) -> tuple[float, float]:
    """The recorder alone: (min, median) wall time per tick [ms] of re-recording one episode's ticks ``replays`` times.

    The episode's ``TickRecord`` s are captured once (go-to-goal, seed 1), then logged to a fresh recorder per
    replay, ``close`` included: what recording adds to a tick, without the episode's other stages around it (the
    stage figure above moves with everything else the machine does).
    """
    import copy

    from sim import recording

    ticks = []
    log_tick = recording.EpisodeRecorder.log_tick

    def capture(recorder, rec):  # the benchmark's own hook: the episode builds its recorder itself
        ticks.append(copy.deepcopy(rec))
        log_tick(recorder, rec)

    with tempfile.TemporaryDirectory() as tmp:
        recording.EpisodeRecorder.log_tick = capture
        try:
            run_episode(scenario, EpisodeSettings(seed=1, out_dir=Path(tmp), record=True, planner="go-to-goal",
                                                  end_on_collision=False))  # fmt: skip
        finally:
            recording.EpisodeRecorder.log_tick = log_tick
        times = []
        for _ in range(replays):
            recorder = recording.EpisodeRecorder(Path(tmp) / "replay.rrd", scenario, 0.2)
            recorder.log_static()
            t = time.perf_counter()
            for rec in ticks:
                recorder.log_tick(rec)
            recorder.close()
            times.append(1e3 * (time.perf_counter() - t) / len(ticks))
    return min(times), statistics.median(times)


def with_rays_and_obstacles(base, num_rays: int, num_obstacles: int):
    """Scenario 1's arena with ``num_rays`` rays and ``num_obstacles`` generated crossing obstacles."""
    s = replace(base, sensor=replace(base.sensor, num_rays=num_rays), moving_obstacles=(),
                generator=replace(base.generator, kind="crossing_flows", num_obstacles=num_obstacles,
                                  keep_out_m=1.0))  # fmt: skip
    return expand_generator(s, seed=0)


def non_planner_ms(stages: dict) -> float:
    """A tick's cost without the planner [ms]: the sum of its other stages (the tick-ratio bar's numerator)."""
    return sum(v for k, v in stages.items() if k != "planner")


def paired_tick_ratios(base, rounds: int = 5) -> list[float]:
    """Tick without the planner / raw physics, per episode, the raw reference read just before and just after it.

    The machine's speed moves by 2x within minutes here: a ratio of two figures taken seconds apart varies less
    than one of medians taken a minute apart.
    """
    ratios = []
    for _ in range(rounds):
        before = raw_tick_ms(base)
        stages = episode(base, False, 1)["stages"]
        after = raw_tick_ms(base)
        ratios.append(non_planner_ms(stages) / (0.5 * (before + after)))
    return ratios


def tick_ratio(base, stages_off: dict, stages_on: dict) -> None:
    """The tick's cost beside its raw physics (ratios: these machines vary 2x in speed within a session)."""
    # the median of several readings, as the episodes' stage costs are: one reading moves the ratio by 0.5x
    raw = statistics.median(raw_tick_ms(base) for _ in range(RAW_READINGS))
    non_planner = non_planner_ms(stages_off)
    print(f"  one tick's raw mj_step calls (sensors off):       {raw:7.3f} ms (median of {RAW_READINGS} readings)")
    print(
        f"  tick without the planner, recording off:          {non_planner:7.3f} ms = {non_planner / raw:4.2f}x raw "
        f"physics (bar <= {TICK_RATIO_BAR}x: {'meets' if non_planner / raw <= TICK_RATIO_BAR else 'MISSES'})"
    )
    rec = stages_on.get("recording", 0.0)
    print(f"  recording per tick (episode stage):               {rec:7.3f} ms (bar <= {RECORDING_BAR_MS} ms: "
          f"{'meets' if rec <= RECORDING_BAR_MS else 'MISSES'})")  # fmt: skip
    ratios = paired_tick_ratios(base)
    print(f"  the same, paired: {len(ratios)} episodes, each between two raw readings: "
          f"{statistics.median(ratios):.2f}x median ({min(ratios):.2f}-{max(ratios):.2f}x; bar <= {TICK_RATIO_BAR}x: "
          f"{'meets' if statistics.median(ratios) <= TICK_RATIO_BAR else 'MISSES'} on the median)")  # fmt: skip
    best, median = recorder_replay_ms(base)
    print(
        f"  recorder alone, replaying the episode's ticks:    {median:7.3f} ms median, {best:.3f} ms min of 15 "
        f"(bar <= {RECORDING_BAR_MS} ms: {'meets' if median <= RECORDING_BAR_MS else 'MISSES'} on the median)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and a shorter scaling table")
    args = ap.parse_args()
    repeats = 1 if args.quick else 3
    base = load_scenario(SCENARIO1)
    print(f"machine: {os.cpu_count()} cores; numpy {np.__version__}, mujoco {mujoco.__version__}")
    print(f"raw mj_step (robot scene):              {raw_steps_per_second():10.0f} steps/s")
    print(f"environment physics step (scenario 1):  {env_steps_per_second(base):10.0f} steps/s")

    print("\nscenario 1, go-to-goal planner, until the goal (collisions do not stop it)")
    rows = {}
    for est in ("ground-truth", base.estimator.name):
        for record in (False, True):
            r = episode(base, record, repeats, estimator=est)
            rows[(est, record)] = r
            print(f"  estimator {est:<13} recording {'on ' if record else 'off'}: {r['rtf']:6.1f}x real time "
                  f"over {r['ticks']} ticks")  # fmt: skip
    rows[True] = rows[(base.estimator.name, True)]
    print(f"  cost of one control tick by stage [ms] ({base.estimator.name}, recording on):")
    for k, v in rows[True]["stages"].items():
        print(f"    {k:<22}{v:8.3f}")
    print(f"    {'total':<22}{sum(rows[True]['stages'].values()):8.3f}")
    verdict = "meets" if rows[True]["rtf"] >= RT_BAR else "MISSES"
    print(f"  bar: >= {RT_BAR:.0f}x real time with recording: {verdict} ({rows[True]['rtf']:.1f}x)")
    tick_ratio(base, rows[(base.estimator.name, False)]["stages"], rows[True]["stages"])

    print(f"\nscaling ({base.estimator.name} estimator, recording on): real-time factor and tick cost [ms]")
    rays = (8, 36, 360)
    obstacles = (3, 10) if args.quick else (3, 10, 30)
    print("  rays \\ obstacles " + "".join(f"{n:>18}" for n in obstacles))
    for nr in rays:
        cells = []
        for no in obstacles:
            s = with_rays_and_obstacles(base, nr, no).with_overrides(duration_s=10.0)
            r = episode(s, True, 1)
            cells.append(f"{r['rtf']:7.1f}x {sum(r['stages'].values()):6.2f}ms")
        print(f"  {nr:>16} " + "".join(f"{c:>18}" for c in cells))


if __name__ == "__main__":
    main()
