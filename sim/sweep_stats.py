"""Reading sweep folders: ``sweep report`` (means with 95 % intervals per cell, plots) and ``sweep compare``.

A cell is a grid point without its seed (the rows sharing a ``cell_id``). ``report`` gives every metric of every
cell as mean and two-sided 95 % interval: Student-t for numbers, Wilson for rates (``success``, ``collided``, ...).

``compare BASE NEW`` pairs the rows of the two folders by (cell, seed), over the seeds both ran without a fault,
and for every cell and metric tests the mean paired difference d = new - base: a paired t-test for numbers, the
exact McNemar test for yes/no metrics. A metric has *changed* when |mean d| exceeds its tolerance (``[compare]`` of
the spec: an absolute ``tolerance`` per metric, else ``rel_tolerance`` times |baseline mean|) **and** the test
rejects "no change" at ``alpha`` (a deterministic change, every d equal and non-zero, has p = 0). A change in the
worse direction of a metric with a known direction (:data:`DIRECTIONS`) is a regression, as are a unit that ran in
BASE and failed in NEW and a cell or seed of BASE missing from NEW; ``compare`` exits 1 on any. Timing columns
(wall-clock) are never compared. ``--exact`` instead demands every unit of BASE in NEW with identical status and
values (no tolerance): the check that two backends gave the same results.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.sweep import META_COLUMNS, CompareSettings, SweepError
from sim.sweep_units import is_timing_column

CONFIDENCE = 0.95  # of every interval
#: +1: larger is better, -1: smaller is better (a metric not listed has no direction: a change is reported only)
DIRECTIONS = {
    "success": 1, "reached_goal": 1, "min_clearance_m": 1, "collided": -1, "timed_out": -1, "collisions": -1,
    "time_in_contact_s": -1, "time_to_goal_s": -1, "path_length_m": -1, "final_goal_dist_m": -1,
    "tracking_rmse_m": -1, "fallbacks": -1, "waiting_ticks": -1, "planner_stat_solver_failures": -1,
    "planner_stat_fallbacks": -1, "planner_stat_brakes": -1, "ise": -1, "iae": -1, "mae": -1, "rmse": -1,
}  # fmt: skip
#: metrics in the report's table and figure, by unit kind (every metric goes to cells.csv)
REPORT_METRICS = {
    "episode": ("success", "collided", "timed_out", "time_to_goal_s", "path_length_m", "min_clearance_m",
                "tracking_rmse_m"),
    "tracking": ("ise", "iae", "mae", "rmse", "anees"),
}  # fmt: skip


# --------------------------------------------------------------------------------------------------------------
# Reading a folder
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepResults:
    """A sweep folder's table.

    Attributes:
        folder: the folder.
        rows: one dict per unit, in spec order.
        meta: ``sweep.json`` (name, kind, setting keys, compare settings).
    """

    folder: Path
    rows: list[dict[str, Any]]
    meta: dict[str, Any]

    @property
    def setting_keys(self) -> list[str]:
        """The setting columns."""
        return list(self.meta.get("setting_keys", []))

    @property
    def cell_keys(self) -> list[str]:
        """The setting columns that tell cells apart: those that vary over the sweep, the seed aside."""
        keys = [k for k in self.setting_keys if k != "seed"]
        varying = [k for k in keys if len({json.dumps(r.get(k), default=str) for r in self.rows}) > 1]
        return varying or keys

    def compare_settings(self) -> CompareSettings:
        """The spec's ``[compare]`` settings."""
        c = self.meta.get("compare", {})
        return CompareSettings(c.get("alpha", 0.05), c.get("rel_tolerance", 0.05), dict(c.get("tolerance", {})))


def load_results(folder: str | Path) -> SweepResults:
    """Read ``results.parquet`` and ``sweep.json`` of a sweep folder."""
    import pyarrow.parquet as pq

    folder = Path(folder)
    table, meta = folder / "results.parquet", folder / "sweep.json"
    if not table.is_file() or not meta.is_file():
        raise SweepError(f"{folder}: not a sweep folder (no results.parquet and sweep.json)")
    return SweepResults(folder, pq.read_table(table).to_pylist(), json.loads(meta.read_text()))


def metric_columns(results: SweepResults) -> list[str]:
    """The numeric (and yes/no) result columns that are neither settings, ids nor wall-clock timing."""
    skip = {*META_COLUMNS, *results.setting_keys, "seed"}
    out: dict[str, None] = {}
    for row in results.rows:
        for key, value in row.items():
            if key in skip or is_timing_column(key) or key in out:
                continue
            if isinstance(value, bool | int | float):
                out[key] = None
    return list(out)


def _number(value: Any) -> float | None:
    if value is None or isinstance(value, str):
        return None
    v = float(value)
    return None if math.isnan(v) else v


def cell_label(row: dict[str, Any], setting_keys: Sequence[str]) -> str:
    """``scenario=paper_scenario1 planner=mpc``: the cell's settings without the seed."""
    return " ".join(f"{k}={row.get(k)}" for k in setting_keys if k != "seed")


# --------------------------------------------------------------------------------------------------------------
# Intervals and tests
# --------------------------------------------------------------------------------------------------------------


def mean_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> tuple[float, float, int]:
    """Mean, half-width of the two-sided Student-t interval (nan below 2 values) and count."""
    from scipy import stats

    n = len(values)
    if n == 0:
        return math.nan, math.nan, 0
    mean = math.fsum(values) / n
    if n < 2:
        return mean, math.nan, n
    sd = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, float(stats.t.ppf(0.5 + confidence / 2, n - 1)) * sd / math.sqrt(n), n


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a proportion (``(nan, nan)`` for n = 0)."""
    from scipy import stats

    if n == 0:
        return math.nan, math.nan
    ci = stats.binomtest(successes, n).proportion_ci(confidence, method="wilson")
    return float(ci.low), float(ci.high)


def paired_test(base: Sequence[float], new: Sequence[float], yes_no: bool) -> tuple[float, float, float]:
    """Mean of d = new - base, the half-width of its 95 % interval, and the two-sided p-value of "no change".

    Yes/no values: the exact McNemar test on the discordant pairs; numbers: the paired t-test. Every d equal: p = 0
    when that d is non-zero (a deterministic change), 1 when it is zero.
    """
    from scipy import stats

    d = [b - a for a, b in zip(base, new, strict=True)]
    mean, half, n = mean_interval(d)
    if n == 0:
        return math.nan, math.nan, math.nan
    if yes_no:
        worse, better = sum(x < 0 for x in d), sum(x > 0 for x in d)
        p = 1.0 if worse + better == 0 else float(stats.binomtest(better, worse + better, 0.5).pvalue)
        return mean, half, p
    if max(d) == min(d):
        return mean, 0.0 if n > 1 else math.nan, 0.0 if mean != 0.0 else 1.0
    return mean, half, float(stats.ttest_1samp(d, 0.0).pvalue)


# --------------------------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------------------------


@dataclass
class CellStats:
    """One cell of a report.

    Attributes:
        label: the cell's settings (without the seed).
        settings: those settings.
        ok: units that ran.
        failed: units that failed.
        metrics: {metric: (mean, low, high, n)}: a rate with its Wilson interval, or a mean with its t interval.
    """

    label: str
    settings: dict[str, Any]
    ok: int
    failed: int
    metrics: dict[str, tuple[float, float, float, int]]


def _metric_stats(rows: Sequence[dict[str, Any]], metric: str) -> tuple[float, float, float, int]:
    raw = [r.get(metric) for r in rows if r.get(metric) is not None]
    if raw and all(isinstance(v, bool) for v in raw):
        k, n = sum(raw), len(raw)
        lo, hi = wilson_interval(k, n)
        return k / n, lo, hi, n
    values = [v for v in map(_number, raw) if v is not None]
    mean, half, n = mean_interval(values)
    return mean, mean - half, mean + half, n


def summarise_cells(results: SweepResults) -> list[CellStats]:
    """Every cell's counts and metric intervals, in spec order."""
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in results.rows:
        groups[row["cell_id"]].append(row)
    keys = results.cell_keys
    metrics = metric_columns(results)
    out = []
    for rows in groups.values():
        ran = [r for r in rows if r["status"] == "ok"]
        out.append(CellStats(cell_label(rows[0], keys), {k: rows[0].get(k) for k in keys}, len(ran),
                             len(rows) - len(ran), {m: _metric_stats(ran, m) for m in metrics}))  # fmt: skip
    return out


def _fmt(x: float) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{x:.4g}"


def _interval_text(stats: tuple[float, float, float, int]) -> str:
    mean, lo, hi, n = stats
    if n == 0:
        return "n/a"
    return _fmt(mean) if math.isnan(lo) else f"{_fmt(mean)} [{_fmt(lo)}, {_fmt(hi)}]"


def report_markdown(results: SweepResults, cells: Sequence[CellStats], metrics: Sequence[str]) -> str:
    """The report: one row per cell, the chosen metrics as mean [95 % interval]."""
    keys = results.cell_keys
    fixed = [k for k in results.setting_keys if k not in keys and k != "seed"]
    header = [*keys, "ok", "failed", *metrics]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for c in cells:
        values = [str(c.settings.get(k)) for k in keys] + [str(c.ok), str(c.failed)]
        values += [_interval_text(c.metrics[m]) if m in c.metrics else "n/a" for m in metrics]
        lines.append("| " + " | ".join(values) + " |")
    n_rows = len(results.rows)
    failed = sum(r["status"] != "ok" for r in results.rows)
    same = ", ".join(f"{k} = {results.rows[0].get(k)}" for k in fixed) if results.rows else ""
    intro = (f"# Sweep `{results.meta.get('name')}` ({results.meta.get('kind')})\n\n{n_rows} units ({failed} failed) "
             f"in {len(cells)} cells" + (f"; every unit with {same}" if same else "") + ". Mean [95 % interval]: "
             "Student-t for numbers, Wilson for rates; every metric of every cell is in `cells.csv`.\n")  # fmt: skip
    return intro + "\n" + "\n".join(lines) + "\n"


def write_cells_csv(path: Path, cells: Sequence[CellStats]) -> Path:
    """A tidy table: one row per cell and metric (settings, n, mean, low, high)."""
    keys = list(cells[0].settings) if cells else []
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([*keys, "ok", "failed", "metric", "n", "mean", "low", "high"])
        for c in cells:
            for metric, (mean, lo, hi, n) in c.metrics.items():
                w.writerow([*(c.settings[k] for k in keys), c.ok, c.failed, metric, n, mean, lo, hi])
    return path


def plot_report(cells: Sequence[CellStats], metrics: Sequence[str], path: Path) -> Path:
    """One panel per metric: every cell's mean with its 95 % interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(metrics), 1, figsize=(8, 1.2 + 0.35 * len(cells) * len(metrics)), squeeze=False)
    for ax, metric in zip(axes[:, 0], metrics, strict=True):
        for y, c in enumerate(cells):
            mean, lo, hi, n = c.metrics.get(metric, (math.nan, math.nan, math.nan, 0))
            if n and not math.isnan(mean):
                err = None if math.isnan(lo) else [[mean - lo], [hi - mean]]
                ax.errorbar([mean], [y], xerr=err, fmt="o", color="tab:blue", capsize=3)
        ax.set_yticks(range(len(cells)), [c.label for c in cells], fontsize=7)
        ax.set_xlabel(metric)
        ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def cmd_report(argv: Sequence[str]) -> int:
    """``sdaenav sweep report DIR``: report.md, cells.csv and report.png in DIR; the table on stdout."""
    ap = argparse.ArgumentParser(prog="sdaenav sweep report", description="Tables and plots of a sweep folder.")
    ap.add_argument("folder", type=Path, help="a sweep folder (with results.parquet)")
    ap.add_argument("--metrics", default=None, metavar="A,B", help="metrics of the table and figure")
    args = ap.parse_args(argv)
    results = load_results(args.folder)
    cells = summarise_cells(results)
    available = metric_columns(results)
    if args.metrics:
        metrics = [m.strip() for m in args.metrics.split(",") if m.strip()]
        unknown = [m for m in metrics if m not in available]
        if unknown:
            raise SweepError(f"--metrics: unknown {unknown[0]!r}; expected some of: {', '.join(available)}")
    else:
        metrics = [m for m in REPORT_METRICS.get(results.meta.get("kind"), ()) if m in available] or available[:6]
    text = report_markdown(results, cells, metrics)
    (args.folder / "report.md").write_text(text)
    write_cells_csv(args.folder / "cells.csv", cells)
    if cells and metrics:
        plot_report(cells, metrics, args.folder / "report.png")
    print(text)
    print(f"outputs: {args.folder}/ (report.md, cells.csv, report.png)")
    return 0


# --------------------------------------------------------------------------------------------------------------
# Compare
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MetricChange:
    """One metric of one cell, BASE against NEW over their shared seeds.

    Attributes:
        cell: the cell's label.
        metric: the metric.
        n: shared seeds with a value on both sides.
        base_mean: baseline mean over them.
        new_mean: new mean over them.
        diff: mean paired difference (new - base).
        half: half-width of its 95 % interval.
        p: two-sided p-value of "no change".
        tolerance: the change allowed [metric's unit].
        verdict: ``same``, ``better``, ``worse`` or ``changed`` (no known direction).
    """

    cell: str
    metric: str
    n: int
    base_mean: float
    new_mean: float
    diff: float
    half: float
    p: float
    tolerance: float
    verdict: str


@dataclass
class Comparison:
    """What ``compare`` found.

    Attributes:
        changes: every tested metric of every shared cell.
        problems: regressions that are not metrics: units that failed in NEW only, cells or seeds missing in NEW.
        notes: other differences (units that failed in BASE only, cells only in NEW).
    """

    changes: list[MetricChange]
    problems: list[str]
    notes: list[str]

    @property
    def regressions(self) -> list[MetricChange]:
        """The metrics that got worse beyond their tolerance."""
        return [c for c in self.changes if c.verdict == "worse"]

    @property
    def regressed(self) -> bool:
        """Whether anything regressed."""
        return bool(self.regressions or self.problems)


def _by_cell_seed(results: SweepResults) -> dict[str, dict[Any, dict[str, Any]]]:
    out: dict[str, dict[Any, dict[str, Any]]] = defaultdict(dict)
    for row in results.rows:
        out[row["cell_id"]][row.get("seed")] = row
    return out


def metric_change(cell: str, metric: str, pairs: list[tuple[Any, Any]], settings: CompareSettings) -> MetricChange:
    """Test one metric over its (base, new) pairs and judge it against its tolerance."""
    yes_no = all(isinstance(a, bool) and isinstance(b, bool) for a, b in pairs)
    base = [float(a) for a, _ in pairs]
    new = [float(b) for _, b in pairs]
    diff, half, p = paired_test(base, new, yes_no)
    base_mean = math.fsum(base) / len(base)
    tol = settings.tolerance.get(metric, settings.rel_tolerance * abs(base_mean))
    changed = abs(diff) > max(tol, 1e-12) and p < settings.alpha
    direction = DIRECTIONS.get(metric, 0)
    if not changed:
        verdict = "same"
    elif direction == 0:
        verdict = "changed"
    else:
        verdict = "better" if diff * direction > 0 else "worse"
    return MetricChange(cell, metric, len(pairs), base_mean, math.fsum(new) / len(new), diff, half, p, tol, verdict)


def _compare_cell(label: str, base: dict, new: dict, metrics: Sequence[str], settings: CompareSettings, out) -> None:
    """Add the metric changes and the unit-level problems of one cell to ``out``."""
    shared = []
    for seed, b in base.items():
        n = new.get(seed)
        if n is None:
            out.problems.append(f"{label} seed {seed}: missing in NEW")
        elif b["status"] == "ok" and n["status"] != "ok":
            out.problems.append(f"{label} seed {seed}: failed in NEW ({n.get('error', '')[:120]})")
        elif b["status"] != "ok" and n["status"] == "ok":
            out.notes.append(f"{label} seed {seed}: failed in BASE, ran in NEW")
        elif b["status"] == "ok":
            shared.append((b, n))
    for metric in metrics:
        pairs = [(b[metric], n[metric]) for b, n in shared
                 if _number(b.get(metric)) is not None and _number(n.get(metric)) is not None]  # fmt: skip
        if pairs:
            out.changes.append(metric_change(label, metric, pairs, settings))


def compare_results(base: SweepResults, new: SweepResults, settings: CompareSettings | None = None) -> Comparison:
    """Compare NEW with BASE cell by cell over shared seeds (see the module docstring)."""
    settings = settings or base.compare_settings()
    out = Comparison([], [], [])
    base_cells, new_cells = _by_cell_seed(base), _by_cell_seed(new)
    keys = base.cell_keys
    metrics = [m for m in metric_columns(base) if m in set(metric_columns(new))]
    for cell_id, rows in base_cells.items():
        label = cell_label(next(iter(rows.values())), keys)
        if cell_id not in new_cells:
            out.problems.append(f"{label}: cell missing in NEW")
            continue
        _compare_cell(label, rows, new_cells[cell_id], metrics, settings, out)
    for cell_id, rows in new_cells.items():
        if cell_id not in base_cells:
            out.notes.append(f"{cell_label(next(iter(rows.values())), keys)}: only in NEW")
    return out


def comparison_table(comparison: Comparison, show_all: bool = False) -> str:
    """Markdown table of the changed metrics (every tested one with ``show_all``)."""
    rows = [c for c in comparison.changes if show_all or c.verdict != "same"]
    if not rows:
        return "(no metric changed beyond its tolerance)"
    header = "| cell | metric | n | base | new | new - base [95% CI] | p | tolerance | verdict |\n|" + "---|" * 9
    lines = [header]
    for c in rows:
        ci = (
            _fmt(c.diff) if math.isnan(c.half) else f"{_fmt(c.diff)} [{_fmt(c.diff - c.half)}, {_fmt(c.diff + c.half)}]"
        )
        verdict = f"**{c.verdict}**" if c.verdict == "worse" else c.verdict
        lines.append(f"| {c.cell} | {c.metric} | {c.n} | {_fmt(c.base_mean)} | {_fmt(c.new_mean)} | {ci} | "
                     f"{_fmt(c.p)} | {_fmt(c.tolerance)} | {verdict} |")  # fmt: skip
    return "\n".join(lines)


def _same_value(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def exact_differences(base: SweepResults, new: SweepResults) -> list[str]:
    """Every difference between the two folders' units, wall-clock columns aside (empty: identical results)."""
    new_rows = {r["unit_id"]: r for r in new.rows}
    out = []
    for row in base.rows:
        other = new_rows.get(row["unit_id"])
        if other is None:
            out.append(f"unit {row['unit_id']}: missing in NEW")
            continue
        keys = [k for k in dict.fromkeys([*row, *other]) if not is_timing_column(k)]
        out += [f"unit {row['unit_id']} {k}: {row.get(k)!r} != {other.get(k)!r}"
                for k in keys if not _same_value(row.get(k), other.get(k))]  # fmt: skip
    base_ids = {r["unit_id"] for r in base.rows}
    out += [f"unit {uid}: only in NEW" for uid in new_rows if uid not in base_ids]
    return out


def cmd_compare(argv: Sequence[str]) -> int:
    """``sdaenav sweep compare BASE NEW``: the table of what changed; exit 1 on a regression (or any difference)."""
    ap = argparse.ArgumentParser(
        prog="sdaenav sweep compare",
        description="Which metrics changed beyond noise, per cell (exit 1 on a regression).",
    )
    ap.add_argument("base", type=Path, help="baseline sweep folder")
    ap.add_argument("new", type=Path, help="new sweep folder")
    ap.add_argument("--exact", action="store_true", help="demand identical results (two backends, same code)")
    ap.add_argument("--all", action="store_true", help="list every tested metric, not only the changed ones")
    ap.add_argument("--alpha", type=float, default=None, help="significance level (default: the spec's)")
    ap.add_argument("--rel-tolerance", type=float, default=None, help="relative tolerance (default: the spec's)")
    args = ap.parse_args(argv)
    base, new = load_results(args.base), load_results(args.new)
    if args.exact:
        diffs = exact_differences(base, new)
        for line in diffs[:50]:
            print(line)
        print(f"{len(base.rows)} units: " + ("identical" if not diffs else f"{len(diffs)} differences"))
        return 1 if diffs else 0
    settings = base.compare_settings()
    if args.alpha is not None or args.rel_tolerance is not None:
        settings = CompareSettings(args.alpha if args.alpha is not None else settings.alpha,
                                   args.rel_tolerance if args.rel_tolerance is not None else settings.rel_tolerance,
                                   settings.tolerance)  # fmt: skip
    result = compare_results(base, new, settings)
    print(comparison_table(result, args.all))
    for line in result.problems:
        print(f"REGRESSION  {line}")
    for line in result.notes:
        print(f"note  {line}")
    n_worse = len(result.regressions)
    print(f"{len(result.changes)} metric tests (alpha {settings.alpha:g}, tolerance {settings.rel_tolerance:g} of the "
          f"baseline mean unless set per metric): {n_worse} worse, "
          f"{sum(c.verdict == 'better' for c in result.changes)} better, "
          f"{sum(c.verdict == 'changed' for c in result.changes)} changed; {len(result.problems)} unit problems"
          + (" -> REGRESSION" if result.regressed else ""))  # fmt: skip
    return 1 if result.regressed else 0
