"""The one resolver of a scenario plus overrides (sim.config), shared by the CLI, the sweeps and the benchmarks."""

from __future__ import annotations

import pytest

from sim import sweep_units
from sim.config import find_scenario, resolve_scenario
from sim.scenario import ScenarioError, load_scenario


def test_a_shipped_name_resolves_with_its_generator_expanded_for_the_seed():
    scenario, seed = resolve_scenario("random_crossing", 3)
    assert seed == 3
    assert scenario.generator.kind == "none" and len(scenario.moving_obstacles) > 0
    again, _ = resolve_scenario(find_scenario("random_crossing"), 3)
    assert again == scenario
    other, _ = resolve_scenario("random_crossing", 4)
    assert other.moving_obstacles != scenario.moving_obstacles


def test_the_default_seed_is_the_files():
    _, seed = resolve_scenario("paper_scenario1")
    assert seed == load_scenario(find_scenario("paper_scenario1")).seed


def test_overrides_noise_and_components():
    scenario, _ = resolve_scenario(
        "paper_scenario1", 0, estimator="fixed", planner="go-to-goal", noise="pink:0.05",
        overrides={"duration_s": 7.5, "sensor.num_rays": 72},
    )  # fmt: skip
    assert scenario.duration_s == 7.5 and scenario.sensor.num_rays == 72
    assert (scenario.noise.kind, scenario.noise.sigma_m) == ("pink", 0.05)
    assert scenario.estimator.name == "fixed" and scenario.estimator.settings == {}
    assert scenario.planner.name == "go-to-goal" and scenario.planner.settings == {}
    file_planner = load_scenario(find_scenario("paper_scenario1")).planner
    same, _ = resolve_scenario("paper_scenario1", 0, planner=file_planner.name)
    assert same.planner == file_planner  # the same name keeps the file's settings


def test_the_sweep_unit_resolves_the_same_scenario():
    settings = {"scenario": str(find_scenario("random_mixed")), "seed": 5, "planner": "apf", "duration_s": 9.0}
    assert (
        sweep_units.episode_scenario(settings)
        == resolve_scenario("random_mixed", 5, planner="apf", overrides={"duration_s": 9.0})[0]
    )


@pytest.mark.parametrize(
    ("kwargs", "says"),
    [
        ({"overrides": {"duration_s": -1.0}}, "duration_s"),
        ({"overrides": {"sensor.nope": 1}}, "sensor.nope"),
        ({"overrides": {"duration_s.x": 1}}, "duration_s"),
        ({"noise": "purple:0.1"}, "noise"),
    ],
)
def test_a_bad_override_names_the_file_and_the_field(kwargs, says):
    with pytest.raises(ScenarioError, match="paper_scenario1.toml") as err:
        resolve_scenario("paper_scenario1", 0, **kwargs)
    assert says in str(err.value)


def test_an_unknown_scenario_is_a_scenario_error():
    with pytest.raises(ScenarioError, match="no such scenario"):
        resolve_scenario("no_such_scenario_name")
