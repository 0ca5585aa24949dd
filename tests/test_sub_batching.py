"""The performance paths of jaxslide.simulate compute what the plain code computes.

- The sensor noise, drawn for the whole horizon before the loop, has the configured spread.
- Simulating the batch in sequential CPU sub-batches (with padding) changes no metric, record
  or gradient beyond float rounding. (XLA:CPU results depend on the batch size at the last
  bit, as vectorised and remainder loops round differently, so the comparison has a tolerance.)
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxslide.simulate as sim
from jaxslide.control.sliding_ds import ControllerParams
from jaxslide.metrics import METRIC_NAMES
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios


def test_sensor_noise_has_the_configured_spread():
    # No contact within 1 s: the raw reading is offset + white noise of the configured std.
    sc = generate_scenarios(ScenarioConfig(count=4, seed=2, approach_time=2.0,
                                           behaviours=("static",), behaviour_weights=(1.0,)))
    params = sim.SimParams()
    res = sim.simulate(params, sc, sim.SimConfig(horizon=1.0, record=True))
    raw = np.asarray(res.trajectory.raw_wrench)  # (N, T, 6)
    s = params.plant.sensor
    offset = s.offset_scale * np.asarray(sc.sensor_offset)[:, None, :]
    spread = (raw - offset).std(axis=1).mean(0)
    np.testing.assert_allclose(spread[:3], s.force_noise, rtol=0.15)
    np.testing.assert_allclose(spread[3:], s.moment_noise, rtol=0.15)
    # Independent draws per period and per scenario.
    assert abs(np.corrcoef(raw[0, 1:, 0], raw[0, :-1, 0])[0, 1]) < 0.2
    assert not np.allclose(raw[0] - offset[0], raw[1] - offset[1])


def test_sub_batch_sizes():
    if jax.default_backend() != "cpu":
        assert sim.sub_batch_size(4096, 1) == 4096
        return
    assert sim.sub_batch_size(2047, 1) == 2047  # one batch
    assert sim.sub_batch_size(4096, 1) == 1366  # three sub-batches, two padding scenarios
    assert sim.sub_batch_size(4096, 3) == 410  # (P, 3) wrenches: at most 455 · 9 < 4096


@pytest.mark.parametrize("bystanders", [0, 1])
def test_sub_batches_change_nothing(monkeypatch, bystanders):
    sc = generate_scenarios(ScenarioConfig(count=37, seed=3, bystanders=bystanders))
    params = sim.SimParams(controller=ControllerParams(mode="smooth"))
    cfg = sim.SimConfig(horizon=0.4 + 0.01 * bystanders, record=True)
    plain = jax.jit(jax.vmap(sim.rollout, in_axes=(None, 0, None)), static_argnums=2)(
        params, sc, cfg)
    # Force three sub-batches of 13 scenarios (two of them padding) for this small batch.
    width = 2 if bystanders == 0 else 3 * (1 + bystanders)
    monkeypatch.setattr(sim, "CPU_MAX_REDUCE_ELEMENTS", 13 * width + 1)
    monkeypatch.setattr(sim.jax, "default_backend", lambda: "cpu")
    assert sim.sub_batch_size(37, 1 + bystanders) == 13
    split = sim.simulate(params, sc, cfg)
    for name in METRIC_NAMES:
        np.testing.assert_allclose(getattr(split.metrics, name), getattr(plain.metrics, name),
                                   rtol=1e-5, atol=1e-5, err_msg=name)
    for a, b in zip(jax.tree_util.tree_leaves(split.trajectory),
                    jax.tree_util.tree_leaves(plain.trajectory)):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_sub_batched_gradient_matches(monkeypatch):
    sc = generate_scenarios(ScenarioConfig(count=20, seed=4))
    params = sim.SimParams(controller=ControllerParams(mode="smooth"))
    cfg = sim.SimConfig(horizon=0.61, remat=True)

    def loss(gains, run):
        p = params.replace(controller=params.controller.replace(sliding=gains))
        m = run(p).metrics
        return jnp.mean(m.peak_force) / 100 + jnp.mean((m.mean_force - gains.force_limit) ** 2)

    gains = params.controller.sliding
    plain = jax.grad(loss)(gains, lambda p: jax.vmap(sim.rollout, in_axes=(None, 0, None))(
        p, sc, cfg))
    monkeypatch.setattr(sim, "CPU_MAX_REDUCE_ELEMENTS", 2 * 7 + 1)  # three sub-batches of 7
    monkeypatch.setattr(sim.jax, "default_backend", lambda: "cpu")
    assert sim.sub_batch_size(20, 1) == 7
    split = jax.grad(loss)(gains, lambda p: sim.simulate(p, sc, cfg))
    for a, b in zip(jax.tree_util.tree_leaves(split), jax.tree_util.tree_leaves(plain)):
        assert np.isfinite(a)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
