"""A run config (``configs/default.toml``) → :class:`RunConfig`: the simulator's parameters,
static settings and scenario distribution.

Its tables, every field optional (the defaults are those of the dataclasses;
``configs/default.toml`` spells them all out)::

    [scenarios]     # ScenarioConfig: how many collision scenarios, which conditions
    [simulation]    # SimConfig: horizon [s], substeps, latency_steps, estimator, and the
                    # estimator's files: estimator_weights (lstm) or svr (prefix)
    [controller]    # kind, mode, temperature, speed_bound, hysteresis
    [controller.gains]   # SlidingDSGains, each within GAIN_RANGES (SPEC §4), F_r ≤ F_a ≤ F_n
    [planner]       # the planner stage's parameters (its params_type's fields)
    [plant]         # file = a plant file, then [plant.robot|servo|contact|sensor|geometry|
                    # pedestrian] fields (PlantParams) and [plant.loop] latency_steps
                    # (jaxslide.model.plant_file)

The tune config holds these same tables (:mod:`jaxslide.config.tune`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from jaxslide.config.read import as_float, load, sub_table
from jaxslide.control.smooth import MODES
from jaxslide.control.sliding_ds import CONTROLLERS, SPEED_BOUNDS, ControllerParams, SlidingDSGains
from jaxslide.model.plant_file import plant_from_config
from jaxslide.model.scenarios import ScenarioConfig
from jaxslide.ranges import CONTROLLER, GAIN_RANGES, SIMULATION
from jaxslide.simulate import SimConfig, SimParams
from jaxslide.stages import ESTIMATORS, PLANNERS, backend_names
from jaxslide.validate import ConfigError, check_choice, check_number, check_unknown

#: [simulation] fields naming the learned estimator's files, per estimator; relative paths
#: are taken from the config file's folder.
ESTIMATOR_FILES = {"estimator_weights": "lstm", "svr": "svr"}


@dataclasses.dataclass(frozen=True)
class RunConfig:
    params: SimParams
    sim: SimConfig
    scenarios: ScenarioConfig


def check_gains(gains: SlidingDSGains, section: str = "controller.gains") -> SlidingDSGains:
    """The order of the force thresholds, F_r ≤ F_a ≤ F_n: below F_a the law switches itself
    off before reaching the force it regulates to; above F_a, F_r would release it before it
    engages (with hysteresis). Returns ``gains``."""
    fr, fa, fn = (float(g) for g in (gains.release_force, gains.activation_force,
                                     gains.force_limit))
    if fr > fa:
        raise ConfigError(f"{section}.release_force = {fr} must not exceed "
                          f"activation_force = {fa} (allowed: release_force ≤ activation_force)")
    if fn < fa:
        raise ConfigError(f"{section}.force_limit = {fn} must not be below "
                          f"activation_force = {fa} (allowed: force_limit ≥ activation_force)")
    return gains


def gains_from_dict(table: dict[str, Any], section: str = "controller.gains") -> SlidingDSGains:
    """SlidingDSGains from a table; each gain within its SPEC §4 range, and
    :func:`check_gains`."""
    check_unknown(section, table, GAIN_RANGES)
    values = {k: float(check_number(section, k, v, *GAIN_RANGES[k])) for k, v in table.items()}
    return check_gains(SlidingDSGains(**values), section)


def controller_from_dict(table: dict[str, Any]) -> ControllerParams:
    """The [controller] table and its [controller.gains]."""
    gains = gains_from_dict(sub_table(table, "gains", "controller"))
    table = {k: v for k, v in table.items() if k != "gains"}
    check_unknown("controller", table, ("kind", "mode", "speed_bound", "hysteresis", *CONTROLLER))
    kwargs: dict[str, Any] = {}
    for name, choices in (("kind", CONTROLLERS), ("mode", MODES), ("speed_bound", SPEED_BOUNDS)):
        if name in table:
            kwargs[name] = check_choice("controller", name, table[name], choices)
    for name, r in CONTROLLER.items():
        if name in table:
            kwargs[name] = float(check_number("controller", name, table[name], *r))
    if "hysteresis" in table:
        if not isinstance(table["hysteresis"], bool):
            raise ConfigError(f"controller.hysteresis: expected true or false, got "
                              f"{table['hysteresis']!r}")
        kwargs["hysteresis"] = table["hysteresis"]
    return ControllerParams(sliding=gains, **kwargs)


def simulation_from_dict(table: dict[str, Any], base: str | Path = ".") -> SimConfig:
    """The [simulation] table, less the estimator's files; SimConfig checks the ranges and the
    robot MJCF ``mjcf`` (a path, relative to ``base``, the config file's folder)."""
    table = {k: v for k, v in table.items() if k not in ESTIMATOR_FILES}
    stages = {"estimator": ESTIMATORS, "backend": backend_names(), "planner": PLANNERS}
    check_unknown("simulation", table, (*SIMULATION, *stages, "mjcf"))
    kwargs = {k: as_float(v) if not SIMULATION[k].integer else v
              for k, v in table.items() if k in SIMULATION}
    for name, registry in stages.items():
        if name in table:
            kwargs[name] = check_choice("simulation", name, table[name], sorted(registry))
    if "mjcf" in table:
        if not isinstance(table["mjcf"], str) or not table["mjcf"]:
            raise ConfigError(f"simulation.mjcf: expected a path, got {table['mjcf']!r}")
        kwargs["mjcf"] = str((Path(base) / table["mjcf"]).resolve())
    try:
        return SimConfig(**kwargs)
    except ValueError as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"simulation: {e}") from None


def scenario_config_from_dict(table: dict[str, Any]) -> ScenarioConfig:
    """The [scenarios] table; ScenarioConfig checks the ranges. Unknown keys are errors (a
    typo must not pass)."""
    fields = {f.name: f for f in dataclasses.fields(ScenarioConfig)}
    check_unknown("scenarios", table, fields)
    values = {}
    for name, value in table.items():
        if "tuple" in str(fields[name].type):
            if not isinstance(value, list):
                raise ConfigError(f"scenarios.{name}: expected a list, got {value!r}")
            value = tuple(value)
        values[name] = value
    return ScenarioConfig(**values)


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


RUN_TABLES = ("scenarios", "simulation", "controller", "planner", "plant")


def planner_from_dict(table: dict[str, Any], planner: str):
    """SimParams.planner for the planner stage ``planner`` from the [planner] table: its
    parameter type (``Planner.params_type``) with the table's fields (numbers; unknown keys are
    errors naming the field and listing the planner's), checked by the type itself."""
    from jaxslide.stages import get_planner

    params_type = get_planner(planner).params_type
    fields = {f.name: f for f in dataclasses.fields(params_type)
              if not f.metadata.get("static")}
    check_unknown("planner", table, fields)
    try:
        return params_type(**{k: as_float(v) for k, v in table.items()})
    except (TypeError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"planner ({planner}): {e}") from None


def run_config_from_dict(data: dict[str, Any], base: str | Path = ".") -> RunConfig:
    """The run config of a whole file's top-level table. base: folder that relative file
    paths in the config are taken from."""
    check_unknown("config", data, RUN_TABLES)
    scenarios, simulation, controller, planner, plant = (sub_table(data, k, "")
                                                         for k in RUN_TABLES)
    sim = simulation_from_dict(simulation, base)
    weights = estimator_weights_from_dict(simulation, sim.estimator, Path(base))
    plant, loop = plant_from_config(plant, base)
    for name, value in loop.items():
        if name in simulation and simulation[name] != value:
            raise ConfigError(f"simulation.{name} = {simulation[name]} contradicts the plant's "
                              f"loop.{name} = {value}: give it in one place")
    sim = dataclasses.replace(sim, **loop) if loop else sim
    return RunConfig(
        params=SimParams(controller=controller_from_dict(controller), estimator=weights,
                         planner=planner_from_dict(planner, sim.planner), plant=plant),
        sim=sim,
        scenarios=scenario_config_from_dict(scenarios),
    )


def load_run_config(path: str | Path) -> RunConfig:
    """Read and validate a run config file; errors name the file and the field."""
    return load(path, run_config_from_dict, base=Path(path).parent)
