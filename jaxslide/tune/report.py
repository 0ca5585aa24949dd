"""What a tuning run reports: the gains' scores on the held-out set (overall, per speed and
per pedestrian type, and the objective's terms), the before/after table, and ``curves.png``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide import grouping
from jaxslide.metrics import METRIC_NAMES, METRIC_UNITS
from jaxslide.tune import gains as gain_map
from jaxslide.simulate import start_distance
from jaxslide.tune.objective import eval_sim, evaluation_params, make_objective, objective_terms

if TYPE_CHECKING:
    from jaxslide.config import TuneConfig

#: The metrics of the per-speed and per-pedestrian rows of ``report.json``.
REPORT_METRICS = ("peak_force", "mean_force", "std_force", "transient_time",
                  "time_above_quasi_static", "impulse_above_quasi_static", "progress",
                  "frozen_time", "secondary_collisions", "hull_contact_time")
#: Speeds of the report's rows are rounded to this many decimals [m/s].
SPEED_DECIMALS = 3


def condition_rows(metrics, costs, scenarios, condition: str) -> list[dict]:
    """Rows per ``speed`` or ``pedestrian`` type (those present): count, mean objective
    (float32, as the costs) and the mean of each REPORT_METRICS (float64)."""
    m = jax.device_get(metrics)
    if condition == "speed":
        by = grouping.by_value("speed", np.asarray(scenarios.nominal_speed), SPEED_DECIMALS,
                               lambda k: f"{k:g} m/s")
    else:
        by = grouping.by_pedestrian(scenarios)
    columns = {"objective": np.asarray(costs),
               **{n: np.asarray(getattr(m, n)).astype(float) for n in REPORT_METRICS}}
    return grouping.group_rows(by, columns)


def _repeat(scenarios, count: int):
    """``scenarios`` (N leading) repeated ``count`` times along N (the plant-major rows of a
    [tune.plants] objective)."""
    if count == 1:
        return scenarios
    return jax.tree_util.tree_map(lambda x: np.concatenate([np.asarray(x)] * count), scenarios)


def evaluate_gains(config: TuneConfig, z, scenarios, evaluate=None) -> dict:
    """Objective, its terms and the metrics of gains z on ``scenarios``, overall, per speed
    and per pedestrian type (with [tune.plants]: over all plants × scenarios, plus the mean
    cost per plant, ``per_plant``). evaluate: the jitted evaluation-mode objective (made if
    None)."""
    params = evaluation_params(config)
    evaluate = evaluate or jax.jit(make_objective(config, params, eval_sim(config)))
    value, (costs, m) = evaluate(jnp.asarray(z), scenarios)
    n = scenarios.nominal_speed.shape[0]
    plants = costs.shape[0] // n
    distance = start_distance(params, scenarios, eval_sim(config))
    terms = objective_terms(m, jnp.tile(distance, plants) if plants > 1 else distance)
    rows = _repeat(scenarios, plants)
    extra = {}
    if getattr(config, "plants", None) is not None:
        per_plant = np.asarray(costs).reshape(plants, n).mean(axis=1)
        p = config.plants
        extra["per_plant"] = [{"file": p.files[k // p.draws], "draw": k % p.draws,
                               "objective": float(v)} for k, v in enumerate(per_plant)]
    return {
        "objective": float(value),
        "terms": {k: float(jnp.mean(v)) for k, v in terms.items()},
        "metrics": {k: float(np.asarray(getattr(m, k)).astype(float).mean()) for k in METRIC_NAMES},
        "per_speed": condition_rows(m, costs, rows, "speed"),
        "per_pedestrian": condition_rows(m, costs, rows, "pedestrian"),
        **extra,
    }


def format_report(before: dict, after: dict, gains_before: dict, gains_after: dict,
                  names) -> str:
    """The printed before → after table: gains, held-out objective, rows per condition."""
    lines = ["gains:  " + "  ".join(f"{n} {gains_before[n]:.3g} -> {gains_after[n]:.3g}"
                                    for n in names),
             f"held-out objective: {before['objective']:.4f} -> {after['objective']:.4f}"]
    keys = ("objective", "peak_force", "mean_force", "transient_time", "time_above_quasi_static",
            "progress", "frozen_time", "hull_contact_time")
    columns = [(k, METRIC_UNITS.get(k, "-")) for k in keys]
    for group, label in (("per_speed", "speed"), ("per_pedestrian", "pedestrian")):
        rows = [{label: str(b[label]), "count": b["count"],
                 **{k: f"{b[k]:.2f} → {a[k]:.2f}" for k in keys}}
                for b, a in zip(before[group], after[group])]
        lines += ["", grouping.format_columns(rows, [label, "count", *columns])]
    return "\n".join(lines)


def plot_curves(curves: list[dict], names, path: Path, selected: dict | None = None,
                planner: str = "linear_ds") -> Path:
    """``curves.png``: the training (minibatch) and held-out objective against scenario
    rollouts, then one panel per tuned gain in its own unit over its SPEC §4 range (a planner
    parameter over its tuning range, ``planner``: the run's planner stage; M on a
    log scale, as it is tuned), with the selected gains (``selected``: the curves entry of
    the best held-out evaluation) marked in every panel."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 1 + len(names)
    cols = min(panels, 3)
    rows = math.ceil(panels / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.3 * rows), squeeze=False)
    axes = axes.ravel()
    rollouts = [c["rollouts"] for c in curves]
    train = [(c["rollouts"], c["train_objective"]) for c in curves
             if c["train_objective"] is not None]
    held = [(c["rollouts"], c["held_out_objective"]) for c in curves
            if c["held_out_objective"] is not None]
    ax = axes[0]
    if train:
        ax.plot(*zip(*train), lw=0.8, alpha=0.7, label="minibatch (training mode)")
    ax.plot(*zip(*held), "o-", ms=3, label="held-out")
    if selected is not None:
        ax.plot([selected["rollouts"]], [selected["held_out_objective"]], "r*", ms=12,
                label=f"selected (step {selected['step']})")
    ax.set_xlabel("scenario rollouts")
    ax.set_ylabel("objective")
    ax.legend(fontsize=7)
    for ax, n in zip(axes[1:], names):
        lo, hi = gain_map.param_range(n, planner)
        ax.plot(rollouts, [c["gains"][n] for c in curves], "-", color="C0", lw=1.0)
        if selected is not None:
            ax.axvline(selected["rollouts"], color="r", lw=0.8, ls=":")
            ax.plot([selected["rollouts"]], [selected["gains"][n]], "r*", ms=12,
                    label=f"selected: {selected['gains'][n]:.3g}")
            ax.legend(fontsize=7)
        if gain_map.is_log_scaled(n, planner):
            ax.set_yscale("log")
        ax.set_ylim(lo, hi)
        ax.set_title(n, fontsize=9)
        ax.set_xlabel("scenario rollouts")
        ax.set_ylabel(f"{n} [{gain_map.unit_of(n, planner)}]", fontsize=8)
    for ax in axes[panels:]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

