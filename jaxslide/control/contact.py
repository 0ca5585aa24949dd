"""Contact location γ and force magnitude F_mag from the sensor wrench (SPEC §2).

The paper's estimate, with a = F_xS, b = F_yS, c = M_zS / r_b:

    γ = -i log((c + i √(a² + b² - c²)) / (a + i b)) = acos(c / A) - atan2(b, a),  A = √(a² + b²)
    F_mag = F_xS sin γ + F_yS cos γ

Inconsistent wrench (a² + b² < c², a moment too large for any single contact on the arc):
the reference code takes the real part of the same expression, which is exactly
``acos(clip(c / A, -1, 1)) - atan2(b, a)`` (the argument of the real number
``c - √(c² - A²)`` is 0 or π). We implement that and flag the sample ``consistent=False``.

Zero force: below ``force_threshold`` the location is undefined; the sample is flagged
``valid=False``, γ is 0 and F_mag is computed from the tiny force (≈ 0). All branches use the
double-``where`` form so values *and* gradients stay finite at the degenerate points.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import lax
from jaxslide_runtime import qolo

from jaxslide.geometry import BumperGeometry

#: Below this force magnitude A = √(F_xS² + F_yS²) [N] the contact location is undefined
#: (:mod:`jaxslide_runtime.qolo`, shared with the robot's runtime).
LOCATION_FORCE_THRESHOLD = qolo.LOCATION_FORCE_THRESHOLD

_ACOS_EDGE = 1e-6  # for |c/A| ≥ 1 - this, the gradient of acos (which diverges at ±1) is 0.


class ContactEstimate(NamedTuple):
    """Output of :func:`estimate_contact`; every field has the input's batch shape (...).

    contact_angle: γ in (-π, π] [rad] (0 where not valid)
    force_magnitude: F_mag, normal push force (positive into the bumper) [N]
    valid: A > force_threshold, a location is defined
    consistent: a² + b² ≥ c², a single point contact can produce this wrench
    """

    contact_angle: jnp.ndarray
    force_magnitude: jnp.ndarray
    valid: jnp.ndarray
    consistent: jnp.ndarray


def wrap_angle(angle):
    """Wrap to (-π, π]."""
    return jnp.pi - jnp.mod(jnp.pi - angle, 2.0 * jnp.pi)


def estimate_contact(
    wrench, geometry: BumperGeometry, force_threshold: float = LOCATION_FORCE_THRESHOLD
) -> ContactEstimate:
    """Contact angle and normal-force magnitude from a sensor wrench.

    wrench: (..., 3) (F_xS, F_yS, M_zS) in sensor frame S [N, N, N·m] — or (..., 6) raw
        (F_x, F_y, F_z, M_x, M_y, M_z), of which F_x, F_y and M_z are used.
    """
    if wrench.shape[-1] == 6:
        wrench = wrench[..., jnp.array([0, 1, 5])]
    a, b = wrench[..., 0], wrench[..., 1]
    c = wrench[..., 2] / geometry.radius
    sq = a * a + b * b
    valid = sq > force_threshold * force_threshold
    a_s = jnp.where(valid, a, 1.0)
    b_s = jnp.where(valid, b, 0.0)
    amp = jnp.sqrt(jnp.where(valid, sq, 1.0))
    ratio = jnp.where(valid, c, 0.0) / amp
    consistent = sq >= c * c
    interior = jnp.abs(ratio) < 1.0 - _ACOS_EDGE
    # Value: acos of the clipped ratio everywhere (this is the inconsistent-wrench fallback);
    # gradient: zero where acos' diverges, instead of inf · 0 = NaN.
    edge = jnp.arccos(jnp.clip(lax.stop_gradient(ratio), -1.0, 1.0))
    arc = jnp.where(interior, jnp.arccos(jnp.where(interior, ratio, 0.0)), edge)
    gamma = wrap_angle(arc - jnp.arctan2(b_s, a_s))
    gamma = jnp.where(valid, gamma, 0.0)
    magnitude = a * jnp.sin(gamma) + b * jnp.cos(gamma)
    return ContactEstimate(gamma, magnitude, valid, consistent)
