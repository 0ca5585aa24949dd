"""The rollout's named stages: a backend and a planner plug in by a registry line, are
validated before tracing, and the planar backend's observation is its physics functions'."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import head_on_scenarios
from jaxslide import stages
from jaxslide.control import linear_ds
from jaxslide.control.planner import Planner
from jaxslide.control.sliding_ds import ControllerParams
from jaxslide.model import planar
from jaxslide.model.backend import Backend, Observation
from jaxslide.model.params import PlantParams
from jaxslide.pytree import pytree_dataclass
from jaxslide.simulate import SimConfig, SimParams, simulate, start_distance

#: Forward-mode against central differences (float64, step 1e-5 on K = 0.05 /s).
PLANNER_FD_RTOL = 1e-4
#: float32 rounding of a kinematic integration over 100 steps of 1.25 mm [m].
POSE_ATOL = 1e-5


@pytree_dataclass
class ConstantCommand:
    """Test planner parameters: a fixed (v, ω)."""

    command: jnp.ndarray


def _constant_planner():
    return Planner(tracked_point=lambda params, pose: pose[:2],
                   command=lambda params, pose, time, view: params.command,
                   params_type=ConstantCommand)


@pytree_dataclass
class Kinematic:
    """Test backend parameters: none that matter."""

    unused: float = 0.0


def _kinematic_backend():
    """A robot that moves exactly as commanded (no servo, no contact)."""

    def init(plant, scenario):
        return (scenario.robot_pose, jnp.zeros((), scenario.robot_pose.dtype))

    def observe(plant, scenario, state, noise):
        pose, time = state
        p = scenario.ped_position.shape[0]
        zeros = jnp.zeros((p,), pose.dtype)
        return Observation(time=time, pose=pose, velocity=jnp.zeros(2, pose.dtype),
                           wrench=jnp.zeros(6, pose.dtype), offset=jnp.zeros(6, pose.dtype),
                           true_wrench=jnp.zeros(3, pose.dtype),
                           wrench_noise=jnp.zeros(3, pose.dtype), ped_force=zeros,
                           on_arc=zeros, contact_angle=zeros,
                           ped_position=scenario.ped_position,
                           ped_velocity=scenario.ped_velocity)

    def step(plant, scenario, state, command, dt):
        pose, time = state
        v, w = command[0], command[1]
        pose = pose + dt * jnp.stack([v * jnp.cos(pose[2]), v * jnp.sin(pose[2]), w])
        return pose, time + dt

    return Backend(init=init, observe=observe, step=step, params_type=Kinematic)


def test_a_registered_planner_and_backend_run_by_name(monkeypatch):
    """One registry line each: the rollout drives the new stages and knows nothing else. With
    the controller off and no latency, the kinematic robot integrates the constant command
    exactly: a circle arc of radius v / ω."""
    monkeypatch.setitem(stages.PLANNERS, "constant", _constant_planner())
    monkeypatch.setitem(stages.BACKENDS, "kinematic", _kinematic_backend())
    sc = head_on_scenarios([1.0])
    v, w = 0.4, 0.8
    params = SimParams(controller=ControllerParams(kind="none"), plant=Kinematic(),
                       planner=ConstantCommand(jnp.array([v, w])))
    config = SimConfig(horizon=0.5, latency_steps=0, substeps=1, record=True,
                       backend="kinematic", planner="constant")
    tr = simulate(params, sc, config).trajectory
    np.testing.assert_allclose(tr.nominal[0], np.tile([v, w], (100, 1)), rtol=1e-6)
    # Semi-implicit Euler of the unicycle with dt = 5 ms: heading exact, position to O(dt).
    x0, y0, th0 = np.asarray(sc.robot_pose[0])
    t = np.asarray(tr.time[0])
    np.testing.assert_allclose(tr.pose[0, :, 2], th0 + w * t, atol=POSE_ATOL)
    radius = v / w
    x = x0 + radius * (np.sin(th0 + w * t) - np.sin(th0))
    np.testing.assert_allclose(tr.pose[0, :, 0], x, atol=v * 0.005 + POSE_ATOL)


def test_unknown_stage_names_list_the_registered_ones():
    with pytest.raises(ValueError, match=r"backend must be one of \['mjx', 'planar'\], got 'brax'"):
        SimConfig(backend="brax")
    with pytest.raises(ValueError, match=r"planner must be one of \['linear_ds', "
                                         r"'modulated_ds', 'vo_assist'\]"):
        SimConfig(planner="modulated")
    with pytest.raises(ValueError, match="estimator must be one of"):
        SimConfig(estimator="kalman")


def test_parameters_of_the_wrong_stage_are_refused_before_tracing():
    sc = head_on_scenarios([1.0])
    with pytest.raises(ValueError, match="planner 'linear_ds' needs SimParams.planner to be "
                                         "LinearDS, got ConstantCommand"):
        simulate(SimParams(planner=ConstantCommand(jnp.zeros(2))), sc, SimConfig(horizon=0.1))
    with pytest.raises(ValueError, match="backend 'planar' needs SimParams.plant to be "
                                         "PlantParams, got Kinematic"):
        simulate(SimParams(plant=Kinematic()), sc, SimConfig(horizon=0.1))


def test_planar_observation_is_the_physics_functions_output():
    """The planar backend's observation, field by field, against its physics functions."""
    sc = head_on_scenarios([1.0], approach_time=0.0).take(0)
    plant = PlantParams()
    state = planar.init_plant_state(sc)
    # Push the pedestrian 2 cm into the bumper so every contact field is non-zero.
    centre = state.pose[:2] + plant.geometry.offset * jnp.array(
        [jnp.cos(state.pose[2]), jnp.sin(state.pose[2])])
    d = sc.ped_position[0] - centre
    reach = plant.geometry.radius + sc.ped_radius[0] - 0.02
    state = state.replace(ped_position=(centre + reach * d / jnp.linalg.norm(d))[None])
    noise = jnp.arange(6.0) / 6.0
    obs = planar.observe(plant, sc, state, noise)
    contact = planar.contact_forces(plant, sc, state)
    assert float(contact.normal_force[0]) > 10.0
    np.testing.assert_array_equal(obs.ped_force, contact.normal_force)
    np.testing.assert_array_equal(obs.contact_angle, contact.angle)
    np.testing.assert_array_equal(obs.wrench, planar.sensor_reading(plant, sc, state, contact,
                                                                    noise))
    np.testing.assert_array_equal(obs.true_wrench, planar.rigid_wrench(plant, contact))
    s = plant.sensor
    np.testing.assert_allclose(obs.wrench_noise, [noise[0] * s.force_noise,
                                                  noise[1] * s.force_noise,
                                                  noise[5] * s.moment_noise], rtol=1e-6)
    np.testing.assert_allclose(obs.offset, s.offset_scale * sc.sensor_offset, rtol=1e-6)
    np.testing.assert_array_equal(obs.pose, state.pose)


def test_start_distance_is_from_the_planners_look_ahead_point():
    """|x* - (p + d (cos θ, sin θ))| with d = 0.3 m, worked from the scenario's numbers."""
    sc = head_on_scenarios([0.5, 1.25])
    pose = np.asarray(sc.robot_pose)
    point = pose[:, :2] + linear_ds.LOOKAHEAD * np.stack([np.cos(pose[:, 2]),
                                                          np.sin(pose[:, 2])], -1)
    expected = np.linalg.norm(np.asarray(sc.attractor) - point, axis=-1)
    got = start_distance(SimParams(), sc, SimConfig())
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    # and the metric's progress is measured from the same point: at t = 0 nothing moved.
    m = simulate(SimParams(), sc, SimConfig(horizon=0.01)).metrics
    assert np.all(np.abs(np.asarray(m.progress)) < 0.01)


@pytest.mark.slow
def test_gradients_reach_the_planners_parameters():
    """The planner's parameters are leaves: d progress / d K of the linear DS, where the DS is
    not magnitude-limited (K |x - x*| < |ẋ_u|: K = 0.05 /s at 4.5 m against 0.5 m/s), matches
    a central difference (float64)."""
    with jax.enable_x64(True):
        sc = jax.tree_util.tree_map(
            lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x,
            head_on_scenarios([0.5]))

        def progress(gain):
            p = SimParams(planner=linear_ds.LinearDS(gain=gain))
            return simulate(p, sc, SimConfig(horizon=0.3)).metrics.progress.sum()

        gain, h = 0.05, 1e-5
        g = float(jax.grad(progress)(gain))
        fd = float((progress(gain + h) - progress(gain - h)) / (2 * h))
    assert abs(g) > 1e-3
    np.testing.assert_allclose(g, fd, rtol=PLANNER_FD_RTOL)


def test_the_config_file_names_the_stages(tmp_path):
    from jaxslide.config import ConfigError, load_run_config

    path = tmp_path / "c.toml"
    path.write_text('[simulation]\nbackend = "planar"\nplanner = "linear_ds"\n')
    sim = load_run_config(path).sim
    assert (sim.backend, sim.planner) == ("planar", "linear_ds")
    path.write_text('[simulation]\nplanner = "rvo"\n')
    with pytest.raises(ConfigError, match=r"simulation.planner = 'rvo' is not one of "
                                          r"\['linear_ds', 'modulated_ds', 'vo_assist'\]"):
        load_run_config(path)


def test_the_config_files_planner_table_builds_the_planners_parameters(tmp_path):
    from jaxslide.config import ConfigError, load_run_config
    from jaxslide.control.modulated_ds import ModulatedDS
    from jaxslide.control.velocity_obstacle import VOAssist

    path = tmp_path / "c.toml"
    path.write_text('[simulation]\nplanner = "modulated_ds"\n[planner]\nsafety_margin = 0.2\n')
    planner = load_run_config(path).params.planner
    assert isinstance(planner, ModulatedDS) and planner.safety_margin == 0.2
    path.write_text('[simulation]\nplanner = "vo_assist"\n[planner]\nhorizon = 3\n')
    planner = load_run_config(path).params.planner
    assert isinstance(planner, VOAssist) and planner.horizon == 3.0
    path.write_text('[simulation]\nplanner = "vo_assist"\n[planner]\nsafety_margin = 0.2\n')
    with pytest.raises(ConfigError, match="safety_margin"):
        load_run_config(path)
    path.write_text('[simulation]\nplanner = "modulated_ds"\n[planner]\nsafety_margin = -1\n')
    with pytest.raises(ConfigError, match="safety_margin"):
        load_run_config(path)
