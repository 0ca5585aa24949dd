"""The MJX backend: Qolo, its bumper on a compliant mount and the pedestrians as a MuJoCo
model, integrated by MJX, the bumper's wrench read by MuJoCo's own F/T sensor (SPEC §6).

``SimConfig(backend="mjx")`` runs the same scenarios, estimators, controllers, metrics and tuner
as ``planar``. The rigid bodies are an MJCF (:func:`qolo_mjcf`; the names are the contract
:data:`BASE_JOINTS`, :data:`BUMPER_JOINTS`, …):

- Qolo's base on planar joints (``base_x``, ``base_y`` slides, ``base_yaw`` hinge, at the axle
  midpoint), of the robot's and rider's mass less the shell's;
- the bumper shell (``bumper``, ``BumperSensor.shell_mass``) on a compliant mount: slides
  ``bumper_x``, ``bumper_y`` and hinge ``bumper_yaw`` at the bumper centre with stiffness
  :data:`MOUNT_STIFFNESS` (and r_b² times it in yaw) and damping τ times the stiffness, τ the
  sensor's lag ``BumperSensor.lag``; the mount is rigid in z, roll and pitch;
- the F/T site ``ft_sensor`` at the bumper centre with the axes of frame S (SPEC §1), read by a
  ``force`` and a ``torque`` sensor (``ft_force``, ``ft_torque``): the wrench the mount passes
  from the base to the shell, which MuJoCo computes from the shell's motion and the forces on it
  (``mjx.sensor_acc``; with collisions off MJX skips it unless called);
- each pedestrian ``pedestrian_<i>`` on two slide joints, a capsule for the leg.

Collisions are off: the contact force is jaxslide's (the planar model's smooth compliant force,
design (b) of the issue: README, "Contact designs for the MuJoCo/MJX backend"), applied every
sub-step together with the wheel servos, the tyres' lateral damping and the pedestrians' stance
(:func:`applied_forces`, from :mod:`jaxslide.model.planar`'s functions so that both backends
share one definition of each). Of each contact on the sensed arc the part ``1 - α(γ, f)``
(:func:`jaxslide.model.planar.bumper_bypass`; the moment ``1 - α - α_moment sin²γ``) is applied
to the shell at the contact point, at the contact height above the sensor origin; the rest (the
padding and screws in parallel with the sensor) and every hull contact go to the base directly.
The sensor then reads what the planar model writes as a first-order lag, as the mount's
mass-spring-damper response instead; the lever-arm moments M_x, M_y of a contact above the
sensor origin are the mount's constraint moments (instantaneous, where the planar model lags
them with the force). Cross-talk, offset and noise are added to MuJoCo's reading as in the
planar model.

What the two backends do differently: the planar model's wheels allow no lateral slip (its
state is (v, ω)); here the base has a lateral degree of freedom held by the tyres' lateral
damping :data:`LATERAL_DAMPING`; MJX integrates with semi-implicit Euler in generalised
coordinates (the mount's damping implicitly), where the planar backend integrates the unicycle
directly; the shell's 0.9 kg moves on its mount (under a millimetre at 200 N) where the planar
model has none of its inertia; the contact geometry is the base's (the mount's deflection is
not fed back into it).

The state is the MJX ``Data`` and the servos' integrator states (:class:`MjxState`). The traced
plant parameters (the robot's, rider's and shell's masses, the yaw inertia, the lag) and each
scenario's pedestrian masses are written into the model at every step (:func:`with_plant`).
"""

from __future__ import annotations

import contextlib
import functools
import io
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.model import planar
from jaxslide.model.backend import Backend, Observation
from jaxslide.model.params import PlantParams
from jaxslide.pytree import pytree_dataclass

with contextlib.redirect_stdout(io.StringIO()):  # mjx prints that its optional warp is absent
    import mujoco
    from mujoco import mjx

#: Lateral damping of the wheels' tyres [N·s/m]: the side force that keeps the base from
#: slipping sideways (the planar model's no-slip constraint, made finite). Its time constant
#: for 45 kg is 5 ms (four physics sub-steps); a 100 N side push drifts the base 11 mm/s.
LATERAL_DAMPING = 9000.0
#: Stiffness of the bumper's mount in x and y [N/m]: the shell deflects 0.5 mm under 100 N (an
#: F/T sensor is far stiffer; the mount's compliance is the padding's and the screws'). With the
#: 0.9 kg shell its natural frequency is 75 Hz, ω dt = 0.59 at the 1.25 ms physics step (the
#: explicit stiffness needs ω dt < 2); with damping τ k the slow pole is within 6 % of 1 / τ.
MOUNT_STIFFNESS = 2.0e5
#: Joint names of the MJCF contract, in the order of ``qpos``: the base, then the mount.
BASE_JOINTS = ("base_x", "base_y", "base_yaw")
BUMPER_JOINTS = ("bumper_x", "bumper_y", "bumper_yaw")
BASE_BODY, BUMPER_BODY, SENSOR_SITE = "base", "bumper", "ft_sensor"
FORCE_SENSOR, TORQUE_SENSOR = "ft_force", "ft_torque"
#: Body indices of the generated model: world 0, base 1, bumper 2, pedestrians 3, 4, …
_BASE, _BUMPER, _FIRST_PEDESTRIAN = 1, 2, 3
#: Degrees of freedom: the base's 3, the mount's 3, then 2 per pedestrian.
_PED_DOF = 6
#: MuJoCo's force/torque sensors give the wrench the parent (the base, through the mount)
#: applies to the shell; the sensor of SPEC §1 reports the wrench the obstacle applies to it,
#: which in equilibrium is its negative.
_READING_SIGN = -1.0


def qolo_mjcf(n_pedestrians: int, timestep: float, plant: PlantParams = PlantParams()) -> str:
    """The MJCF of Qolo and ``n_pedestrians`` pedestrians. The masses, the yaw inertia and the
    mount's damping are placeholders from ``plant``'s defaults; :func:`with_plant` writes each
    scenario's values into the model at run time."""
    geo, sensor = plant.geometry, plant.sensor
    shell = float(sensor.shell_mass)
    mass = float(plant.robot.mass + plant.robot.rider_mass) - shell
    # Only the yaw inertia acts on the planar joints; the others equal it (MuJoCo checks the
    # triangle inequality of the principal moments). The shell as a thin ring: m r_b².
    inertia = repr(float(plant.robot.yaw_inertia))
    shell_inertia = repr(shell * float(geo.radius) ** 2)
    k, k_yaw = MOUNT_STIFFNESS, MOUNT_STIFFNESS * float(geo.radius) ** 2
    lag = float(sensor.lag)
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
        <joint name="bumper_x" type="slide" axis="1 0 0" stiffness="{k!r}" damping="{lag * k!r}"/>
        <joint name="bumper_y" type="slide" axis="0 1 0" stiffness="{k!r}" damping="{lag * k!r}"/>
        <joint name="bumper_yaw" type="hinge" axis="0 0 1" stiffness="{k_yaw!r}"
               damping="{lag * k_yaw!r}"/>
        <inertial pos="0 0 0" mass="{shell!r}"
                  diaginertia="{shell_inertia} {shell_inertia} {shell_inertia}"/>
        <geom type="cylinder" size="{float(geo.radius)!r} 0.05" contype="0" conaffinity="0"
              mass="0"/>
        <site name="{SENSOR_SITE}" xyaxes="0 -1 0 -1 0 0"/>
      </body>
    </body>{peds}
  </worldbody>
  <sensor>
    <force name="{FORCE_SENSOR}" site="{SENSOR_SITE}"/>
    <torque name="{TORQUE_SENSOR}" site="{SENSOR_SITE}"/>
  </sensor>
</mujoco>"""


def mjx_model(n_pedestrians: int, timestep: float) -> mjx.Model:
    """The MJX model for ``n_pedestrians`` at ``timestep`` [s], built once per pair and float
    precision (called while tracing, it must hold concrete arrays, not the trace's values)."""
    return _mjx_model(n_pedestrians, float(timestep), bool(jax.config.jax_enable_x64))


@functools.lru_cache(maxsize=16)
def _mjx_model(n_pedestrians: int, timestep: float, x64: bool) -> mjx.Model:
    with jax.ensure_compile_time_eval():
        return mjx.put_model(mujoco.MjModel.from_xml_string(qolo_mjcf(n_pedestrians, timestep)))


def plant_values(plant: PlantParams, ped_mass):
    """The model fields that follow the plant and the scenario: ``body_mass`` and the yaw
    inertia of the base and the shell, the pedestrians' masses (P,), and the mount's damping of
    its three degrees of freedom. A dict of field name → (index, value) pairs, shared by MJX
    (:func:`with_plant`) and the C engine (:func:`set_plant_c`)."""
    robot, sensor, geo = plant.robot, plant.sensor, plant.geometry
    base_mass = robot.mass + robot.rider_mass - sensor.shell_mass
    return {
        "body_mass": jnp.concatenate([jnp.stack([base_mass, sensor.shell_mass]), ped_mass]),
        "base_yaw_inertia": robot.yaw_inertia,
        "shell_inertia": sensor.shell_mass * geo.radius**2,
        "mount_damping": mount_damping(plant),
    }


def with_plant(model: mjx.Model, plant: PlantParams, scenario) -> mjx.Model:
    """The model with this plant's and scenario's values (:func:`plant_values`)."""
    v = plant_values(plant, scenario.ped_mass)
    dtype = model.body_mass.dtype
    body_mass = model.body_mass.at[_BASE:].set(v["body_mass"].astype(dtype))
    inertia = (model.body_inertia.at[_BASE, 2].set(v["base_yaw_inertia"])
               .at[_BUMPER].set(jnp.broadcast_to(v["shell_inertia"], (3,))))
    damping = model.dof_damping.at[3:_PED_DOF].set(v["mount_damping"].astype(dtype))
    return model.replace(body_mass=body_mass, body_inertia=inertia, dof_damping=damping)


def set_plant_c(model: mujoco.MjModel, data: mujoco.MjData, plant: PlantParams,
                ped_mass) -> None:
    """Write :func:`plant_values` into a C model in place, then ``mj_setConst`` (the C engine
    keeps the mass matrix of bodies with slide joints only as constants computed at load)."""
    values = plant_values(plant, jnp.asarray(ped_mass))
    v = {k: np.asarray(x, np.float64) for k, x in values.items()}
    model.body_mass[_BASE:] = v["body_mass"]
    model.body_inertia[_BASE, 2] = v["base_yaw_inertia"]
    model.body_inertia[_BUMPER] = v["shell_inertia"]
    model.dof_damping[3:_PED_DOF] = v["mount_damping"]
    mujoco.mj_setConst(model, data)


@pytree_dataclass
class MjxState:
    """data: MJX Data (qpos: base x, y, θ; the mount's x, y, yaw; each pedestrian's x, y);
    sensor: (6,) the sensor path's wrench at the last sub-step's forward pass
    (:func:`sensor_wrench`) [N, N·m];  servo_integral: (2,) the wheel servos' integrals [m, rad].
    """

    data: mjx.Data
    sensor: jnp.ndarray
    servo_integral: jnp.ndarray


def mount_damping(plant: PlantParams):
    """(3,) the padding's damping on the mount's x, y, yaw [N·s/m, N·s/m, N·m·s/rad]: τ times
    the mount's stiffness, τ the sensor's lag."""
    k = jnp.stack([MOUNT_STIFFNESS, MOUNT_STIFFNESS, MOUNT_STIFFNESS * plant.geometry.radius**2])
    return plant.sensor.lag * k


def sensor_wrench(plant: PlantParams, qpos, qvel, sensordata):
    """(6,) the wrench (F_x, F_y, F_z, M_x, M_y, M_z) the sensor path carries, as the wrench on
    the bumper in S [N, N·m], from MuJoCo's force and torque sensors ``sensordata`` (6,).

    MuJoCo's sensors give the whole wrench the base passes to the shell through its joints (the
    joints' springs, the sensor path; their damping, the padding in parallel; the rigid
    directions' constraint): the padding's damping force -c q̇ of the mount's joints (along the
    base's axes, the yaw about z) is taken out, turned into S by the mount's yaw. The damping is
    a joint property so that MuJoCo integrates it implicitly (c dt / m_shell = 2.8 at the
    defaults: explicitly it would diverge).
    """
    damper = -mount_damping(plant) * qvel[3:_PED_DOF]
    yaw = qpos[5]
    # The slides' force in the shell's frame, then in S (x_S = -y, y_S = -x, z_S = -z).
    fx = jnp.cos(yaw) * damper[0] + jnp.sin(yaw) * damper[1]
    fy = -jnp.sin(yaw) * damper[0] + jnp.cos(yaw) * damper[1]
    zero = jnp.zeros_like(fx)
    through = sensordata[:6] - jnp.stack([-fy, -fx, zero, zero, zero, -damper[2]])
    return _READING_SIGN * through


def planar_view(qpos, qvel, time, wrench, servo_integral) -> planar.PlantState:
    """The planar model's view of a MuJoCo state: the body velocity (v, ω) is the base velocity's
    component along the heading (the lateral component is the tyres' business); ``sensor`` is
    the (F_x, F_y, M_z) of the sensor path's ``wrench`` (6,) (:func:`sensor_wrench`)."""
    theta = qpos[2]
    v = jnp.cos(theta) * qvel[0] + jnp.sin(theta) * qvel[1]
    return planar.PlantState(pose=qpos[:3], velocity=jnp.stack([v, qvel[2]]),
                             ped_position=qpos[_PED_DOF:].reshape(-1, 2),
                             ped_velocity=qvel[_PED_DOF:].reshape(-1, 2),
                             sensor=wrench[jnp.array([0, 1, 5])],
                             servo_integral=servo_integral, time=time)


def planar_state(state: MjxState) -> planar.PlantState:
    """:func:`planar_view` of an MJX state."""
    d = state.data
    return planar_view(d.qpos, d.qvel, d.time, state.sensor, state.servo_integral)


class Applied(NamedTuple):
    """The forces of one sub-step for the engine, and the servo integrals' rate.

    qfrc: (nv,) generalised forces: the base's drive, turn, lateral tyre force and the contact
    parts that bypass the sensor; zero on the mount; each pedestrian's contact and stance [N,
    N·m];  xfrc: (nbody, 6) Cartesian (force, torque about the body's centre of mass) in W: the
    contact part that goes through the shell, on the bumper body;  servo_rate: (2,) d/dt of the
    servo integrals."""

    qfrc: jnp.ndarray
    xfrc: jnp.ndarray
    servo_rate: jnp.ndarray


def shell_wrench(plant: PlantParams, contact: planar.ContactInfo, theta):
    """(6,) the Cartesian wrench in W (force; torque about the bumper centre, the shell's centre
    of mass) that the contacts put through the shell, the robot at heading ``theta`` [rad]: of
    each contact on the sensed arc the part 1 - α(γ, f_n) of its force
    (:func:`jaxslide.model.planar.bumper_bypass`) and 1 - α - α_moment sin²γ of its moment
    about the centre, at the contact height ``sensor.contact_height`` above the sensor origin
    (the moments about x and y of the horizontal force there) [N, N·m]."""
    sensor, geo = plant.sensor, plant.geometry
    bypass = planar.bumper_bypass(sensor, contact.angle, contact.normal_force)
    through = (1.0 - bypass) * contact.on_arc  # (P,)
    through_moment = (1.0 - bypass - sensor.bypass_moment * jnp.sin(contact.angle) ** 2
                      ) * contact.on_arc
    force = jnp.sum(through[:, None] * contact.force_world, 0)  # (2,) W
    lever = geo.radius * jnp.stack([jnp.cos(contact.angle + theta),
                                    jnp.sin(contact.angle + theta)], -1)  # centre → contact, W
    moment = jnp.sum(through_moment * (lever[:, 0] * contact.force_world[:, 1]
                                       - lever[:, 1] * contact.force_world[:, 0]))
    h = sensor.contact_height
    zero = jnp.zeros_like(moment)
    return jnp.stack([force[0], force[1], zero, -h * force[1], h * force[0], moment])


def applied_forces(plant: PlantParams, scenario, view: planar.PlantState, base_velocity,
                   command) -> Applied:
    """Every force of the model at the planar ``view`` of the state, under the wheel command
    (v, ω) (2,), split between the shell and the base as the module docstring says.
    base_velocity: (2,) the base's velocity in W (``qvel[:2]``; the view keeps only its part
    along the heading) [m/s]."""
    forces = planar.plant_forces(plant, scenario, view, command)
    theta = view.pose[2]
    heading = jnp.stack([jnp.cos(theta), jnp.sin(theta)])
    side = jnp.stack([-heading[1], heading[0]])
    shell = shell_wrench(plant, forces.contact, theta)
    force, moment = shell[:2], shell[5]
    geo = plant.geometry
    # The base: everything else, its moment about the axle (the base joints' origin).
    centre = geo.offset * heading
    shell_about_axle = centre[0] * force[1] - centre[1] * force[0] + moment
    base_force = forces.contact_force - force
    base_torque = forces.contact_torque - shell_about_axle
    lateral = -LATERAL_DAMPING * jnp.dot(side, base_velocity) * side
    robot = forces.drive * heading + base_force + lateral
    dtype = view.pose.dtype
    qfrc = jnp.concatenate([robot, jnp.stack([forces.turn + base_torque]), jnp.zeros(3, dtype),
                            forces.ped_force.reshape(-1)]).astype(dtype)
    n_bodies = _FIRST_PEDESTRIAN + scenario.ped_position.shape[0]
    xfrc = jnp.zeros((n_bodies, 6), dtype).at[_BUMPER].set(shell.astype(dtype))
    return Applied(qfrc=qfrc, xfrc=xfrc, servo_rate=forces.servo_error + forces.windup)


def sensor_reading(plant: PlantParams, scenario, wrench, normal_force, noise):
    """(6,) raw F/T reading (F_x, F_y, F_z, M_x, M_y, M_z) in S: the sensor path's ``wrench``
    (6,) (:func:`sensor_wrench`), plus the planar model's cross-talk of the summed arc normal
    force f_n (:func:`jaxslide.model.planar.crosstalk`), the offset and the white noise
    (standard-normal ``noise`` (6,) scaled by the sensor's levels)."""
    s = plant.sensor
    return (wrench + planar.crosstalk(s, plant.geometry, normal_force)
            + s.offset_scale * scenario.sensor_offset + planar.noise_scale(s) * noise)


def init(plant: PlantParams, scenario) -> MjxState:
    """The planar backend's initial state (robot already driving, mount at rest), as MJX data."""
    start = planar.init_plant_state(scenario)
    n = scenario.ped_position.shape[0]
    dtype = start.pose.dtype
    model = mjx_model(n, 1e-3)  # the timestep is the step's; init only needs the sizes
    data = mjx.make_data(model)
    heading = jnp.stack([jnp.cos(start.pose[2]), jnp.sin(start.pose[2])])
    mount = jnp.zeros(3, dtype)
    qpos = jnp.concatenate([start.pose, mount, start.ped_position.reshape(-1)]).astype(dtype)
    qvel = jnp.concatenate([start.velocity[0] * heading, start.velocity[1:], mount,
                            start.ped_velocity.reshape(-1)]).astype(dtype)
    data = data.replace(qpos=qpos, qvel=qvel, time=jnp.zeros((), dtype))
    data = jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, data)
    return MjxState(data=data, sensor=jnp.zeros(6, dtype), servo_integral=start.servo_integral)


def observe(plant: PlantParams, scenario, state: MjxState, noise) -> Observation:
    """What the loop sees at the start of a control period: the planar model's observation of
    the MJX state (:func:`jaxslide.model.planar.observe`), with the F/T reading from MuJoCo's
    sensor (:func:`sensor_reading` of the sensor path's wrench at the last sub-step's forward
    pass: the reading of the state that sub-step started from, as ``mj_step`` leaves
    ``sensordata``)."""
    view = planar_state(state)
    contact = planar.contact_forces(plant, scenario, view)
    fn = jnp.sum(contact.normal_force * contact.on_arc)
    offset = plant.sensor.offset_scale * scenario.sensor_offset
    wrench = sensor_reading(plant, scenario, state.sensor, fn, noise)
    return planar.observation(plant, view, contact, wrench, offset, noise)


def step(plant: PlantParams, scenario, state: MjxState, command, dt) -> MjxState:
    """One physics sub-step of ``dt`` [s] (static) under the wheel command (v, ω) (2,): the
    forces (:func:`applied_forces`), MJX's forward pass with the F/T sensors
    (``mjx.sensor_acc``), then its Euler integration (what ``mjx.step`` does, with the
    sensors)."""
    d = state.data
    applied = applied_forces(plant, scenario, planar_state(state), d.qvel[:2], command)
    model = with_plant(mjx_model(scenario.ped_position.shape[0], dt), plant, scenario)
    d = mjx.forward(model, d.replace(qfrc_applied=applied.qfrc, xfrc_applied=applied.xfrc))
    d = mjx.sensor_acc(model, d)
    wrench = sensor_wrench(plant, d.qpos, d.qvel, d.sensordata)
    return MjxState(data=mjx.euler(model, d), sensor=wrench.astype(d.qpos.dtype),
                    servo_integral=state.servo_integral + dt * applied.servo_rate)


BACKEND = Backend(init=init, observe=observe, step=step, params_type=PlantParams)
