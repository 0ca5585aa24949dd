"""Closed-loop simulation: shapes, jit, gradients against finite differences, robustness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import head_on_scenarios
from jaxslide.control.sliding_ds import ControllerParams, SlidingDSGains
from jaxslide.metrics import METRIC_NAMES
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
from jaxslide.simulate import SimConfig, SimParams, rollout, simulate

FD_RTOL = 2e-3  # central differences in float64 against reverse mode
FD_STEP = 1e-5  # relative step


def test_vmap_shapes_and_recorded_trajectory():
    sc = head_on_scenarios([0.5, 1.0, 1.25])
    res = simulate(SimParams(), sc, SimConfig(horizon=0.5, record=True))
    for name in METRIC_NAMES:
        assert getattr(res.metrics, name).shape == (3,), name
    T = 100
    tr = res.trajectory
    assert tr.pose.shape == (3, T, 3)
    assert tr.ped_force.shape == (3, T, 1)
    assert tr.raw_wrench.shape == (3, T, 6)
    assert tr.command.shape == (3, T, 2)
    np.testing.assert_allclose(tr.time[0, :3], [0.0, 0.005, 0.01], atol=1e-6)


def test_bystanders_add_a_pedestrian_axis():
    sc = generate_scenarios(ScenarioConfig(count=4, bystanders=2))
    res = simulate(SimParams(), sc, SimConfig(horizon=0.2, record=True))
    assert res.trajectory.ped_position.shape == (4, 40, 3, 2)


@pytest.mark.slow
def test_jit_matches_no_jit():
    sc = head_on_scenarios([1.0], approach_time=0.2)
    cfg = SimConfig(horizon=0.3)
    params = SimParams()
    jitted = simulate(params, sc, cfg).metrics
    with jax.disable_jit():
        plain = rollout(params, sc.take(0), cfg).metrics
    for name in ("peak_force", "progress", "onset_time", "lateral_deviation"):
        np.testing.assert_allclose(getattr(jitted, name)[0], getattr(plain, name), rtol=1e-4,
                                   atol=1e-4, err_msg=name)


def test_batched_equals_one_at_a_time():
    sc = head_on_scenarios([0.5, 1.25], approach_time=0.2)
    cfg = SimConfig(horizon=1.5)
    both = simulate(SimParams(), sc, cfg).metrics
    for i in range(2):
        one = simulate(SimParams(), sc.take(slice(i, i + 1)), cfg).metrics
        np.testing.assert_allclose(both.peak_force[i], one.peak_force[0], rtol=1e-5)
        np.testing.assert_allclose(both.mean_force[i], one.mean_force[0], rtol=1e-5)


def _loss_of(gain_names, sc, cfg):
    """A smooth loss of the recorded trajectory, as a function of some sliding gains."""
    def loss(values):
        gains = SlidingDSGains(**dict(zip(gain_names, values)))
        params = SimParams(controller=ControllerParams(sliding=gains, mode="smooth",
                                                       temperature=1.0))
        tr = simulate(params, sc, cfg).trajectory
        force = jnp.sum(tr.ped_force, -1)
        return (jnp.mean(force) / 10.0 + jnp.mean(tr.pose[:, -1, 0])
                + jnp.mean(tr.pose[:, -1, 1]) + jnp.mean(tr.velocity[:, -1, 1]))
    return loss


def test_gradient_of_a_short_rollout_matches_central_differences():
    names = ("virtual_mass", "normal_damping", "force_limit", "activation_force",
             "max_contact_speed", "tangential_damping")
    with jax.enable_x64(True):
        sc = head_on_scenarios([0.75, 1.25], approach_time=0.2)
        cfg = SimConfig(horizon=0.8, record=True)
        loss = jax.jit(_loss_of(names, sc, cfg))
        x0 = jnp.array([2.0, 0.5, 45.0, 15.0, 0.5, 0.5], jnp.float64)
        grad = np.asarray(jax.grad(loss)(x0))
        fd = []
        for i in range(len(names)):
            h = FD_STEP * max(abs(float(x0[i])), 1.0)
            e = jnp.zeros_like(x0).at[i].set(h)
            fd.append((float(loss(x0 + e)) - float(loss(x0 - e))) / (2 * h))
        fd = np.asarray(fd)
    assert np.all(np.isfinite(grad))
    scale = np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)))
    rel = np.abs(grad - fd) / scale
    assert np.all(rel < FD_RTOL), dict(zip(names, zip(grad, fd, rel)))
    # Informative: the force limit and the virtual mass move the loss.
    assert abs(grad[2]) > 1e-4 and abs(grad[0]) > 1e-4


def test_metric_gradients_finite_through_contact_onset():
    sc = head_on_scenarios([0.5, 1.0, 1.25], approach_time=0.2)
    cfg = SimConfig(horizon=1.0, remat=True)

    def loss(gains):
        params = SimParams(controller=ControllerParams(sliding=gains, mode="smooth"))
        m = simulate(params, sc, cfg).metrics
        return jnp.mean(m.peak_force) / 100 + jnp.mean(m.impulse_above_quasi_static)

    g = jax.grad(loss)(SlidingDSGains())
    leaves = jax.tree_util.tree_leaves(g)
    assert all(bool(jnp.isfinite(x)) for x in leaves)
    assert any(abs(float(x)) > 0 for x in leaves)


@pytest.mark.parametrize("extreme", ["low", "high"])
def test_no_nan_over_a_random_batch_with_extreme_parameters(extreme):
    sc = generate_scenarios(ScenarioConfig(count=1000, seed=7, speeds=(0.05, 0.3, 1.0, 1.5),
                                           impact_angle_range=(-1.5707, 1.5707), bystanders=1,
                                           walking_speed_range=(0.0, 2.5),
                                           friction_range=(0.0, 1.5)))
    pick = 0 if extreme == "low" else 1
    from jaxslide.control.sliding_ds import GAIN_RANGES
    values = {k: v[pick] for k, v in GAIN_RANGES.items()}
    values["release_force"] = min(values["release_force"], values["activation_force"])
    params = SimParams(controller=ControllerParams(sliding=SlidingDSGains(**values)))
    res = simulate(params, sc, SimConfig(horizon=2.0))
    for name in METRIC_NAMES:
        x = np.asarray(getattr(res.metrics, name), float)
        assert np.all(np.isfinite(x)), (name, np.where(~np.isfinite(x)))
