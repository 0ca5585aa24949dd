"""The derivative against secants over growing steps: where the local derivative still predicts
the change that a finite change of a gain makes, and the metrics that are rough at the scale
of a gain change.

For each metric k and gain g the batch-mean derivative d = mean_i J[i, k, g] (what the study's
table prints) is compared with the batch-mean secant s_h = mean_i S_h[i, k, g] at each half-step
h of the ladder (:func:`jaxslide.tune.sensitivity.jacobian.secant_ladder`, from the
finite-difference scale up to the study's ±SECANT_FRACTION of the gain's range, or of its value
with the "gain" secant scale). They agree at h when

    |d - s_h| ≤ SECANT_TOLERANCE · max(|d|, |s_h|, SECANT_SCALE_FLOOR · scale_k / range_g),

scale_k the largest |metric| of the batch and range_g the width of the gain's range: the
floor is the slope of a change of SECANT_SCALE_FLOOR of the metric's scale over the whole
range, below which both count as zero. A tolerance below 1 makes agreement imply the same
sign. The largest step at which they still agree is the largest rung at or below which every
rung agrees; a pair is *rough* when that is below the study's secant (they disagree at some
step up to the study's gain change): its derivative describes the metric only under that
step, and the secant is the number to read for a change a user makes.
"""

from __future__ import annotations

import numpy as np

from jaxslide.tune.sensitivity.fd_check import FD_TOLERANCE, relative_differences

#: Relative difference of the batch-mean derivative and secant within which they agree: a
#: central secant of a smooth metric differs from the derivative by its curvature term
#: (h² f''' / 6), which this leaves room for at ±5 % of a gain's range.
SECANT_TOLERANCE = 0.25
#: Slopes below this fraction of the metric's batch scale per whole gain range count as 0.
SECANT_SCALE_FLOOR = 1e-3


def step_agreement(derivative, ladder, steps, metrics, metric_names, gain_names, ranges,
                   tolerance: float = SECANT_TOLERANCE,
                   floor: float = SECANT_SCALE_FLOOR, units=None) -> dict:
    """Per metric and gain: the mean derivative, and per rung of the ladder the half-step
    (gain units and fraction of the secant unit), the mean secant, whether they agree, and the
    fraction of scenarios whose own derivative and secant agree within FD_TOLERANCE on the
    sample's scale (:func:`relative_differences`); ``agrees_up_to`` (the largest such
    half-step as a fraction of the secant unit, None if they disagree at the FD scale
    already) and ``rough``.

    derivative: (N, K, G);  ladder: (L, N, K, G) secants;  steps: (L, G) half-steps [gain
    units];  metrics: (N, K) values at the gains;  ranges: (G,) widths of the gains' ranges
    (the floor's scale);  units: (G,) what the fractions are of (the study's secant units,
    :func:`jaxslide.tune.sensitivity.jacobian.secant_units`; default the ranges).
    """
    jac, ladder = np.asarray(derivative, float), np.asarray(ladder, float)
    steps, ranges = np.asarray(steps, float), np.asarray(ranges, float)
    units = ranges if units is None else np.asarray(units, float)
    d = jac.mean(0)  # (K, G)
    s = ladder.mean(1)  # (L, K, G)
    scale = np.abs(np.asarray(metrics, float)).max(0)[:, None] / ranges  # (K, G)
    denom = np.maximum(np.maximum(np.abs(d), np.abs(s)), floor * scale)
    agree = np.abs(d - s) <= tolerance * np.where(denom > 0, denom, 1.0)  # (L, K, G)
    within = np.stack([(relative_differences(jac, rung) <= FD_TOLERANCE).mean(0)
                       for rung in ladder])  # (L, K, G)
    holding = np.cumprod(agree, axis=0).astype(bool)  # every rung up to this one agrees
    out: dict = {}
    for k, metric in enumerate(metric_names):
        out[metric] = {}
        for g, gain in enumerate(gain_names):
            ok = np.nonzero(holding[:, k, g])[0]
            up_to = float(steps[ok[-1], g] / units[g]) if ok.size else None
            out[metric][gain] = {
                "derivative": float(d[k, g]),
                "steps": [float(h) for h in steps[:, g]],
                "fractions": [float(h / units[g]) for h in steps[:, g]],
                "secants": [float(v) for v in s[:, k, g]],
                "agree": [bool(a) for a in agree[:, k, g]],
                "scenarios_within_fd_tolerance": [float(w) for w in within[:, k, g]],
                "agrees_up_to": up_to,
                "rough": not bool(holding[-1, k, g]),
            }
    return out


def rough_pairs(report: dict) -> dict[str, list[str]]:
    """{metric: [gains]} of the rough pairs of a study's ``secant_check`` (empty without)."""
    check = report.get("secant_check") or {}
    return {m: [g for g, v in gains.items() if v["rough"]] for m, gains in check.items()
            if any(v["rough"] for v in gains.values())}
