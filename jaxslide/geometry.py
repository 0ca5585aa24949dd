"""Qolo's bumper geometry, the contact frame and the control-point Jacobian (SPEC §1–3).

Robot frame R: origin at the wheel-axle midpoint, x forward, y left. The bumper is a
semicircle of radius ``r_b`` centred at ``(l, 0)``; a contact sits at angle γ on its arc.
Sensor frame S: ``x_S = -y_R``, ``y_S = -x_R``, ``z_S = -z_R``; the sensor reports the wrench
that the obstacle applies to the bumper.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxslide_runtime import qolo

from jaxslide.pytree import pytree_dataclass

#: Qolo bumper radius r_b [m] and bumper-centre offset l from the axle [m] (SPEC §1; defined
#: once in :mod:`jaxslide_runtime.qolo`, which the robot's runtime reads too).
QOLO_BUMPER_RADIUS = qolo.BUMPER_RADIUS
QOLO_BUMPER_OFFSET = qolo.BUMPER_OFFSET


@pytree_dataclass
class BumperGeometry:
    """Bumper shape, in robot frame R.

    radius: () bumper arc radius r_b [m]
    offset: () x-position l of the bumper centre (and the F/T sensor) in R [m]
    """

    radius: float = QOLO_BUMPER_RADIUS
    offset: float = QOLO_BUMPER_OFFSET


def contact_normal(gamma):
    """Outward surface normal n = (cos γ, sin γ) in R. gamma: (...) [rad] → (..., 2)."""
    return jnp.stack([jnp.cos(gamma), jnp.sin(gamma)], axis=-1)


def contact_tangent(gamma):
    """Surface tangent t = (-sin γ, cos γ) in R (counter-clockwise). (...) → (..., 2)."""
    return jnp.stack([-jnp.sin(gamma), jnp.cos(gamma)], axis=-1)


def contact_point(gamma, geometry: BumperGeometry):
    """Contact point c(γ) = (l + r_b cos γ, r_b sin γ) relative to the axle [m]. → (..., 2)."""
    return jnp.stack(
        [
            geometry.offset + geometry.radius * jnp.cos(gamma),
            geometry.radius * jnp.sin(gamma),
        ],
        axis=-1,
    )


def jacobian(gamma, geometry: BumperGeometry):
    """Control-point Jacobian J(γ) = [[1, -c_y], [0, c_x]] (SPEC §3): ξ̇ = J [v, ω]ᵀ. → (..., 2, 2)."""
    c = contact_point(gamma, geometry)
    cx, cy = c[..., 0], c[..., 1]
    one, zero = jnp.ones_like(cx), jnp.zeros_like(cx)
    return jnp.stack([jnp.stack([one, -cy], -1), jnp.stack([zero, cx], -1)], -2)


def jacobian_inverse(gamma, geometry: BumperGeometry):
    """J⁻¹ = [[1, c_y / c_x], [0, 1 / c_x]]; c_x ≥ l - … > 0 on the front arc. → (..., 2, 2)."""
    c = contact_point(gamma, geometry)
    cx, cy = c[..., 0], c[..., 1]
    # c_x = l + r_b cos γ > 0 for |γ| < acos(-l / r_b) ≈ 137°, which contains the arc; the
    # floor keeps the inverse finite for a corrupted γ instead of emitting inf.
    cx = jnp.maximum(cx, qolo.CX_FLOOR_FRACTION * geometry.offset)
    one, zero = jnp.ones_like(cx), jnp.zeros_like(cx)
    return jnp.stack([jnp.stack([one, cy / cx], -1), jnp.stack([zero, 1.0 / cx], -1)], -2)


def rigid_bumper_wrench(force, point, geometry: BumperGeometry):
    """Wrench the sensor would read through a rigid bumper (SPEC §2, sensor frame S).

    force: (..., 2) force the obstacle applies to the bumper, in R [N]
    point: (..., 2) application point relative to the axle, in R [m]
    returns (..., 3) = (F_xS, F_yS, M_zS) [N, N, N·m]; the moment is about the bumper centre.
    """
    rx = point[..., 0] - geometry.offset
    ry = point[..., 1]
    moment_r = rx * force[..., 1] - ry * force[..., 0]
    return jnp.stack([-force[..., 1], -force[..., 0], -moment_r], axis=-1)


def contact_wrench(gamma, normal_force, friction_force, geometry: BumperGeometry):
    """Sensor wrench (SPEC §2) of F = -f_n n + f_t t applied at c(γ).

    F_xS = f_n sin γ - f_t cos γ,  F_yS = f_n cos γ + f_t sin γ,  M_zS = -r_b f_t.
    gamma, normal_force f_n ≥ 0 (push), friction_force f_t: (...) → (..., 3).
    """
    s, c = jnp.sin(gamma), jnp.cos(gamma)
    return jnp.stack(
        [
            normal_force * s - friction_force * c,
            normal_force * c + friction_force * s,
            -geometry.radius * friction_force,
        ],
        axis=-1,
    )
