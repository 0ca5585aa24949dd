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

Run ``jaxslide estimator generate --config configs/calibration.toml --out DIR``; the config
(:class:`CalibrationConfig`) is read and checked by :mod:`jaxslide.config.calibration`.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# load_calibration_config and calibration_config_from_dict are imported for the callers
# that use them from here (jaxslide/cli.py, tests/test_calibration.py).
from jaxslide.config.calibration import (PROFILES, CalibrationConfig,  # noqa: F401
                                         calibration_config_from_dict, config_to_dict,
                                         load_calibration_config)
from jaxslide.geometry import BumperGeometry, contact_wrench
from jaxslide.estimation.dataset import (DATASET_FORMAT, DATASET_VERSION, SAMPLE_RATE,
                                         CalibrationData, save_dataset)
from jaxslide.model.params import BumperSensor
from jaxslide.model.planar import bumper_transmission, sensor_lag, sensor_output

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
