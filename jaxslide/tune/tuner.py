"""Gain tuning through the batched simulation: optax on gradients, or CMA-ES.

``jaxslide tune --config configs/tune.toml --out DIR`` runs :func:`tune`. The config holds
the run config tables of :mod:`jaxslide.config` — ``[scenarios]`` (the training
distribution; ``count`` scenarios per step), ``[simulation]``, ``[controller]`` and
``[controller.gains]`` (the starting gains) — plus::

    [tune]              # TuneSettings: method, gains, steps, learning_rate, ...
    [objective]         # risk = "mean" | "cvar", cvar_fraction
    [objective.weights] # ObjectiveWeights (jaxslide/tune/objective.py)

Gradient method (``adam``): each step draws a fresh minibatch of scenarios from the seeded
generator (seed derived from (tune.seed, step)) and differentiates the objective through the
whole closed loop in the controller's ``smooth`` mode. By default (``scenario_clip`` < 1)
each scenario's gradient comes from forward mode (one tangent per tuned gain: memory does not
grow with the horizon) and is clipped to a quantile of the batch's gradient norms before
averaging (:func:`clipped_gradient`: why); with ``scenario_clip = 1`` the plain gradient comes
from ``value_and_grad`` with each control period rematerialised (``jax.checkpoint``: memory ∝
horizon × carry, bounded for 10 s horizons). The global norm is clipped and Adam (constant or
cosine-decayed step) moves the unconstrained gains (:mod:`jaxslide.tune.gains`). ``cmaes``:
the same objective on the same minibatches and bounds, one generation (``population``
candidates) per step, with the ``cma`` package. With ``screen`` > 0 either method starts
from the best of a quasi-random screen of the gain ranges (:func:`screen_start`: the
objective has more than one basin).
Every ``eval_every`` steps the current gains are scored on a held-out scenario set drawn
from its own seed, in ``eval_mode`` (``exact``: the switches the robot runs); with
``patience`` > 0 the run stops early once that score has stalled (:func:`stalled`). The
tuned gains are those of the best held-out evaluation (the start included), as early
stopping restores its best point; their held-out score is thus a slightly optimistic
estimate (``benchmarks/bench_tune.py`` scores them on an independent set as well).

DIR receives: ``gains.json`` (the tuned gains by SPEC §4 name), ``report.json`` (before/after
metrics on the held-out set, overall, per speed and per pedestrian type, and the objective's
terms), ``config.json`` (the resolved config), ``curves.json`` and ``curves.png`` (training
and held-out objective against steps and scenario-rollouts, and the gains), and
``checkpoint.npz``; ``resume`` continues from the checkpoint to the same result.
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
from jaxslide.metrics import METRIC_NAMES
from jaxslide.model.scenarios import PEDESTRIAN_TYPES, generate_scenarios
from jaxslide.sharding import shard_scenarios
from jaxslide.simulate import SimConfig, SimParams, simulate
from jaxslide.tune import gains as gain_map
from jaxslide.tune.objective import aggregate, objective_terms, scenario_costs, start_distance

#: The cosine schedule ends at this fraction of the learning rate.
COSINE_FLOOR = 0.1
REPORT_METRICS = ("peak_force", "mean_force", "std_force", "transient_time",
                  "time_above_quasi_static", "impulse_above_quasi_static", "progress",
                  "frozen_time", "secondary_collisions", "hull_contact_time")


# ---------------------------------------------------------------------------------------
# The objective as a function of the unconstrained gains


def _train_params(config: TuneConfig) -> SimParams:
    ctrl = config.run.params.controller
    return config.run.params.replace(controller=ctrl.replace(mode="smooth"))


def _eval_params(config: TuneConfig) -> SimParams:
    ctrl = config.run.params.controller
    return config.run.params.replace(controller=ctrl.replace(mode=config.settings.eval_mode))


def _with_gains(params: SimParams, z, names) -> SimParams:
    sliding = gain_map.from_unconstrained(z, params.controller.sliding, names)
    return params.replace(controller=params.controller.replace(sliding=sliding))


def make_objective(config: TuneConfig, params: SimParams, sim: SimConfig):
    """f(z, scenarios) -> (objective, (per-scenario costs, metrics)), jittable."""
    names = config.settings.gains
    lookahead = params.planner.lookahead

    def f(z, scenarios):
        m = simulate(_with_gains(params, z, names), scenarios, sim).metrics
        costs = scenario_costs(config.objective, m, start_distance(scenarios, lookahead))
        return aggregate(config.objective, costs), (costs, m)

    return f


def clipped_gradient(config: TuneConfig, params: SimParams, sim: SimConfig):
    """g(z, scenarios) -> (objective, gradient): the objective's gradient with each
    scenario's share clipped, jittable.

    Through 10 s of contact the per-scenario gradients are heavy-tailed, and the few largest
    (chaotic contact sequences, whose gradient describes the objective only over a tiny
    neighbourhood) set the sign of the batch mean. Measured on ``configs/tune.toml``
    (1,024 scenarios; cosine of four 256-scenario batch gradients with the central secant of
    the exact objective over ±0.05 in z, on the same scenarios;
    ``benchmarks/gradient_quality.py``):

    =======================  =====================  ==========  ==========  =========
    M, λ_n, F_n, ξ_max       norm median/90 %/max   plain mean  clip 90 %   clip 50 %
    =======================  =====================  ==========  ==========  =========
    2, 0.5, 45, 0.5 (paper)  0.58 / 3.9 / 7.1e4     −0.68–0.81  0.89–0.97   0.79–0.83
    0.6, 0.5, 22, 0.9        1.0 / 5.1 / 2.6e3      −0.04–0.99  0.80–0.91   0.90–0.92
    0.3, 0.5, 21, 0.97       0.79 / 1,200 / 2.0e12  −0.97–0.45  −0.99–0.90  0.66–0.76
    =======================  =====================  ==========  ==========  =========

    Near the optimum (the last row: a light, fast law) more than a tenth of the scenarios are
    chaotic (norms up to 1e12, and not reproducible: they change with the compilation's
    rounding), so a 90 % clip lets them through; clipped at the median
    (``scenario_clip = 0.5``, the default) every batch pointed downhill at all three points.

    So: the per-scenario Jacobian J (N, G) of the costs in forward mode (one tangent per tuned
    gain), the scenario weights w = ∂ aggregate / ∂ costs (1/N for the mean; CVaR: the worst
    scenarios), contributions c_i = N w_i J_i, each clipped to norm ≤ the ``scenario_clip``
    quantile of the non-zero ‖c_i‖, and their mean.
    """
    objective = make_objective(config, params, sim)
    quantile = config.settings.scenario_clip

    def costs(z, scenarios):
        return objective(z, scenarios)[1][0]

    def g(z, scenarios):
        basis = jnp.eye(z.shape[0], dtype=z.dtype)
        c, jac = jax.vmap(lambda v: jax.jvp(lambda z: costs(z, scenarios), (z,), (v,)),
                          out_axes=(None, 1))(basis)
        value, weights = jax.value_and_grad(lambda c: aggregate(config.objective, c))(c)
        share = c.shape[0] * weights[:, None] * jac
        norm = jnp.linalg.norm(share, axis=1)
        active = weights > 0
        limit = jnp.nanquantile(jnp.where(active, norm, jnp.nan), quantile)
        scale = jnp.where(norm > limit, limit / jnp.maximum(norm, 1e-30), 1.0)
        return value, jnp.mean(share * scale[:, None], axis=0)

    return g


def training_sim(config: TuneConfig) -> SimConfig:
    return dataclasses.replace(config.run.sim, remat=True, record=False)


def eval_sim(config: TuneConfig) -> SimConfig:
    return dataclasses.replace(config.run.sim, remat=False, record=False)


#: Scenario streams beside the minibatches (keys 0, 1, ...: the optimiser steps).
HELD_OUT_STREAM, TEST_STREAM, SCREEN_STREAM = 2**31 - 1, 2**31 - 2, 2**31 - 3


def scenario_stream(config: TuneConfig, key: int, count: int | None = None):
    """The config's scenario distribution drawn from seed (tune.seed, key): ``count``
    scenarios (default: the per-step count), split over the devices (a no-op on one device;
    :mod:`jaxslide.sharding`)."""
    seed = int(np.random.SeedSequence([config.settings.seed, key]).generate_state(1)[0])
    return shard_scenarios(generate_scenarios(dataclasses.replace(
        config.run.scenarios, seed=seed % 2**31, count=count or config.run.scenarios.count)))


def minibatch(config: TuneConfig, step: int):
    """The scenarios of optimiser step ``step``: a fresh draw, seeded by (seed, step)."""
    return scenario_stream(config, step)


def screening_batch(config: TuneConfig):
    """The scenarios of the screening (its own seed stream, like the held-out set)."""
    return scenario_stream(config, SCREEN_STREAM)


def screen_start(config: TuneConfig, z0, population_value):
    """(z, candidates, values): the best of the starting point z0 and ``screen`` scrambled
    Sobol points u ∈ (0, 1)^G of the tuned gains' ranges (z from :func:`gains.from_unit`),
    scored by the training objective on :func:`screening_batch`. The objective of these gains
    is not unimodal (on ``configs/tune.toml`` it has a basin at F_n near its upper bound,
    next to the paper's gains, and a lower one at F_n = F_a + 5 N with a light, fast law),
    and a local method stays in the basin it starts in; the screen picks the basin, the
    optimiser refines it.
    """
    from scipy.stats import qmc

    s = config.settings
    sobol = qmc.Sobol(d=len(s.gains), scramble=True, seed=s.seed)
    u = sobol.random_base2(int(np.ceil(np.log2(s.screen))))[:s.screen]  # a prefix of 2^m
    candidates = np.concatenate([np.asarray(z0)[None], gain_map.from_unit(u)])
    candidates = jnp.asarray(candidates, z0.dtype)
    values = np.asarray(population_value(candidates, screening_batch(config)))
    return candidates[int(np.argmin(values))], candidates, values


def held_out(config: TuneConfig):
    """The held-out evaluation set: its own seed stream, never used for a training step."""
    return scenario_stream(config, HELD_OUT_STREAM, config.settings.eval_count)


# ---------------------------------------------------------------------------------------
# Report


def _group_rows(metrics, costs, scenarios, labels: str) -> list[dict]:
    m = jax.device_get(metrics)
    costs = np.asarray(costs)
    if labels == "speed":
        keys = np.round(np.asarray(scenarios.nominal_speed), 3)
        names = {k: f"{k:g} m/s" for k in np.unique(keys)}
    else:
        keys = np.asarray(scenarios.ped_type)[:, 0]
        names = {k: PEDESTRIAN_TYPES[int(k)] for k in np.unique(keys)}
    rows = []
    for k in np.unique(keys):
        sel = keys == k
        row = {labels: names[k], "count": int(sel.sum()), "objective": float(costs[sel].mean())}
        for name in REPORT_METRICS:
            row[name] = float(np.asarray(getattr(m, name))[sel].astype(float).mean())
        rows.append(row)
    return rows


def evaluate_gains(config: TuneConfig, z, scenarios, evaluate=None) -> dict:
    """Objective, its terms and the metrics of gains z on ``scenarios``."""
    params = _eval_params(config)
    evaluate = evaluate or jax.jit(make_objective(config, params, eval_sim(config)))
    value, (costs, m) = evaluate(jnp.asarray(z), scenarios)
    terms = objective_terms(m, start_distance(scenarios, params.planner.lookahead))
    return {
        "objective": float(value),
        "terms": {k: float(jnp.mean(v)) for k, v in terms.items()},
        "metrics": {k: float(np.asarray(getattr(m, k)).astype(float).mean()) for k in METRIC_NAMES},
        "per_speed": _group_rows(m, costs, scenarios, "speed"),
        "per_pedestrian": _group_rows(m, costs, scenarios, "pedestrian"),
    }


def format_report(before: dict, after: dict, gains_before: dict, gains_after: dict,
                  names) -> str:
    lines = ["gains:  " + "  ".join(f"{n} {gains_before[n]:.3g} -> {gains_after[n]:.3g}"
                                    for n in names),
             f"held-out objective: {before['objective']:.4f} -> {after['objective']:.4f}"]
    keys = ("objective", "peak_force", "mean_force", "transient_time", "time_above_quasi_static",
            "progress", "frozen_time", "hull_contact_time")
    for group, label in (("per_speed", "speed"), ("per_pedestrian", "pedestrian")):
        head = f"{label:<10} {'n':>4} " + " ".join(f"{k[:13]:>15}" for k in keys)
        lines += ["", head, "-" * len(head)]
        for b, a in zip(before[group], after[group]):
            lines.append(f"{b[label]:<10} {b['count']:>4} " + " ".join(
                f"{b[k]:>7.2f}→{a[k]:<7.2f}" for k in keys))
    return "\n".join(lines)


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
    evaluate = jax.jit(make_objective(config, _eval_params(config), eval_sim(config)))
    objective = make_objective(config, _train_params(config), training_sim(config))
    per_step = config.run.scenarios.count * (s.population if s.method == "cmaes" else 1)
    population_value = jax.jit(jax.vmap(lambda z, sc: objective(z, sc)[0], (0, None)))
    checkpoint = out / "checkpoint.npz"
    z_config, screened = z0, None
    if s.screen and not (resume and checkpoint.is_file()):
        z0, candidates, values = screen_start(config, z0, population_value)
        screened = {"rollouts": len(values) * config.run.scenarios.count,
                    "start_value": float(values[0]), "best_value": float(values.min()),
                    "gains": gain_map.gains_dict(gain_map.from_unconstrained(z0, base, names))}

    if s.method == "adam":
        optimizer = optax.chain(optax.clip_by_global_norm(s.gradient_clip),
                                optax.adam(learning_rate_schedule(s)))
        if s.scenario_clip < 1.0:  # forward mode: no residuals, so no remat needed
            value_and_grad = jax.jit(clipped_gradient(config, _train_params(config),
                                                      eval_sim(config)))
        else:
            value_and_grad = jax.jit(jax.value_and_grad(lambda z, sc: objective(z, sc)[0]))
        state = (z0, optimizer.init(z0))
        z_lo, z_hi = (float(gain_map.from_unit(u)) for u in (0.0, 1.0))
    else:
        import cma
        es = cma.CMAEvolutionStrategy(np.asarray(z0, float), s.sigma,
                                      {"popsize": s.population, "seed": s.seed + 1,
                                       "verbose": -9})
        state = (z0, jnp.zeros(()))  # the mean and a placeholder; es pickled in meta
    curves: list[dict] = []
    first = 0
    if resume and checkpoint.is_file():
        state, meta = load_checkpoint(checkpoint, state)
        curves, first = meta["curves"], meta["step"] + 1
        if s.method == "cmaes":
            import pickle
            es = pickle.loads(bytes.fromhex(meta["cmaes"]))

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
        scenarios = minibatch(config, step)
        if s.method == "adam":
            z, opt_state = state
            value, grad = value_and_grad(z, scenarios)
            if not bool(jnp.all(jnp.isfinite(grad))):
                raise FloatingPointError(f"step {step}: non-finite gradient {np.asarray(grad)}")
            updates, opt_state = optimizer.update(grad, opt_state, z)
            # Past ±π/2, u(z) folds back inside the range: keep momentum from carrying z there.
            z = jnp.clip(optax.apply_updates(z, updates), z_lo, z_hi)
            state = (z, opt_state)
        else:
            candidates = np.asarray(es.ask())
            values = np.asarray(population_value(jnp.asarray(candidates, z0.dtype), scenarios))
            es.tell(list(candidates), [float(v) for v in values])
            value = float(values.mean())
            state = (jnp.asarray(es.mean, z0.dtype), state[1])
        bar.update(1)
        bar.set_postfix(objective=f"{float(value):.4f}")
        record = {"step": step + 1, "rollouts": spent + (step + 1) * per_step,
                  "train_objective": float(value), "held_out_objective": None,
                  "gains": gain_map.gains_dict(gain_map.from_unconstrained(state[0], base, names)),
                  "seconds": time.perf_counter() - start}
        if (step + 1) % s.eval_every == 0 or step + 1 == s.steps:
            record["held_out_objective"] = evaluate_gains(config, state[0], eval_scenarios,
                                                          evaluate)["objective"]
            record["z"] = np.asarray(state[0]).tolist()
        curves.append(record)
        converged = stalled(curves, s)
        if (step + 1) % s.checkpoint_every == 0 or step + 1 == s.steps or converged:
            meta = {"step": step, "curves": curves}
            if s.method == "cmaes":
                import pickle
                meta["cmaes"] = pickle.dumps(es).hex()
            save_checkpoint(checkpoint, state, meta)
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
    plot_curves(curves, names, out / "curves.png")
    log(format_report(before, after, gains_before, gains_after, names))
    log(f"tuned gains: the best held-out evaluation, step {chosen['step']} of {steps} "
        f"({chosen['rollouts']} rollouts); the last iterate scored "
        f"{scored[-1]['held_out_objective']:.4f}")
    return report


def learning_rate_schedule(settings: TuneSettings):
    if settings.schedule == "cosine":
        return optax.cosine_decay_schedule(settings.learning_rate, settings.steps,
                                           alpha=COSINE_FLOOR)
    return settings.learning_rate


def stalled(curves: list[dict], settings: TuneSettings) -> bool:
    """Whether the best held-out objective of ``curves`` has improved by no more than
    ``tolerance`` (relative) over the last ``patience`` evaluations (never, if patience = 0)."""
    held = [c["held_out_objective"] for c in curves if c["held_out_objective"] is not None]
    if settings.patience == 0 or len(held) <= settings.patience:
        return False
    before = min(held[:-settings.patience])
    return min(held[-settings.patience:]) > before - settings.tolerance * abs(before)


def plot_curves(curves: list[dict], names, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    rollouts = [c["rollouts"] for c in curves]
    train = [(c["rollouts"], c["train_objective"]) for c in curves if c["train_objective"] is not None]
    held = [(c["rollouts"], c["held_out_objective"]) for c in curves
            if c["held_out_objective"] is not None]
    if train:
        axes[0].plot(*zip(*train), lw=0.8, alpha=0.7, label="minibatch (training mode)")
    axes[0].plot(*zip(*held), "o-", label="held-out")
    axes[0].set_xlabel("scenario rollouts")
    axes[0].set_ylabel("objective")
    axes[0].legend()
    for n in names:
        values = [c["gains"][n] for c in curves]
        first = values[0] if values[0] else 1.0
        axes[1].plot(rollouts, [v / first for v in values], label=n)
    axes[1].set_xlabel("scenario rollouts")
    axes[1].set_ylabel("gain / initial gain")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
