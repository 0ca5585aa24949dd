"""A calibration config (``configs/calibration*.toml``) → :class:`CalibrationConfig`.

The file's top level holds the fields of :class:`CalibrationConfig` (ranges:
:data:`jaxslide.ranges.CALIBRATION`), with optional ``[sensor]`` and ``[geometry]`` tables
that override fields of the bumper's :class:`~jaxslide.model.params.BumperSensor` and
:class:`~jaxslide.geometry.BumperGeometry`. ``source`` picks the model of the on-board sensor
(:data:`SOURCES`). What the generator does with them: :mod:`jaxslide.estimation.calibration`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from jaxslide.config.read import as_float, load
from jaxslide.estimation.dataset import SAMPLE_RATE
from jaxslide.geometry import BumperGeometry
from jaxslide.model.params import BumperSensor, PlantParams
from jaxslide.ranges import CALIBRATION, CALIBRATION_LENGTHS, GEOMETRY, SENSOR
from jaxslide.validate import (ConfigError, check_choice, check_choices, check_entries,
                               check_fields, check_number, check_unknown)

#: Rate of the calibration recording [Hz] (decimated to the dataset's 200 Hz).
GENERATION_RATE = 400.0
#: Force profile types of a recording (see :mod:`jaxslide.estimation.calibration`).
PROFILES = ("slow", "fast", "impulse", "pull")
#: Models of the on-board reading: ``planar`` the planar sensor model (bypass, first-order lag,
#: cross-talk, noise: :mod:`jaxslide.model.planar`); ``mujoco`` the MJX backend's shell on its
#: compliant mount, read by MuJoCo's F/T sensor (:mod:`jaxslide.model.mjx_backend`).
SOURCES = ("planar", "mujoco")
#: Largest ω dt of the mount (ω = √(k / m_shell), dt = 1 / (400 Hz × lag_substeps)) for the
#: ``mujoco`` source: the spring is explicit in MuJoCo's Euler step, stable for ω dt < 2;
#: below 1 the step's frequency error 2 arcsin(ω dt / 2) / (ω dt) - 1 stays under 5 %. The
#: defaults give 0.29 (0.9 kg, 4 sub-steps).
MOUNT_STEP_LIMIT = 1.0
#: Sub-tables of a calibration config: the dataclass each overrides and its ranges.
SUB_TABLES = {"sensor": SENSOR, "geometry": GEOMETRY}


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
    lag_substeps: sub-steps per 400 Hz sample: of the sensor lag's backward Euler
        (``planar``), or of MJX's physics (``mujoco``; 4: 1.6 kHz)
    source: the model of the on-board reading, one of :data:`SOURCES`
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
    source: str = "planar"
    sensor: BumperSensor = PlantParams().sensor
    geometry: BumperGeometry = PlantParams().geometry

    def __post_init__(self):
        sec = "calibration"
        check_fields(sec, self, CALIBRATION, [k for k in CALIBRATION if k not in _TUPLE_FIELDS])
        for name, length in CALIBRATION_LENGTHS.items():
            n = len(getattr(self, name))
            if not length.lo <= n <= length.hi:
                raise ConfigError(f"{sec}.{name}: expected {length.lo} to {length.hi} entries, "
                                  f"got {n}")
            check_entries(sec, name, getattr(self, name), *CALIBRATION[name])
        check_choices(sec, "profiles", self.profiles, PROFILES)
        if len(set(self.profiles)) != len(self.profiles):
            raise ConfigError(f"{sec}.profiles = {list(self.profiles)} lists a profile twice")
        check_choice(sec, "source", self.source, SOURCES)
        _check_sensor(f"{sec}.sensor", self.sensor)
        check_fields(f"{sec}.geometry", self.geometry, GEOMETRY)
        if self.source == "mujoco":
            _check_mount_step(sec, self.sensor, self.lag_substeps)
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
    check_fields(section, sensor, SENSOR)
    worst = sensor.bypass_base + sensor.bypass_side + sensor.bypass_stiffening
    if worst >= 1.0:
        raise ConfigError(f"{section}: bypass_base + bypass_side + bypass_stiffening = {worst} "
                          f"must stay below 1 (the sensor must see part of every force)")


def _check_mount_step(section: str, sensor: BumperSensor, substeps: int) -> None:
    """The ``mujoco`` source's physics step must resolve the shell on its mount."""
    from jaxslide.model.mjx_backend import MOUNT_STIFFNESS  # imports MuJoCo: only when used

    dt = 1.0 / (GENERATION_RATE * substeps)
    if sensor.shell_mass <= 0.0:
        raise ConfigError(f"{section}.sensor.shell_mass = {sensor.shell_mass}: source = "
                          f"'mujoco' needs a shell of positive mass on its mount")
    omega_dt = math.sqrt(MOUNT_STIFFNESS / sensor.shell_mass) * dt
    if omega_dt >= MOUNT_STEP_LIMIT:
        raise ConfigError(
            f"{section}: source = 'mujoco' with sensor.shell_mass = {sensor.shell_mass} kg and "
            f"lag_substeps = {substeps}: the mount's ω dt = {omega_dt:.3g} must stay below "
            f"{MOUNT_STEP_LIMIT} (raise lag_substeps or the shell mass)")


_TUPLE_FIELDS = ("heights", "profiles", "impulse_magnitudes")
_FLOAT_FIELDS = [f.name for f in dataclasses.fields(CalibrationConfig) if f.type == "float"]
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(CalibrationConfig)}


def calibration_config_from_dict(table: dict[str, Any]) -> CalibrationConfig:
    """Validate a calibration table; ``sensor`` and ``geometry`` sub-tables override fields of
    :class:`BumperSensor` and :class:`BumperGeometry`. Unknown keys are errors."""
    table = dict(table)
    check_unknown("calibration", table, _DEFAULTS)
    for name, ranges in SUB_TABLES.items():
        if name in table:
            sub = table[name]
            if not isinstance(sub, dict):
                raise ConfigError(f"calibration.{name}: must be a table, got {sub!r}")
            check_unknown(f"calibration.{name}", sub, ranges)
            values = {k: float(check_number(f"calibration.{name}", k, v, *ranges[k]))
                      for k, v in sub.items()}
            table[name] = dataclasses.replace(_DEFAULTS[name], **values)
    for name in _TUPLE_FIELDS:
        if name in table:
            if not isinstance(table[name], (list, tuple)):
                raise ConfigError(f"calibration.{name}: expected a list, got {table[name]!r}")
            table[name] = tuple(as_float(v) if name != "profiles" else v for v in table[name])
    for name in _FLOAT_FIELDS:
        if name in table:
            table[name] = as_float(table[name])
    return CalibrationConfig(**table)


def load_calibration_config(path: str | Path) -> CalibrationConfig:
    """Read and validate a calibration TOML file; errors name the file and the field."""
    return load(path, calibration_config_from_dict)


def config_to_dict(config: CalibrationConfig) -> dict[str, Any]:
    """The config as plain JSON/TOML values (inverse of :func:`calibration_config_from_dict`)."""
    out = dataclasses.asdict(config)
    for name in _TUPLE_FIELDS:
        out[name] = list(out[name])
    return out
