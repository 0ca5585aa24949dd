"""Robust tuning over plants ([tune.plants]): the stacked plants, the vmapped objective and
its clipped gradient against single-plant runs, and the table's errors."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import head_on_scenarios
from jaxslide.config import ConfigError
from jaxslide.config.tune import tune_config_from_dict
from jaxslide.model.plant_file import read_plants, write_plant
from jaxslide.tune import gains as gain_map
from jaxslide.tune.gradient import clipped_gradient
from jaxslide.tune.objective import (eval_sim, evaluation_params, make_objective, plant_list,
                                     training_params, training_sim)

BASE = {"scenarios": {"count": 4, "seed": 1}, "simulation": {"horizon": 0.5, "substeps": 1},
        "tune": {"steps": 2, "eval_count": 4, "eval_every": 1, "checkpoint_every": 1}}


def _plant_files(tmp_path):
    a = write_plant(tmp_path / "a.json", {"servo": {"speed_bandwidth": 4.0},
                                          "contact": {"padding_stiffness": 4000.0}})
    b = write_plant(tmp_path / "b.json", {"servo": {"speed_bandwidth": 12.0},
                                          "pedestrian": {"stance_stiffness": 2.0}})
    return a, b


def _config(tmp_path, plants=None, objective=None):
    table = json.loads(json.dumps(BASE))
    if plants is not None:
        table["tune"]["plants"] = plants
    if objective is not None:
        table["objective"] = objective
    return tune_config_from_dict(table, tmp_path)


def _single(config, path):
    """``config`` without [tune.plants], with the plant file ``path`` as --plant."""
    plant, sim = read_plants([path], config.run.params.plant, config.run.sim)
    run = dataclasses.replace(config.run, params=config.run.params.replace(plant=plant), sim=sim)
    return dataclasses.replace(config, run=run, plants=None)


def _value(config, scenarios):
    f = jax.jit(make_objective(config, evaluation_params(config), eval_sim(config)))
    z = jnp.asarray(gain_map.to_unconstrained(config.run.params, config.settings.gains))
    value, (costs, _) = f(z, scenarios)
    return float(value), np.asarray(costs)


SCENARIOS = head_on_scenarios([0.75, 1.25], approach_time=0.1)


#: A jitted composition of the same functions against make_objective's: float rounding only.
COMPOSED_RTOL = 1e-6


def test_no_table_is_the_single_plant_objective(tmp_path):
    """Without [tune.plants] the objective is the single-plant one: the costs of the run's
    plant, composed here from simulate and the objective's own terms. (When the table was
    added, the objective, costs and clipped gradient were checked byte for byte against the
    code before it: commit 443abb1.)"""
    from jaxslide.simulate import simulate, start_distance
    from jaxslide.tune.objective import aggregate, scenario_costs, with_gains

    config = _config(tmp_path)
    assert config.plants is None and plant_list(config, config.run.params.plant) is None
    z = jnp.asarray(gain_map.to_unconstrained(config.run.params, config.settings.gains))
    params, sim = evaluation_params(config), eval_sim(config)
    value, (costs, _) = jax.jit(make_objective(config, params, sim))(z, SCENARIOS)

    @jax.jit
    def composed(z):
        p = with_gains(params, z, config.settings.gains)
        m = simulate(p, SCENARIOS, sim).metrics
        c = scenario_costs(config.objective, m, start_distance(p, SCENARIOS, sim))
        return aggregate(config.objective, c), c

    value0, costs0 = composed(z)
    assert costs.shape == (2,)
    np.testing.assert_allclose(np.asarray(costs), np.asarray(costs0), rtol=COMPOSED_RTOL)
    np.testing.assert_allclose(float(value), float(value0), rtol=COMPOSED_RTOL)
    g = jax.jit(clipped_gradient(config, training_params(config), sim))(z, SCENARIOS)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


def test_one_file_spread_zero_equals_that_file_as_plant(tmp_path):
    a, _ = _plant_files(tmp_path)
    config = _config(tmp_path, {"files": ["a.json"], "draws": 2, "spread": 0.0,
                                "fields": ["servo.speed_bandwidth"]})
    value, costs = _value(config, SCENARIOS)
    single, single_costs = _value(_single(config, a), SCENARIOS)
    assert costs.shape == (4,)
    np.testing.assert_allclose(costs, np.tile(single_costs, 2), rtol=1e-5, atol=1e-6)
    assert abs(value - single) <= 1e-5 * abs(single) + 1e-6


@pytest.mark.slow  # ~15 s: the forward-mode Jacobian of the vmapped simulation compiles
def test_clipped_gradient_over_plants_equals_the_single_plant_one(tmp_path):
    # Two identical plants (spread 0): the same rows twice, the same clipped gradient.
    a, _ = _plant_files(tmp_path)
    config = _config(tmp_path, {"files": ["a.json"], "draws": 2})
    config = dataclasses.replace(config, settings=dataclasses.replace(
        config.settings, gains=("force_limit", "max_contact_speed")))
    params = training_params(config)
    z = jnp.asarray(gain_map.to_unconstrained(config.run.params, config.settings.gains))
    one = _single(config, a)
    _, g = jax.jit(clipped_gradient(config, params, eval_sim(config)))(z, SCENARIOS)
    _, g1 = jax.jit(clipped_gradient(one, training_params(one), eval_sim(one)))(z, SCENARIOS)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g1), rtol=1e-4, atol=1e-6)


def test_mean_over_two_plants_is_the_average_and_cvar_takes_the_worst(tmp_path):
    a, b = _plant_files(tmp_path)
    plants = {"files": ["a.json", "b.json"]}
    config = _config(tmp_path, plants)
    assert config.plants.count == 2
    value, costs = _value(config, SCENARIOS)
    va, ca = _value(_single(config, a), SCENARIOS)
    vb, cb = _value(_single(config, b), SCENARIOS)
    assert abs(va - vb) > 1e-3  # the plants differ
    assert abs(value - (va + vb) / 2) <= 1e-5 * abs(value) + 1e-6
    np.testing.assert_allclose(costs, np.concatenate([ca, cb]), rtol=1e-5, atol=1e-6)
    # CVaR over plants × scenarios (2 × 2 rows): ⌈0.25 · 4⌉ = 1, the worst row.
    cvar = _config(tmp_path, {**plants, "risk": "cvar", "cvar_fraction": 0.25})
    worst, _ = _value(cvar, SCENARIOS)
    rows = np.concatenate([ca, cb])
    assert abs(worst - rows.max()) <= 1e-5 * abs(worst) + 1e-6
    assert worst >= max(va, vb) - 1e-6 and worst > value


def test_draws_perturb_the_listed_fields_within_range(tmp_path):
    _plant_files(tmp_path)
    config = _config(tmp_path, {"files": ["a.json", "b.json"], "draws": 3, "spread": 0.5,
                                "seed": 4, "fields": ["servo.speed_bandwidth",
                                                      "contact.padding_stiffness"]})
    plants = plant_list(config, config.run.params.plant)
    assert len(plants) == 6
    bw = [p.servo.speed_bandwidth for p in plants]
    assert all(2.0 <= v <= 6.0 for v in bw[:3]) and all(6.0 <= v <= 18.0 for v in bw[3:])
    assert len(set(bw)) == 6
    assert {p.pedestrian.stance_stiffness for p in plants[3:]} == {2.0}  # not listed
    again = plant_list(config, config.run.params.plant)
    assert [p.servo.speed_bandwidth for p in again] == bw  # seeded


def test_loop_latency_of_the_files(tmp_path):
    write_plant(tmp_path / "l1.json", {"servo": {"speed_bandwidth": 5.0},
                                       "loop": {"latency_steps": 1}})
    write_plant(tmp_path / "l6.json", {"servo": {"speed_bandwidth": 9.0},
                                       "loop": {"latency_steps": 6}})
    write_plant(tmp_path / "l1b.json", {"loop": {"latency_steps": 1}})
    config = _config(tmp_path, {"files": ["l1.json", "l1b.json"]})
    assert config.plants.latency_steps == 1 and eval_sim(config).latency_steps == 1
    with pytest.raises(ConfigError, match=r"tune.plants.files: the plant files' "
                                          r"loop.latency_steps disagree"):
        _config(tmp_path, {"files": ["l1.json", "l6.json"]})
    config = _config(tmp_path, {"files": ["l1.json", "l6.json"], "latency_steps": 3})
    assert eval_sim(config).latency_steps == 3


@pytest.mark.parametrize("plants, message", [
    ({}, r"tune.plants.files: expected a non-empty list of plant files"),
    ({"files": []}, r"tune.plants.files: expected a non-empty list"),
    ({"files": ["missing.json"]}, r"plant file not found: .*missing.json"),
    ({"files": ["a.json"], "draws": 0}, r"tune.plants.draws = 0 is outside the allowed "
                                        r"range \[1, 4096\]"),
    ({"files": ["a.json"], "spread": 1.5}, r"tune.plants.spread = 1.5 is outside the allowed "
                                           r"range \[0.0, 1.0\]"),
    ({"files": ["a.json"], "spread": 0.1}, r"tune.plants.spread = 0.1 perturbs nothing"),
    ({"files": ["a.json"], "fields": ["servo.speed"]},
     r"tune.plants.fields: 'servo.speed' is not a plant field"),
    ({"files": ["a.json"], "risk": "max"}, r"tune.plants.risk"),
    ({"files": ["a.json"], "cvar_fraction": 0.0}, r"tune.plants.cvar_fraction = 0.0 is "
                                                  r"outside the allowed range"),
    ({"files": ["a.json"], "drawz": 2}, r"tune.plants.*drawz"),
    ({"files": ["a.json"], "latency_steps": -1}, r"tune.plants.latency_steps = -1"),
])
def test_bad_tables_error_clearly(tmp_path, plants, message):
    _plant_files(tmp_path)
    with pytest.raises(ConfigError, match=message):
        _config(tmp_path, plants)


@pytest.mark.slow  # ~30 s: a two-step tuning run over two plants (screen, Adam, held-out)
def test_tune_run_over_plants_reports_them(tmp_path):
    from jaxslide.tune.tuner import tune

    _plant_files(tmp_path)
    table = json.loads(json.dumps(BASE))
    table["tune"].update({"plants": {"files": ["a.json", "b.json"], "draws": 1},
                          "screen": 2, "gains": ["force_limit", "max_contact_speed"]})
    config = tune_config_from_dict(table, tmp_path)
    report = tune(config, tmp_path / "out", progress=False, log=lambda *a: None)
    assert report["plants"]["count"] == 2 and report["plants"]["files"][1].endswith("b.json")
    per_plant = report["after"]["per_plant"]
    assert [r["draw"] for r in per_plant] == [0, 0]
    assert abs(np.mean([r["objective"] for r in per_plant])
               - report["after"]["objective"]) < 1e-4 * abs(report["after"]["objective"])
    assert sum(r["count"] for r in report["after"]["per_speed"]) == 2 * 4
    # Rollouts count every scenario on every plant: a screen of 1 + 2 gain sets, 2 steps.
    assert report["rollouts"] == (3 + 2) * 4 * 2
