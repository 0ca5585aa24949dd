"""Plant identification (jaxslide.identify.plant, issue 15 part 1): the parameter map, the
statistics against the project's metrics, the loss at a synthetic target, recovery of known
parameters, the Jacobian against central differences, the config boundary and the command."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.config.calibrate_plant import calibrate_plant_config_from_dict
from jaxslide.experiments.paper_speeds import paper_speed_scenarios
from jaxslide.identify import plant as ip
from jaxslide.identify import plant_run
from jaxslide.identify.plant_run import candidate_steps, fit_one, paper_params, plant_tables
from jaxslide.ranges import PLANT
from jaxslide.simulate import simulate
from jaxslide.tune.sensitivity.jacobian import as_float64
from jaxslide.validate import ConfigError

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_identify_plant")

#: The loss at the synthetic truth: 0 up to the float32 rounding of the two compiled paths
#: (the gradient's rematerialised rollout against the plain one) [σ²].
ZERO_LOSS_TOL = 1e-6
#: Round trip value → u → value, relative.
ROUND_TRIP_TOL = 1e-12
#: The fit must bring the parameters this close (unit coordinates) to the truth.
RECOVERY_TOL = 0.05
#: Forward-mode Jacobian against central differences, relative to the largest entry.
FD_TOL = 1e-3
#: Central-difference step in unit coordinates (float64).
FD_STEP = 1e-4
#: The exact settle transient equals the project's metric (a float32 sum of 5 ms samples:
#: far below one sample) [s].
TRANSIENT_TOL = 1e-4

TINY_NAMES = ("contact.padding_stiffness", "pedestrian.stance_stiffness")
TINY_TRUTH = np.array([0.5, 0.5])
#: The command test's config. The synthetic problem below is the same Problem (one
#: repetition per speed, 2.5 s, two substeps, latency 3), so the compilations (the module-level
#: jitted value-and-grad and Jacobian of plant_run, the simulation) are shared in a session.
TINY_CONFIG = {"repetitions": 1, "horizon": 2.5, "substeps": 2, "latencies": [3],
               "parameters": list(TINY_NAMES), "definitions": ["settle"], "starts": 1,
               "steps": 2, "exact_every": 1}


def test_parameter_map_round_trips_and_stays_in_ranges():
    rng = np.random.default_rng(0)
    for name, p in ip.PARAMETERS.items():
        assert p.low < p.nominal <= p.high or p.low <= p.nominal < p.high, name
        u = rng.uniform(0, 1, 64)
        v = np.asarray(ip.unit_to_value(p, u))
        assert np.all((v >= p.low * (1 - 1e-12)) & (v <= p.high * (1 + 1e-12))), name
        np.testing.assert_allclose(ip.value_to_unit(p, v), u, rtol=0, atol=ROUND_TRIP_TOL)
        z = rng.uniform(-10, 10, 64)  # any z maps inside the range
        v = np.asarray(ip.unit_to_value(p, ip.z_to_unit(z)))
        assert np.all((v >= p.low * (1 - 1e-6)) & (v <= p.high * (1 + 1e-6))), name
        np.testing.assert_allclose(ip.z_to_unit(ip.unit_to_z(u)), np.clip(
            u, ip.BOUND_MARGIN, 1 - ip.BOUND_MARGIN), atol=1e-6)  # z_to_unit: float32
        # plausible ⊂ allowed (the plant file's ranges)
        table, field = name.split(".")
        if name in ip.PEDESTRIAN_FIELDS:
            field = ip.PEDESTRIAN_FIELDS[name]
        lo, hi, _ = PLANT[table][field]
        assert lo <= p.low and p.high <= hi, name
    assert set(ip.PEDESTRIAN_FIELDS) <= set(ip.PARAMETERS)


def test_apply_values_sets_the_plant_and_its_pedestrian_factors():
    from jaxslide.model.scenarios import with_pedestrian_model

    scen = paper_speed_scenarios(1, 0)
    plant = paper_params().plant
    values = {"servo.speed_bandwidth": 7.0, "pedestrian.braced_force": 1.5,
              "pedestrian.friction": 2.0}
    new_plant, same = ip.apply_values(values, plant, scen)
    assert same is scen  # the rollout applies the factors
    assert float(new_plant.servo.speed_bandwidth) == 7.0
    assert new_plant.contact == plant.contact
    new_scen = with_pedestrian_model(new_plant.pedestrian, scen)
    np.testing.assert_allclose(new_scen.ped_max_force, 1.5 * np.asarray(scen.ped_max_force))
    np.testing.assert_allclose(new_scen.friction, 2.0 * np.asarray(scen.friction))
    np.testing.assert_array_equal(new_scen.ped_stance_stiffness, scen.ped_stance_stiffness)


def test_config_errors_name_the_field():
    cases = [({"repetitons": 3}, "repetitons"),
             ({"repetitions": 0}, "calibrate_plant.repetitions"),
             ({"latencies": [1, 99]}, "latencies[1]"),
             ({"latencies": [3, 3]}, "latencies"),
             ({"parameters": ["servo.nope"]}, "servo.nope"),
             ({"parameters": ["sensor.lag"]}, "estimator = 'ideal'"),
             ({"definitions": ["settle"], "primary": "return"}, "calibrate_plant.primary"),
             ({"targets": {"peak_fraction": 2.0}}, "calibrate_plant.targets.peak_fraction"),
             ({"targets": {"low_speeds": [0.6]}}, "calibrate_plant.targets.low_speeds"),
             ({"statistics": {"band": -1.0}}, "calibrate_plant.statistics.band"),
             ({"statistics": {"bandd": 1.0}}, "bandd"),
             ({"estimator": "lstm"}, "calibrate_plant.estimator")]
    for table, field in cases:
        with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
            calibrate_plant_config_from_dict(table)
    cfg = calibrate_plant_config_from_dict({"parameters": ["sensor.lag"], "estimator": "raw"})
    assert cfg.parameters == ("sensor.lag",)


@pytest.fixture(scope="module")
def tiny():
    """Four scenarios (one per speed), a short horizon: the synthetic problem."""
    params = paper_params()
    scenarios = paper_speed_scenarios(1, 0)
    problem = plant_run.problem_for(calibrate_plant_config_from_dict(TINY_CONFIG), 3)
    stats = ip.simulate_statistics(problem, jnp.asarray(TINY_TRUTH), params, scenarios)
    p = ip.pooled(stats, problem.design, "settle")
    paper = ip.paper_targets()
    # The simulator's own statistics at the truth as targets, with the paper's σ; the
    # one-sided targets inactive.
    targets = dataclasses.replace(
        paper, mean=p["mean"], std=p["std"], transient_low=p["transient_low"],
        transient_high=p["transient_high"], peak_fraction=jnp.asarray(0.0),
        recovery_time=jnp.asarray(100.0))
    return params, scenarios, problem, targets


def test_exact_settle_transient_is_the_projects_metric(tiny):
    params, scenarios, problem, _ = tiny
    result = simulate(params, scenarios, problem.sim)
    f = np.asarray(ip.arc_force(result.trajectory, smooth=False))
    g = params.controller.sliding
    for i in range(f.shape[0]):
        ex = ip.exact_statistics(f[i], float(g.force_limit), float(g.activation_force), 0.005,
                                 ip.StatisticsConfig())
        assert abs(ex["transient_settle"] - float(result.metrics.transient_time[i])) < TRANSIENT_TOL
        np.testing.assert_allclose(ex["mean_settle"], float(result.metrics.mean_force[i]),
                                   rtol=1e-4)


@pytest.mark.slow
def test_loss_is_zero_at_truth_and_fit_recovers_it(tiny):
    params, scenarios, problem, targets = tiny
    weight = jnp.asarray([1.0, 0.0])  # the settle definition the targets came from
    def vg(z, w):
        return plant_run._VALUE_AND_GRAD(problem, z, params, scenarios, targets, w)
    value, _ = vg(jnp.asarray(ip.unit_to_z(TINY_TRUTH)), weight)
    assert float(value) < ZERO_LOSS_TOL
    start = np.array([0.3, 0.7])
    assert float(vg(jnp.asarray(ip.unit_to_z(start)), weight)[0]) > 0.1
    cfg = calibrate_plant_config_from_dict(dict(TINY_CONFIG, steps=40, learning_rate=0.05))
    (z, _), history, path = fit_one(vg, ip.unit_to_z(start), weight, cfg)
    assert len(history) == len(path) == 41 and history[-1] == pytest.approx(
        float(vg(jnp.asarray(path[-1]), weight)[0]))
    u = np.asarray(ip.z_to_unit(jnp.asarray(z)))
    np.testing.assert_allclose(u, TINY_TRUTH, atol=RECOVERY_TOL)


def test_jacobian_matches_central_differences(tiny):
    params, scenarios, problem, targets = tiny
    u0 = np.array([0.4, 0.6])
    with jax.enable_x64(True):
        p64, s64, t64 = as_float64(params), as_float64(scenarios), as_float64(targets)
        jac = np.asarray(plant_run._JACOBIAN(problem, jnp.asarray(u0, jnp.float64), p64, s64,
                                             t64, definition="settle"))
        res = jax.jit(lambda v: ip.residuals(problem, v, p64, s64, t64)[0])
        fd = np.stack([(np.asarray(res(jnp.asarray(u0 + FD_STEP * e)))
                        - np.asarray(res(jnp.asarray(u0 - FD_STEP * e)))) / (2 * FD_STEP)
                       for e in np.eye(len(u0))], 1)
    assert np.abs(jac).max() > 0.1  # the residuals depend on the parameters
    np.testing.assert_allclose(jac, fd, atol=FD_TOL * np.abs(jac).max())


def test_identifiability_of_a_known_jacobian():
    # Residual 0 pins parameter a (unit std 1/10); b only enters through a + b: the
    # direction (1, -1) is unconstrained, so the Jacobian is rank-deficient.
    jac = np.array([[10.0, 0.0], [3.0, 3.0], [0.0, 0.0]])
    out = ip.identifiability(jac, np.array([0.5, 0.5]), ("servo.speed_bandwidth",
                                                         "pedestrian.friction"))
    sv = np.linalg.svd(jac, compute_uv=False)
    np.testing.assert_allclose(out["singular_values"], sv)
    cov = np.linalg.inv(jac.T @ jac)
    np.testing.assert_allclose(out["parameters"]["servo.speed_bandwidth"]["std_u"],
                               np.sqrt(cov[0, 0]))
    deficient = ip.identifiability(np.array([[1.0, 1.0], [2.0, 2.0]]), np.array([0.5, 0.5]),
                                   ("servo.speed_bandwidth", "pedestrian.friction"))
    assert deficient["rank_deficient"]
    assert not any(p["pinned"] for p in deficient["parameters"].values())


def test_selection_ranks_by_exact_loss_and_falls_back():
    cands = [{"soft_loss": 1.0, "exact_loss": {"settle": 80.0, "return": 5.0}},  # knife edge
             {"soft_loss": 6.0, "exact_loss": {"settle": 7.0, "return": 9.0}},
             {"soft_loss": 9.0, "exact_loss": {"settle": float("nan"), "return": 1.0}}]
    sel = ip.select_best(cands, "settle", reference_loss=12.0)
    assert sel["candidate"] is cands[1] and not sel["fallback"]
    assert ip.select_best(cands, "return")["candidate"] is cands[2]
    worse = ip.select_best(cands, "settle", reference_loss=6.5)
    assert worse["fallback"] and "6.5" in worse["reason"]
    assert candidate_steps([5, 4, 3, 1, 2, 6, 7], 3) == [0, 3, 6]
    assert candidate_steps([5, 4, 3, 9, 1, 6, 7, 8], 3) == [0, 3, 4, 6, 7]


def test_peak_summary_and_pedestrian_factors():
    peaks = np.array([100.0, 200.0, 300.0] * 4) + np.repeat([0.0, 1.0, 2.0, 3.0], 3)
    out = ip.peak_summary(peaks, 3)
    assert list(out) == ["0.5", "0.75", "1.0", "1.25"]
    assert out["0.75"] == {"min": 101.0, "median": 201.0, "mean": 201.0, "max": 301.0,
                           "above_150": pytest.approx(2 / 3)}
    t = plant_tables({"pedestrian.friction": 1.5, "servo.speed_bandwidth": 9.0}, 6)
    assert t == {"pedestrian": {"stance_stiffness": 1.0, "stance_damping": 1.0,
                                "max_force": 1.0, "body_stiffness": 1.0, "friction": 1.5},
                 "servo": {"speed_bandwidth": 9.0}, "loop": {"latency_steps": 6}}


@pytest.mark.slow
def test_command_writes_its_files(tmp_path, capsys):
    from jaxslide.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text("\n".join(f"{k} = {json.dumps(v)}" for k, v in TINY_CONFIG.items()))
    out = tmp_path / "out"
    assert main(["calibrate", "plant", "--config", str(cfg), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "peak arc force" in printed and "hand-set" in printed
    for name in ("plant.json", "plant_settle.json", "fit.json", "fit.png", "residuals.png",
                 "checkpoint.npz"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "fit.json").read_text())
    assert set(doc["definitions"]) == {"settle"}
    res = doc["definitions"]["settle"]
    # the start (= the hand-set plant at the default latency 3), 2 steps, the end: all scored
    (start,) = doc["starts"]
    assert [c["step"] for c in doc["fits"][0]["candidates"]] == [0, 1, 2]
    assert set(start["end"]) == {"step", "soft_loss", "exact_loss"}
    # the selected point is the lowest exact loss seen, never worse than the hand-set plant
    seen = [c["exact_loss"]["settle"] for c in doc["fits"][0]["candidates"]]
    assert res["loss_exact"] == pytest.approx(min(min(seen), res["hand_set_loss_exact"]),
                                              rel=1e-5)
    assert res["loss_exact"] <= res["hand_set_loss_exact"] * (1 + 1e-5)
    assert set(res["peaks"]) == set(doc["hand_set"]["peaks"]) == {"0.5", "0.75", "1.0", "1.25"}
    plant = json.loads((out / "plant.json").read_text())
    assert set(plant["plant"]) == {"contact", "pedestrian", "loop"}
    assert plant["plant"]["loop"] == {"latency_steps": 3}
    assert plant["plant"]["pedestrian"]["friction"] == 1.0  # not identified
    assert plant["plant"]["pedestrian"]["stance_stiffness"] == pytest.approx(
        res["best"]["values"]["pedestrian.stance_stiffness"])
    from jaxslide.model.plant_file import read_plants
    from jaxslide.simulate import SimConfig
    loaded, loop = read_plants([out / "plant.json"], sim=SimConfig(latency_steps=1))
    assert loop.latency_steps == 3  # what --plant applies
    assert float(loaded.pedestrian.stance_stiffness) == pytest.approx(
        res["best"]["values"]["pedestrian.stance_stiffness"])
    meta = plant["meta"]
    assert meta["loss_exact"] == res["loss_exact"] and meta["fallback"] == res["fallback"]
    # --resume finds every fit done and rewrites the same result
    assert main(["calibrate", "plant", "--config", str(cfg), "--out", str(out),
                 "--resume"]) == 0
    assert json.loads((out / "fit.json").read_text())["fits"] == doc["fits"]
