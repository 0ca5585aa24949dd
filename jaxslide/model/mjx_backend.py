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

A robot of one's own (``SimConfig(backend="mjx", mjcf=FILE)``, ``--mjcf FILE``): any MJCF with
the contract's names (:func:`robot_layout` checks them and says what is missing):

- body ``base``, a child of the worldbody, with exactly the joints ``base_x``, ``base_y``
  (slides along x, y) and ``base_yaw`` (hinge about z), in that order, at the axle midpoint,
  its inertial frame aligned with it (its third moment is ``robot.yaw_inertia``);
- body ``bumper`` inside ``base``, its origin the bumper centre at (l, 0) in the base frame
  (``geometry.offset``, checked against the plant), optionally on the mount joints
  ``bumper_x``, ``bumper_y``, ``bumper_yaw`` (slides x, y, hinge z, in that order, stiffness
  > 0; without them the shell is rigid on its parent and the sensor has no lag);
- site ``ft_sensor`` on ``bumper`` with the axes of frame S (``xyaxes="0 -1 0 -1 0 0"``);
  ``force``/``torque`` sensors ``ft_force``/``ft_torque`` on it are added when absent;
- anything else (wheels, casters, a seat) rides along with its own masses; its joints get no
  forces. jaxslide sets the timestep, gravity 0 (the motion is planar; the shell's weight is
  part of the sensor's offset), the Euler integrator and contacts off, and appends the
  pedestrians (bodies ``pedestrian_<i>`` are its names). The wheel drive is the plant's servo
  model on the base's joints, not actuators: a file's actuators get zero control. The base
  body's mass is ``robot.mass + rider_mass`` less the other bodies' and the shell's.

The state is the MJX ``Data`` and the servos' integrator states (:class:`MjxState`). The traced
plant parameters (the robot's, rider's and shell's masses, the yaw inertia, the lag) and each
scenario's pedestrian masses are written into the model at every step (:func:`with_plant`).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import functools
import io
from pathlib import Path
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
#: explicit stiffness needs ω dt < 2). In yaw, r_b² times it.
MOUNT_STIFFNESS = 2.0e5
#: The MJCF contract's names (README, "A robot of your own"): the base's planar joints in W
#: (slide x, slide y, hinge z), the mount's (optional; in the bumper's parent frame), the bodies,
#: the F/T site and the sensors jaxslide reads (added when the file has none).
BASE_JOINTS = ("base_x", "base_y", "base_yaw")
BUMPER_JOINTS = ("bumper_x", "bumper_y", "bumper_yaw")
BASE_BODY, BUMPER_BODY, SENSOR_SITE = "base", "bumper", "ft_sensor"
FORCE_SENSOR, TORQUE_SENSOR = "ft_force", "ft_torque"
#: The axes a joint of the contract must have, in its body's frame.
_AXES = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
#: Axes of frame S in the bumper's frame (SPEC §1: x_S = -y_R, y_S = -x_R, z_S = -z_R), as the
#: columns of the site's rotation; MJCF ``xyaxes="0 -1 0 -1 0 0"``.
SENSOR_AXES = ((0.0, -1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0))
#: How far the file's bumper centre may sit from the plant's (l, 0) ahead of the axle [m], and
#: how far the site's axes from S [-].
BUMPER_POSITION_TOL, SENSOR_AXES_TOL = 1e-3, 1e-6
#: MuJoCo's force/torque sensors give the wrench the parent (the base, through the mount)
#: applies to the shell; the sensor of SPEC §1 reports the wrench the obstacle applies to it,
#: which in equilibrium is its negative.
_READING_SIGN = -1.0


class RobotModelError(ValueError):
    """A robot MJCF that breaks the contract; the message names the file and what is wrong."""


def qolo_robot_mjcf(plant: PlantParams = PlantParams()) -> str:
    """Qolo's MJCF, the robot alone: the contract's example. Masses and the mount's damping are
    placeholders from ``plant``'s defaults (the run writes its own values every step)."""
    geo, sensor = plant.geometry, plant.sensor
    shell = float(sensor.shell_mass)
    mass = float(plant.robot.mass + plant.robot.rider_mass) - shell
    # Only the yaw inertia acts on the planar joints; the others equal it (MuJoCo checks the
    # triangle inequality of the principal moments). The shell as a thin ring: m r_b².
    inertia = repr(float(plant.robot.yaw_inertia))
    shell_inertia = repr(shell * float(geo.radius) ** 2)
    k, k_yaw = MOUNT_STIFFNESS, MOUNT_STIFFNESS * float(geo.radius) ** 2
    lag = float(sensor.lag)
    return f"""
<mujoco model="qolo">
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
    </body>
  </worldbody>
</mujoco>"""


@dataclasses.dataclass(frozen=True)
class Robot:
    """A robot's MJCF text and where it came from (a file's path, for the errors)."""

    xml: str
    source: str


#: Qolo, generated (:func:`qolo_robot_mjcf`).
QOLO = Robot(xml=qolo_robot_mjcf(), source="Qolo (generated)")


class Layout(NamedTuple):
    """Where the contract's parts are in a compiled model (static Python values).

    base_qpos, base_dof: (3,) addresses of base_x, base_y, base_yaw;  mount_qpos, mount_dof:
    (3,) of bumper_x, bumper_y, bumper_yaw, or None (a bumper fixed to its parent);
    mount_stiffness: (3,) the file's stiffness of those joints [N/m, N/m, N·m/rad];  base_body,
    bumper_body: body ids;  force_adr, torque_adr: sensordata addresses of ft_force, ft_torque;
    robot_nq, robot_nv, robot_nbody: the robot's sizes (the pedestrians follow: 2 qpos, 2 dof
    and 1 body each);  other_mass: what the robot's bodies other than the base and the bumper
    weigh [kg];  bumper_mass, bumper_inertia: the file's shell mass [kg] and principal
    inertia (3,) [kg·m²];  bumper_position: (3,) the bumper body's origin in the base frame at
    qpos0 [m].
    """

    base_qpos: tuple
    base_dof: tuple
    mount_qpos: tuple | None
    mount_dof: tuple | None
    mount_stiffness: tuple
    base_body: int
    bumper_body: int
    force_adr: int
    torque_adr: int
    robot_nq: int
    robot_nv: int
    robot_nbody: int
    other_mass: float
    bumper_mass: float
    bumper_inertia: tuple
    bumper_position: tuple


def _fail(robot: Robot, message: str):
    raise RobotModelError(f"{robot.source}: {message} (README, 'A robot of your own')")


def _joints(robot: Robot, model, names, body: int, required: bool):
    """The ids of joints ``names`` on ``body`` with the contract's types and axes, or None when
    none of them exists and they are optional."""
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
    if all(i < 0 for i in ids) and not required:
        return None
    kinds = (mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE)
    for name, i, kind, axis in zip(names, ids, kinds, _AXES, strict=True):
        if i < 0:
            _fail(robot, f"joint {name!r} is missing (needs all of {', '.join(names)})")
        if model.jnt_bodyid[i] != body:
            _fail(robot, f"joint {name!r} must belong to body "
                         f"{mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body)!r}")
        if model.jnt_type[i] != kind or not np.allclose(model.jnt_axis[i], axis):
            _fail(robot, f"joint {name!r} must be a {'slide' if kind == kinds[0] else 'hinge'} "
                         f"with axis {' '.join(f'{a:g}' for a in axis)}, got type "
                         f"{mujoco.mjtJoint(model.jnt_type[i]).name} axis {model.jnt_axis[i]}")
    if ids != sorted(ids):
        _fail(robot, f"joints {', '.join(names)} must come in that order (the hinge after the "
                     "slides, so that the slides move along the parent's axes)")
    return ids


def _robot_spec(robot: Robot):
    try:
        return mujoco.MjSpec.from_string(robot.xml)
    except Exception as e:  # noqa: BLE001 - MuJoCo raises ValueError or its own errors
        _fail(robot, f"not a valid MJCF: {e}")


def robot_layout(robot: Robot) -> Layout:
    """Check ``robot`` against the contract and locate its parts (cached per robot)."""
    return _robot_layout(robot)


@functools.lru_cache(maxsize=16)
def _robot_layout(robot: Robot) -> Layout:
    spec = _robot_spec(robot)
    for body in spec.bodies:
        if body.name.startswith("pedestrian_"):
            _fail(robot, f"body name {body.name!r} is jaxslide's (the pedestrians)")
    model = _compile(robot, spec, 1e-3)
    body_id = {n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
               for n in (BASE_BODY, BUMPER_BODY)}
    for name, i in body_id.items():
        if i < 0:
            _fail(robot, f"body {name!r} is missing")
    base, bumper = body_id[BASE_BODY], body_id[BUMPER_BODY]
    if model.body_parentid[base] != 0:
        _fail(robot, f"body {BASE_BODY!r} must be a child of the worldbody")
    parent = bumper
    while parent not in (0, base):
        parent = model.body_parentid[parent]
    if parent != base:
        _fail(robot, f"body {BUMPER_BODY!r} must be inside body {BASE_BODY!r}")
    base_j = _joints(robot, model, BASE_JOINTS, base, required=True)
    if model.body_jntnum[base] != 3:
        _fail(robot, f"body {BASE_BODY!r} must have exactly the joints {', '.join(BASE_JOINTS)}")
    mount_j = _joints(robot, model, BUMPER_JOINTS, bumper, required=False)
    if mount_j is not None and np.any(model.jnt_stiffness[mount_j] <= 0):
        _fail(robot, f"the mount's joints {', '.join(BUMPER_JOINTS)} need a stiffness > 0 (the "
                     f"sensor path), got {model.jnt_stiffness[mount_j]}")
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, SENSOR_SITE)
    if site < 0:
        _fail(robot, f"site {SENSOR_SITE!r} is missing")
    if model.site_bodyid[site] != bumper:
        _fail(robot, f"site {SENSOR_SITE!r} must belong to body {BUMPER_BODY!r}")
    if not np.allclose(model.body_iquat[base], [1, 0, 0, 0], atol=SENSOR_AXES_TOL):
        _fail(robot, f"body {BASE_BODY!r}: its inertial frame must be aligned with the body "
                     "(an <inertial> with diaginertia): its third moment is the yaw inertia")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    axes = data.site_xmat[site].reshape(3, 3)
    bumper_rot = data.xmat[bumper].reshape(3, 3)
    if not np.allclose(bumper_rot.T @ axes, np.array(SENSOR_AXES).T, atol=SENSOR_AXES_TOL):
        _fail(robot, f"site {SENSOR_SITE!r} must have the axes of frame S "
                     "(xyaxes=\"0 -1 0 -1 0 0\" in the bumper's frame: x_S = -y, y_S = -x)")
    other = [b for b in range(1, model.nbody) if b not in (base, bumper)]
    sensor_adr = {n: model.sensor_adr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, n)]
                  for n in (FORCE_SENSOR, TORQUE_SENSOR)}
    return Layout(
        base_qpos=tuple(int(model.jnt_qposadr[j]) for j in base_j),
        base_dof=tuple(int(model.jnt_dofadr[j]) for j in base_j),
        mount_qpos=None if mount_j is None else tuple(int(model.jnt_qposadr[j]) for j in mount_j),
        mount_dof=None if mount_j is None else tuple(int(model.jnt_dofadr[j]) for j in mount_j),
        mount_stiffness=(0.0, 0.0, 0.0) if mount_j is None
        else tuple(float(x) for x in model.jnt_stiffness[mount_j]),
        base_body=int(base), bumper_body=int(bumper),
        force_adr=int(sensor_adr[FORCE_SENSOR]), torque_adr=int(sensor_adr[TORQUE_SENSOR]),
        robot_nq=int(model.nq), robot_nv=int(model.nv), robot_nbody=int(model.nbody),
        other_mass=float(sum(model.body_mass[b] for b in other)),
        bumper_mass=float(model.body_mass[bumper]),
        bumper_inertia=tuple(float(x) for x in model.body_inertia[bumper]),
        bumper_position=tuple(float(x) for x in data.xpos[bumper] - data.xpos[base]))


def check_plant(robot: Robot, plant: PlantParams) -> None:
    """Raise :class:`RobotModelError` when ``plant`` does not suit ``robot``'s model: the
    contact model puts the bumper at (l, 0) ahead of the axle, so the file's bumper body must
    sit there; and ``robot.mass`` (the robot's total without rider) must exceed what the
    bodies other than the base and the bumper weigh (the base gets the rest). Under a trace
    (the values are the tracer's, not numbers) there is nothing to check: the caller checked
    the concrete plant before."""
    lay = robot_layout(robot)
    try:
        offset = float(plant.geometry.offset)
        mass, shell = float(plant.robot.mass), float(plant.sensor.shell_mass)
    except jax.errors.ConcretizationTypeError:
        return
    x, y, _ = lay.bumper_position
    if abs(x - offset) > BUMPER_POSITION_TOL or abs(y) > BUMPER_POSITION_TOL:
        _fail(robot, f"body {BUMPER_BODY!r} sits at x = {x:.4f}, y = {y:.4f} m in the base "
                     f"frame; the plant's geometry.offset is {offset} m ahead of the axle, "
                     f"y = 0 (allowed: within {BUMPER_POSITION_TOL} m)")
    left = mass - lay.other_mass - shell
    if left <= 0:
        _fail(robot, f"plant robot.mass = {mass} kg leaves {left:.3f} kg for body "
                     f"{BASE_BODY!r} after the other bodies ({lay.other_mass:.3f} kg) and the "
                     f"shell ({shell} kg); it must be positive")


def _compile(robot: Robot, spec, timestep: float, n_pedestrians: int = 0):
    """The model of ``spec`` with the simulation's options, the sensors (when the file has
    none) and ``n_pedestrians`` pedestrians appended."""
    opt = spec.option
    opt.timestep = timestep
    opt.gravity = [0.0, 0.0, 0.0]  # planar motion; the shell's weight is the sensor's offset
    opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_WARMSTART
    if SENSOR_SITE not in {s.name for s in spec.sites}:
        _fail(robot, f"site {SENSOR_SITE!r} is missing")
    names = {s.name for s in spec.sensors}
    for name, kind in ((FORCE_SENSOR, mujoco.mjtSensor.mjSENS_FORCE),
                       (TORQUE_SENSOR, mujoco.mjtSensor.mjSENS_TORQUE)):
        if name not in names:
            spec.add_sensor(name=name, type=kind, objtype=mujoco.mjtObj.mjOBJ_SITE,
                            objname=SENSOR_SITE)
    for i in range(n_pedestrians):
        body = spec.worldbody.add_body(name=f"pedestrian_{i}", mass=80.0,
                                       inertia=[1.0, 1.0, 1.0], explicitinertial=True)
        for axis, tag in zip(_AXES[:2], "xy"):
            body.add_joint(name=f"pedestrian_{i}_{tag}", type=mujoco.mjtJoint.mjJNT_SLIDE,
                           axis=list(axis))
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0.1, 0, 0, 0.9],
                      size=[0.09, 0, 0], contype=0, conaffinity=0)
    try:
        model = spec.compile()
    except Exception as e:  # noqa: BLE001 - MuJoCo's compiler errors
        _fail(robot, f"MuJoCo cannot compile it: {e}")
    for name, kind in ((FORCE_SENSOR, mujoco.mjtSensor.mjSENS_FORCE),
                       (TORQUE_SENSOR, mujoco.mjtSensor.mjSENS_TORQUE)):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
        if (model.sensor_type[i] != kind or model.sensor_objtype[i] != mujoco.mjtObj.mjOBJ_SITE
                or model.sensor_objid[i] != mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE,
                                                              SENSOR_SITE)):
            _fail(robot, f"sensor {name!r} must be a {kind.name[7:].lower()} sensor on site "
                         f"{SENSOR_SITE!r}")
    return model


def compile_model(n_pedestrians: int, timestep: float, robot: Robot = QOLO):
    """The C model (``mujoco.MjModel``) of ``robot`` and ``n_pedestrians`` pedestrians (each
    ``pedestrian_<i>`` on slides ``pedestrian_<i>_x``, ``_y``, a leg capsule; masses written per
    scenario at run time) at ``timestep`` [s]. A fresh model each call (the C engine's model
    is mutable)."""
    robot_layout(robot)  # the contract's errors first
    return _compile(robot, _robot_spec(robot), timestep, n_pedestrians)


def qolo_mjcf(n_pedestrians: int, timestep: float, robot: Robot = QOLO) -> str:
    """The whole MJCF (robot, pedestrians, sensors, options) as MuJoCo writes it."""
    spec = _robot_spec(robot)
    _compile(robot, spec, timestep, n_pedestrians)
    return spec.to_xml()


def mjx_model(n_pedestrians: int, timestep: float, robot: Robot = QOLO) -> mjx.Model:
    """The MJX model of :func:`compile_model`, built once per robot, size, timestep and float
    precision and default device (called while tracing, it must hold concrete arrays, not the
    trace's values; on the device of ``jax.default_device`` where one is set, so that a plant
    kept on the host CPU beside a GPU does not mix devices)."""
    device = jax.config.jax_default_device
    if isinstance(device, str):  # a platform name ("cpu"): its first device
        device = jax.devices(device)[0]
    return _mjx_model(robot, n_pedestrians, float(timestep), bool(jax.config.jax_enable_x64),
                      device)


@functools.lru_cache(maxsize=16)
def _mjx_model(robot: Robot, n_pedestrians: int, timestep: float, x64: bool,
               device) -> mjx.Model:
    # mjx.put_model commits its arrays to a device (jax.devices()[0] when given none) and runs
    # JAX operations on them, which a context mesh of several devices (jax.set_mesh around
    # the simulation) refuses. So it runs in a thread of its own, where no mesh is set and
    # nothing is being traced, and its arrays come back as host values: uncommitted
    # constants that a computation on any devices may use, or put on ``device`` where one is
    # asked for.
    def build():
        with jax.enable_x64(x64):  # the caller's precision (a thread-local setting)
            model = mjx.put_model(compile_model(n_pedestrians, timestep, robot), device=device)
        return jax.tree_util.tree_map(
            lambda x: np.asarray(x) if isinstance(x, jax.Array) else x, model)

    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        model = pool.submit(build).result()
    with jax.ensure_compile_time_eval():
        put = (lambda x: jax.device_put(x, device)) if device is not None else jnp.asarray
        return jax.tree_util.tree_map(
            lambda x: put(x) if isinstance(x, np.ndarray) else x, model)


def plant_values(plant: PlantParams, ped_mass, lay: Layout):
    """The model fields that follow the plant and the scenario (traced): the base's mass (the
    robot's and rider's less the other bodies' and the shell's) and yaw inertia, the shell's
    mass and inertia (the file's, scaled to its mass), each pedestrian's mass (P,), and the
    mount's damping (τ times the file's stiffness, τ the sensor's lag). Shared by MJX
    (:func:`with_plant`) and the C engine (:func:`set_plant_c`)."""
    robot, sensor = plant.robot, plant.sensor
    base_mass = robot.mass + robot.rider_mass - lay.other_mass - sensor.shell_mass
    scale = sensor.shell_mass / lay.bumper_mass if lay.bumper_mass > 0 else 0.0
    return {
        "base_mass": base_mass, "shell_mass": sensor.shell_mass, "ped_mass": ped_mass,
        "base_yaw_inertia": robot.yaw_inertia,
        "shell_inertia": scale * jnp.asarray(lay.bumper_inertia),
        "mount_damping": mount_damping(plant, lay),
    }


def mount_damping(plant: PlantParams, lay: Layout | None = None):
    """(3,) the padding's damping on the mount's x, y, yaw: τ times the mount's stiffness, τ
    the sensor's lag [N·s/m, N·s/m, N·m·s/rad]."""
    lay = robot_layout(QOLO) if lay is None else lay
    return plant.sensor.lag * jnp.asarray(lay.mount_stiffness)


def with_plant(model: mjx.Model, plant: PlantParams, scenario, lay: Layout | None = None
               ) -> mjx.Model:
    """The model with this plant's and scenario's values (:func:`plant_values`); ``lay``: the
    model's robot's layout (default: Qolo's)."""
    lay = robot_layout(QOLO) if lay is None else lay
    v = plant_values(plant, scenario.ped_mass, lay)
    dtype = model.body_mass.dtype
    peds = slice(lay.robot_nbody, None)
    body_mass = (model.body_mass.at[lay.base_body].set(v["base_mass"])
                 .at[lay.bumper_body].set(v["shell_mass"]).at[peds].set(v["ped_mass"]))
    inertia = (model.body_inertia.at[lay.base_body, 2].set(v["base_yaw_inertia"])
               .at[lay.bumper_body].set(v["shell_inertia"].astype(dtype)))
    model = model.replace(body_mass=body_mass.astype(dtype), body_inertia=inertia)
    if lay.mount_dof is not None:
        damping = model.dof_damping.at[jnp.asarray(lay.mount_dof)].set(
            v["mount_damping"].astype(dtype))
        model = model.replace(dof_damping=damping)
    return model


def set_plant_c(model: mujoco.MjModel, data: mujoco.MjData, plant: PlantParams, ped_mass,
                robot: Robot = QOLO) -> None:
    """Write :func:`plant_values` into a C model in place, then ``mj_setConst`` (the C engine
    keeps the mass matrix of bodies with slide joints only as constants computed at load)."""
    lay = robot_layout(robot)
    v = {k: np.asarray(x, np.float64)
         for k, x in plant_values(plant, jnp.asarray(ped_mass), lay).items()}
    model.body_mass[lay.base_body] = v["base_mass"]
    model.body_mass[lay.bumper_body] = v["shell_mass"]
    model.body_mass[lay.robot_nbody:] = v["ped_mass"]
    model.body_inertia[lay.base_body, 2] = v["base_yaw_inertia"]
    model.body_inertia[lay.bumper_body] = v["shell_inertia"]
    if lay.mount_dof is not None:
        model.dof_damping[list(lay.mount_dof)] = v["mount_damping"]
    mujoco.mj_setConst(model, data)


@pytree_dataclass
class MjxState:
    """data: MJX Data (qpos: the robot's, then each pedestrian's x, y);  sensor: (6,) the sensor
    path's wrench at the last sub-step's forward pass (:func:`sensor_wrench`) [N, N·m];
    servo_integral: (2,) the wheel servos' integrals [m, rad]."""

    data: mjx.Data
    sensor: jnp.ndarray
    servo_integral: jnp.ndarray


def sensor_wrench(plant: PlantParams, qpos, qvel, sensordata, robot: Robot = QOLO):
    """(6,) the wrench (F_x, F_y, F_z, M_x, M_y, M_z) the sensor path carries, as the wrench on
    the bumper in S [N, N·m], from MuJoCo's force and torque sensors in ``sensordata``.

    MuJoCo's sensors give the whole wrench the base passes to the shell through its joints (the
    joints' springs, the sensor path; their damping, the padding in parallel; the rigid
    directions' constraint): the padding's damping force -c q̇ of the mount's joints (the slides
    along the bumper's parent axes, the yaw about z) is taken out, turned into S by the mount's
    yaw. The damping is a joint property so that MuJoCo integrates it implicitly (c dt / m_shell
    = 2.8 at the defaults: explicitly it would diverge).
    """
    lay = robot_layout(robot)
    measured = jnp.concatenate([sensordata[lay.force_adr:lay.force_adr + 3],
                                sensordata[lay.torque_adr:lay.torque_adr + 3]])
    if lay.mount_dof is None:
        return _READING_SIGN * measured
    damper = -mount_damping(plant, lay) * qvel[jnp.asarray(lay.mount_dof)]
    yaw = qpos[lay.mount_qpos[2]]
    # The slides' force in the shell's frame, then in S (x_S = -y, y_S = -x, z_S = -z).
    fx = jnp.cos(yaw) * damper[0] + jnp.sin(yaw) * damper[1]
    fy = -jnp.sin(yaw) * damper[0] + jnp.cos(yaw) * damper[1]
    zero = jnp.zeros_like(fx)
    return _READING_SIGN * (measured - jnp.stack([-fy, -fx, zero, zero, zero, -damper[2]]))


def planar_view(qpos, qvel, time, wrench, servo_integral, robot: Robot = QOLO
                ) -> planar.PlantState:
    """The planar model's view of a MuJoCo state: the body velocity (v, ω) is the base velocity's
    component along the heading (the lateral component is the tyres' business); ``sensor`` is
    the (F_x, F_y, M_z) of the sensor path's ``wrench`` (6,) (:func:`sensor_wrench`)."""
    lay = robot_layout(robot)
    pose = qpos[jnp.asarray(lay.base_qpos)]
    base_velocity = qvel[jnp.asarray(lay.base_dof)]
    theta = pose[2]
    v = jnp.cos(theta) * base_velocity[0] + jnp.sin(theta) * base_velocity[1]
    return planar.PlantState(pose=pose, velocity=jnp.stack([v, base_velocity[2]]),
                             ped_position=qpos[lay.robot_nq:].reshape(-1, 2),
                             ped_velocity=qvel[lay.robot_nv:].reshape(-1, 2),
                             sensor=wrench[jnp.array([0, 1, 5])],
                             servo_integral=servo_integral, time=time)


def planar_state(state: MjxState, robot: Robot = QOLO) -> planar.PlantState:
    """:func:`planar_view` of an MJX state."""
    d = state.data
    return planar_view(d.qpos, d.qvel, d.time, state.sensor, state.servo_integral, robot)


class Applied(NamedTuple):
    """The forces of one sub-step for the engine, and the servo integrals' rate.

    qfrc: (nv,) generalised forces: on the base's joints the drive, turn, lateral tyre force
    and the contact parts that bypass the sensor; on each pedestrian's the contact and stance;
    zero elsewhere [N, N·m];  xfrc: (nbody, 6) Cartesian (force, torque about the body's centre
    of mass) in W: the contact part that goes through the shell, on the bumper body;
    servo_rate: (2,) d/dt of the servo integrals."""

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
                   command, robot: Robot = QOLO) -> Applied:
    """Every force of the model at the planar ``view`` of the state, under the wheel command
    (v, ω) (2,), split between the shell and the base as the module docstring says.
    base_velocity: (2,) the base's velocity in W (its x and y joints' velocities; the view keeps
    only its part along the heading) [m/s]."""
    lay = robot_layout(robot)
    forces = planar.plant_forces(plant, scenario, view, command)
    theta = view.pose[2]
    heading = jnp.stack([jnp.cos(theta), jnp.sin(theta)])
    side = jnp.stack([-heading[1], heading[0]])
    shell = shell_wrench(plant, forces.contact, theta)
    force, moment = shell[:2], shell[5]
    # The base: everything else, its moment about the axle (the base joints' origin).
    centre = plant.geometry.offset * heading
    shell_about_axle = centre[0] * force[1] - centre[1] * force[0] + moment
    lateral = -LATERAL_DAMPING * jnp.dot(side, base_velocity) * side
    robot_force = forces.drive * heading + forces.contact_force - force + lateral
    torque = forces.turn + forces.contact_torque - shell_about_axle
    dtype = view.pose.dtype
    n = scenario.ped_position.shape[0]
    qfrc = (jnp.zeros(lay.robot_nv + 2 * n, dtype)
            .at[jnp.asarray(lay.base_dof)].set(jnp.concatenate([robot_force, torque[None]]))
            .at[lay.robot_nv:].set(forces.ped_force.reshape(-1).astype(dtype)))
    xfrc = jnp.zeros((lay.robot_nbody + n, 6), dtype).at[lay.bumper_body].set(shell.astype(dtype))
    return Applied(qfrc=qfrc, xfrc=xfrc, servo_rate=forces.servo_error + forces.windup)


def sensor_reading(plant: PlantParams, scenario, wrench, normal_force, noise):
    """(6,) raw F/T reading (F_x, F_y, F_z, M_x, M_y, M_z) in S: the sensor path's ``wrench``
    (6,) (:func:`sensor_wrench`), plus the planar model's cross-talk of the summed arc normal
    force f_n (:func:`jaxslide.model.planar.crosstalk`), the offset and the white noise
    (standard-normal ``noise`` (6,) scaled by the sensor's levels)."""
    s = plant.sensor
    return (wrench + planar.crosstalk(s, plant.geometry, normal_force)
            + s.offset_scale * scenario.sensor_offset + planar.noise_scale(s) * noise)


def init(plant: PlantParams, scenario, robot: Robot = QOLO) -> MjxState:
    """The planar backend's initial state (robot already driving, the robot's other joints at
    their qpos0 and at rest), as MJX data."""
    lay = robot_layout(robot)
    start = planar.init_plant_state(scenario)
    n = scenario.ped_position.shape[0]
    dtype = start.pose.dtype
    model = mjx_model(n, 1e-3, robot)  # the timestep is the step's; init only needs the sizes
    data = mjx.make_data(model)
    heading = jnp.stack([jnp.cos(start.pose[2]), jnp.sin(start.pose[2])])
    base = jnp.asarray(lay.base_qpos)
    qpos = (jnp.asarray(model.qpos0, dtype).at[base].set(start.pose.astype(dtype))
            .at[lay.robot_nq:].set(start.ped_position.reshape(-1).astype(dtype)))
    base_velocity = jnp.concatenate([start.velocity[0] * heading, start.velocity[1:]])
    qvel = (jnp.zeros(lay.robot_nv + 2 * n, dtype)
            .at[jnp.asarray(lay.base_dof)].set(base_velocity.astype(dtype))
            .at[lay.robot_nv:].set(start.ped_velocity.reshape(-1).astype(dtype)))
    data = data.replace(qpos=qpos, qvel=qvel, time=jnp.zeros((), dtype))
    data = jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, data)
    return MjxState(data=data, sensor=jnp.zeros(6, dtype), servo_integral=start.servo_integral)


def observe(plant: PlantParams, scenario, state: MjxState, noise, robot: Robot = QOLO
            ) -> Observation:
    """What the loop sees at the start of a control period: the planar model's observation of
    the MJX state (:func:`jaxslide.model.planar.observation`), with the F/T reading from
    MuJoCo's sensors (:func:`sensor_reading` of the sensor path's wrench at the last sub-step's
    forward pass: the reading of the state that sub-step started from, as ``mj_step`` leaves
    ``sensordata``)."""
    view = planar_state(state, robot)
    contact = planar.contact_forces(plant, scenario, view)
    fn = jnp.sum(contact.normal_force * contact.on_arc)
    offset = plant.sensor.offset_scale * scenario.sensor_offset
    wrench = sensor_reading(plant, scenario, state.sensor, fn, noise)
    return planar.observation(plant, view, contact, wrench, offset, noise)


def step(plant: PlantParams, scenario, state: MjxState, command, dt, robot: Robot = QOLO
         ) -> MjxState:
    """One physics sub-step of ``dt`` [s] (static) under the wheel command (v, ω) (2,): the
    forces (:func:`applied_forces`), MJX's forward pass with the F/T sensors
    (``mjx.sensor_acc``), then its Euler integration (what ``mjx.step`` does, with the
    sensors)."""
    d = state.data
    lay = robot_layout(robot)
    applied = applied_forces(plant, scenario, planar_state(state, robot),
                             d.qvel[jnp.asarray(lay.base_dof[:2])], command, robot)
    model = with_plant(mjx_model(scenario.ped_position.shape[0], dt, robot), plant, scenario,
                       lay)
    d = mjx.forward(model, d.replace(qfrc_applied=applied.qfrc, xfrc_applied=applied.xfrc))
    d = mjx.sensor_acc(model, d)
    wrench = sensor_wrench(plant, d.qpos, d.qvel, d.sensordata, robot)
    return MjxState(data=mjx.euler(model, d), sensor=wrench.astype(d.qpos.dtype),
                    servo_integral=state.servo_integral + dt * applied.servo_rate)


def make_backend(robot: Robot = QOLO) -> Backend:
    """The backend of ``robot``'s model (its contract checked now)."""
    robot_layout(robot)
    return Backend(init=functools.partial(init, robot=robot),
                   observe=functools.partial(observe, robot=robot),
                   step=functools.partial(step, robot=robot), params_type=PlantParams,
                   check=functools.partial(check_plant, robot))


def read_robot(path: str | Path) -> Robot:
    """A user's robot MJCF from ``path``; a clear error when it cannot be read."""
    p = Path(path)
    try:
        return Robot(xml=p.read_text(), source=str(p))
    except OSError as e:
        raise RobotModelError(f"mjcf = {str(path)!r}: cannot read it ({e.strerror})") from None


def robot_of(mjcf: str = "") -> Robot:
    """The robot of ``SimConfig.mjcf``: the file's (:func:`read_robot`), or Qolo's generated
    one for ""."""
    return read_robot(mjcf) if mjcf else QOLO


def backend_for(mjcf: str = "") -> Backend:
    """The backend of the MJCF file ``mjcf`` ("": Qolo's generated model), cached per path."""
    return _backend_for(str(mjcf))


@functools.lru_cache(maxsize=16)
def _backend_for(mjcf: str) -> Backend:
    return make_backend(robot_of(mjcf))


BACKEND = make_backend(QOLO)
