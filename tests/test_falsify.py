"""Falsification (jaxslide/safety/falsify.py): the JAX placement against build_scenarios, the
box, the gradient against central differences, the search on toy objectives with known
maxima, the command's flag checks, and the hard set's round trip into the tuner."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide import cli
from jaxslide.config import ConfigError, load_tune_config, with_overrides
from jaxslide.model.scenarios import BEHAVIOURS, PEDESTRIAN_TYPES, ScenarioConfig
from jaxslide.safety import falsify as F
from jaxslide.simulate import SimConfig, SimParams
from jaxslide.tune.objective import make_objective, training_params, eval_sim
from jaxslide.tune.sensitivity.jacobian import as_float64
from jaxslide.tune.streams import minibatch

#: The twin in float64 against the NumPy placement (relative, and absolute near zero).
TWIN_RTOL, TWIN_ATOL = 1e-12, 1e-12
#: Central-difference step on z and the agreement asked of the gradient (float64).
FD_STEP = 1e-5
FD_RTOL, FD_ATOL = 2e-3, 1e-3
#: How close the toy searches must come to the known maxima (in parameter units / range).
TOY_TOL = 2e-3


@pytest.mark.parametrize("behaviour", BEHAVIOURS)
@pytest.mark.parametrize("pedestrian", PEDESTRIAN_TYPES)
@pytest.mark.parametrize("bystanders", [0, 2])
def test_placement_twin_equals_build_scenarios(behaviour, pedestrian, bystanders):
    space = F.search_space(ScenarioConfig(bystanders=bystanders), behaviour, pedestrian)
    rng = np.random.default_rng(7)
    n = 24
    z = F.random_unconstrained(space, rng, n) * 2.0  # also draws near the bounds
    offset, keys = F.noise_draws(rng, n)
    with jax.enable_x64(True):
        values = {k: np.asarray(v) for k, v in F.from_unconstrained(space, z).items()}
        twin = F.place(space, values, offset, keys)
        ref = F.reference_scenarios(space, values, offset, keys)
        for f in dataclasses.fields(twin):
            a, b = np.asarray(getattr(twin, f.name)), np.asarray(getattr(ref, f.name))
            assert a.shape == b.shape and a.dtype == b.dtype, f.name
            np.testing.assert_allclose(a, b, rtol=TWIN_RTOL, atol=TWIN_ATOL, err_msg=f.name)
    # The parameters build_scenarios does not take did change the batch.
    if behaviour == "adversarial":
        assert np.ptp(np.asarray(twin.ped_step_time)[:, 0]) > 0.1


def test_ranges_come_from_the_config_and_fixed_ones_drop_out():
    config = ScenarioConfig(speeds=(0.5, 1.0), impact_angle_range=(-0.5, 0.8),
                            friction_range=(0.3, 0.3), walking_speed_range=(0.4, 0.9),
                            jitter=0.2, bystanders=1)
    space = F.search_space(config, "walking", "child")
    r = space.ranges()
    assert r["nominal_speed"] == (0.5, 1.0) and r["impact_angle"] == (-0.5, 0.8)
    assert r["walking_speed"] == (0.4, 0.9) and r["damping_jitter"] == (-0.2, 0.2)
    assert r["pedestrian_mass"] == pytest.approx((22.5, 37.5))
    assert "friction" not in space.names and dict(space.fixed)["friction"] == 0.3
    assert "stance_jitter" not in r and "step_speed" not in r  # not a walker's
    assert {"bystander1_ahead", "bystander1_lateral"} <= set(space.names)
    with pytest.raises(ConfigError, match="family"):
        F.search_space(ScenarioConfig(family="crowd", speeds=(0.65,),
                                      walking_speed_range=(0.3, 1.2)), "walking", "adult")


def test_every_iterate_is_inside_the_ranges():
    space = F.search_space(ScenarioConfig(bystanders=1), "adversarial", "adult")
    rng = np.random.default_rng(0)
    z = rng.normal(scale=30.0, size=(500, space.dim))  # far outside any start
    values = F.from_unconstrained(space, z)
    for name, (lo, hi) in space.ranges().items():
        v = np.asarray(values[name])
        assert np.all((v >= lo) & (v <= hi)), name
    # Round trip inside the box.
    inner = F.from_unconstrained(space, F.random_unconstrained(space, rng, 50))
    np.testing.assert_allclose(F.to_unconstrained(space, inner),
                               F.to_unconstrained(space, F.from_unconstrained(
                                   space, F.to_unconstrained(space, inner))), rtol=1e-4)
    # Adam's iterates on an objective that grows without bound outside the box stay inside.
    @jax.jit
    def vg(z):  # the sum of the parameters: its maximum is the box's upper corner
        x = jnp.stack([F.from_unconstrained(space, z)[n] for n in space.names], -1)
        return jnp.sum(x, -1), jax.grad(lambda z: jnp.sum(jnp.stack(
            [F.from_unconstrained(space, z)[n] for n in space.names], -1)))(z)

    zs, _, _, _ = F.ascend(vg, jnp.zeros((3, space.dim)), 200, 1.0)
    for i, name in enumerate(space.names):
        v = space.lo[i] + (space.hi[i] - space.lo[i]) * jax.nn.sigmoid(zs[..., i])
        assert np.all((v >= space.lo[i]) & (v <= space.hi[i])), name
        assert float(v[-1].min()) > space.hi[i] - 0.01 * (space.hi[i] - space.lo[i])


def _toy_value_and_grad(space, target):
    """f(x) = -Σ ((x - target) / (hi - lo))² of the parameters x(z): max at ``target`` (the
    box's nearest point where ``target`` lies outside it)."""
    lo, hi = jnp.asarray(space.lo), jnp.asarray(space.hi)

    def f(z):
        x = lo + (hi - lo) * jax.nn.sigmoid(z)
        return -jnp.sum(((x - target) / (hi - lo)) ** 2)

    return jax.jit(jax.vmap(jax.value_and_grad(f)))


@pytest.mark.parametrize("where", ["inside", "boundary"])
def test_search_finds_the_known_maximum_of_a_toy_objective(where):
    space = F.search_space(ScenarioConfig(), "static", "adult")
    lo, hi = np.asarray(space.lo), np.asarray(space.hi)
    rng = np.random.default_rng(3)
    if where == "inside":
        target = lo + (hi - lo) * rng.uniform(0.2, 0.8, space.dim)
        best = target
    else:  # beyond the upper bound in the first parameters, beyond the lower in the rest
        half = space.dim // 2
        target = np.where(np.arange(space.dim) < half, hi + 0.5 * (hi - lo), lo - 0.5 * (hi - lo))
        best = np.where(np.arange(space.dim) < half, hi, lo)
    z0 = F.random_unconstrained(space, rng, 4)
    zs, values, _, nonfinite = F.ascend(_toy_value_and_grad(space, jnp.asarray(target)),
                                        jnp.asarray(z0), 300, 0.3)
    x = lo + (hi - lo) * np.asarray(jax.nn.sigmoid(zs[-1]))
    assert nonfinite == 0
    np.testing.assert_allclose((x - best) / (hi - lo), 0.0, atol=TOY_TOL)
    assert np.all(values[-1] >= values[0])


def test_hard_set_round_trip_and_bad_files(tmp_path):
    space = F.search_space(ScenarioConfig(bystanders=1), "adversarial", "child")
    rng = np.random.default_rng(5)
    z = F.random_unconstrained(space, rng, 3)
    offset, keys = F.noise_draws(rng, 3)
    values = F.from_unconstrained(space, z)
    entries = [F.hard_set_entry(space, {n: float(v[i]) for n, v in values.items()}, offset[i],
                                keys[i], "peak_force", 100.0 + i) for i in range(3)]
    path = tmp_path / "worst.json"
    F.write_hard_set(path, entries)
    read = F.read_hard_set(path)
    got = F.hard_set_scenarios(read)
    want = F.place(space, values, offset, keys)
    for f in dataclasses.fields(got):
        np.testing.assert_allclose(np.asarray(getattr(got, f.name), float),
                                   np.asarray(getattr(want, f.name), float), rtol=1e-6,
                                   err_msg=f.name)
    doc = json.loads(path.read_text())
    bad = [({**doc, "format": "x"}, "not a hard-set file"),
           ({**doc, "version": 9}, "version"),
           ({**doc, "scenarios": []}, "non-empty"),
           ({**doc, "scenarios": [{**entries[0], "behaviour": "dancing"}]}, "behaviour"),
           ({**doc, "scenarios": [{**entries[0], "parameters": {
               **entries[0]["parameters"], "nominal_speed": 9.0}}]}, r"nominal_speed = 9.0"),
           ({**doc, "scenarios": [{**entries[0], "key": [1]}]}, "key")]
    for content, message in bad:
        path.write_text(json.dumps(content))
        with pytest.raises(ConfigError, match=message):
            F.read_hard_set(path)


def _small_tune_config(tmp_path, hard_set=None):
    text = """
[scenarios]
count = 4
[simulation]
horizon = 1.5
[tune]
steps = 1
eval_count = 4
scenario_clip = 1.0
"""
    if hard_set is not None:
        text += f'hard_set = "{hard_set}"\n'
    path = tmp_path / "tune.toml"
    path.write_text(text)
    return path


def test_hard_set_is_in_every_training_batch_and_changes_the_objective(tmp_path):
    space = F.search_space(ScenarioConfig(), "static", "adult")
    z = np.zeros((2, space.dim))
    z[:, 0] = 6.0  # fast
    offset, keys = F.noise_draws(np.random.default_rng(1), 2)
    values = F.from_unconstrained(space, z)
    F.write_hard_set(tmp_path / "worst.json", [
        F.hard_set_entry(space, {n: float(v[i]) for n, v in values.items()}, offset[i],
                         keys[i], "peak_force", 1.0) for i in range(2)])
    plain = load_tune_config(_small_tune_config(tmp_path))
    hard = load_tune_config(_small_tune_config(tmp_path, "worst.json"))  # relative: its folder
    assert hard.settings.hard_set == str(tmp_path / "worst.json") and len(hard.hard_set) == 2
    for step in (0, 3):
        a, b = minibatch(plain, step), minibatch(hard, step)
        assert b.size == a.size + 2
        np.testing.assert_array_equal(np.asarray(b.nominal_speed[:a.size]),
                                      np.asarray(a.nominal_speed))
        np.testing.assert_allclose(np.asarray(b.ped_position[a.size:]),
                                   np.asarray(F.place(space, values, offset,
                                                      keys).ped_position), rtol=1e-6)
    objective = make_objective(hard, training_params(hard), eval_sim(hard))
    z0 = jnp.zeros(len(hard.settings.gains))
    value_plain, (costs_plain, _) = objective(z0, minibatch(plain, 0))
    value_hard, (costs_hard, _) = objective(z0, minibatch(hard, 0))
    # The mean over count + K: the plain batch's costs and the hard scenarios' own.
    np.testing.assert_allclose(np.asarray(costs_hard[:4]), np.asarray(costs_plain), rtol=1e-5)
    np.testing.assert_allclose(float(value_hard), float(np.mean(np.asarray(costs_hard))),
                               rtol=1e-6)
    assert abs(float(value_hard) - float(value_plain)) > 1e-3
    # The command line's override, relative to the working folder, and its errors.
    over = with_overrides(plain, hard_set=str(tmp_path / "worst.json"))
    assert len(over.hard_set) == 2
    with pytest.raises(ConfigError, match="tune.hard_set.*not found"):
        with_overrides(plain, hard_set=str(tmp_path / "missing.json"))
    with pytest.raises(ConfigError, match="bystanders"):
        (tmp_path / "b.toml").write_text(
            _small_tune_config(tmp_path, "worst.json").read_text().replace(
                "count = 4", "count = 4\nbystanders = 1"))
        load_tune_config(tmp_path / "b.toml")
    with pytest.raises(ConfigError, match="tune.hard_set"):
        (tmp_path / "c.toml").write_text(_small_tune_config(tmp_path).read_text()
                                         + "hard_set = 3\n")
        load_tune_config(tmp_path / "c.toml")


@pytest.mark.parametrize("argv, message", [
    (["--restarts", "0"], r"--restarts 0: outside the allowed range \[1, 4096\]"),
    (["--steps", "0"], r"--steps 0: outside"),
    (["--restarts", "2", "--top", "3"], r"--top 3: at most --restarts"),
    (["--horizon", "0.1"], r"--horizon 0.1: outside the allowed range \[0.5, 60\]"),
    (["--learning-rate", "-1"], r"--learning-rate -1: outside"),
    (["--seed", "-2"], r"--seed -2: outside"),
    (["--objective", "bystander_impulse"], r"bystanders >= 1"),
    (["--gains", "NOFILE.json"], r"NOFILE.json"),
])
def test_cli_bad_flags_fail_before_any_work(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    args = ["falsify", "--gains", "paper", "--out", str(out), "--no-progress"] + argv
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert __import__("re").search(message, err), err
    assert not out.exists()


def test_cli_behaviour_outside_the_config_and_bad_choice(tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text('[scenarios]\nbehaviours = ["static"]\nbehaviour_weights = [1.0]\n')
    assert cli.main(["falsify", "--gains", "paper", "--config", str(config), "--out",
                     str(tmp_path / "o"), "--behaviour", "walking"]) == 2
    assert "--behaviour walking: not among the config's" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["falsify", "--gains", "paper", "--out", str(tmp_path / "o"),
                  "--objective", "comfort"])


@pytest.mark.slow
def test_peak_force_gradient_against_central_differences():
    """Smooth mode, float64: the reverse-mode gradient of the peak force at two contact
    points and at contact onset (the horizon ends 20 ms into the contact: the peak is the
    last sample's force, rising through the softplus onset)."""
    space = F.search_space(ScenarioConfig(), "static", "adult")
    with jax.enable_x64(True):
        params = as_float64(SimParams())
        rng = np.random.default_rng(11)
        z = F.random_unconstrained(space, rng, 2)
        offset, keys = F.noise_draws(rng, 2)
        for horizon, zs in ((1.6, z), (1.02, z[:1])):
            vg, _ = F.make_evaluators(space, params, SimConfig(horizon=horizon), "peak_force")
            o, k = jnp.asarray(offset[:len(zs)]), jnp.asarray(keys[:len(zs)])
            values, g = vg(jnp.asarray(zs), o, k)
            eye = np.eye(space.dim)
            fd = np.stack([(np.asarray(vg(jnp.asarray(zs + FD_STEP * e), o, k)[0])
                            - np.asarray(vg(jnp.asarray(zs - FD_STEP * e), o, k)[0]))
                           / (2 * FD_STEP) for e in eye], -1)
            assert np.all(np.asarray(values) > 1.0)
            if horizon < 1.1:
                assert float(values[0]) < 100.0  # onset: below the impact's peak
            np.testing.assert_allclose(np.asarray(g), fd, rtol=FD_RTOL,
                                       atol=FD_ATOL * np.abs(fd).max())


@pytest.mark.slow
def test_cli_falsify_writes_its_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["falsify", "--gains", "paper", "--out", str(out), "--restarts", "2",
                     "--steps", "2", "--horizon", "1.5", "--top", "2", "--no-progress",
                     "--objective", "time_above"]) == 0
    report = json.loads((out / "falsify.json").read_text())
    assert report["rollouts"]["gradient_total"] == report["rollouts"]["random"] == 8
    assert len(report["found"]) == 2 and report["found"][0]["objective"] >= \
        report["found"][1]["objective"]
    assert report["worst_gradient"] == max(report["curves"]["gradient"]["best"])
    for f in report["found"]:
        for n, (lo, hi) in report["ranges"].items():
            assert lo <= f["parameters"][n] <= hi
    assert len(F.read_hard_set(out / "worst.json")) == 2
    for name in report["plots"]:
        assert (out / name).stat().st_size > 1000
