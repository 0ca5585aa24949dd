"""A tune config (``configs/tune.toml``) → :class:`TuneConfig`, and the command line's
overrides of it (:func:`with_overrides`).

The run config tables of :mod:`jaxslide.config.run` (``[controller.gains]``: the starting
gains; ``[scenarios]``: the training distribution, ``count`` scenarios per step) plus::

    [tune]              # TuneSettings
    [objective]         # risk = "mean" | "cvar", cvar_fraction
    [objective.weights] # ObjectiveWeights (jaxslide/tune/objective.py)
    [tune.plants]       # optional: robust tuning over plants (TunePlants)

What the settings do is described in :mod:`jaxslide.tune.tuner`, which runs the job.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from jaxslide.config.read import as_float, load, sub_table
from jaxslide.config.run import RunConfig, run_config_from_dict
from jaxslide.control.smooth import MODES
from jaxslide.model.plant_file import LOOP_TABLE, loop_values, read_plant_table
from jaxslide.ranges import LOOP, OBJECTIVE, OBJECTIVE_WEIGHT, PLANT, TUNE, Range
from jaxslide.tune import gains as gain_map
from jaxslide.tune.objective import RISKS, TERMS, Objective, ObjectiveWeights, check_term_names
from jaxslide.validate import ConfigError, check_choice, check_number, check_unknown

METHODS = ("adam", "cmaes")
SCHEDULES = ("constant", "cosine")
#: Choice-valued [tune] fields.
TUNE_CHOICES = {"method": METHODS, "schedule": SCHEDULES, "eval_mode": MODES}


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    """The ``[tune]`` table (ranges: :data:`jaxslide.ranges.TUNE`).

    method: ``adam`` (gradients) or ``cmaes``;  gains: the names tuned: SPEC §4 gains, and
        the planner's tunable parameters as ``planner.<field>`` (``Planner.tunable``)
    steps: optimiser steps (CMA-ES: generations);  learning_rate: Adam's, on z
    schedule: ``constant`` or ``cosine`` (to ``tuner.COSINE_FLOOR`` × learning_rate at
        ``steps``)
    gradient_clip: global-norm clip;  eval_count: held-out scenarios
    eval_every, checkpoint_every: in steps;  eval_mode: controller mode of the evaluation
    seed: of the minibatch stream, the held-out set and CMA-ES
    population: CMA-ES candidates per generation;  sigma: CMA-ES initial step size on z
    scenario_clip: each scenario's gradient is clipped to this quantile of the batch's
        per-scenario gradient norms before averaging (1: the plain gradient of the objective;
        see :func:`jaxslide.tune.tuner.clipped_gradient`)
    screen: before optimising, score this many quasi-random gain sets (scrambled Sobol over
        the tuned gains' ranges) and the starting gains on one minibatch, and start from the
        best (0: start from the config's gains); for either method (see
        :func:`jaxslide.tune.tuner.screen_start`)
    patience, tolerance: stop once the best held-out objective has not improved by more than
        ``tolerance`` (relative) over ``patience`` evaluations in a row (0: run all steps)
    hard_set: a hard-set file (``worst.json`` of ``jaxslide falsify``; in a config file
        relative to its folder) whose scenarios are added to every training minibatch
        (:func:`jaxslide.tune.streams.minibatch`); "": none
    """

    method: str = "adam"
    gains: tuple[str, ...] = gain_map.DEFAULT_TUNED
    steps: int = 40
    learning_rate: float = 0.15
    schedule: str = "constant"
    gradient_clip: float = 1.0
    eval_count: int = 256
    eval_every: int = 5
    checkpoint_every: int = 5
    eval_mode: str = "exact"
    seed: int = 0
    population: int = 8
    sigma: float = 0.5
    scenario_clip: float = 0.5
    screen: int = 0
    patience: int = 0
    tolerance: float = 1e-3
    hard_set: str = ""


#: Ranges of the numbers of ``[tune.plants]``.
PLANTS_RANGES = {"draws": Range(1, 4096, True), "spread": Range(0.0, 1.0),
                 "seed": TUNE["seed"], "cvar_fraction": OBJECTIVE["cvar_fraction"],
                 "latency_steps": LOOP["latency_steps"]}
PLANTS_KEYS = ("files", "draws", "spread", "fields", "seed", "risk", "cvar_fraction",
               "latency_steps")


@dataclasses.dataclass(frozen=True)
class TunePlants:
    """The ``[tune.plants]`` table: robust tuning by domain randomisation over plants.

    files: plant files (README, "Plant files"; relative to the config's folder), each applied
        on top of the run's plant (the config's [plant] and ``--plant``)
    tables: the files' ``plant`` tables as read and checked
    draws: perturbed copies per file (draws × files plants in all)
    spread: each field of ``fields`` of each copy is the file's value × (1 + spread · u),
        u ~ U(-1, 1) (seeded by ``seed``), clipped to :data:`jaxslide.ranges.PLANT`
    fields: ``table.field`` names of PlantParams (e.g. ``servo.speed_bandwidth``)
    risk, cvar_fraction: how the (plants × scenarios) costs are combined, through
        :func:`jaxslide.tune.objective.aggregate` (default: the [objective]'s)
    latency_steps: the loop latency of every plant: the files' ``loop.latency_steps`` (which
        must agree: the latency is static) or, given here, this value (the files' then need
        not agree); None: the run's
    """

    files: tuple[str, ...]
    tables: tuple[dict, ...]
    draws: int = 1
    spread: float = 0.0
    fields: tuple[str, ...] = ()
    seed: int = 0
    risk: str = "mean"
    cvar_fraction: float = 0.1
    latency_steps: int | None = None

    @property
    def count(self) -> int:
        """Plants in all: files × draws."""
        return len(self.files) * self.draws


def plants_from_dict(table: dict[str, Any], base: str | Path, objective: Objective) -> TunePlants:
    """The validated ``[tune.plants]`` table; base: the folder the files are relative to;
    objective: the [objective] whose risk and cvar_fraction are the defaults."""
    section = "tune.plants"
    check_unknown(section, table, PLANTS_KEYS)
    files = table.get("files")
    if (not isinstance(files, (list, tuple)) or not files
            or not all(isinstance(f, str) and f for f in files)):
        raise ConfigError(f"{section}.files: expected a non-empty list of plant files, got "
                          f"{files!r}")
    paths = [Path(f) if Path(f).is_absolute() else Path(base) / f for f in files]
    tables = tuple(read_plant_table(p) for p in paths)
    kwargs: dict[str, Any] = {"files": tuple(str(p) for p in paths), "tables": tables,
                              "risk": objective.risk, "cvar_fraction": objective.cvar_fraction}
    for name, r in PLANTS_RANGES.items():
        if name in table:
            value = table[name] if r.integer else as_float(table[name])
            kwargs[name] = check_number(section, name, value, *r)
    if "risk" in table:
        kwargs["risk"] = check_choice(section, "risk", table["risk"], RISKS)
    fields = table.get("fields", [])
    if not isinstance(fields, (list, tuple)) or not all(isinstance(f, str) for f in fields):
        raise ConfigError(f"{section}.fields: expected a list of 'table.field' names, got "
                          f"{fields!r}")
    for f in fields:
        part, _, name = f.partition(".")
        if part not in PLANT or name not in PLANT[part]:
            raise ConfigError(f"{section}.fields: {f!r} is not a plant field (table.field, "
                              f"tables {sorted(PLANT)}; e.g. 'servo.speed_bandwidth')")
    if len(set(fields)) != len(fields):
        raise ConfigError(f"{section}.fields: {list(fields)} names a field more than once")
    kwargs["fields"] = tuple(fields)
    if kwargs.get("spread", 0.0) > 0.0 and not fields:
        raise ConfigError(f"{section}.spread = {kwargs['spread']:g} perturbs nothing: list the "
                          f"perturbed plant fields in {section}.fields")
    if "latency_steps" not in kwargs:
        latencies = {str(p): loop_values(t, f"{p}: plant").get("latency_steps")
                     for p, t in zip(paths, tables) if LOOP_TABLE in t}
        given = {v for v in latencies.values() if v is not None}
        if len(given) > 1 or (given and len(latencies) < len(paths)):
            raise ConfigError(
                f"{section}.files: the plant files' loop.latency_steps disagree ({latencies}; "
                f"files without it keep the run's): the latency is static, the same for every "
                f"plant; use files that agree, or set {section}.latency_steps (allowed: "
                f"[{LOOP['latency_steps'].lo}, {LOOP['latency_steps'].hi}])")
        if given:
            kwargs["latency_steps"] = given.pop()
    return TunePlants(**kwargs)


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    run: RunConfig
    settings: TuneSettings = TuneSettings()
    objective: Objective = Objective()
    plants: TunePlants | None = None  # [tune.plants]; None: the run's plant only
    hard_set: tuple | None = None  # the checked scenarios of settings.hard_set (read_hard_set)
    source: dict = dataclasses.field(default_factory=dict)  # the config as read


def settings_kwargs(table: dict[str, Any], planner: str = "linear_ds") -> dict[str, Any]:
    """The validated TuneSettings fields given in ``table`` (a ``[tune]`` table or the
    command line's overrides): choices, the tuned names (gains, and ``planner.<field>``
    parameters of the planner stage ``planner``), numbers in their ranges."""
    check_unknown("tune", table, [f.name for f in dataclasses.fields(TuneSettings)])
    kwargs: dict[str, Any] = {}
    for name, value in table.items():
        if name in TUNE_CHOICES:
            kwargs[name] = check_choice("tune", name, value, TUNE_CHOICES[name])
        elif name == "hard_set":
            if not isinstance(value, str) or not value:
                raise ConfigError(f"tune.hard_set: expected the path of a hard-set file "
                                  f"(worst.json of jaxslide falsify), got {value!r}")
            kwargs[name] = value
        elif name == "gains":
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"tune.gains: expected a list of names, got {value!r}")
            try:
                kwargs[name] = gain_map.check_tuned(value, planner)
            except ValueError as e:
                raise ConfigError(f"tune.{e}") from None
        else:
            r = TUNE[name]
            kwargs[name] = check_number("tune", name, value if r.integer else as_float(value), *r)
    return kwargs


def objective_from_dict(table: dict[str, Any]) -> Objective:
    """The [objective] table and its [objective.weights]."""
    weights_table = sub_table(table, "weights", "objective")
    table = {k: v for k, v in table.items() if k != "weights"}
    check_unknown("objective", table, ("risk", *OBJECTIVE))
    check_term_names(weights_table)
    check_unknown("objective.weights", weights_table, TERMS)
    weights = ObjectiveWeights(**{
        k: float(check_number("objective.weights", k, v, *OBJECTIVE_WEIGHT))
        for k, v in weights_table.items()})
    kwargs: dict[str, Any] = {"weights": weights}
    if "risk" in table:
        kwargs["risk"] = check_choice("objective", "risk", table["risk"], RISKS)
    for name, r in OBJECTIVE.items():
        if name in table:
            kwargs[name] = float(check_number("objective", name, table[name], *r))
    return Objective(**kwargs)


def with_hard_set(config: TuneConfig, path: str, base: str | Path = ".") -> TuneConfig:
    """``config`` with the hard set of ``path`` (relative to ``base``) read and checked
    (:func:`jaxslide.safety.falsify.read_hard_set`): its scenarios must have as many
    pedestrians as the config's collision scenarios (1 + bystanders)."""
    from jaxslide.safety.falsify import read_hard_set

    resolved = Path(path) if Path(path).is_absolute() else Path(base) / path
    try:
        entries = read_hard_set(resolved)
    except ConfigError as e:
        raise ConfigError(f"tune.hard_set: {e}") from None
    sc = config.run.scenarios
    if sc.family != "collision":
        raise ConfigError(f"tune.hard_set = {path!r}: hard sets are collision scenarios; the "
                          f"config has scenarios.family = {sc.family!r} (allowed: 'collision')")
    if 1 + entries[0]["bystanders"] != 1 + sc.bystanders:
        raise ConfigError(f"tune.hard_set = {path!r}: its scenarios have "
                          f"{entries[0]['bystanders']} bystanders, the config's "
                          f"scenarios.bystanders = {sc.bystanders} (allowed: the same count)")
    settings = dataclasses.replace(config.settings, hard_set=str(resolved))
    return dataclasses.replace(config, settings=settings, hard_set=entries)


def tune_config_from_dict(table: dict[str, Any], base: str | Path = ".") -> TuneConfig:
    """The tune config of a whole file's top-level table (``source`` left empty). base: the
    folder relative file paths in it are taken from."""
    table = dict(table)
    tune_table = sub_table(table, "tune", "")
    objective_table = sub_table(table, "objective", "")
    plants_table = sub_table(tune_table, "plants", "tune") if "plants" in tune_table else None
    tune_table.pop("plants", None)
    table.pop("tune", None)
    table.pop("objective", None)
    run = run_config_from_dict(table, base)
    if run.params.controller.kind != "sliding_ds":
        raise ConfigError(f"controller.kind = {run.params.controller.kind!r}: the tuner tunes "
                          f"the sliding_ds gains")
    objective = objective_from_dict(objective_table)
    plants = None if plants_table is None else plants_from_dict(plants_table, base, objective)
    config = TuneConfig(run=run,
                        settings=TuneSettings(**settings_kwargs(tune_table, run.sim.planner)),
                        objective=objective, plants=plants)
    if config.settings.hard_set:
        config = with_hard_set(config, config.settings.hard_set, base)
    return config


def load_tune_config(path) -> TuneConfig:
    """Read and validate a tune config file; errors name the file and the field."""
    def parse(table):
        return dataclasses.replace(tune_config_from_dict(table, Path(path).parent), source=table)
    return load(path, parse)


def with_overrides(config: TuneConfig, **settings) -> TuneConfig:
    """``config`` with the given [tune] settings replaced (``None``: not given), each checked
    exactly as in a config file, so that ``--steps 0`` fails as ``steps = 0`` does. The
    recorded ``source`` (the file as read) is kept."""
    given = {k: v for k, v in settings.items() if v is not None}
    if not given:
        return config
    try:
        kwargs = settings_kwargs(given, config.run.sim.planner)
        hard_set = kwargs.pop("hard_set", None)
        config = dataclasses.replace(config,
                                     settings=dataclasses.replace(config.settings, **kwargs))
        if hard_set is not None:  # relative to the working folder
            config = with_hard_set(config, hard_set)
    except ConfigError as e:
        raise ConfigError(f"command-line override: {e}") from None
    return config
