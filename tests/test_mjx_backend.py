"""The MJX backend (``SimConfig(backend="mjx")``, issue 13): MJX against MuJoCo's C engine on
the same model, against the planar backend on Experiment A, and its gradients against central
finite differences through an impact."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.control.sliding_ds import ControllerParams
from jaxslide.model import mjx_backend
from jaxslide.model.params import PlantParams
from jaxslide.simulate import SimConfig, SimParams, simulate
from jaxslide.tune.sensitivity import as_float64
from tests.conftest import head_on_scenarios

mujoco = pytest.importorskip("mujoco")

#: MJX against MuJoCo C, float64, same model and applied forces: largest state difference
#: [m, rad, m/s, rad/s] over the run.
C_STATE_ATOL = 1e-9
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


def test_mjx_matches_mujoco_c_state_by_state():
    """The backend's MJCF stepped by MJX and by mj_step under the same generalised forces (a
    push on the base, a turn, forces on the pedestrians), with the same per-scenario masses."""
    n, dt, steps = 2, 1.25e-3, 400
    rng = np.random.default_rng(0)
    forces = rng.normal(0, 40, (steps, 3 + 2 * n)).cumsum(0) / 10
    masses = np.array([55.0, 80.0, 30.0])
    model = mujoco.MjModel.from_xml_string(mjx_backend.qolo_mjcf(n, dt))
    model.body_mass[1], model.body_mass[3:] = masses[0], masses[1:]
    data = mujoco.MjData(model)
    # The C engine keeps the mass matrix of "simple" bodies (slide joints only) as constants
    # computed at load: after changing a mass it needs mj_setConst (MJX computes it each step).
    mujoco.mj_setConst(model, data)
    data.qvel[:] = [0.8, 0.0, 0.2, -0.3, 0.1, 0.0, 0.4]
    expected = []
    for f in forces:
        data.qfrc_applied[:] = f
        mujoco.mj_step(model, data)
        expected.append(np.concatenate([data.qpos, data.qvel]))
    with jax.enable_x64(True):
        mx = mjx_backend.mjx.put_model(model)
        d = mjx_backend.mjx.make_data(mx).replace(
            qvel=jnp.array([0.8, 0.0, 0.2, -0.3, 0.1, 0.0, 0.4]))

        def body(d, f):
            d = mjx_backend.mjx.step(mx, d.replace(qfrc_applied=f))
            return d, jnp.concatenate([d.qpos, d.qvel])

        _, got = jax.jit(lambda d: jax.lax.scan(body, d, jnp.asarray(forces)))(d)
    np.testing.assert_allclose(np.asarray(got), np.array(expected), rtol=0, atol=C_STATE_ATOL)
    assert np.abs(np.array(expected)[-1, :2]).max() > 0.2  # the bodies did move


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


def test_the_plants_masses_reach_the_mjx_model(experiment_a):
    """The robot's mass is a traced parameter written into the model's body_mass each step: a
    rider's 73 kg makes every impact harder."""
    light, ridden = experiment_a["mjx"], experiment_a["mjx_ridden"]
    assert np.all(np.asarray(ridden.peak_force) > np.asarray(light.peak_force) + 10.0)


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
