"""MuJoCo's C engine stepping the MJX backend's model: one scenario, one sub-step at a time.

:class:`MujocoPlant` is the same MJCF (:func:`jaxslide.model.mjx_backend.qolo_mjcf`), the same
plant values written into it (:func:`~jaxslide.model.mjx_backend.set_plant_c`), the same
applied forces (:func:`~jaxslide.model.mjx_backend.applied_forces`) and the same sensor path
(:func:`~jaxslide.model.mjx_backend.sensor_wrench`) as ``SimConfig(backend="mjx")``, integrated
by MuJoCo C instead of MJX: per sub-step the forces from the current state (jitted JAX),
``mj_forward`` (which fills the force/torque sensors), the sensor path's wrench from that
pass, then ``mj_Euler`` (``mj_forward`` then ``mj_Euler`` is ``mj_step`` for this model's Euler
integrator). It is what a user without jaxslide would write around MuJoCo, and the plant the
hardware-in-the-loop harness steps in real time (``jaxslide hil --plant mujoco``); the tests
hold the MJX backend to it state by state and sensor by sensor.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.model import mjx_backend
from jaxslide.model.backend import Observation
from jaxslide.model.params import PlantParams
from jaxslide.model.scenarios import Scenarios, with_pedestrian_model

mujoco = mjx_backend.mujoco


def _applied(plant: PlantParams, scenario: Scenarios, qpos, qvel, time, wrench, servo_integral,
             command, robot) -> mjx_backend.Applied:
    view = mjx_backend.planar_view(qpos, qvel, time, wrench, servo_integral, robot)
    base = jnp.asarray(mjx_backend.robot_layout(robot).base_dof[:2])
    return mjx_backend.applied_forces(plant, scenario, view, qvel[base], command, robot)


def _observe(plant: PlantParams, scenario: Scenarios, qpos, qvel, time, wrench, servo_integral,
             noise, robot) -> Observation:
    state = mjx_backend.MjxState(data=_Data(qpos, qvel, time), sensor=wrench,
                                 servo_integral=servo_integral)
    return mjx_backend.observe(plant, scenario, state, noise, robot)


class _Data:
    """The fields of MJX ``Data`` that :func:`jaxslide.model.mjx_backend.observe` reads."""

    def __init__(self, qpos, qvel, time):
        self.qpos, self.qvel, self.time = qpos, qvel, time


class MujocoPlant:
    """One scenario (a :class:`Scenarios` without batch axis) on the C engine, from the MJX
    backend's initial state (:func:`jaxslide.model.mjx_backend.init`), for ``robot``'s model
    (default: Qolo's generated one).

    ``step(command)`` advances one physics sub-step of the model's timestep under the wheel
    command (v, ω) (2,) [m/s, rad/s]; ``observe(noise)`` is the backend's :class:`Observation`
    of the current state (``noise``: (6,) standard-normal draws of the sensor's noise). The
    engine is float64; the JAX functions run in the precision JAX is configured for.
    """

    def __init__(self, plant: PlantParams, scenario: Scenarios, timestep: float,
                 robot: mjx_backend.Robot = mjx_backend.QOLO):
        n = scenario.ped_position.shape[0]
        mjx_backend.check_plant(robot, plant)
        scenario = with_pedestrian_model(plant.pedestrian, scenario)  # as the rollout does
        self.model = mjx_backend.compile_model(n, timestep, robot)
        self.data = mujoco.MjData(self.model)
        mjx_backend.set_plant_c(self.model, self.data, plant, scenario.ped_mass, robot)
        self.plant, self.scenario, self.robot = plant, scenario, robot
        # The parameters and the scenario bound into this plant's own compiled functions (as
        # constants): a call then passes the state's few arrays, not some 50 leaves, which
        # were most of a sub-step's cost.
        self._applied = jax.jit(functools.partial(_applied, plant, scenario, robot=robot))
        self._sensor_wrench = jax.jit(functools.partial(mjx_backend.sensor_wrench, plant,
                                                        robot=robot))
        self._observe = jax.jit(functools.partial(_observe, plant, scenario, robot=robot))
        start = mjx_backend.init(plant, scenario, robot)
        self.data.qpos[:] = np.asarray(start.data.qpos, np.float64)
        self.data.qvel[:] = np.asarray(start.data.qvel, np.float64)
        self.sensor = np.asarray(start.sensor, np.float64)
        self.servo_integral = np.asarray(start.servo_integral, np.float64)
        # Compiled now, not at the first step (a real-time loop, a timed one, must not stall).
        self._applied(*self._args(), np.zeros(2))
        self._sensor_wrench(self.data.qpos, self.data.qvel, self.data.sensordata)
        self._observe(*self._args(), np.zeros(6))

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def _args(self):
        d = self.data
        return (d.qpos, d.qvel, d.time, self.sensor, self.servo_integral)

    def step(self, command) -> None:
        applied = self._applied(*self._args(), np.asarray(command, np.float64))
        m, d = self.model, self.data
        d.qfrc_applied[:] = np.asarray(applied.qfrc, np.float64)
        d.xfrc_applied[:] = np.asarray(applied.xfrc, np.float64)
        mujoco.mj_forward(m, d)
        self.sensor = np.asarray(self._sensor_wrench(d.qpos, d.qvel, d.sensordata), np.float64)
        mujoco.mj_Euler(m, d)
        self.servo_integral = self.servo_integral + self.timestep * np.asarray(
            applied.servo_rate, np.float64)

    def observe(self, noise) -> Observation:
        return self._observe(*self._args(), np.asarray(noise))

    def state(self) -> np.ndarray:
        """(nq + nv + 6 + 2,) qpos, qvel, the sensor path's wrench and the servo integrals."""
        d = self.data
        return np.concatenate([d.qpos, d.qvel, self.sensor, self.servo_integral])
