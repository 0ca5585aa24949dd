"""The MJX backend (``SimConfig(backend="mjx")``, issue 13): MJX against MuJoCo's C engine on
the same model, against the planar backend on Experiment A, and its gradients against central
finite differences through an impact."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.control.sliding_ds import ControllerParams
from jaxslide.model import mjx_backend, planar
from jaxslide.model.mujoco_c import MujocoPlant
from jaxslide.model.params import PlantParams
from jaxslide.simulate import SimConfig, SimParams, simulate
from jaxslide.tune.sensitivity import as_float64
from tests.conftest import head_on_scenarios

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_mjx_backend")

mujoco = pytest.importorskip("mujoco")

#: MJX against MuJoCo C, float64, same model and applied forces: largest state difference
#: [m, rad, m/s, rad/s] and F/T sensor difference [N, N·m] over the run.
C_STATE_ATOL = 1e-9
C_SENSOR_ATOL = 1e-6
#: The mount's settled reading against the planar model's transmitted wrench (relative, and
#: absolute for the channels that are zero) [-, N]: the shell turns on its mount under M_z
#: (M_z / (k r_b²) = 2.4e-4 rad at 5 N·m) and the sensor's axes with it, so the reading is
#: rotated by as much. Its mean delay against the lag τ (exactly τ = c / k in continuous time;
#: the Euler step's discretisation) [-].
STEADY_RTOL, STEADY_ATOL = 1e-3, 1e-6
LAG_RTOL = 0.05
#: MJX against the planar backend on Experiment A (they differ by design: the MJX base may
#: slip sideways against its tyres' lateral damping, the planar unicycle cannot; see
#: jaxslide/model/mjx_backend.py): peak force (relative), mean and std of the sliding force
#: [N], transient time [s], progress [m].
PEAK_RTOL = 0.02
MEAN_FORCE_ATOL = 2.0
STD_FORCE_ATOL = 1.0
TRANSIENT_ATOL = 0.02
PROGRESS_ATOL = 0.05
#: Forward-mode derivative against central differences (float64, smooth mode).
GRAD_RTOL = 2e-3
FD_STEP = 1e-4


def test_mjx_matches_mujoco_c_state_by_state_and_sensor_by_sensor():
    """One impact (1 m/s into a static adult, 30° off-centre, a 50 kg rider, contact 5 cm
    above the sensor origin) stepped by the MJX backend and by MuJoCo C (:class:`MujocoPlant`:
    the same MJCF, plant values and applied forces, ``mj_step``) under the same wheel commands:
    every qpos, qvel, F/T sensor value and servo integral, every sub-step."""
    dt, steps = 1.25e-3, 640
    commands = np.stack([np.linspace(1.0, 0.2, steps), np.linspace(0.0, 0.4, steps)], -1)
    with jax.enable_x64(True):
        plant = PlantParams()
        plant = plant.replace(robot=plant.robot.replace(rider_mass=50.0),
                              sensor=plant.sensor.replace(contact_height=0.05))
        plant = as_float64(plant)
        one = jax.tree_util.tree_map(lambda x: x[0],
                                     as_float64(head_on_scenarios([1.0], approach_time=0.1)))
        c = MujocoPlant(plant, one, dt)
        expected = []
        for u in commands:
            c.step(u)
            expected.append(c.state())

        def body(state, u):
            state = mjx_backend.step(plant, one, state, u, dt)
            d = state.data
            return state, jnp.concatenate([d.qpos, d.qvel, state.sensor, state.servo_integral])

        _, got = jax.jit(lambda s, u: jax.lax.scan(body, s, u))(
            mjx_backend.init(plant, one), jnp.asarray(commands))
    expected, got = np.array(expected), np.asarray(got)
    nq = c.model.nq
    np.testing.assert_allclose(got[:, :2 * nq], expected[:, :2 * nq], rtol=0, atol=C_STATE_ATOL)
    np.testing.assert_allclose(got[:, 2 * nq:2 * nq + 6], expected[:, 2 * nq:2 * nq + 6],
                               rtol=0, atol=C_SENSOR_ATOL)
    np.testing.assert_allclose(got[:, -2:], expected[:, -2:], rtol=0, atol=C_STATE_ATOL)
    # It was an impact: the sensor read over 100 N, and the contact height gave a moment.
    assert np.abs(expected[:, 2 * nq:2 * nq + 3]).max() > 100.0
    assert np.abs(expected[:, 2 * nq + 3:2 * nq + 5]).max() > 5.0


def test_the_mount_reads_the_planar_models_transmitted_wrench_in_steady_state():
    """A constant contact held on the shell (γ = 0.6 rad, 5 cm above the sensor origin, friction
    along the surface), the base made immovable: MuJoCo's F/T sensor settles at the planar
    model's transmitted wrench (1 - α) F, (1 - α - α_moment sin²γ) M_z, with the lever-arm
    moments M_xS = h F_yS, M_yS = -h F_xS; and it rises with the sensor's lag τ (its mean delay
    is τ within :data:`LAG_RTOL`)."""
    plant = PlantParams()
    plant = plant.replace(sensor=plant.sensor.replace(contact_height=0.05))
    sensor, geo = plant.sensor, plant.geometry
    gamma, fn, ft = 0.6, 120.0, 25.0
    one = jax.tree_util.tree_map(lambda x: x[0], head_on_scenarios([1.0]))
    c = MujocoPlant(plant, one, 1.25e-3)
    c.model.body_mass[1], c.model.body_inertia[1] = 1e9, 1e9  # the base does not move
    mujoco.mj_setConst(c.model, c.data)
    c.data.qpos[:3] = 0.0  # R = W: the contact below is written in R
    c.data.qvel[:] = 0.0
    contact = planar.ContactInfo(
        normal_force=jnp.array([fn]), friction_force=jnp.array([ft]), angle=jnp.array([gamma]),
        penetration=jnp.array([0.01]), on_arc=jnp.array([1.0]),
        force_world=(-fn * jnp.array([[np.cos(gamma), np.sin(gamma)]])
                     + ft * jnp.array([[-np.sin(gamma), np.cos(gamma)]])),
        point_robot=jnp.array([[geo.offset + geo.radius * np.cos(gamma),
                                geo.radius * np.sin(gamma)]]))
    transmitted = np.asarray(planar.transmitted_wrench(plant, contact))
    shell = np.asarray(mjx_backend.shell_wrench(plant, contact, 0.0), np.float64)
    readings = []
    sensor_wrench = jax.jit(mjx_backend.sensor_wrench)
    for _ in range(800):
        c.data.xfrc_applied[2] = shell
        mujoco.mj_forward(c.model, c.data)
        readings.append(np.asarray(sensor_wrench(plant, c.data.qpos, c.data.qvel,
                                                 c.data.sensordata), np.float64))
        mujoco.mj_Euler(c.model, c.data)
    reading, h = readings[-1], sensor.contact_height
    expected = np.array([transmitted[0], transmitted[1], 0.0, h * transmitted[1],
                         -h * transmitted[0], transmitted[2]])
    np.testing.assert_allclose(reading, expected, rtol=STEADY_RTOL, atol=STEADY_ATOL)
    # The mean delay ∫ (1 - y / y∞) dt of k / (m s² + c s + k) is c / k = τ exactly.
    rise = np.array(readings)[:, 1] / reading[1]
    delay = np.sum(1.0 - rise) * c.timestep
    assert abs(delay - sensor.lag) < LAG_RTOL * sensor.lag


#: A rider's mass [kg] (SPEC §1), for the run whose masses are written into the model.
RIDER = 73.0


@pytest.fixture(scope="module")
def experiment_a():
    scenarios = head_on_scenarios([0.5, 0.75, 1.0, 1.25])
    config = {b: SimConfig(horizon=6.0, backend=b) for b in ("planar", "mjx")}
    runs = {b: simulate(SimParams(), scenarios, c).metrics for b, c in config.items()}
    ridden = SimParams(plant=PlantParams().replace(
        robot=PlantParams().robot.replace(rider_mass=RIDER)))
    runs["mjx_ridden"] = simulate(ridden, scenarios, config["mjx"]).metrics
    return runs


@pytest.mark.slow
def test_mjx_and_planar_agree_on_experiment_a(experiment_a):
    p, m = experiment_a["planar"], experiment_a["mjx"]
    np.testing.assert_array_equal(np.asarray(m.settled), np.asarray(p.settled))
    np.testing.assert_allclose(m.peak_force, p.peak_force, rtol=PEAK_RTOL)
    np.testing.assert_allclose(m.mean_force, p.mean_force, atol=MEAN_FORCE_ATOL)
    np.testing.assert_allclose(m.std_force, p.std_force, atol=STD_FORCE_ATOL)
    np.testing.assert_allclose(m.transient_time, p.transient_time, atol=TRANSIENT_ATOL)
    np.testing.assert_allclose(m.progress, p.progress, atol=PROGRESS_ATOL)
    # The sliding force is below F_n in both, by about the same: the bumper's bypass.
    assert np.all(np.asarray(m.mean_force) < 45.0) and np.all(np.asarray(p.mean_force) < 45.0)


@pytest.mark.slow
def test_the_plants_masses_reach_the_mjx_model(experiment_a):
    """The robot's mass is a traced parameter written into the model's body_mass each step: a
    rider's 73 kg makes every impact harder."""
    light, ridden = experiment_a["mjx"], experiment_a["mjx_ridden"]
    assert np.all(np.asarray(ridden.peak_force) > np.asarray(light.peak_force) + 10.0)


@pytest.mark.slow
def test_mjx_gradient_through_an_impact_matches_central_differences():
    """d (soft force RMS, peak force) / d (F_n, M), smooth mode, float64, a 1 m/s impact: the
    forward-mode derivative against central differences of the same compiled function."""
    with jax.enable_x64(True):
        scenarios = as_float64(head_on_scenarios([1.0], approach_time=0.2))
        config = SimConfig(horizon=1.0, backend="mjx")

        def metrics(gains):
            force_limit, mass = gains
            ctrl = ControllerParams(mode="smooth")
            ctrl = ctrl.replace(sliding=ctrl.sliding.replace(force_limit=force_limit,
                                                             virtual_mass=mass))
            m = simulate(SimParams(controller=ctrl), scenarios, config).metrics
            return jnp.stack([m.soft_force_rms[0], m.peak_force[0]])

        # One compilation: the jvp gives the primal (for the differences) and the tangent.
        jvp = jax.jit(lambda x, t: jax.jvp(metrics, (x,), (t,)))
        x = jnp.array([45.0, 2.0])
        eye = jnp.eye(2)
        jac = np.stack([np.asarray(jvp(x, e)[1]) for e in eye], -1)
        fd = np.stack([(np.asarray(jvp(x + FD_STEP * e, e)[0])
                        - np.asarray(jvp(x - FD_STEP * e, e)[0])) / (2 * FD_STEP)
                       for e in eye], -1)
    assert np.all(np.isfinite(jac))
    assert np.all(np.abs(jac[0]) > 0)  # informative: the force responds to both gains
    np.testing.assert_allclose(jac, fd, rtol=GRAD_RTOL, atol=GRAD_RTOL * np.abs(fd).max())


def test_mjx_is_a_registered_backend_taking_the_planar_parameters():
    assert mjx_backend.BACKEND.params_type is PlantParams
    assert SimConfig(backend="mjx").backend == "mjx"
    with pytest.raises(ValueError, match="backend must be one of"):
        SimConfig(backend="bullet")
