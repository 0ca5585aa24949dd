"""jaxslide calibrate sensor (jaxslide/identify/sensor.py): the fit, its gradient, its config.

The published network is needed only by the end-to-end run (skipped where the reference folder
is absent); the fit itself is checked on a target our own model generates, where the true
sensor parameters are known.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide import cli
from jaxslide.estimation import lstm
from jaxslide.identify import sensor as S
from jaxslide.model.params import BumperSensor
from jaxslide.model.plant_file import read_plant
from jaxslide.validate import ConfigError
from tests.conftest import reference_dir

#: Unit-scale distance within which the fit must find the true parameters.
RECOVERY_TOLERANCE = 0.03
#: Relative agreement of jax.grad with central differences (float64).
GRADIENT_RTOL = 1e-5
FD_STEP = 1e-5

TRUE = {"contact_height": 0.07, "bypass_base": 0.2, "bypass_side": 0.1,
        "bypass_stiffening": 0.05, "bypass_moment": 0.15, "lag": 0.02, "crosstalk": 0.03}


def _tiny_config(**kw):
    base = {"duration": 1.0, "profiles": ("slow", "impulse"), "stride": 1, "starts": 1,
            "steps": 0}
    base.update(kw)
    return S.SensorFitConfig(**base)


def _last_sample(windows):
    """A known 'estimator': the newest raw sample, all six channels."""
    return windows[..., -1, :]


def _self_problem(config, truth):
    """A problem whose target is our own model's output at the sensor ``truth``: its
    minimum (zero) is at ``truth``."""
    grid = S.grid_data(S.calibration_config(config, 0))
    grid = S.GridData(*(x[::3] for x in grid))  # 24 of the 72 recordings: every angle
    sensor = config.sensor.replace(**truth)
    target = _last_sample(S.windows(S.readings(sensor, S.BumperGeometry(), grid),
                                    config.stride))
    scale = np.array([1.0, 1.0, 1.0, 0.1, 0.1, 0.1], np.float32)
    return S.make_problem(config, grid, _last_sample, target=target, scale=scale)


def test_fit_recovers_known_sensor_from_perturbed_start():
    config = _tiny_config(steps=400, learning_rate=0.1)
    problem = _self_problem(config, TRUE)
    u_true = S.unit_of_theta(problem, [TRUE[n] for n in problem.names])
    start = np.clip(u_true + np.array([0.2, -0.25, 0.25, 0.3, -0.2, 0.2, 0.3]), 0.05, 0.95)
    (result,) = S.fit(problem, start[None], config.steps, config.learning_rate)
    assert result.loss_history[0] > 100 * result.loss_history.min()
    np.testing.assert_allclose(result.unit, u_true, atol=RECOVERY_TOLERANCE)


def test_identifiability_of_the_self_target_is_full_rank():
    config = _tiny_config()
    problem = _self_problem(config, TRUE)
    u_true = S.unit_of_theta(problem, [TRUE[n] for n in problem.names])
    ident = S.identifiability(problem, u_true)
    assert ident["residual_variance"] < 1e-8  # the truth fits exactly
    assert len(ident["singular_values"]) == len(problem.names)
    assert min(ident["singular_values"]) > 1e-3 * max(ident["singular_values"])


def test_gradient_matches_central_differences():
    with jax.enable_x64(True):
        config = _tiny_config(profiles=("fast",), lag_substeps=1)
        grid = S.grid_data(S.calibration_config(config, 0))
        grid = S.GridData(*(x[::9].astype(np.float64) if x.dtype == np.float32 else x[::9]
                            for x in grid))  # 4 recordings: the four angles' rows
        weights = lstm.init_weights(jax.random.PRNGKey(0), input_scale=np.full(6, 30.0))
        weights = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), weights)
        problem = S.make_problem(config, grid, lambda w: lstm.predict(weights, w),
                                 target=np.asarray(grid.applied) / 50.0)
        z = jnp.asarray(S.z_of_unit([0.4, 0.3, 0.6, 0.5, 0.2, 0.35, 0.7]), jnp.float64)
        value_and_grad = jax.jit(jax.value_and_grad(lambda z: S.loss_of_z(problem, z)))
        grad = np.asarray(value_and_grad(z)[1])
        loss = lambda z: float(value_and_grad(z)[0])
        fd = np.array([(loss(z.at[i].add(FD_STEP)) - loss(z.at[i].add(-FD_STEP)))
                       / (2 * FD_STEP) for i in range(z.size)])
    assert np.all(np.abs(grad) > 0)
    np.testing.assert_allclose(grad, fd, rtol=GRADIENT_RTOL, atol=GRADIENT_RTOL * np.abs(fd).max())


@pytest.mark.parametrize("table, words", [
    ({"stepz": 3}, ["unknown field", "stepz"]),
    ({"steps": -1}, ["steps", "-1", "[0, 100000]"]),
    ({"learning_rate": 2.0}, ["learning_rate", "2.0", "1.0"]),
    ({"duration": "long"}, ["duration", "'long'"]),
    ({"fitted": ["lag", "shell_colour"]}, ["fitted", "shell_colour"]),
    ({"fitted": []}, ["fitted", "non-empty"]),
    ({"profiles": ["slow", "slow"]}, ["profiles", "repeated"]),
    ({"bounds": {"lag": [0.0, 2.0]}}, ["bounds", "lag[1]", "2.0", "[0.0, 1.0]"]),
    ({"bounds": {"lag": [0.03, 0.01]}}, ["bounds.lag", "lo must be below hi"]),
    ({"bounds": {"force_noise": [0.0, 1.0]}}, ["bounds", "unknown field", "force_noise"]),
    ({"sensor": {"lag": 0.2}}, ["sensor.lag", "0.2", "fit range", "[0.002, 0.05]"]),
    ({"sensor": {"lag": -1.0}}, ["sensor.lag", "-1.0", "allowed range"]),
    ({"tflite": 3}, ["tflite", "3"]),
])
def test_bad_config_errors_name_field_value_and_range(table, words):
    with pytest.raises(ConfigError) as e:
        S.sensor_fit_config_from_dict(table)
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_documented_config_reads():
    config = S.load_sensor_fit_config(S.REPO_ROOT / "configs" / "calibrate_sensor.toml")
    assert config.fitted == S.DEFAULT_FITTED and config.tflite == S.DEFAULT_TFLITE
    assert config.sensor == BumperSensor()


def test_missing_network_is_one_clear_error(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'tflite = "{tmp_path / "none.tflite"}"\nsteps = 0\n')
    assert cli.main(["calibrate", "sensor", "--config", str(cfg),
                     "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "none.tflite" in err and "does not exist" in err


@pytest.mark.slow  # ~60-100 s on 2 shared cores: three frames, grid, identifiability, plot
def test_tiny_command_run_writes_loadable_sensor(tmp_path):
    path = reference_dir() / "qolo_bumper_lstm.tflite"
    if not path.is_file():
        pytest.skip(f"published model {path} not found (set JAXSLIDE_REFERENCE to the "
                    "reference folder)")
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'tflite = "{path}"\nduration = 1.0\nprofiles = ["slow"]\nstarts = 2\n'
                   'steps = 1\nstride = 8\nframes = ["Rz0", "Rz180/reaction", "Rz90"]\n'
                   'frame_fits = 2\n')
    out = tmp_path / "out"
    assert cli.main(["calibrate", "sensor", "--config", str(cfg), "--out", str(out)]) == 0
    report = json.loads((out / "fit.json").read_text())
    assert (out / "errors.png").stat().st_size > 0
    plant = read_plant(out / "sensor.json")
    for name, value in report["fitted"].items():
        assert float(getattr(plant.sensor, name)) == pytest.approx(value)
        lo, hi = report["plausible_ranges"][name]["lo"], report["plausible_ranges"][name]["hi"]
        assert lo <= value <= hi
    assert report["loss_fit"]["fitted"] <= report["loss_fit"]["default"]
    assert set(report["errors"]) == {f"{split}/{w}" for split in ("fit", "heldout")
                                     for w in ("default", "frame", "fitted")}
    frame = report["frame"]
    assert set(frame["score_at_default_sensor"]) == {"Rz0", "Rz180/reaction", "Rz90"}
    assert "Rz0" in frame["fitted_loss"] and len(frame["fitted_loss"]) in (2, 3)
    assert set(frame["heldout_loss"]) == set(frame["fitted_loss"])
    assert (frame["chosen"], frame["reason"]) == S.select_frame(
        frame["heldout_loss"], frame["zero_estimate_loss"], frame["rule"]["margin"])
    assert frame["zero_estimate_loss"] == pytest.approx(report["loss_heldout_zero_estimate"])
    assert frame["fitted_loss"][frame["chosen"]] == pytest.approx(report["loss_fit"]["fitted"])
    assert json.loads((out / "sensor.json").read_text())["meta"]["frame"]["name"] == \
        frame["chosen"]
    if S.frame_signs(S.FRAMES[frame["chosen"]]) is not None:
        folded = lstm.load_weights(out / frame["estimator_file"])
        published = S._network(S.load_sensor_fit_config(cfg))[0]
        win = jnp.ones((2, 6, 6)) * jnp.arange(6.0)
        np.testing.assert_allclose(
            lstm.predict(folded, win),
            S.framed(lambda x: lstm.predict(published, x), S.FRAMES[frame["chosen"]])(win),
            rtol=1e-5, atol=1e-5)
    assert len(report["identifiability"]["singular_values"]) == len(report["fitted"])


# ---------------------------------------------------------------------------------------
# The real sensor's frame


def test_frames_are_the_16_distinct_proper_rotations_keeping_z_with_both_output_signs():
    rotations = set()
    for frame in S.FRAMES.values():
        r = frame.rotation.astype(np.float64)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=0)
        assert np.linalg.det(r) == pytest.approx(1.0)
        assert abs(r[2, 2]) == 1.0
        rotations.add((tuple(r.ravel()), frame.output_sign))
    assert len(S.FRAMES) == 16 and len(rotations) == 16
    assert np.array_equal(S.FRAMES[S.IDENTITY_FRAME].rotation, np.eye(3))


def test_frame_matrices_by_hand():
    # Rz(90°): the real x axis is S's -y... a vector v_S reads R v_S = (-v_y, v_x, v_z).
    w = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], np.float32)
    np.testing.assert_array_equal(S.frame_input_matrix(S.FRAMES["Rz90"]) @ w,
                                  [-2.0, 1.0, 3.0, -5.0, 4.0, 6.0])
    # Ry(180°), the z flip: x and z change sign, y stays; the output (F_x, F_y, M_z) in the
    # real axes maps back by the same signs, and /reaction negates all three.
    np.testing.assert_array_equal(S.frame_input_matrix(S.FRAMES["Rz0·Ry180"]) @ w,
                                  [-1.0, 2.0, -3.0, -4.0, 5.0, -6.0])
    np.testing.assert_array_equal(S.frame_output_matrix(S.FRAMES["Rz0·Ry180/reaction"]),
                                  np.diag([1.0, -1.0, 1.0]))
    # Round trip: the real network that returns the real axes' applied (F_x, F_y, M_z) is
    # read back as S's, for every frame with output sign +1.
    for frame in S.FRAMES.values():
        real = (S.frame_input_matrix(frame) @ w)[[0, 1, 5]]
        np.testing.assert_allclose(S.frame_output_matrix(frame) @ real,
                                   frame.output_sign * w[[0, 1, 5]], atol=0)


def test_frame_weights_fold_sign_frames_exactly_and_refuse_permutations():
    weights = lstm.init_weights(jax.random.PRNGKey(3))
    win = jax.random.normal(jax.random.PRNGKey(4), (5, 6, 6)) * 20.0
    for name in ("Rz180/reaction", "Rz0·Ry180", "Rz180·Ry180"):
        folded = S.frame_weights(weights, S.FRAMES[name])
        np.testing.assert_allclose(
            lstm.predict(folded, win),
            S.framed(lambda x: lstm.predict(weights, x), S.FRAMES[name])(win), rtol=1e-5,
            atol=1e-6)
    assert S.frame_weights(weights, S.FRAMES["Rz90"]) is None
    assert S.frame_weights(weights, S.FRAMES["Rz270·Ry180"]) is None


@pytest.mark.parametrize("true_frame", ["Rz90·Ry180/reaction", "Rz180"])
def test_discrete_search_recovers_a_known_rotated_frame(true_frame):
    # A 'real bumper' whose estimator (a random, hence not rotation-equivariant, LSTM) reads
    # the real sensor's axes: the target is what it returns through true_frame, so the
    # search must rank true_frame first with zero loss, and every other frame clearly worse.
    config = _tiny_config(stride=8, profiles=("slow",))
    grid = S.grid_data(S.calibration_config(config, 0))
    grid = S.GridData(*(x[::2] for x in grid))
    weights = lstm.init_weights(jax.random.PRNGKey(0), input_scale=np.full(6, 30.0),
                                output_scale=np.full(3, 50.0))
    net = jax.jit(lambda x: lstm.predict(weights, x))
    reading = S.readings(config.sensor, S.BumperGeometry(), grid)
    target = S.framed(net, S.FRAMES[true_frame])(S.windows(reading, config.stride))
    problem = S.make_problem(config, grid, net, target=target)
    u = S.start_units(problem, 1, 0)[0]
    scores = S.score_frames(problem, u)
    ranked = list(scores)
    assert ranked[0] == true_frame
    assert scores[true_frame] < 1e-6
    assert scores[ranked[1]] > 1e3 * max(scores[true_frame], 1e-6)


def test_frames_config_all_and_errors():
    assert S.sensor_fit_config_from_dict({"frames": ["all"]}).frames == tuple(S.FRAMES)
    with pytest.raises(ConfigError, match="frames"):
        S.sensor_fit_config_from_dict({"frames": ["Rz45"]})
    with pytest.raises(ConfigError, match="frame_fits"):
        S.sensor_fit_config_from_dict({"frames": ["Rz0"], "frame_fits": 2})


# ---------------------------------------------------------------------------------------
# The selection rule and the sector-matched grid


@pytest.mark.parametrize("heldout, kept", [
    # The documented full-grid case: Rz180/reaction beats S by far more than the margin, but
    # only by silencing the network: it stays above the zero estimate's 30.8.
    ({"Rz0": 65.0, "Rz180/reaction": 37.7, "Rz0·Ry180": 39.1}, "Rz0"),
    # Below the zero estimate by a hair (an output scaled towards zero): still nothing.
    ({"Rz0": 65.0, "Rz180/reaction": 30.0}, "Rz0"),
    # Below the zero estimate by the margin, but not below S by it.
    ({"Rz0": 12.0, "Rz90": 10.0}, "Rz0"),
    ({"Rz0": 65.0, "Rz90": 12.0, "Rz180": 20.0}, "Rz90"),
    ({"Rz0": 5.0}, "Rz0"),
])
def test_selection_rule_keeps_S_unless_a_frame_explains(heldout, kept):
    chosen, reason = S.select_frame(heldout, zero_loss=30.8, margin=3.0)
    assert chosen == kept
    assert chosen in reason
    if kept == "Rz0" and len(heldout) > 1:
        assert "kept" in reason and "does not beat" in reason


def test_selection_rule_on_a_silencing_frame_of_a_real_estimator():
    # An estimator that overshoots in S (6 × the newest reading's forces) and a candidate that
    # reads it 'through a frame' which silences it (× 0.01): the candidate beats S by far, and
    # the zero estimate by 2 %, so the rule must keep S.
    config = _tiny_config(stride=8, profiles=("slow",))
    grid = S.grid_data(S.calibration_config(config, 1))
    pick = jnp.asarray([0, 1, 5])
    reading = S.windows(S.readings(config.sensor, S.BumperGeometry(), grid), config.stride)
    target = jnp.asarray(grid.applied[:, ::config.stride])

    def loss(est):
        return float(jnp.mean(jnp.sum(((est - target) / S.RESIDUAL_SCALE) ** 2, -1)))

    newest = reading[..., -1, :][..., pick]
    zero = loss(jnp.zeros_like(target))
    heldout = {"Rz0": loss(6.0 * newest), "Rz180/reaction": loss(0.01 * newest)}
    assert heldout["Rz180/reaction"] < zero < heldout["Rz0"] - 3.0
    assert S.select_frame(heldout, zero)[0] == "Rz0"


@pytest.mark.parametrize("true_frame", ["Rz90·Ry180/reaction", "Rz180"])
def test_selection_rule_adopts_a_frame_that_truly_explains(true_frame):
    # The rotated synthetic network: held-out losses (another seed) at the true sensor; the
    # true frame explains the target exactly and must be adopted over S.
    config = _tiny_config(stride=8, profiles=("slow",))
    held = S.grid_data(S.calibration_config(config, 1))
    weights = lstm.init_weights(jax.random.PRNGKey(0), input_scale=np.full(6, 30.0),
                                output_scale=np.full(3, 50.0))
    net = jax.jit(lambda x: lstm.predict(weights, x))
    reading = S.readings(config.sensor, S.BumperGeometry(), held)
    target = S.framed(net, S.FRAMES[true_frame])(S.windows(reading, config.stride))
    problem = S.make_problem(config, held, net, target=target)
    scores = S.score_frames(problem, S.start_units(problem, 1, 0)[0],
                            ["Rz0", true_frame, "Rz270"])
    zero = float(jnp.mean(jnp.sum((target / S.RESIDUAL_SCALE) ** 2, -1)))
    chosen, reason = S.select_frame(scores, zero)
    assert chosen == true_frame, (scores, zero, reason)


def test_grid_config_choices():
    assert S.sensor_fit_config_from_dict({"grid": "svr"}).grid == "svr"
    with pytest.raises(ConfigError, match="grid"):
        S.sensor_fit_config_from_dict({"grid": "sector"})
    with pytest.raises(ConfigError, match="frame_margin"):
        S.sensor_fit_config_from_dict({"frame_margin": -1.0})
    assert S.sector_grid_settings(S.SensorFitConfig()) is None


def test_svr_sector_from_the_published_support_vectors():
    prefix = reference_dir() / "qolo_bumper_svr"
    if not (reference_dir() / "qolo_bumper_svr_Fx.npz").is_file():
        pytest.skip(f"published SVR files {prefix}_*.npz not found (set JAXSLIDE_REFERENCE to "
                    "the reference folder)")
    sector = S.svr_sector(prefix)
    lo, hi = sector["direction_deg"]
    # The README's numbers: 5-95 % of the force direction about -45 ... -2 deg.
    assert -50 < lo < -40 and -5 < hi < 0
    assert -0.01 < sector["height"][0] < 0 < sector["height"][1] < 0.02
    assert 0 < sector["tangential_ratio"] < 0.1
    config = S.SensorFitConfig(grid="svr", svr=str(prefix), sector_angles=3, sector_heights=2,
                               duration=1.0, profiles=("slow",))
    settings = S.sector_grid_settings(config)
    grid = S.grid_data(S.calibration_config(config, 0, settings), settings["angles"])
    assert grid.angle.size == 6
    direction = np.degrees(np.arctan2(grid.applied[..., 0], grid.applied[..., 1]))
    pushed = np.abs(grid.applied[..., 1]) > 20
    assert np.all((direction[pushed] > lo - 5) & (direction[pushed] < hi + 5))
