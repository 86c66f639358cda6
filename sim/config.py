"""One episode's scenario from a file plus overrides: the resolver that the CLI, the sweeps and the benchmarks share.

An episode is a pure function of one picklable :class:`~sim.scenario.Scenario` and a seed. This module turns what
a user names (a scenario file or a shipped scenario's name, a seed, the estimator and planner names, a noise
setting, and any scenario field by its dotted TOML key) into that scenario, validated and with its
``[generator]`` expanded for the seed, so that ``run_episode(*resolve_scenario("random_crossing", 3))`` runs what
``sdaenav run random_crossing --seed 3`` runs.

Choosing an estimator or planner by a name other than the file's drops the file's settings for it (they belong
to the file's component); the same name keeps them.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sim.scenario import Scenario, ScenarioError, read_scenario_data, scenario_from_dict

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "scenarios"  # the shipped scenario files


def find_scenario(name: str | Path, base_dir: Path | None = None) -> Path:
    """A scenario given as a path (absolute, relative to ``base_dir`` or to the cwd) or as a shipped scenario's name."""
    p = Path(name)
    for candidate in (p, (base_dir / p) if base_dir is not None else None, SCENARIO_DIR / f"{name}.toml"):
        if candidate is not None and candidate.is_file():
            return candidate.resolve()
    raise ScenarioError(f"{name}: no such scenario file (and no scenario of that name in {SCENARIO_DIR})")


def _set_dotted(data: dict[str, Any], key: str, value: Any, where: str) -> None:
    """Set ``data["a"]["b"] = value`` for the key ``"a.b"`` (tables created where missing)."""
    *tables, leaf = key.split(".")
    node = data
    for name in tables:
        child = node.setdefault(name, {})
        if not isinstance(child, dict):
            raise ScenarioError(f"{where}: {key}: {name!r} is not a table of the scenario")
        node = child
    node[leaf] = value


def _choose_component(data: dict[str, Any], which: str, name: str | None) -> None:
    """Choose the ``[estimator]`` / ``[planner]`` by name; another name than the file's drops the file's settings."""
    if name is None:
        return
    table = data.get(which) or {}
    data[which] = dict(table) if table.get("name") == name else {"name": name}


def resolve_scenario(
    source: str | Path,
    seed: int | None = None,
    *,
    estimator: str | None = None,
    planner: str | None = None,
    noise: tuple[str, float] | str | None = None,
    overrides: Mapping[str, Any] | None = None,
    base_dir: Path | None = None,
) -> tuple[Scenario, int]:
    """The validated, generated scenario of one episode and its seed.

    Args:
        source: a scenario file, or the name of a shipped one (``paper_scenario1``).
        seed: the episode seed (``None``: the file's ``seed``); it also draws the ``[generator]``'s obstacles.
        estimator: the estimator's name (``None``: the file's).
        planner: the planner's name (``None``: the file's).
        noise: ``(kind, sigma_m)`` or ``"kind:sigma"`` for the ``[noise]`` table.
        overrides: scenario fields by their dotted TOML keys (``{"duration_s": 10, "sensor.num_rays": 72}``).
        base_dir: where a relative ``source`` is looked up first (a sweep spec's folder).

    Raises:
        ScenarioError: naming the file and the field, for a missing file or an invalid result.
    """
    from estimation.noise import parse_noise_arg
    from sim.generate import expand_generator

    path = find_scenario(source, base_dir)
    data = read_scenario_data(path)
    _choose_component(data, "estimator", estimator)
    _choose_component(data, "planner", planner)
    if noise is not None:
        try:
            kind, sigma = parse_noise_arg(noise) if isinstance(noise, str) else noise
        except ValueError as exc:
            raise ScenarioError(f"{path}: noise: {exc}") from None
        data.setdefault("noise", {}).update(kind=kind, sigma_m=sigma)
    for key, value in (overrides or {}).items():
        _set_dotted(data, key, value, str(path))
    scenario = scenario_from_dict(data, str(path))
    seed = scenario.seed if seed is None else int(seed)
    return expand_generator(scenario, seed), seed
