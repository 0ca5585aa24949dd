"""High-level planners (SPEC §5): the nominal command (v_u, ω_u) the sliding DS modulates."""

from __future__ import annotations

import jax.numpy as jnp

from jaxslide.control import smooth
from jaxslide.pytree import pytree_dataclass

#: Point ahead of the axle whose velocity the unicycle conversion tracks [m].
LOOKAHEAD = 0.3


@pytree_dataclass
class LinearDS:
    """Linear DS towards an attractor: ẋ_u = -K (x - x*), magnitude-limited.

    gain: () K [1/s];  lookahead: () distance of the tracked point ahead of the axle [m]
    """

    gain: float = 1.0
    lookahead: float = LOOKAHEAD


def linear_ds_velocity(planner: LinearDS, position, attractor, max_speed):
    """World-frame desired velocity (2,) [m/s] of the tracked point, |ẋ| ≤ max_speed."""
    velocity = -planner.gain * (position - attractor)
    norm = smooth.safe_norm(velocity)
    scale = max_speed / jnp.maximum(norm, max_speed)
    return velocity * scale


def unicycle_command(pose, velocity_world, lookahead):
    """(v, ω) whose look-ahead point at `lookahead` ahead of the axle moves with `velocity_world`.

    pose: (3,) (x, y, θ) [m, m, rad]; velocity_world: (2,) [m/s] → (2,) (v, ω).
    Inverts ṗ = [[cos θ, -d sin θ], [sin θ, d cos θ]] [v, ω]ᵀ for the point p ahead of the axle.
    """
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    v = c * velocity_world[0] + s * velocity_world[1]
    w = (-s * velocity_world[0] + c * velocity_world[1]) / lookahead
    return jnp.stack([v, w])


def nominal_command(planner: LinearDS, pose, attractor, max_speed):
    """Nominal (v_u, ω_u) (2,) from the linear DS towards `attractor` (2,) at ≤ max_speed."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    point = pose[:2] + planner.lookahead * jnp.stack([c, s])
    velocity = linear_ds_velocity(planner, point, attractor, max_speed)
    return unicycle_command(pose, velocity, planner.lookahead)
