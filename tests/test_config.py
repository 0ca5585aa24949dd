"""The config boundary: every bad field is named with its value and allowed range."""

import pytest

from jaxslide.config import load_run_config, run_config_from_dict
from jaxslide.model.scenarios import ConfigError, generate_scenarios, scenario_config_from_dict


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
     ["release_force", "activation_force"]),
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
