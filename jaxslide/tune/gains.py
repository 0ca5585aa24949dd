"""Tuned gains kept inside their SPEC §4 ranges by a smooth reparametrisation.

Each tuned gain g ∈ [lo, hi] is written g = lo + (hi − lo) u(z), u(z) = (1 + sin z) / 2, with
z ∈ ℝ unconstrained: the optimiser (optax or CMA-ES) moves z, every z gives a valid gain, and
dg/dz = (hi − lo) cos(z) / 2 is smooth. Unlike the logistic u = σ(z), the bounds are reached
at finite z (±π/2) and are stationary points there, so a gain whose optimum sits on its bound
(on ``configs/tune.toml``, M and F_n at their lower bounds; README) gets there in a few steps
of Adam, which moves z by about its learning rate per step, instead of the tens of steps
σ(z) needs near saturation. u folds back inside the range past ±π/2, so the tuner keeps Adam's z
within [from_unit(0), from_unit(1)] (BOUND_MARGIN inside the bounds, where cos z ≠ 0 and a
gain can leave its bound again). Gains not tuned keep their base values. If F_a is tuned,
F_r is kept at min(F_r, F_a) so the hysteresis stays well-formed.

The virtual mass (:data:`LOG_SCALED`) is scaled logarithmically instead, g = lo (hi / lo)^u(z):
its range spans two decades, it acts through 1/M (the law's step is T_s / M times the force
error), and the objective's slope is about uniform in log M (the scan in the README's tuning
section). On a linear scale the light end of the range, where the optimum lies, is less than
one Adam step in z wide. The paper's M = 2 kg sits at u = 1/2 of the log scale.

The planner's own parameters may be tuned beside the gains, named ``planner.<field>``
(``planner.safety_margin``): those its stage declares tunable (``Planner.tunable``, with
their tuning ranges, scales and units; :mod:`jaxslide.control.planner`), through the same
map. Functions taking a :class:`~jaxslide.simulate.SimParams` handle both kinds of name
(:func:`to_unconstrained`, :func:`apply_unconstrained`, :func:`tuned_values`); those taking
only the gains (:func:`from_unconstrained`) refuse planner names.

One coupling on top of SPEC §4's ranges: the force limit stays :data:`FORCE_MARGIN` above
the activation force, F_n ∈ [max(10, F_a + 5 N), 65]. Below F_a the law would switch itself
off at the force it regulates to and chatter at its activation threshold (where an
unconstrained tuning run goes); the paper's F_n = 45 N sits well above F_a = 15 N.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxslide_runtime import qolo

from jaxslide.control.sliding_ds import GAIN_RANGES, SlidingDSGains

#: The gains the paper tuned by hand (SPEC §4): M, λ_n, F_n, ξ_max.
DEFAULT_TUNED = ("virtual_mass", "normal_damping", "force_limit", "max_contact_speed")
#: Optionally tuned as well: λ_t, F_a.
OPTIONAL_TUNED = ("tangential_damping", "activation_force")
TUNABLE = DEFAULT_TUNED + OPTIONAL_TUNED
#: A gain at a range bound starts this fraction of the range inside it (u ≠ 0, 1: cos z ≠ 0).
BOUND_MARGIN = 1e-3
#: F_n is kept at least this far above F_a [N].
FORCE_MARGIN = 5.0
#: Gains on a logarithmic scale between their bounds (both > 0).
LOG_SCALED = ("virtual_mass",)
#: Units of the sliding-DS gains (SPEC §4), for tables and plots.
GAIN_UNITS = qolo.GAIN_UNITS


#: Prefix of a planner parameter's name among the tuned ones.
PLANNER_PREFIX = "planner."


def is_planner_name(name: str) -> bool:
    """Whether ``name`` names a planner parameter (``planner.<field>``)."""
    return name.startswith(PLANNER_PREFIX)


def planner_field(name: str) -> str:
    """The planner parameter's field of ``planner.<field>``."""
    return name[len(PLANNER_PREFIX):]


def planner_tunable(planner: str) -> dict:
    """``planner.<field>`` → :class:`~jaxslide.control.planner.TunableParam` of the planner
    stage named ``planner``."""
    from jaxslide.stages import get_planner

    return {PLANNER_PREFIX + k: v for k, v in get_planner(planner).tunable.items()}


def planner_name_of(params) -> str:
    """The planner stage whose parameter type ``params.planner`` (a SimParams) has."""
    from jaxslide.stages import PLANNERS

    for name, stage in PLANNERS.items():
        if isinstance(params.planner, stage.params_type):
            return name
    raise TypeError(f"SimParams.planner of type {type(params.planner).__name__} belongs to "
                    f"no registered planner stage")


def tunable_names(planner: str = "linear_ds") -> tuple[str, ...]:
    """Every name :func:`check_tuned` accepts with the planner stage ``planner``."""
    return TUNABLE + tuple(planner_tunable(planner))


def check_tuned(names, planner: str = "linear_ds") -> tuple[str, ...]:
    """``names`` as a tuple: at least one, each a gain of :data:`TUNABLE` or a tunable
    parameter ``planner.<field>`` of the planner stage ``planner``, none twice. Messages
    start with ``gains`` (the [tune] field)."""
    names = tuple(names)
    allowed = tunable_names(planner)
    if not names:
        raise ValueError(f"gains: give at least one of {list(allowed)}")
    bad = [n for n in names if n not in allowed]
    if bad:
        raise ValueError(f"gains = {list(names)}: {bad} cannot be tuned with planner "
                         f"{planner!r}; tunable: {list(allowed)}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"gains = {list(names)} lists {twice} more than once; give each "
                         f"gain once")
    return names


def param_range(name: str, planner: str = "linear_ds") -> tuple[float, float]:
    """(lo, hi) of a tuned name: a gain's SPEC §4 range, or a planner parameter's tuning
    range (without F_n's coupling to F_a: :func:`bounds`)."""
    if is_planner_name(name):
        p = planner_tunable(planner)[name]
        return p.lo, p.hi
    return GAIN_RANGES[name]


def is_log_scaled(name: str, planner: str = "linear_ds") -> bool:
    """Whether ``name`` is tuned on a logarithmic scale."""
    if is_planner_name(name):
        return planner_tunable(planner)[name].log
    return name in LOG_SCALED


def unit_of(name: str, planner: str = "linear_ds") -> str:
    """The unit of a tuned name, for tables and plots."""
    if is_planner_name(name):
        return planner_tunable(planner)[name].unit
    return GAIN_UNITS.get(name, "-")


def bounds(name: str, activation_force=None, planner: str = "linear_ds"):
    """(lo, hi) of a tuned name; F_n's lower bound follows F_a (see the module docstring)."""
    if is_planner_name(name):
        return param_range(name, planner)
    lo, hi = GAIN_RANGES[name]
    if name == "force_limit" and activation_force is not None:
        lo = jnp.maximum(lo, activation_force + FORCE_MARGIN)
    return lo, hi


def _activation(gains: SlidingDSGains, names, values):
    if "activation_force" in names:
        return values[names.index("activation_force")]
    return gains.activation_force


def _value(source, name):
    """The current value of a tuned name in a SimParams or (gains only) SlidingDSGains."""
    if is_planner_name(name):
        if isinstance(source, SlidingDSGains):
            raise ValueError(f"{name} is a planner parameter: pass the SimParams, not the "
                             f"gains alone")
        return getattr(source.planner, planner_field(name))
    gains = source if isinstance(source, SlidingDSGains) else source.controller.sliding
    return getattr(gains, name)


def to_unconstrained(source, names, margin: float = BOUND_MARGIN) -> np.ndarray:
    """(len(names),) z with :func:`apply_unconstrained` (z) = ``source``'s values (clipped
    ``margin`` inside). source: a SimParams, or the SlidingDSGains where only gains are
    named."""
    names = tuple(names)
    planner = "linear_ds" if isinstance(source, SlidingDSGains) else planner_name_of(source)
    gains = source if isinstance(source, SlidingDSGains) else source.controller.sliding
    value = np.array([float(_value(source, n)) for n in names])
    fa = float(_activation(gains, names, value))
    z = []
    for n, v in zip(names, value):
        lo, hi = (float(b) for b in bounds(n, fa, planner))
        if is_log_scaled(n, planner):
            u = np.log(max(v, lo) / lo) / np.log(hi / lo)
        else:
            u = (v - lo) / (hi - lo)
        z.append(from_unit(u, margin))
    return np.array(z)


def _gain(name, u, lo, hi, planner: str = "linear_ds"):
    """The value at u ∈ [0, 1] of its range (traceable)."""
    if is_log_scaled(name, planner):
        return lo * (hi / lo) ** u
    return lo + (hi - lo) * u


def from_unit(u, margin: float = BOUND_MARGIN) -> np.ndarray:
    """z with u(z) = u, for u in [0, 1] (clipped ``margin`` inside): z = arcsin(2u − 1)."""
    u = np.clip(np.asarray(u, float), margin, 1.0 - margin)
    return np.arcsin(2.0 * u - 1.0)


def unit(z):
    """u(z) = (1 + sin z) / 2 ∈ [0, 1] (traceable)."""
    return 0.5 * (1.0 + jnp.sin(jnp.asarray(z)))


def from_unconstrained(z, base: SlidingDSGains, names) -> SlidingDSGains:
    """Gains with ``names`` (gains only) set from z (traceable; z: (len(names),))."""
    names = tuple(names)
    planner_names = [n for n in names if is_planner_name(n)]
    if planner_names:
        raise ValueError(f"{planner_names}: planner parameters; use apply_unconstrained with "
                         f"the SimParams")
    u = unit(z)
    values = {}
    if "activation_force" in names:  # first: F_n's bound depends on it
        lo, hi = bounds("activation_force")
        values["activation_force"] = _gain("activation_force",
                                           u[names.index("activation_force")], lo, hi)
    fa = values.get("activation_force", base.activation_force)
    for i, n in enumerate(names):
        if n not in values:
            lo, hi = bounds(n, fa)
            values[n] = _gain(n, u[i], lo, hi)
    gains = base.replace(**values)
    if "activation_force" in names:
        gains = gains.replace(release_force=jnp.minimum(gains.release_force,
                                                        gains.activation_force))
    return gains


def apply_unconstrained(z, params, names):
    """``params`` (a SimParams) with every tuned name set from z (traceable; z:
    (len(names),)): the gains through :func:`from_unconstrained`, the planner's
    ``planner.<field>`` on its own scale."""
    names = tuple(names)
    z = jnp.asarray(z)
    gain_index = [i for i, n in enumerate(names) if not is_planner_name(n)]
    sliding = params.controller.sliding
    if gain_index:
        sliding = from_unconstrained(z[jnp.asarray(gain_index)], sliding,
                                     [names[i] for i in gain_index])
    params = params.replace(controller=params.controller.replace(sliding=sliding))
    planner_index = [i for i, n in enumerate(names) if is_planner_name(n)]
    if planner_index:
        planner = planner_name_of(params)
        u = unit(z)
        values = {planner_field(names[i]): _gain(names[i], u[i], *param_range(names[i], planner),
                                                 planner) for i in planner_index}
        params = params.replace(planner=params.planner.replace(**values))
    return params


def gains_dict(gains: SlidingDSGains) -> dict[str, float]:
    """Every SPEC §4 gain by name (the ``gains.json`` layout)."""
    return {n: float(getattr(gains, n)) for n in GAIN_RANGES}


def planner_dict(params) -> dict[str, float]:
    """Every numeric field of ``params.planner`` (a SimParams) by ``planner.<field>`` name."""
    import dataclasses

    return {PLANNER_PREFIX + f.name: float(getattr(params.planner, f.name))
            for f in dataclasses.fields(params.planner) if not f.metadata.get("static")}


def tuned_values(z, params, names) -> dict[str, float]:
    """Every gain (:func:`gains_dict`) and, where planner parameters are tuned, every planner
    parameter (:func:`planner_dict`) at z: the record of a tuning step."""
    tuned = apply_unconstrained(z, params, names)
    out = gains_dict(tuned.controller.sliding)
    if any(is_planner_name(n) for n in names):
        out.update(planner_dict(tuned))
    return out
