"""Sweeps: a grid of episodes (or tracking runs) from one TOML spec, run in parallel, resumable, as one tidy table.

``sdaenav sweep SPEC.toml [--backend local|ray] [--workers N] [--address A] [--out DIR] [--resume]`` expands the
spec into units of work (:mod:`sim.sweep_units`), each identified by a content hash of its settings and the
project version, and runs the ones not yet done on a process pool (``local``, the default) or a Ray cluster.

A spec (examples in ``sweeps/``)::

    [sweep]
    name = "smoke"
    kind = "episode"          # or "tracking"
    time_budget_s = 120.0     # wall-clock budget of one unit: past it the unit is a failed row
    retries = 1               # re-runs of a unit whose worker process died
    chunk = 1                 # units per round trip to a worker (default 1 for episodes, 11 for tracking runs)

    [fixed]                   # settings of every unit
    duration_s = 6.0

    [grid]                    # the cartesian product of these lists (seed may be {start = 0, count = 100})
    scenario = ["paper_scenario1", "paper_scenario3"]
    planner = ["go-to-goal", "mpc"]
    seed = [0, 1]

    [[cells]]                 # optional: explicit points, each crossed with the grid
    estimator = "sdae"
    grid = { planner = ["mpc", "prm"] }   # and a cell's own axes (replacing a global axis of that name)

    [compare]                 # how `sweep compare` tells noise from change
    alpha = 0.05              # significance of the paired test
    rel_tolerance = 0.05      # a change smaller than this fraction of the baseline mean is no change
    tolerance = { success = 0.05 }   # absolute tolerances per metric (override rel_tolerance)

Storage (``--out DIR``, default ``out/sweeps/<name>``): every finished unit is appended at once, as one line, to a
journal (``journal/*.jsonl``; one ``write`` call per row, so a kill leaves at most a torn last line, which is
skipped); journals are compacted into immutable Parquet parts (``parts/*.parquet``, written to a temporary file and
renamed). ``results.parquet`` and ``results.csv`` (one row per unit of the spec, in spec order: every setting, the
status and error text, every metric) are rebuilt from those at the end of every run, Ctrl-C included. Nothing
finished is lost to Ctrl-C or a killed process; ``--resume`` runs only the missing and failed units.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import csv
import functools
import hashlib
import importlib.metadata
import itertools
import json
import multiprocessing
import os
import sys
import time
import tomllib
import uuid
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.sweep_units import (
    UNIT_KINDS,
    UnitError,
    error_text,
    is_timing_column,
    needs_network,
    run_unit,
    run_units,
    scenario_file,
    warm_worker,
)

DEFAULT_OUT_DIR = Path("out/sweeps")
COMPACT_EVERY_ROWS = 256  # journal rows per Parquet part
POLL_S = 0.5  # how often the driver looks at running units (worker deaths, Ray deadlines) [s]
RAY_GRACE_S = 30.0  # the Ray driver cancels a task this long after its budget (the task's own alarm came first) [s]
RAY_TASKS_PER_CPU = 2  # tasks handed out per cluster CPU at a time (one running, one waiting)
POOL_TASKS_PER_WORKER = 3  # chunks submitted to the local pool per worker at a time
POOL_IDLE_ROUNDS = 3  # pools in a row that broke before finishing any unit: the sweep stops
POOL_CLOSE_TIMEOUT_S = 30.0  # after a round, workers that have not exited by then are killed [s]
DEFAULT_CHUNK = {"episode": 1, "tracking": 11}  # units per worker round trip (a tracking run takes 10-100 ms)
META_COLUMNS = ("unit_id", "cell_id", "kind", "version", "status", "error")


class SweepError(ValueError):
    """A bad spec or output folder: one line naming the file and field."""


def project_version() -> str:
    """The installed ``sdaenav`` version (part of every unit's id)."""
    try:
        return importlib.metadata.version("sdaenav")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


# --------------------------------------------------------------------------------------------------------------
# Spec and units
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CompareSettings:
    """How ``sweep compare`` tells noise from change.

    Attributes:
        alpha: significance level of the paired test over shared seeds.
        rel_tolerance: a mean change within this fraction of the baseline mean is no change.
        tolerance: absolute tolerance per metric (in the metric's unit), overriding ``rel_tolerance``.
    """

    alpha: float = 0.05
    rel_tolerance: float = 0.05
    tolerance: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Unit:
    """One unit of work: a pure function of ``settings``.

    Attributes:
        unit_id: content hash of the kind, the settings (a scenario by its file's content) and the project version.
        cell_id: hash of the settings without the seed and ``record`` (and without the version): the unit's cell.
        kind: ``episode`` or ``tracking``.
        settings: the settings as written in the spec (the result columns).
        run_settings: the settings the unit runs with (a scenario by its resolved path).
    """

    unit_id: str
    cell_id: str
    kind: str
    settings: dict[str, Any]
    run_settings: dict[str, Any]

    def task(self, time_budget_s: float | None) -> dict[str, Any]:
        """What a worker receives (plain data: it pickles and crosses to Ray)."""
        return {"unit_id": self.unit_id, "kind": self.kind, "settings": self.run_settings,
                "time_budget_s": time_budget_s}  # fmt: skip


@dataclass(frozen=True)
class SweepSpec:
    """A parsed spec.

    Attributes:
        name: sweep name (the default output folder).
        kind: unit kind.
        description: one line.
        time_budget_s: wall-clock budget per unit [s] (``None``: none).
        retries: re-runs of a unit whose worker died.
        chunk: units sent to a worker at a time (small units: fewer round trips).
        units: every unit, in spec order.
        setting_keys: the setting columns, in spec order.
        compare: the compare settings.
        source: the spec file.
    """

    name: str
    kind: str
    description: str
    time_budget_s: float | None
    retries: int
    chunk: int
    units: tuple[Unit, ...]
    setting_keys: tuple[str, ...]
    compare: CompareSettings
    source: str


def _digest(value: Any, chars: int) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:chars]


def _file_digest(path: Path) -> str:
    stat = path.stat()
    return _cached_digest(str(path), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=256)
def _cached_digest(path: str, mtime_ns: int, size: int) -> str:
    """SHA-256 of a file's bytes, read once per version of the file (a spec lists a scenario once per unit)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _axis(where: str, key: str, values: Any) -> list[Any]:
    """The values of one grid axis: a non-empty list, or ``{start, count}`` for seeds."""
    if isinstance(values, dict) and set(values) == {"start", "count"}:
        return list(range(int(values["start"]), int(values["start"]) + int(values["count"])))
    if not isinstance(values, list) or not values:
        raise SweepError(f"{where}: grid.{key}: expected a non-empty list (or {{start, count}}), got {values!r}")
    return values


def expand_points(data: dict[str, Any], where: str) -> list[dict[str, Any]]:
    """The settings of every unit, in spec order: ``[fixed]`` | each of ``[[cells]]`` | each grid combination.

    A cell may carry its own ``grid`` table: its axes join the global ones (and replace a global axis of the same
    name) for that cell only, so one spec holds experiments with different grids.
    """
    fixed = data.get("fixed", {})
    grid = data.get("grid", {})
    cells = data.get("cells", [{}])
    if not isinstance(fixed, dict) or not isinstance(grid, dict) or not isinstance(cells, list):
        raise SweepError(f"{where}: expected tables [fixed], [grid] and an array of tables [[cells]]")
    points = []
    for cell in cells:
        cell = dict(cell)
        local = cell.pop("grid", {})
        if not isinstance(local, dict):
            raise SweepError(f"{where}: cells.grid: expected a table, got {local!r}")
        axes = [(key, _axis(where, key, values)) for key, values in (grid | local).items()]
        for combo in itertools.product(*(values for _, values in axes)):
            points.append(fixed | cell | dict(zip((k for k, _ in axes), combo, strict=True)))
    return points


def make_unit(kind: str, settings: dict[str, Any], spec_dir: Path, version: str) -> Unit:
    """The unit of one point: its run settings and its two hashes."""
    run_settings = dict(settings)
    content = dict(settings)
    if kind == "episode":
        if "scenario" not in settings:
            raise UnitError("episode unit: 'scenario' is required")
        path = scenario_file(str(settings["scenario"]), spec_dir)
        run_settings["scenario"] = str(path)
        content["scenario"] = {"name": path.stem, "sha256": _file_digest(path)}
    if kind == "tracking" and "eth_dir" in settings:  # data folders are relative to the spec, like scenario files
        run_settings["eth_dir"] = str((spec_dir / str(settings["eth_dir"])).resolve())
    cell_key = {k: v for k, v in settings.items() if k not in ("seed", "record")}  # recording changes no metric
    if "scenario" in cell_key:
        cell_key["scenario"] = Path(str(cell_key["scenario"])).stem
    unit_id = _digest({"kind": kind, "settings": content, "version": version}, 16)
    return Unit(unit_id, _digest({"kind": kind, "settings": cell_key}, 12), kind, dict(settings), run_settings)


def _compare_settings(table: Any, where: str) -> CompareSettings:
    if not isinstance(table, dict):
        raise SweepError(f"{where}: [compare]: expected a table")
    unknown = sorted(set(table) - {"alpha", "rel_tolerance", "tolerance"})
    if unknown:
        raise SweepError(f"{where}: compare.{unknown[0]}: no such field (alpha, rel_tolerance, tolerance)")
    tolerance = {str(k): float(v) for k, v in table.get("tolerance", {}).items()}
    return CompareSettings(float(table.get("alpha", 0.05)), float(table.get("rel_tolerance", 0.05)), tolerance)


def spec_from_dict(data: dict[str, Any], where: str, spec_dir: Path, check: bool = True) -> SweepSpec:
    """Build and check a :class:`SweepSpec` from a parsed TOML document (every unit's settings are checked)."""
    head = data.get("sweep", {})
    unknown = sorted(set(head) - {"name", "kind", "description", "time_budget_s", "retries", "chunk"})
    if unknown:
        raise SweepError(f"{where}: sweep.{unknown[0]}: no such field (name, kind, description, time_budget_s, "
                         "retries, chunk)")  # fmt: skip
    kind = head.get("kind", "episode")
    if kind not in UNIT_KINDS:
        raise SweepError(f"{where}: sweep.kind: expected one of {', '.join(UNIT_KINDS)}, got {kind!r}")
    extra = sorted(set(data) - {"sweep", "fixed", "grid", "cells", "compare"})
    if extra:
        raise SweepError(f"{where}: {extra[0]}: no such table (sweep, fixed, grid, cells, compare)")
    budget = head.get("time_budget_s")
    return make_spec(str(head.get("name", Path(where).stem)), kind, expand_points(data, where), where=where,
                     spec_dir=spec_dir, description=str(head.get("description", "")),
                     time_budget_s=None if budget is None else float(budget), retries=int(head.get("retries", 1)),
                     chunk=head.get("chunk"), compare=_compare_settings(data.get("compare", {}), where),
                     check=check)  # fmt: skip


def make_spec(
    name: str,
    kind: str,
    points: Sequence[dict[str, Any]],
    where: str = "<sweep>",
    spec_dir: Path | None = None,
    description: str = "",
    time_budget_s: float | None = None,
    retries: int = 1,
    chunk: int | None = None,
    compare: CompareSettings | None = None,
    check: bool = True,
) -> SweepSpec:
    """A spec from a list of unit settings (how the benchmarks build theirs); every cell's settings are checked."""
    version = project_version()
    spec_dir = spec_dir or Path.cwd()
    units, seen = [], set()
    for i, point in enumerate(points):
        try:
            unit = make_unit(kind, point, spec_dir, version)
            if check and unit.cell_id not in seen:  # one check per cell: the seed does not change what is valid
                UNIT_KINDS[kind][1](unit.run_settings)
        except UnitError as exc:
            raise SweepError(f"{where}: unit {i} ({_short(point)}): {exc}") from None
        seen.add(unit.cell_id)
        units.append(unit)
    if len({u.unit_id for u in units}) != len(units):
        raise SweepError(f"{where}: the grid repeats a unit (two points with the same settings)")
    keys = tuple(dict.fromkeys(k for u in units for k in u.settings))
    chunk = DEFAULT_CHUNK[kind] if chunk is None else int(chunk)
    if chunk < 1:
        raise SweepError(f"{where}: sweep.chunk: expected at least 1 unit, got {chunk}")
    return SweepSpec(name, kind, description, time_budget_s, retries, chunk, tuple(units), keys,
                     compare or CompareSettings(), where)  # fmt: skip


def _short(point: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in point.items())[:200]


def load_spec(path: str | Path, check: bool = True) -> SweepSpec:
    """Read and check a spec file; every problem is a :class:`SweepError` naming the file and field."""
    p = Path(path)
    if not p.is_file():
        raise SweepError(f"{p}: no such sweep spec")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{p}: not valid TOML: {exc}") from None
    return spec_from_dict(data, str(p), p.resolve().parent, check)


# --------------------------------------------------------------------------------------------------------------
# Result storage
# --------------------------------------------------------------------------------------------------------------


def _column_value(value: Any) -> Any:
    """A setting as a table cell: scalars as they are, anything else as JSON text."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return json.dumps(value, sort_keys=True)


def _arrow_table(rows: Sequence[dict[str, Any]], columns: Sequence[str]):
    """A pyarrow table of ``rows``; a column whose values mix types is stored as text."""
    import pyarrow as pa

    arrays = {}
    for name in columns:
        values = [r.get(name) for r in rows]
        try:
            arrays[name] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            arrays[name] = pa.array([None if v is None else str(v) for v in values], type=pa.string())
    return pa.table(arrays)


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Write through a temporary file in the same folder and rename it over ``path`` (never a half-written file)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    write(tmp)
    os.replace(tmp, path)


class ResultStore:
    """The rows of a sweep folder: an append-only journal per session, compacted into immutable Parquet parts."""

    def __init__(self, out_dir: Path):
        """Open (create) the store in ``out_dir``."""
        self.out = Path(out_dir)
        self.journal_dir = self.out / "journal"
        self.parts_dir = self.out / "parts"
        self.session = f"{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}-{uuid.uuid4().hex[:8]}"  # unique per store
        self._segment = 0
        self._fd: int | None = None
        self._rows: list[dict[str, Any]] = []

    def has_results(self) -> bool:
        """Whether the folder already holds rows."""
        return any(self.parts_dir.glob("*.parquet")) or any(self.journal_dir.glob("*.jsonl"))

    # writing ----------------------------------------------------------------------------------------------
    def _journal_path(self) -> Path:
        return self.journal_dir / f"{self.session}-{self._segment:06d}.jsonl"

    def append(self, row: dict[str, Any]) -> None:
        """Append one finished row to the journal at once (a single ``write``), then compact every N rows."""
        if self._fd is None:
            self.journal_dir.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self._journal_path(), os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.write(self._fd, (json.dumps(row, default=_column_value) + "\n").encode())
        self._rows.append(row)
        if len(self._rows) >= COMPACT_EVERY_ROWS:
            self.compact()

    def compact(self) -> None:
        """Write the journal's rows as a Parquet part (atomically), then drop the journal segment."""
        import pyarrow.parquet as pq

        if self._fd is None:
            return
        os.fsync(self._fd)
        os.close(self._fd)
        self._fd = None
        journal = self._journal_path()
        if self._rows:
            self.parts_dir.mkdir(parents=True, exist_ok=True)
            columns = list(dict.fromkeys(k for r in self._rows for k in r))
            table = _arrow_table(self._rows, columns)
            _atomic_write(self.parts_dir / f"{journal.stem}.parquet", lambda p: pq.write_table(table, p))
        journal.unlink(missing_ok=True)
        self._rows = []
        self._segment += 1

    # reading ----------------------------------------------------------------------------------------------
    def _journal_rows(self) -> Iterable[dict[str, Any]]:
        parts = {p.stem for p in self.parts_dir.glob("*.parquet")}
        for path in sorted(self.journal_dir.glob("*.jsonl")):
            if path.stem in parts:  # compacted, not yet removed (a kill in between)
                continue
            for line in path.read_text(encoding="utf-8").splitlines():
                try:
                    yield json.loads(line)
                except json.JSONDecodeError:  # the torn last line of a killed writer
                    continue

    def load(self) -> dict[str, dict[str, Any]]:
        """Every stored row by unit id: a unit's latest row, an ``ok`` row before any ``failed`` one."""
        import pyarrow.parquet as pq

        rows: list[dict[str, Any]] = []
        for path in sorted(self.parts_dir.glob("*.parquet")):
            rows += pq.read_table(path).to_pylist()
        rows += list(self._journal_rows())
        best: dict[str, dict[str, Any]] = {}
        for row in sorted(rows, key=lambda r: r.get("finished_at") or 0.0):
            old = best.get(row["unit_id"])
            if old is None or old["status"] != "ok" or row["status"] == "ok":
                best[row["unit_id"]] = row
        return best

    def close(self) -> None:
        """Compact what the journal holds."""
        self.compact()


def result_columns(spec: SweepSpec, rows: Iterable[dict[str, Any]]) -> list[str]:
    """Column order: ids, settings, status and error, then metrics in first-seen order, then timing."""
    rows = list(rows)
    head = ["unit_id", "cell_id", "kind", "version", *spec.setting_keys, "status", "error"]
    seen = list(dict.fromkeys(k for r in rows for k in r if k not in head))
    return head + [k for k in seen if not is_timing_column(k)] + [k for k in seen if is_timing_column(k)]


def spec_rows(spec: SweepSpec, stored: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of the spec's units that are stored, in spec order, with their settings columns."""
    version = project_version()
    out = []
    for unit in spec.units:
        row = stored.get(unit.unit_id)
        if row is None:
            continue
        settings = {k: _column_value(unit.settings.get(k)) for k in spec.setting_keys}
        out.append(row | {"cell_id": unit.cell_id, "kind": unit.kind, "version": version} | settings)
    return out


def write_tables(spec: SweepSpec, rows: Sequence[dict[str, Any]], out: Path) -> dict[str, Path]:
    """``results.parquet``, ``results.csv`` and ``sweep.json`` (the spec's name, kind, setting keys, compare)."""
    import pyarrow.parquet as pq

    columns = result_columns(spec, rows)
    table = _arrow_table(rows, columns)
    paths = {"parquet": out / "results.parquet", "csv": out / "results.csv", "meta": out / "sweep.json"}
    _atomic_write(paths["parquet"], lambda p: pq.write_table(table, p))

    series = {k for r in rows for k, v in r.items() if isinstance(v, list | dict)}
    csv_columns = [c for c in columns if c not in series]  # recorded series stay in the Parquet table

    def _csv(p: Path) -> None:
        with p.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, csv_columns, extrasaction="ignore")
            writer.writeheader()
            writer.writerows({k: ("" if r.get(k) is None else r.get(k)) for k in csv_columns} for r in rows)

    _atomic_write(paths["csv"], _csv)
    meta = {"name": spec.name, "kind": spec.kind, "description": spec.description, "spec": spec.source,
            "setting_keys": list(spec.setting_keys), "units": len(spec.units), "version": project_version(),
            "compare": {"alpha": spec.compare.alpha, "rel_tolerance": spec.compare.rel_tolerance,
                        "tolerance": spec.compare.tolerance}}  # fmt: skip
    _atomic_write(paths["meta"], lambda p: p.write_text(json.dumps(meta, indent=2) + "\n"))
    return paths


# --------------------------------------------------------------------------------------------------------------
# Backends: each runs tasks and calls ``on_row`` in the driver as each one finishes (in any order)
# --------------------------------------------------------------------------------------------------------------


def failed_row(task: dict[str, Any], error: str) -> dict[str, Any]:
    """The row of a unit the backend could not run (a dead worker, a cancelled task)."""
    return {"unit_id": task["unit_id"], "status": "failed", "error": error, "finished_at": time.time()}


def run_inline(tasks: Sequence[dict[str, Any]], on_row: Callable[[dict], None], **_: Any) -> None:
    """Run every task in this process, one after the other (``--workers 1``)."""
    for task in tasks:
        on_row(run_unit(task))


def _close_pool(pool: concurrent.futures.ProcessPoolExecutor, grace_s: float = POOL_CLOSE_TIMEOUT_S) -> None:
    """Shut a pool: cancel what is queued, give the workers ``grace_s`` to exit, then kill them (0: kill now).

    The stdlib's pool has no terminate before 3.14, and its ``shutdown(wait=True)`` joins every worker without a
    timeout: after a worker of the pool was killed it could wait forever on one that never exits (seen here, about
    once in a few dozen runs of the test that SIGKILLs a worker).
    """
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + grace_s
    for proc in processes:
        if grace_s > 0:
            proc.join(max(0.0, deadline - time.monotonic()))
        if proc.is_alive():
            proc.terminate()


def chunked(tasks: Sequence[dict[str, Any]], size: int) -> list[list[dict[str, Any]]]:
    """Consecutive units in chunks of ``size``: one round trip to a worker each (units stay the rows' grain)."""
    size = max(1, int(size))
    return [list(tasks[i : i + size]) for i in range(0, len(tasks), size)]


def _pool_result(fut, chunk: list, on_row, attempts: collections.Counter, retries: int, running: set) -> list[dict]:
    """Report one finished chunk (its rows, or failed rows); return its units to run again after its worker died."""
    try:
        rows = fut.result()
    except BrokenProcessPool:
        again = []
        for task in chunk:
            attempts[task["unit_id"]] += fut in running  # only the units that were on a worker count
            if attempts[task["unit_id"]] <= retries:
                again.append(task)
            else:
                on_row(failed_row(task, f"worker process died (tried {attempts[task['unit_id']]} times)"))
        return again
    except Exception as exc:  # noqa: BLE001 - a result that did not come back (pickling): failed rows
        rows = [failed_row(task, error_text(exc)) for task in chunk]
    for row in rows:
        on_row(row)
    return []


def _pool_round(chunks: list[list], workers: int, on_row, attempts: collections.Counter, retries: int) -> list[dict]:
    """Run chunks of units on one pool; return the units to run again after a worker died (the rest reported).

    On Ctrl-C the chunks that finished but were not collected yet are reported before the workers are killed.
    """
    ctx = multiprocessing.get_context("forkserver" if "forkserver" in multiprocessing.get_all_start_methods()
                                      else "spawn")  # fmt: skip
    network = any(needs_network(t) for chunk in chunks for t in chunk)  # preload the SDAE network where it is used
    episodes = any(t["kind"] == "episode" for chunk in chunks for t in chunk)
    pool = concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx, initializer=warm_worker,
                                                  initargs=(network, episodes))  # fmt: skip
    queue = collections.deque(chunks)
    futures: dict = {}  # the window of submitted chunks: a few per worker, so waiting costs O(workers), not O(units)
    running: set = set()
    again: list[dict] = []
    broken = False
    try:
        while (queue and not broken) or futures:  # a dead worker broke the pool: drain it, run the rest anew
            while queue and not broken and len(futures) < POOL_TASKS_PER_WORKER * workers:
                try:
                    fut = pool.submit(run_units, queue[0])
                except BrokenProcessPool:  # the pool broke since the last look
                    broken = True
                    break
                futures[fut] = queue.popleft()
            done, pending = concurrent.futures.wait(futures, POLL_S, concurrent.futures.FIRST_COMPLETED)
            running = {f for f in pending if f.running()} | (running & done)
            broken = broken or any(isinstance(f.exception(), BrokenProcessPool) for f in done if not f.cancelled())
            for fut in done:
                again += _pool_result(fut, futures.pop(fut), on_row, attempts, retries, running)
            running -= done
    except BaseException:
        for fut in [f for f in futures if f.done() and not f.cancelled() and f.exception() is None]:
            for row in fut.result():
                on_row(row)
        _close_pool(pool, 0.0)
        raise
    _close_pool(pool)
    return again + [task for chunk in queue for task in chunk]


def run_local(tasks: Sequence[dict[str, Any]], on_row: Callable[[dict], None], workers: int = 2, retries: int = 1,
              chunk: int = 1, **_: Any) -> None:  # fmt: skip
    """Run the tasks on a process pool (forkserver workers, heavy imports once per worker), ``chunk`` at a time.

    A worker that dies breaks the pool: the units it was running count one attempt; every unfinished unit runs
    again on a fresh pool, and a unit past ``retries`` re-runs is a failed row.
    """
    if workers <= 1:
        run_inline(tasks, on_row)
        return
    attempts: collections.Counter = collections.Counter()
    todo = list(tasks)
    idle_rounds = 0
    reported = [0]

    def counted(row: dict[str, Any]) -> None:
        reported[0] += 1
        on_row(row)

    while todo:
        before = reported[0]
        todo = _pool_round(chunked(todo, chunk), workers, counted, attempts, retries)
        idle_rounds = idle_rounds + 1 if todo and reported[0] == before else 0
        if idle_rounds >= POOL_IDLE_ROUNDS:
            raise SweepError(f"the worker processes died {idle_rounds} times before finishing any unit (a worker "
                             "cannot start: see the messages above); nothing finished was lost")  # fmt: skip


_RAY_WARM = False


def _ray_units(chunk: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The Ray task: warm this worker process once, then run a chunk of units."""
    global _RAY_WARM
    if not _RAY_WARM:
        from sim.sweep_units import load_heavy_modules

        load_heavy_modules()
        _RAY_WARM = True
    return run_units(chunk)


def _ray_collect(ray, ready, refs: dict, on_row) -> None:
    for ref in ready:
        chunk = refs.pop(ref)[0]
        try:
            rows = ray.get(ref)
        except Exception as exc:  # noqa: BLE001 - a worker that died past its retries, or a lost node
            rows = [failed_row(t, f"ray: {type(exc).__name__}: {str(exc).splitlines()[0][:300]}") for t in chunk]
        for row in rows:
            on_row(row)


def _ray_cancel_late(ray, refs: dict, on_row, deadline_s: float | None) -> None:
    """Cancel (force) every task still out ``deadline_s`` after it was handed out; its units become failed rows."""
    if deadline_s is None:
        return
    now = time.monotonic()
    for ref in [r for r, (chunk, t0) in refs.items() if now - t0 > deadline_s * len(chunk)]:
        chunk = refs.pop(ref)[0]
        ray.cancel(ref, force=True)
        for task in chunk:
            on_row(failed_row(task, f"TimeBudgetExceeded: cancelled by the Ray driver {deadline_s:g} s per unit "
                                    "after submission"))  # fmt: skip


def run_ray(tasks: Sequence[dict[str, Any]], on_row: Callable[[dict], None], workers: int = 2, retries: int = 1,
            address: str | None = None, time_budget_s: float | None = None, chunk: int = 1,
            **_: Any) -> None:  # fmt: skip
    """Run the tasks as Ray tasks of ``chunk`` units: on the cluster at ``address``, or on a local Ray instance.

    Ray re-runs a task whose worker process died (``max_retries``); each unit's own alarm enforces its budget, and
    the driver cancels a task still out ``RAY_GRACE_S`` past the time it could have needed. At most two tasks per
    CPU are handed out at a time (one running, one queued to hide the round trip), so a task waits at most one
    other's budget before it starts.
    """
    try:
        import ray
    except ImportError:
        raise SweepError("--backend ray: ray is not installed (pip install -e '.[ray]')") from None
    if not ray.is_initialized():
        kwargs = {"address": address} if address else {"num_cpus": workers, "include_dashboard": False}
        ray.init(**kwargs, logging_level="WARNING", log_to_driver=False)
    remote = ray.remote(num_cpus=1, max_retries=retries)(_ray_units)
    slots = RAY_TASKS_PER_CPU * max(1, int(ray.cluster_resources().get("CPU", workers)))
    deadline = None if time_budget_s is None else RAY_TASKS_PER_CPU * time_budget_s + RAY_GRACE_S
    queue = collections.deque(chunked(tasks, chunk))
    refs: dict = {}
    checked = time.monotonic()
    try:
        while queue or refs:
            while queue and len(refs) < slots:
                part = queue.popleft()
                refs[remote.remote(part)] = (part, time.monotonic())
            ready, rest = ray.wait(list(refs), num_returns=1, timeout=POLL_S)
            if ready and rest:  # and whatever else is done by now, without waiting
                ready += ray.wait(rest, num_returns=len(rest), timeout=0)[0]
            _ray_collect(ray, ready, refs, on_row)
            if time.monotonic() - checked > POLL_S:
                _ray_cancel_late(ray, refs, on_row, deadline)
                checked = time.monotonic()
    except BaseException:
        for ref in refs:
            ray.cancel(ref, force=True)
        raise


BACKENDS = {"local": run_local, "ray": run_ray}


# --------------------------------------------------------------------------------------------------------------
# Running a sweep
# --------------------------------------------------------------------------------------------------------------


@dataclass
class SweepRun:
    """What :func:`run_sweep` did.

    Attributes:
        spec: the spec.
        out_dir: the output folder.
        ran: units run in this call.
        failed: of those, failed.
        skipped: units already done before this call (``--resume``).
        elapsed_s: wall time [s].
        paths: the tables written.
        rows: every row of the spec's units, in spec order.
    """

    spec: SweepSpec
    out_dir: Path
    ran: int
    failed: int
    skipped: int
    elapsed_s: float
    paths: dict[str, Path]
    rows: list[dict[str, Any]]


def _progress(total: int, name: str, done_before: int, enabled: bool):
    from tqdm import tqdm

    desc = f"sweep {name}" + (f" ({done_before} done before)" if done_before else "")
    return tqdm(total=total, desc=desc, unit="unit", disable=not enabled, dynamic_ncols=True)


def run_sweep(
    spec: SweepSpec,
    out_dir: str | Path | None = None,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    resume: bool = False,
    progress: bool = True,
) -> SweepRun:
    """Run the spec's units not yet done in ``out_dir`` and write ``results.parquet`` / ``results.csv``.

    Args:
        spec: what to run.
        out_dir: the sweep folder (default ``out/sweeps/<name>``).
        backend: ``local`` (process pool; ``workers = 1`` runs in this process) or ``ray``.
        workers: processes (local) or CPUs of the local Ray instance (default: every core).
        address: a Ray cluster's address (``ray`` only; default: start a local instance).
        resume: continue a folder that has results: run only the missing and failed units.
        progress: show a progress bar with done / failed / remaining and an ETA.
    """
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else DEFAULT_OUT_DIR / spec.name
    store = ResultStore(out)
    if store.has_results() and not resume:
        raise SweepError(f"{out}: holds results of a sweep; pass --resume to continue it, or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    stored = store.load()
    done = {uid for uid, row in stored.items() if row["status"] == "ok"}
    todo = [u for u in spec.units if u.unit_id not in done]
    counts = {"ran": 0, "failed": 0}
    bar = _progress(len(todo), spec.name, len(spec.units) - len(todo), progress)

    def on_row(row: dict[str, Any]) -> None:
        store.append(row)
        if row["status"] == "ok" or stored.get(row["unit_id"], {}).get("status") != "ok":  # as ResultStore.load
            stored[row["unit_id"]] = row
        counts["ran"] += 1
        counts["failed"] += row["status"] != "ok"
        bar.set_postfix(done=counts["ran"] - counts["failed"], failed=counts["failed"],
                        remaining=len(todo) - counts["ran"], refresh=False)  # fmt: skip
        bar.update()

    tasks = [u.task(spec.time_budget_s) for u in todo]
    run = BACKENDS[backend]
    try:
        run(tasks, on_row, workers=workers or os.cpu_count() or 1, retries=spec.retries, address=address,
            time_budget_s=spec.time_budget_s, chunk=spec.chunk)  # fmt: skip
    finally:
        bar.close()
        store.close()
        rows = spec_rows(spec, stored)
        paths = write_tables(spec, rows, out)
    return SweepRun(spec, out, counts["ran"], counts["failed"], len(spec.units) - len(todo),
                    time.perf_counter() - t0, paths, rows)  # fmt: skip


# --------------------------------------------------------------------------------------------------------------
# Command line: sdaenav sweep SPEC | sweep report DIR | sweep compare BASE NEW
# --------------------------------------------------------------------------------------------------------------

USAGE = """sdaenav sweep SPEC.toml [--backend local|ray] [--workers N] [--address A] [--out DIR] [--resume]
       sdaenav sweep report DIR
       sdaenav sweep compare BASE_DIR NEW_DIR [--exact] [--all]"""


def _run_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sdaenav sweep", usage=USAGE,
                                 description="Run a sweep spec (see sweeps/ for examples).")  # fmt: skip
    ap.add_argument("spec", type=Path, help="sweep spec (TOML)")
    ap.add_argument("--backend", choices=tuple(BACKENDS), default="local", help="local process pool or Ray")
    ap.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="worker processes (local) or CPUs of a local Ray instance (default: every core)",
    )
    ap.add_argument("--address", default=None, metavar="A", help="Ray cluster address (default: a local instance)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR", help="sweep folder (default out/sweeps/NAME)")
    ap.add_argument("--resume", action="store_true", help="continue DIR: run only missing and failed units")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="progress bar (default: on when stderr is a terminal)")  # fmt: skip
    return ap


def cmd_sweep_run(argv: Sequence[str]) -> int:
    """``sdaenav sweep SPEC``: run it and print one summary line."""
    args = _run_parser().parse_args(argv)
    if args.workers is not None and args.workers < 1:
        raise SweepError(f"--workers: expected at least 1, got {args.workers}")
    if args.address is not None and args.backend != "ray":
        raise SweepError("--address: only with --backend ray")
    spec = load_spec(args.spec)
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    result = run_sweep(spec, args.out, args.backend, args.workers, args.address, args.resume, progress)
    ok = sum(r["status"] == "ok" for r in result.rows)
    print(f"sweep {spec.name}: {len(result.rows)} of {len(spec.units)} units stored ({ok} ok, "
          f"{len(result.rows) - ok} failed); ran {result.ran} ({result.failed} failed), {result.skipped} already "
          f"done, in {result.elapsed_s:.1f} s on {args.backend}")  # fmt: skip
    print(f"outputs: {result.out_dir}/ (results.parquet, results.csv, sweep.json)")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """``sdaenav sweep``: run a spec, ``report`` a folder, or ``compare`` two folders."""
    from sim.cli import CliError

    argv = list(args.argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: {USAGE}")
        return 0 if argv else 2
    try:
        if argv[0] in ("report", "compare"):
            from sim import sweep_stats

            return sweep_stats.cmd_report(argv[1:]) if argv[0] == "report" else sweep_stats.cmd_compare(argv[1:])
        return cmd_sweep_run(argv)
    except SweepError as exc:
        raise CliError(str(exc)) from None


def add_sweep_parser(sub) -> None:
    """Add ``sweep`` to the ``sdaenav`` subcommands (its arguments are parsed here, by form)."""
    sp = sub.add_parser("sweep", help="run a sweep spec in parallel (local or Ray); report or compare results",
                        usage=USAGE, description="Run a sweep spec (examples in sweeps/), report a sweep folder "
                        "(means, 95% intervals, plots), or compare two (paired over shared seeds; exit 1 on a "
                        "regression). SPEC/report/compare -h for the options of each.")  # fmt: skip
    sp.add_argument("argv", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    sp.set_defaults(handler=cmd_sweep)
