"""Calibration data from the simulator's own bumper model: the paper's procedure (SPEC §8).

A known force is pushed (or pulled) through a reference F/T sensor onto the bumper at a grid
of points: ``angle_count`` contact angles γ evenly spread over ±``angle_half_width`` (default
9 within ±80° of the front; the sensed arc is ±90°,
:data:`jaxslide.model.planar.ARC_HALF_WIDTH`)
× ``heights`` above the sensor origin (default -0.05, 0, 0.05, 0.10 m: the shin-height band
of the shell around the sensor). Per grid point and profile type there are ``repetitions``
recordings of ``duration`` seconds for training + validation (the paper: 3 × 60 s; default
3 × 20 s) and ``test_repetitions`` more per profile for the separate test sets.

Force profiles (normal force f_n ≥ 0 pushes into the bumper; all start at rest, with zero
force for :data:`REST_TIME`, then ramp in smoothly over 1 / (highest frequency)):

- ``slow``: smooth random magnitude, a sum of sinusoids at 0.1–1 Hz, from 0 to a peak drawn
  in [0.5, 1] × ``push_force`` (150 N);
- ``fast``: the same at 1–5 Hz;
- ``impulse``: sin² pulses 20–80 ms long of a magnitude drawn from ``impulse_magnitudes``
  (50, 100, 200, 300 N), separated by 0.3–0.8 s of rest;
- ``pull``: the bumper pulled outward, f_n from 0 down to -[0.5, 1] × ``pull_force`` (60 N),
  0.1–1 Hz.

Every profile has a tangential (friction-like) component f_t = μ(t) f_n with μ a smooth
random ratio at 0.05–0.5 Hz spanning ±``tangential_ratio`` (0.3), so that M_z is excited.

Both sensors see the same contact. The reference sensor reads the rigid wrench
``contact_wrench(γ, f_n, f_t)`` (SPEC §2; no bypass, no lag, optionally its own white noise
``reference_force_noise`` / ``reference_moment_noise``, default 0). The on-board sensor reads
exactly what the simulator's sensor reads (:mod:`jaxslide.model.planar`, the same functions):
the force is generated at 400 Hz, passes :func:`~jaxslide.model.planar.bumper_transmission`
(location- and force-dependent bypass), the lag :func:`~jaxslide.model.planar.sensor_lag`
(integrated in ``lag_substeps`` backward-Euler sub-steps per 400 Hz period, the input
linearly interpolated between samples; 4 sub-steps: 1.6 kHz, finer than the simulator's
physics), and :func:`~jaxslide.model.planar.sensor_output` (cross-talk, the lever-arm
moments of the contact height, the sensor's white noise). The offset is calibrated away at
start (SPEC §6), so it is left out. Both are then decimated to 200 Hz by keeping every second
sample (the samples at t = 0, 10 ms, …; no anti-alias filter, as a plain decimation of the
recording; the noise is drawn at 200 Hz directly).

Splits: the training recordings are split 9:1 (``validation_fraction``) into ``train`` and
``validation`` by recording (never inside one), stratified by profile, seeded. The test sets
``test_<profile>`` come from their own random streams. Every random draw is NumPy's
``default_rng`` seeded with ``(seed, stream, profile)``, so the same config gives
bit-identical arrays, and a profile's data does not depend on which other profiles are
configured.

Files (:func:`write_calibration`, one directory): ``train.npz``, ``validation.npz``,
``test_<profile>.npz`` (each a :class:`~jaxslide.estimation.dataset.CalibrationData` in the
format of :mod:`jaxslide.estimation.dataset`, its metadata the split name and the config) and
``metadata.json`` (format, version, this description, the config, the grid and the size of
each file).

Run ``jaxslide estimator generate --config configs/calibration.toml --out DIR``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.geometry import BumperGeometry, contact_wrench
from jaxslide.estimation.dataset import (DATASET_FORMAT, DATASET_VERSION, SAMPLE_RATE,
                                         CalibrationData, save_dataset)
from jaxslide.model.params import BumperSensor, PlantParams
from jaxslide.model.planar import (ARC_HALF_WIDTH, bumper_transmission, sensor_lag,
                                   sensor_output)
from jaxslide.model.scenarios import load_config
from jaxslide.validate import ConfigError, check_choices, check_number, check_unknown

PROFILES = ("slow", "fast", "impulse", "pull")
#: Rate of the calibration recording [Hz]; decimated by :data:`DECIMATION` to 200 Hz.
GENERATION_RATE = 400.0
DECIMATION = 2
#: Zero force at the start of every recording [s] (the runtime calibrates the offset then).
REST_TIME = 0.1
#: Frequency band of the smooth random force magnitude per profile [Hz].
PROFILE_BANDS = {"slow": (0.1, 1.0), "fast": (1.0, 5.0), "pull": (0.1, 1.0)}
#: Band of the tangential ratio μ(t) [Hz].
TANGENTIAL_BAND = (0.05, 0.5)
#: Sinusoids summed in each smooth random signal.
SMOOTH_COMPONENTS = 6
#: Per-recording peak of slow / fast / pull as a fraction of push_force / pull_force.
PEAK_FRACTION = (0.5, 1.0)
#: Impulse length [s] and the rest between impulses [s].
IMPULSE_WIDTH = (0.02, 0.08)
IMPULSE_GAP = (0.3, 0.8)
#: Random stream ids (the second entry of the seed tuple).
_STREAM_TRAIN, _STREAM_TEST, _STREAM_SPLIT = 0, 1, 2

SENSOR_RANGES = {
    "shell_mass": (0.0, 10.0), "bypass_base": (0.0, 1.0), "bypass_side": (0.0, 1.0),
    "bypass_stiffening": (0.0, 1.0), "stiffening_force": (1.0, 1e4), "bypass_moment": (0.0, 1.0),
    "lag": (0.0, 1.0), "crosstalk": (0.0, 1.0), "force_noise": (0.0, 100.0),
    "moment_noise": (0.0, 10.0), "offset_scale": (0.0, 1000.0), "contact_height": (-0.5, 0.5),
}
GEOMETRY_RANGES = {"radius": (0.05, 2.0), "offset": (-2.0, 2.0)}


@dataclasses.dataclass(frozen=True)
class CalibrationConfig:
    """Validated calibration-generator settings (a ``configs/calibration*.toml`` file).

    angle_count: contact angles of the grid;  angle_half_width: they span ±this [rad]
    heights: contact heights above the sensor origin (along z_R) [m]
    profiles: profile types, a subset of :data:`PROFILES`
    duration: length of each recording [s]
    repetitions: recordings per grid point and profile for train + validation
    test_repetitions: recordings per grid point for each profile's test set
    validation_fraction: share of the training recordings held out (by recording)
    seed: random seed of everything
    push_force: largest slow / fast push [N];  pull_force: largest pull [N]
    impulse_magnitudes: impulse peak forces [N]
    tangential_ratio: largest |f_t / f_n| [-]
    reference_force_noise, reference_moment_noise: the reference sensor's white noise std
        [N], [N·m] (0: exact)
    lag_substeps: backward-Euler sub-steps of the sensor lag per 400 Hz sample
    sensor, geometry: the bumper sensor and geometry (default: ``PlantParams()``'s)
    """

    angle_count: int = 9
    angle_half_width: float = math.radians(80.0)
    heights: tuple[float, ...] = (-0.05, 0.0, 0.05, 0.10)
    profiles: tuple[str, ...] = PROFILES
    duration: float = 20.0
    repetitions: int = 3
    test_repetitions: int = 1
    validation_fraction: float = 0.1
    seed: int = 0
    push_force: float = 150.0
    pull_force: float = 60.0
    impulse_magnitudes: tuple[float, ...] = (50.0, 100.0, 200.0, 300.0)
    tangential_ratio: float = 0.3
    reference_force_noise: float = 0.0
    reference_moment_noise: float = 0.0
    lag_substeps: int = 4
    sensor: BumperSensor = PlantParams().sensor
    geometry: BumperGeometry = PlantParams().geometry

    def __post_init__(self):
        sec = "calibration"
        check_number(sec, "angle_count", self.angle_count, 1, 64, integer=True)
        check_number(sec, "angle_half_width", self.angle_half_width, 0.0, float(ARC_HALF_WIDTH))
        if not 1 <= len(self.heights) <= 16:
            raise ConfigError(f"{sec}.heights: expected 1 to 16 heights, got {len(self.heights)}")
        for i, h in enumerate(self.heights):
            check_number(sec, f"heights[{i}]", h, -0.3, 0.3)
        check_choices(sec, "profiles", self.profiles, PROFILES)
        if len(set(self.profiles)) != len(self.profiles):
            raise ConfigError(f"{sec}.profiles = {list(self.profiles)} lists a profile twice")
        check_number(sec, "duration", self.duration, 1.0, 600.0)
        check_number(sec, "repetitions", self.repetitions, 1, 100, integer=True)
        check_number(sec, "test_repetitions", self.test_repetitions, 1, 100, integer=True)
        check_number(sec, "validation_fraction", self.validation_fraction, 0.01, 0.5)
        check_number(sec, "seed", self.seed, 0, 2**31 - 1, integer=True)
        check_number(sec, "push_force", self.push_force, 1.0, 2000.0)
        check_number(sec, "pull_force", self.pull_force, 1.0, 2000.0)
        if not 1 <= len(self.impulse_magnitudes) <= 16:
            raise ConfigError(f"{sec}.impulse_magnitudes: expected 1 to 16 magnitudes, got "
                              f"{len(self.impulse_magnitudes)}")
        for i, m in enumerate(self.impulse_magnitudes):
            check_number(sec, f"impulse_magnitudes[{i}]", m, 1.0, 2000.0)
        check_number(sec, "tangential_ratio", self.tangential_ratio, 0.0, 1.0)
        check_number(sec, "reference_force_noise", self.reference_force_noise, 0.0, 100.0)
        check_number(sec, "reference_moment_noise", self.reference_moment_noise, 0.0, 10.0)
        check_number(sec, "lag_substeps", self.lag_substeps, 1, 64, integer=True)
        _check_sensor(f"{sec}.sensor", self.sensor)
        for name, (lo, hi) in GEOMETRY_RANGES.items():
            check_number(f"{sec}.geometry", name, getattr(self.geometry, name), lo, hi)
        per_profile = self.angle_count * len(self.heights) * self.repetitions
        if per_profile < 2:
            raise ConfigError(f"{sec}: angle_count × len(heights) × repetitions = {per_profile} "
                              f"recordings per profile; at least 2 are needed to split "
                              f"train and validation")

    @property
    def samples(self) -> int:
        """Samples per recording at 200 Hz."""
        return int(round(self.duration * SAMPLE_RATE))


def _check_sensor(section: str, sensor: BumperSensor) -> None:
    for name, (lo, hi) in SENSOR_RANGES.items():
        check_number(section, name, getattr(sensor, name), lo, hi)
    worst = sensor.bypass_base + sensor.bypass_side + sensor.bypass_stiffening
    if worst >= 1.0:
        raise ConfigError(f"{section}: bypass_base + bypass_side + bypass_stiffening = {worst} "
                          f"must stay below 1 (the sensor must see part of every force)")


_TUPLE_FIELDS = ("heights", "profiles", "impulse_magnitudes")


def calibration_config_from_dict(table: dict[str, Any]) -> CalibrationConfig:
    """Validate a calibration table; ``sensor`` and ``geometry`` sub-tables override fields of
    :class:`BumperSensor` and :class:`BumperGeometry`. Unknown keys are errors."""
    table = dict(table)
    check_unknown("calibration", table, [f.name for f in dataclasses.fields(CalibrationConfig)])
    for name, ranges in (("sensor", SENSOR_RANGES), ("geometry", GEOMETRY_RANGES)):
        if name in table:
            sub = table[name]
            if not isinstance(sub, dict):
                raise ConfigError(f"calibration.{name}: must be a table, got {sub!r}")
            check_unknown(f"calibration.{name}", sub, ranges)
            values = {k: float(check_number(f"calibration.{name}", k, v, *ranges[k]))
                      for k, v in sub.items()}
            table[name] = dataclasses.replace(_default(name), **values)
    for name in _TUPLE_FIELDS:
        if name in table:
            if not isinstance(table[name], (list, tuple)):
                raise ConfigError(f"calibration.{name}: expected a list, got {table[name]!r}")
            table[name] = tuple(_as_float(v) if name != "profiles" else v for v in table[name])
    for name in _FLOAT_FIELDS:
        if name in table:
            table[name] = _as_float(table[name])
    return CalibrationConfig(**table)


_FLOAT_FIELDS = [f.name for f in dataclasses.fields(CalibrationConfig) if f.type == "float"]


def _as_float(value):
    """TOML ``20`` for a float field is 20.0; anything else is left to the range check."""
    return float(value) if isinstance(value, int) and not isinstance(value, bool) else value


def _default(name: str):
    return {f.name: f.default for f in dataclasses.fields(CalibrationConfig)}[name]


def load_calibration_config(path: str | Path) -> CalibrationConfig:
    """Read and validate a calibration TOML file; errors name the file and the field."""
    try:
        return calibration_config_from_dict(load_config(path))
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def config_to_dict(config: CalibrationConfig) -> dict[str, Any]:
    """The config as plain JSON/TOML values (inverse of :func:`calibration_config_from_dict`)."""
    out = dataclasses.asdict(config)
    for name in _TUPLE_FIELDS:
        out[name] = list(out[name])
    return out


def grid_angles(config: CalibrationConfig) -> np.ndarray:
    """(A,) contact angles γ of the grid [rad], evenly within ±angle_half_width."""
    if config.angle_count == 1:
        return np.zeros(1)
    # Scaling a symmetric linspace keeps the grid exactly symmetric about γ = 0.
    return config.angle_half_width * np.linspace(-1.0, 1.0, config.angle_count)


def _smooth_random(rng: np.random.Generator, count: int, time: np.ndarray, band) -> np.ndarray:
    """(count, T) sums of sinusoids with log-uniform frequencies in ``band`` [Hz], random
    phases and amplitudes, scaled per row to [0, 1]."""
    lo, hi = band
    freq = np.exp(rng.uniform(np.log(lo), np.log(hi), (count, SMOOTH_COMPONENTS)))
    phase = rng.uniform(0.0, 2.0 * np.pi, (count, SMOOTH_COMPONENTS))
    amplitude = rng.uniform(0.5, 1.0, (count, SMOOTH_COMPONENTS))
    x = np.zeros((count, time.size))
    for k in range(SMOOTH_COMPONENTS):
        x += amplitude[:, k, None] * np.sin(2.0 * np.pi * freq[:, k, None] * time
                                            + phase[:, k, None])
    lo_x, hi_x = x.min(1, keepdims=True), x.max(1, keepdims=True)
    return (x - lo_x) / np.maximum(hi_x - lo_x, 1e-12)


def _ramp_in(time: np.ndarray, ramp: float) -> np.ndarray:
    """(T,) 0 until REST_TIME, then sin² up to 1 over ``ramp`` seconds."""
    u = np.clip((time - REST_TIME) / ramp, 0.0, 1.0)
    return np.sin(0.5 * np.pi * u) ** 2


def _impulses(rng: np.random.Generator, count: int, time: np.ndarray,
              magnitudes) -> np.ndarray:
    """(count, T) trains of sin² pulses separated by rest, the first after REST_TIME."""
    duration = time[-1] + 1.0 / GENERATION_RATE
    k_max = int(math.ceil(duration / (IMPULSE_GAP[0] + IMPULSE_WIDTH[0]))) + 1
    width = rng.uniform(*IMPULSE_WIDTH, (count, k_max))
    gap = rng.uniform(*IMPULSE_GAP, (count, k_max))
    peak = np.asarray(magnitudes, float)[rng.integers(0, len(magnitudes), (count, k_max))]
    start = REST_TIME + np.cumsum(gap, 1) + np.concatenate(
        [np.zeros((count, 1)), np.cumsum(width, 1)[:, :-1]], 1)
    # One sorted search over all recordings: recording i lives at times shifted by i × span.
    span = duration + IMPULSE_GAP[1] * k_max + IMPULSE_WIDTH[1] * k_max + 1.0
    shift = span * np.arange(count)[:, None]
    pulse = np.searchsorted((start + shift).ravel(), (time[None, :] + shift).ravel(),
                            side="right").reshape(count, time.size) - 1
    own = (pulse // k_max) == np.arange(count)[:, None]
    pulse = np.clip(pulse, 0, None)
    phase = (time[None, :] - start.ravel()[pulse]) / width.ravel()[pulse]
    inside = own & (phase >= 0.0) & (phase < 1.0)
    return np.where(inside, peak.ravel()[pulse] * np.sin(np.pi * phase) ** 2, 0.0)


def profile_forces(profile: str, rng: np.random.Generator, count: int,
                   config: CalibrationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Applied normal and tangential force of ``count`` recordings of one profile type at
    400 Hz: (count, T), (count, T) [N], f_n ≥ 0 pushing (negative for ``pull``)."""
    n400 = config.samples * DECIMATION
    time = np.arange(n400) / GENERATION_RATE
    if profile == "impulse":
        normal = _impulses(rng, count, time, config.impulse_magnitudes)
    else:
        band = PROFILE_BANDS[profile]
        sign, scale = (-1.0, config.pull_force) if profile == "pull" else (1.0, config.push_force)
        peak = scale * rng.uniform(*PEAK_FRACTION, (count, 1))
        shape = _smooth_random(rng, count, time, band) * _ramp_in(time, 1.0 / band[1])
        normal = sign * peak * shape
    ratio = config.tangential_ratio * (
        2.0 * _smooth_random(rng, count, time, TANGENTIAL_BAND) - 1.0)
    return normal, ratio * normal


@functools.partial(jax.jit, static_argnames=("substeps", "decimation"))
def on_board_reading(sensor: BumperSensor, geometry: BumperGeometry, angle, height, normal_force,
                     friction_force, noise, *, substeps: int = 4, decimation: int = DECIMATION):
    """The on-board F/T reading of recordings at 400 Hz, the simulator's sensor model.

    angle γ, height h: (S,) [rad], [m];  normal_force f_n, friction_force f_t: (S, T) at
    400 Hz [N], starting at rest;  noise: (S, ⌈T / decimation⌉, 6) standard-normal draws
    → (S, ⌈T / decimation⌉, 6) reading (offset-free) at samples 0, decimation, …

    The lag runs ``substeps`` :func:`sensor_lag` steps per sample with the transmitted wrench
    linearly interpolated between samples; the lag state starts at zero.
    """
    dtype = normal_force.dtype
    dt = jnp.asarray(1.0 / (GENERATION_RATE * substeps), dtype)
    transmitted = bumper_transmission(sensor, geometry, angle[:, None], normal_force,
                                      friction_force)  # (S, T, 3)
    u = jnp.swapaxes(transmitted, 0, 1)  # (T, S, 3): scan over time

    def period(lagged, inputs):
        previous, current = inputs
        for j in range(1, substeps + 1):
            between = previous + (j / substeps) * (current - previous)
            lagged = sensor_lag(sensor, lagged, between, dt)
        return lagged, lagged

    _, lagged = jax.lax.scan(period, jnp.zeros_like(u[0]), (u[:-1], u[1:]))
    lagged = jnp.concatenate([jnp.zeros_like(u[:1]), lagged])[::decimation]
    lagged = jnp.swapaxes(lagged, 0, 1)
    return sensor_output(sensor, geometry, lagged, normal_force[:, ::decimation],
                         height[:, None], jnp.zeros(6, dtype), noise)


def _recordings(config: CalibrationConfig, stream: int, profile: str, repetitions: int):
    """Applied and measured arrays of every grid point × repetition of one profile type."""
    pid = PROFILES.index(profile)
    angles, heights = grid_angles(config), np.asarray(config.heights, float)
    a_idx, h_idx, _ = np.meshgrid(np.arange(angles.size), np.arange(heights.size),
                                  np.arange(repetitions), indexing="ij")
    a_idx, h_idx = a_idx.ravel(), h_idx.ravel()
    count = a_idx.size
    normal, friction = profile_forces(profile, np.random.default_rng([config.seed, stream, pid]),
                                      count, config)
    noise_rng = np.random.default_rng([config.seed, stream, pid, 1])
    noise = noise_rng.standard_normal((count, config.samples, 6), np.float32)
    angle = angles[a_idx].astype(np.float32)
    height = heights[h_idx].astype(np.float32)
    normal, friction = normal.astype(np.float32), friction.astype(np.float32)
    measured = on_board_reading(config.sensor, config.geometry, jnp.asarray(angle),
                                jnp.asarray(height), jnp.asarray(normal), jnp.asarray(friction),
                                jnp.asarray(noise), substeps=config.lag_substeps)
    applied = contact_wrench(jnp.asarray(angle)[:, None], normal[:, ::DECIMATION],
                             friction[:, ::DECIMATION], config.geometry)
    applied = np.array(applied, np.float32)
    if config.reference_force_noise > 0 or config.reference_moment_noise > 0:
        ref_rng = np.random.default_rng([config.seed, stream, pid, 2])
        scale = np.array([config.reference_force_noise, config.reference_force_noise,
                          config.reference_moment_noise], np.float32)
        applied += scale * ref_rng.standard_normal(applied.shape, np.float32)
    return dict(measured=np.asarray(measured, np.float32), applied=applied,
                profile=np.full(count, profile), point=np.stack([a_idx, h_idx], 1).astype(np.int32),
                angle=angle, height=height)


def _dataset(parts: list[dict], select: list[np.ndarray]) -> CalibrationData:
    """Stack the selected recordings of each part into one CalibrationData."""
    fields = {k: np.concatenate([p[k][s] for p, s in zip(parts, select)]) for k in parts[0]}
    count, samples = fields["measured"].shape[:2]
    return CalibrationData(
        measured=fields["measured"].reshape(count * samples, 6),
        applied=fields["applied"].reshape(count * samples, 3),
        sequence=np.repeat(np.arange(count, dtype=np.int32), samples),
        profile=fields["profile"], point=fields["point"], angle=fields["angle"],
        height=fields["height"])


def generate_calibration(config: CalibrationConfig = CalibrationConfig()
                         ) -> dict[str, CalibrationData]:
    """The calibration splits: ``train``, ``validation`` and ``test_<profile>`` for each
    configured profile. Same config → bit-identical arrays."""
    parts = [_recordings(config, _STREAM_TRAIN, p, config.repetitions) for p in config.profiles]
    train, validation = [], []
    for p, part in zip(config.profiles, parts):
        count = part["profile"].size
        n_val = min(count - 1, max(1, int(round(config.validation_fraction * count))))
        order = np.random.default_rng([config.seed, _STREAM_SPLIT, PROFILES.index(p)]
                                      ).permutation(count)
        validation.append(np.sort(order[:n_val]))
        train.append(np.sort(order[n_val:]))
    out = {"train": _dataset(parts, train), "validation": _dataset(parts, validation)}
    for p in config.profiles:
        part = _recordings(config, _STREAM_TEST, p, config.test_repetitions)
        out[f"test_{p}"] = _dataset([part], [np.arange(part["profile"].size)])
    return out


FORMAT_DESCRIPTION = (
    "jaxslide calibration data (SPEC §8), generated from the simulator's bumper model. One .npz "
    "per split (train, validation, test_<profile>), keys: format, version, metadata (JSON), "
    "measured (N, 6) float32 raw on-board F/T reading (Fx, Fy, Fz, Mx, My, Mz) in frame S, "
    "offset removed [N, N·m]; applied (N, 3) float32 reference-sensor (Fx, Fy, Mz) in S "
    "[N, N·m]; sequence (N,) int32 recording id 0..S-1, contiguous, time order, 200 Hz; "
    "profile (S,) str; point (S, 2) int32 (angle index, height index) into grid; "
    "angle (S,) float32 contact angle [rad]; height (S,) float32 contact height above the "
    "sensor origin [m]. See jaxslide/estimation/dataset.py and calibration.py.")


def write_calibration(directory: str | Path, datasets: dict[str, CalibrationData],
                      config: CalibrationConfig) -> dict[str, Path]:
    """Write every split to ``<directory>/<name>.npz`` and ``metadata.json``; returns the paths
    by name (``"metadata"`` for the JSON)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    settings = config_to_dict(config)
    paths = {name: save_dataset(directory / f"{name}.npz", data,
                                {"split": name, "config": settings})
             for name, data in datasets.items()}
    metadata = {
        "format": DATASET_FORMAT, "version": DATASET_VERSION, "description": FORMAT_DESCRIPTION,
        "sample_rate": SAMPLE_RATE, "generation_rate": GENERATION_RATE,
        "grid": {"angles": grid_angles(config).tolist(), "heights": list(config.heights)},
        "config": settings,
        "files": {name: {"file": p.name, "sequences": datasets[name].num_sequences,
                         "samples": int(datasets[name].sequence.shape[0])}
                  for name, p in paths.items()},
    }
    paths["metadata"] = directory / "metadata.json"
    paths["metadata"].write_text(json.dumps(metadata, indent=2, ensure_ascii=False) + "\n")
    return paths
