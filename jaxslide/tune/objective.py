"""The tuning objective over a batch of scenarios, built from the SPEC §7 metrics.

Per scenario, a weighted sum of dimensionless terms, each built so that its gradient with
respect to the gains is informative (the counted metrics — time above a limit, transient
time, time frozen, collision episodes — are piecewise constant in the gains, so their smooth
surrogates of :mod:`jaxslide.metrics` stand in for them):

==============================  ===============================================  ======
term                            per scenario                                     weight
==============================  ===============================================  ======
``time_above_limit``            soft time above the ISO/TS 15066 quasi-static    2.0
                                limit (130 N), Σ over pedestrians [s] / 1 s
``impulse_above_limit``         impulse above the quasi-static + above the       1.0
                                transient limit (260 N) [N·s] / 10 N·s
``peak_force``                  peak bumper force / 260 N (the transient limit)  0.5
``force_tracking``              RMS of f - F_n over the (soft) sliding phase     0.5
                                (``soft_force_rms``) / 20 N, in band units
``out_of_band_time``            soft time in contact outside F_n ± 20 N / 1 s    0.5
                                (``soft_out_of_band_time``)
``progress``                    1 - progress / start distance to the attractor   5.0
``frozen_time``                 soft time slower than 0.05 m/s before arrival    0.5
                                [s] / 1 s
``hull_and_bystander_impulse``  (hull impulse + bystander impulse) / 10 N·s      1.0
``sliding_force_rms``           RMS of f - F_n over the smooth sliding phase     0.0
                                (√(smooth_force_error² + smooth_std_force²),
                                after the smooth settle event) / 20 N
``sliding_time_above_limit``    smooth time above 130 N in the sliding phase     0.0
                                (``smooth_sliding_time_above_quasi_static``)
                                [s] / 1 s
==============================  ===============================================  ======

``sliding_force_rms`` is off by default (weight 0: the objective is what it was): it is the
smooth counterpart of the exact statistics' tracking error (bias² + std² of the force over
the phase after the settle event, :mod:`jaxslide.metrics`' smooth statistics), where
``force_tracking`` weights every in-band sample, before settling too; switch it on in
``[objective.weights]``.

``sliding_time_above_limit`` is off by default too. ``time_above_limit`` counts every sample
above 130 N, and most of them are the impact's, which no sliding-DS gain changes (README,
"Safety evidence"); this term counts only the sliding phase, where the gains decide, so
weighting it is how a run trades some of the objective's average for fewer quasi-static
exceedances while sliding (the ``sliding`` event of ``jaxslide safety``).

The weights bring every weighted term to order one at the paper's gains on the held-out set
of ``configs/tune.toml`` (each term's value there is in the README's tuning section), with
the safety terms (time and impulse above the ISO limits) and the collisions with others
largest; progress is weighted up so that a controller that freezes cannot look safe. Over
the batch the costs are combined by their ``mean`` or, with ``risk = "cvar"``, by the
conditional value at risk: the mean of the worst ``cvar_fraction`` of the scenarios (tail
risk: the collisions that hurt).

:func:`make_objective` is the objective as a function of the unconstrained gains z
(:mod:`jaxslide.tune.gains`) on a batch of scenarios, in the controller mode of training
(:func:`training_params`, ``smooth``) or of evaluation (:func:`evaluation_params`).

Robust tuning (``[tune.plants]``, :class:`jaxslide.config.tune.TunePlants`): the plants —
each plant file applied on top of the run's plant, ``draws`` perturbed copies of each —
are stacked as a leading axis of the PlantParams leaves (:func:`plant_set`), the simulation
is ``jax.vmap``ped over that axis (with one device ``simulate`` is a jit of a vmap over the
scenarios, so this is a vmap of a vmap; its shard_map over several devices has a batching
rule too), and the per-scenario costs become (plants × scenarios) rows, plant-major, which
``aggregate`` combines with the table's risk (:func:`effective_objective`). Without the
table every function here is exactly what it was.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.metrics import Metrics
from jaxslide.model.params import ISO_LOWER_LEG_TRANSIENT_LIMIT, PlantParams
from jaxslide.model.plant_file import apply_plant
from jaxslide.ranges import PLANT
from jaxslide.simulate import SimConfig, SimParams, simulate, start_distance
from jaxslide.tune import gains as gain_map
from jaxslide.ranges import OBJECTIVE
from jaxslide.validate import ConfigError, check_fields

if TYPE_CHECKING:
    from jaxslide.config import TuneConfig

TERMS = ("time_above_limit", "impulse_above_limit", "peak_force", "force_tracking",
         "out_of_band_time", "progress", "frozen_time", "hull_and_bystander_impulse",
         "sliding_force_rms", "sliding_time_above_limit")
#: Terms renamed: the old name (in older configs' ``[objective.weights]``) → the new one.
#: ``transient_time`` was the soft time out of the F_n band, transient and later excursions
#: alike (not the transient time metric); ``secondary_collisions`` was the impulse on the
#: hull and on bystanders (not the count of secondary contact episodes).
RENAMED_TERMS = {"transient_time": "out_of_band_time",
                 "secondary_collisions": "hull_and_bystander_impulse"}
RISKS = ("mean", "cvar")
#: Normalising scales of the terms (see the module docstring).
IMPULSE_SCALE = 10.0  # [N·s]
TIME_SCALE = 1.0  # [s]
TRACKING_BAND = 20.0  # [N], the transient band of the metrics
TRACKING_EPS = 1.0  # [N] keeps the RMS differentiable at zero error


@dataclasses.dataclass(frozen=True)
class ObjectiveWeights:
    """Weight of each term (static: part of the jit key). Zero switches a term off."""

    time_above_limit: float = 2.0
    impulse_above_limit: float = 1.0
    peak_force: float = 0.5
    force_tracking: float = 0.5
    out_of_band_time: float = 0.5
    progress: float = 5.0
    frozen_time: float = 0.5
    hull_and_bystander_impulse: float = 1.0
    sliding_force_rms: float = 0.0
    sliding_time_above_limit: float = 0.0


@dataclasses.dataclass(frozen=True)
class Objective:
    """weights; risk: ``mean`` or ``cvar``; cvar_fraction: share of worst scenarios."""

    weights: ObjectiveWeights = ObjectiveWeights()
    risk: str = "mean"
    cvar_fraction: float = 0.1

    def __post_init__(self):
        if self.risk not in RISKS:
            raise ValueError(f"objective.risk = {self.risk!r} is not one of {list(RISKS)}")
        check_fields("objective", self, OBJECTIVE)


def check_term_names(table: dict, section: str = "objective.weights") -> None:
    """Raise ConfigError for a renamed term in a ``[objective.weights]`` table, naming the
    new key (:data:`RENAMED_TERMS`); other unknown keys are left to the config check."""
    for old, new in RENAMED_TERMS.items():
        if old in table:
            raise ConfigError(f"{section}.{old} was renamed: use {section}.{new} (the same "
                              f"term under its exact name)")


def objective_terms(metrics: Metrics, start_distance) -> dict[str, jnp.ndarray]:
    """The unweighted terms, each of shape (N,).

    start_distance: (N,) or () distance from the planner's tracked point to the attractor at
    t = 0 [m] (:func:`jaxslide.simulate.start_distance`).
    """
    return {
        "time_above_limit": metrics.soft_time_above_quasi_static / TIME_SCALE,
        "impulse_above_limit": (metrics.impulse_above_quasi_static
                                + metrics.impulse_above_transient) / IMPULSE_SCALE,
        "peak_force": metrics.peak_force / ISO_LOWER_LEG_TRANSIENT_LIMIT,
        "force_tracking": jnp.sqrt(metrics.soft_force_rms ** 2 + TRACKING_EPS ** 2)
                          / TRACKING_BAND,
        "out_of_band_time": metrics.soft_out_of_band_time / TIME_SCALE,
        "progress": 1.0 - metrics.progress / start_distance,
        "frozen_time": metrics.soft_frozen_time / TIME_SCALE,
        "hull_and_bystander_impulse": (metrics.hull_impulse + metrics.bystander_impulse)
                                      / IMPULSE_SCALE,
        "sliding_force_rms": jnp.sqrt(metrics.smooth_force_error ** 2
                                      + metrics.smooth_std_force ** 2 + TRACKING_EPS ** 2)
                             / TRACKING_BAND,
        "sliding_time_above_limit": metrics.smooth_sliding_time_above_quasi_static / TIME_SCALE,
    }


def scenario_costs(objective: Objective, metrics: Metrics, start_distance) -> jnp.ndarray:
    """(N,) weighted cost per scenario."""
    terms = objective_terms(metrics, start_distance)
    w = objective.weights
    return sum(getattr(w, name) * terms[name] for name in TERMS if getattr(w, name) != 0.0)


def aggregate(objective: Objective, costs) -> jnp.ndarray:
    """Mean, or CVaR: the mean of the ⌈fraction · N⌉ largest costs (a sort: its gradient
    flows to exactly those scenarios)."""
    if objective.risk == "mean":
        return jnp.mean(costs)
    k = max(1, math.ceil(objective.cvar_fraction * costs.shape[0]))
    return jnp.mean(jnp.sort(costs)[-k:])


# ---------------------------------------------------------------------------------------
# The objective as a function of the unconstrained gains


def training_params(config: TuneConfig) -> SimParams:
    """The config's SimParams in the controller's ``smooth`` mode: what the optimisers
    score and differentiate."""
    ctrl = config.run.params.controller
    return config.run.params.replace(controller=ctrl.replace(mode="smooth"))


def evaluation_params(config: TuneConfig) -> SimParams:
    """The config's SimParams in ``tune.eval_mode`` (default ``exact``: the switches the
    robot runs): what the held-out set is scored in."""
    ctrl = config.run.params.controller
    return config.run.params.replace(controller=ctrl.replace(mode=config.settings.eval_mode))


def _run_sim(config: TuneConfig) -> SimConfig:
    """The run's SimConfig, with the latency of the [tune.plants] plants where they set one."""
    plants = getattr(config, "plants", None)
    if plants is None or plants.latency_steps is None:
        return config.run.sim
    return dataclasses.replace(config.run.sim, latency_steps=plants.latency_steps)


def training_sim(config: TuneConfig) -> SimConfig:
    """The config's SimConfig for training: rematerialised control periods, no recording."""
    return dataclasses.replace(_run_sim(config), remat=True, record=False)


def eval_sim(config: TuneConfig) -> SimConfig:
    """The config's SimConfig for scoring: no remat (no gradient), no recording."""
    return dataclasses.replace(_run_sim(config), remat=False, record=False)


# ---------------------------------------------------------------------------------------
# Robust tuning: the plants of [tune.plants]


def plant_list(config: TuneConfig, base: PlantParams) -> list[PlantParams] | None:
    """The plants of ``config.plants`` (None without the table), file-major: for each file
    (applied on top of ``base``), ``draws`` copies, each field of ``fields`` multiplied by
    1 + spread · u, u ~ U(-1, 1) from ``seed``, clipped to :data:`jaxslide.ranges.PLANT`
    (then checked as a plant file is: the sensor's bypass fractions must sum below 1)."""
    p = getattr(config, "plants", None)
    if p is None:
        return None
    rng = np.random.default_rng(p.seed)
    fields = [f.split(".", 1) for f in p.fields]
    plants = []
    for path, table in zip(p.files, p.tables):
        nominal = apply_plant(table, base, section=f"{path}: plant")
        for draw in range(p.draws):
            u = rng.uniform(-1.0, 1.0, len(fields))
            values: dict = {}
            for (part, name), ui in zip(fields, u):
                lo, hi = PLANT[part][name][:2]
                v = float(getattr(getattr(nominal, part), name))
                values.setdefault(part, {})[name] = float(np.clip(v * (1.0 + p.spread * ui),
                                                                  lo, hi))
            plants.append(apply_plant(values, nominal,
                                      section=f"tune.plants: {path}, draw {draw}"))
    return plants


def plant_set(config: TuneConfig, base: PlantParams) -> PlantParams | None:
    """The plants of :func:`plant_list` stacked: PlantParams whose leaves have a leading
    axis of ``files × draws`` (None without [tune.plants])."""
    plants = plant_list(config, base)
    if plants is None:
        return None
    dtype = jnp.result_type(float)
    return jax.tree_util.tree_map(lambda *x: jnp.asarray(np.asarray(x), dtype), *plants)


def effective_objective(config: TuneConfig) -> Objective:
    """The Objective that combines the costs: the [objective]'s, with [tune.plants]'s risk
    and cvar_fraction where the table is given (over plants × scenarios)."""
    p = getattr(config, "plants", None)
    if p is None:
        return config.objective
    return dataclasses.replace(config.objective, risk=p.risk, cvar_fraction=p.cvar_fraction)


def with_gains(params: SimParams, z, names) -> SimParams:
    """``params`` with the tuned names (gains and ``planner.<field>`` parameters) set from
    the unconstrained z (G,)."""
    return gain_map.apply_unconstrained(z, params, names)


def make_objective(config: TuneConfig, params: SimParams, sim: SimConfig):
    """f(z, scenarios) -> (objective, (per-scenario costs (N,), metrics)), jittable: the
    config's objective of the gains z (G,) of ``tune.gains`` on ``scenarios``.

    With [tune.plants] (K plants, :func:`plant_set` on ``params.plant``): costs and metrics
    have K × N rows, plant-major (row k N + i: plant k, scenario i), and the objective is
    :func:`effective_objective`'s aggregate of them."""
    names = config.settings.gains
    plants = plant_set(config, params.plant)
    if plants is not None:
        return _plants_objective(config, params, sim, plants)

    def f(z, scenarios):
        m = simulate(with_gains(params, z, names), scenarios, sim).metrics
        costs = scenario_costs(config.objective, m, start_distance(params, scenarios, sim))
        return aggregate(config.objective, costs), (costs, m)

    return f


def _plants_objective(config: TuneConfig, params: SimParams, sim: SimConfig, plants):
    names = config.settings.gains
    objective = effective_objective(config)
    count = jax.tree_util.tree_leaves(plants)[0].shape[0]

    def f(z, scenarios):
        p = with_gains(params, z, names)
        m = jax.vmap(lambda plant: simulate(p.replace(plant=plant), scenarios, sim).metrics)(
            plants)
        m = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), m)
        distance = jnp.tile(start_distance(params, scenarios, sim), count)
        costs = scenario_costs(config.objective, m, distance)
        return aggregate(objective, costs), (costs, m)

    return f
