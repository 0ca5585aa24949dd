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
each ~3× a forward pass, and the whole trajectory stored (or rematerialised). The whole
forward-mode Jacobian costs a few forward passes (README, "Sensitivity studies"). The
reverse-mode cross-check lives in the tests.

What the derivatives mean: they are the derivatives of the simulated metric as computed,
thresholds included. Metrics that count control periods or pick a sample time (onset and
transient time, times above the ISO limits, sliding and frozen time, time to goal, hull
contact time, secondary collisions; :data:`jaxslide.metrics.PIECEWISE_CONSTANT_METRICS`, flagged on the Metrics fields) are piecewise
constant in the gains: their derivative is zero almost everywhere, in both modes (the smooth
mode smooths the controller's switches, not these metric definitions; the soft_* surrogates of
Metrics, where present, are smooth). For those,
:func:`secant_sensitivities` gives a central difference over a finite step
(:data:`SECANT_FRACTION` of each gain's range, or of its value: :data:`SECANT_SCALES`) on the
whole batch, and the plots use it.
The statistics of the sliding phase and of the transient (mean, std and error of the force,
sliding time, transient time) have a derivative, but one that holds the phase's start (a
discrete settle event) fixed, while a finite change of a gain moves it: their smooth
counterparts (``smooth_*``, :data:`jaxslide.metrics.SMOOTH_COUNTERPARTS`) move it smoothly,
and the key metrics of the table and the plots are those.

Whether a derivative predicts the change that a gain change makes is checked for every metric
and gain: secants at :data:`LADDER_STEPS` steps from the finite-difference scale up to the
study's secant (:func:`secant_ladder`), against the derivative
(:mod:`~jaxslide.tune.sensitivity.secant_check`): the largest step at which they agree, and
the pairs that are *rough* at the scale of a gain change (flagged in the table and the plots).

The check: central finite differences ``(m(g + h) - m(g - h)) / 2h`` with a relative step
:data:`FD_RELATIVE_STEP` on a sample of scenarios, in float64, for every gain and metric, in
both controller modes (``smooth``, whose derivatives are continuous, and ``exact``, whose
hard switches make the metrics discontinuous at isolated gain values), against the
forward-mode Jacobian of the same sample, mode and precision.

The package, one job per module: :mod:`~jaxslide.tune.sensitivity.jacobian` (the forward-mode
Jacobian, elasticities, finite differences, secants), :mod:`~jaxslide.tune.sensitivity.fd_check`
(the check against finite differences), :mod:`~jaxslide.tune.sensitivity.secant_check` (the
derivative against the secant ladder), :mod:`~jaxslide.tune.sensitivity.study` (the study of
a batch as a JSON-ready dict) and :mod:`~jaxslide.tune.sensitivity.report` (table, JSON,
plots). ``jaxslide sensitivity`` (:mod:`jaxslide.cli`) runs the study. The public names are
re-exported here.
"""

from jaxslide.tune.sensitivity.fd_check import (DEFAULT_FD_SAMPLES, FD_SCALE_FLOOR,
                                                FD_TOLERANCE, agreement,
                                                check_against_finite_differences,
                                                correlation, relative_differences,
                                                sample_indices)
from jaxslide.tune.sensitivity.jacobian import (DEFAULT_GAINS, ELASTICITY_FLOOR,
                                                FD_RELATIVE_STEP, LADDER_STEPS,
                                                SECANT_FRACTION, SECANT_SCALES,
                                                SENSITIVITY_METRICS, ZERO_DERIVATIVE,
                                                Sensitivity, as_float64, check_gains,
                                                elasticities, finite_differences,
                                                forward_jacobian, gain_vector, ladder_steps,
                                                metric_matrix, metric_values, range_widths,
                                                secant_ladder, secant_sensitivities,
                                                secant_units, sensitivities, with_gains)
from jaxslide.tune.sensitivity.secant_check import (SECANT_SCALE_FLOOR, SECANT_TOLERANCE,
                                                    rough_pairs, step_agreement)
from jaxslide.tune.sensitivity.report import (agrees_up_to, check_entry, display_kind,
                                              format_table, is_rough, plot_bars,
                                              plot_heatmaps, secant_unit, write_study)
from jaxslide.tune.sensitivity.study import (DEFAULT_HORIZON, KEY_METRICS, LADDER_SMALLEST,
                                             PRECISIONS,
                                             aggregate_by_condition, jsonable, run_study,
                                             speed_angle_grid, summary, versions)
