"""The config boundary: every bad file is named, every bad field is named with its value and
allowed range, each range is defined once (jaxslide.ranges) and command-line overrides are
checked like the file's fields."""

import dataclasses
import json

import pytest

from jaxslide import ranges
from jaxslide.cli import main
from jaxslide.config import (ConfigError, CalibrationConfig, EstimatorTrainConfig, SVRConfig,
                             TrainingConfig, TuneSettings, load_calibration_config,
                             load_run_config, load_train_config, load_tune_config,
                             run_config_from_dict, scenario_config_from_dict,
                             train_config_from_dict, tune_config_from_dict, with_overrides)
from jaxslide.control import sliding_ds
from jaxslide.geometry import BumperGeometry
from jaxslide.model import planar
from jaxslide.model.params import BumperSensor
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
from jaxslide.simulate import SimConfig


def test_default_config_file_loads_and_generates():
    run = load_run_config("configs/default.toml")
    assert run.scenarios.count == 256
    assert run.params.controller.sliding.force_limit == 45.0
    sc = generate_scenarios(run.scenarios.__class__(**{**run.scenarios.__dict__, "count": 8}))
    assert sc.size == 8


def test_same_seed_same_scenarios_and_other_seed_differs():
    a = generate_scenarios(scenario_config_from_dict({"count": 16, "seed": 3}))
    b = generate_scenarios(scenario_config_from_dict({"count": 16, "seed": 3}))
    c = generate_scenarios(scenario_config_from_dict({"count": 16, "seed": 4}))
    assert (a.impact_angle == b.impact_angle).all()
    assert not (a.impact_angle == c.impact_angle).all()


@pytest.mark.parametrize("data, fragments", [
    ({"scenarios": {"count": 0}}, ["scenarios.count", "0", "[1, 1000000]"]),
    ({"scenarios": {"speeds": [0.5, 3.0]}}, ["speeds[1]", "3.0", "[0.05, 1.5]"]),
    ({"scenarios": {"impact_angle_range": [1.0, -1.0]}}, ["impact_angle_range", "low"]),
    ({"scenarios": {"behaviours": ["running"]}}, ["behaviours", "running"]),
    ({"scenarios": {"pedestrian_weights": [1.0]}}, ["pedestrian_weights", "2 weights"]),
    ({"scenarios": {"cout": 5}}, ["unknown", "cout"]),
    ({"controller": {"gains": {"force_limit": 80.0}}}, ["force_limit", "80.0", "[10.0, 65.0]"]),
    ({"controller": {"gains": {"virtual_mass": "heavy"}}}, ["virtual_mass", "heavy"]),
    ({"controller": {"gains": {"release_force": 30.0, "activation_force": 20.0}}},
     ["release_force = 30.0", "activation_force = 20.0", "release_force ≤ activation_force"]),
    ({"controller": {"gains": {"force_limit": 12.0, "activation_force": 20.0}}},
     ["controller.gains.force_limit = 12.0", "activation_force = 20.0",
      "force_limit ≥ activation_force"]),
    ({"controller": {"gains": {"force_limit": 14.0}}},  # against the default F_a = 15 N
     ["force_limit = 14.0", "activation_force = 15.0"]),
    ({"controller": {"temperature": 0.0}}, ["controller.temperature", "0.0", "[0.0001, 100.0]"]),
    ({"simulation": {"horizon": 0.005}}, ["simulation.horizon", "0.005", "[0.01, 600.0]"]),
    ({"scenarios": {"speeds": 0.5}}, ["scenarios.speeds", "expected a list", "0.5"]),
    ({"scenarios": 3}, ["[scenarios] must be a table", "3"]),
    ({"controller": {"gains": 3}}, ["[controller.gains] must be a table", "3"]),
    ({"controller": {"kind": "brake"}}, ["controller.kind", "brake", "sliding_ds"]),
    ({"controller": {"hysteresis": "yes"}}, ["hysteresis", "yes"]),
    ({"simulation": {"substeps": 0}}, ["simulation.substeps", "0", "[1, 64]"]),
    ({"simulation": {"horizon": float("nan")}}, ["simulation.horizon", "nan"]),
    ({"simulation": {"estimator": "oracle"}}, ["estimator", "oracle", "ideal"]),
    ({"simulaton": {}}, ["unknown", "simulaton"]),
])
def test_bad_fields_are_named_with_value_and_range(data, fragments):
    with pytest.raises(ConfigError) as err:
        run_config_from_dict(data)
    for fragment in fragments:
        assert fragment in str(err.value), (fragment, str(err.value))


def test_bad_file_reports_the_path(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenarios\ncount = 3\n")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_run_config(bad)
    bad.write_text("[scenarios]\ncount = -3\n")
    with pytest.raises(ConfigError, match="bad.toml.*scenarios.count"):
        load_run_config(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_run_config(tmp_path / "missing.toml")


# --- the one reader: every kind of bad file is one line naming it ------------------------

#: Every config loader, with a one-field file of its format that is valid.
LOADERS = {
    "run": (load_run_config, "[scenarios]\ncount = 4\n"),
    "tune": (load_tune_config, "[tune]\nsteps = 2\n"),
    "train": (load_train_config, "[training]\nepochs = 2\n"),
    "calibration": (load_calibration_config, "duration = 2.0\n"),
}
#: Files that are not configs, and a fragment of the message each must give.
BAD_FILES = {
    "directory": (None, "is a directory"),
    "binary": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe", "not a TOML text file"),
    "syntax": (b"[scenarios\ncount = 3\n", "not valid TOML: .*line 1"),
    "syntax_line_3": (b"# a\n\nseed = = 3\n", "not valid TOML: .*line 3"),
}


def _bad_file(tmp_path, kind):
    path = tmp_path / f"{kind}.toml"
    content, _ = BAD_FILES[kind]
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    return path


@pytest.mark.parametrize("loader", LOADERS)
@pytest.mark.parametrize("kind", BAD_FILES)
def test_every_loader_names_the_file_in_one_line(tmp_path, loader, kind):
    load, _ = LOADERS[loader]
    path = _bad_file(tmp_path, kind)
    with pytest.raises(ConfigError, match=BAD_FILES[kind][1]) as err:
        load(path)
    message = str(err.value)
    assert message.startswith(f"{path}: ") and "\n" not in message, message


@pytest.mark.parametrize("loader", LOADERS)
def test_every_loader_reports_a_missing_file_and_reads_a_good_one(tmp_path, loader):
    load, good = LOADERS[loader]
    with pytest.raises(ConfigError, match=f"config file not found: {tmp_path / 'absent.toml'}"):
        load(tmp_path / "absent.toml")
    path = tmp_path / "good.toml"
    path.write_text(good)
    load(path)


@pytest.mark.parametrize("loader, text, fragments", [
    ("run", "scenarios = 3\n", ["[scenarios] must be a table, got 3"]),
    ("run", "[controller]\ngains = 3\n", ["[controller.gains] must be a table, got 3"]),
    ("tune", "tune = 3\n", ["[tune] must be a table, got 3"]),
    ("tune", "[objective]\nweights = [1]\n", ["[objective.weights] must be a table"]),
    ("train", "data = 3\n", ["[data] must be a table, got 3"]),
    ("train", "training = \"fast\"\n", ["[training] must be a table"]),
    ("calibration", "sensor = 3\n", ["calibration.sensor: must be a table, got 3"]),
])
def test_a_value_where_a_table_belongs_names_file_and_table(tmp_path, loader, text, fragments):
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        LOADERS[loader][0](path)
    assert str(err.value).startswith(f"{path}: ")
    for fragment in fragments:
        assert fragment in str(err.value), (fragment, str(err.value))


@pytest.mark.parametrize("command", [
    ["simulate"], ["tune"], ["sensitivity"], ["estimator", "generate"], ["estimator", "train"]])
@pytest.mark.parametrize("kind", ["directory", "binary"])
def test_cli_config_errors_are_one_line_naming_the_file(tmp_path, capsys, command, kind):
    path = _bad_file(tmp_path, kind)
    out = tmp_path / "out"
    assert main([*command, "--config", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"jaxslide: error: {path}: ") and "\n" not in err, err
    assert BAD_FILES[kind][1] in err
    assert not out.exists()


# --- every range defined once --------------------------------------------------------------

def _fields(cls):
    return {f.name for f in dataclasses.fields(cls)}


@pytest.mark.parametrize("table, cls", [
    (ranges.SIMULATION, SimConfig), (ranges.SCENARIOS, ScenarioConfig),
    (ranges.TUNE, TuneSettings), (ranges.TRAINING, TrainingConfig), (ranges.SVR, SVRConfig),
    (ranges.CALIBRATION, CalibrationConfig), (ranges.SENSOR, BumperSensor),
    (ranges.GEOMETRY, BumperGeometry), (ranges.GAIN_RANGES, sliding_ds.SlidingDSGains),
])
def test_range_tables_name_real_fields(table, cls):
    assert set(table) <= _fields(cls), sorted(set(table) - _fields(cls))


def test_every_numeric_field_has_a_range():
    numeric = {"int", "float", "float | None", "tuple[float, ...]"}
    for table, cls in ((ranges.TUNE, TuneSettings), (ranges.TRAINING, TrainingConfig),
                       (ranges.SVR, SVRConfig), (ranges.SIMULATION, SimConfig)):
        fields = {f.name for f in dataclasses.fields(cls) if f.type in numeric}
        assert fields == set(table), (cls.__name__, sorted(fields ^ set(table)))
    assert set(ranges.GAIN_RANGES) == _fields(sliding_ds.SlidingDSGains)


def test_shared_tables_are_the_same_objects():
    assert sliding_ds.GAIN_RANGES is ranges.GAIN_RANGES
    # The calibration grid may span at most the sensed arc of the model.
    assert ranges.CALIBRATION["angle_half_width"].hi == float(planar.ARC_HALF_WIDTH)


def _both_reject(name, value):
    """(parser's error, SimConfig's error) for simulation.name = value."""
    errors = []
    for build in (lambda: run_config_from_dict({"simulation": {name: value}}),
                  lambda: SimConfig(**{name: value})):
        with pytest.raises(ConfigError) as err:
            build()
        errors.append(str(err.value))
    return errors


@pytest.mark.parametrize("name", sorted(ranges.SIMULATION))
def test_parser_and_sim_config_share_each_bound(name):
    lo, hi, integer = ranges.SIMULATION[name]
    step = 1 if integer else 1e-3
    for value in (lo, hi):
        assert getattr(run_config_from_dict({"simulation": {name: value}}).sim, name) == value
        assert getattr(SimConfig(**{name: value}), name) == value
    for value in (lo - step, hi + step):
        parser, direct = _both_reject(name, value)
        assert parser == direct == (f"simulation.{name} = {value} is outside the allowed range "
                                    f"[{lo}, {hi}]")


def test_changing_a_range_in_one_place_changes_every_check(monkeypatch):
    monkeypatch.setitem(ranges.SIMULATION, "horizon", ranges.Range(1.0, 2.0))
    assert _both_reject("horizon", 0.5) == ["simulation.horizon = 0.5 is outside the allowed "
                                            "range [1.0, 2.0]"] * 2
    assert SimConfig(horizon=1.5).horizon == 1.5
    monkeypatch.setitem(ranges.SCENARIOS, "count", ranges.Range(1, 10, True))
    with pytest.raises(ConfigError, match=r"scenarios.count = 11 .*\[1, 10\]"):
        scenario_config_from_dict({"count": 11})
    with pytest.raises(ConfigError, match=r"scenarios.count = 11 .*\[1, 10\]"):
        ScenarioConfig(count=11)
    monkeypatch.undo()
    monkeypatch.setitem(ranges.TUNE, "steps", ranges.Range(5, 10, True))
    with pytest.raises(ConfigError, match=r"tune.steps = 3 .*\[5, 10\]"):
        tune_config_from_dict({"tune": {"steps": 3}})
    with pytest.raises(ConfigError, match=r"tune.steps = 3 .*\[5, 10\]"):
        with_overrides(tune_config_from_dict({}), steps=3)


def test_train_and_calibration_ranges_come_from_the_table(monkeypatch):
    monkeypatch.setitem(ranges.TRAINING, "epochs", ranges.Range(1, 3, True))
    with pytest.raises(ConfigError, match=r"training.epochs = 4 .*\[1, 3\]"):
        train_config_from_dict({"training": {"epochs": 4}})
    monkeypatch.setitem(ranges.CALIBRATION, "duration", ranges.Range(1.0, 5.0))
    with pytest.raises(ConfigError, match=r"calibration.duration = 6.0 .*\[1.0, 5.0\]"):
        CalibrationConfig(duration=6.0)
    assert isinstance(train_config_from_dict({}), EstimatorTrainConfig)


# --- command-line overrides go through the same checks ---------------------------------------

@pytest.mark.parametrize("override, fragments", [
    ({"steps": 0}, ["command-line override", "tune.steps = 0", "[1, 100000]"]),
    ({"steps": -1}, ["tune.steps = -1", "[1, 100000]"]),
    ({"method": "sgd"}, ["tune.method = 'sgd'", "['adam', 'cmaes']"]),
    ({"steps": 2.5}, ["tune.steps", "expected an integer", "2.5"]),
    ({"eval_count": 0}, ["tune.eval_count = 0"]),
    ({"stepz": 3}, ["unknown field", "stepz"]),
])
def test_overrides_are_validated(override, fragments):
    with pytest.raises(ConfigError) as err:
        with_overrides(tune_config_from_dict({}), **override)
    for fragment in fragments:
        assert fragment in str(err.value), (fragment, str(err.value))


def test_overrides_replace_only_what_is_given(tmp_path):
    path = tmp_path / "tune.toml"
    path.write_text("[tune]\nsteps = 7\nlearning_rate = 0.3\n")
    config = load_tune_config(path)
    assert with_overrides(config, steps=None, method=None) is config
    changed = with_overrides(config, steps=3, method="cmaes")
    assert (changed.settings.steps, changed.settings.method) == (3, "cmaes")
    assert changed.settings.learning_rate == 0.3
    assert changed.source == config.source == {"tune": {"steps": 7, "learning_rate": 0.3}}


@pytest.mark.parametrize("steps", ["0", "-1"])
def test_cli_tune_rejects_bad_steps_before_any_work(tmp_path, capsys, steps):
    path = tmp_path / "tune.toml"
    path.write_text("[scenarios]\ncount = 4\n[simulation]\nhorizon = 1.0\n")
    out = tmp_path / "out"
    assert main(["tune", "--config", str(path), "--out", str(out), "--steps", steps,
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"tune.steps = {steps} is outside the allowed range [1, 100000]" in err
    assert not out.exists()


def test_tune_config_checks_the_starting_gains_and_tuned_names():
    with pytest.raises(ConfigError, match="force_limit = 12.0 must not be below activation"):
        tune_config_from_dict({"controller": {"gains": {"force_limit": 12.0,
                                                        "activation_force": 20.0}}})
    with pytest.raises(ConfigError) as err:
        tune_config_from_dict({"tune": {"gains": ["virtual_mass", "nope"]}})
    assert "['nope'] cannot be tuned" in str(err.value)
    assert "distinct" not in str(err.value)
    with pytest.raises(ConfigError, match=r"tune.gains = .* lists \['force_limit'\] more than"):
        tune_config_from_dict({"tune": {"gains": ["force_limit", "force_limit"]}})
    with pytest.raises(ConfigError, match="tune.gains: give at least one of"):
        tune_config_from_dict({"tune": {"gains": []}})


def test_resolved_config_records_are_unchanged_by_the_boundary(tmp_path):
    """What tune and train record as their resolved config (config.json) is the same
    dataclasses' fields as before: a resume check compares them."""
    assert set(dataclasses.asdict(TuneSettings())) == set(ranges.TUNE) | {
        "method", "gains", "schedule", "eval_mode", "hard_set"}
    table = EstimatorTrainConfig().to_dict()
    assert json.loads(json.dumps(table)) == table
    assert set(table) == {"data", "training", "svr"}
