"""Planar rigid-body backend: Qolo, its compliant bumper and the pedestrians (SPEC §6).

Everything is a pure function of one scenario (no batch axis; ``vmap`` adds it). The
physics runs ``substeps`` semi-implicit Euler steps inside each 200 Hz control period so
the stiff leg–bumper contact stays stable. :data:`BACKEND` is this module as the rollout's
physics stage (:mod:`jaxslide.model.backend`): :func:`init_plant_state`, :func:`observe`
and :func:`physics_step`.

World frame W: the floor. Robot frame R: axle midpoint, x forward (SPEC §1).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslide.geometry import BumperGeometry, contact_wrench
from jaxslide.model.backend import Backend, Observation
from jaxslide.model.params import BumperSensor, PlantParams
from jaxslide.model.scenarios import Scenarios
from jaxslide.pytree import pytree_dataclass

#: Angular margin over which the sensed arc fades into the rigid hull [rad].
ARC_EDGE_WIDTH = 0.05
#: Half-width of the sensed bumper arc: |γ| ≤ π/2 is the bumper, beyond is the hull.
ARC_HALF_WIDTH = jnp.pi / 2


@pytree_dataclass
class PlantState:
    """Physical state of one scenario.

    pose: (3,) robot (x, y, θ) in W [m, m, rad];  velocity: (2,) body (v, ω) [m/s, rad/s]
    ped_position, ped_velocity: (P, 2) pedestrian centres in W [m], [m/s]
    sensor: (3,) lagged wrench transmitted to the F/T sensor (F_xS, F_yS, M_zS) [N, N, N·m]
    servo_integral: (2,) integral of the wheel servos' (v, ω) tracking error [m, rad]
    time: () [s]
    """

    pose: jnp.ndarray
    velocity: jnp.ndarray
    ped_position: jnp.ndarray
    ped_velocity: jnp.ndarray
    sensor: jnp.ndarray
    servo_integral: jnp.ndarray
    time: jnp.ndarray


@pytree_dataclass
class ContactInfo:
    """Per-pedestrian contact quantities at one instant, all (P,) unless noted.

    normal_force: f_n ≥ 0 [N];  friction_force: f_t along t [N];  angle: γ in R [rad]
    penetration: δ [m];  on_arc: weight of the sensed bumper arc in [0, 1]
    force_world: (P, 2) force the pedestrian applies to the robot, in W [N]
    point_robot: (P, 2) contact point relative to the axle, in R [m]
    """

    normal_force: jnp.ndarray
    friction_force: jnp.ndarray
    angle: jnp.ndarray
    penetration: jnp.ndarray
    on_arc: jnp.ndarray
    force_world: jnp.ndarray
    point_robot: jnp.ndarray


def init_plant_state(scenario: Scenarios) -> PlantState:
    """Robot at its start pose, already driving at the nominal speed; pedestrians at rest
    (or walking at their walking velocity)."""
    dtype = scenario.robot_pose.dtype
    return PlantState(
        pose=scenario.robot_pose,
        velocity=jnp.stack([scenario.nominal_speed, jnp.zeros((), dtype)]),
        ped_position=scenario.ped_position,
        ped_velocity=scenario.ped_velocity,
        sensor=jnp.zeros(3, dtype),
        servo_integral=jnp.zeros(2, dtype),
        time=jnp.zeros((), dtype),
    )


def _rotate(theta, v):
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def contact_forces(plant: PlantParams, scenario: Scenarios, state: PlantState) -> ContactInfo:
    """Compliant contact between the bumper circle and every pedestrian's leg circle.

    δ = r_b + r_p - |p - b|,  f_n = k δ_s (1 + β δ̇)_+ with δ_s = w softplus(δ / w) and
    k = (k_body k_pad) / (k_body + k_pad);  f_t = -μ f_n tanh(v_t / ε).
    """
    geo, cm = plant.geometry, plant.contact
    theta = state.pose[2]
    heading = jnp.stack([jnp.cos(theta), jnp.sin(theta)])
    centre = state.pose[:2] + geo.offset * heading
    d = state.ped_position - centre  # (P, 2)
    dist = jnp.sqrt(jnp.sum(d * d, -1) + 1e-12)
    normal = d / dist[:, None]  # bumper outward normal at the contact, W
    tangent = jnp.stack([-normal[:, 1], normal[:, 0]], -1)
    penetration = geo.radius + scenario.ped_radius - dist
    point_w = centre + geo.radius * normal
    arm = point_w - state.pose[:2]
    v, w = state.velocity[0], state.velocity[1]
    point_velocity = v * heading + w * jnp.stack([-arm[:, 1], arm[:, 0]], -1)
    relative = point_velocity - state.ped_velocity
    rate = jnp.sum(relative * normal, -1)
    slip = jnp.sum(relative * tangent, -1)

    k_body = scenario.ped_body_stiffness
    stiffness = k_body * cm.padding_stiffness / (k_body + cm.padding_stiffness)
    depth = cm.onset_width * jax.nn.softplus(penetration / cm.onset_width)
    dissipation = 0.05 * jax.nn.softplus((1.0 + cm.damping_ratio * rate) / 0.05)
    normal_force = stiffness * depth * dissipation
    friction_force = -scenario.friction * normal_force * jnp.tanh(slip / cm.friction_speed)
    force_world = -normal_force[:, None] * normal + friction_force[:, None] * tangent

    normal_r = _rotate(-theta, normal)
    angle = jnp.arctan2(normal_r[:, 1], normal_r[:, 0])
    on_arc = jax.nn.sigmoid((ARC_HALF_WIDTH - jnp.abs(angle)) / ARC_EDGE_WIDTH)
    point_robot = _rotate(-theta, arm)
    return ContactInfo(normal_force, friction_force, angle, penetration, on_arc,
                       force_world, point_robot)


def rigid_wrench(plant: PlantParams, contact: ContactInfo):
    """(3,) wrench of all arc contacts as a rigid bumper would transmit it (SPEC §2, frame S)."""
    w = contact_wrench(contact.angle, contact.normal_force, contact.friction_force, plant.geometry)
    return jnp.sum(w * contact.on_arc[:, None], axis=0)


def bumper_bypass(sensor: BumperSensor, angle, normal_force):
    """Fraction of a contact force that bypasses the F/T sensor through the padding and the
    spring-loaded screws: α(γ, f) = α_0 + α_side sin²γ + α_stiff tanh(f / f_stiff).

    angle γ [rad], normal_force f_n [N]: (...) → (...) [-]. See :class:`BumperSensor`.
    """
    side = jnp.sin(angle) ** 2
    return (sensor.bypass_base + sensor.bypass_side * side
            + sensor.bypass_stiffening * jnp.tanh(normal_force / sensor.stiffening_force))


def bumper_transmission(sensor: BumperSensor, geometry: BumperGeometry, angle, normal_force,
                        friction_force):
    """Part of the contact wrench (SPEC §2) that reaches the F/T sensor, before its lag.

    A force F = -f_n n + f_t t applied at c(γ) gives the rigid wrench w = contact_wrench(γ,
    f_n, f_t); the sensor sees ((1 - α) w_x, (1 - α) w_y, (1 - α - α_moment sin²γ) w_z) with
    α = :func:`bumper_bypass` (the moment is bypassed more off-centre).

    angle γ [rad], normal_force f_n [N], friction_force f_t [N]: (...) broadcastable
    → (..., 3) transmitted (F_xS, F_yS, M_zS) in S [N, N, N·m].
    """
    bypass = bumper_bypass(sensor, angle, normal_force)
    side = jnp.sin(angle) ** 2
    w = contact_wrench(angle, normal_force, friction_force, geometry)
    through = jnp.stack([1.0 - bypass, 1.0 - bypass, 1.0 - bypass - sensor.bypass_moment * side],
                        -1)
    return w * through


def sensor_lag(sensor: BumperSensor, lagged, transmitted, dt):
    """One step of the shell-on-padding first-order lag τ ẏ = u - y (backward Euler, input
    at the end of the step): y ← y + dt / (τ + dt) (u - y).

    lagged y, transmitted u: (..., 3) (F_xS, F_yS, M_zS) [N, N, N·m];  dt: () [s] → (..., 3).
    """
    return lagged + (dt / (sensor.lag + dt)) * (transmitted - lagged)


def sensor_output(sensor: BumperSensor, geometry: BumperGeometry, lagged, normal_force, height,
                  offset, noise):
    """Raw 6-axis F/T reading (F_x, F_y, F_z, M_x, M_y, M_z) in S.

    F_x, F_y, M_z are the lagged transmitted wrench. A contact at height h above the sensor
    origin (along z_R; z_S = -z_R, so the arm is r_S = (·, ·, -h)) adds the lever-arm moments
    of the horizontal force, M = r × F: M_xS = h F_yS, M_yS = -h F_xS. Cross-talk leaks a
    fraction of the normal force into F_z, M_x / r_b and M_y / r_b; then the offset and white
    noise (std ``force_noise`` on forces, ``moment_noise`` on moments) are added.

    lagged: (..., 3) [N, N, N·m];  normal_force f_n: (...) [N];  height h: (...) [m]
    offset: (..., 6) [N, N·m];  noise: (..., 6) standard-normal draws → (..., 6).
    """
    fx, fy, mz = lagged[..., 0], lagged[..., 1], lagged[..., 2]
    leak, arm_leak = _leaks(sensor, geometry, normal_force)
    wrench = jnp.stack([fx, fy, leak, arm_leak + height * fy, arm_leak - height * fx, mz], -1)
    return wrench + offset + noise_scale(sensor) * noise


def _leaks(sensor: BumperSensor, geometry: BumperGeometry, normal_force):
    """The cross-talk of a normal force f_n [N]: c f_n on F_z [N] and c r_b f_n on M_x, M_y
    [N·m]."""
    return (sensor.crosstalk * normal_force,
            sensor.crosstalk * geometry.radius * normal_force)


def crosstalk(sensor: BumperSensor, geometry: BumperGeometry, normal_force):
    """(..., 6) the sensor's cross-talk: a fraction of the normal force f_n (...) [N] leaks
    into F_z, M_x / r_b and M_y / r_b (zero on F_x, F_y, M_z) [N, N·m]."""
    leak, arm_leak = _leaks(sensor, geometry, normal_force)
    zero = jnp.zeros_like(leak)
    return jnp.stack([zero, zero, leak, arm_leak, arm_leak, zero], -1)


def noise_scale(sensor: BumperSensor):
    """(6,) the white noise's standard deviation per channel: ``force_noise`` on the forces,
    ``moment_noise`` on the moments [N, N·m]."""
    return jnp.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]) * sensor.force_noise + jnp.array(
        [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]) * sensor.moment_noise


def transmitted_wrench(plant: PlantParams, contact: ContactInfo):
    """(3,) part of the arc contact wrench that reaches the F/T sensor (the rest bypasses it
    through the padding and spring-loaded screws; see :func:`bumper_transmission`)."""
    w = bumper_transmission(plant.sensor, plant.geometry, contact.angle, contact.normal_force,
                            contact.friction_force)
    return jnp.sum(w * contact.on_arc[:, None], axis=0)


def sensor_reading(plant: PlantParams, scenario: Scenarios, state: PlantState,
                   contact: ContactInfo, noise):
    """(6,) raw F/T reading (F_x, F_y, F_z, M_x, M_y, M_z) in S, offset and noise included
    (:func:`sensor_output` of the lagged wrench, contacts at ``sensor.contact_height``).

    noise: (6,) standard-normal draws for this sample.
    """
    s = plant.sensor
    fn = jnp.sum(contact.normal_force * contact.on_arc)
    return sensor_output(s, plant.geometry, state.sensor, fn, s.contact_height,
                         s.offset_scale * scenario.sensor_offset, noise)


def anchor(scenario: Scenarios, time):
    """Where each pedestrian's stance holds them, and its velocity: (P, 2), (P, 2).

    Walking: constant velocity. Adversarial: a smooth (cubic) step of ``ped_step`` starting
    at ``ped_step_time`` and lasting ``ped_step_duration``.
    """
    u = jnp.clip((time - scenario.ped_step_time) / scenario.ped_step_duration, 0.0, 1.0)
    shape = u * u * (3.0 - 2.0 * u)
    dshape = 6.0 * u * (1.0 - u) / scenario.ped_step_duration
    position = (scenario.ped_position + scenario.ped_velocity * time
                + shape[:, None] * scenario.ped_step)
    velocity = scenario.ped_velocity + dshape[:, None] * scenario.ped_step
    return position, velocity


def _servo(servo, mass, inertia, error, integral):
    """PI wheel servos with smooth saturation and back-calculation anti-windup.

    error, integral: (2,) (v, ω) tracking error [m/s, rad/s] and its integral [m, rad].
    Demanded acceleration u = k_p e + k_i I (per axis), applied as F = F_max tanh(m u / F_max)
    (likewise τ for yaw). Returns (drive force [N], turn torque [N·m], (2,) anti-windup
    correction of İ: c_aw (a_applied - u) / k_p, which bleeds the integral while saturated;
    with c_aw = 1 the integral term alone settles at the saturation limit, k_i I → a_max).
    """
    gain = jnp.stack([servo.speed_bandwidth, servo.turn_bandwidth])
    ki = jnp.stack([servo.speed_integral_gain, servo.turn_integral_gain])
    limit = jnp.stack([servo.max_drive_force / mass, servo.max_drive_torque / inertia])
    demand = gain * error + ki * integral
    applied = limit * jnp.tanh(demand / limit)
    windup = servo.windup_gain * (applied - demand) / gain
    return mass * applied[0], inertia * applied[1], windup


class PlantForces(NamedTuple):
    """The forces of one instant, shared by the backends that integrate them (:func:`physics_step`
    here, :mod:`jaxslide.model.mjx_backend` through MJX).

    contact: the :class:`ContactInfo`;  contact_force: (2,) their sum on the robot in W [N];
    contact_torque: () their moment about the axle [N·m];  drive: () the wheel servos' force
    along the heading [N];  turn: () their yaw torque [N·m];  servo_error: (2,) (v, ω) command
    minus velocity;  windup: (2,) the anti-windup correction of the servo integrals;
    ped_force: (P, 2) the total force on each pedestrian in W (contact and stance) [N];
    transmitted: (3,) the contact wrench reaching the F/T sensor, before its lag [N, N, N·m]
    """

    contact: ContactInfo
    contact_force: jnp.ndarray
    contact_torque: jnp.ndarray
    drive: jnp.ndarray
    turn: jnp.ndarray
    servo_error: jnp.ndarray
    windup: jnp.ndarray
    ped_force: jnp.ndarray
    transmitted: jnp.ndarray


def contact_load(contact: ContactInfo, theta):
    """The contacts' total force on the robot in W (2,) [N] and its moment about the axle ()
    [N·m], with the robot at heading ``theta``."""
    force = jnp.sum(contact.force_world, 0)
    arm_w = _rotate(theta, contact.point_robot)
    return force, jnp.sum(_cross(arm_w, contact.force_world))


def pedestrian_forces(scenario: Scenarios, state: PlantState, contact: ContactInfo):
    """(P, 2) total force on each pedestrian in W [N]: the contact's reaction and the stance,
    which holds them at their anchor and saturates (they step or give way) at ped_max_force."""
    home, home_velocity = anchor(scenario, state.time)
    stance = (scenario.ped_stance_stiffness[:, None] * (home - state.ped_position)
              + scenario.ped_stance_damping[:, None] * (home_velocity - state.ped_velocity))
    ratio = jnp.sum(stance * stance, -1) / scenario.ped_max_force**2
    return -contact.force_world + stance / jnp.sqrt(1.0 + ratio)[:, None]


def plant_forces(plant: PlantParams, scenario: Scenarios, state: PlantState, command
                 ) -> PlantForces:
    """Every force of the model at ``state`` under wheel command (v, ω) (2,) (SPEC §6): what
    a backend that integrates the bodies itself (:mod:`jaxslide.model.mjx_backend`) applies."""
    contact = contact_forces(plant, scenario, state)
    robot = plant.robot
    force, torque = contact_load(contact, state.pose[2])
    error = command - state.velocity
    drive, turn, windup = _servo(plant.servo, robot.mass + robot.rider_mass, robot.yaw_inertia,
                                 error, state.servo_integral)
    return PlantForces(contact=contact, contact_force=force, contact_torque=torque, drive=drive,
                       turn=turn, servo_error=error, windup=windup,
                       ped_force=pedestrian_forces(scenario, state, contact),
                       transmitted=transmitted_wrench(plant, contact))


def physics_step(plant: PlantParams, scenario: Scenarios, state: PlantState, command, dt):
    """Advance one physics sub-step of length dt [s] under wheel command (v, ω) (2,)."""
    contact = contact_forces(plant, scenario, state)
    robot, servo = plant.robot, plant.servo
    mass = robot.mass + robot.rider_mass
    theta = state.pose[2]
    heading = jnp.stack([jnp.cos(theta), jnp.sin(theta)])
    force, torque = contact_load(contact, theta)
    v, w = state.velocity[0], state.velocity[1]
    error = command - state.velocity
    drive, turn, windup = _servo(servo, mass, robot.yaw_inertia, error, state.servo_integral)
    # No lateral slip: the wheels absorb the lateral force; only its longitudinal part and
    # its moment about the axle accelerate the robot.
    v = v + dt * (drive + jnp.dot(heading, force)) / mass
    w = w + dt * (turn + torque) / robot.yaw_inertia
    pose = state.pose + dt * jnp.stack([v * heading[0], v * heading[1], w])

    ped_force = pedestrian_forces(scenario, state, contact)
    ped_velocity = state.ped_velocity + dt * ped_force / scenario.ped_mass[:, None]
    ped_position = state.ped_position + dt * ped_velocity

    sensor = sensor_lag(plant.sensor, state.sensor, transmitted_wrench(plant, contact), dt)
    integral = state.servo_integral + dt * (error + windup)
    return PlantState(pose=pose, velocity=jnp.stack([v, w]), ped_position=ped_position,
                      ped_velocity=ped_velocity, sensor=sensor, servo_integral=integral,
                      time=state.time + dt)


def observe(plant: PlantParams, scenario: Scenarios, state: PlantState, noise) -> Observation:
    """What the loop sees at the start of a control period (:class:`Observation`).

    noise: (6,) standard-normal draws of this sample's sensor noise (F_x, F_y, F_z, M_x, M_y,
    M_z); the reading gets them scaled by the sensor's noise levels, and the rigid-bumper
    wrench the same (F_x, F_y, M_z) noise as ``wrench_noise``.
    """
    contact = contact_forces(plant, scenario, state)
    wrench = sensor_reading(plant, scenario, state, contact, noise)
    return observation(plant, state, contact, wrench,
                       plant.sensor.offset_scale * scenario.sensor_offset, noise)


def observation(plant: PlantParams, state: PlantState, contact: ContactInfo, wrench, offset,
                noise) -> Observation:
    """The :class:`Observation` of ``state`` with its ``contact``, the F/T reading ``wrench``
    (6,) and its ``offset`` (6,), and the noise draws (6,) of the sample (the rigid-bumper
    wrench gets the reading's (F_x, F_y, M_z) noise as ``wrench_noise``): shared by the
    backends that read the sensor their own way."""
    sensor = plant.sensor
    wrench_noise = jnp.stack([noise[0], noise[1], noise[5]]) * jnp.stack(
        [sensor.force_noise, sensor.force_noise, sensor.moment_noise])
    return Observation(
        time=state.time, pose=state.pose, velocity=state.velocity,
        wrench=wrench, offset=offset,
        true_wrench=rigid_wrench(plant, contact), wrench_noise=wrench_noise,
        ped_force=contact.normal_force, on_arc=contact.on_arc, contact_angle=contact.angle,
        ped_position=state.ped_position, ped_velocity=state.ped_velocity)


BACKEND = Backend(init=lambda plant, scenario: init_plant_state(scenario), observe=observe,
                  step=physics_step, params_type=PlantParams)
