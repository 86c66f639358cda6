"""Settings dataclasses check every field against its annotation when built (estimation.field_types).

A wrong type is one ``ValueError`` naming the settings, the field (``roadmap.num_samples`` in a sub-table), the value
and the expected type, from Python and from a scenario file alike; every registered component's defaults pass,
as objects and as the tables a scenario file would write for them.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import pytest
from conftest import MINIMAL_SCENARIO_TOML

from estimation.field_types import check_field_types
from estimation.imm_models import ImmSettings
from estimation.kalman import TrackerSettings
from estimation.registry import estimator_names, make_estimator
from planning.mpc import MpcSettings
from planning.prm import RoadmapSettings
from planning.registry import make_planner, planner_names
from planning.shield import ShieldSettings
from sim.cli import main


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (
            lambda: MpcSettings(safety_margin_m="x"),
            "invalid MPC settings: safety_margin_m = 'x' is not a number (float)",
        ),
        (lambda: make_planner("mpc", w_path="1.0"), "invalid MPC settings: w_path = '1.0' is not a number (float)"),
        (
            lambda: TrackerSettings(accel_psd_m2ps3="x"),
            "invalid tracker settings: accel_psd_m2ps3 = 'x' is not a number",
        ),
        (lambda: make_estimator("fixed", radius_m="0.3"), "invalid tracker settings: radius_m = '0.3' is not a number"),
        (lambda: make_planner("go-to-goal", heading_gain="high"), "invalid go-to-goal settings: heading_gain = 'high'"),
        (lambda: make_estimator("raw-cv", gate_m="far"), "invalid raw-cv settings: gate_m = 'far' is not a number"),
    ],
)
def test_a_string_where_a_number_goes_is_refused_naming_field_value_and_type(build, message):
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        build()


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: MpcSettings(horizon_steps=True), "horizon_steps = True is not an integer (int)"),
        (lambda: TrackerSettings(confirm_hits=False), "confirm_hits = False is not an integer (int)"),
        (lambda: ShieldSettings(speeds=True), "speeds = True is not an integer (int)"),
        (lambda: MpcSettings(w_goal=True), "w_goal = True is not a number (float)"),  # a bool is not a number either
        (lambda: MpcSettings(horizon_steps=20.0), "horizon_steps = 20.0 is not an integer (int)"),  # a count: 20
        (lambda: RoadmapSettings(shortcut=1), "shortcut = 1 is not true or false (bool)"),
    ],
)
def test_a_bool_where_a_number_goes_and_a_number_where_a_bool_goes_are_refused(build, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        build()


def test_a_wrong_type_in_a_sub_table_names_the_table_and_the_field():
    with pytest.raises(ValueError, match=r"^invalid MPC settings: roadmap\.num_samples = 'many' is not an integer"):
        make_planner("mpc", roadmap={"num_samples": "many"})
    with pytest.raises(ValueError, match=r"^invalid MPC settings: shield\.horizon_s = \[1\.5\] is not a number"):
        make_planner("mpc", shield={"horizon_s": [1.5]})
    with pytest.raises(ValueError, match=r"^invalid prm settings: roadmap\.margin_m = 'wide'"):
        make_planner("prm", roadmap={"margin_m": "wide"})
    with pytest.raises(ValueError, match=r"imm_settings\.initial_mode_probabilities\[1\] = 'a' is not a number"):
        make_estimator("sdae-imm", imm_settings={"initial_mode_probabilities": [0.6, "a", 0.2]})
    with pytest.raises(ValueError, match=r"shield = 'yes' is not a table of ShieldSettings fields or true or false"):
        MpcSettings(shield="yes")
    # the tables that fit still become their dataclasses
    assert make_planner("mpc", roadmap={"num_samples": 50}, shield=False).settings.roadmap.num_samples == 50
    assert MpcSettings(shield={"speeds": 5}).shield == ShieldSettings(speeds=5)


def test_none_is_refused_where_the_annotation_does_not_allow_it():
    with pytest.raises(ValueError, match=r"safety_margin_m = None is not a number \(float\)$"):
        MpcSettings(safety_margin_m=None)
    with pytest.raises(ValueError, match=r"motion_model = None is not a string \(str\)$"):
        TrackerSettings(motion_model=None)
    with pytest.raises(ValueError, match=r"step_s = 'x' is not a number \(float\) or None$"):
        MpcSettings(step_s="x")
    assert MpcSettings(step_s=None, max_solve_ms=None).step_s is None  # X | None takes None
    assert TrackerSettings(imm_settings=None).imm_settings is None


@dataclass(frozen=True)
class _Example:
    """Every kind of annotation the helper supports, under ``from __future__ import annotations``."""

    mode: Literal["a", "b"] = "a"
    pair: tuple[float, float] = (0.0, 1.0)
    widths: tuple[int, ...] = (20, 20)
    names: list[str] = field(default_factory=list)
    nested: RoadmapSettings | None = None
    switch: ShieldSettings | bool = True


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"mode": "c"}, "mode = 'c' is not one of 'a', 'b'"),
        ({"pair": (1.0,)}, r"pair = \(1\.0,\) is not an array of 2 \(tuple\[float, float\]\)"),
        ({"pair": 1.0}, r"pair = 1\.0 is not an array"),
        ({"widths": (20, 2.5)}, r"widths\[1\] = 2\.5 is not an integer"),
        ({"names": ["x", 3]}, r"names\[1\] = 3 is not a string"),
        ({"nested": {"k_neighbors": "3"}}, r"nested\.k_neighbors = '3' is not an integer"),
        ({"nested": 3}, r"nested = 3 is not a table of RoadmapSettings fields or None"),
        ({"switch": None}, r"switch = None is not a table of ShieldSettings fields or true or false \(bool\)"),
    ],
)
def test_the_helper_checks_literals_arrays_nested_tables_and_unions(changes, message):
    check_field_types(_Example(), "example settings")  # the defaults fit
    with pytest.raises(ValueError, match="^invalid example settings: " + message):
        check_field_types(_Example(**changes), "example settings")
    lists = _Example(pair=[0, 1.5], widths=[1, 2, 3], nested=RoadmapSettings(), switch={"speeds": 3})  # TOML's forms
    check_field_types(lists, "example settings")


def _as_table(settings) -> dict:
    """The init fields of a dataclass as a scenario file would give them: arrays as lists, dataclasses as tables."""

    def plain(value):
        if dataclasses.is_dataclass(value):
            return _as_table(value)
        return [plain(v) for v in value] if isinstance(value, tuple | list) else value

    return {f.name: plain(getattr(settings, f.name)) for f in dataclasses.fields(settings) if f.init}


def _settings_of(component):
    """The settings dataclass of a built planner or estimator (its ``settings``, or the component itself)."""
    settings = getattr(component, "settings", component)
    return settings if dataclasses.is_dataclass(settings) else None


@pytest.mark.parametrize("name", planner_names())
def test_every_planner_default_passes_as_an_object_and_as_a_table(name):
    settings = _settings_of(make_planner(name))
    assert settings is not None, name
    make_planner(name, **_as_table(settings))  # every field, written as a [planner] table


@pytest.mark.parametrize("name", estimator_names())
def test_every_estimator_default_passes_as_an_object_and_as_a_table(name):
    settings = _settings_of(make_estimator(name))
    assert settings is not None, name
    table = {k: v for k, v in _as_table(settings).items() if v is not None}  # TOML has no None
    make_estimator(name, **table)


def test_the_settings_dataclasses_defaults_pass():
    for cls in (MpcSettings, RoadmapSettings, ShieldSettings, TrackerSettings, ImmSettings):
        check_field_types(cls(), cls.__name__)
    TrackerSettings(motion_model="imm", imm_settings=_as_table(ImmSettings()), imm_prediction_settings=ImmSettings())


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ('[planner]\nname = "mpc"\nsafety_margin_m = "x"\n',
         "field 'planner': invalid MPC settings: safety_margin_m = 'x' is not a number (float)"),
        ('[planner]\nname = "mpc"\n[planner.roadmap]\nnum_samples = 2.5\n',
         "field 'planner': invalid MPC settings: roadmap.num_samples = 2.5 is not an integer (int)"),
        ('[estimator]\nname = "fixed"\nconfirm_hits = true\n',
         "field 'estimator': invalid tracker settings: confirm_hits = True is not an integer (int)"),
    ],
)  # fmt: skip
def test_the_cli_refuses_a_wrong_type_in_one_line_before_the_episode(tmp_path, capsys, table, message):
    path = tmp_path / "bad.toml"
    path.write_text(MINIMAL_SCENARIO_TOML + table)
    out = tmp_path / "o"
    assert main(["run", str(path), "--no-record", "--no-plot", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"sdaenav: error: {path}: {message}"]
    assert not (out / "episode.json").exists()


@pytest.mark.parametrize("r_name", ["sage-husa", "innovation", "vb"])
def test_an_r_estimator_setting_of_the_wrong_type_is_refused_naming_it(r_name):
    """R estimators are classes, not dataclasses: their constructors' annotations are checked at build time."""
    with pytest.raises(ValueError, match=rf"invalid R estimator '{r_name}' settings: floor_m2 = 'x' is not a number"):
        make_estimator(r_name, r_settings={"floor_m2": "x"})
    make_estimator(r_name, r_settings={"floor_m2": 1e-6})  # the right type passes


@pytest.mark.parametrize("r_name", ["sage-husa", "sdae"])
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_an_r_estimator_setting_that_is_not_finite_is_refused_naming_it(r_name, value):
    """A NaN or infinite number passes a type check; the R estimators' settings refuse it as the dataclasses' do."""
    key = "floor_m2" if r_name == "sage-husa" else "prior_weight"
    with pytest.raises(ValueError, match=rf"R estimator '{r_name}': setting '{key}': expected a finite number"):
        make_estimator(r_name, r_settings={key: value})


def test_argument_check_reads_the_factory_annotations():
    """An argument without an annotation passes; annotated ones (a number, a callable) are checked."""
    from estimation.field_types import check_argument_types

    def factory(plain, hook: Callable[[int], int], scale: float = 1.0):
        return plain, hook, scale

    check_argument_types(factory, {"plain": "anything", "hook": abs, "scale": 2}, "f")
    with pytest.raises(ValueError, match="scale = 'big' is not a number"):
        check_argument_types(factory, {"scale": "big"}, "f")
    with pytest.raises(ValueError, match="hook = 'not callable' is not a"):
        check_argument_types(factory, {"hook": "not callable"}, "f")
