"""Plant files (jaxslide.model.plant_file): round trip, partial files composing, every bad
file refused with the field named, a config's [plant] table, and ``--plant`` on the command
line changing the simulation and recorded in the run folder."""

import json

import numpy as np
import pytest

from jaxslide.cli import main
from jaxslide.config import load_run_config
from jaxslide.config.run import run_config_from_dict
from jaxslide.model.params import PlantParams
from jaxslide.model.plant_file import (FORMAT, VERSION, apply_plant, check_plant_values,
                                       plant_to_dict, read_plant, read_plants, write_plant)
from jaxslide.ranges import PLANT
from jaxslide.validate import ConfigError


def test_the_default_plant_is_inside_its_ranges():
    check_plant_values(PlantParams())
    # Every field of every table has a range, and every range a field.
    plant = PlantParams()
    for table, ranges in PLANT.items():
        fields = {f for f in vars(getattr(plant, table))}
        assert set(ranges) == fields, table


def test_round_trip_of_a_whole_plant(tmp_path):
    plant = apply_plant({"servo": {"speed_bandwidth": 7.5}, "sensor": {"lag": 0.04},
                         "contact": {"padding_stiffness": 2500.0}})
    path = write_plant(tmp_path / "plant.json", plant, meta={"source": "test"})
    doc = json.loads(path.read_text())
    assert doc["format"] == FORMAT and doc["version"] == VERSION
    assert doc["meta"] == {"source": "test"}
    back = read_plant(path)
    assert plant_to_dict(back) == plant_to_dict(plant)


def test_partial_files_compose_in_order(tmp_path):
    a = write_plant(tmp_path / "a.json", {"sensor": {"lag": 0.03, "crosstalk": 0.1}})
    b = write_plant(tmp_path / "b.json", {"sensor": {"lag": 0.05}, "robot": {"mass": 60.0}})
    plant = read_plants([a, b])
    assert float(plant.sensor.lag) == 0.05  # the later file wins
    assert float(plant.sensor.crosstalk) == 0.1  # the earlier file's other field stays
    assert float(plant.robot.mass) == 60.0
    assert float(plant.servo.speed_bandwidth) == PlantParams().servo.speed_bandwidth
    # Only the tables given are written.
    assert set(json.loads(a.read_text())["plant"]) == {"sensor"}


@pytest.mark.parametrize("body, message", [
    ({"sensor": {"lag": 5.0}}, "plant.sensor.lag = 5.0 is outside the allowed range"),
    ({"sensr": {}}, "unknown field(s) ['sensr']"),
    ({"sensor": {"lagg": 0.1}}, "plant.sensor: unknown field(s) ['lagg']"),
    ({"servo": {"max_drive_force": "big"}}, "plant.servo.max_drive_force: expected a number"),
    ({"servo": 3}, "plant.servo: expected a table of fields"),
    ({"sensor": {"bypass_base": 0.5, "bypass_side": 0.3, "bypass_stiffening": 0.2}},
     "must stay below 1"),
])
def test_bad_values_name_the_field(body, message):
    with pytest.raises(ConfigError, match=None) as e:
        apply_plant(body)
    assert message in str(e.value)


def test_bad_files_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="plant file not found"):
        read_plant(tmp_path / "missing.json")
    cases = {
        "notjson.json": ("{", "not a readable plant file"),
        "array.json": ("[1]", "is a JSON object"),
        "format.json": (json.dumps({"format": "other", "version": 1, "plant": {}}),
                        "not a plant file"),
        "version.json": (json.dumps({"format": FORMAT, "version": 99, "plant": {}}),
                         "version 99"),
        "extra.json": (json.dumps({"format": FORMAT, "version": 1, "plant": {}, "x": 1}),
                       "unknown field(s) ['x']"),
        "range.json": (json.dumps({"format": FORMAT, "version": 1,
                                   "plant": {"robot": {"mass": -1}}}),
                       "range.json: plant.robot.mass = -1"),
    }
    for name, (text, message) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        with pytest.raises(ConfigError) as e:
            read_plant(path)
        assert message in str(e.value), (name, str(e.value))
    with pytest.raises(ConfigError, match="must stay below 1"):
        write_plant(tmp_path / "w.json", {"sensor": {"bypass_base": 0.99, "bypass_side": 0.1}})
    assert not (tmp_path / "w.json").exists()


def test_a_config_plant_table_with_a_file(tmp_path):
    (tmp_path / "fits").mkdir()
    write_plant(tmp_path / "fits" / "plant.json", {"sensor": {"lag": 0.03},
                                                  "servo": {"speed_bandwidth": 9.0}})
    cfg = tmp_path / "run.toml"
    cfg.write_text('[plant]\nfile = "fits/plant.json"\n[plant.sensor]\nlag = 0.02\n')
    run = load_run_config(cfg)  # the file relative to the config's folder
    assert float(run.params.plant.sensor.lag) == 0.02  # the table's own fields last
    assert float(run.params.plant.servo.speed_bandwidth) == 9.0
    cfg.write_text('[plant.servo]\nspeed_bandwidth = 1e6\n')
    with pytest.raises(ConfigError, match="plant.servo.speed_bandwidth = 1000000.0"):
        load_run_config(cfg)
    cfg.write_text('[plant]\nfile = "nowhere.json"\n')
    with pytest.raises(ConfigError, match="plant file not found"):
        load_run_config(cfg)


def test_simulate_with_plant_files(tmp_path):
    """--plant changes what is simulated (a stiffer padding: a higher impact peak, the
    contact comes at about 1 s) and the run folder records the plant, so that its config
    re-builds the same plant."""
    cfg = tmp_path / "c.toml"
    cfg.write_text("[scenarios]\ncount = 3\n[simulation]\nhorizon = 1.6\n")
    slow = write_plant(tmp_path / "slow.json", {"contact": {"padding_stiffness": 4.0e4}})
    assert main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "a")]) == 0
    assert main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "b"),
                 "--plant", str(slow)]) == 0
    a = json.loads((tmp_path / "a" / "metrics.json").read_text())["per_scenario"]
    b = json.loads((tmp_path / "b" / "metrics.json").read_text())["per_scenario"]
    assert max(a["peak_force"]) > 0.0
    assert not np.allclose(a["peak_force"], b["peak_force"])
    source = json.loads((tmp_path / "b" / "config.json").read_text())["source"]
    rebuilt = run_config_from_dict(source).params.plant
    assert float(rebuilt.contact.padding_stiffness) == 4.0e4
    assert plant_to_dict(rebuilt) == plant_to_dict(read_plant(slow))


def test_a_bad_plant_flag_fails_before_any_work(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[scenarios]\ncount = 2\n")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": FORMAT, "version": 1,
                               "plant": {"sensor": {"lag": 2.0}}}))
    assert main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "o"),
                 "--plant", str(bad)]) == 2
    assert "plant.sensor.lag = 2.0" in capsys.readouterr().err
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_pedestrian_factors_and_the_loop_latency(tmp_path):
    """The pedestrian table scales the scenarios' arrays inside the rollout (1: bit for bit
    the generator's run); the loop table sets the latency; both through a config and --plant."""
    import jax

    from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
    from jaxslide.simulate import SimConfig, SimParams, simulate

    scenarios = generate_scenarios(ScenarioConfig(count=3, seed=4, behaviours=("static",),
                                                  behaviour_weights=(1.0,)))
    sim = SimConfig(horizon=2.5)
    base = jax.device_get(simulate(SimParams(), scenarios, sim).metrics)
    ones = apply_plant({"pedestrian": {"stance_stiffness": 1.0, "friction": 1.0}})
    same = jax.device_get(simulate(SimParams(plant=ones), scenarios, sim).metrics)
    for a, b in zip(jax.tree_util.tree_leaves(base), jax.tree_util.tree_leaves(same)):
        np.testing.assert_array_equal(a, b)
    soft = apply_plant({"pedestrian": {"stance_stiffness": 0.2, "max_force": 0.3}})
    moved = jax.device_get(simulate(SimParams(plant=soft), scenarios, sim).metrics)
    assert not np.allclose(base.peak_force, moved.peak_force)

    path = write_plant(tmp_path / "p.json", {"pedestrian": {"friction": 0.5},
                                             "loop": {"latency_steps": 6}})
    plant, loop = read_plants([path], PlantParams(), sim)
    assert float(plant.pedestrian.friction) == 0.5 and loop.latency_steps == 6
    cfg = tmp_path / "run.toml"
    cfg.write_text('[plant]\nfile = "p.json"\n')
    assert load_run_config(cfg).sim.latency_steps == 6
    cfg.write_text('[simulation]\nlatency_steps = 2\n[plant]\nfile = "p.json"\n')
    with pytest.raises(ConfigError, match="contradicts the plant's loop.latency_steps = 6"):
        load_run_config(cfg)
    with pytest.raises(ConfigError, match="plant.loop.latency_steps = 500"):
        apply_plant({"loop": {"latency_steps": 500}})
