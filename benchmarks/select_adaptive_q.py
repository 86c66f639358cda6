"""Selection run of the adaptive process noise: a grid over the whiteness law's gain and floor, on selection cells.

Run: ``.venv/bin/python benchmarks/select_adaptive_q.py [--gains 1,2,3] [--floors 0.25,0.05] [--banks
1/256:4:10,1/64:4:10] [--huber off,3] [--colours 0,-0.4/0/0.5/0.8]
[--nominal-weights W[@LOW[~D]]] [--evidence-after N[c]] [--groups eth04,maneuver,lines,turns-t,tails,eth,bench]
[--seeds 100:8] [--eth-tracks 80] [--workers 2]`` (the default groups are
the 20 cells the defaults were chosen on, about 15 minutes on two cores with the default grid; ``tails`` and
``eth`` add the five cells they were checked on). This is how
``TrackerSettings.adaptive_q_whiteness_gain`` and ``adaptive_q_min_factor`` were chosen (README, "How the gain
and the floor were chosen"). It runs only on seeds and tracks the benchmark does not report: simulated seeds from
100 up (the report uses 0-19) and ETH/UCY tracks that are not among the benchmark's reported ones.

Each grid point is an ``sdae-aq`` row (SDAE R, ``adaptive_q="whiteness"``) with that gain and floor, and each
``--banks`` entry LOW:HIGH:MEMORY[:RATIO] an ``sdae-bank`` row (``adaptive_q="bank"``, ``q_bank_factors`` = (LOW,
HIGH), ``q_bank_memory_s`` = MEMORY, ``q_bank_ratio`` = RATIO, default 2; LOW and HIGH may be fractions such as
1/256; how the bank's default was chosen; Huber's update as in the default), and each ``--huber`` entry C the
default ``sdae-bank`` with the Huber threshold C (``off``: no robust update; how the default's robust update was
chosen, with ``--groups bench,eth04,eth --huber off,2.5,3,3.5``: every cell kind of the benchmark), and each
``--colours`` entry A/B/C the default ``sdae-bank`` whose members assume those lag-1 correlations of the noise
(``q_bank_noise_correlations``; how they were chosen), and each ``--nominal-weights`` entry W the default
``sdae-bank`` whose member at q0 keeps W times its prior share (``q_bank_nominal_weight``; W@LOW also with the
lowest member at LOW q0, W@LOW~D also with a prior over q of D decades, ``q_bank_prior_decades``), and each
``--evidence-after`` entry N the default ``sdae-bank`` whose tracks' first N updates are no evidence about q
(``q_bank_evidence_after``; Nc: they still weigh the noise colour, ``q_bank_early_evidence``), run beside
``fixed``, ``sdae``, ``sdae-aq``, ``sdae-bank`` (the default) and ``hindsight`` through the tracking harness's
``run_cell``. Prints, per cell, RMSE / hindsight RMSE of every row; then per row the geometric mean over the cells,
the cells more than 5 % above hindsight and more than 2 % above ``fixed`` (issue 7's bars), the worst cell against
``sdae-bank`` and the geometric mean of the 2 s FDE against ``sdae-bank``. Asserts nothing.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402

from estimation.kalman import TrackerSettings  # noqa: E402
from sim.checkout import benchmark_module  # noqa: E402

th = benchmark_module("tracking_harness")

#: the cell groups --groups picks from; the first four (20 cells) chose the defaults, the next two (5) checked them;
#: ``bench`` is every simulated cell of the tracking benchmark (56 with eth04 and eth) at the selection seeds
GROUPS = ("eth04", "maneuver", "lines", "turns-t", "tails", "eth", "bench")
REFERENCE_KEYS = ("fixed", "sdae", "sdae-aq", "sdae-bank", "hindsight")
COMPARED_WITH = "sdae-bank"  # the default, which the summary's worst-cell and FDE columns compare every row with


def bank_rows(specs: list[str]) -> list:
    """One ``sdae-bank`` row per LOW:HIGH:MEMORY[:RATIO] spec, keyed ``bank<LOW>-<HIGH>-<MEMORY>s[-x<RATIO>]``."""
    from fractions import Fraction

    rows = []
    for spec in specs:
        low, high, memory, *ratio = spec.split(":")
        if len(ratio) > 1:
            raise ValueError(f"--banks: {spec!r} is not LOW:HIGH:MEMORY[:RATIO]")
        factors = (float(Fraction(low)), float(Fraction(high)))
        key = f"bank{low}-{high}-{memory}s" + (f"-x{ratio[0]}" if ratio else "")
        overrides = (*th.BANK_OVERRIDES, ("q_bank_factors", factors), ("q_bank_memory_s", float(memory)),
                     ("q_bank_ratio", float(ratio[0]) if ratio else 2.0))  # fmt: skip
        rows.append(th.EstimatorRow(key, key, "sdae", tracker_overrides=overrides))
    return rows


def huber_rows(thresholds: list[str]) -> list:
    """One default ``sdae-bank`` row per Huber threshold c (``off``: no robust update), keyed ``huber<c>``."""
    rows = []
    for text in thresholds:
        if text == "off":
            overrides = (*th.BANK_OVERRIDES, ("robust_update", "off"))
        else:
            overrides = (*th.BANK_OVERRIDES, ("robust_huber_threshold", float(text)))
        rows.append(th.EstimatorRow(f"huber{text}", f"huber{text}", "sdae", tracker_overrides=overrides))
    return rows


def colour_rows(grids: list[str]) -> list:
    """One default ``sdae-bank`` row per set of assumed noise correlations (``q_bank_noise_correlations``), each
    written A/B/C[@P] (e.g. ``-0.4/0/0.5/0.8@0.75``; ``0``: white noise only; P the ``q_bank_white_prior``), keyed
    ``col<A/B/C[@P]>``."""
    rows = []
    for text in grids:
        grid, _, prior = text.partition("@")
        values = tuple(float(v) for v in grid.split("/"))
        overrides = (*th.BANK_OVERRIDES, ("q_bank_noise_correlations", values))
        if prior:
            overrides += (("q_bank_white_prior", float(prior)),)
        rows.append(th.EstimatorRow(f"col{text}", f"col{text}", "sdae", tracker_overrides=overrides))
    return rows


def nominal_rows(specs: list[str]) -> list:
    """One default ``sdae-bank`` row per W[@LOW[~D]]: the member at q0 has W times its prior share
    (``q_bank_nominal_weight``), the bank's lowest member is LOW q0 (a fraction such as 1/65536; the default's when
    left out) and its prior over q has D decades (``q_bank_prior_decades``; the default's when left out), keyed
    ``nom<spec>``."""
    from fractions import Fraction

    rows = []
    for spec in specs:
        weight, _, low = spec.partition("@")
        low, _, decades = low.partition("~")
        overrides = (*th.BANK_OVERRIDES, ("q_bank_nominal_weight", float(weight)))
        if decades:
            overrides += (("q_bank_prior_decades", float(decades)),)
        if low:
            overrides += (("q_bank_factors", (float(Fraction(low)), TrackerSettings().q_bank_factors[1])),)
        rows.append(th.EstimatorRow(f"nom{spec}", f"nom{spec}", "sdae", tracker_overrides=overrides))
    return rows


def evidence_rows(specs: list[str]) -> list:
    """One default ``sdae-bank`` row per N[c]: a track's first N updates are no evidence about q
    (``q_bank_evidence_after``; with ``c`` they still weigh the noise colour, ``q_bank_early_evidence="colour"``),
    keyed ``ev<N>[c]``."""
    rows = []
    for spec in specs:
        colour = spec.endswith("c")
        overrides = (*th.BANK_OVERRIDES, ("q_bank_evidence_after", int(spec.removesuffix("c"))),
                     ("q_bank_early_evidence", "colour" if colour else "none"))  # fmt: skip
        rows.append(th.EstimatorRow(f"ev{spec}", f"ev{spec}", "sdae", tracker_overrides=overrides))
    return rows


def grid_rows(gains: list[float], floors: list[float]) -> list:
    """One ``sdae-aq`` row per (gain, floor), keyed ``k<gain>-m<floor>``."""
    rows = []
    for gain, floor in itertools.product(gains, floors):
        key = f"k{gain:g}-m{floor:g}"
        overrides = (("adaptive_q", "whiteness"), ("adaptive_q_whiteness_gain", float(gain)),
                     ("adaptive_q_min_factor", float(floor)))  # fmt: skip
        rows.append(th.EstimatorRow(key, key, "sdae", tracker_overrides=overrides))
    return rows


def selection_eth_tracks(settings, experiment: str, n_tracks: int, seed: int = 5) -> tuple[object, tuple[int, ...]]:
    """Settings that read every eligible track of ``experiment``, and ``n_tracks`` of them not among the reported."""
    reported = {(name, float(t[0]), len(t)) for name, t, _ in th.eth_ucy_tracks(settings, experiment)}
    every = replace(settings, eth_tracks=10**6)
    pool = th.eth_ucy_tracks(every, experiment)
    free = [i for i, (name, t, _) in enumerate(pool) if (name, float(t[0]), len(t)) not in reported]
    pick = np.random.default_rng(seed).choice(free, size=min(n_tracks, len(free)), replace=False)
    return every, tuple(sorted(int(i) for i in pick))


def _eth_cells(settings, groups: list[str], eth_tracks: int) -> list[tuple]:
    """(settings, cell) pairs of the ETH/UCY groups (``eth04``, ``eth``) on selection tracks."""
    cells = []
    if "eth04" in groups:
        s, tracks = selection_eth_tracks(settings, "eth-ucy-0.4", eth_tracks)
        cells.append((s, th.Cell("eth-ucy-0.4", "pedestrian", "white", 0.1, 0.1, tracks)))
    if "eth" in groups:
        s, tracks = selection_eth_tracks(settings, "eth-ucy", eth_tracks)
        cells += [(s, th.Cell("eth-ucy", "pedestrian", kind, 0.1, 0.1, tracks)) for kind in ("white", "pink")]
    return cells


def selection_cells(settings, groups: list[str], seeds: tuple[int, ...], eth_tracks: int) -> list[tuple]:
    """(settings, cell) pairs of the chosen groups."""
    cells = _eth_cells(settings, groups, eth_tracks)
    if "maneuver" in groups:
        for motion in th.MANEUVER_MOTIONS:
            for factor in settings.maneuver_sigma_factors:
                nominal = settings.maneuver_nominal_m
                cell = th.Cell("maneuver", motion, "white", round(factor * nominal, 12), nominal, seeds)
                cells.append((settings, cell))
    if "lines" in groups:
        for sigma in (0.05, 0.2):
            for kind in ("white", "pink"):
                cells.append((settings, th.Cell("matched", "linear", kind, sigma, sigma, seeds)))
        for sigma in (0.05, 0.2):
            cells.append((settings, th.Cell("consistency", "cv-white-accel", "white", sigma, sigma, seeds)))
        cells.append((settings, th.Cell("drift", "linear", "white", 0.03, 0.1, seeds)))
        cells.append((settings, th.Cell("wrong-nominal", "linear", "white", 0.05, 0.15, seeds)))
        cells.append((settings, th.Cell("wrong-nominal", "linear", "white", 0.2, 0.2 / 3.0, seeds)))
    for motion, kind in (("turns", "student-t"), ("linear", "student-t"), ("linear", "clutter"), ("turns", "clutter")):
        if ("turns-t" if (motion, kind) == ("turns", "student-t") else "tails") in groups:
            cells.append((settings, th.Cell("heavy-tails", motion, kind, 0.1, 0.1, seeds)))
    if "bench" in groups:
        cells += [(settings, replace(c, seeds=seeds, trace=())) for c in th.make_cells(settings, 0, 0)]
    return _unique(cells)


def _unique(cells: list[tuple]) -> list[tuple]:
    """``cells`` without repeats (a cell two groups share runs once), in order."""
    out, seen = [], set()
    for s, cell in cells:
        if th.ResultTable.key(cell) not in seen:
            seen.add(th.ResultTable.key(cell))
            out.append((s, cell))
    return out


def _run(job) -> tuple[str, dict]:
    """Mean RMSE and 2 s FDE per row of one cell."""
    settings, cell, rows = job
    result = th.run_cell(cell, settings, rows)
    sums: dict = {}
    for key, _seed, metric, value in result.records:
        if metric in ("rmse", "fde_2s"):
            sums.setdefault((key, metric), []).append(value)
    label = f"{cell.experiment} {cell.motion} {cell.noise} σ={cell.sigma_m:.3g} nom={cell.nominal_m:.3g}"
    return label, {k: sum(v) / len(v) for k, v in sums.items()}


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", default="1,1.5,2,2.5,3", help="whiteness gains kappa (comma-separated)")
    ap.add_argument("--floors", default="0.25,0.1,0.05", help="floors of q as multiples of q0 (comma-separated)")
    ap.add_argument("--banks", default="", help="bank rows LOW:HIGH:MEMORY[:RATIO] (comma-separated; e.g. "
                    "1/256:4:10, 1/4096:4:10:4)")  # fmt: skip
    ap.add_argument("--huber", default="", help="default-bank rows with these Huber thresholds c (comma-separated; "
                    "'off': no robust update; e.g. off,2.5,3)")  # fmt: skip
    ap.add_argument(
        "--colours",
        default="",
        help="default-bank rows assuming these lag-1 noise correlations, each "
        "A/B/C[@P] (comma-separated; e.g. 0,-0.4/0/0.5/0.8@0.75; P: the prior of white noise)",
    )
    ap.add_argument("--nominal-weights", default="", help="default-bank rows W[@LOW[~D]] whose member at q0 has W "
                    "times its prior share, whose lowest member is LOW q0 and whose prior over q has D decades "
                    "(comma-separated; e.g. 2,4@1/65536,2@1/1048576~2.5)")  # fmt: skip
    ap.add_argument("--evidence-after", default="", help="default-bank rows whose tracks' first N updates are no "
                    "evidence about q (comma-separated N[c]; c: they still weigh the colour; e.g. 5,10c)")  # fmt: skip
    ap.add_argument("--groups", default=",".join(GROUPS[:4]), help=f"cell groups, of {', '.join(GROUPS)}")
    ap.add_argument("--seeds", default="100:8", help="simulated seeds START:COUNT (the report uses 0-19)")
    ap.add_argument("--eth-tracks", type=int, default=80, help="selection ETH/UCY tracks per experiment")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    args = ap.parse_args(argv)
    groups = [g.strip() for g in args.groups.split(",") if g.strip()]
    unknown = sorted(set(groups) - set(GROUPS))
    start, _, count = args.seeds.partition(":")
    try:
        gains, floors = _floats(args.gains), _floats(args.floors)
        seeds = tuple(range(int(start), int(start) + int(count)))
        banks = bank_rows([b.strip() for b in args.banks.split(",") if b.strip()])
        banks += huber_rows([h.strip() for h in args.huber.split(",") if h.strip()])
        banks += colour_rows([c.strip() for c in args.colours.split(",") if c.strip()])
        banks += nominal_rows([w.strip() for w in args.nominal_weights.split(",") if w.strip()])
        banks += evidence_rows([n.strip() for n in args.evidence_after.split(",") if n.strip()])
        for row in banks:  # a bad bound or memory is refused here, not in a worker
            TrackerSettings(**dict(row.tracker_overrides))
    except (ValueError, ZeroDivisionError, TypeError):
        unknown = unknown or ["a number"]
    if unknown or not groups:
        print(f"select_adaptive_q: unknown or missing group or number: {', '.join(unknown) or '(none)'}; groups are "
              f"{', '.join(GROUPS)}, --seeds START:COUNT, --banks LOW:HIGH:MEMORY[:RATIO],..., --huber C,..., "
              f"--colours A/B,..., --nominal-weights W[@LOW[~D]],..., --evidence-after N[c],...",
              file=sys.stderr)  # fmt: skip
        return 2
    if min(seeds, default=0) < 20:
        print("select_adaptive_q: seeds below 20 are the benchmark's report seeds; use 20 and up (the defaults were "
              "chosen on 100-107)", file=sys.stderr)  # fmt: skip
        return 2
    rows = [th.ROW_BY_KEY[k] for k in REFERENCE_KEYS] + grid_rows(gains, floors) + banks
    settings = th.BenchmarkSettings(workers=1)
    jobs = [(s, cell, rows) for s, cell in selection_cells(settings, groups, seeds, args.eth_tracks)]
    print(f"{len(jobs)} cells x {len(rows)} rows, {args.workers} workers", flush=True)
    results = {}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for label, means in pool.map(_run, jobs):
            results[label] = means
            ratios = "  ".join(f"{r.key} {means[(r.key, 'rmse')] / means[('hindsight', 'rmse')]:.3f}" for r in rows)
            print(f"{label}: {ratios}", flush=True)
    print(f"\nrow: geometric mean RMSE / hindsight | cells > 5 % above hindsight | cells > 2 % above fixed | worst "
          f"cell vs {COMPARED_WITH} | geometric mean 2 s FDE vs {COMPARED_WITH}")  # fmt: skip
    for r in rows:
        ratio = [m[(r.key, "rmse")] / m[("hindsight", "rmse")] for m in results.values()]
        rel = [m[(r.key, "rmse")] / m[(COMPARED_WITH, "rmse")] for m in results.values()]
        over_fixed = sum(m[(r.key, "rmse")] > 1.02 * m[("fixed", "rmse")] for m in results.values())
        fde = [m[(r.key, "fde_2s")] / m[(COMPARED_WITH, "fde_2s")] for m in results.values() if (r.key, "fde_2s") in m]
        geo = math.exp(sum(map(math.log, ratio)) / len(ratio))
        geo_fde = math.exp(sum(map(math.log, fde)) / len(fde)) if fde else math.nan
        over = sum(x > 1.05 for x in ratio)
        print(f"{r.key:12s} {geo:6.3f} | {over:3d} | {over_fixed:3d} | {max(rel) - 1:+6.1%} | {geo_fde - 1:+6.1%}")
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except KeyboardInterrupt:
        print("interrupted: the cells above are the finished ones; no summary", file=sys.stderr)
        raise SystemExit(130) from None
