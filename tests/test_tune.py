"""The tuner: gain reparametrisation, the objective, gradients through the loop (central
differences), the optax and CMA-ES runs, checkpoints and resume, config errors, the CLI."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import head_on_scenarios
from jaxslide.cli import main
from jaxslide.config import ConfigError, TuneSettings, tune_config_from_dict
from jaxslide.control.sliding_ds import GAIN_RANGES, SlidingDSGains
from jaxslide.metrics import METRIC_NAMES, Metrics
from jaxslide.model.scenarios import generate_scenarios
from jaxslide.simulate import simulate
from jaxslide.tune import gains as gain_map
from jaxslide.tune import optimizers, streams, tuner
from jaxslide.tune.gradient import clipped_gradient
from jaxslide.tune.objective import (RENAMED_TERMS, TERMS, Objective, ObjectiveWeights,
                                     aggregate, check_term_names, eval_sim, evaluation_params,
                                     make_objective, objective_terms, scenario_costs,
                                     training_params, training_sim)
from jaxslide.tune.screen import screen_start

#: Central differences in float64 against jax.grad of the objective (smooth mode).
FD_RTOL = 2e-3
FD_STEP = 1e-4
TINY = {"scenarios": {"count": 6, "seed": 1}, "simulation": {"horizon": 1.5},
        "tune": {"steps": 3, "eval_count": 6, "eval_every": 1, "checkpoint_every": 1,
                 "learning_rate": 0.2}}


def test_reparametrisation_stays_in_range_and_round_trips():
    names = gain_map.TUNABLE
    base = SlidingDSGains()
    z = gain_map.to_unconstrained(base, names)
    back = gain_map.from_unconstrained(jnp.asarray(z), base, names)
    for n in names:
        lo, hi = (float(b) for b in gain_map.bounds(n, base.activation_force))
        v, margin = float(getattr(base, n)), gain_map.BOUND_MARGIN
        if n in gain_map.LOG_SCALED:  # g = lo (hi / lo)^u
            u = np.clip(np.log(v / lo) / np.log(hi / lo), margin, 1 - margin)
            expected = lo * (hi / lo) ** u
        else:
            expected = np.clip(v, lo + margin * (hi - lo), hi - margin * (hi - lo))
        assert abs(float(getattr(back, n)) - expected) < 1e-4 * (hi - lo), n
    # With margin 0 a gain on its bound maps to it exactly (the tuner's start stays inside).
    corner = base.replace(virtual_mass=0.2, normal_damping=0.0, force_limit=20.0,
                          max_contact_speed=1.0)
    tuned = gain_map.DEFAULT_TUNED
    exact = gain_map.from_unconstrained(
        jnp.asarray(gain_map.to_unconstrained(corner, tuned, margin=0.0)), base, tuned)
    inside = gain_map.from_unconstrained(
        jnp.asarray(gain_map.to_unconstrained(corner, tuned)), base, tuned)
    for n in tuned:
        assert abs(float(getattr(exact, n)) - float(getattr(corner, n))) < 1e-5, n
        assert float(getattr(inside, n)) != float(getattr(corner, n)), n
    # The virtual mass is log-scaled: the paper's M = 2 kg is the middle of [0.2, 20] kg.
    assert abs(float(gain_map.unit(z[names.index("virtual_mass")])) - 0.5) < 1e-9
    assert abs(float(gain_map.from_unconstrained(
        jnp.zeros(1), base, ("virtual_mass",)).virtual_mass) - 2.0) < 1e-4
    for extreme in (-60.0, 60.0):
        for tuned in (names, gain_map.DEFAULT_TUNED):
            g = gain_map.from_unconstrained(jnp.full(len(tuned), extreme), base, tuned)
            for n in names:
                lo, hi = GAIN_RANGES[n]
                assert lo <= float(getattr(g, n)) <= hi, (n, extreme)
            assert float(g.release_force) <= float(g.activation_force)
            # The force limit stays above the activation force.
            assert float(g.force_limit) >= float(g.activation_force) + gain_map.FORCE_MARGIN - 1e-4
    jac = jax.jacfwd(lambda z: jnp.stack([getattr(gain_map.from_unconstrained(
        z, base, names), n) for n in names]))(jnp.asarray(z))
    assert np.all(np.isfinite(np.asarray(jac))) and np.all(np.diag(np.asarray(jac)) > 0)
    with pytest.raises(ValueError, match=r"lists \['virtual_mass'\] more than once"):
        gain_map.check_tuned(["virtual_mass", "virtual_mass"])
    with pytest.raises(ValueError,
                       match=r"\['release_force'\] cannot be tuned with planner 'linear_ds'"):
        gain_map.check_tuned(["release_force"])


def _metrics(**values):
    n = 4
    fields = {k: jnp.zeros(n) for k in METRIC_NAMES}
    fields.update({k: jnp.asarray(v, jnp.float32) for k, v in values.items()})
    return Metrics(**fields)


def test_objective_terms_by_hand_and_cvar():
    m = _metrics(soft_time_above_quasi_static=[0.5, 0, 0, 0],
                 impulse_above_quasi_static=[10.0, 0, 0, 0], impulse_above_transient=[5.0, 0, 0, 0],
                 peak_force=[260.0, 130.0, 0, 0], soft_force_rms=[5.0, 0, 0, 0],
                 soft_out_of_band_time=[0, 2.0, 0, 0],
                 progress=[4.0, 2.0, 0, 4.0], soft_frozen_time=[0, 0, 3.0, 0],
                 hull_impulse=[0, 0, 0, 5.0], bystander_impulse=[0, 0, 0, 5.0],
                 smooth_force_error=[3.0, 0, 0, 0], smooth_std_force=[4.0, 0, 0, 0],
                 smooth_sliding_time_above_quasi_static=[0, 0.25, 0, 0])
    terms = {k: np.asarray(v) for k, v in objective_terms(m, 4.0).items()}
    assert set(terms) == set(TERMS)
    np.testing.assert_allclose(terms["time_above_limit"], [0.5, 0, 0, 0])
    np.testing.assert_allclose(terms["impulse_above_limit"], [1.5, 0, 0, 0])
    np.testing.assert_allclose(terms["peak_force"], [1.0, 0.5, 0, 0])
    np.testing.assert_allclose(terms["force_tracking"][0], np.sqrt(25 + 1) / 20, rtol=1e-6)
    np.testing.assert_allclose(terms["out_of_band_time"], [0, 2.0, 0, 0])
    np.testing.assert_allclose(terms["progress"], [0, 0.5, 1.0, 0])
    np.testing.assert_allclose(terms["frozen_time"], [0, 0, 3.0, 0])
    np.testing.assert_allclose(terms["hull_and_bystander_impulse"], [0, 0, 0, 1.0])
    np.testing.assert_allclose(terms["sliding_force_rms"][0], np.sqrt(9 + 16 + 1) / 20,
                               rtol=1e-6)
    np.testing.assert_allclose(terms["sliding_time_above_limit"], [0, 0.25, 0, 0])
    only_sliding = Objective(ObjectiveWeights(
        **{k: 0.0 for k in TERMS if k != "sliding_time_above_limit"},
        sliding_time_above_limit=2.0))
    np.testing.assert_allclose(np.asarray(scenario_costs(only_sliding, m, 4.0)), [0, 0.5, 0, 0])
    only_progress = Objective(ObjectiveWeights(**{k: 0.0 for k in TERMS if k != "progress"}))
    costs = np.asarray(scenario_costs(only_progress, m, 4.0))
    np.testing.assert_allclose(costs, 5.0 * terms["progress"])
    c = jnp.asarray([1.0, 5.0, 2.0, 9.0, 3.0, 0.0, 4.0, 8.0, 7.0, 6.0])
    assert float(aggregate(Objective(), c)) == pytest.approx(4.5)
    assert float(aggregate(Objective(risk="cvar", cvar_fraction=0.2), c)) == pytest.approx(8.5)
    assert float(aggregate(Objective(risk="cvar", cvar_fraction=0.01), c)) == pytest.approx(9.0)
    with pytest.raises(ValueError, match="risk"):
        Objective(risk="max")


def test_objective_gradient_matches_central_differences():
    """d objective / d z through the whole loop (smooth mode, float64), every tuned gain
    informative (non-zero) at the paper's gains, on head-on collisions."""
    with jax.enable_x64(True):
        config = tune_config_from_dict({"simulation": {"horizon": 2.0}})
        scenarios = jax.tree_util.tree_map(
            lambda x: jnp.asarray(x, jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x,
            head_on_scenarios([0.75, 1.0], approach_time=0.3))
        params = training_params(config)
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), params)
        f = jax.jit(lambda z: make_objective(config, params, training_sim(config))(
            z, scenarios)[0])
        z = jnp.asarray(gain_map.to_unconstrained(SlidingDSGains(), config.settings.gains))
        g = np.asarray(jax.grad(f)(z))
        assert np.all(np.isfinite(g))
        for name, fd, gi in zip(config.settings.gains, _central_differences(f, z), g):
            assert abs(gi) > 1e-4, name
            assert abs(fd - gi) <= FD_RTOL * max(abs(fd), abs(gi)) + 1e-6, (name, fd, gi)


def _central_differences(f, z) -> np.ndarray:
    """(len(z),) central differences of the scalar f at z, step FD_STEP in each entry."""
    steps = FD_STEP * np.eye(z.size)
    return np.array([(float(f(z + e)) - float(f(z - e))) / (2 * FD_STEP) for e in steps])


#: The gains tuned on the default plant (M 0.2 kg, λ_n 8, F_n 20 N, ξ_max 1 m/s): they exceed
#: 130 N while sliding in about 5 % of default collisions (README, "Safety evidence").
LIGHT_GAINS = {"virtual_mass": 0.2, "normal_damping": 8.0, "force_limit": 20.0,
               "max_contact_speed": 1.0}


def test_sliding_time_above_limit_gradient_matches_central_differences():
    """The sliding-phase exceedance term alone, in float64 smooth mode, on the default
    scenario of 64 whose sliding phase is longest above 130 N: the term is not negligible
    there, and its gradient with respect to every tuned gain equals central differences."""
    weights = {k: 0.0 for k in TERMS} | {"sliding_time_above_limit": 1.0}
    with jax.enable_x64(True):
        config = tune_config_from_dict({"simulation": {"horizon": 3.0},
                                        "controller": {"gains": LIGHT_GAINS},
                                        "objective": {"weights": weights}})
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64),
                                        training_params(config))
        draw = _float64(generate_scenarios(dataclasses.replace(
            config.run.scenarios, count=64, seed=3)))
        above = np.asarray(simulate(params, draw, training_sim(config))
                           .metrics.smooth_sliding_time_above_quasi_static)
        worst = int(np.argmax(above))
        assert above[worst] > 0.02, above[worst]  # [s]: some sliding above 130 N to differentiate
        scenario = jax.tree_util.tree_map(lambda x: x[worst:worst + 1], draw)
        f = jax.jit(lambda z: make_objective(config, params, training_sim(config))(
            z, scenario)[0])
        z = jnp.asarray(gain_map.to_unconstrained(params, config.settings.gains))
        # The same run, up to z's round trip: M = 0.2 kg and ξ_max = 1 m/s are ends of their
        # ranges, which z reaches only BOUND_MARGIN inside.
        assert float(f(z)) == pytest.approx(above[worst], rel=1e-2)
        g = np.asarray(jax.grad(f)(z))
        assert np.all(np.isfinite(g))
        for name, fd, gi in zip(config.settings.gains, _central_differences(f, z), g):
            assert abs(fd - gi) <= FD_RTOL * max(abs(fd), abs(gi)) + 1e-9, (name, fd, gi)
        assert np.max(np.abs(g)) > 1e-3, g  # informative: the term moves with the gains


def _float64(tree):
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x,
        tree)


@pytest.mark.parametrize("risk", ["mean", "cvar"])
@pytest.mark.slow
def test_clipped_gradient_against_reverse_mode_and_a_numpy_twin(risk):
    """Unclipped (quantile 1), the forward-mode per-scenario gradient is the objective's
    reverse-mode gradient; clipped, it is the NumPy clip-and-average of per-scenario central
    differences of the costs."""
    with jax.enable_x64(True):
        # 1 s: contact at 0.3 s, the impact and 0.5 s of sliding at every speed.
        table = {"simulation": {"horizon": 1.0}, "objective": {"risk": risk,
                                                               "cvar_fraction": 0.5}}
        scenarios = _float64(head_on_scenarios([0.5, 0.75, 1.0, 1.25], approach_time=0.3))
        z = jnp.asarray(gain_map.to_unconstrained(SlidingDSGains(), gain_map.DEFAULT_TUNED))
        unclipped = tune_config_from_dict({**table, "tune": {"scenario_clip": 1.0}})
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64),
                                        training_params(unclipped))
        sim = eval_sim(unclipped)
        value, g = jax.jit(clipped_gradient(unclipped, params, sim))(z, scenarios)
        f = make_objective(unclipped, params, training_sim(unclipped))
        ref_value, ref = jax.value_and_grad(lambda z: f(z, scenarios)[0])(z)
        np.testing.assert_allclose(float(value), float(ref_value), rtol=1e-9)
        np.testing.assert_allclose(np.asarray(g), np.asarray(ref), rtol=FD_RTOL, atol=1e-9)

        quantile = 0.5
        clipped = tune_config_from_dict({**table, "tune": {"scenario_clip": quantile}})
        _, g = jax.jit(clipped_gradient(clipped, params, sim))(z, scenarios)
        costs = jax.jit(lambda z: f(z, scenarios)[1][0])
        jac = np.stack([(np.asarray(costs(z + e)) - np.asarray(costs(z - e))) / (2 * FD_STEP)
                        for e in FD_STEP * np.eye(z.shape[0])], axis=1)  # (N, G)
        c = np.asarray(costs(z))
        if risk == "mean":
            weights = np.full(c.shape, 1.0 / c.size)
        else:  # the worst half
            weights = np.where(c >= np.sort(c)[-2], 0.5, 0.0)
        share = c.size * weights[:, None] * jac
        norm = np.linalg.norm(share, axis=1)
        limit = np.quantile(norm[weights > 0], quantile)
        twin = (share * np.minimum(1.0, limit / np.maximum(norm, 1e-30))[:, None]).mean(0)
        assert np.any(norm > limit * (1 + 1e-6))  # the clip is active
        np.testing.assert_allclose(np.asarray(g), twin, rtol=FD_RTOL, atol=1e-9)


def test_force_tracking_is_continuous_where_zero_force_enters_the_band():
    """At F_n = band (20 N) the settle-based sliding statistics jump (zero force enters the
    band, so separations count as settled); the soft RMS that the objective uses does not."""
    config = tune_config_from_dict({"simulation": {"horizon": 4.0},
                                          "scenarios": {"count": 48, "seed": 3}})
    scenarios = streams.held_out(config)
    params = evaluation_params(config)

    @jax.jit
    def metrics(force_limit):
        sliding = params.controller.sliding.replace(force_limit=force_limit)
        p = params.replace(controller=params.controller.replace(sliding=sliding))
        return simulate(p, scenarios, eval_sim(config)).metrics

    below, above = metrics(jnp.float32(19.99)), metrics(jnp.float32(20.01))
    old = lambda m: np.mean(np.sqrt(np.asarray(m.force_error) ** 2
                                    + np.asarray(m.std_force) ** 2))
    soft = lambda m: np.mean(np.asarray(m.soft_force_rms))
    assert abs(old(above) - old(below)) > 1.0  # [N]: the jump this guards against
    assert abs(soft(above) - soft(below)) < 0.05


def test_stalled_by_hand():
    def curves(*held):
        return [{"held_out_objective": h} for h in held] + [{"held_out_objective": None}]

    s = TuneSettings(patience=2, tolerance=0.01)
    assert not tuner.stalled(curves(10.0, 9.0), s)  # too few evaluations
    assert not tuner.stalled(curves(10.0, 9.0, 8.0), s)
    assert tuner.stalled(curves(10.0, 9.95, 9.92), s)  # < 1 % in the last two
    assert not tuner.stalled(curves(10.0, 9.95, 9.89), s)
    assert not tuner.stalled(curves(10.0, 9.95, 9.92), TuneSettings(patience=0))


def test_tune_stops_once_converged(tmp_path):
    config = tune_config_from_dict(
        {**TINY, "tune": {**TINY["tune"], "steps": 5, "patience": 1, "tolerance": 1.0}})
    report = tuner.tune(config, tmp_path, progress=False, log=lambda *_: None)
    assert report["converged"] and report["steps"] == 1 and report["rollouts"] == 6
    curves = json.loads((tmp_path / "curves.json").read_text())
    assert [c["step"] for c in curves] == [0, 1]


def test_screen_start_picks_the_best_candidate():
    config = tune_config_from_dict({**TINY, "tune": {**TINY["tune"], "screen": 3}})
    z0 = jnp.asarray(gain_map.to_unconstrained(SlidingDSGains(), config.settings.gains))
    f = make_objective(config, training_params(config), training_sim(config))
    population_value = jax.jit(jax.vmap(lambda z, sc: f(z, sc)[0], (0, None)))
    z, candidates, values = screen_start(config, z0, population_value)
    assert candidates.shape == (4, 4) and values.shape == (4,)
    np.testing.assert_array_equal(np.asarray(candidates[0]), np.asarray(z0))
    np.testing.assert_array_equal(np.asarray(z), np.asarray(candidates[np.argmin(values)]))
    batch = streams.screening_batch(config)
    for c, v in zip(candidates, values):  # each value is the objective of its candidate
        np.testing.assert_allclose(float(f(c, batch)[0]), v, rtol=1e-5)
    u = np.asarray(gain_map.unit(candidates[1:]))
    assert np.all((u > 0) & (u < 1)) and len({tuple(r) for r in np.round(u, 6)}) == 3


def _curves_without_timing(path):
    return [{k: v for k, v in c.items() if k != "seconds"}
            for c in json.loads((path / "curves.json").read_text())]


@pytest.mark.parametrize("method", ["adam", "cmaes"])
@pytest.mark.slow
def test_tune_runs_writes_outputs_and_resumes_bit_for_bit(tmp_path, monkeypatch, method):
    """A run of 3 steps equals one killed after its second checkpoint (step 2) and resumed
    to 3: the same gains and the same curves, number for number, for both optimisers (the
    checkpoint holds the whole optimiser state: Adam's moments, CMA-ES's distribution)."""
    population = 4
    config = tune_config_from_dict({**TINY, "tune": {**TINY["tune"], "screen": 2,
                                                          "method": method,
                                                          "population": population}})
    straight = tmp_path / "straight"
    report = tuner.tune(config, straight, progress=False, log=lambda *_: None)
    for name in ("gains.json", "report.json", "curves.json", "curves.png", "config.json",
                 "checkpoint.npz"):
        assert (straight / name).is_file(), name
    gains = json.loads((straight / "gains.json").read_text())
    assert set(gains) == set(GAIN_RANGES)
    for n, v in gains.items():
        assert GAIN_RANGES[n][0] <= v <= GAIN_RANGES[n][1]
    curves = json.loads((straight / "curves.json").read_text())
    per_step = 6 * (population if method == "cmaes" else 1)
    assert [c["rollouts"] for c in curves] == [0, 18] + [18 + k * per_step for k in (1, 2, 3)]
    assert curves[1]["screened"] and report["rollouts"] == 18 + 3 * per_step
    assert all(c["held_out_objective"] is not None for c in curves)
    assert len({tuple(c["z"]) for c in curves[1:]}) == 4  # every step moved the gains
    assert report["before"]["per_speed"] and report["after"]["per_pedestrian"]
    assert set(report["after"]["terms"]) == set(TERMS)

    interrupted = tmp_path / "interrupted"
    real_save = tuner.save_checkpoint
    calls = []

    def save_then_crash(*args, **kwargs):
        real_save(*args, **kwargs)
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the job is killed after step 2's checkpoint

    monkeypatch.setattr(tuner, "save_checkpoint", save_then_crash)
    with pytest.raises(KeyboardInterrupt):
        tuner.tune(config, interrupted, progress=False, log=lambda *_: None)
    monkeypatch.setattr(tuner, "save_checkpoint", real_save)
    assert not (interrupted / "curves.json").exists()  # it died before step 3
    tuner.tune(config, interrupted, resume=True, progress=False, log=lambda *_: None)
    assert json.loads((interrupted / "gains.json").read_text()) == gains
    assert _curves_without_timing(interrupted) == _curves_without_timing(straight)


@pytest.mark.parametrize("jit", [False, True])
def test_cmaes_step_is_pure_and_its_state_a_pytree(jit):
    """The same state and batch give the same generation (jitted or not); the state's
    leaves are arrays (what the checkpoint stores, no pickle), and the steps move the mean
    downhill and count the generations."""
    def population_value(z, scale):  # a quadratic bowl at z = 1: no simulation
        return scale * jnp.sum((z - 1.0) ** 2, axis=-1)

    opt = optimizers.cmaes(population_value, dimension=3, population=6, sigma=0.5, seed=4)
    step = jax.jit(opt.step) if jit else opt.step
    state = opt.init(jnp.zeros(3))
    assert all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(state))
    a, va = step(state, 1.0)
    b, vb = step(state, 1.0)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert float(va) == float(vb) and int(a.es.generation_counter) == 1
    assert not np.array_equal(np.asarray(a.z), np.zeros(3))
    for _ in range(30):
        a, _ = step(a, 1.0)
    assert float(population_value(a.z, 1.0)) < 0.1 * float(population_value(jnp.zeros(3), 1.0))


def test_renamed_objective_terms_get_an_error_naming_the_new_key():
    assert set(RENAMED_TERMS.values()) <= set(TERMS)
    assert not set(RENAMED_TERMS) & set(TERMS)
    for old, new in RENAMED_TERMS.items():
        with pytest.raises(ConfigError, match=f"objective.weights.{old} was renamed.*{new}"):
            check_term_names({old: 1.0, "progress": 5.0})
    check_term_names({name: 1.0 for name in TERMS})  # the current names pass


def test_tune_config_errors():
    cases = [
        ({"tune": {"method": "sgd"}}, "tune.method"),
        ({"tune": {"gains": ["virtual_mass", "nope"]}},
         r"tune.gains = .*\['nope'\] cannot be tuned"),
        ({"tune": {"steps": 0}}, "tune.steps = 0"),
        ({"tune": {"stepz": 3}}, "unknown field"),
        ({"objective": {"risk": "worst"}}, "objective.risk"),
        ({"objective": {"weights": {"progres": 1.0}}}, "unknown field"),
        ({"objective": {"weights": {"progress": -1.0}}}, "objective.weights.progress"),
        ({"controller": {"kind": "freeze"}}, "tunes the sliding_ds gains"),
        ({"tune": {"schedule": "linear"}}, "tune.schedule"),
        ({"tune": {"scenario_clip": 1.5}}, "tune.scenario_clip = 1.5"),
        ({"tune": {"patience": -1}}, "tune.patience"),
    ]
    for table, message in cases:
        with pytest.raises(ConfigError, match=message):
            tune_config_from_dict(table)


def test_cli_tune(tmp_path, capsys):
    path = tmp_path / "tune.toml"
    path.write_text('[scenarios]\ncount = 4\n[simulation]\nhorizon = 1.0\n'
                    '[tune]\nsteps = 1\neval_count = 4\n')
    assert main(["tune", "--config", str(path), "--out", str(tmp_path / "out"),
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "held-out objective" in out and "gains.json" in out
    assert main(["tune", "--config", str(tmp_path / "absent.toml"), "--out", str(tmp_path)]) == 2


def test_a_run_folder_of_another_config_is_not_overwritten(tmp_path, monkeypatch):
    """Rerunning into a folder that holds another config's run stops before any work (the
    simulation is never called) and leaves that run's files as they were."""
    (tmp_path / "config.json").write_text('{"settings": {"steps": 99}}\n')
    (tmp_path / "gains.json").write_text('{"force_limit": 30.0}\n')
    monkeypatch.setattr(tuner, "held_out", lambda config: pytest.fail("the run started"))
    with pytest.raises(ValueError, match="holds a tuning run with another config"):
        tuner.tune(tune_config_from_dict(TINY), tmp_path, progress=False, log=lambda *_: None)
    assert (tmp_path / "gains.json").read_text() == '{"force_limit": 30.0}\n'
    assert (tmp_path / "config.json").read_text() == '{"settings": {"steps": 99}}\n'
