"""The sensitivity study of a batch: forward-mode sensitivities, secants, aggregates by
condition (:mod:`jaxslide.grouping`), the speed × angle grid and the finite-difference check,
as one JSON-ready dict (:func:`run_study`)."""

from __future__ import annotations

import dataclasses
import math
import platform
import time
import warnings
from typing import Any

import jax
import numpy as np

from jaxslide import grouping
from jaxslide.control.sliding_ds import SlidingDSGains
from jaxslide.metrics import METRIC_UNITS, PIECEWISE_CONSTANT_METRICS, SMOOTH_COUNTERPARTS
from jaxslide.model.scenarios import BEHAVIOURS, PEDESTRIAN_TYPES, Scenarios
from jaxslide.simulate import SimConfig, SimParams
from jaxslide.tune.gains import unit_of
from jaxslide.tune.sensitivity.fd_check import (DEFAULT_FD_SAMPLES, FD_TOLERANCE, agreement,
                                                check_against_finite_differences)
from jaxslide.tune.sensitivity.jacobian import (DEFAULT_GAINS, ELASTICITY_FLOOR,
                                                FD_RELATIVE_STEP, LADDER_STEPS,
                                                SECANT_FRACTION, SECANT_SCALES, range_widths,
                                                as_float64, check_gains, elasticities,
                                                gain_vector, metric_values, secant_ladder,
                                                secant_units, sensitivities)
from jaxslide.tune.sensitivity.secant_check import (SECANT_SCALE_FLOOR, SECANT_TOLERANCE,
                                                    step_agreement)

#: Metrics shown in the heat maps, the bar chart and the printed table: the smooth statistics
#: of the sliding phase and of the transient (whose derivatives include the motion of the
#: phase's start; the exact ones' derivative holds it fixed) and the soft out-of-band time.
KEY_METRICS = ("peak_force", SMOOTH_COUNTERPARTS["mean_force"],
               SMOOTH_COUNTERPARTS["transient_time"], "progress", "soft_out_of_band_time")

#: Smallest rung of the secant ladder, relative to max(|gain|, 1), per precision: float64
#: resolves the finite-difference step; in float32 a step of 1e-4 is below the metrics'
#: rounding noise (see PRECISIONS), so the ladder starts at 1e-2.
LADDER_SMALLEST = {"float64": FD_RELATIVE_STEP, "float32": 1e-2}

#: Floating-point precision of a study. float64 is the default: the contact dynamics amplify
#: rounding in the tangents, so float32 derivatives of contact runs are off by more than 1 %
#: in many scenarios while the metrics themselves agree (README, "Sensitivity studies"); float64
#: costs about 2× on the CPU. Note that jax.random draws a different sensor-noise sequence in
#: float64, so a float64 study sees other noise than a float32 ``simulate``.
PRECISIONS = ("float64", "float32")

#: Default horizon of the command-line study [s] (a 4 s run covers approach, impact,
#: transient and most of the slide).
DEFAULT_HORIZON = 4.0


def aggregate_by_condition(values, groupings: dict, metric_names, gain_names) -> dict:
    """Mean and std of (N, K, G) ``values`` per bin of each grouping (NaNs, e.g. undefined
    elasticities, are left out of a bin's statistics; :func:`jaxslide.grouping.group_stats`).

    Returns {grouping: {"labels", "count", "mean": {metric: {gain: (B,)}}, "std": ...}}.
    """
    out = {}
    for name, by in groupings.items():
        counts, means, stds = grouping.group_stats(values, by)  # (B,), (B, K, G)
        out[name] = {
            "labels": list(by.labels), "count": counts.tolist(),
            "mean": {m: {g: means[:, k, j].tolist() for j, g in enumerate(gain_names)}
                     for k, m in enumerate(metric_names)},
            "std": {m: {g: stds[:, k, j].tolist() for j, g in enumerate(gain_names)}
                    for k, m in enumerate(metric_names)},
        }
    return out


def speed_angle_grid(values, groupings: dict):
    """(S, A) scenario counts and (S, A, K, G) mean of (N, K, G) ``values`` per
    speed × impact-angle cell (NaN for an empty cell)."""
    speed, angle = groupings["speed"], groupings["impact_angle"]
    counts, means, _ = grouping.group_stats(values, grouping.cross(speed, angle))
    shape = (speed.size, angle.size)
    return counts.reshape(shape), means.reshape(shape + means.shape[1:])


def summary(values, metric_names, gain_names) -> dict:
    """Batch mean, std, median and count of the finite (N, K, G) values per metric and gain."""
    values = np.asarray(values, float)
    mean, std = grouping.nan_stats(values, np.ones(values.shape[0], bool))
    with warnings.catch_warnings():  # all-NaN columns (undefined elasticities) give NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(np.where(np.isfinite(values), values, np.nan), 0)
    count = np.isfinite(values).sum(0)
    return {m: {g: {"mean": float(mean[k, j]), "std": float(std[k, j]),
                    "median": float(median[k, j]), "count": int(count[k, j])}
                for j, g in enumerate(gain_names)}
            for k, m in enumerate(metric_names)}


def versions() -> dict:
    import jaxlib

    return {"python": platform.python_version(), "jax": jax.__version__,
            "jaxlib": getattr(jaxlib, "__version__", "unknown"), "numpy": np.__version__,
            "backend": jax.default_backend()}


def jsonable(x):
    """NaN/inf → None (strict JSON), NumPy → Python."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def run_study(params: SimParams, scenarios: Scenarios, config: SimConfig, gains=DEFAULT_GAINS,
              *, fd_samples: int = DEFAULT_FD_SAMPLES, secant_fraction: float = SECANT_FRACTION,
              secant_scale: str = SECANT_SCALES[0], angle_range=None,
              per_scenario: bool = False, fd_seed: int = 0,
              precision: str = "float64") -> dict:
    """The whole study as a JSON-ready dict (see :func:`write_study`): the forward-mode
    sensitivities of the batch in ``params``' mode, the secant sensitivities over
    ± ``secant_fraction`` of each gain's range or value (``secant_scale``, SECANT_SCALES;
    fraction 0: skipped), aggregates by condition, and the finite-difference check of
    ``fd_samples`` scenarios in both modes (0: skipped).

    precision: "float64" (default; see PRECISIONS for why) runs everything under
    ``jax.enable_x64``; "float32" runs the batch in float32 and adds ``float32_vs_float64``
    to the finite-difference report.
    """
    gain_names = check_gains(gains, config.planner)
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if secant_fraction:  # before any work: a zero gain has no relative step
        secant_units(gain_vector(params, gain_names), gain_names, config.planner, secant_scale)
    kwargs = dict(fd_samples=fd_samples, secant_fraction=secant_fraction,
                  secant_scale=secant_scale, angle_range=angle_range,
                  per_scenario=per_scenario, fd_seed=fd_seed)
    if precision == "float32":
        report = _study(params, scenarios, config, gain_names, reference=True, **kwargs)
    else:
        with jax.enable_x64(True):
            report = _study(as_float64(params), as_float64(jax.device_get(scenarios)),
                            config, gain_names, reference=False, **kwargs)
    report["config"]["precision"] = precision
    return report


def _study(params, scenarios, config, gain_names, *, fd_samples, secant_fraction,
           secant_scale, angle_range, per_scenario, fd_seed, reference) -> dict:
    timing = {}
    t0 = time.perf_counter()
    sens = jax.device_get(sensitivities(params, scenarios, config, gain_names))
    timing["jacobian_first_call_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(sensitivities(params, scenarios, config, gain_names).jacobian)
    timing["jacobian_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(metric_values(params, scenarios, gain_vector(params, gain_names),
                                         config, gain_names))
    timing["forward_first_call_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(metric_values(params, scenarios, gain_vector(params, gain_names),
                                         config, gain_names))
    timing["forward_s"] = time.perf_counter() - t0

    names = sens.metric_names
    jac, ela = np.asarray(sens.jacobian, float), np.asarray(sens.elasticity, float)
    values = {"derivative": jac, "elasticity": ela}
    secant_check = None
    if secant_fraction:
        t0 = time.perf_counter()
        steps, ladder = secant_ladder(params, scenarios, config, gain_names, secant_fraction,
                                      LADDER_STEPS,
                                      LADDER_SMALLEST["float32" if reference else "float64"],
                                      secant_scale)
        timing["secant_s"] = time.perf_counter() - t0
        secant = ladder[-1]
        values["secant"] = secant
        values["secant_elasticity"] = np.asarray(
            elasticities(sens.metrics, secant, sens.gain_values), float)
        secant_check = step_agreement(
            jac, ladder, steps, sens.metrics, names, gain_names,
            range_widths(gain_names, config.planner),
            units=secant_units(sens.gain_values, gain_names, config.planner, secant_scale))
    bins = grouping.condition_groupings(scenarios, angle_range)
    counts, _ = speed_angle_grid(jac, bins)
    grid = {"speed_labels": list(bins["speed"].labels),
            "angle_labels": list(bins["impact_angle"].labels), "count": counts.tolist()}
    for kind, v in values.items():
        mean = speed_angle_grid(v, bins)[1]
        grid[kind] = {m: {g: mean[:, :, k, j].tolist() for j, g in enumerate(gain_names)}
                      for k, m in enumerate(names) if m in KEY_METRICS}

    report: dict[str, Any] = {
        "config": {"count": scenarios.size, "horizon": config.horizon,
                   "substeps": config.substeps, "latency_steps": config.latency_steps,
                   "estimator": config.estimator, "controller": params.controller.kind,
                   "planner": config.planner,
                   "mode": params.controller.mode,
                   "temperature": float(params.controller.temperature),
                   "gains": dict(zip(gain_names, np.asarray(sens.gain_values, float).tolist())),
                   "all_gains": {f.name: float(getattr(params.controller.sliding, f.name))
                                 for f in dataclasses.fields(SlidingDSGains)},
                   "fd_samples": fd_samples, "fd_step": FD_RELATIVE_STEP,
                   "fd_tolerance": FD_TOLERANCE, "secant_fraction": secant_fraction,
                   "secant_scale": secant_scale,
                   "ladder_steps": LADDER_STEPS, "secant_tolerance": SECANT_TOLERANCE,
                   "secant_scale_floor": SECANT_SCALE_FLOOR,
                   "elasticity_floor": ELASTICITY_FLOOR},
        "versions": versions(),
        "method": "forward mode (jax.jvp vmapped over the gain basis); elasticity = "
                  "J * gain / metric",
        "metrics": list(names), "gains": list(gain_names),
        "units": {"metrics": {m: METRIC_UNITS.get(m, "") for m in names},
                  "gains": {g: unit_of(g, config.planner) for g in gain_names}},
        "piecewise_constant_metrics": [m for m in names if m in PIECEWISE_CONSTANT_METRICS],
        "smooth_counterparts": {m: c for m, c in SMOOTH_COUNTERPARTS.items() if m in names},
        "metric_mean": dict(zip(names, np.nanmean(np.asarray(sens.metrics, float), 0).tolist())),
        "summary": {kind: summary(v, names, gain_names) for kind, v in values.items()},
        # Where the local derivative predicts the finite-step change (correlation over the
        # batch); a low one means jumps or strong curvature within the secant step.
        "secant_vs_derivative": (agreement(jac, values["secant"], names, gain_names)
                                 if "secant" in values else None),
        # The batch-mean derivative against secants from the FD scale to the study's step:
        # the largest step at which they agree, and the pairs rough at a gain change's scale.
        "secant_check": secant_check,
        "aggregates": {kind: aggregate_by_condition(v, bins, names, gain_names)
                       for kind, v in values.items()},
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
