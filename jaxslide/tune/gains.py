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


def check_tuned(names) -> tuple[str, ...]:
    """``names`` as a tuple: at least one, each in :data:`TUNABLE`, none twice. Messages
    start with ``gains`` (the [tune] field)."""
    names = tuple(names)
    if not names:
        raise ValueError(f"gains: give at least one of {list(TUNABLE)}")
    bad = [n for n in names if n not in TUNABLE]
    if bad:
        raise ValueError(f"gains = {list(names)}: {bad} cannot be tuned; tunable gains: "
                         f"{list(TUNABLE)}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"gains = {list(names)} lists {twice} more than once; give each "
                         f"gain once")
    return names


def bounds(name: str, activation_force=None):
    """(lo, hi) of a tuned gain; F_n's lower bound follows F_a (see the module docstring)."""
    lo, hi = GAIN_RANGES[name]
    if name == "force_limit" and activation_force is not None:
        lo = jnp.maximum(lo, activation_force + FORCE_MARGIN)
    return lo, hi


def _activation(gains: SlidingDSGains, names, values):
    if "activation_force" in names:
        return values[names.index("activation_force")]
    return gains.activation_force


def to_unconstrained(gains: SlidingDSGains, names, margin: float = BOUND_MARGIN) -> np.ndarray:
    """(len(names),) z with from_unconstrained(z) = gains (clipped ``margin`` inside)."""
    names = tuple(names)
    value = np.array([float(getattr(gains, n)) for n in names])
    fa = float(_activation(gains, names, value))
    z = []
    for n, v in zip(names, value):
        lo, hi = (float(b) for b in bounds(n, fa))
        if n in LOG_SCALED:
            u = np.log(max(v, lo) / lo) / np.log(hi / lo)
        else:
            u = (v - lo) / (hi - lo)
        z.append(from_unit(u, margin))
    return np.array(z)


def _gain(name, u, lo, hi):
    """The gain at u ∈ [0, 1] of its range (traceable)."""
    if name in LOG_SCALED:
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
    """Gains with ``names`` set from z (traceable; z: (len(names),))."""
    names = tuple(names)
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


def gains_dict(gains: SlidingDSGains) -> dict[str, float]:
    """Every SPEC §4 gain by name (the ``gains.json`` layout)."""
    return {n: float(getattr(gains, n)) for n in GAIN_RANGES}
