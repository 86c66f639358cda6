"""The ``sdaenav`` command line: ``run``, ``scenarios``, ``view`` (and the tracking commands).

Bad input (a scenario file, a data file, a noise setting, an unknown estimator, a checkpoint, an output path that
cannot be written) ends with a one-line message on stderr naming the file, field or flag, and exit status 2, never a
traceback (set ``SDAENAV_DEBUG=1`` to see one). Output paths are checked before any work starts. Ctrl-C ends with
exit status 130 (``run`` leaves ``episode.json`` with status ``interrupted``).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from estimation import DEFAULT_ESTIMATOR, DEFAULT_TRACK_ESTIMATOR

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C
MAX_SEED = 2**63 - 1  # seeds are non-negative 64-bit integers (as a scenario's ``seed``)
MAX_SIGMA_M = 10.0  # largest noise or nominal sigma a flag takes [m]
MAX_ACCEL_PSD_M2PS3 = 1e4  # largest white-acceleration PSD --accel-psd takes [m^2/s^3]
MAX_MESSAGE_CHARS = 400  # an error message longer than this is cut (one readable line)


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """Argument parser whose usage errors are one line (and exit 2), like every other refusal."""

    def error(self, message: str):
        """Print ``PROG: error: MESSAGE (see PROG --help)`` and exit with status 2."""
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def one_line(text: str) -> str:
    """``text`` on one line (newlines and runs of spaces collapsed), cut to ``MAX_MESSAGE_CHARS``."""
    line = " ".join(str(text).split())
    return line if len(line) <= MAX_MESSAGE_CHARS else line[: MAX_MESSAGE_CHARS - 3] + "..."


def check_seed(value: int | None, flag: str = "--seed") -> int | None:
    """A seed flag: ``None`` or an integer in [0, 2^63 - 1]."""
    if value is not None and not 0 <= value <= MAX_SEED:
        raise CliError(f"{flag}: expected an integer in [0, {MAX_SEED}], got {value}")
    return value


def check_positive(value: float, flag: str, unit: str, maximum: float = math.inf) -> float:
    """A number flag that must be finite, positive and at most ``maximum`` (NaN and infinity are refused)."""
    if not (math.isfinite(value) and 0 < value <= maximum):
        limit = "" if math.isinf(maximum) else f" of at most {maximum:g}"
        raise CliError(f"{flag}: expected a positive finite number{limit} [{unit}], got {value}")
    return value


def check_count(value: int | None, flag: str, low: int, high: int) -> int | None:
    """An integer flag in [low, high] (``None``: not given)."""
    if value is not None and not low <= value <= high:
        raise CliError(f"{flag}: expected an integer in [{low}, {high}], got {value}")
    return value


def parse_noise_flag(text: str, flag: str = "--noise") -> tuple[str, float]:
    """``KIND:SIGMA`` of a noise flag, with SIGMA at most ``MAX_SIGMA_M``."""
    from estimation.noise import parse_noise_arg

    try:
        kind, sigma = parse_noise_arg(text)
    except ValueError as exc:
        raise CliError(f"{flag}: {exc}") from None
    if sigma > MAX_SIGMA_M:
        raise CliError(f"{flag}: SIGMA must be at most {MAX_SIGMA_M:g} m, got {sigma:g}")
    return kind, sigma


def output_dir(path: Path, flag: str = "--out") -> Path:
    """Create and check the output folder of a command before it starts working."""
    from sim.outputs import OutputPathError, check_output_dir

    try:
        return check_output_dir(path)
    except OutputPathError as exc:
        raise CliError(f"{flag}: {exc}") from None


def output_file(path: Path, flag: str = "--out") -> Path:
    """Check the output file of a command (its folder is created) before it starts working."""
    from sim.outputs import OutputPathError, check_output_file

    try:
        return check_output_file(path)
    except OutputPathError as exc:
        raise CliError(f"{flag}: {exc}") from None


def resolve_scenario_path(text: str) -> Path:
    """A scenario given as a path, or as the name of a file in the project's ``scenarios/`` folder."""
    from sim.config import find_scenario
    from sim.scenario import ScenarioError

    try:
        return find_scenario(text)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="sdaenav",
        description="Robot navigation among moving obstacles: MuJoCo episodes, SDAE-tuned EKF tracking, Rerun.",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run one episode of a scenario and write its outputs")
    run.add_argument("scenario", help="scenario file (TOML) or the name of one in scenarios/")
    run.add_argument("--seed", type=int, default=None, help="seed of all randomness (default: the scenario's)")
    run.add_argument("--noise", default=None, metavar="KIND:SIGMA",
                     help="range noise, e.g. white:0.02, pink:0.05, brown:0.05, blue:0.05, or none")  # fmt: skip
    run.add_argument("--duration", type=float, default=None, metavar="S", help="episode length [s]")
    run.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="output directory (default: runs/<scenario>_seed<N>)")  # fmt: skip
    run.add_argument("--record", action=argparse.BooleanOptionalAction, default=True,
                     help="write a Rerun recording (recording.rrd) into DIR (default: on)")  # fmt: skip
    run.add_argument("--plot", action=argparse.BooleanOptionalAction, default=True,
                     help="write a top-down picture (episode.png) into DIR (default: on)")  # fmt: skip
    run.add_argument("--estimator", default=None,
                     help="obstacle estimator by name (default: the scenario's); a,b runs one episode per estimator "
                          "into OUT/a, OUT/b (to view side by side)")  # fmt: skip
    run.add_argument("--planner", default=None, help="planner by name (default: the scenario's)")
    run.add_argument("--checkpoint", type=Path, default=None, metavar="FILE",
                     help="SDAE/DAE checkpoint for the network estimators (default: the shipped one)")  # fmt: skip
    run.add_argument("--stop-on-collision", action=argparse.BooleanOptionalAction, default=True,
                     help="end the episode at the first collision (default: on)")  # fmt: skip
    run.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                     help="progress bar (default: on when stderr is a terminal)")  # fmt: skip
    run.set_defaults(handler=cmd_run)

    sc = sub.add_parser("scenarios", help="list the shipped scenarios with one-line descriptions")
    sc.set_defaults(handler=cmd_scenarios)

    view = sub.add_parser("view", help="open recordings in one Rerun viewer (or say how)")
    view.add_argument("files", type=Path, nargs="+", metavar="FILE",
                      help="recording.rrd files or episode output directories; several open side by side in one "
                           "viewer (one layout, each listed by scenario, estimator, planner and seed)")  # fmt: skip
    view.set_defaults(handler=cmd_view)
    train = sub.add_parser("train", help="train the paper's SDAE (or the DAE baseline) and write a checkpoint")
    train.add_argument("--out", type=Path, default=Path("checkpoints/sdae.safetensors"), metavar="FILE",
                       help="checkpoint to write (default: checkpoints/sdae.safetensors)")  # fmt: skip
    train.add_argument("--optimizer", choices=("adam", "sgd"), default="adam", help="Adam (Table 1) or SGD")
    train.add_argument("--hidden", default="20,20", help="hidden layer widths, e.g. 20,20 (SDAE) or 20 (DAE)")
    train.add_argument("--epochs", type=int, default=None, help="fine-tuning epochs (default 100)")
    train.add_argument("--samples", type=int, default=None, help="training windows (default 5000)")
    train.add_argument("--init", choices=("random", "ga"), default="random",
                       help="initial weights: random or genetic-algorithm optimised (Fig. 7)")  # fmt: skip
    train.add_argument("--seed", type=int, default=None, help="seed of data, weights and batches")
    train.add_argument("--period", type=float, default=None, metavar="S",
                       help="sample period of the training windows [s] (default 0.1; away from it the shipped "
                            "networks' longer budget, unless --epochs / --samples say otherwise)")  # fmt: skip
    train.add_argument("--center", choices=("quadratic", "line", "mean", "last"), default="quadratic",
                       help="what is taken out of each window before the network: its least-squares parabola "
                            "(default), straight line, mean or newest sample")  # fmt: skip
    train.set_defaults(handler=cmd_train)

    track = sub.add_parser("track", help="track the obstacles of a trajectory or sensor log with any estimator")
    src = track.add_mutually_exclusive_group(required=True)
    src.add_argument("--trajectory", type=Path, metavar="FILE", help="clean truth; noise added with --noise")
    src.add_argument("--measurements", type=Path, metavar="FILE", help="already noisy positions (a sensor log)")
    track.add_argument("--truth", type=Path, metavar="FILE", help="ground truth of --measurements, for metrics")
    track.add_argument("--format", choices=("csv", "eth-ucy"), default="csv",
                       help="csv (t,id,x,y) or eth-ucy (frame ped x y)")  # fmt: skip
    track.add_argument("--frame-period", type=float, default=0.4, metavar="S",
                       help="seconds per ETH/UCY row (0.4; 0.667 for biwi_eth)")  # fmt: skip
    track.add_argument("--noise", default="white:0.1", metavar="KIND:SIGMA", help="noise added to --trajectory")
    track.add_argument("--nominal-sigma", type=float, default=None, metavar="S",
                       help="the sensor's datasheet sigma [m] (default: the --noise sigma, or 0.1)")  # fmt: skip
    track.add_argument("--estimator", default=DEFAULT_TRACK_ESTIMATOR,
                       help=f"R estimator name, sdae-bank (SDAE R, a bank of filters over q, Huber's update), "
                       f"sdae-aq (SDAE R, whiteness-adapted Q) or pf (default: {DEFAULT_TRACK_ESTIMATOR})",
                       )  # fmt: skip
    track.add_argument("--model", choices=("cv", "unicycle"), default="cv", help="filter motion model")
    track.add_argument("--accel-psd", type=float, default=None, metavar="Q",
                       help="white-acceleration PSD of the motion model [m^2/s^3] (default 0.5, set for the "
                       "simulated obstacles; about 0.05 suits ETH/UCY pedestrians, see the README)")  # fmt: skip
    track.add_argument("--checkpoint", type=Path, default=None, metavar="FILE",
                       help="SDAE/DAE checkpoint for the network estimators (default: the shipped one)")  # fmt: skip
    track.add_argument("--seed", type=int, default=0, help="seed of the added noise and of the particle filter")
    track.add_argument("--out", type=Path, default=Path("out/track"), metavar="DIR", help="output directory")
    track.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                       help="progress bar on stderr (default: when stderr is a terminal)")  # fmt: skip
    track.set_defaults(handler=cmd_track)

    bench = sub.add_parser("bench", help="reproduce the paper's tables")
    bench.add_argument("what", choices=("tracking", "planning"),
                       help="tracking: Tables 2 and 3 with stronger peers; planning: Table 4 and random "
                       "scenarios")  # fmt: skip
    bench.add_argument("--quick", action="store_true", help="fewer seeds / episodes (a quick look)")
    bench.add_argument("--seeds", type=int, default=None, help="tracking: number of seeds per cell")
    bench.add_argument("--episodes", type=int, default=None, metavar="N",
                       help="planning: random scenarios, episode seeds 0..N-1 (default 100)")  # fmt: skip
    bench.add_argument("--workers", type=int, default=None, metavar="N",
                       help="worker processes (default: min(2, CPUs))")  # fmt: skip
    bench.add_argument("--planners", default=None, metavar="A,B",
                       help="planning: planners to run (default: every registered one)")  # fmt: skip
    bench.add_argument("--predictors", default=None, metavar="A,B",
                       help="planning: predictors of the mpc sweep (default: ground-truth-future, ground-truth, "
                       f"{DEFAULT_ESTIMATOR}, sdae-aq, sdae, fixed, raw-cv)")  # fmt: skip
    bench.add_argument("--out", type=Path, default=None, metavar="DIR",
                       help="output folder (default: out/bench_tracking, or bench_out/planning)")  # fmt: skip
    bench.add_argument("--data-dir", type=Path, default=None, metavar="DIR",
                       help="tracking: the folder holding eth_ucy/ (default: $SDAENAV_DATA; `make` sets it to "
                       "../shared/data)")  # fmt: skip
    bench.set_defaults(handler=cmd_bench)
    from sim.sweep import add_sweep_parser  # sweep, sweep report, sweep compare (their code is in sim/sweep.py)

    add_sweep_parser(sub)
    return ap


def cmd_train(args: argparse.Namespace) -> int:
    """``sdaenav train``: train with progress and write a checkpoint."""
    from estimation.sdae import TrainingConfig, period_budget, save_checkpoint, train_sdae
    from estimation.training_data import TrainingDataConfig
    from sim.outputs import atomic_output

    try:
        hidden = tuple(int(h) for h in args.hidden.split(","))
    except ValueError:
        raise CliError(f"--hidden: expected comma-separated layer widths such as 20,20, got {args.hidden!r}") from None
    if not (1 <= len(hidden) <= 8 and all(1 <= h <= 1000 for h in hidden)):
        raise CliError(f"--hidden: expected 1 to 8 layer widths in [1, 1000], got {args.hidden!r}")
    check_seed(args.seed)
    check_count(args.epochs, "--epochs", 1, 10_000)
    check_count(args.samples, "--samples", 10, 1_000_000)
    output_file(args.out)
    changes: dict = {"optimizer": args.optimizer, "hidden": hidden, "init": args.init}
    data: dict = {"center": args.center}
    if args.period is not None:
        if not (math.isfinite(args.period) and 0.01 <= args.period <= 5.0):
            raise CliError(f"--period: expected a sample period in [0.01, 5] s, got {args.period}")
        data["dt_s"] = args.period
        changes.update(period_budget(args.period, args.optimizer))
    changes["data"] = TrainingDataConfig(**data)
    for key, value in (("epochs", args.epochs), ("n_samples", args.samples), ("seed", args.seed)):
        if value is not None:
            changes[key] = value
    try:
        config = TrainingConfig(**changes)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    model, history = train_sdae(config, progress=True)
    with atomic_output(args.out) as tmp:  # a killed run leaves no half-written checkpoint
        save_checkpoint(tmp, model, config, history=history)
    path = args.out
    ratios = ", ".join(f"{k} {v:.2f}" for k, v in history.get("heldout_mse_ratio", {}).items())
    print(f"trained {len(hidden)}-hidden-layer network in {history['train_seconds']:.1f} s; held-out output/input "
          f"MSE: {ratios}")  # fmt: skip
    print(f"checkpoint: {path}")
    return 0


def _read_tracks(path: Path, fmt: str, frame_period_s: float):
    from sim.motion import read_eth_ucy, read_trajectory_csv

    try:
        if fmt == "eth-ucy":
            return read_eth_ucy(path, frame_period_s)
        return read_trajectory_csv(path)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _track_inputs(args: argparse.Namespace) -> tuple[dict, dict | None, float | None]:
    """Measurements, truth (or ``None``) and the true noise sigma (``None``: unknown) of ``sdaenav track``."""
    import numpy as np

    from estimation.offline import add_noise

    kind, noise_sigma = parse_noise_flag(args.noise)
    if args.trajectory is not None:
        truth = _read_tracks(args.trajectory, args.format, args.frame_period)
        return add_noise(truth, kind, noise_sigma, np.random.default_rng(args.seed)), truth, noise_sigma
    measurements = _read_tracks(args.measurements, args.format, args.frame_period)
    truth = _read_tracks(args.truth, args.format, args.frame_period) if args.truth is not None else None
    return measurements, truth, None


def cmd_track(args: argparse.Namespace) -> int:
    """``sdaenav track``: estimates.csv (and metrics.json when the truth is known)."""
    from estimation.offline import offline_estimator_names, track_all, write_metrics
    from sim.outputs import atomic_output

    if args.estimator not in offline_estimator_names():
        raise CliError(f"--estimator: unknown {args.estimator!r}; expected one of: "
                       f"{', '.join(offline_estimator_names())}")  # fmt: skip
    check_positive(args.frame_period, "--frame-period", "s", maximum=60.0)
    if args.nominal_sigma is not None:
        check_positive(args.nominal_sigma, "--nominal-sigma", "m", maximum=MAX_SIGMA_M)
    if args.accel_psd is not None:
        check_positive(args.accel_psd, "--accel-psd", "m^2/s^3", maximum=MAX_ACCEL_PSD_M2PS3)
    check_seed(args.seed)
    parse_noise_flag(args.noise)
    if args.truth is not None and args.measurements is None:
        raise CliError("--truth: only with --measurements (--trajectory is the truth itself)")
    r_settings = _network_settings(args.estimator, args.checkpoint)
    output_dir(args.out)
    measurements, truth, true_sigma = _track_inputs(args)
    nominal = args.nominal_sigma if args.nominal_sigma is not None else (true_sigma or 0.1)
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    with atomic_output(args.out / "estimates.csv") as tmp:  # written while filtering, renamed when complete
        output = _checked(lambda: track_all(measurements, args.estimator, nominal, truth=truth,
                                            true_sigma_m=true_sigma, model=args.model, seed=args.seed,
                                            r_settings=r_settings, estimates_path=tmp, progress=progress,
                                            accel_psd_m2ps3=args.accel_psd))  # fmt: skip
    files = ["estimates.csv"]
    if output.metrics:
        config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "handler"}
        with atomic_output(args.out / "metrics.json") as tmp:
            write_metrics(tmp, output, config)
        files.append("metrics.json")
        m = output.metrics
        ise, mae = m.get("mean_ise", float("nan")), m.get("mean_mae", float("nan"))
        print(f"{args.estimator}: {m['num_tracks']} tracks, pooled RMSE {m['pooled_rmse']:.4f} m, "
              f"mean ISE {ise:.4g}, mean MAE {mae:.4g} m")  # fmt: skip
    else:
        if (args.out / "metrics.json").is_file():  # an earlier run's, with truth: not this run's output
            (args.out / "metrics.json").unlink()
            print(f"removed {args.out / 'metrics.json'} of an earlier run (no truth given: no metrics)",
                  file=sys.stderr)  # fmt: skip
        print(f"{args.estimator}: {output.num_filtered} tracks filtered (no truth given: no metrics)")
    print(f"outputs: {args.out}/ ({', '.join(files)})")
    return 0


def _name_list(text: str | None, flag: str, registered: Sequence[str], known: Sequence[str]) -> tuple[str, ...] | None:
    """Names of a comma-separated flag; a name neither registered nor known to the benchmark is a usage error."""
    if text is None:
        return None
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise CliError(f"{flag}: expected comma-separated names, got {text!r}")
    unknown = [n for n in names if n not in registered and n not in known]
    if unknown:
        raise CliError(f"{flag}: unknown {unknown[0]!r}; expected some of: {', '.join(sorted({*registered, *known}))}")
    return names


def _benchmark_harness(name: str):
    """``benchmarks.<name>`` of the checkout (:func:`sim.checkout.benchmark_module`); no checkout: one line, exit 2."""
    from sim.checkout import benchmark_module

    try:
        return benchmark_module(name)
    except RuntimeError as exc:  # no checkout (benchmark_module's refusal, already one line saying what to do)
        raise CliError(str(exc)) from None


def cmd_bench_planning(args: argparse.Namespace) -> int:
    """``sdaenav bench planning``: Table 4 on the paper's scenarios and the random benchmark, with the bar verdicts."""
    from estimation.registry import estimator_names
    from planning.registry import planner_names

    harness = _benchmark_harness("planning_harness")
    if args.seeds is not None:
        raise CliError("--seeds: only for bench tracking (bench planning takes --episodes)")
    changes: dict = {}
    if args.episodes is not None:
        changes["episodes"] = check_count(args.episodes, "--episodes", 1, 100_000)
    if args.workers is not None:
        changes["workers"] = check_count(args.workers, "--workers", 1, 64)
    planners = _name_list(args.planners, "--planners", planner_names(), harness.KNOWN_PLANNERS)
    if planners is not None:
        changes["planners"] = planners
    predictors = _name_list(args.predictors, "--predictors", estimator_names(), harness.PREDICTORS)
    if predictors is not None:
        changes["predictors"] = predictors
    settings = harness.PlanningBenchSettings.for_run(args.quick, **changes)
    out = output_dir(args.out or Path("bench_out/planning"))
    report = harness.run_planning_benchmark(out, settings, progress=True)
    for bar in report.bars:
        print(bar.line())
    if report.missing:
        print("skipped (not available): " + "; ".join(f"{k} ({v})" for k, v in report.missing.items()))
    print(f"{len(report.results)} episodes ({len(report.failed)} failed) in {report.elapsed_s:.0f} s; "
          f"tables: {report.paths['tables']}")  # fmt: skip
    print(f"outputs: {out}/ ({', '.join(sorted(p.name for p in report.paths.values()))})")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """``sdaenav bench tracking|planning``: the paper's tables beside stronger peers, with the bar verdicts."""
    if args.what == "planning":
        if args.data_dir is not None:
            raise CliError("--data-dir: only for bench tracking (the planning benchmark reads no data files)")
        return cmd_bench_planning(args)
    for flag in ("episodes", "planners", "predictors"):
        if getattr(args, flag) is not None:
            raise CliError(f"--{flag}: only for bench planning")
    check_count(args.seeds, "--seeds", 2, 10_000)  # at least 2 seeds for an interval
    check_count(args.workers, "--workers", 1, 64)
    args.out = output_dir(args.out or Path("out/bench_tracking"))
    harness = _benchmark_harness("tracking_harness")
    if args.data_dir is not None:
        try:
            harness.use_data_dir(args.data_dir)  # read by the harness and by its sweep workers
        except NotADirectoryError as exc:
            raise CliError(str(exc)) from None
    report = harness.run_tracking_benchmark(args.out, quick=args.quick, seeds=args.seeds, progress=True,
                                            workers=args.workers)  # fmt: skip
    for bar in report.bars:
        print(bar.line())
    if report.missing_rows:
        print(
            "rows skipped (R estimator not available): "
            + "; ".join(f"{k} ({v})" for k, v in report.missing_rows.items())
        )
    print(f"{len(report.rows)} rows in {report.elapsed_s:.0f} s; tables: {report.paths['tables']}")
    print(f"outputs: {args.out}/ ({', '.join(sorted(p.name for p in report.paths.values()))})")
    return 0


def _network_settings(estimator: str, checkpoint: Path | None) -> dict:
    """R-estimator settings for ``--checkpoint`` (only the network estimators take one)."""
    from estimation.registry import network_estimator_names, runs_network

    if checkpoint is None:
        return {}
    if not runs_network(estimator):
        names = ", ".join(network_estimator_names())
        raise CliError(f"--checkpoint: only the network estimators ({names}) take a checkpoint")
    if not checkpoint.is_file():
        raise CliError(f"--checkpoint: {checkpoint}: no such file")
    _check_checkpoint(checkpoint, estimator, "--checkpoint")
    return {"checkpoint": str(checkpoint)}


def _check_checkpoint(checkpoint: str | Path, estimator: str, where: str) -> None:
    """Load the checkpoint once: a damaged one, or one of another kind than ``estimator`` runs, is a usage error."""
    from estimation.registry import network_r_name
    from estimation.sdae_checkpoint import read_inference_checkpoint  # no torch: only training needs it

    try:  # a variant (sdae-imm, sdae-aq) runs the network of the R estimator it names
        read_inference_checkpoint(checkpoint, network_r_name(estimator) or estimator)
    except ValueError as exc:
        raise CliError(f"{where}: {exc}") from None


def _checked(build):
    """Call ``build()``; a bad setting or checkpoint (``ValueError``, ``CheckpointError``) is a one-line error."""
    try:
        return build()
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _run_scenario(args: argparse.Namespace):
    """The scenario of ``sdaenav run`` with ``--noise`` and ``--duration`` applied and generated, and its seed."""
    from sim.config import resolve_scenario
    from sim.scenario import MAX_DURATION_S, ScenarioError, load_scenario

    path = resolve_scenario_path(args.scenario)
    seed = None if args.seed is None else check_seed(args.seed)
    noise = None if args.noise is None else parse_noise_flag(args.noise)
    overrides = {}
    if args.duration is not None:
        overrides["duration_s"] = check_positive(args.duration, "--duration", "s", maximum=MAX_DURATION_S)
    try:
        return resolve_scenario(path, seed, noise=noise, overrides=overrides)
    except ScenarioError as exc:  # e.g. too many physics steps: the flag made it so, unless the file is invalid
        if noise is None and not overrides:
            raise
        load_scenario(path)
        flags = " / ".join(f for f, v in (("--noise", noise), ("--duration", args.duration)) if v is not None)
        raise CliError(f"{flags}: {exc}") from None


def _check_component(make, name: str, settings: dict, where: str) -> None:
    """Build a component once to check its settings; a refusal names where the name and settings came from."""
    try:
        make(name, **settings)
    except ValueError as exc:
        raise CliError(f"{where}: {exc}") from None


def _run_components(args: argparse.Namespace, scenario) -> tuple[str, dict]:
    """Estimator name and settings of ``sdaenav run``; estimator and planner are checked by building them."""
    from estimation.registry import estimator_names, make_estimator
    from planning.registry import make_planner, planner_names

    if args.estimator is not None and args.estimator not in estimator_names():
        raise CliError(f"--estimator: unknown {args.estimator!r}; expected one of: {', '.join(estimator_names())}")
    if args.planner is not None and args.planner not in planner_names():
        raise CliError(f"--planner: unknown {args.planner!r}; expected one of: {', '.join(planner_names())}")
    est_name = args.estimator or scenario.estimator.name
    from_file = est_name == scenario.estimator.name
    est_settings = dict(scenario.estimator.settings) if from_file else {}
    est_where = f"{scenario.source}: field 'estimator'" if from_file else "--estimator"
    r_settings = _network_settings(est_name, args.checkpoint)
    if r_settings:
        est_settings["r_settings"] = {**est_settings.get("r_settings", {}), **r_settings}
    elif isinstance(est_settings.get("r_settings"), dict) and "checkpoint" in est_settings["r_settings"]:
        _check_checkpoint(est_settings["r_settings"]["checkpoint"], est_name, f"{est_where}.r_settings.checkpoint")
    _check_component(make_estimator, est_name, est_settings, est_where)
    plan_name = args.planner or scenario.planner.name
    if plan_name == scenario.planner.name:
        where = f"{scenario.source}: field 'planner'"
        _check_component(make_planner, plan_name, dict(scenario.planner.settings), where)
    else:
        _check_component(make_planner, plan_name, {}, "--planner")
    return est_name, est_settings


def _interrupted_at_start_up(out: Path, summary: dict, cleared: bool) -> None:
    """Leave ``episode.json`` (status ``interrupted``, no ticks) when Ctrl-C came before the episode's first tick."""
    from planning.interrupts import deferred_interrupts
    from sim.outputs import clear_stale_outputs, outputs_present, write_episode_summary

    with deferred_interrupts():  # a second Ctrl-C waits until the file is written
        if not cleared:
            clear_stale_outputs(out)
        if not (out / "episode.json").is_file():  # (the episode itself wrote none)
            outputs = sorted({"episode.json", *outputs_present(out)})
            write_episode_summary(out, {**summary, "status": "interrupted", "interrupted_during": "start-up",
                                        "metrics": {"ticks": 0}, "outputs": outputs})  # fmt: skip


def _print_run_summary(scenario, seed: int, planner: str, result, out: Path, record: bool) -> None:
    """The closing lines of ``sdaenav run``: status and figures, planner timing, the outputs written."""
    from sim.outputs import outputs_present

    m = result.metrics
    clearance = m.get("min_clearance_m")
    if not m.get("ticks"):
        print(f"{scenario.name} seed {seed}: {result.status} before the first tick (no figures)")
        print(f"outputs: {out}/ ({', '.join(outputs_present(out))})")
        return
    print(
        f"{scenario.name} seed {seed}: {result.status} after {m.get('sim_time_s', 0.0):.1f} s simulated "
        f"({m.get('real_time_factor', 0.0):.0f}x real time); path {m.get('path_length_m', 0.0):.2f} m, "
        f"goal distance {m.get('final_goal_dist_m', float('nan')):.2f} m, "
        f"min clearance {'n/a' if clearance is None else f'{clearance:.2f} m'}"
    )
    stats = m.get("planner_statistics") or {}
    if "planner_ms_median" in m:
        print(
            f"planner {planner}: {m['planner_ms_median']:.1f} ms per tick "
            f"(p95 {m['planner_ms_p95']:.1f}, max {m['planner_ms_max']:.1f}), {m.get('replans', 0)} re-plans, "
            f"{m.get('fallbacks', 0)} fallbacks"
            + (f", {stats['solver_failures']} solver failures" if "solver_failures" in stats else "")
            + f"; collisions {m.get('collisions', 0)}"
        )
    files = outputs_present(out)
    print(f"outputs: {out}/ ({', '.join(files)})")
    if record and "recording.rrd" in files:
        print(f"inspect: sdaenav view {out / 'recording.rrd'}")


def cmd_run(args: argparse.Namespace) -> int:
    """``sdaenav run``: one episode with outputs and (by default) a recording; Ctrl-C leaves an honest record.

    ``--estimator a,b`` runs the episode once per estimator, into ``OUT/a`` and ``OUT/b``, for side-by-side viewing.
    """
    if args.estimator is not None and "," in args.estimator:
        return _run_each_estimator(args)
    from sim.episode import EpisodeSettings, run_episode
    from sim.outputs import clear_stale_outputs

    scenario, seed = _run_scenario(args)
    out = output_dir(args.out or Path("runs") / f"{scenario.name}_seed{seed}")
    plan_name = args.planner or scenario.planner.name
    summary = {"scenario": scenario, "seed": seed, "estimator": args.estimator or scenario.estimator.name,
               "planner": plan_name}  # fmt: skip
    cleared = False
    try:
        est_name, est_settings = _run_components(args, scenario)
        stale = clear_stale_outputs(out)
        cleared = True
        if stale:
            print(f"sdaenav: removed the outputs of an earlier run from {out}/: {', '.join(stale)}", file=sys.stderr)
        settings = EpisodeSettings(
            seed=seed,
            estimator=est_name,
            estimator_settings=est_settings,
            planner=args.planner,
            out_dir=out,
            record=args.record,
            plot=args.plot,
            plot_in_background=True,  # matplotlib imported beside the episode, not after it (sim.plot_worker)
            progress=sys.stderr.isatty() if args.progress is None else args.progress,
            end_on_collision=args.stop_on_collision,
        )
        result = run_episode(scenario, settings)
    except KeyboardInterrupt:
        _interrupted_at_start_up(out, summary, cleared)
        print(f"sdaenav: interrupted during start-up (no tick run); {out / 'episode.json'} says so", file=sys.stderr)
        return EXIT_INTERRUPTED
    _print_run_summary(scenario, seed, plan_name, result, out, args.record)
    if result.status == "interrupted":
        print(f"sdaenav: interrupted after {result.metrics.get('ticks', 0)} ticks; outputs in {out}/", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0 if result.status != "physics_diverged" else 1


def _run_each_estimator(args: argparse.Namespace) -> int:
    """One episode per name of ``--estimator a,b,...`` (same scenario, seed and planner), then how to compare them."""
    names = [n.strip() for n in args.estimator.split(",")]
    if any(not n for n in names) or len(set(names)) != len(names):
        raise CliError(f"--estimator: expected distinct names separated by commas, got {args.estimator!r}")
    scenario, seed = _run_scenario(args)
    base = Path(args.out) if args.out else Path("runs") / f"{scenario.name}_seed{seed}"
    outs = []
    for name in names:
        outs.append(base / name)
        code = cmd_run(argparse.Namespace(**{**vars(args), "estimator": name, "out": str(outs[-1])}))
        if code != 0:
            return code
    if args.record:
        print(f"compare: sdaenav view {' '.join(str(o) for o in outs)}")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    """``sdaenav scenarios``: name and description of every shipped scenario."""
    from sim.config import SCENARIO_DIR
    from sim.scenario import ScenarioError, load_scenario

    files = sorted(SCENARIO_DIR.glob("*.toml"))
    width = max((len(f.stem) for f in files), default=0)
    for f in files:
        try:
            desc = load_scenario(f).description or "(no description)"
        except ScenarioError as exc:
            desc = f"INVALID: {exc}"
        print(f"{f.stem:<{width}}  {desc}")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    """``sdaenav view``: summarise recordings and open them in one viewer where a display exists."""
    from sim.recording import format_recording_summary, open_viewer, recording_summary

    paths = [f / "recording.rrd" if f.is_dir() else f for f in args.files]
    for path in paths:
        if not path.is_file():
            raise CliError(f"{path}: no such recording")
        try:
            summary = recording_summary(path)
        except Exception as exc:  # a damaged or foreign file: say so in one line
            raise CliError(f"{path}: not a readable Rerun recording ({exc})") from None
        print(f"{path}: {len(summary.get('entities', {}))} entities")
        print(format_recording_summary(summary))
    print(open_viewer(paths))
    return 0


def _error_text(exc: BaseException) -> str:
    """The message of a user-facing error; an ``OSError`` as ``FILE: reason``."""
    if isinstance(exc, OSError):
        where = exc.filename if exc.filename is not None else ""
        return f"{where}: {exc.strerror or exc}" if where else str(exc.strerror or exc)
    return str(exc)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sdaenav`` console script."""
    os.environ.setdefault("MUJOCO_GL", "disable")
    code = _main(argv)
    if argv is None and threading.current_thread() is threading.main_thread():
        # every output is written and closed: a Ctrl-C while the interpreter shuts down (library threads and exit
        # hooks take up to a second) is ignored, so the status stays this one; Python resets handlers of its own
        # to the default (death by SIGINT) late in shutdown, but leaves an ignored signal ignored. Only the
        # console script's own process does this: an in-process caller keeps its handler.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return code


def _main(argv: Sequence[str] | None) -> int:
    """Parse and run one command; every user-facing failure is one line on stderr and an exit status."""
    try:
        args = _parser().parse_args(argv)
        return args.handler(args)
    except SystemExit as exc:  # a usage error (one line, see _Parser) or --help: its status, as a return value
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    except BrokenPipeError:  # output piped into a command that stopped reading (e.g. `| head`)
        sys.stderr.close()
        return 0
    except (CliError, ValueError, OSError) as exc:  # ScenarioError, CheckpointError, a reader's ValueError, ...
        if os.environ.get("SDAENAV_DEBUG"):
            raise
        print(f"sdaenav: error: {one_line(_error_text(exc))}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("sdaenav: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    # ``python -m sim.cli`` runs this file as ``__main__``; the commands import ``sim.cli`` (CliError and the
    # error path), a second copy of this module: run that one's main so that both are the same
    from sim.cli import main as _main

    sys.exit(_main())
