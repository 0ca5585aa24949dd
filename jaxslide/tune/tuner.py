"""Gain tuning through the batched simulation: the tuning job, from config to tuned gains.

``jaxslide tune --config configs/tune.toml --out DIR`` runs :func:`tune`. The config holds
the run config tables of :mod:`jaxslide.config` — ``[scenarios]`` (the training
distribution; ``count`` scenarios per step), ``[simulation]``, ``[controller]`` and
``[controller.gains]`` (the starting gains) — plus::

    [tune]              # TuneSettings: method, gains, steps, learning_rate, ...
    [objective]         # risk = "mean" | "cvar", cvar_fraction
    [objective.weights] # ObjectiveWeights (jaxslide/tune/objective.py)
    [tune.plants]       # optional: robust tuning over plants (jaxslide.config.tune.TunePlants)

With ``[tune.plants]`` the training objective, its gradient, the screen and the held-out
evaluation are all over the same plants × scenarios (:mod:`jaxslide.tune.objective`), and
``report.json`` has a ``plants`` entry and the held-out objective per plant.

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

DIR receives: ``gains.json`` (the tuned gains by SPEC §4 name; where ``tune.gains`` names
planner parameters, ``planner.<field>``, also ``planner.json``: the planner stage and all its
parameters, the tuned ones at their tuned values), ``report.json`` (before/after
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

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from jaxslide.checkpoint import load_checkpoint, save_checkpoint
from jaxslide.config import TuneConfig, TuneSettings
from jaxslide.tune import gains as gain_map
from jaxslide.tune import optimizers
from jaxslide.tune.gradient import training_gradient
from jaxslide.tune.objective import (evaluation_params, eval_sim, make_objective,
                                     training_params, training_sim)
from jaxslide.tune.report import evaluate_gains, format_report, plot_curves
from jaxslide.tune.screen import screen_start
from jaxslide.tune.streams import held_out, minibatch

#: Where a run that tunes planner parameters writes them (beside gains.json, which the
#: robot's export reads and which holds the sliding-DS gains only; read back by
#: jaxslide render).
PLANNER_FILE = "planner.json"

#: The cosine schedule ends at this fraction of the learning rate.
COSINE_FLOOR = 0.1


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


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # unreadable: treated as another run's, never overwritten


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
    if config_file.is_file() and _read_json(config_file) != resolved:
        # Never overwrite another run's results: rerunning the same config is fine.
        raise ValueError(f"{out} holds a tuning run with another config ({config_file}); use "
                         f"a new --out folder, or the same config to rerun or --resume it")
    config_file.write_text(json.dumps(resolved, indent=2) + "\n")

    names = s.gains
    base = config.run.params
    z0 = jnp.asarray(gain_map.to_unconstrained(base, names))
    eval_scenarios = held_out(config)
    evaluate = jax.jit(make_objective(config, evaluation_params(config), eval_sim(config)))
    objective = make_objective(config, training_params(config), training_sim(config))
    population_value = jax.jit(jax.vmap(lambda z, sc: objective(z, sc)[0], (0, None)))
    optimizer = make_optimizer(config, population_value)
    # A rollout is one scenario on one plant ([tune.plants]: every scenario on each plant).
    plants = 1 if config.plants is None else config.plants.count
    # A minibatch is the config's count plus the hard set's scenarios ([tune] hard_set).
    batch = config.run.scenarios.count + len(config.hard_set or ())
    per_step = batch * optimizer.candidates * plants
    checkpoint = out / "checkpoint.npz"
    z_config, screened = z0, None
    if s.screen and not (resume and checkpoint.is_file()):
        z0, candidates, values = screen_start(config, z0, population_value)
        screened = {"rollouts": len(values) * config.run.scenarios.count * plants,
                    "start_value": float(values[0]), "best_value": float(values.min()),
                    "gains": gain_map.tuned_values(z0, base, names)}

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
                       "gains": gain_map.tuned_values(z_config, base, names), "seconds": 0.0,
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
                  "gains": gain_map.tuned_values(state.z, base, names),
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
    gains_before = gain_map.tuned_values(z_before, base, names)
    gains_after = gain_map.tuned_values(z_after, base, names)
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
              "seconds": curves[-1]["seconds"], "device": jax.devices()[0].device_kind,
              "device_count": jax.device_count()}
    if config.plants is not None:
        p = config.plants
        report["plants"] = {"files": list(p.files), "draws": p.draws, "spread": p.spread,
                            "fields": list(p.fields), "seed": p.seed, "risk": p.risk,
                            "cvar_fraction": p.cvar_fraction,
                            "latency_steps": p.latency_steps, "count": p.count}
    sliding_after = {k: v for k, v in gains_after.items() if not gain_map.is_planner_name(k)}
    (out / "gains.json").write_text(json.dumps(sliding_after, indent=2) + "\n")
    if any(gain_map.is_planner_name(n) for n in names):
        planner_after = {"planner": config.run.sim.planner,
                         "params": {gain_map.planner_field(k): v for k, v in gains_after.items()
                                    if gain_map.is_planner_name(k)}}
        (out / PLANNER_FILE).write_text(json.dumps(planner_after, indent=2) + "\n")
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "curves.json").write_text(json.dumps(curves, indent=1) + "\n")
    plot_curves(curves, names, out / "curves.png", selected=chosen,
                planner=config.run.sim.planner)
    log(format_report(before, after, gains_before, gains_after, names))
    log(f"tuned gains: the best held-out evaluation, step {chosen['step']} of {steps} "
        f"({chosen['rollouts']} rollouts); the last iterate scored "
        f"{scored[-1]['held_out_objective']:.4f}")
    return report
