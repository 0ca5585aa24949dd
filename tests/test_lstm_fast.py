"""The streaming LSTM step (lstm.stream_step, the simulation's ``lstm`` stage) against the
window form (lstm.lstm_step / lstm.predict, the Flax model on the whole window): on random
sample sequences, in the closed loop (metrics) and through it (gradients w.r.t. a gain and
the weights), in float32 and float64."""

import contextlib
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import head_on_scenarios
from jaxslide import simulate as simulation
from jaxslide.estimation import estimators, lstm
from jaxslide.simulate import SimConfig, SimParams, simulate

#: Streaming against window estimates, relative to max(|window estimate|, 1): float32 (the
#: sums run in another order and the sigmoids are computed through tanh) and float64.
STREAM_TOLERANCE = {"float32": 3e-5, "float64": 1e-12}
#: Closed-loop metrics and their gradients, streaming against window form, relative to
#: max(|window|, 1) (float32: the estimators' rounding differences feed back through the
#: controller for the whole horizon).
LOOP_TOLERANCE = {"float32": 1e-4, "float64": 1e-9}
HORIZON = 0.8


def _weights(seed=0):
    """Scaled weights with random (not initialiser-shaped) values: every unit and
    saturation region is exercised."""
    w = lstm.init_weights(jax.random.key(seed), input_scale=np.array([50, 50, 5, 5, 5, 10.0]),
                          output_scale=np.array([40.0, 30.0, 8.0]))
    rng = np.random.default_rng(seed + 1)
    return w.replace(params=jax.tree_util.tree_map(
        lambda x: x + np.float32(0.5) * rng.standard_normal(x.shape, np.float32), w.params))


def _loop_weights():
    """Initialiser-shaped weights whose estimates stay in the range of contact forces (as
    tests/test_estimator_loop.py)."""
    return lstm.init_weights(jax.random.key(3), input_scale=np.array([60, 60, 5, 5, 5, 10.0]),
                             output_scale=np.array([80.0, 40.0, 10.0]))


def _as(tree, dtype):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)


@contextlib.contextmanager
def _window_stage():
    """The ``lstm`` stage in its window form while the context is open: what the code before
    the streaming step ran (functions must be traced inside; simulate's own jit cache holds
    the streaming form for the same config, so the window form runs in a fresh jit)."""
    saved = estimators.ESTIMATORS["lstm"]
    estimators.ESTIMATORS["lstm"] = estimators.LSTM_WINDOW
    try:
        yield
    finally:
        estimators.ESTIMATORS["lstm"] = saved


def _relative(new, old):
    new, old = np.asarray(new, np.float64), np.asarray(old, np.float64)
    return np.max(np.abs(new - old) / np.maximum(np.abs(old), 1.0))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_stream_step_equals_window_step_on_random_samples(dtype, rng):
    """20 periods of 128 random sample sequences (zero start, partial windows and full
    sliding windows), the two step functions in lax.scan; the last estimate is also
    lstm.predict on the last six samples."""
    with jax.enable_x64(dtype == "float64"):
        w = _as(_weights(), dtype)
        scale = np.array([100, 100, 10, 10, 10, 20.0])
        samples = jnp.asarray(rng.normal(size=(20, 128, 6)) * scale
                              * rng.choice([0.01, 0.3, 1, 3], (1, 128, 1)), dtype)

        def run(step, state):
            return jax.vmap(lambda s: jax.lax.scan(lambda c, r: step(w, c, r), state, s)[1],
                            in_axes=1, out_axes=1)(samples)

        window = jax.jit(lambda: run(lstm.lstm_step, lstm.empty_window(dtype)))()
        stream = jax.jit(lambda: run(lstm.stream_step, lstm.stream_init(w, dtype)))()
        assert stream.dtype == window.dtype == jnp.dtype(dtype)
        assert _relative(stream, window) < STREAM_TOLERANCE[dtype]
        predict = jax.jit(lstm.predict)  # one compiled program (op by op: one per operation)
        last = predict(w, jnp.moveaxis(samples[-6:], 0, 1))
        assert _relative(stream[-1], last) < STREAM_TOLERANCE[dtype]
        # The comparison can fail: the window form with its forget and output gates swapped.
        cell = w.params["lstm"]
        swapped = w.replace(params={**w.params, "lstm": {
            **cell, "if": cell["io"], "io": cell["if"], "hf": cell["ho"], "ho": cell["hf"]}})
        assert _relative(stream[-1], predict(swapped, jnp.moveaxis(samples[-6:], 0, 1))
                         ) > 100 * STREAM_TOLERANCE["float32"]


def test_stream_state_and_fused_cell_layout():
    """The state before any sample is the cell bias in every slot (zero samples), and the
    fused kernels are the weights file's Keras layout."""
    w = _weights()
    state = lstm.stream_init(w)
    arrays = lstm.to_arrays(w)
    np.testing.assert_array_equal(np.asarray(state.projection),
                                  np.broadcast_to(arrays["lstm/bias"], (6, 48)))
    for got, key in zip(lstm.fused_cell(w.params),
                        ("lstm/kernel", "lstm/recurrent_kernel", "lstm/bias")):
        np.testing.assert_array_equal(np.asarray(got), arrays[key])


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_closed_loop_metrics_and_gradients_equal_window_form(dtype):
    """simulate with the streaming stage against the window form: every metric, and
    d(loss)/d(force limit) and d(loss)/d(estimator weights) through the loop (weights in the
    test's dtype)."""
    with jax.enable_x64(dtype == "float64"):
        scenarios = head_on_scenarios([0.7, 1.2])
        weights = _as(_loop_weights(), dtype)
        # remat: the control period in the backward pass as in tuning (and the physics
        # sub-steps rolled: a third of the compile time).
        config = SimConfig(horizon=HORIZON, estimator="lstm", remat=True)

        def loss(run, weights, force_limit):
            p = SimParams(estimator=weights)
            p = p.replace(controller=p.controller.replace(
                sliding=p.controller.sliding.replace(force_limit=force_limit)))
            m = run(p, scenarios, config).metrics
            return jnp.mean(m.impulse_above_quasi_static + m.peak_force), m

        def window_run(p, s, c):
            return simulation._simulate_on_device(p, s, c)

        limit = jnp.asarray(45.0, dtype)
        grad = functools.partial(jax.value_and_grad, argnums=(0, 1), has_aux=True)
        (_, new), g_new = jax.jit(grad(functools.partial(loss, simulate)))(weights, limit)
        with _window_stage():
            (_, old), g_old = jax.jit(grad(functools.partial(loss, window_run)))(weights, limit)

        assert np.max(np.asarray(new.peak_force)) > 30.0  # in contact: the estimator matters
        for field in dataclasses.fields(new):
            a, b = getattr(new, field.name), getattr(old, field.name)
            assert np.asarray(a).dtype == np.asarray(b).dtype
            assert _relative(a, b) < LOOP_TOLERANCE[dtype], (field.name, _relative(a, b))
        assert abs(float(g_old[1])) > 1e-3  # the gain's gradient is informative
        assert _relative(g_new[1], g_old[1]) < LOOP_TOLERANCE[dtype]
        leaves_new, leaves_old = (jax.tree_util.tree_leaves(g[0]) for g in (g_new, g_old))
        scale = max(np.abs(np.asarray(x)).max() for x in leaves_old)
        assert scale > 0.0
        for a, b in zip(leaves_new, leaves_old):
            assert np.asarray(a).dtype == jnp.dtype(dtype)
            assert np.max(np.abs(np.asarray(a) - np.asarray(b))) < LOOP_TOLERANCE[dtype] * scale
