"""The planner stage of the rollout (SPEC §5): the nominal command (v_u, ω_u) that the sliding
DS modulates.

A planner is a :class:`Planner` of two pure functions of one scenario (no batch axis), with
its own parameter pytree (``SimParams.planner``, of the type ``params_type``):

- ``tracked_point(params, pose) -> (2,)``: the point whose motion the planner commands [m],
  in W; the metrics measure progress and lateral deviation on it (SPEC §7).
- ``command(params, pose, time, view) -> (2,)``: the nominal (v, ω) [m/s, rad/s] at robot
  pose (3,) and time () [s], from what the planner may see (:class:`PlannerView`).
- ``tunable``: the parameters the tuner and the sensitivity study may vary (named
  ``planner.<field>`` there), each a :class:`TunableParam`: its tuning range (physically
  sensible, inside the field's allowed range), scale and unit.

A new planner is one new file that defines its ``Planner`` and one line in
:data:`jaxslide.stages.PLANNERS`.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from jaxslide.pytree import pytree_dataclass


@pytree_dataclass
class PlannerView:
    """What a planner may see of one scenario (P pedestrians).

    attractor: (2,) goal in W [m];  max_speed: () nominal speed |ẋ_u| [m/s]
    ped_position, ped_velocity: (P, 2) pedestrian centres in W [m], [m/s];
    ped_radius: (P,) [m];  ped_visible: (P,) 1 for a pedestrian the planner may see, 0 for
    one it may not (its entries are still there: a planner weighs them out)
    """

    attractor: jnp.ndarray
    max_speed: jnp.ndarray
    ped_position: jnp.ndarray
    ped_velocity: jnp.ndarray
    ped_radius: jnp.ndarray
    ped_visible: jnp.ndarray


class TunableParam(NamedTuple):
    """The tuning range of one planner parameter: [lo, hi] in ``unit``; ``log``: tuned on a
    logarithmic scale between the bounds (both > 0), for ranges spanning a decade or more."""

    lo: float
    hi: float
    log: bool = False
    unit: str = "-"


class Planner(NamedTuple):
    """A high-level planner: see the module docstring for each function's contract."""

    tracked_point: Callable
    command: Callable
    #: The type ``SimParams.planner`` must have.
    params_type: type
    #: Field name → :class:`TunableParam` (empty: nothing to tune).
    tunable: dict = {}


def unicycle_command(pose, velocity_world, lookahead):
    """(v, ω) whose look-ahead point at `lookahead` ahead of the axle moves with `velocity_world`.

    pose: (3,) (x, y, θ) [m, m, rad]; velocity_world: (2,) [m/s] → (2,) (v, ω).
    Inverts ṗ = [[cos θ, -d sin θ], [sin θ, d cos θ]] [v, ω]ᵀ for the point p ahead of the axle.
    """
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    v = c * velocity_world[0] + s * velocity_world[1]
    w = (-s * velocity_world[0] + c * velocity_world[1]) / lookahead
    return jnp.stack([v, w])


def look_ahead_point(pose, lookahead):
    """The point `lookahead` [m] ahead of the axle along the heading, in W. pose: (3,) → (2,)."""
    return pose[:2] + lookahead * jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])])
