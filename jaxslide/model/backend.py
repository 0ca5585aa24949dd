"""The physics-backend stage of the rollout: what a backend provides, and what it reports.

A backend simulates the robot, its bumper and sensor, and the pedestrians. In the spirit of
Brax's ``pipeline.init / step``, it is a :class:`Backend` of three pure functions of one
scenario (no batch axis; the rollout ``vmap``s them), with the backend's own parameter and
state pytrees:

- ``init(plant, scenario) -> state``: the state at t = 0 (robot at ``scenario.robot_pose``,
  pedestrians at ``scenario.ped_position``).
- ``observe(plant, scenario, state, noise) -> Observation``: what the rest of the loop may
  use at the start of a control period: the robot's pose and velocity, the F/T reading, the
  contact wrench a rigid bumper would transmit, and each pedestrian's contact force.
- ``step(plant, scenario, state, command, dt) -> state``: one physics step of ``dt`` [s]
  under the wheel command (v, ω) (2,). The rollout calls it ``SimConfig.substeps`` times per
  control period (the rollout owns time).

``plant`` is ``SimParams.plant``, whose type the backend names (``params_type``) so that a
mismatch is reported before tracing. Where that type has a ``pedestrian`` field (a
:class:`~jaxslide.model.params.PedestrianModel`, as PlantParams does), the rollout applies it
to the scenario before ``init`` (:func:`jaxslide.model.scenarios.with_pedestrian_model`); a
backend's own type need not have one. A new backend is one new file that defines its
``Backend`` and one line in :data:`jaxslide.stages.BACKENDS`.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from jaxslide.pytree import pytree_dataclass


@pytree_dataclass
class Observation:
    """What a backend reports of one scenario at one instant (P pedestrians).

    time: () [s];  pose: (3,) robot (x, y, θ) in W [m, m, rad];  velocity: (2,) body (v, ω)
    [m/s, rad/s]
    wrench: (6,) F/T reading (F_x, F_y, F_z, M_x, M_y, M_z) in S, offset and noise included
        [N, N·m]
    offset: (6,) the sensor's offset in that reading: what the runtime's start-up calibration
        removes (averaging while out of contact) [N, N·m]
    true_wrench: (3,) (F_xS, F_yS, M_zS) of the contacts on the sensed arc as a rigid bumper
        would transmit them (SPEC §2) [N, N, N·m]
    wrench_noise: (3,) the sensor's white noise on (F_x, F_y, M_z) in this sample [N, N, N·m]
    ped_force: (P,) normal contact force on each pedestrian, bumper and hull [N]
    on_arc: (P,) weight in [0, 1] of the sensed bumper arc for each contact (1: on the bumper,
        0: on the rigid hull)
    contact_angle: (P,) contact angle γ in R [rad]
    ped_position, ped_velocity: (P, 2) pedestrian centres in W [m], [m/s]
    """

    time: jnp.ndarray
    pose: jnp.ndarray
    velocity: jnp.ndarray
    wrench: jnp.ndarray
    offset: jnp.ndarray
    true_wrench: jnp.ndarray
    wrench_noise: jnp.ndarray
    ped_force: jnp.ndarray
    on_arc: jnp.ndarray
    contact_angle: jnp.ndarray
    ped_position: jnp.ndarray
    ped_velocity: jnp.ndarray


class Backend(NamedTuple):
    """A physics backend: see the module docstring for each function's contract."""

    init: Callable
    observe: Callable
    step: Callable
    #: The type ``SimParams.plant`` must have.
    params_type: type
    #: ``check(plant)`` raises ValueError, before tracing, when the plant does not suit the
    #: backend's model (a robot MJCF whose bumper is not where the plant's geometry puts it).
    check: Callable | None = None
