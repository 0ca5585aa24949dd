"""The planner's own parameters in the tunable set (``planner.<field>``): their tuning ranges,
the bounded map, the objective's gradient through them against central differences on crowd
scenarios, the sensitivity study's derivative against finite differences, and a tuning run
that writes planner.json and renders with it."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.config import tune_config_from_dict
from jaxslide.control import modulated_ds, velocity_obstacle
from jaxslide.model.scenarios import generate_scenarios
from jaxslide.render import load_run
from jaxslide.simulate import SimConfig, SimParams
from jaxslide.stages import PLANNERS
from jaxslide.tune import gains as gain_map
from jaxslide.tune import sensitivity as sens
from jaxslide.tune import tuner
from jaxslide.tune.objective import make_objective, training_params, training_sim

#: Central differences in float64 against jax.grad of the objective (smooth mode): the
#: relative error allowed, and the step in z.
FD_RTOL = 2e-3
FD_STEP = 1e-4
#: A planner parameter's derivative counts as informative above this (objective units per z).
INFORMATIVE = 1e-4

#: Crowd scenarios where the modulated DS meets visible walkers within the horizon (a few
#: metres into the run: the crossers and the walking target are on the path).
CROWD = {"family": "crowd", "count": 2, "seed": 2, "speeds": [0.65],
         "contact_distance_range": [1.6, 1.8], "attractor_distance": 7.0,
         "adversary_fraction": 0.0, "crowd_size": 2}
MDS_TUNE = {"scenarios": CROWD, "simulation": {"horizon": 3.0, "planner": "modulated_ds"},
            "tune": {"gains": ["force_limit", "planner.safety_margin", "planner.reactivity"],
                     "steps": 1, "eval_count": 2, "eval_every": 1, "checkpoint_every": 1}}


def test_tunable_ranges_lie_inside_the_allowed_ranges():
    allowed = {"modulated_ds": {k: (r.lo, r.hi) for k, r in modulated_ds.RANGES.items()},
               "vo_assist": velocity_obstacle.RANGES,
               "linear_ds": {"gain": (0.0, np.inf), "lookahead": (0.0, np.inf)}}
    for name, stage in PLANNERS.items():
        assert stage.tunable, name
        default = stage.params_type()
        for field, p in stage.tunable.items():
            lo, hi = allowed[name][field]
            assert lo <= p.lo < p.hi <= hi, (name, field)
            assert not p.log or p.lo > 0, (name, field)
            assert p.lo <= float(getattr(default, field)) <= p.hi, (name, field)


def test_the_map_round_trips_planner_parameters():
    params = SimParams(planner=modulated_ds.ModulatedDS(safety_margin=0.3, reactivity=2.0))
    names = ("virtual_mass", "planner.safety_margin", "planner.reactivity")
    z = jnp.asarray(gain_map.to_unconstrained(params, names))
    back = gain_map.apply_unconstrained(z, params, names)
    assert abs(float(back.planner.safety_margin) - 0.3) < 1e-5
    assert abs(float(back.planner.reactivity) - 2.0) < 1e-5
    assert abs(float(back.controller.sliding.virtual_mass) - 2.0) < 1e-5
    values = gain_map.tuned_values(z, params, names)
    assert values["planner.cutoff_distance"] == 3.0  # every planner field is recorded
    for extreme in (-50.0, 50.0):  # any z gives a value inside the tuning range
        p = gain_map.apply_unconstrained(jnp.full(3, extreme), params, names)
        for n in names[1:]:
            lo, hi = gain_map.param_range(n, "modulated_ds")
            assert lo - 1e-6 <= float(getattr(p.planner, gain_map.planner_field(n))) <= hi + 1e-6
    with pytest.raises(ValueError, match="cannot be tuned with planner 'vo_assist'"):
        gain_map.check_tuned(["planner.safety_margin"], "vo_assist")
    with pytest.raises(ValueError, match="planner parameters; use apply_unconstrained"):
        gain_map.from_unconstrained(z, params.controller.sliding, names)


def _float64(tree):
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, jnp.float64) if isinstance(x, float) or (
            hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)) else x, tree)


@pytest.mark.slow
def test_objective_gradient_through_planner_parameters_matches_central_differences():
    """d objective / d z of the modulated DS's safety margin and reactivity (and F_n) on
    crowd scenarios, smooth mode, float64: finite, informative, and equal to central
    differences."""
    with jax.enable_x64(True):
        config = tune_config_from_dict(MDS_TUNE)
        scenarios = _float64(generate_scenarios(config.run.scenarios))
        params = _float64(training_params(config))
        f = jax.jit(lambda z: make_objective(config, params, training_sim(config))(
            z, scenarios)[0])
        names = config.settings.gains
        z = jnp.asarray(gain_map.to_unconstrained(params, names))
        g = np.asarray(jax.grad(f)(z))
        assert np.all(np.isfinite(g))
        for i, name in enumerate(names):
            e = np.zeros_like(g)
            e[i] = FD_STEP
            fd = (float(f(z + e)) - float(f(z - e))) / (2 * FD_STEP)
            if gain_map.is_planner_name(name):
                assert abs(g[i]) > INFORMATIVE, (name, g[i])
            assert abs(fd - g[i]) <= FD_RTOL * max(abs(fd), abs(g[i])) + 1e-6, (name, fd, g[i])


@pytest.mark.slow
def test_sensitivity_to_planner_parameters_matches_finite_differences():
    names = ("force_limit", "planner.safety_margin", "planner.reactivity")
    with pytest.raises(ValueError, match="unknown gain"):
        sens.check_gains(names)  # the linear DS has no safety margin
    with jax.enable_x64(True):
        config = SimConfig(horizon=3.0, planner="modulated_ds")
        scenarios = _float64(generate_scenarios(tune_config_from_dict(MDS_TUNE).run.scenarios))
        params = _float64(SimParams(planner=modulated_ds.ModulatedDS()))
        params = params.replace(controller=params.controller.replace(mode="smooth"))
        s = sens.sensitivities(params, scenarios, config, names)
        fd = sens.finite_differences(params, scenarios, config, names)
    k = list(s.metric_names).index("lateral_deviation")
    jac = np.asarray(s.jacobian)[:, k, 1:]
    assert np.max(np.abs(jac)) > INFORMATIVE  # the margin moves the path
    np.testing.assert_allclose(jac, fd[:, k, 1:], rtol=FD_RTOL, atol=1e-6)


@pytest.mark.slow
def test_a_tuning_run_writes_planner_json_and_renders_with_it(tmp_path):
    config = dataclasses.replace(tune_config_from_dict(MDS_TUNE), source=MDS_TUNE)
    report = tuner.tune(config, tmp_path, progress=False, log=lambda *_: None)
    gains = json.loads((tmp_path / "gains.json").read_text())
    assert not any(k.startswith("planner.") for k in gains)  # what the robot's export reads
    planner = json.loads((tmp_path / tuner.PLANNER_FILE).read_text())
    assert planner["planner"] == "modulated_ds"
    assert planner["params"]["safety_margin"] == report["gains_after"]["planner.safety_margin"]
    assert set(planner["params"]) == {"gain", "lookahead", "safety_margin", "reactivity",
                                      "clearance", "cutoff_distance"}
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    # The source's config, the tuned gains and the tuned planner: what render re-simulates.
    planner["params"]["safety_margin"] = 0.42
    (tmp_path / tuner.PLANNER_FILE).write_text(json.dumps(planner))
    run = load_run(tmp_path).run
    assert abs(float(run.params.planner.safety_margin) - 0.42) < 1e-9
    planner["params"]["safety_margin"] = 7.0
    (tmp_path / tuner.PLANNER_FILE).write_text(json.dumps(planner))
    with pytest.raises(ValueError, match="safety_margin"):
        load_run(tmp_path)
