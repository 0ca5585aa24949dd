"""The forward-mode Jacobian against central finite differences, on a sample of scenarios,
in float64, in both controller modes (``smooth``, whose derivatives are continuous, and
``exact``, whose hard switches make the metrics discontinuous at isolated gain values)."""

from __future__ import annotations

import time
from typing import Any

import jax
import numpy as np

from jaxslide.control.smooth import EXACT, MODES, SMOOTH
from jaxslide.model.scenarios import Scenarios
from jaxslide.simulate import SimConfig, SimParams
from jaxslide.tune.sensitivity.jacobian import (DEFAULT_GAINS, FD_RELATIVE_STEP,
                                                SENSITIVITY_METRICS, ZERO_DERIVATIVE,
                                                Sensitivity, as_float64, check_gains,
                                                finite_differences, sensitivities)

#: A scenario's AD and FD derivatives agree when their relative difference is below this.
FD_TOLERANCE = 1e-2
#: Relative differences are taken against max(|fd|, |ad|, FD_SCALE_FLOOR × the largest
#: |derivative| of that (metric, gain) over the sample): near-zero derivatives of one
#: scenario are compared on the scale of the others.
FD_SCALE_FLOOR = 1e-2
#: Scenarios checked against finite differences by default.
DEFAULT_FD_SAMPLES = 8


def relative_differences(ad, fd, floor: float = FD_SCALE_FLOOR) -> np.ndarray:
    """(S, K, G) |ad - fd| / max(|ad|, |fd|, floor · max over S of |ad|, |fd|); 0 where a
    (metric, gain) pair is identically zero on the sample."""
    ad, fd = np.asarray(ad, float), np.asarray(fd, float)
    scale = np.maximum(np.abs(ad).max(0), np.abs(fd).max(0))
    denom = np.maximum(np.maximum(np.abs(ad), np.abs(fd)), np.maximum(floor * scale,
                                                                      ZERO_DERIVATIVE))
    return np.abs(ad - fd) / denom


def correlation(a, b):
    """Pearson correlation of two samples; None if either is constant or not finite."""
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
                "correlation": correlation(ad[:, k, g], fd[:, k, g]),
                "zero": bool(scale[k, g] <= ZERO_DERIVATIVE),
            }
    return out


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
    gain_names = check_gains(gains, config.planner)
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
        sample = as_float64(jax.device_get(scenarios.take(idx)))
        for mode in modes:
            p = as_float64(params.replace(controller=params.controller.replace(mode=mode)))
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
