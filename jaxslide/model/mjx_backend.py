"""The MJX backend: the planar model's bodies as a MuJoCo model, integrated by MJX (SPEC §6).

``SimConfig(backend="mjx")`` runs the same scenarios, estimators, controllers, metrics and tuner
as ``planar``. The rigid bodies are an MJCF (:func:`qolo_mjcf`): Qolo's base on planar joints
(``base_x``, ``base_y`` slides, ``base_yaw`` hinge, at the axle midpoint), the bumper as its own
body ``bumper`` with the F/T site ``ft_sensor`` at the bumper centre, and each pedestrian
``pedestrian_<i>`` on two slide joints. MJX integrates them; the forces are jaxslide's, applied
as generalised forces every sub-step (``qfrc_applied``): the robot–pedestrian contact (the
planar model's smooth compliant force, design (b) of the issue: README, "Contact designs for
the MuJoCo/MJX backend"), the wheel servos, the pedestrians' stance, and the sensor's passive
bypass, lag and noise (:mod:`jaxslide.model.planar`'s functions, so both backends share one
definition of each).

What the two backends do differently: the planar model's wheels allow no lateral slip at all
(its state is (v, ω)); here the base has a lateral degree of freedom, held by a tyre's lateral
damping :data:`LATERAL_DAMPING` (the wheels' side force), so a sideways contact force moves the
robot a little sideways; and MJX integrates with its semi-implicit Euler in generalised
coordinates, where the planar backend integrates the unicycle directly.

The state is the MJX ``Data`` plus the sensor lag's and the servos' integrator states
(:class:`MjxState`); the per-scenario pedestrian masses are written into the model's
``body_mass`` at every step (they are traced: scenarios differ).
"""

from __future__ import annotations

import contextlib
import functools
import io

import jax
import jax.numpy as jnp

from jaxslide.model import planar
from jaxslide.model.backend import Backend
from jaxslide.model.params import PlantParams
from jaxslide.pytree import pytree_dataclass

with contextlib.redirect_stdout(io.StringIO()):  # mjx prints that its optional warp is absent
    import mujoco
    from mujoco import mjx

#: Lateral damping of the wheels' tyres [N·s/m]: the side force that keeps the base from
#: slipping sideways (the planar model's no-slip constraint, made finite). Its time constant
#: for 45 kg is 5 ms (four physics sub-steps); a 100 N side push drifts the base 11 mm/s.
LATERAL_DAMPING = 9000.0
#: Joint names of the MJCF contract, in the order of ``qpos``.
BASE_JOINTS = ("base_x", "base_y", "base_yaw")
BASE_BODY, BUMPER_BODY, SENSOR_SITE = "base", "bumper", "ft_sensor"


def qolo_mjcf(n_pedestrians: int, timestep: float, plant: PlantParams = PlantParams()) -> str:
    """The MJCF of Qolo and ``n_pedestrians`` pedestrians (masses are set per scenario at run
    time; the ones here are placeholders of the adult's 80 kg). Collisions are off: the
    contact force is jaxslide's."""
    geo = plant.geometry
    mass = float(plant.robot.mass + plant.robot.rider_mass)
    # Only the yaw inertia acts on the planar joints; the others equal it (MuJoCo checks the
    # triangle inequality of the principal moments).
    inertia = repr(float(plant.robot.yaw_inertia))
    peds = "\n".join(f"""
    <body name="pedestrian_{i}">
      <joint name="pedestrian_{i}_x" type="slide" axis="1 0 0"/>
      <joint name="pedestrian_{i}_y" type="slide" axis="0 1 0"/>
      <inertial pos="0 0 0" mass="80" diaginertia="1 1 1"/>
      <geom type="capsule" fromto="0 0 0.1 0 0 0.9" size="0.09" contype="0" conaffinity="0"/>
    </body>""" for i in range(n_pedestrians))
    return f"""
<mujoco model="qolo">
  <option timestep="{timestep!r}" gravity="0 0 0" integrator="Euler">
    <flag contact="disable" warmstart="disable"/>
  </option>
  <worldbody>
    <body name="{BASE_BODY}">
      <joint name="base_x" type="slide" axis="1 0 0"/>
      <joint name="base_y" type="slide" axis="0 1 0"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{mass!r}" diaginertia="{inertia} {inertia} {inertia}"/>
      <geom type="box" size="0.3 0.3 0.4" pos="-0.1 0 0.4" contype="0" conaffinity="0"/>
      <body name="{BUMPER_BODY}" pos="{float(geo.offset)!r} 0 0">
        <geom type="cylinder" size="{float(geo.radius)!r} 0.05" contype="0" conaffinity="0"
              mass="0"/>
        <site name="{SENSOR_SITE}"/>
      </body>
    </body>{peds}
  </worldbody>
</mujoco>"""


def mjx_model(n_pedestrians: int, timestep: float) -> mjx.Model:
    """The MJX model for ``n_pedestrians`` at ``timestep`` [s], built once per pair and float
    precision (called while tracing, it must hold concrete arrays, not the trace's values)."""
    return _mjx_model(n_pedestrians, float(timestep), bool(jax.config.jax_enable_x64))


@functools.lru_cache(maxsize=16)
def _mjx_model(n_pedestrians: int, timestep: float, x64: bool) -> mjx.Model:
    with jax.ensure_compile_time_eval():
        return mjx.put_model(mujoco.MjModel.from_xml_string(qolo_mjcf(n_pedestrians, timestep)))


def _with_masses(model: mjx.Model, plant: PlantParams, scenario) -> mjx.Model:
    """The model with this scenario's masses: the robot's (plant, maybe traced) and each
    pedestrian's (bodies 3… in the MJCF's order: world, base, bumper, pedestrians)."""
    mass = plant.robot.mass + plant.robot.rider_mass
    body_mass = model.body_mass.at[1].set(mass).at[3:].set(scenario.ped_mass)
    inertia = model.body_inertia.at[1, 2].set(plant.robot.yaw_inertia)
    return model.replace(body_mass=body_mass, body_inertia=inertia)


@pytree_dataclass
class MjxState:
    """data: MJX Data (qpos = base x, y, θ, then each pedestrian's x, y);  sensor: (3,) the
    bumper's lagged transmitted wrench;  servo_integral: (2,) the wheel servos' integrals."""

    data: mjx.Data
    sensor: jnp.ndarray
    servo_integral: jnp.ndarray


def planar_state(state: MjxState) -> planar.PlantState:
    """The planar model's view of an MJX state: the body velocity (v, ω) is the base velocity's
    component along the heading (the lateral component is the tyres' business)."""
    d = state.data
    theta = d.qpos[2]
    v = jnp.cos(theta) * d.qvel[0] + jnp.sin(theta) * d.qvel[1]
    return planar.PlantState(pose=d.qpos[:3], velocity=jnp.stack([v, d.qvel[2]]),
                             ped_position=d.qpos[3:].reshape(-1, 2),
                             ped_velocity=d.qvel[3:].reshape(-1, 2), sensor=state.sensor,
                             servo_integral=state.servo_integral, time=d.time)


def init(plant: PlantParams, scenario) -> MjxState:
    """The planar backend's initial state (robot already driving), as MJX data."""
    start = planar.init_plant_state(scenario)
    n = scenario.ped_position.shape[0]
    dtype = start.pose.dtype
    model = mjx_model(n, 1e-3)  # the timestep is the step's; init only needs the sizes
    data = mjx.make_data(model)
    heading = jnp.stack([jnp.cos(start.pose[2]), jnp.sin(start.pose[2])])
    qpos = jnp.concatenate([start.pose, start.ped_position.reshape(-1)]).astype(dtype)
    qvel = jnp.concatenate([start.velocity[0] * heading, start.velocity[1:],
                            start.ped_velocity.reshape(-1)]).astype(dtype)
    data = data.replace(qpos=qpos, qvel=qvel, time=jnp.zeros((), dtype))
    data = jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, data)
    return MjxState(data=data, sensor=start.sensor, servo_integral=start.servo_integral)


def observe(plant: PlantParams, scenario, state: MjxState, noise):
    """The planar model's observation of the MJX state (the same sensor model)."""
    return planar.observe(plant, scenario, planar_state(state), noise)


def step(plant: PlantParams, scenario, state: MjxState, command, dt) -> MjxState:
    """One physics sub-step of ``dt`` [s] (static) under the wheel command (v, ω) (2,)."""
    view = planar_state(state)
    forces = planar.plant_forces(plant, scenario, view, command)
    theta = view.pose[2]
    heading = jnp.stack([jnp.cos(theta), jnp.sin(theta)])
    side = jnp.stack([-heading[1], heading[0]])
    d = state.data
    lateral = -LATERAL_DAMPING * jnp.dot(side, d.qvel[:2]) * side
    robot = forces.drive * heading + forces.contact_force + lateral
    qfrc = jnp.concatenate([robot, jnp.stack([forces.turn + forces.contact_torque]),
                            forces.ped_force.reshape(-1)]).astype(d.qpos.dtype)
    model = _with_masses(mjx_model(scenario.ped_position.shape[0], dt), plant, scenario)
    data = mjx.step(model, d.replace(qfrc_applied=qfrc))
    sensor = planar.sensor_lag(plant.sensor, state.sensor, forces.transmitted, dt)
    integral = state.servo_integral + dt * (forces.servo_error + forces.windup)
    return MjxState(data=data, sensor=sensor, servo_integral=integral)


BACKEND = Backend(init=init, observe=observe, step=step, params_type=PlantParams)
