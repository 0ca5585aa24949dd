"""The calibration generator (SPEC §8) and the bumper sensor model it shares with the
simulator (SPEC §6): config boundary, reproducibility, splits, decimation, the applied
reference wrench, and the bypass / lag distortions of the on-board reading; the ``mujoco``
source (the MJX model's mount) against the planar sensor model."""

import dataclasses
import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.geometry import BumperGeometry, contact_wrench
from jaxslide.estimation import calibration as cal
from jaxslide.estimation.dataset import SAMPLE_RATE, load_dataset
from jaxslide.model import planar
from jaxslide.model.mjx_backend import MOUNT_STIFFNESS
from jaxslide.model.params import BumperSensor, PlantParams
from jaxslide.validate import ConfigError

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_calibration")

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
#: float32 arithmetic on forces of a few hundred newtons.
FORCE_ATOL = 1e-3
#: The lag settles to 1e-9 of a step after 0.5 s (τ = 10 ms); float32 rounding dominates.
SETTLED_RTOL = 1e-5
#: Slow profiles (≤ 1 Hz, τ = 10 ms) are quasi-static to within this gain error.
QUASI_STATIC_GAIN_ATOL = 0.015
#: Noise bound: |x| ≤ this many standard deviations for every sample (N ≈ 10⁴ draws).
NOISE_SIGMAS = 6.0
#: The mujoco source against the planar one on slow profiles. To second order in the
#: frequency the mount k / (m s² + c s + k) under MJX's Euler step (implicit damping, explicit
#: spring and force) is 1 - τ s + (τ² - m / k - τ dt / 2) s², the planar backward-Euler lag
#: 1 - τ s + (τ² + τ dt / 2) s² (dt the 1.6 kHz sub-step): the same delay τ, the readings
#: differ by (m / k + τ dt) ü of the transmitted wrench u. The shell also turns on its mount
#: by M_z / (k r_b²), and the sensor's axes with it: |ΔF| ≤ that × |F| more. The bound is
#: these terms times this margin, for the neglected third order (~ω τ of the second at ≤ 1 Hz)
#: and the numerical derivatives of the 400 Hz force.
MOUNT_BOUND_MARGIN = 2.0
#: Settled: from this long after the rest ends [s] (10 τ at the default lag).
SETTLE_TIME = 0.1
#: A planar lag this much longer than the mount's τ must fail the bound (the control).
LAG_CONTROL = 1.1

# A sensor with the values the hand-worked numbers below use (independent of the defaults).
HAND_SENSOR = BumperSensor(bypass_base=0.10, bypass_side=0.20, bypass_stiffening=0.15,
                           stiffening_force=150.0, bypass_moment=0.3, lag=0.01, crosstalk=0.05,
                           force_noise=0.5, moment_noise=0.05, contact_height=0.0)


@pytest.fixture(scope="module")
def small():
    config = cal.load_calibration_config(CONFIGS / "calibration_small.toml")
    return config, cal.generate_calibration(config)


def _alpha(sensor, gamma, f):
    """α(γ, f) = α_0 + α_side sin²γ + α_stiff tanh(f / f_stiff) (BumperSensor docstring)."""
    return (sensor.bypass_base + sensor.bypass_side * np.sin(gamma) ** 2
            + sensor.bypass_stiffening * np.tanh(f / sensor.stiffening_force))


# --- config ------------------------------------------------------------------------------------


def test_config_files():
    default = cal.load_calibration_config(CONFIGS / "calibration.toml")
    assert default == cal.CalibrationConfig()  # the file spells out the defaults
    assert default.sensor == PlantParams().sensor and default.geometry == PlantParams().geometry
    small = cal.load_calibration_config(CONFIGS / "calibration_small.toml")
    assert (small.angle_count, len(small.heights), small.duration) == (3, 2, 2.0)
    mujoco = cal.load_calibration_config(CONFIGS / "calibration_mujoco.toml")
    assert mujoco == cal.CalibrationConfig(source="mujoco") and default.source == "planar"
    for config in (default, small, mujoco):
        assert cal.calibration_config_from_dict(cal.config_to_dict(config)) == config
    # The planar source's light configs need no MuJoCo limit (one sub-step, a light shell).
    cal.calibration_config_from_dict({"lag_substeps": 1, "sensor": {"shell_mass": 0.0}})


def test_config_grid_within_the_arc():
    angles = cal.grid_angles(cal.CalibrationConfig())
    assert angles.size == 9
    np.testing.assert_array_equal(angles, -angles[::-1])
    assert np.isclose(angles[-1], math.radians(80.0)) and angles[-1] < float(planar.ARC_HALF_WIDTH)


@pytest.mark.parametrize("table, expected", [
    ({"durations": 3.0}, "unknown field(s) ['durations']"),
    ({"duration": 0.2}, "calibration.duration = 0.2 is outside the allowed range [1.0, 600.0]"),
    ({"angle_count": 2.5}, "calibration.angle_count: expected an integer"),
    ({"angle_half_width": 2.0}, "calibration.angle_half_width = 2.0 is outside"),
    ({"heights": [0.0, 0.5]}, "calibration.heights[1] = 0.5 is outside"),
    ({"profiles": ["slow", "wobble"]}, "calibration.profiles = 'wobble' is not one of"),
    ({"profiles": []}, "calibration.profiles: give at least one of"),
    ({"validation_fraction": 0.9}, "calibration.validation_fraction = 0.9 is outside"),
    ({"sensor": {"lagg": 0.1}}, "calibration.sensor: unknown field(s) ['lagg']"),
    ({"sensor": {"lag": -1.0}}, "calibration.sensor.lag = -1.0 is outside the allowed range"),
    ({"sensor": {"bypass_side": 0.9}}, "must stay below 1"),
    ({"geometry": {"radius": 0.0}}, "calibration.geometry.radius = 0.0 is outside"),
    ({"angle_count": 1, "heights": [0.0], "repetitions": 1}, "at least 2 are needed"),
    ({"source": "bullet"}, "calibration.source = 'bullet' is not one of ['planar', 'mujoco']"),
    ({"source": 1}, "calibration.source = 1 is not one of ['planar', 'mujoco']"),
    ({"source": "mujoco", "sensor": {"shell_mass": 0.0}},
     "calibration.sensor.shell_mass = 0.0: source = 'mujoco' needs a shell of positive mass"),
    ({"source": "mujoco", "sensor": {"shell_mass": 0.05}},
     ("source = 'mujoco' with sensor.shell_mass = 0.05 kg and lag_substeps = 4: the mount's "
      "ω dt = 1.25 must stay below 1.0")),
    ({"source": "mujoco", "lag_substeps": 1}, "lag_substeps = 1: the mount's ω dt = 1.18"),
])
def test_config_errors_name_field_value_range(table, expected):
    with pytest.raises(ConfigError) as e:
        cal.calibration_config_from_dict(table)
    assert expected in str(e.value)


def test_config_file_errors_name_the_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("duration = 1000.0\n")
    with pytest.raises(ConfigError, match=f"{path}: calibration.duration = 1000.0"):
        cal.load_calibration_config(path)
    with pytest.raises(ConfigError, match="not found"):
        cal.load_calibration_config(tmp_path / "absent.toml")


# --- the sensor model shared with the simulator ------------------------------------------------


def test_simulator_and_calibration_share_the_transmission():
    """planar.transmitted_wrench (the simulator) = Σ on_arc · bumper_transmission (the
    calibration) = a NumPy evaluation of BumperSensor's α(γ, f) on the rigid wrench."""
    plant = PlantParams(sensor=HAND_SENSOR)
    angle = np.array([0.0, 0.9, -1.3], np.float32)
    fn = np.array([100.0, 40.0, 220.0], np.float32)
    ft = np.array([0.0, -8.0, 30.0], np.float32)
    on_arc = np.array([1.0, 0.6, 0.2], np.float32)
    contact = planar.ContactInfo(normal_force=jnp.asarray(fn), friction_force=jnp.asarray(ft),
                                 angle=jnp.asarray(angle), penetration=jnp.zeros(3),
                                 on_arc=jnp.asarray(on_arc), force_world=jnp.zeros((3, 2)),
                                 point_robot=jnp.zeros((3, 2)))
    simulator = np.asarray(planar.transmitted_wrench(plant, contact))
    per_contact = np.asarray(planar.bumper_transmission(HAND_SENSOR, plant.geometry, angle, fn, ft))
    np.testing.assert_allclose(simulator, (per_contact * on_arc[:, None]).sum(0), rtol=0,
                               atol=FORCE_ATOL)
    r = plant.geometry.radius
    s, c = np.sin(angle.astype(float)), np.cos(angle.astype(float))
    rigid = np.stack([fn * s - ft * c, fn * c + ft * s, -r * ft], -1)
    alpha = _alpha(HAND_SENSOR, angle.astype(float), fn)
    through = np.stack([1 - alpha, 1 - alpha, 1 - alpha - HAND_SENSOR.bypass_moment * s**2], -1)
    np.testing.assert_allclose(per_contact, rigid * through, rtol=0, atol=FORCE_ATOL)


def test_quasi_static_push_reads_the_bypassed_force():
    """Hand-worked: a constant push f = 100 N at γ = 0 reads (1 - α_0 - α_stiff tanh(f /
    f_stiff)) f = (1 - 0.1 - 0.15 tanh(2/3)) · 100 = 81.258 N once the lag settles; at γ = 60°
    with f_t = 20 N: α = 0.1 + 0.2 · 0.75 + 0.0874 = 0.3374 on the force and
    M_z = -r_b f_t (1 - α - 0.3 · 0.75) = -0.33 · 20 · 0.4376 = -2.888 N·m."""
    geometry = BumperGeometry()
    n = 200  # 0.5 s at 400 Hz
    ramp = np.minimum(np.arange(n) / 8.0, 1.0)  # from rest to the constant push in 20 ms
    fn = np.stack([100.0 * ramp, 100.0 * ramp]).astype(np.float32)
    ft = np.stack([0.0 * ramp, 20.0 * ramp]).astype(np.float32)
    angle = np.array([0.0, math.radians(60.0)], np.float32)
    reading = np.asarray(cal.on_board_reading(
        HAND_SENSOR, geometry, jnp.asarray(angle), jnp.zeros(2), jnp.asarray(fn), jnp.asarray(ft),
        jnp.zeros((2, n, 6)), substeps=4, decimation=1))
    centre, side = reading[0, -1], reading[1, -1]
    np.testing.assert_allclose(centre[1], 81.258, rtol=SETTLED_RTOL * 10, atol=5e-3)
    np.testing.assert_allclose(centre[[0, 5]], 0.0, atol=FORCE_ATOL)
    rigid = np.asarray(contact_wrench(angle[1], 100.0, 20.0, geometry))
    np.testing.assert_allclose(side[:2], (1 - 0.33742) * rigid[:2], rtol=1e-4)
    np.testing.assert_allclose(side[5], -2.888, atol=2e-3)
    # Cross-talk: 5 % of f_n on F_z, and r_b times that on M_x, M_y (contact at h = 0).
    np.testing.assert_allclose(centre[2:5], [5.0, 1.65, 1.65], rtol=1e-5)


def test_contact_height_lever_arm():
    """M = r × F with r_S = (·, ·, -h) (z_S = -z_R): M_xS = h F_yS, M_yS = -h F_xS; and the
    simulator's reading uses BumperSensor.contact_height."""
    lagged = jnp.array([10.0, 20.0, 1.0])
    out = np.asarray(planar.sensor_output(HAND_SENSOR, BumperGeometry(), lagged, 0.0, 0.1,
                                          jnp.zeros(6), jnp.zeros(6)))
    np.testing.assert_allclose(out, [10.0, 20.0, 0.0, 2.0, -1.0, 1.0], rtol=1e-6)

    contact = planar.ContactInfo(normal_force=jnp.array([50.0]), friction_force=jnp.array([0.0]),
                                 angle=jnp.array([0.3]), penetration=jnp.zeros(1),
                                 on_arc=jnp.ones(1), force_world=jnp.zeros((1, 2)),
                                 point_robot=jnp.zeros((1, 2)))
    state = dataclasses.replace(_plant_state(), sensor=lagged)
    readings = []
    for h in (0.0, 0.1):
        plant = PlantParams(sensor=HAND_SENSOR.replace(contact_height=h))
        readings.append(np.asarray(planar.sensor_reading(plant, _Scenario(), state, contact,
                                                         jnp.zeros(6))))
    np.testing.assert_allclose(readings[1] - readings[0], [0, 0, 0, 2.0, -1.0, 0], atol=1e-5)


class _Scenario:
    sensor_offset = jnp.zeros(6)


def _plant_state():
    z = jnp.zeros
    return planar.PlantState(pose=z(3), velocity=z(2), ped_position=z((1, 2)),
                             ped_velocity=z((1, 2)), sensor=z(3), servo_integral=z(2), time=z(()))


# --- the generated data ------------------------------------------------------------------------


def test_reproducible_and_seeded(small):
    config, data = small
    again = cal.generate_calibration(config)
    assert data.keys() == again.keys()
    for name in data:
        for field in data[name]._fields:
            np.testing.assert_array_equal(getattr(data[name], field), getattr(again[name], field))
    other = cal.generate_calibration(dataclasses.replace(config, seed=config.seed + 1))
    for name in data:
        assert not np.array_equal(data[name].applied, other[name].applied), name
        assert not np.array_equal(data[name].measured, other[name].measured), name


def test_test_sets_use_their_own_random_streams(small):
    """With as many test as training repetitions, a shared stream would repeat the training
    recordings in the test sets; none may."""
    config, _ = small
    data = cal.generate_calibration(dataclasses.replace(config,
                                                        test_repetitions=config.repetitions))

    def recordings(d):
        return d.applied.reshape(d.num_sequences, -1)

    seen = np.concatenate([recordings(data["train"]), recordings(data["validation"])])
    for p in config.profiles:
        test = recordings(data[f"test_{p}"])
        assert not np.any(np.all(test[:, None] == seen[None], -1)), p


def test_split_sizes(small):
    config, data = small
    assert set(data) == {"train", "validation"} | {f"test_{p}" for p in config.profiles}
    grid = config.angle_count * len(config.heights)
    per_profile = grid * config.repetitions
    for p in config.profiles:
        n_val = np.sum(data["validation"].profile == p)
        n_train = np.sum(data["train"].profile == p)
        assert n_val == max(1, round(config.validation_fraction * per_profile))
        assert n_train + n_val == per_profile
        # By recording: every grid point has all its repetitions in train ∪ validation.
        points = np.concatenate([d.point[d.profile == p]
                                 for d in (data["train"], data["validation"])])
        _, counts = np.unique(points, axis=0, return_counts=True)
        assert counts.size == grid and np.all(counts == config.repetitions)
        test = data[f"test_{p}"]
        assert test.num_sequences == grid * config.test_repetitions
        assert np.all(test.profile == p)


def test_default_grid_splits_97_to_11():
    """The default grid, 9 angles × 4 heights × 3 repetitions = 108 recordings per profile,
    split 9:1 by recording: round(0.1 · 108) = 11 for validation, 97 for training (one short
    profile generated, the split does not depend on the duration)."""
    config = dataclasses.replace(cal.CalibrationConfig(), duration=1.0, profiles=("slow",))
    data = cal.generate_calibration(config)
    assert (data["train"].num_sequences, data["validation"].num_sequences) == (97, 11)
    assert data["test_slow"].num_sequences == 36  # one test recording per grid point


def test_sample_rate_and_applied_wrench(small):
    """200 Hz (every second 400 Hz sample) and applied = contact_wrench(γ, f_n, f_t) of the
    profile; the forces stay within the profile's documented ranges."""
    config, data = small
    samples = int(round(config.duration * SAMPLE_RATE))
    for p in config.profiles:
        test = data[f"test_{p}"]
        assert test.measured.shape == (test.num_sequences * samples, 6)
        fn, ft = cal.profile_forces(
            p, np.random.default_rng([config.seed, cal._STREAM_TEST, cal.PROFILES.index(p)]),
            test.num_sequences, config)
        assert fn.shape[1] == 2 * samples
        expected = np.asarray(contact_wrench(test.angle[:, None], fn[:, ::2].astype(np.float32),
                                             ft[:, ::2].astype(np.float32), config.geometry))
        np.testing.assert_allclose(test.applied, expected.reshape(-1, 3), rtol=0, atol=FORCE_ATOL)
        assert np.all(np.abs(ft) <= config.tangential_ratio * np.abs(fn) + 1e-9)
        if p == "pull":
            assert fn.max() <= 0.0 and fn.min() >= -config.pull_force
        elif p == "impulse":
            assert fn.min() >= 0.0 and fn.max() <= max(config.impulse_magnitudes)
        else:
            assert fn.min() >= 0.0 and fn.max() <= config.push_force


def test_decimation_keeps_every_second_sample():
    geometry = BumperGeometry()
    rng = np.random.default_rng(3)
    fn = jnp.asarray(np.cumsum(rng.normal(0, 3, (2, 80)), 1).astype(np.float32))
    ft = 0.2 * fn
    args = (HAND_SENSOR, geometry, jnp.array([0.2, -1.0]), jnp.array([0.0, 0.05]), fn, ft)
    full = np.asarray(cal.on_board_reading(*args, jnp.zeros((2, 80, 6)), decimation=1))
    half = np.asarray(cal.on_board_reading(*args, jnp.zeros((2, 40, 6)), decimation=2))
    np.testing.assert_array_equal(half, full[:, ::2])


def test_every_recording_starts_at_rest(small):
    config, data = small
    rest = 20  # the documented 0.1 s of zero force at 200 Hz
    assert cal.REST_TIME * SAMPLE_RATE == rest
    noise = np.array([config.sensor.force_noise] * 3 + [config.sensor.moment_noise] * 3)
    for name, d in data.items():
        starts = np.flatnonzero(np.r_[True, np.diff(d.sequence) != 0])
        head = (starts[:, None] + np.arange(rest)[None]).ravel()
        np.testing.assert_array_equal(d.applied[head], 0.0, err_msg=name)
        assert np.all(np.abs(d.measured[head]) <= NOISE_SIGMAS * noise), name
        # ... and then something is pushed (or pulled) in every recording.
        per_seq = np.abs(d.applied[:, :2]).reshape(d.num_sequences, -1, 2).max((1, 2))
        assert np.all(per_seq > 10.0), name


def test_bypass_depends_on_location_as_alpha(small):
    """SPEC §6: the reading is location-dependent. On slow (quasi-static) data the gain of
    the measured (F_x, F_y) on the applied one at each grid angle is the force-weighted
    1 - α(γ, f); the side reads markedly less than the centre."""
    config, data = small
    test, s = data["test_slow"], config.sensor
    gains = []
    for a, gamma in enumerate(cal.grid_angles(config)):
        rows = np.isin(test.sequence, np.flatnonzero(test.point[:, 0] == a))
        applied, measured = test.applied[rows, :2], test.measured[rows, :2]
        gain = np.sum(applied * measured) / np.sum(applied * applied)
        f2 = np.sum(applied * applied, 1)
        fn = applied[:, 0] * np.sin(gamma) + applied[:, 1] * np.cos(gamma)
        expected = np.sum((1 - _alpha(s, gamma, fn)) * f2) / np.sum(f2)
        assert abs(gain - expected) < QUASI_STATIC_GAIN_ATOL, (gamma, gain, expected)
        gains.append(gain)
    centre, side = gains[len(gains) // 2], min(gains[0], gains[-1])
    assert centre - side > 0.8 * s.bypass_side * math.sin(config.angle_half_width) ** 2


def test_measured_differs_from_applied_on_fast_profiles(small):
    """The raw F_x error is far above the sensor noise and grows towards the sides."""
    config, data = small
    test = data["test_fast"]
    err = test.measured[:, 0] - test.applied[:, 0]
    spread = []
    for a in range(config.angle_count):
        rows = np.isin(test.sequence, np.flatnonzero(test.point[:, 0] == a))
        spread.append(err[rows].std())
    centre, sides = spread[config.angle_count // 2], (spread[0], spread[-1])
    assert centre > 2 * config.sensor.force_noise  # f_t is bypassed too (F_x = -f_t at γ = 0)
    assert min(sides) > 10 * config.sensor.force_noise
    assert min(sides) > 3 * centre


def test_lag_visible_in_impulses(small):
    """Short impulses are delayed and attenuated by the τ lag beyond the quasi-static bypass:
    the measured F_y best matches the applied one delayed by ≥ 1 sample (τ = 10 ms ≈ 2
    samples), and every measured peak is well below (1 - α) × the applied peak. Without
    the lag (τ = 0) the same pulse reads the quasi-static value with no delay."""
    config, data = small
    test, s = data["test_impulse"], config.sensor
    rows = np.isin(test.sequence, np.flatnonzero(test.point[:, 0] == config.angle_count // 2))
    applied, measured = test.applied[rows, 1], test.measured[rows, 1]
    corr = [np.dot(applied[: applied.size - k], measured[k:]) for k in range(6)]
    assert np.argmax(corr) >= 1
    for q in range(test.num_sequences):
        rows = test.sequence == q
        a = np.hypot(test.applied[rows, 0], test.applied[rows, 1])
        m = np.hypot(test.measured[rows, 0], test.measured[rows, 1])
        quasi_static = 1 - _alpha(s, test.angle[q], a.max())
        assert m.max() < 0.92 * quasi_static * a.max(), q

    # Control: the same 20 ms pulse through a sensor with and without the lag.
    n = 80
    t = np.arange(n) / cal.GENERATION_RATE
    pulse = np.where((t >= 0.05) & (t < 0.07), 200.0 * np.sin(np.pi * (t - 0.05) / 0.02) ** 2, 0.0)
    fn = jnp.asarray(pulse[None].astype(np.float32))
    peaks = []
    for lag in (0.0, s.lag):
        out = np.asarray(cal.on_board_reading(s.replace(lag=lag), config.geometry,
                                              jnp.zeros(1), jnp.zeros(1), fn, 0.0 * fn,
                                              jnp.zeros((1, n, 6)), decimation=1))
        peaks.append((np.argmax(out[0, :, 1]), out[0, :, 1].max()))
    assert peaks[0][0] == np.argmax(pulse)
    np.testing.assert_allclose(peaks[0][1], (1 - _alpha(s, 0.0, 200.0)) * 200.0, rtol=1e-4)
    assert peaks[1][0] > peaks[0][0] and peaks[1][1] < 0.8 * peaks[0][1]


def test_write_calibration(tmp_path, small):
    config, data = small
    paths = cal.write_calibration(tmp_path / "out", data, config)
    names = {"train", "validation", "metadata"} | {f"test_{p}" for p in config.profiles}
    assert set(paths) == names
    for name, d in data.items():
        assert paths[name].name == f"{name}.npz"
        loaded, meta = load_dataset(paths[name])
        for field in d._fields:
            np.testing.assert_array_equal(getattr(loaded, field), getattr(d, field))
        assert meta["split"] == name
        assert cal.calibration_config_from_dict(meta["config"]) == config
    meta = json.loads(paths["metadata"].read_text())
    assert meta["format"] == "jaxslide-calibration" and meta["version"] == 1
    assert meta["sample_rate"] == 200.0 and "measured (N, 6)" in meta["description"]
    assert meta["files"]["train"]["sequences"] == data["train"].num_sequences
    np.testing.assert_allclose(meta["grid"]["angles"], cal.grid_angles(config))


# --- the mujoco source -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_mujoco(small):
    """The small config with source = "mujoco" (generated once: one compilation of the MJX
    reader, reused by the other mujoco tests, which keep its chunk and length)."""
    config, planar_data = small
    config = dataclasses.replace(config, source="mujoco")
    return config, cal.generate_calibration(config), planar_data


def _test_forces(config, profile):
    """The applied f_n, f_t (S, T) at 400 Hz of a profile's test set (its own stream)."""
    fn, ft = cal.profile_forces(profile, np.random.default_rng(
        [config.seed, cal._STREAM_TEST, cal.PROFILES.index(profile)]),
        config.angle_count * len(config.heights) * config.test_repetitions, config)
    return fn.astype(np.float32), ft.astype(np.float32)


def _noise_free_mount(config, data, profile):
    """The mujoco reading without noise of a profile's test recordings, (S, samples, 6)."""
    test = data[f"test_{profile}"]
    fn, ft = _test_forces(config, profile)
    zeros = np.zeros((test.num_sequences, config.samples, 6), np.float32)
    return cal.mount_reading(config.sensor, config.geometry, test.angle, test.height, fn, ft,
                             zeros, substeps=config.lag_substeps, chunk=cal._mount_chunk(config))


def test_mujoco_source_keeps_the_forces_and_changes_only_the_reading(small_mujoco):
    _, mujoco_data, planar_data = small_mujoco
    assert mujoco_data.keys() == planar_data.keys()
    for name, m in mujoco_data.items():
        p = planar_data[name]
        for field in ("applied", "sequence", "profile", "point", "angle", "height"):
            np.testing.assert_array_equal(getattr(m, field), getattr(p, field), err_msg=name)
        assert not np.array_equal(m.measured, p.measured), name


def test_mujoco_source_is_deterministic(small_mujoco):
    config, data, _ = small_mujoco  # (config, mujoco splits, planar splits)
    again = cal.generate_calibration(config)
    for name in data:
        for field in data[name]._fields:
            np.testing.assert_array_equal(getattr(again[name], field), getattr(data[name], field))


def test_mujoco_source_reads_the_planar_models_slow_profiles(small_mujoco):
    """Once the lag has settled, the mount's reading of the slow test profiles is the planar
    model's within the second-order bound of :data:`MOUNT_BOUND_MARGIN` on F_x, F_y, M_z, and
    equal on F_z (both: cross-talk and noise only). Control: a planar lag 10 % longer than the
    mount's τ breaks the bound."""
    config, mujoco_data, planar_data = small_mujoco
    s, g = config.sensor, config.geometry
    m, p = mujoco_data["test_slow"], planar_data["test_slow"]
    n, samples = m.num_sequences, config.samples
    fn, ft = _test_forces(config, "slow")
    u = np.asarray(planar.bumper_transmission(s, g, m.angle[:, None], fn, ft), np.float64)
    u2 = np.gradient(np.gradient(u, 1.0 / cal.GENERATION_RATE, axis=1),
                     1.0 / cal.GENERATION_RATE, axis=1)
    dt = 1.0 / (cal.GENERATION_RATE * config.lag_substeps)
    turn = np.abs(u[..., 2]).max() / (MOUNT_STIFFNESS * g.radius**2)  # [rad]
    bound = MOUNT_BOUND_MARGIN * (
        (s.shell_mass / MOUNT_STIFFNESS + s.lag * dt) * np.abs(u2).max((0, 1))
        + turn * np.array([1.0, 1.0, 0.0]) * np.abs(u[..., :2]).max()) + FORCE_ATOL
    settled = int(round((cal.REST_TIME + SETTLE_TIME) * SAMPLE_RATE))
    diff = (m.measured - p.measured).reshape(n, samples, 6)[:, settled:]
    worst = np.abs(diff[..., [0, 1, 5]]).max((0, 1))
    assert np.all(worst <= bound), (worst, bound)
    np.testing.assert_allclose(diff[..., 2], 0.0, atol=FORCE_ATOL)
    assert np.abs(u[..., :2]).max() > 50.0  # the profiles did push

    mount = _noise_free_mount(config, mujoco_data, "slow")
    longer = np.asarray(cal.on_board_reading(
        s.replace(lag=LAG_CONTROL * s.lag), g, jnp.asarray(m.angle), jnp.asarray(m.height),
        jnp.asarray(fn), jnp.asarray(ft), jnp.zeros((n, samples, 6)),
        substeps=config.lag_substeps))
    off = np.abs((mount - longer)[:, settled:][..., [0, 1, 5]]).max((0, 1))
    assert np.any(off > bound), (off, bound)


def test_mujoco_lever_arm_moments_are_instantaneous(small_mujoco):
    """The shell cannot roll or pitch on its mount: M_x, M_y are the mount's constraint
    moments, h F_yS and -h F_xS of the force *applied through the shell now* (the planar
    model lags them with F). Checked on the slow and impulse test sets against
    ``sensor_output`` of the unlagged transmitted wrench, within the shell's turn on its
    mount (M_z / (k r_b²) of |M|) and float32; the planar reading misses them on impulses by
    far more."""
    config, mujoco_data, _ = small_mujoco
    s, g = config.sensor, config.geometry
    for profile in ("slow", "impulse"):
        test = mujoco_data[f"test_{profile}"]
        fn, ft = _test_forces(config, profile)
        u = np.asarray(planar.bumper_transmission(s, g, test.angle[:, None], fn, ft))
        zeros = jnp.zeros((test.num_sequences, config.samples, 6))
        now = np.asarray(planar.sensor_output(s, g, jnp.asarray(u[:, ::cal.DECIMATION]),
                                              jnp.asarray(fn[:, ::cal.DECIMATION]),
                                              jnp.asarray(test.height)[:, None], jnp.zeros(6),
                                              zeros))
        mount = _noise_free_mount(config, mujoco_data, profile)
        turn = np.abs(u[..., 2]).max() / (MOUNT_STIFFNESS * g.radius**2)
        bound = turn * np.abs(now[..., 3:5]).max() + FORCE_ATOL
        np.testing.assert_allclose(mount[..., 3:5], now[..., 3:5], rtol=0, atol=bound,
                                   err_msg=profile)
        assert np.abs(now[..., 3:5]).max() > 5.0  # 10 cm above the origin: moments were there
        if profile == "impulse":
            lagged = np.asarray(cal.on_board_reading(
                s, g, jnp.asarray(test.angle), jnp.asarray(test.height), jnp.asarray(fn),
                jnp.asarray(ft), zeros, substeps=config.lag_substeps))
            assert np.abs(lagged[..., 3:5] - now[..., 3:5]).max() > 100 * bound
