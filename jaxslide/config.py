"""The one validated boundary from a run config file (TOML) to pytrees (STYLE.md rule 4).

A run config has up to three tables; every field is optional and defaults to the value
below (``configs/default.toml`` spells them all out)::

    [scenarios]     # ScenarioConfig: how many collision scenarios, which conditions
    [simulation]    # SimConfig: horizon [s], substeps, latency_steps, estimator, and the
                    # estimator's files: estimator_weights (lstm) or svr (prefix)
    [controller]    # kind, mode, temperature, speed_bound, hysteresis
    [controller.gains]   # SlidingDSGains, each within GAIN_RANGES (SPEC §4)

Unknown keys and out-of-range values raise :class:`ConfigError` naming the field, the value
and the allowed range, before anything is traced.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from jaxslide.control.smooth import MODES
from jaxslide.control.sliding_ds import (CONTROLLERS, GAIN_RANGES, SPEED_BOUNDS, ControllerParams,
                                         SlidingDSGains)
from jaxslide.estimation.estimators import ESTIMATORS
from jaxslide.model.scenarios import ScenarioConfig, load_config, scenario_config_from_dict
from jaxslide.simulate import SimConfig, SimParams
from jaxslide.validate import ConfigError, check_choice, check_number, check_unknown

SIMULATION_RANGES = {"horizon": (0.01, 600.0), "substeps": (1, 64), "latency_steps": (0, 100)}


@dataclasses.dataclass(frozen=True)
class RunConfig:
    params: SimParams
    sim: SimConfig
    scenarios: ScenarioConfig


def gains_from_dict(table: dict[str, Any], section: str = "controller.gains") -> SlidingDSGains:
    """SlidingDSGains from a table; each gain must lie in its SPEC §4 range."""
    check_unknown(section, table, GAIN_RANGES)
    values = {k: float(check_number(section, k, v, *GAIN_RANGES[k])) for k, v in table.items()}
    gains = SlidingDSGains(**values)
    if gains.release_force > gains.activation_force:
        raise ConfigError(f"{section}.release_force = {gains.release_force} must not exceed "
                          f"activation_force = {gains.activation_force}")
    return gains


def controller_from_dict(table: dict[str, Any]) -> ControllerParams:
    table = dict(table)
    gains = gains_from_dict(table.pop("gains", {}))
    known = ("kind", "mode", "temperature", "speed_bound", "hysteresis")
    check_unknown("controller", table, known)
    kwargs: dict[str, Any] = {}
    if "kind" in table:
        kwargs["kind"] = check_choice("controller", "kind", table["kind"], CONTROLLERS)
    if "mode" in table:
        kwargs["mode"] = check_choice("controller", "mode", table["mode"], MODES)
    if "speed_bound" in table:
        kwargs["speed_bound"] = check_choice("controller", "speed_bound", table["speed_bound"],
                                        SPEED_BOUNDS)
    if "temperature" in table:
        kwargs["temperature"] = float(check_number("controller", "temperature", table["temperature"],
                                              1e-4, 100.0))
    if "hysteresis" in table:
        if not isinstance(table["hysteresis"], bool):
            raise ConfigError(f"controller.hysteresis: expected true or false, got "
                              f"{table['hysteresis']!r}")
        kwargs["hysteresis"] = table["hysteresis"]
    return ControllerParams(sliding=gains, **kwargs)


def simulation_from_dict(table: dict[str, Any]) -> SimConfig:
    table = {k: v for k, v in table.items() if k not in ESTIMATOR_FILES}
    known = (*SIMULATION_RANGES, "estimator")
    check_unknown("simulation", table, known)
    kwargs: dict[str, Any] = {}
    for name, (lo, hi) in SIMULATION_RANGES.items():
        if name in table:
            kwargs[name] = check_number("simulation", name, table[name], lo, hi,
                                   integer=name != "horizon")
    if "horizon" in kwargs:
        kwargs["horizon"] = float(kwargs["horizon"])
    if "estimator" in table:
        kwargs["estimator"] = check_choice("simulation", "estimator", table["estimator"],
                                      sorted(ESTIMATORS))
    return SimConfig(**kwargs)


#: [simulation] fields naming the learned estimator's files, per estimator; relative paths
#: are taken from the config file's folder.
ESTIMATOR_FILES = {"estimator_weights": "lstm", "svr": "svr"}


def estimator_weights_from_dict(table: dict[str, Any], estimator: str, base: Path):
    """SimParams.estimator for ``estimator`` from the [simulation] table's file fields."""
    for field, owner in ESTIMATOR_FILES.items():
        if field in table and owner != estimator:
            raise ConfigError(f"simulation.{field} is only used with estimator = {owner!r} "
                              f"(estimator is {estimator!r})")
        if field in table and not isinstance(table[field], str):
            raise ConfigError(f"simulation.{field}: expected a path, got {table[field]!r}")
    try:
        if estimator == "lstm":
            from jaxslide.estimation.lstm import load_weights
            if "estimator_weights" not in table:
                raise ConfigError("simulation.estimator = 'lstm' needs estimator_weights = "
                                  "\"FILE\" (from jaxslide estimator train or import-tflite)")
            return load_weights(base / table["estimator_weights"])
        if estimator == "svr":
            from jaxslide.estimation.svr import load_svr
            if "svr" not in table:
                raise ConfigError("simulation.estimator = 'svr' needs svr = \"PREFIX\" "
                                  "(PREFIX_Fx.npz, PREFIX_Fy.npz, PREFIX_Tz.npz)")
            return load_svr(base / table["svr"])
    except (ValueError, FileNotFoundError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"simulation: {e}") from None
    return None


def run_config_from_dict(data: dict[str, Any], base: str | Path = ".") -> RunConfig:
    """base: folder that relative file paths in the config are taken from."""
    check_unknown("config", data, ("scenarios", "simulation", "controller"))
    for key in data:
        if not isinstance(data[key], dict):
            raise ConfigError(f"config: [{key}] must be a table, got {data[key]!r}")
    sim = simulation_from_dict(data.get("simulation", {}))
    weights = estimator_weights_from_dict(data.get("simulation", {}), sim.estimator, Path(base))
    return RunConfig(
        params=SimParams(controller=controller_from_dict(data.get("controller", {})),
                         estimator=weights),
        sim=sim,
        scenarios=scenario_config_from_dict(data.get("scenarios", {})),
    )


def load_run_config(path: str | Path) -> RunConfig:
    """Read and validate a run config file; errors name the file and the field."""
    try:
        return run_config_from_dict(load_config(path), base=Path(path).parent)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
