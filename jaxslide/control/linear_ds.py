"""Linear DS towards an attractor (SPEC §5): ẋ_u = -K (x - x*), magnitude-limited, tracked
by a point ahead of the axle and converted to a unicycle command. The planner of the
paper's Experiment A (it sees no pedestrian)."""

from __future__ import annotations

import jax.numpy as jnp

from jaxslide.control import smooth
from jaxslide.control.planner import (Planner, PlannerView, TunableParam, look_ahead_point,
                                     unicycle_command)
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


def tracked_point(planner: LinearDS, pose):
    """The look-ahead point (2,) [m] of robot pose (3,)."""
    return look_ahead_point(pose, planner.lookahead)


def nominal_command(planner: LinearDS, pose, time, view: PlannerView):
    """Nominal (v_u, ω_u) (2,) from the linear DS towards ``view.attractor`` at ≤
    ``view.max_speed`` (time-invariant; the pedestrians are ignored)."""
    velocity = linear_ds_velocity(planner, tracked_point(planner, pose), view.attractor,
                                  view.max_speed)
    return unicycle_command(pose, velocity, planner.lookahead)


#: K from a slow approach (0.2/s: 5 s to close the last metre's error) to 5/s (the speed limit
#: binds up to 0.13 m from the goal at Qolo's 0.65 m/s).
TUNABLE = {"gain": TunableParam(0.2, 5.0, log=True, unit="1/s")}

PLANNER = Planner(tracked_point=tracked_point, command=nominal_command, params_type=LinearDS,
                  tunable=TUNABLE)
