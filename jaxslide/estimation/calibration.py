"""Calibration data from the simulator's own bumper models: the paper's procedure (SPEC §8).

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
``reference_force_noise`` / ``reference_moment_noise``, default 0). The on-board sensor's model
is the config's ``source``:

- ``planar`` (default): exactly what the planar simulator's sensor reads
  (:mod:`jaxslide.model.planar`, the same functions): the force is generated at 400 Hz, passes
  :func:`~jaxslide.model.planar.bumper_transmission` (location- and force-dependent bypass),
  the lag :func:`~jaxslide.model.planar.sensor_lag` (integrated in ``lag_substeps``
  backward-Euler sub-steps per 400 Hz period, the input linearly interpolated between
  samples; 4 sub-steps: 1.6 kHz, finer than the simulator's physics), and
  :func:`~jaxslide.model.planar.sensor_output` (cross-talk, the lever-arm moments of the
  contact height, the sensor's white noise) — :func:`on_board_reading`;
- ``mujoco``: what the MJX backend's sensor reads (:mod:`jaxslide.model.mjx_backend`): the
  robot's MJCF with the base held still, the contact's share through the shell
  (:func:`~jaxslide.model.mjx_backend.shell_wrench`, the same bypass) applied to the shell on
  its compliant mount, MJX stepping ``lag_substeps`` times per 400 Hz sample, MuJoCo's F/T
  sensor less the padding's damping, then the same cross-talk and noise —
  :func:`mount_reading`. The profiles, grid, random streams, noise draws and reference wrench
  are the planar source's, so the two differ only in the on-board reading: the mount is a
  mass-spring-damper (its mean delay is the same τ; they differ by (m_shell / k + τ dt) d²/dt²
  of the force) and its lever-arm moments M_x, M_y are instantaneous constraint moments.

The offset is calibrated away at start (SPEC §6), so it is left out. Both are then decimated
to 200 Hz by keeping every second sample (the samples at t = 0, 10 ms, …; no anti-alias
filter, as a plain decimation of the recording; the noise is drawn at 200 Hz directly).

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
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# load_calibration_config, calibration_config_from_dict and SOURCES are imported for the
# callers that use them from here (jaxslide/cli.py, tests/test_calibration.py, benchmarks).
from jaxslide.config.calibration import (GENERATION_RATE, PROFILES, SOURCES,  # noqa: F401
                                         CalibrationConfig, calibration_config_from_dict,
                                         config_to_dict, load_calibration_config)
from jaxslide.geometry import BumperGeometry, contact_wrench
from jaxslide.estimation.dataset import (DATASET_FORMAT, DATASET_VERSION, SAMPLE_RATE,
                                         CalibrationData, save_dataset)
from jaxslide.model import planar
from jaxslide.model.params import BumperSensor, PlantParams
from jaxslide.model.planar import bumper_transmission, sensor_lag, sensor_output

#: GENERATION_RATE (400 Hz, from the config module) is decimated by this to 200 Hz.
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


#: Mass [kg] and every principal inertia [kg·m²] of the base for the ``mujoco`` source: the
#: rig holds the robot still. Against 300 N and ~150 N·m about the axle the base accelerates
#: by < 3e-7 m/s² and 1.5e-7 rad/s², over a 20 s recording < 6e-5 m and 3e-5 rad: the sensor's
#: axes turn with the base by that, < 0.01 N on 300 N, far below its 0.5 N noise.
HELD_BASE_MASS = 1e9
#: Recordings per compiled ``mujoco`` call (bounds memory: each array is chunk × samples; the
#: default grid's 36 points make one chunk of a test set and three of a training profile).
MOUNT_CHUNK = 36


class _NoPedestrians(NamedTuple):
    """The scenario fields :func:`~jaxslide.model.mjx_backend.with_plant` reads, of a model
    without pedestrians."""

    ped_mass: jnp.ndarray


@functools.lru_cache(maxsize=8)
def _mount_reader(sensor: BumperSensor, geometry: BumperGeometry, substeps: int,
                  decimation: int, x64: bool):
    """The jitted ``mujoco`` reading of one chunk for this sensor, geometry and step (the MJX
    model is built here, concretely, and closed over: MJX needs its static fields concrete).
    The base is held by :data:`HELD_BASE_MASS` rather than a weld: the generated MJCF is the
    backend's own, unchanged, and its sensor path (the mount's joints to the base) is exactly
    the simulator's."""
    del x64  # part of the cache key: the model's float precision follows it
    # MuJoCo is imported only by the mujoco source (as the mjx backend is: stages.LAZY_BACKENDS).
    from jaxslide.model import mjx_backend
    mjx = mjx_backend.mjx

    plant = PlantParams(sensor=sensor, geometry=geometry)
    dt = 1.0 / (GENERATION_RATE * substeps)
    with jax.ensure_compile_time_eval():
        robot = mjx_backend.Robot(xml=mjx_backend.qolo_robot_mjcf(plant),
                                  source="Qolo (generated, calibration)")
        lay = mjx_backend.robot_layout(robot)
        c_model = mjx_backend.compile_model(0, dt, robot)
        model = mjx_backend.with_plant(mjx.put_model(c_model), plant,
                                       _NoPedestrians(ped_mass=jnp.zeros(0)), lay)
        model = model.replace(
            body_mass=model.body_mass.at[lay.base_body].set(HELD_BASE_MASS),
            body_inertia=model.body_inertia.at[lay.base_body].set(HELD_BASE_MASS))
        start = mjx.make_data(model)

    def contact(angle, normal_force, friction_force):
        """The planar ContactInfo of one contact at γ on the held robot (heading 0, R = W)."""
        s, c = jnp.sin(angle), jnp.cos(angle)
        one = lambda x: jnp.reshape(x, (1,))  # noqa: E731
        force = -normal_force * jnp.stack([c, s]) + friction_force * jnp.stack([-s, c])
        return planar.ContactInfo(
            normal_force=one(normal_force), friction_force=one(friction_force),
            angle=one(angle), penetration=jnp.zeros(1, force.dtype),
            on_arc=jnp.ones(1, force.dtype), force_world=force[None],
            point_robot=jnp.stack([geometry.offset + geometry.radius * c,
                                   geometry.radius * s])[None])

    def recording(angle, height, normal_force, friction_force):
        """(T, 6) → (⌈T / decimation⌉, 6) the sensor path's wrench of one recording."""
        held = plant.replace(sensor=plant.sensor.replace(contact_height=height))
        shell = jax.vmap(lambda fn, ft: mjx_backend.shell_wrench(
            held, contact(angle, fn, ft), 0.0))(normal_force, friction_force)  # (T, 6) W

        def applied(data, wrench):
            xfrc = jnp.zeros((lay.robot_nbody, 6), wrench.dtype).at[lay.bumper_body].set(wrench)
            return mjx.forward(model, data.replace(xfrc_applied=xfrc))

        def period(data, inputs):
            # Sub-step 0 starts at the sample: its forward pass (with the sample's force) is the
            # reading; mjx.sensor_acc touches only the sensors, so the others skip it.
            previous, current = inputs
            data = mjx.sensor_acc(model, applied(data, previous))
            wrench = mjx_backend.sensor_wrench(held, data.qpos, data.qvel, data.sensordata,
                                               robot)
            data = mjx.euler(model, data)

            def sub(data, fraction):
                between = previous + fraction * (current - previous)
                return mjx.euler(model, applied(data, between)), None

            fractions = jnp.arange(1, substeps, dtype=shell.dtype) / substeps
            data, _ = jax.lax.scan(sub, data, fractions)
            return data, wrench

        # The last period's end is never read: its force is held at the last sample.
        upcoming = jnp.concatenate([shell[1:], shell[-1:]])
        _, wrench = jax.lax.scan(period, start, (shell, upcoming))
        return wrench[::decimation]

    @jax.jit
    def read(angle, height, normal_force, friction_force, noise):
        wrench = jax.vmap(recording)(angle, height, normal_force, friction_force)
        sampled = normal_force[:, ::decimation]
        return (wrench + planar.crosstalk(sensor, geometry, sampled)
                + planar.noise_scale(sensor) * noise).astype(normal_force.dtype)

    return read


def mount_reading(sensor: BumperSensor, geometry: BumperGeometry, angle, height, normal_force,
                  friction_force, noise, *, substeps: int = 4, decimation: int = DECIMATION,
                  chunk: int | None = None) -> np.ndarray:
    """The on-board F/T reading of recordings at 400 Hz from the MJX backend's model: the
    ``mujoco`` source, the counterpart of :func:`on_board_reading` (same arguments and shapes).

    angle γ, height h: (S,) [rad], [m];  normal_force f_n, friction_force f_t: (S, T) at
    400 Hz [N], starting at rest;  noise: (S, ⌈T / decimation⌉, 6) standard-normal draws
    → (S, ⌈T / decimation⌉, 6) reading (offset-free) at samples 0, decimation, … (NumPy).

    Each recording is :func:`jaxslide.model.mjx_backend.qolo_mjcf` (no pedestrians, the
    sensor's and geometry's values; the mount's damping τ k from ``sensor.lag`` through
    :func:`~jaxslide.model.mjx_backend.with_plant`) with the base held
    (:data:`HELD_BASE_MASS`), at rest at the origin, heading 0. The contact (γ, f_n, f_t) at
    height h (``sensor.contact_height = h``) puts
    :func:`~jaxslide.model.mjx_backend.shell_wrench` on the shell; MJX steps ``substeps``
    times per 400 Hz sample (``mjx.forward``, ``mjx.euler``, as
    :func:`jaxslide.model.mjx_backend.step`), each sub-step's wrench linearly interpolated
    between the samples at its start (MuJoCo's forces are explicit). The reading at a sample
    is :func:`~jaxslide.model.mjx_backend.sensor_wrench` of that sample's forward pass (with
    ``mjx.sensor_acc``), plus the cross-talk of the sample's f_n and the noise, as
    :func:`~jaxslide.model.mjx_backend.sensor_reading` (no offset).

    Recordings are run ``chunk`` at a time (default ``min(S, MOUNT_CHUNK)``; the last chunk is
    padded with zero-force recordings, so every call has one compiled shape); a recording's
    reading does not depend on the others in its chunk.
    """
    count = int(np.shape(normal_force)[0])
    chunk = min(count, MOUNT_CHUNK) if chunk is None else int(chunk)
    read = _mount_reader(sensor, geometry, int(substeps), int(decimation),
                         bool(jax.config.jax_enable_x64))
    arrays = [np.asarray(x) for x in (angle, height, normal_force, friction_force, noise)]
    out = []
    for first in range(0, count, chunk):
        part = [x[first:first + chunk] for x in arrays]
        pad = chunk - part[0].shape[0]
        if pad:
            part = [np.concatenate([x, np.zeros((pad,) + x.shape[1:], x.dtype)]) for x in part]
        out.append(np.asarray(read(*map(jnp.asarray, part)))[:chunk - pad])
    return np.concatenate(out)


def _mount_chunk(config: CalibrationConfig) -> int:
    """Recordings per ``mujoco`` call for a config: one size for every profile and split (one
    compilation), whatever profiles are configured."""
    grid = config.angle_count * len(config.heights)
    return min(MOUNT_CHUNK, grid * max(config.repetitions, config.test_repetitions))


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
    if config.source == "mujoco":
        measured = mount_reading(config.sensor, config.geometry, angle, height, normal, friction,
                                 noise, substeps=config.lag_substeps, chunk=_mount_chunk(config))
    else:
        measured = on_board_reading(config.sensor, config.geometry, jnp.asarray(angle),
                                    jnp.asarray(height), jnp.asarray(normal),
                                    jnp.asarray(friction), jnp.asarray(noise),
                                    substeps=config.lag_substeps)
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
    "jaxslide calibration data (SPEC §8), generated from the simulator's bumper model (the "
    "config's source: planar = the planar sensor model, mujoco = the MJX model's mount). One .npz "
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
