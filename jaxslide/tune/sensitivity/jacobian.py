"""Per-scenario derivatives of the SPEC §7 metrics with respect to the sliding-DS gains.

``J[i, k, g] = ∂ metric_k(scenario i) / ∂ gain_g`` in forward mode (:func:`sensitivities`),
the elasticities ``E = J · gain / metric``, central finite differences
(:func:`finite_differences`) and secants over a finite step (:func:`secant_sensitivities`).
See :mod:`jaxslide.tune.sensitivity` for why forward mode and what the derivatives mean.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.control.sliding_ds import GAIN_RANGES, SlidingDSGains
from jaxslide.metrics import INDICATOR_METRICS, METRIC_NAMES
from jaxslide.model.scenarios import Scenarios
from jaxslide.simulate import SimConfig, SimParams, simulate
from jaxslide.tune import gains as gain_map

#: Gains studied by default: M, λ_n, F_n, ξ_max (the paper's tuned ones; λ_t is 0 at the
#: paper's point, where its elasticity is undefined).
DEFAULT_GAINS = ("virtual_mass", "normal_damping", "force_limit", "max_contact_speed")

#: The float metrics that get a derivative (all but the indicators), in METRIC_NAMES order.
SENSITIVITY_METRICS = tuple(n for n in METRIC_NAMES if n not in INDICATOR_METRICS)

#: Central-difference step, relative to max(|gain|, 1) (float64): smaller steps let the
#: simulation's rounding noise dominate small derivatives (error ∝ 1/h), larger ones start to
#: straddle exact-mode switches (README, "Sensitivity studies").
FD_RELATIVE_STEP = 1e-4
#: Below this absolute derivative scale a (metric, gain) pair counts as identically zero.
ZERO_DERIVATIVE = 1e-9

#: Secant step of :func:`secant_sensitivities`: this fraction of each gain's secant unit.
SECANT_FRACTION = 0.05

#: What the secant fraction is a fraction of (:func:`secant_units`): "range", each gain's
#: SPEC §4 range (the same step at every operating point), or "gain", its value (the relative
#: change a user makes by hand: ±5 % of M's 0.2–20 kg range is ±1 kg, half of the paper's
#: 2 kg).
SECANT_SCALES = ("range", "gain")

#: Rungs of the secant ladder (:func:`secant_ladder`), FD scale to SECANT_FRACTION.
LADDER_STEPS = 5

#: Elasticities only where |metric| exceeds this fraction of the batch's largest |metric|
#: (a metric of 0, e.g. the mean force of a run without contact, has no log).
ELASTICITY_FLOOR = 1e-3


class Sensitivity(NamedTuple):
    """Per-scenario sensitivities (N scenarios, K = len(metric_names), G = len(gain_names)).

    metrics: (N, K) metric values at the gains;  jacobian: (N, K, G) ∂ metric / ∂ gain
    [metric unit / gain unit];  elasticity: (N, K, G) ∂ log metric / ∂ log gain [-], NaN where
    the metric is ~0 (see ELASTICITY_FLOOR) or the gain is 0
    metric_names, gain_names: row and column names;  gain_values: (G,) the gains
    """

    metrics: jnp.ndarray
    jacobian: jnp.ndarray
    elasticity: jnp.ndarray
    metric_names: tuple[str, ...]
    gain_names: tuple[str, ...]
    gain_values: jnp.ndarray


def check_gains(gains, planner: str = "linear_ds") -> tuple[str, ...]:
    """Validate the names to differentiate by: SPEC §4 gains (GAIN_RANGES) or the tunable
    parameters ``planner.<field>`` of the planner stage ``planner`` (``Planner.tunable``);
    returns them as a tuple."""
    if isinstance(gains, str):
        gains = (gains,)
    gains = tuple(gains)
    planner_params = gain_map.planner_tunable(planner)
    known = ", ".join([f"{k} {GAIN_RANGES[k]}" for k in GAIN_RANGES]
                      + [f"{k} ({p.lo}, {p.hi})" for k, p in planner_params.items()])
    if not gains:
        raise ValueError(f"give at least one gain; known: {known}")
    unknown = [g for g in gains if g not in GAIN_RANGES and g not in planner_params]
    if unknown:
        raise ValueError(f"unknown gain(s) {unknown}; the sliding-DS gains (SPEC §4) and the "
                         f"planner {planner!r}'s parameters, with their ranges, are: {known}")
    duplicates = sorted({g for g in gains if gains.count(g) > 1})
    if duplicates:
        raise ValueError(f"gain(s) {duplicates} given more than once")
    return gains


def with_gains(params: SimParams, gain_names, values) -> SimParams:
    """``params`` with the named sliding gains and ``planner.<field>`` parameters set to
    ``values`` (G,)."""
    sliding = params.controller.sliding.replace(
        **{name: values[i] for i, name in enumerate(gain_names)
           if not gain_map.is_planner_name(name)})
    params = params.replace(controller=params.controller.replace(sliding=sliding))
    planner = {gain_map.planner_field(name): values[i] for i, name in enumerate(gain_names)
               if gain_map.is_planner_name(name)}
    return params.replace(planner=params.planner.replace(**planner)) if planner else params


def gain_vector(params: SimParams, gain_names) -> jnp.ndarray:
    """(G,) current values of the named gains and planner parameters, in the default float
    dtype."""
    sliding: SlidingDSGains = params.controller.sliding
    return jnp.asarray([getattr(params.planner, gain_map.planner_field(n))
                        if gain_map.is_planner_name(n) else getattr(sliding, n)
                        for n in gain_names], jnp.result_type(float))


def metric_matrix(params, scenarios, values, config, gain_names):
    """(N, K) SENSITIVITY_METRICS at the gains ``gain_names`` = ``values`` (G,)."""
    metrics = simulate(with_gains(params, gain_names, values), scenarios, config).metrics
    columns = []
    for name in SENSITIVITY_METRICS:
        x = getattr(metrics, name)
        if not jnp.issubdtype(x.dtype, jnp.floating):  # a new indicator must be listed
            raise TypeError(f"metric {name} has dtype {x.dtype}; declare it metric_field(indicator=True)")
        columns.append(x.astype(values.dtype))
    return jnp.stack(columns, -1)


@functools.partial(jax.jit, static_argnames=("config", "gain_names"))
def metric_values(params, scenarios, values, config, gain_names):
    """Jitted :func:`metric_matrix`."""
    return metric_matrix(params, scenarios, values, config, gain_names)


@functools.partial(jax.jit, static_argnames=("config", "gain_names"))
def forward_jacobian(params, scenarios, values, config, gain_names):
    """(N, K) metrics and (N, K, G) Jacobian: one JVP per gain, vmapped over the tangent
    basis so that the primal pass is shared."""
    def column(tangent):
        return jax.jvp(lambda v: metric_matrix(params, scenarios, v, config, gain_names),
                       (values,), (tangent,))

    return jax.vmap(column, out_axes=(None, -1))(jnp.eye(values.shape[0], dtype=values.dtype))


def elasticities(metrics, jacobian, gain_values, floor: float = ELASTICITY_FLOOR):
    """(N, K, G) ∂ log m / ∂ log g = J · g / m; NaN where |m| ≤ floor · max |m| over the
    batch (per metric) or g = 0."""
    metrics, jacobian = jnp.asarray(metrics), jnp.asarray(jacobian)
    gain_values = jnp.asarray(gain_values, jacobian.dtype)
    scale = jnp.max(jnp.abs(metrics), axis=0, keepdims=True)
    ok = (jnp.abs(metrics) > jnp.maximum(floor * scale, ZERO_DERIVATIVE))[..., None]
    ok = ok & (gain_values != 0)
    safe = jnp.where(ok, metrics[..., None], 1.0)
    return jnp.where(ok, jacobian * gain_values / safe, jnp.nan)


def sensitivities(params: SimParams, scenarios: Scenarios, config: SimConfig = SimConfig(),
                  gains=DEFAULT_GAINS) -> Sensitivity:
    """Forward-mode per-scenario Jacobian of every float metric with respect to ``gains``
    (names of SlidingDSGains fields), at the gains in ``params``, in ``params``' mode."""
    gain_names = check_gains(gains, config.planner)
    values = gain_vector(params, gain_names)
    metrics, jac = forward_jacobian(params, scenarios, values, config, gain_names)
    return Sensitivity(metrics=metrics, jacobian=jac,
                       elasticity=elasticities(metrics, jac, values),
                       metric_names=SENSITIVITY_METRICS, gain_names=gain_names,
                       gain_values=values)


def finite_differences(params: SimParams, scenarios: Scenarios, config: SimConfig = SimConfig(),
                       gains=DEFAULT_GAINS, step: float = FD_RELATIVE_STEP) -> np.ndarray:
    """(N, K, G) central differences (m(g + h e_j) - m(g - h e_j)) / 2h, h = step · max(|g_j|, 1).

    Run it in float64 (``with jax.enable_x64(True)``, scenarios built inside) with the
    default step: in float32 a relative step of 1e-5 is below the metrics' rounding noise.
    """
    gain_names = check_gains(gains, config.planner)
    values = gain_vector(params, gain_names)
    columns = []
    for j in range(len(gain_names)):
        h = step * max(abs(float(values[j])), 1.0)
        e = jnp.zeros_like(values).at[j].set(h)
        plus = metric_values(params, scenarios, values + e, config, gain_names)
        minus = metric_values(params, scenarios, values - e, config, gain_names)
        columns.append((np.asarray(plus, float) - np.asarray(minus, float)) / (2.0 * h))
    return np.stack(columns, -1)


def _secants(params, scenarios, config, gain_names, half_steps) -> np.ndarray:
    """(N, K, G) (m(g + h_j e_j) - m(g - h_j e_j)) / 2 h_j for the (G,) ``half_steps`` h,
    one-sided where a step would leave the gain's range."""
    values = gain_vector(params, gain_names)
    columns = []
    for j, name in enumerate(gain_names):
        lo, hi = gain_map.param_range(name, config.planner)
        g, h = float(values[j]), float(half_steps[j])
        up, down = min(g + h, hi), max(g - h, lo)
        plus = metric_values(params, scenarios, values.at[j].set(up), config, gain_names)
        minus = metric_values(params, scenarios, values.at[j].set(down), config, gain_names)
        columns.append((np.asarray(plus, float) - np.asarray(minus, float)) / (up - down))
    return np.stack(columns, -1)


def range_widths(gain_names, planner) -> np.ndarray:
    """(G,) hi - lo of each gain's range (SPEC §4, or the planner parameter's)."""
    return np.array([np.subtract(*gain_map.param_range(n, planner)[::-1]) for n in gain_names],
                    float)


def secant_units(values, gain_names, planner: str = "linear_ds",
                 scale: str = "range") -> np.ndarray:
    """(G,) what a secant fraction is a fraction of, in gain units: each gain's range width
    (``scale`` "range") or |gain| (``scale`` "gain"; a gain at 0 has no relative step, and
    raises a ValueError naming it)."""
    if scale not in SECANT_SCALES:
        raise ValueError(f"secant scale = {scale!r} is not one of {SECANT_SCALES}")
    if scale == "range":
        return range_widths(gain_names, planner)
    units = np.abs(np.asarray(values, float))
    for name, unit in zip(gain_names, units):
        if not unit > 0.0:
            raise ValueError(f"secant scale 'gain': {name} = 0 has no relative step; use the "
                             f"range scale")
    return units


def secant_sensitivities(params: SimParams, scenarios: Scenarios,
                         config: SimConfig = SimConfig(), gains=DEFAULT_GAINS,
                         fraction: float = SECANT_FRACTION, scale: str = "range") -> np.ndarray:
    """(N, K, G) central difference over ± ``fraction`` of each gain's secant unit
    (:func:`secant_units`: its SPEC §4 range, a planner parameter's tuning range, or the
    gain's value; one-sided where that would leave the range): the large-scale effect of a
    gain, informative also for the PIECEWISE_CONSTANT_METRICS whose derivative is 0."""
    if not 0.0 < fraction <= 0.5:
        raise ValueError(f"secant fraction = {fraction} is outside (0, 0.5]")
    gain_names = check_gains(gains, config.planner)
    units = secant_units(gain_vector(params, gain_names), gain_names, config.planner, scale)
    return _secants(params, scenarios, config, gain_names, fraction * units)


def ladder_steps(values, gain_names, planner: str = "linear_ds",
                 fraction: float = SECANT_FRACTION, count: int = LADDER_STEPS,
                 smallest: float = FD_RELATIVE_STEP, scale: str = "range") -> np.ndarray:
    """(count, G) half-steps h of :func:`secant_ladder`, geometric from the finite-difference
    scale, ``smallest`` · max(|g|, 1) (FD_RELATIVE_STEP: where central differences converge
    to the derivative), up to the study's secant, ``fraction`` of each gain's secant unit
    (:func:`secant_units` for ``scale``)."""
    if count < 2:
        raise ValueError(f"ladder steps = {count} must be at least 2 (FD scale and secant)")
    top = fraction * secant_units(values, gain_names, planner, scale)
    bottom = np.minimum(smallest * np.maximum(np.abs(np.asarray(values, float)), 1.0), top)
    return np.exp(np.linspace(np.log(bottom), np.log(top), count))


def secant_ladder(params: SimParams, scenarios: Scenarios, config: SimConfig = SimConfig(),
                  gains=DEFAULT_GAINS, fraction: float = SECANT_FRACTION,
                  count: int = LADDER_STEPS, smallest: float = FD_RELATIVE_STEP,
                  scale: str = "range"):
    """Secants at the half-steps of :func:`ladder_steps`: returns ((count, G) half-steps in
    gain units, (count, N, K, G) secants). Its last rung is :func:`secant_sensitivities` at
    ``fraction`` and ``scale``, its first a central difference at the finite-difference step
    (run it in float64, as :func:`finite_differences`)."""
    if not 0.0 < fraction <= 0.5:
        raise ValueError(f"secant fraction = {fraction} is outside (0, 0.5]")
    gain_names = check_gains(gains, config.planner)
    values = gain_vector(params, gain_names)
    steps = ladder_steps(values, gain_names, config.planner, fraction, count, smallest, scale)
    # The last rung exactly as secant_sensitivities computes it (the same float products).
    steps[-1] = fraction * secant_units(values, gain_names, config.planner, scale)
    return steps, np.stack([_secants(params, scenarios, config, gain_names, h) for h in steps])


def as_float64(tree):
    """Floating leaves of a pytree (Python floats included) as float64 arrays, other leaves
    as they are; call inside ``jax.enable_x64(True)`` (studies and finite-difference checks
    run in float64: see :data:`jaxslide.tune.sensitivity.study.PRECISIONS`)."""
    def cast(x):
        if isinstance(x, float) or (hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)):
            return jnp.asarray(np.asarray(x, np.float64), jnp.float64)
        return x
    return jax.tree_util.tree_map(cast, tree)
