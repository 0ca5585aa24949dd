"""Estimators between the sensor and the controller inside the simulation loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import head_on_scenarios
from jaxslide.config import ConfigError, run_config_from_dict
from jaxslide.estimation import lstm
from jaxslide.simulate import SimConfig, SimParams, simulate

HORIZON = 1.5
#: In-loop (scan, one window at a time) against offline (batched windows) LSTM outputs.
LOOP_TOLERANCE = 1e-4


def _weights():
    return lstm.init_weights(jax.random.key(3), input_scale=np.array([60, 60, 5, 5, 5, 10.0]),
                             output_scale=np.array([80.0, 40.0, 10.0]))


def _calibrated_raw(params, scenarios, trajectory):
    offset = params.plant.sensor.offset_scale * np.asarray(scenarios.sensor_offset)
    return np.asarray(trajectory.raw_wrench) - offset[:, None, :]


def test_raw_estimator_passes_the_offset_removed_reading():
    scenarios = head_on_scenarios([0.75, 1.0])
    params = SimParams()
    result = simulate(params, scenarios, SimConfig(horizon=HORIZON, estimator="raw", record=True))
    tr = result.trajectory
    raw = _calibrated_raw(params, scenarios, tr)
    np.testing.assert_allclose(np.asarray(tr.estimated_wrench), raw[..., [0, 1, 5]],
                               rtol=1e-6, atol=1e-4)
    # The sensor sees less than a rigid bumper would transmit (part bypasses it): in contact,
    # the raw normal force is clearly below the true one.
    contact = np.asarray(tr.true_wrench)[..., 0] > 30.0
    assert contact.sum() > 20
    assert np.mean(raw[..., 0][contact] / np.asarray(tr.true_wrench)[..., 0][contact]) < 0.9


def test_lstm_in_the_loop_equals_offline_windows():
    scenarios = head_on_scenarios([0.5, 1.25])
    params = SimParams(estimator=_weights())
    result = simulate(params, scenarios, SimConfig(horizon=HORIZON, estimator="lstm", record=True))
    raw = _calibrated_raw(params, scenarios, result.trajectory).astype(np.float32)
    padded = np.concatenate([np.zeros((raw.shape[0], 5, 6), np.float32), raw], 1)
    windows = np.stack([padded[:, t:t + 6] for t in range(raw.shape[1])], 1)
    offline = np.asarray(lstm.predict(params.estimator, windows))
    online = np.asarray(result.trajectory.estimated_wrench)
    assert np.all(np.isfinite(online))
    err = np.abs(online - offline) / np.maximum(np.abs(offline), 1.0)
    assert err.max() < LOOP_TOLERANCE, err.max()


@pytest.mark.slow
def test_gradients_flow_through_the_lstm():
    """d(metric)/d(estimator weights) and d(metric)/d(gains) with the LSTM in the loop are
    finite, and the estimator's output scale matters (non-zero)."""
    scenarios = head_on_scenarios([1.0])
    config = SimConfig(horizon=HORIZON, estimator="lstm", remat=True)

    def loss(weights, force_limit):
        params = SimParams(estimator=weights)
        params = params.replace(controller=params.controller.replace(
            sliding=params.controller.sliding.replace(force_limit=force_limit)))
        m = simulate(params, scenarios, config).metrics
        return jnp.mean(m.impulse_above_quasi_static + m.peak_force)

    g_w, g_f = jax.grad(loss, argnums=(0, 1))(_weights(), 45.0)
    leaves = jax.tree_util.tree_leaves(g_w)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    assert np.isfinite(float(g_f))
    assert np.abs(np.asarray(g_w.params["fx_3"]["bias"])).max() > 0.0


def test_missing_or_wrong_weights_are_clear_errors():
    scenarios = head_on_scenarios([1.0])
    with pytest.raises(ValueError, match="needs SimParams.estimator to be LSTMWeights"):
        simulate(SimParams(), scenarios, SimConfig(horizon=0.1, estimator="lstm"))
    with pytest.raises(ValueError, match="got LSTMWeights"):
        simulate(SimParams(estimator=_weights()), scenarios,
                 SimConfig(horizon=0.1, estimator="svr"))


def test_run_config_loads_estimator_weights(tmp_path):
    lstm.save_weights(tmp_path / "w.npz", _weights())
    run = run_config_from_dict({"simulation": {"estimator": "lstm",
                                               "estimator_weights": "w.npz"}}, base=tmp_path)
    assert isinstance(run.params.estimator, lstm.LSTMWeights)
    with pytest.raises(ConfigError, match="needs estimator_weights"):
        run_config_from_dict({"simulation": {"estimator": "lstm"}}, base=tmp_path)
    with pytest.raises(ConfigError, match="only used with estimator = 'lstm'"):
        run_config_from_dict({"simulation": {"estimator_weights": "w.npz"}}, base=tmp_path)
    with pytest.raises(ConfigError, match="does not exist"):
        run_config_from_dict({"simulation": {"estimator": "lstm",
                                             "estimator_weights": "nope.npz"}}, base=tmp_path)
