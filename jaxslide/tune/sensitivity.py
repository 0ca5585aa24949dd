"""Sensitivity of the SPEC §7 metrics to the sliding-DS gains (SPEC §4), per scenario.

For a batch of N collision scenarios and G gains of :class:`SlidingDSGains`, the Jacobian
``J[i, k, g] = ∂ metric_k(scenario i) / ∂ gain_g`` at the current gains, for every float
metric k of :class:`jaxslide.metrics.Metrics`, and the elasticities
``E = J · gain / metric = ∂ log metric / ∂ log gain`` (unit-free, so gains of different units
compare). Both are aggregated by condition: nominal speed, design impact angle γ₀, pedestrian
type and behaviour.

Why forward mode: the gains are shared by the whole batch, so the Jacobian has N·K rows
(N scenarios × K = 18–23 float metrics) and only G = 4–7 columns. Forward mode gets one column per
JVP: G tangents, pushed through the simulation together with one primal pass (``vmap`` over
the tangent basis, as ``jax.jacfwd`` does). Reverse mode gets one row — or, with a
per-scenario copy of the gains, one metric of every scenario — per VJP: K backward passes,
each ~3× a forward pass, and the whole trajectory stored (or rematerialised). Measured on the
2-core CPU (256 scenarios, 4 s, smooth mode, 4 gains): forward pass 0.22 s and the whole
forward-mode Jacobian 0.57 s in float32, 0.3 s and 0.9–1.5 s in float64 (the default, see
PRECISIONS), i.e. 3–5 forward passes for all 4 gains. The reverse-mode cross-check lives in
the tests.

What the derivatives mean: they are the derivatives of the simulated metric as computed,
thresholds included. Metrics that count control periods or pick a sample time (onset and
transient time, times above the ISO limits, sliding and frozen time, time to goal, hull
contact time, secondary collisions; :data:`PIECEWISE_CONSTANT_METRICS`) are piecewise
constant in the gains: their derivative is zero almost everywhere, in both modes (the smooth
mode smooths the controller's switches, not these metric definitions; the soft_* surrogates of
Metrics, where present, are smooth). For those,
:func:`secant_sensitivities` gives a central difference over a finite step
(:data:`SECANT_FRACTION` of each gain's range) on the whole batch, and the plots use it.

The check: central finite differences ``(m(g + h) - m(g - h)) / 2h`` with a relative step
:data:`FD_RELATIVE_STEP` on a sample of scenarios, in float64, for every gain and metric, in
both controller modes (``smooth``, whose derivatives are continuous, and ``exact``, whose
hard switches make the metrics discontinuous at isolated gain values), against the
forward-mode Jacobian of the same sample, mode and precision.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import platform
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.control.sliding_ds import GAIN_RANGES, SlidingDSGains
from jaxslide.control.smooth import EXACT, MODES, SMOOTH
from jaxslide.metrics import METRIC_NAMES
from jaxslide.model.scenarios import BEHAVIOURS, PEDESTRIAN_TYPES, Scenarios
from jaxslide.simulate import SimConfig, SimParams, simulate

#: Gains studied by default: M, λ_n, F_n, ξ_max (the paper's tuned ones; λ_t is 0 at the
#: paper's point, where its elasticity is undefined).
DEFAULT_GAINS = ("virtual_mass", "normal_damping", "force_limit", "max_contact_speed")

#: Boolean indicators of Metrics: no derivative.
INDICATOR_METRICS = ("contacted", "settled", "reached_goal")

#: The float metrics that get a derivative, in METRIC_NAMES order.
SENSITIVITY_METRICS = tuple(n for n in METRIC_NAMES if n not in INDICATOR_METRICS)

#: Metrics that count samples or select a sample time: derivative 0 almost everywhere.
PIECEWISE_CONSTANT_METRICS = ("onset_time", "transient_time", "sliding_time",
                              "time_above_quasi_static", "time_above_transient",
                              "time_to_goal", "frozen_time", "secondary_collisions",
                              "hull_contact_time")

#: Metrics shown in the heat maps, the bar chart and the printed table; with the smooth
#: out-of-band time (a differentiable stand-in for the transient time) where Metrics has it.
KEY_METRICS = ("peak_force", "mean_force", "transient_time", "progress") + tuple(
    n for n in ("soft_out_of_band_time",) if n in METRIC_NAMES)

#: Central-difference step, relative to max(|gain|, 1) (float64). Measured on 8 default
#: scenarios (4 s): at 1e-5 to 1e-7 rounding noise of the simulation dominates small
#: derivatives (peak force vs λ_n: error ∝ 1/h, up to 1 % of the sample's scale at 1e-7);
#: at 1e-3 the steps start to straddle exact-mode switches (3.5 % of pairs off at 16 samples).
FD_RELATIVE_STEP = 1e-4
#: A scenario's AD and FD derivatives agree when their relative difference is below this.
FD_TOLERANCE = 1e-2
#: Relative differences are taken against max(|fd|, |ad|, FD_SCALE_FLOOR × the largest
#: |derivative| of that (metric, gain) over the sample): near-zero derivatives of one
#: scenario are compared on the scale of the others.
FD_SCALE_FLOOR = 1e-2
#: Below this absolute derivative scale a (metric, gain) pair counts as identically zero.
ZERO_DERIVATIVE = 1e-9
#: Scenarios checked against finite differences by default.
DEFAULT_FD_SAMPLES = 8

#: Secant step of :func:`secant_sensitivities`: this fraction of each gain's SPEC §4 range.
SECANT_FRACTION = 0.05

#: Elasticities only where |metric| exceeds this fraction of the batch's largest |metric|
#: (a metric of 0, e.g. the mean force of a run without contact, has no log).
ELASTICITY_FLOOR = 1e-3

#: Impact-angle bins over the generator's range; speeds with at most MAX_SPEED_LEVELS
#: distinct values are binned by value, otherwise into SPEED_BINS equal-width bins.
ANGLE_BINS = 5
MAX_SPEED_LEVELS = 8
SPEED_BINS = 4

#: Groupings of :func:`condition_bins`.
CONDITIONS = ("speed", "impact_angle", "pedestrian", "behaviour")

#: Floating-point precision of a study. float64 is the default: in float32 the forward-mode
#: derivatives of a 4 s run differ from float64 by more than 1 % in 15–55 % of the scenarios
#: (peak force worst, correlation over the batch down to 0.85 for progress), even with the
#: sensor noise off, while the metrics agree to a median 2e-5: the contact dynamics amplify
#: rounding in the tangents. On the 2-core CPU float64 costs about 2× (1.0 s against 0.5 s
#: for 256 scenarios, 4 gains, 4 s). Note that jax.random draws a different sensor-noise
#: sequence in float64, so a float64 study sees other noise than a float32 ``simulate``.
PRECISIONS = ("float64", "float32")

#: Default horizon of the command-line study [s] (a 4 s run covers approach, impact,
#: transient and most of the slide).
DEFAULT_HORIZON = 4.0

GAIN_UNITS = {"virtual_mass": "kg", "tangential_damping": "kg/s", "normal_damping": "kg/s",
              "force_limit": "N", "activation_force": "N", "max_contact_speed": "m/s",
              "release_force": "N"}
METRIC_UNITS = {"peak_force": "N", "onset_time": "s", "transient_time": "s", "mean_force": "N",
                "std_force": "N", "force_error": "N", "sliding_time": "s",
                "time_above_quasi_static": "s", "impulse_above_quasi_static": "N·s",
                "time_above_transient": "s", "impulse_above_transient": "N·s",
                "progress": "m", "time_to_goal": "s", "lateral_deviation": "m",
                "frozen_time": "s", "secondary_collisions": "-", "hull_contact_time": "s",
                "peak_hull_force": "N", "soft_time_above_quasi_static": "s",
                "soft_out_of_band_time": "s", "soft_frozen_time": "s", "hull_impulse": "N·s",
                "bystander_impulse": "N·s", "soft_sliding_time": "s", "soft_force_rms": "N"}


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


def check_gains(gains) -> tuple[str, ...]:
    """Validate gain names against the SPEC §4 table (GAIN_RANGES); returns them as a tuple."""
    if isinstance(gains, str):
        gains = (gains,)
    gains = tuple(gains)
    if not gains:
        raise ValueError(f"give at least one gain; known gains: {sorted(GAIN_RANGES)}")
    unknown = [g for g in gains if g not in GAIN_RANGES]
    if unknown:
        known = ", ".join(f"{k} {GAIN_RANGES[k]}" for k in GAIN_RANGES)
        raise ValueError(f"unknown gain(s) {unknown}; the sliding-DS gains (SPEC §4, with "
                         f"their ranges) are: {known}")
    duplicates = sorted({g for g in gains if gains.count(g) > 1})
    if duplicates:
        raise ValueError(f"gain(s) {duplicates} given more than once")
    return gains


def with_gains(params: SimParams, gain_names, values) -> SimParams:
    """``params`` with the sliding gains ``gain_names`` set to ``values`` (G,)."""
    sliding = params.controller.sliding.replace(
        **{name: values[i] for i, name in enumerate(gain_names)})
    return params.replace(controller=params.controller.replace(sliding=sliding))


def gain_vector(params: SimParams, gain_names) -> jnp.ndarray:
    """(G,) current values of the named sliding gains, in the default float dtype."""
    sliding: SlidingDSGains = params.controller.sliding
    return jnp.asarray([getattr(sliding, n) for n in gain_names], jnp.result_type(float))


def _metric_matrix(params, scenarios, values, config, gain_names):
    """(N, K) SENSITIVITY_METRICS at gains ``values``."""
    metrics = simulate(with_gains(params, gain_names, values), scenarios, config).metrics
    columns = []
    for name in SENSITIVITY_METRICS:
        x = getattr(metrics, name)
        if not jnp.issubdtype(x.dtype, jnp.floating):  # a new indicator must be listed
            raise TypeError(f"metric {name} has dtype {x.dtype}; add it to INDICATOR_METRICS")
        columns.append(x.astype(values.dtype))
    return jnp.stack(columns, -1)


@functools.partial(jax.jit, static_argnames=("config", "gain_names"))
def _metric_values(params, scenarios, values, config, gain_names):
    return _metric_matrix(params, scenarios, values, config, gain_names)


@functools.partial(jax.jit, static_argnames=("config", "gain_names"))
def _forward_jacobian(params, scenarios, values, config, gain_names):
    """(N, K) metrics and (N, K, G) Jacobian: one JVP per gain, vmapped over the tangent
    basis so that the primal pass is shared."""
    def column(tangent):
        return jax.jvp(lambda v: _metric_matrix(params, scenarios, v, config, gain_names),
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
    gain_names = check_gains(gains)
    values = gain_vector(params, gain_names)
    metrics, jac = _forward_jacobian(params, scenarios, values, config, gain_names)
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
    gain_names = check_gains(gains)
    values = gain_vector(params, gain_names)
    columns = []
    for j in range(len(gain_names)):
        h = step * max(abs(float(values[j])), 1.0)
        e = jnp.zeros_like(values).at[j].set(h)
        plus = _metric_values(params, scenarios, values + e, config, gain_names)
        minus = _metric_values(params, scenarios, values - e, config, gain_names)
        columns.append((np.asarray(plus, float) - np.asarray(minus, float)) / (2.0 * h))
    return np.stack(columns, -1)


def secant_sensitivities(params: SimParams, scenarios: Scenarios,
                         config: SimConfig = SimConfig(), gains=DEFAULT_GAINS,
                         fraction: float = SECANT_FRACTION) -> np.ndarray:
    """(N, K, G) central difference over ± ``fraction`` of each gain's SPEC §4 range (one-sided
    where that would leave the range): the large-scale effect of a gain, informative also for
    the PIECEWISE_CONSTANT_METRICS whose derivative is 0."""
    if not 0.0 < fraction <= 0.5:
        raise ValueError(f"secant fraction = {fraction} is outside (0, 0.5]")
    gain_names = check_gains(gains)
    values = gain_vector(params, gain_names)
    columns = []
    for j, name in enumerate(gain_names):
        lo, hi = GAIN_RANGES[name]
        g = float(values[j])
        up, down = min(g + fraction * (hi - lo), hi), max(g - fraction * (hi - lo), lo)
        plus = _metric_values(params, scenarios, values.at[j].set(up), config, gain_names)
        minus = _metric_values(params, scenarios, values.at[j].set(down), config, gain_names)
        columns.append((np.asarray(plus, float) - np.asarray(minus, float)) / (up - down))
    return np.stack(columns, -1)


# --- agreement with finite differences ----------------------------------------------------


def relative_differences(ad, fd, floor: float = FD_SCALE_FLOOR) -> np.ndarray:
    """(S, K, G) |ad - fd| / max(|ad|, |fd|, floor · max over S of |ad|, |fd|); 0 where a
    (metric, gain) pair is identically zero on the sample."""
    ad, fd = np.asarray(ad, float), np.asarray(fd, float)
    scale = np.maximum(np.abs(ad).max(0), np.abs(fd).max(0))
    denom = np.maximum(np.maximum(np.abs(ad), np.abs(fd)), np.maximum(floor * scale,
                                                                      ZERO_DERIVATIVE))
    return np.abs(ad - fd) / denom


def _correlation(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 2 or np.std(a) < 1e-300 or np.std(b) < 1e-300 or not (
            np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return None
    return float(np.corrcoef(a, b)[0, 1])


def agreement(ad, fd, metric_names, gain_names, tolerance: float = FD_TOLERANCE) -> dict:
    """Per metric and gain: median and max relative difference, fraction of scenarios within
    ``tolerance``, Pearson correlation over the sample (None if either side is constant),
    and whether the pair is identically zero on the sample."""
    ad, fd = np.asarray(ad, float), np.asarray(fd, float)
    rel = relative_differences(ad, fd)
    scale = np.maximum(np.abs(ad).max(0), np.abs(fd).max(0))
    out: dict = {}
    for k, metric in enumerate(metric_names):
        out[metric] = {}
        for g, gain in enumerate(gain_names):
            r = rel[:, k, g]
            out[metric][gain] = {
                "median_relative_error": float(np.median(r)),
                "max_relative_error": float(np.max(r)),
                "fraction_within_tolerance": float(np.mean(r <= tolerance)),
                "correlation": _correlation(ad[:, k, g], fd[:, k, g]),
                "zero": bool(scale[k, g] <= ZERO_DERIVATIVE),
            }
    return out


def _as_float64(tree):
    """Floating leaves of a pytree (Python floats included) as float64 arrays; call inside
    ``jax.enable_x64(True)``."""
    def cast(x):
        if isinstance(x, float) or (hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)):
            return jnp.asarray(np.asarray(x, np.float64), jnp.float64)
        return x
    return jax.tree_util.tree_map(cast, tree)


def sample_indices(count: int, samples: int, seed: int = 0) -> np.ndarray:
    """``samples`` distinct scenario indices (sorted), drawn from ``seed``."""
    samples = min(samples, count)
    return np.sort(np.random.default_rng(seed).choice(count, size=samples, replace=False))


def check_against_finite_differences(params: SimParams, scenarios: Scenarios, config: SimConfig,
                                     gains=DEFAULT_GAINS, samples: int = DEFAULT_FD_SAMPLES,
                                     modes=MODES, seed: int = 0, step: float = FD_RELATIVE_STEP,
                                     tolerance: float = FD_TOLERANCE,
                                     reference: Sensitivity | None = None) -> dict:
    """Forward-mode Jacobian against central differences on ``samples`` scenarios, in float64,
    in each controller mode of ``modes``.

    Returns a JSON-ready dict: ``indices``, ``step``, ``tolerance``, per mode the agreement
    (:func:`agreement`) and the sample's AD and FD Jacobians, ``smooth_vs_exact`` (the AD
    Jacobians of the two modes compared, where both ran) and, given ``reference`` (the
    float32 study of the whole batch), ``float32_vs_float64`` (its rows of the sample against
    the float64 AD Jacobian of its mode).
    """
    gain_names = check_gains(gains)
    for m in modes:
        if m not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {m!r}")
    # The study's own mode first.
    modes = sorted(dict.fromkeys(modes), key=lambda m: m != params.controller.mode)
    idx = sample_indices(scenarios.size, samples, seed)
    report: dict[str, Any] = {"indices": idx.tolist(), "step": step, "tolerance": tolerance,
                              "precision": "float64", "modes": {}}
    jacobians = {}
    with jax.enable_x64(True):
        sample = _as_float64(jax.device_get(scenarios.take(idx)))
        for mode in modes:
            p = _as_float64(params.replace(controller=params.controller.replace(mode=mode)))
            t0 = time.perf_counter()
            ad = np.asarray(sensitivities(p, sample, config, gain_names).jacobian, float)
            fd = finite_differences(p, sample, config, gain_names, step)
            jacobians[mode] = ad
            report["modes"][mode] = {
                "agreement": agreement(ad, fd, SENSITIVITY_METRICS, gain_names, tolerance),
                "ad": ad.tolist(), "fd": fd.tolist(),
                "seconds": time.perf_counter() - t0}
    if SMOOTH in jacobians and EXACT in jacobians:
        report["smooth_vs_exact"] = agreement(jacobians[SMOOTH], jacobians[EXACT],
                                              SENSITIVITY_METRICS, gain_names, tolerance)
    if reference is not None:
        mode = params.controller.mode
        if mode in jacobians:
            report["float32_vs_float64"] = agreement(
                np.asarray(reference.jacobian, float)[idx], jacobians[mode],
                SENSITIVITY_METRICS, gain_names, tolerance)
    return report


# --- aggregation by condition ---------------------------------------------------------------


def _bin_labels(edges, unit):
    return [f"[{a:.2f}, {b:.2f}) {unit}" for a, b in zip(edges[:-1], edges[1:])]


def _equal_bins(x, lo, hi, count):
    """Bin index in [0, count) for equal-width bins over [lo, hi] (the top edge included)."""
    edges = np.linspace(lo, hi, count + 1)
    if hi <= lo:
        return np.zeros(x.shape, int), edges
    return np.clip(np.searchsorted(edges, x, side="right") - 1, 0, count - 1), edges


def condition_bins(scenarios: Scenarios, angle_range=None) -> dict[str, dict]:
    """Per grouping in CONDITIONS: ``labels`` (B,), ``centres`` (B,) where numeric, and
    ``index`` (N,) the bin of each scenario (every scenario in exactly one bin).

    speed: the distinct nominal speeds (or SPEED_BINS bins if there are more than
    MAX_SPEED_LEVELS);  impact_angle: ANGLE_BINS bins of the design angle γ₀ over
    ``angle_range`` (the generator's range; default the batch's range);  pedestrian: the type
    of pedestrian 0 (the one the robot is aimed at);  behaviour: BEHAVIOURS.
    """
    speed = np.asarray(scenarios.nominal_speed, float)
    angle = np.asarray(scenarios.impact_angle, float)
    bins: dict[str, dict] = {}
    levels = np.unique(np.round(speed, 6))
    if levels.size <= MAX_SPEED_LEVELS:
        index = np.searchsorted(levels, np.round(speed, 6))
        bins["speed"] = {"labels": [f"{v:.2f} m/s" for v in levels], "centres": levels.tolist(),
                         "index": index}
    else:
        index, edges = _equal_bins(speed, speed.min(), speed.max(), SPEED_BINS)
        bins["speed"] = {"labels": _bin_labels(edges, "m/s"),
                         "centres": (0.5 * (edges[:-1] + edges[1:])).tolist(), "index": index}
    lo, hi = angle_range if angle_range is not None else (angle.min(), angle.max())
    index, edges = _equal_bins(angle, lo, hi, ANGLE_BINS)
    bins["impact_angle"] = {"labels": _bin_labels(edges, "rad"),
                            "centres": (0.5 * (edges[:-1] + edges[1:])).tolist(),
                            "edges": edges.tolist(), "index": index}
    bins["pedestrian"] = {"labels": list(PEDESTRIAN_TYPES), "centres": None,
                          "index": np.asarray(scenarios.ped_type)[:, 0].astype(int)}
    bins["behaviour"] = {"labels": list(BEHAVIOURS), "centres": None,
                         "index": np.asarray(scenarios.behaviour).astype(int)}
    return bins


def _nan_stats(values, mask):
    """Mean and std over the selected scenarios of (N, K, G) values, NaN-aware."""
    sel = values[mask]
    finite = np.isfinite(sel)
    n = finite.sum(0)
    total = np.where(finite, sel, 0.0).sum(0)
    mean = np.where(n > 0, total / np.maximum(n, 1), np.nan)
    dev = np.where(finite, sel - mean, 0.0)
    std = np.where(n > 0, np.sqrt((dev ** 2).sum(0) / np.maximum(n, 1)), np.nan)
    return mean, std


def aggregate(values, bins: dict[str, dict], metric_names, gain_names) -> dict:
    """Mean and std of (N, K, G) ``values`` per bin of each grouping (NaNs, e.g. undefined
    elasticities, are left out of a bin's statistics).

    Returns {grouping: {"labels", "count", "mean": {metric: {gain: (B,)}}, "std": ...}}.
    """
    values = np.asarray(values, float)
    out = {}
    for grouping, spec in bins.items():
        labels, index = spec["labels"], np.asarray(spec["index"])
        means, stds, counts = [], [], []
        for b in range(len(labels)):
            mask = index == b
            counts.append(int(mask.sum()))
            mean, std = _nan_stats(values, mask)
            means.append(mean)
            stds.append(std)
        means, stds = np.stack(means, 0), np.stack(stds, 0)  # (B, K, G)
        out[grouping] = {
            "labels": labels, "count": counts,
            "mean": {m: {g: means[:, k, j].tolist() for j, g in enumerate(gain_names)}
                     for k, m in enumerate(metric_names)},
            "std": {m: {g: stds[:, k, j].tolist() for j, g in enumerate(gain_names)}
                    for k, m in enumerate(metric_names)},
        }
    return out


def speed_angle_grid(values, bins: dict[str, dict]):
    """(S, A) scenario counts and (S, A, K, G) mean of ``values`` per speed × angle cell
    (NaN for an empty cell)."""
    values = np.asarray(values, float)
    si, ai = np.asarray(bins["speed"]["index"]), np.asarray(bins["impact_angle"]["index"])
    s, a = len(bins["speed"]["labels"]), len(bins["impact_angle"]["labels"])
    count = np.zeros((s, a), int)
    mean = np.full((s, a) + values.shape[1:], np.nan)
    for i in range(s):
        for j in range(a):
            mask = (si == i) & (ai == j)
            count[i, j] = int(mask.sum())
            if count[i, j]:
                mean[i, j] = _nan_stats(values, mask)[0]
    return count, mean


def summary(values, metric_names, gain_names) -> dict:
    """Batch mean, std, median and count of the finite (N, K, G) values per metric and gain."""
    values = np.asarray(values, float)
    mean, std = _nan_stats(values, np.ones(values.shape[0], bool))
    with warnings.catch_warnings():  # all-NaN columns (undefined elasticities) give NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(np.where(np.isfinite(values), values, np.nan), 0)
    count = np.isfinite(values).sum(0)
    return {m: {g: {"mean": float(mean[k, j]), "std": float(std[k, j]),
                    "median": float(median[k, j]), "count": int(count[k, j])}
                for j, g in enumerate(gain_names)}
            for k, m in enumerate(metric_names)}


# --- the study: run, report, plots ---------------------------------------------------------


def versions() -> dict:
    import jaxlib

    return {"python": platform.python_version(), "jax": jax.__version__,
            "jaxlib": getattr(jaxlib, "__version__", "unknown"), "numpy": np.__version__,
            "backend": jax.default_backend()}


def _jsonable(x):
    """NaN/inf → None (strict JSON), NumPy → Python."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def run_study(params: SimParams, scenarios: Scenarios, config: SimConfig, gains=DEFAULT_GAINS,
              *, fd_samples: int = DEFAULT_FD_SAMPLES, secant_fraction: float = SECANT_FRACTION,
              angle_range=None, per_scenario: bool = False, fd_seed: int = 0,
              precision: str = "float64") -> dict:
    """The whole study as a JSON-ready dict (see :func:`write_study`): the forward-mode
    sensitivities of the batch in ``params``' mode, the secant sensitivities
    (``secant_fraction`` 0: skipped), aggregates by condition, and the finite-difference check
    of ``fd_samples`` scenarios in both modes (0: skipped).

    precision: "float64" (default; see PRECISIONS for why) runs everything under
    ``jax.enable_x64``; "float32" runs the batch in float32 and adds ``float32_vs_float64``
    to the finite-difference report.
    """
    gain_names = check_gains(gains)
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    kwargs = dict(fd_samples=fd_samples, secant_fraction=secant_fraction,
                  angle_range=angle_range, per_scenario=per_scenario, fd_seed=fd_seed)
    if precision == "float32":
        report = _study(params, scenarios, config, gain_names, reference=True, **kwargs)
    else:
        with jax.enable_x64(True):
            report = _study(_as_float64(params), _as_float64(jax.device_get(scenarios)),
                            config, gain_names, reference=False, **kwargs)
    report["config"]["precision"] = precision
    return report


def _study(params, scenarios, config, gain_names, *, fd_samples, secant_fraction, angle_range,
           per_scenario, fd_seed, reference) -> dict:
    timing = {}
    t0 = time.perf_counter()
    sens = jax.device_get(sensitivities(params, scenarios, config, gain_names))
    timing["jacobian_first_call_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(sensitivities(params, scenarios, config, gain_names).jacobian)
    timing["jacobian_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(_metric_values(params, scenarios, gain_vector(params, gain_names),
                                         config, gain_names))
    timing["forward_first_call_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(_metric_values(params, scenarios, gain_vector(params, gain_names),
                                         config, gain_names))
    timing["forward_s"] = time.perf_counter() - t0

    names = sens.metric_names
    jac, ela = np.asarray(sens.jacobian, float), np.asarray(sens.elasticity, float)
    values = {"derivative": jac, "elasticity": ela}
    if secant_fraction:
        t0 = time.perf_counter()
        secant = secant_sensitivities(params, scenarios, config, gain_names, secant_fraction)
        timing["secant_s"] = time.perf_counter() - t0
        values["secant"] = secant
        values["secant_elasticity"] = np.asarray(
            elasticities(sens.metrics, secant, sens.gain_values), float)
    bins = condition_bins(scenarios, angle_range)
    counts, _ = speed_angle_grid(jac, bins)
    grid = {"speed_labels": bins["speed"]["labels"],
            "angle_labels": bins["impact_angle"]["labels"], "count": counts.tolist()}
    for kind, v in values.items():
        mean = speed_angle_grid(v, bins)[1]
        grid[kind] = {m: {g: mean[:, :, k, j].tolist() for j, g in enumerate(gain_names)}
                      for k, m in enumerate(names) if m in KEY_METRICS}

    report: dict[str, Any] = {
        "config": {"count": scenarios.size, "horizon": config.horizon,
                   "substeps": config.substeps, "latency_steps": config.latency_steps,
                   "estimator": config.estimator, "controller": params.controller.kind,
                   "mode": params.controller.mode,
                   "temperature": float(params.controller.temperature),
                   "gains": dict(zip(gain_names, np.asarray(sens.gain_values, float).tolist())),
                   "all_gains": {f.name: float(getattr(params.controller.sliding, f.name))
                                 for f in dataclasses.fields(SlidingDSGains)},
                   "fd_samples": fd_samples, "fd_step": FD_RELATIVE_STEP,
                   "fd_tolerance": FD_TOLERANCE, "secant_fraction": secant_fraction,
                   "elasticity_floor": ELASTICITY_FLOOR},
        "versions": versions(),
        "method": "forward mode (jax.jvp vmapped over the gain basis); elasticity = "
                  "J * gain / metric",
        "metrics": list(names), "gains": list(gain_names),
        "units": {"metrics": {m: METRIC_UNITS.get(m, "") for m in names},
                  "gains": {g: GAIN_UNITS.get(g, "") for g in gain_names}},
        "piecewise_constant_metrics": [m for m in names if m in PIECEWISE_CONSTANT_METRICS],
        "metric_mean": dict(zip(names, np.nanmean(np.asarray(sens.metrics, float), 0).tolist())),
        "summary": {kind: summary(v, names, gain_names) for kind, v in values.items()},
        # Where the local derivative predicts the finite-step change (correlation over the
        # batch); a low one means jumps or strong curvature within the secant step.
        "secant_vs_derivative": (agreement(jac, values["secant"], names, gain_names)
                                 if "secant" in values else None),
        "aggregates": {kind: aggregate(v, bins, names, gain_names) for kind, v in values.items()},
        "speed_angle": grid,
    }
    if fd_samples:
        t0 = time.perf_counter()
        report["finite_differences"] = check_against_finite_differences(
            params, scenarios, config, gain_names, samples=fd_samples, seed=fd_seed,
            reference=sens if reference else None)
        timing["finite_differences_s"] = time.perf_counter() - t0
    if per_scenario:
        report["per_scenario"] = {
            "conditions": {"nominal_speed": np.asarray(scenarios.nominal_speed).tolist(),
                           "impact_angle": np.asarray(scenarios.impact_angle).tolist(),
                           "pedestrian": [PEDESTRIAN_TYPES[t] for t in
                                          np.asarray(scenarios.ped_type)[:, 0]],
                           "behaviour": [BEHAVIOURS[b] for b in np.asarray(scenarios.behaviour)]},
            "metrics": np.asarray(sens.metrics, float).tolist(),
            **{kind: v.tolist() for kind, v in values.items()}}
    report["timing"] = timing
    return report


def display_kind(report: dict, metric: str, elasticity: bool = False) -> str:
    """Which sensitivity the plots and the table show for ``metric``: the secant for the
    piecewise-constant metrics (if it was computed), else the forward-mode derivative."""
    secant = "secant" in report["summary"] and metric in report["piecewise_constant_metrics"]
    if elasticity:
        return "secant_elasticity" if secant else "elasticity"
    return "secant" if secant else "derivative"


def plot_heatmaps(report: dict, out_dir: Path, metrics=KEY_METRICS) -> list[Path]:
    """``heatmap_<metric>.png``: mean ∂ metric / ∂ gain per speed × impact-angle cell, one
    panel per gain (diverging colours centred on 0; cells annotated; empty cells grey)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid, gains = report["speed_angle"], report["gains"]
    counts = np.asarray(grid["count"])
    paths = []
    for metric in metrics:
        if metric not in report["metrics"]:
            continue
        kind = display_kind(report, metric)
        fig, axes = plt.subplots(1, len(gains), figsize=(3.6 * len(gains) + 0.5, 3.4),
                                 squeeze=False)
        for ax, gain in zip(axes[0], gains):
            z = np.asarray(grid[kind][metric][gain], float)
            z = np.where(counts > 0, z, np.nan)
            lim = np.nanmax(np.abs(z)) if np.isfinite(z).any() else 0.0
            lim = lim if lim > 0 else 1.0
            cmap = plt.get_cmap("RdBu_r").with_extremes(bad="0.85")
            im = ax.imshow(np.ma.masked_invalid(z), cmap=cmap, vmin=-lim, vmax=lim,
                           origin="lower", aspect="auto")
            for (i, j), v in np.ndenumerate(z):
                if np.isfinite(v):
                    ax.text(j, i, f"{v:.2g}", ha="center", va="center", fontsize=6)
            ax.set_xticks(range(len(grid["angle_labels"])))
            ax.set_xticklabels([lab.split(")")[0] + ")" for lab in grid["angle_labels"]],
                               rotation=45, ha="right", fontsize=6)
            ax.set_yticks(range(len(grid["speed_labels"])))
            ax.set_yticklabels(grid["speed_labels"], fontsize=7)
            ax.set_xlabel("impact angle γ₀ [rad]", fontsize=8)
            unit = f"{METRIC_UNITS.get(metric, '')}/{GAIN_UNITS.get(gain, '')}"
            ax.set_title(f"∂/∂ {gain} [{unit}]", fontsize=8)
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04).ax.tick_params(labelsize=6)
        axes[0][0].set_ylabel("nominal speed")
        how = ("secant ±{:.0%} of range".format(report["config"]["secant_fraction"])
               if kind == "secant" else f"forward mode, {report['config']['mode']}")
        fig.suptitle(f"{metric}: mean sensitivity per speed × impact angle ({how})", fontsize=9)
        fig.tight_layout()
        path = out_dir / f"heatmap_{metric}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_bars(report: dict, out_dir: Path, metrics=KEY_METRICS) -> Path:
    """``bars.png``: mean elasticity ∂ log metric / ∂ log gain per gain, one panel per key
    metric, with standard-error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [m for m in metrics if m in report["metrics"]]
    gains = report["gains"]
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.4 * len(metrics), 3.2), squeeze=False)
    for ax, metric in zip(axes[0], metrics):
        kind = display_kind(report, metric, elasticity=True)
        stats = report["summary"][kind][metric]
        mean = np.array([stats[g]["mean"] for g in gains], float)
        err = np.array([stats[g]["std"] / math.sqrt(max(stats[g]["count"], 1)) for g in gains],
                       float)
        ax.bar(range(len(gains)), np.nan_to_num(mean), yerr=np.nan_to_num(err),
               color=[f"C{i}" for i in range(len(gains))], capsize=3,
               hatch="//" if kind.startswith("secant") else None)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_xticks(range(len(gains)))
        ax.set_xticklabels(gains, rotation=30, ha="right", fontsize=7)
        ax.set_title(metric + (" (secant)" if kind.startswith("secant") else ""), fontsize=9)
    axes[0][0].set_ylabel("mean elasticity ∂ log m / ∂ log g")
    fig.tight_layout()
    path = out_dir / "bars.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_table(report: dict, metrics=KEY_METRICS) -> str:
    """Key metrics × gains: mean forward-mode derivative, mean elasticity, mean secant
    derivative, and the finite-difference agreement per mode (fraction of the sample within
    tolerance, median relative error)."""
    fd = report.get("finite_differences", {}).get("modes", {})
    modes = list(fd)
    metrics = [m for m in metrics if m in report["metrics"]]
    wm = max([len("metric")] + [len(m) for m in metrics]) + 2
    wg = max([len("gain")] + [len(g) for g in report["gains"]]) + 2
    head = (f"{'metric':<{wm}}{'gain':<{wg}}{'dM/dg':>11}{'elasticity':>11}{'secant':>11}"
            + "".join(f"{'FD ' + m + ' ok / med':>22}" for m in modes))
    lines = [head, "-" * len(head)]
    for metric in metrics:
        for gain in report["gains"]:
            d = report["summary"]["derivative"][metric][gain]["mean"]
            e = report["summary"]["elasticity"][metric][gain]["mean"]
            s = (report["summary"]["secant"][metric][gain]["mean"]
                 if "secant" in report["summary"] else float("nan"))
            row = f"{metric:<{wm}}{gain:<{wg}}{d:>11.3g}{e:>11.3g}{s:>11.3g}"
            for m in modes:
                a = fd[m]["agreement"][metric][gain]
                cell = ("zero" if a["zero"] else
                        f"{a['fraction_within_tolerance']:.2f} / {a['median_relative_error']:.1e}")
                row += f"{cell:>22}"
            lines.append(row)
    return "\n".join(lines)


def write_study(report: dict, out_dir: str | Path, plots: bool = True) -> list[Path]:
    """Write ``sensitivity.json`` and (with ``plots``) the heat maps and the bar chart."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "sensitivity.json"
    path.write_text(json.dumps(_jsonable(report), indent=1, allow_nan=False))
    paths = [path]
    if plots:
        paths += plot_heatmaps(report, out_dir)
        paths.append(plot_bars(report, out_dir))
    return paths


# --- command line ---------------------------------------------------------------------------


def _run_cli(args) -> int:
    from jaxslide.config import load_run_config
    from jaxslide.model.scenarios import generate_scenarios

    gains = check_gains(args.gains)
    if args.fd_samples < 0:
        raise ValueError(f"--fd-samples = {args.fd_samples} must be at least 0")
    if not 0.0 <= args.secant_fraction <= 0.5:
        raise ValueError(f"--secant-fraction = {args.secant_fraction} is outside [0, 0.5]")
    run = load_run_config(args.config)
    scenario_config = run.scenarios
    if args.count is not None:
        scenario_config = dataclasses.replace(scenario_config, count=args.count)
    sim = dataclasses.replace(run.sim, horizon=args.horizon, record=False, remat=False)
    params = run.params.replace(controller=run.params.controller.replace(mode=args.mode))
    if params.controller.kind != "sliding_ds":
        print(f"note: controller kind {params.controller.kind!r} does not use every sliding "
              "gain; their derivatives are 0")
    scenarios = generate_scenarios(scenario_config)
    t0 = time.perf_counter()
    report = run_study(params, scenarios, sim, gains, fd_samples=args.fd_samples,
                       secant_fraction=args.secant_fraction,
                       angle_range=scenario_config.impact_angle_range,
                       per_scenario=args.per_scenario, precision=args.precision)
    report["config"]["config_file"] = str(args.config)
    report["config"]["seed"] = scenario_config.seed
    report["timing"]["total_s"] = time.perf_counter() - t0
    print(f"sensitivity of {len(report['metrics'])} metrics to {len(gains)} gains: "
          f"{scenarios.size} scenarios, {sim.horizon} s, {params.controller.kind} "
          f"({args.mode}, temperature {float(params.controller.temperature):g}, "
          f"{args.precision}); "
          f"forward-mode Jacobian {report['timing']['jacobian_s']:.2f} s "
          f"(one forward pass {report['timing']['forward_s']:.2f} s)")
    print(format_table(report))
    fd = report.get("finite_differences")
    if fd:
        print(f"FD: central differences, relative step {fd['step']:g}, float64, on "
              f"{len(fd['indices'])} scenarios; 'ok' = fraction within relative error "
              f"{fd['tolerance']:g}, 'med' = median relative error")
    piecewise = [m for m in KEY_METRICS if m in report["piecewise_constant_metrics"]]
    if piecewise:
        print(f"{', '.join(piecewise)}: piecewise constant in the gains (derivative 0); "
              "plots show the secant")
    for path in write_study(report, args.out, plots=not args.no_plots):
        print(f"wrote {path}")
    return 0


def add_sensitivity_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``jaxslide sensitivity`` to an argparse subparsers object; returns the parser."""
    p = subparsers.add_parser(
        "sensitivity", help="per-scenario derivatives of every metric with respect to the gains",
        description="Forward-mode derivatives (and elasticities) of each SPEC §7 metric with "
                    "respect to the sliding-DS gains, per scenario, aggregated by speed, "
                    "impact angle, pedestrian type and behaviour, checked against central "
                    "finite differences (float64, smooth and exact modes) on a sample. "
                    "Writes DIR/sensitivity.json, DIR/heatmap_<metric>.png and DIR/bars.png.")
    p.add_argument("--config", default="configs/default.toml",
                   help="run config (default configs/default.toml)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--count", type=int, help="number of scenarios (default: the config's)")
    p.add_argument("--gains", nargs="+", default=list(DEFAULT_GAINS), metavar="GAIN",
                   help=f"sliding gains to differentiate by (default {' '.join(DEFAULT_GAINS)};"
                        f" any of {', '.join(GAIN_RANGES)})")
    p.add_argument("--fd-samples", type=int, default=DEFAULT_FD_SAMPLES,
                   help=f"scenarios checked against finite differences (default "
                        f"{DEFAULT_FD_SAMPLES}; 0: no check)")
    p.add_argument("--horizon", type=float, default=DEFAULT_HORIZON,
                   help=f"simulated time [s] (default {DEFAULT_HORIZON:g}; replaces the "
                        "config's)")
    p.add_argument("--mode", choices=MODES, default=SMOOTH,
                   help="controller mode of the study (default smooth; replaces the "
                        "config's). The finite-difference check runs both modes")
    p.add_argument("--secant-fraction", type=float, default=SECANT_FRACTION,
                   help=f"secant step as a fraction of each gain's range (default "
                        f"{SECANT_FRACTION:g}; 0: no secant)")
    p.add_argument("--precision", choices=PRECISIONS, default=PRECISIONS[0],
                   help="float precision (default float64: float32 derivatives of contact "
                        "runs are off by more than 1 %% in many scenarios)")
    p.add_argument("--per-scenario", action="store_true",
                   help="also write the per-scenario metrics, Jacobians and elasticities")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.set_defaults(func=_run_cli)
    return p
