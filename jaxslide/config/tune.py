"""A tune config (``configs/tune.toml``) → :class:`TuneConfig`, and the command line's
overrides of it (:func:`with_overrides`).

The run config tables of :mod:`jaxslide.config.run` (``[controller.gains]``: the starting
gains; ``[scenarios]``: the training distribution, ``count`` scenarios per step) plus::

    [tune]              # TuneSettings
    [objective]         # risk = "mean" | "cvar", cvar_fraction
    [objective.weights] # ObjectiveWeights (jaxslide/tune/objective.py)

What the settings do is described in :mod:`jaxslide.tune.tuner`, which runs the job.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from jaxslide.config.read import as_float, load, sub_table
from jaxslide.config.run import RunConfig, run_config_from_dict
from jaxslide.control.smooth import MODES
from jaxslide.ranges import OBJECTIVE, OBJECTIVE_WEIGHT, TUNE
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


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    run: RunConfig
    settings: TuneSettings = TuneSettings()
    objective: Objective = Objective()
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


def tune_config_from_dict(table: dict[str, Any], base: str | Path = ".") -> TuneConfig:
    """The tune config of a whole file's top-level table (``source`` left empty). base: the
    folder relative file paths in it are taken from."""
    table = dict(table)
    tune_table = sub_table(table, "tune", "")
    objective_table = sub_table(table, "objective", "")
    table.pop("tune", None)
    table.pop("objective", None)
    run = run_config_from_dict(table, base)
    if run.params.controller.kind != "sliding_ds":
        raise ConfigError(f"controller.kind = {run.params.controller.kind!r}: the tuner tunes "
                          f"the sliding_ds gains")
    return TuneConfig(run=run,
                      settings=TuneSettings(**settings_kwargs(tune_table, run.sim.planner)),
                      objective=objective_from_dict(objective_table))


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
    except ConfigError as e:
        raise ConfigError(f"command-line override: {e}") from None
    return dataclasses.replace(config, settings=dataclasses.replace(config.settings, **kwargs))
