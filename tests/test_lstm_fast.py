"""The fused LSTM forward (lstm.predict_fused / lstm_step_fused, the simulation's ``lstm``
stage) against the Flax model (lstm.predict / lstm_step): on random windows and sample
sequences, in the closed loop (metrics) and through it (gradients w.r.t. a gain and the
weights), in float32 and float64."""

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

#: Fused against Flax estimates, relative to max(|Flax estimate|, 1): float32 (the sums run
#: in another order and the sigmoids are computed through tanh) and float64.
FUSED_TOLERANCE = {"float32": 3e-5, "float64": 1e-12}
#: Closed-loop metrics and their gradients, fused against Flax, relative to max(|Flax|, 1)
#: (float32: the estimators' rounding differences feed back through the controller for the
#: whole horizon).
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
def _flax_stage():
    """The ``lstm`` stage running the Flax model while the context is open: what the code
    before the fused form ran (functions must be traced inside; simulate's own jit cache
    holds the fused form for the same config, so the Flax form runs in a fresh jit)."""
    saved = estimators.ESTIMATORS["lstm"]
    estimators.ESTIMATORS["lstm"] = estimators.LSTM_FLAX
    try:
        yield
    finally:
        estimators.ESTIMATORS["lstm"] = saved


def _relative(new, old):
    new, old = np.asarray(new, np.float64), np.asarray(old, np.float64)
    return np.max(np.abs(new - old) / np.maximum(np.abs(old), 1.0))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_fused_equals_flax_on_random_windows_and_sequences(dtype, rng):
    """predict_fused against predict on 2,000 random windows (every scale, and the
    flattened (..., 36) input), and lstm_step_fused against lstm_step in lax.scan over 20
    periods of 128 random sample sequences (zero start, partial and full windows)."""
    with jax.enable_x64(dtype == "float64"):
        w = _as(_weights(), dtype)
        scale = np.array([100, 100, 10, 10, 10, 20.0])
        windows = jnp.asarray(rng.normal(size=(2000, 6, 6)) * scale
                              * rng.choice([0.01, 0.3, 1, 3, 10], (2000, 1, 1)), dtype)
        predict, fused = jax.jit(lstm.predict), jax.jit(lstm.predict_fused)
        flax_out, fused_out = predict(w, windows), fused(w, windows)
        assert fused_out.dtype == flax_out.dtype == jnp.dtype(dtype)
        assert _relative(fused_out, flax_out) < FUSED_TOLERANCE[dtype]
        np.testing.assert_array_equal(np.asarray(fused(w, windows.reshape(-1, 36))),
                                      np.asarray(fused_out))
        # The comparison can fail: the Flax model with its forget and output gates swapped.
        cell = w.params["lstm"]
        swapped = w.replace(params={**w.params, "lstm": {
            **cell, "if": cell["io"], "io": cell["if"], "hf": cell["ho"], "ho": cell["hf"]}})
        assert _relative(fused_out, predict(swapped, windows)) > 100 * FUSED_TOLERANCE["float32"]

        samples = jnp.asarray(rng.normal(size=(20, 128, 6)) * scale
                              * rng.choice([0.01, 0.3, 1, 3], (1, 128, 1)), dtype)

        def run(step):
            return jax.vmap(lambda s: jax.lax.scan(lambda c, r: step(w, c, r),
                                                   lstm.empty_window(dtype), s)[1],
                            in_axes=1, out_axes=1)(samples)

        flax_seq = jax.jit(lambda: run(lstm.lstm_step))()
        fused_seq = jax.jit(lambda: run(lstm.lstm_step_fused))()
        assert fused_seq.dtype == jnp.dtype(dtype)
        assert _relative(fused_seq, flax_seq) < FUSED_TOLERANCE[dtype]


def test_fused_cell_is_the_file_layout():
    """The fused kernels are the weights file's Keras layout, gates i, f, c (g), o."""
    w = _weights()
    arrays = lstm.to_arrays(w)
    for got, key in zip(lstm.fused_cell(w.params),
                        ("lstm/kernel", "lstm/recurrent_kernel", "lstm/bias")):
        np.testing.assert_array_equal(np.asarray(got), arrays[key])


def test_fused_shape_errors():
    w = _weights()
    with pytest.raises(ValueError, match=r"window: expected shape \(\.\.\., 6, 6\)"):
        lstm.predict_fused(w, jnp.zeros((4, 5, 6)))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.slow
def test_closed_loop_metrics_and_gradients_equal_flax_form(dtype):
    """simulate with the fused stage against the Flax form: every metric, and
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

        def flax_run(p, s, c):
            return simulation._simulate_on_device(p, s, c)

        limit = jnp.asarray(45.0, dtype)
        if dtype == "float32":
            # The metrics only: the gradients' programs are the float64 case's, checked there
            # at the tighter tolerance (each gradient compile costs ~25 s on the 2-core CI).
            _, new = jax.jit(functools.partial(loss, simulate))(weights, limit)
            with _flax_stage():
                _, old = jax.jit(functools.partial(loss, flax_run))(weights, limit)
            assert np.max(np.asarray(new.peak_force)) > 30.0
            for field in dataclasses.fields(new):
                a, b = getattr(new, field.name), getattr(old, field.name)
                assert _relative(a, b) < LOOP_TOLERANCE[dtype], (field.name, _relative(a, b))
            return
        grad = functools.partial(jax.value_and_grad, argnums=(0, 1), has_aux=True)
        (_, new), g_new = jax.jit(grad(functools.partial(loss, simulate)))(weights, limit)
        with _flax_stage():
            (_, old), g_old = jax.jit(grad(functools.partial(loss, flax_run)))(weights, limit)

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
