"""A plant-calibration config (``configs/calibrate_plant.toml``) → :class:`CalibratePlantConfig`.

Top level: the fit's settings (:data:`FIT_RANGES`, ``estimator``, ``latencies``,
``parameters``, ``definitions``, ``primary``, ``nominal_start``); ``[targets]``: how the
paper's numbers are weighed (:data:`TARGET_RANGES`, ``low_speeds``, ``recovery_speeds``);
``[statistics]``: the per-run statistics' thresholds and surrogate widths
(:class:`jaxslide.identify.plant.StatisticsConfig`, :data:`STATISTICS_RANGES`). Unknown keys,
values out of range and cross-field conflicts are :class:`ConfigError` naming the field.
What the fit does with them: :mod:`jaxslide.identify.plant_run`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from jaxslide.config.read import load
from jaxslide.experiments.paper_speeds import PAPER_SPEEDS
from jaxslide.identify.plant import (DEFAULT_IDENTIFIED, DEFINITIONS, SENSOR_PARAMETERS,
                                     StatisticsConfig, check_names)
from jaxslide.ranges import Range
from jaxslide.validate import ConfigError, check_choice, check_choices, check_number, check_unknown

SECTION = "calibrate_plant"
#: Estimators the fit may put between sensor and controller (no weights needed).
ESTIMATORS = ("ideal", "raw")
#: Scalar fields at the top level.
FIT_RANGES = {
    "repetitions": Range(1, 50, True),
    "seed": Range(0, 2**31 - 1, True),
    "horizon": Range(2.0, 30.0),
    "substeps": Range(1, 16, True),
    "starts": Range(1, 32, True),
    "steps": Range(1, 10000, True),
    "learning_rate": Range(1e-4, 1.0),
    "gradient_clip": Range(1e-3, 1e4),
    "checkpoint_every": Range(1, 10000, True),
    "exact_every": Range(1, 10000, True),
}
#: Command latencies of the grid [control periods] and their count.
LATENCY_RANGE = Range(0, 40, True)
LATENCY_COUNT = Range(1, 12, True)
TARGET_RANGES = {
    "std_samples": Range(2, 10000, True),
    "peak_fraction": Range(0.0, 1.0),
    "peak_sigma": Range(1e-3, 1.0),
    "recovery_time": Range(0.1, 10.0),
}
STATISTICS_RANGES = {
    "band": Range(1.0, 100.0), "hold": Range(0.01, 2.0), "force_width": Range(0.1, 20.0),
    "contact_force": Range(0.0, 50.0), "contact_width": Range(0.01, 10.0),
    "peak_threshold": Range(10.0, 1000.0), "peak_width": Range(0.1, 50.0),
}


@dataclasses.dataclass(frozen=True)
class TargetSettings:
    """How the paper's numbers enter the loss (:func:`jaxslide.identify.plant.paper_targets`).

    std_samples: n of the standard error of Table II's std, std / √(2(n − 1)) (5: the
        paper's collisions per speed)
    peak_fraction, peak_sigma: "peak above 150 N in most runs": at least this fraction, σ
    recovery_time: [s] mean recovery below 1 m/s at most this
    low_speeds: speeds pooled into the "below 1 m/s" transient;  recovery_speeds: into the
        recovery target (subsets of PAPER_SPEEDS)
    """

    std_samples: int = 5
    peak_fraction: float = 0.6
    peak_sigma: float = 0.2
    recovery_time: float = 1.0
    low_speeds: tuple[float, ...] = (0.5, 0.75, 1.0)
    recovery_speeds: tuple[float, ...] = (0.5, 0.75)


@dataclasses.dataclass(frozen=True)
class CalibratePlantConfig:
    """Validated settings of ``jaxslide calibrate plant``.

    repetitions, seed: Experiment A's scenarios (per speed; jitter and noise seed)
    horizon [s], substeps: the simulation;  estimator: one of :data:`ESTIMATORS`
    latencies: the grid of ``SimConfig.latency_steps`` [control periods]
    parameters: identified names (:data:`jaxslide.identify.plant.PARAMETERS`)
    definitions: transient definitions fitted (each its own fit);  primary: the one whose
        fit is ``plant.json``
    starts: fits per (latency, definition): the hand-set plant first if ``nominal_start``,
        then scrambled Sobol points;  steps, learning_rate, gradient_clip: Adam on z
    checkpoint_every: Adam steps between checkpoints
    exact_every: Adam steps between the path points whose exact loss is evaluated (besides
        the start, the end and the lowest soft loss): the selection ranks by it
    """

    repetitions: int = 5
    seed: int = 0
    horizon: float = 6.0
    substeps: int = 4
    estimator: str = "ideal"
    latencies: tuple[int, ...] = (1, 3, 6)
    parameters: tuple[str, ...] = DEFAULT_IDENTIFIED
    definitions: tuple[str, ...] = DEFINITIONS
    primary: str = "settle"
    starts: int = 4
    nominal_start: bool = True
    steps: int = 40
    learning_rate: float = 0.08
    gradient_clip: float = 10.0
    checkpoint_every: int = 5
    exact_every: int = 5
    targets: TargetSettings = TargetSettings()
    statistics: StatisticsConfig = StatisticsConfig()

    def __post_init__(self):
        s = SECTION
        for name, r in FIT_RANGES.items():
            check_number(s, name, getattr(self, name), *r)
        check_choice(s, "estimator", self.estimator, ESTIMATORS)
        check_number(s, "len(latencies)", len(self.latencies), *LATENCY_COUNT)
        for i, v in enumerate(self.latencies):
            check_number(s, f"latencies[{i}]", v, *LATENCY_RANGE)
        if len(set(self.latencies)) != len(self.latencies):
            raise ConfigError(f"{s}.latencies = {list(self.latencies)} lists a value twice")
        check_names(self.parameters, f"{s}.parameters")
        sensed = [n for n in self.parameters if n in SENSOR_PARAMETERS]
        if sensed and self.estimator == "ideal":
            raise ConfigError(f"{s}.parameters lists {sensed} with estimator = 'ideal': the "
                              f"ideal estimator reads the rigid-bumper wrench, so the sensor "
                              f"model does not act (allowed: estimator = 'raw', or drop them)")
        check_choices(s, "definitions", self.definitions, DEFINITIONS)
        check_choice(s, "primary", self.primary, self.definitions)
        if not isinstance(self.nominal_start, bool):
            raise ConfigError(f"{s}.nominal_start: expected true or false, got "
                              f"{self.nominal_start!r}")
        t = self.targets
        for name, r in TARGET_RANGES.items():
            check_number(f"{s}.targets", name, getattr(t, name), *r)
        for name in ("low_speeds", "recovery_speeds"):
            check_choices(f"{s}.targets", name, getattr(t, name), PAPER_SPEEDS)
        for name, r in STATISTICS_RANGES.items():
            check_number(f"{s}.statistics", name, getattr(self.statistics, name), *r)
        if self.statistics.hold >= self.horizon:
            raise ConfigError(f"{s}.statistics.hold = {self.statistics.hold} must be shorter "
                              f"than horizon = {self.horizon}")


_FIELDS = {f.name for f in dataclasses.fields(CalibratePlantConfig)}
_INT_FIELDS = {n for n, r in FIT_RANGES.items() if r.integer}


def _number(section, name, value, r):
    value = check_number(section, name, value, *r)
    return value if r.integer else float(value)


def _list(section, name, value) -> tuple:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{section}.{name}: expected a list, got {value!r}")
    return tuple(value)


def calibrate_plant_config_from_dict(table: dict[str, Any]) -> CalibratePlantConfig:
    """Validate a calibrate-plant table (the whole TOML file). Unknown keys are errors."""
    table = dict(table)
    check_unknown(SECTION, table, _FIELDS)
    for name, r in FIT_RANGES.items():
        if name in table:
            table[name] = _number(SECTION, name, table[name], r)
    for name in ("latencies", "parameters", "definitions"):
        if name in table:
            table[name] = _list(SECTION, name, table[name])
    if "latencies" in table:
        table["latencies"] = tuple(check_number(SECTION, f"latencies[{i}]", v, *LATENCY_RANGE)
                                   for i, v in enumerate(table["latencies"]))
    if "targets" in table:
        sub = table["targets"]
        sec = f"{SECTION}.targets"
        if not isinstance(sub, dict):
            raise ConfigError(f"{sec}: must be a table, got {sub!r}")
        check_unknown(sec, sub, {f.name for f in dataclasses.fields(TargetSettings)})
        sub = dict(sub)
        for name, r in TARGET_RANGES.items():
            if name in sub:
                sub[name] = _number(sec, name, sub[name], r)
        for name in ("low_speeds", "recovery_speeds"):
            if name in sub:
                sub[name] = tuple(float(check_number(sec, f"{name}[{i}]", v, 0.0, 10.0))
                                  for i, v in enumerate(_list(sec, name, sub[name])))
        table["targets"] = TargetSettings(**sub)
    if "statistics" in table:
        sub = table["statistics"]
        sec = f"{SECTION}.statistics"
        if not isinstance(sub, dict):
            raise ConfigError(f"{sec}: must be a table, got {sub!r}")
        check_unknown(sec, sub, STATISTICS_RANGES)
        table["statistics"] = StatisticsConfig(**{
            k: _number(sec, k, v, STATISTICS_RANGES[k]) for k, v in sub.items()})
    return CalibratePlantConfig(**table)


def load_calibrate_plant_config(path: str | Path) -> CalibratePlantConfig:
    """Read and validate a calibrate-plant TOML file; errors name the file and the field."""
    return load(path, calibrate_plant_config_from_dict)


def config_to_dict(config: CalibratePlantConfig) -> dict[str, Any]:
    """The config as plain JSON values (inverse of :func:`calibrate_plant_config_from_dict`)."""
    out = dataclasses.asdict(config)
    for k, v in list(out.items()):
        if isinstance(v, tuple):
            out[k] = list(v)
    out["targets"] = {k: list(v) if isinstance(v, tuple) else v
                      for k, v in out["targets"].items()}
    return out
