"""Gain tuning through the batched simulation: the tuning job, from config to tuned gains.

``jaxslide tune --config configs/tune.toml --out DIR`` runs :func:`tune`. The config holds
the run config tables of :mod:`jaxslide.config` — ``[scenarios]`` (the training
distribution; ``count`` scenarios per step), ``[simulation]``, ``[controller]`` and
``[controller.gains]`` (the starting gains) — plus::

    [tune]              # TuneSettings: method, gains, steps, learning_rate, ...
    [objective]         # risk = "mean" | "cvar", cvar_fraction
    [objective.weights] # ObjectiveWeights (jaxslide/tune/objective.py)

Each optimiser step draws a fresh minibatch from the seeded generator (seed derived from
(tune.seed, step); :mod:`jaxslide.tune.streams`) and hands it to the optimiser named by
``tune.method`` (:mod:`jaxslide.tune.optimizers`, one ``(init, step)`` pair each, built by
:func:`make_optimizer`): ``adam`` differentiates the objective (:mod:`jaxslide.tune.objective`)
through the whole closed loop in the controller's ``smooth`` mode
(:func:`jaxslide.tune.gradient.training_gradient`) and moves the unconstrained gains
(:mod:`jaxslide.tune.gains`) by Adam (constant or cosine-decayed step); ``cmaes`` scores one
generation (``population`` candidates) on the same objective, minibatches and bounds. With
``screen`` > 0 either method starts from the best of a quasi-random screen of the gain ranges
(:func:`jaxslide.tune.screen.screen_start`: the objective has more than one basin).
Every ``eval_every`` steps the current gains are scored on a held-out scenario set drawn
from its own seed, in ``eval_mode`` (``exact``: the switches the robot runs); with
``patience`` > 0 the run stops early once that score has stalled (:func:`stalled`). The
tuned gains are those of the best held-out evaluation (the start included), as early
stopping restores its best point; their held-out score is thus a slightly optimistic
estimate (``benchmarks/bench_tune.py`` scores them on an independent set as well).

DIR receives: ``gains.json`` (the tuned gains by SPEC §4 name), ``report.json`` (before/after
metrics on the held-out set, overall, per speed and per pedestrian type, and the objective's
terms; :mod:`jaxslide.tune.report`), ``config.json`` (the resolved config), ``curves.json`` and
``curves.png`` (training and held-out objective against steps and scenario-rollouts, and each
gain, the selected step marked), and ``checkpoint.npz`` (the optimiser's state pytree and the
curves, no pickle); ``resume`` continues from the checkpoint to the same result.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from jaxslide.checkpoint import load_checkpoint, save_checkpoint
from jaxslide.config import RunConfig, run_config_from_dict
from jaxslide.model.scenarios import load_config
from jaxslide.tune import gains as gain_map
from jaxslide.tune import optimizers
from jaxslide.tune.gradient import training_gradient
from jaxslide.tune.objective import (TERMS, Objective, ObjectiveWeights, evaluation_params,
                                     eval_sim, make_objective, training_params, training_sim)
from jaxslide.tune.report import evaluate_gains, format_report, plot_curves
from jaxslide.tune.screen import screen_start
from jaxslide.tune.streams import held_out, minibatch
from jaxslide.validate import (ConfigError, check_choice, check_number, check_numbers,
                               check_unknown)

METHODS = ("adam", "cmaes")
SCHEDULES = ("constant", "cosine")
#: The cosine schedule ends at this fraction of the learning rate.
COSINE_FLOOR = 0.1
EVAL_MODES = ("exact", "smooth")
SETTING_RANGES = {
    "steps": (1, 100_000, True),
    "learning_rate": (1e-6, 10.0, False),
    "gradient_clip": (1e-6, 1e6, False),
    "eval_count": (1, 1_000_000, True),
    "eval_every": (1, 100_000, True),
    "checkpoint_every": (1, 100_000, True),
    "seed": (0, 2**31 - 1, True),
    "population": (2, 1024, True),
    "sigma": (1e-3, 10.0, False),
    "scenario_clip": (0.01, 1.0, False),
    "screen": (0, 4096, True),
    "patience": (0, 100_000, True),
    "tolerance": (0.0, 1.0, False),
}


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    """The ``[tune]`` table.

    method: ``adam`` (gradients) or ``cmaes``;  gains: the SPEC §4 names tuned
    steps: optimiser steps (CMA-ES: generations);  learning_rate: Adam's, on z
    schedule: ``constant`` or ``cosine`` (to COSINE_FLOOR × learning_rate at ``steps``)
    gradient_clip: global-norm clip;  eval_count: held-out scenarios
    eval_every, checkpoint_every: in steps;  eval_mode: controller mode of the evaluation
    seed: of the minibatch stream, the held-out set and CMA-ES
    population: CMA-ES candidates per generation;  sigma: CMA-ES initial step size on z
    scenario_clip: each scenario's gradient is clipped to this quantile of the batch's
        per-scenario gradient norms before averaging (1: the plain gradient of the objective;
        see :func:`clipped_gradient`)
    screen: before optimising, score this many quasi-random gain sets (scrambled Sobol over
        the tuned gains' ranges) and the starting gains on one minibatch, and start from the
        best (0: start from the config's gains); for either method (see :func:`screen_start`)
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


def tune_config_from_dict(table: dict[str, Any]) -> TuneConfig:
    table = dict(table)
    tune_table = dict(table.pop("tune", {}))
    objective_table = dict(table.pop("objective", {}))
    run = run_config_from_dict(table)
    if run.params.controller.kind != "sliding_ds":
        raise ConfigError(f"controller.kind = {run.params.controller.kind!r}: the tuner tunes "
                          f"the sliding_ds gains")
    known = [f.name for f in dataclasses.fields(TuneSettings)]
    check_unknown("tune", tune_table, known)
    kwargs: dict[str, Any] = {}
    numbers = {}
    for name, value in tune_table.items():
        if name == "method":
            kwargs[name] = check_choice("tune", name, value, METHODS)
        elif name == "schedule":
            kwargs[name] = check_choice("tune", name, value, SCHEDULES)
        elif name == "eval_mode":
            kwargs[name] = check_choice("tune", name, value, EVAL_MODES)
        elif name == "gains":
            if not isinstance(value, list):
                raise ConfigError(f"tune.gains: expected a list of names, got {value!r}")
            try:
                kwargs[name] = gain_map.check_tuned(value)
            except ValueError as e:
                raise ConfigError(f"tune.{e}") from None
        else:
            numbers[name] = value
    kwargs.update(check_numbers("tune", numbers, SETTING_RANGES))
    weights_table = dict(objective_table.pop("weights", {}))
    check_unknown("objective", objective_table, ("risk", "cvar_fraction"))
    check_unknown("objective.weights", weights_table, TERMS)
    weights = ObjectiveWeights(**{k: float(check_number("objective.weights", k, v, 0.0, 1e6))
                                  for k, v in weights_table.items()})
    obj_kwargs: dict[str, Any] = {"weights": weights}
    if "risk" in objective_table:
        obj_kwargs["risk"] = check_choice("objective", "risk", objective_table["risk"],
                                          ("mean", "cvar"))
    if "cvar_fraction" in objective_table:
        obj_kwargs["cvar_fraction"] = float(check_number(
            "objective", "cvar_fraction", objective_table["cvar_fraction"], 1e-3, 1.0))
    return TuneConfig(run=run, settings=TuneSettings(**kwargs),
                      objective=Objective(**obj_kwargs))


def load_tune_config(path) -> TuneConfig:
    table = load_config(path)
    try:
        config = tune_config_from_dict(table)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return dataclasses.replace(config, source=table)


# ---------------------------------------------------------------------------------------
# The optimiser of a config


def learning_rate_schedule(settings: TuneSettings):
    """Adam's learning rate: constant, or cosine-decayed to COSINE_FLOOR × the rate at
    ``steps``."""
    if settings.schedule == "cosine":
        return optax.cosine_decay_schedule(settings.learning_rate, settings.steps,
                                           alpha=COSINE_FLOOR)
    return settings.learning_rate



def _adam(config: TuneConfig, population_value) -> optimizers.Optimizer:
    s = config.settings
    z_range = tuple(float(gain_map.from_unit(u)) for u in (0.0, 1.0))
    return optimizers.adam(training_gradient(config), learning_rate_schedule(s),
                           s.gradient_clip, z_range)


def _cmaes(config: TuneConfig, population_value) -> optimizers.Optimizer:
    s = config.settings
    return optimizers.cmaes(population_value, len(s.gains), s.population, s.sigma, s.seed)


#: tune.method -> the optimiser built from a config (and the jitted population objective).
OPTIMIZERS = {"adam": _adam, "cmaes": _cmaes}


def make_optimizer(config: TuneConfig, population_value) -> optimizers.Optimizer:
    """The ``tune.method`` optimiser of ``config``. population_value: the jitted training
    objective of a population of gains (P, G) on one batch of scenarios -> (P,)."""
    return OPTIMIZERS[config.settings.method](config, population_value)


def stalled(curves: list[dict], settings: TuneSettings) -> bool:
    """Whether the best held-out objective of ``curves`` has improved by no more than
    ``tolerance`` (relative) over the last ``patience`` evaluations (never, if patience = 0)."""
    held = [c["held_out_objective"] for c in curves if c["held_out_objective"] is not None]
    if settings.patience == 0 or len(held) <= settings.patience:
        return False
    before = min(held[:-settings.patience])
    return min(held[-settings.patience:]) > before - settings.tolerance * abs(before)



# ---------------------------------------------------------------------------------------
# The run


def _json_source(config: TuneConfig) -> dict:
    return json.loads(json.dumps(config.source, default=str))


def tune(config: TuneConfig, out, resume: bool = False, progress: bool = True,
         log=print) -> dict:
    """Run the tuning job (see the module docstring); returns the report dict."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = config.settings
    resolved = {"source": _json_source(config), "settings": dataclasses.asdict(s),
                "objective": dataclasses.asdict(config.objective)}
    resolved = json.loads(json.dumps(resolved))
    config_file = out / "config.json"
    if resume and config_file.is_file() and json.loads(config_file.read_text()) != resolved:
        raise ValueError(f"{config_file}: the run in {out} used a different config; use a new "
                         f"--out directory or the same config to resume")
    config_file.write_text(json.dumps(resolved, indent=2) + "\n")

    names = s.gains
    base = config.run.params.controller.sliding
    z0 = jnp.asarray(gain_map.to_unconstrained(base, names))
    eval_scenarios = held_out(config)
    evaluate = jax.jit(make_objective(config, evaluation_params(config), eval_sim(config)))
    objective = make_objective(config, training_params(config), training_sim(config))
    population_value = jax.jit(jax.vmap(lambda z, sc: objective(z, sc)[0], (0, None)))
    optimizer = make_optimizer(config, population_value)
    per_step = config.run.scenarios.count * optimizer.candidates
    checkpoint = out / "checkpoint.npz"
    z_config, screened = z0, None
    if s.screen and not (resume and checkpoint.is_file()):
        z0, candidates, values = screen_start(config, z0, population_value)
        screened = {"rollouts": len(values) * config.run.scenarios.count,
                    "start_value": float(values[0]), "best_value": float(values.min()),
                    "gains": gain_map.gains_dict(gain_map.from_unconstrained(z0, base, names))}

    state = optimizer.init(z0)
    curves: list[dict] = []
    first = 0
    if resume and checkpoint.is_file():
        state, meta = load_checkpoint(checkpoint, state)
        curves, first = meta["curves"], meta["step"] + 1

    z_before = z_config
    before = evaluate_gains(config, z_before, eval_scenarios, evaluate)
    if not curves:
        curves.append({"step": 0, "rollouts": 0, "train_objective": None,
                       "held_out_objective": before["objective"],
                       "gains": gain_map.gains_dict(
                           gain_map.from_unconstrained(z_config, base, names)), "seconds": 0.0,
                       "z": np.asarray(z_config).tolist()})
        if screened:  # the screened start: step 0 again, after the screening's rollouts
            curves.append({"step": 0, "rollouts": screened["rollouts"],
                           "train_objective": screened["best_value"], "screened": True,
                           "held_out_objective": evaluate_gains(config, z0, eval_scenarios,
                                                                evaluate)["objective"],
                           "gains": screened["gains"], "seconds": 0.0,
                           "z": np.asarray(z0).tolist()})
    spent = curves[-1]["rollouts"] - curves[-1]["step"] * per_step  # the screening's
    bar = tqdm(total=s.steps, initial=first, disable=not progress, unit="step", desc=s.method,
               dynamic_ncols=True)
    start = time.perf_counter() - (curves[-1]["seconds"] if curves else 0.0)
    converged = stalled(curves, s)
    for step in range(first, s.steps):
        if converged:
            break
        try:
            state, value = optimizer.step(state, minibatch(config, step))
        except FloatingPointError as e:
            raise FloatingPointError(f"step {step}: {e}") from None
        bar.update(1)
        bar.set_postfix(objective=f"{float(value):.4f}")
        record = {"step": step + 1, "rollouts": spent + (step + 1) * per_step,
                  "train_objective": float(value), "held_out_objective": None,
                  "gains": gain_map.gains_dict(gain_map.from_unconstrained(state.z, base, names)),
                  "seconds": time.perf_counter() - start}
        if (step + 1) % s.eval_every == 0 or step + 1 == s.steps:
            record["held_out_objective"] = evaluate_gains(config, state.z, eval_scenarios,
                                                          evaluate)["objective"]
            record["z"] = np.asarray(state.z).tolist()
        curves.append(record)
        converged = stalled(curves, s)
        if (step + 1) % s.checkpoint_every == 0 or step + 1 == s.steps or converged:
            save_checkpoint(checkpoint, state, {"step": step, "curves": curves})
    bar.close()

    # The tuned gains: the best held-out evaluation of the run (the start included), as
    # early stopping restores its best point; the held-out score of the last iterate is
    # reported beside it (final_held_out).
    scored = [c for c in curves if c["held_out_objective"] is not None]
    chosen = min(scored, key=lambda c: c["held_out_objective"])
    z_after = jnp.asarray(chosen["z"], z0.dtype)
    after = evaluate_gains(config, z_after, eval_scenarios, evaluate)
    gains_before = gain_map.gains_dict(gain_map.from_unconstrained(z_before, base, names))
    gains_after = gain_map.gains_dict(gain_map.from_unconstrained(z_after, base, names))
    steps = curves[-1]["step"]
    if converged:
        log(f"converged after {steps} steps: the best held-out objective improved by less "
            f"than {s.tolerance:g} over the last {s.patience} evaluations")
    report = {"method": s.method, "tuned": list(names), "steps": steps,
              "converged": converged, "scenario_clip": s.scenario_clip,
              "selected_step": chosen["step"], "selected_rollouts": chosen["rollouts"],
              "final_held_out": scored[-1]["held_out_objective"],
              "scenarios_per_step": config.run.scenarios.count,
              "rollouts": curves[-1]["rollouts"], "screen": s.screen,
              "held_out_scenarios": s.eval_count, "eval_mode": s.eval_mode,
              "gains_before": gains_before, "gains_after": gains_after,
              "before": before, "after": after,
              "seconds": curves[-1]["seconds"], "device": jax.devices()[0].device_kind}
    (out / "gains.json").write_text(json.dumps(gains_after, indent=2) + "\n")
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "curves.json").write_text(json.dumps(curves, indent=1) + "\n")
    plot_curves(curves, names, out / "curves.png", selected=chosen)
    log(format_report(before, after, gains_before, gains_after, names))
    log(f"tuned gains: the best held-out evaluation, step {chosen['step']} of {steps} "
        f"({chosen['rollouts']} rollouts); the last iterate scored "
        f"{scored[-1]['held_out_objective']:.4f}")
    return report
