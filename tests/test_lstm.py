"""The Flax LSTM estimator against its NumPy twin (deploy/jaxslide_runtime/lstm.py), its
weights file, the step interface, gradients (central differences) and the simulation loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.estimation import lstm
from jaxslide_runtime.lstm import LSTMEstimator, load_lstm_arrays, lstm_forward

#: Flax (float32) against the float64 NumPy twin, relative to max(|twin|, 1).
TWIN_TOLERANCE = 2e-5
#: Central differences in float64 against jax.grad, relative.
FD_TOLERANCE = 1e-6
FD_STEP = 1e-5


def _weights(seed=0, scaled=True):
    key = jax.random.key(seed)
    w = lstm.init_weights(key, input_scale=np.array([50, 50, 5, 5, 5, 10.0]) if scaled else None,
                          output_scale=np.array([40.0, 30.0, 8.0]) if scaled else None)
    # Random (not initialiser-shaped) weights exercise every unit and saturation region
    # (drawn with NumPy: no compilation per leaf shape).
    rng = np.random.default_rng(seed + 1)
    return w.replace(params=jax.tree_util.tree_map(
        lambda x: x + np.float32(0.5) * rng.standard_normal(x.shape, np.float32), w.params))


def _windows(rng, n):
    scale = np.array([100, 100, 10, 10, 10, 20.0])
    return (rng.normal(size=(n, 6, 6)) * scale * rng.choice([0.01, 0.3, 1, 3], (n, 1, 1))
            ).astype(np.float32)


def test_flax_matches_numpy_twin(tmp_path, rng):
    w = _weights()
    path = tmp_path / "w.npz"
    lstm.save_weights(path, w, source="test")
    x = _windows(rng, 2000)
    ours = np.asarray(jax.jit(lstm.predict)(w, x))
    twin = lstm_forward(load_lstm_arrays(path), x)
    err = np.abs(ours - twin) / np.maximum(np.abs(twin), 1.0)
    assert err.max() < TWIN_TOLERANCE, err.max()
    # The flattened [*, 36] interface of the published model is the same function.
    np.testing.assert_array_equal(np.asarray(lstm.predict(w, x.reshape(-1, 36))),
                                  np.asarray(lstm.predict(w, x)))


def test_twin_would_catch_a_gate_swap(tmp_path, rng):
    """The twin comparison can fail: swapping the f and c gate blocks is detected."""
    w = _weights()
    arrays = lstm.to_arrays(w)
    for key in ("lstm/kernel", "lstm/recurrent_kernel", "lstm/bias"):
        a = arrays[key].copy()
        f, c = a[..., 12:24].copy(), a[..., 24:36].copy()
        a[..., 12:24], a[..., 24:36] = c, f
        arrays[key] = a
    x = _windows(rng, 200)
    ours = np.asarray(lstm.predict(w, x))
    broken = lstm_forward({k: v.astype(np.float64) for k, v in arrays.items()}, x)
    assert (np.abs(ours - broken) / np.maximum(np.abs(broken), 1.0)).max() > 100 * TWIN_TOLERANCE


def test_weights_round_trip_and_errors(tmp_path):
    w = _weights()
    path = tmp_path / "w.npz"
    lstm.save_weights(path, w, source="unit test")
    assert lstm.weights_source(path) == "unit test"
    back = lstm.load_weights(path)
    for a, b in zip(jax.tree_util.tree_leaves(w), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    arrays = dict(np.load(path))
    cases = {
        "missing": ({k: v for k, v in arrays.items() if k != "fy/dense_1/bias"}, "fy/dense_1/bias"),
        "shape": ({**arrays, "lstm/kernel": np.zeros((6, 44))}, "lstm/kernel has shape (6, 44)"),
        "nan": ({**arrays, "mz/dense_0/kernel": np.full((12, 16), np.nan)}, "finite"),
        "scale": ({**arrays, "input_scale": -np.ones(6)}, "positive"),
        "format": ({**arrays, "format": np.array("something else")}, "format"),
        "version": ({**arrays, "version": np.array(7)}, "version 7"),
    }
    for name, (bad, message) in cases.items():
        p = tmp_path / f"{name}.npz"
        np.savez(p, **bad)
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            lstm.load_weights(p)
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a jaxslide LSTM weights file"):
        lstm.load_weights(tmp_path / "junk.npz")
    data = path.read_bytes()
    (tmp_path / "truncated.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated.npz: not a jaxslide LSTM weights file"):
        lstm.load_weights(tmp_path / "truncated.npz")
    with pytest.raises(FileNotFoundError):
        lstm.load_weights(tmp_path / "absent.npz")


def test_step_function_in_scan_equals_windows(rng, tmp_path):
    """The step interface carried through lax.scan gives the zero-padded windows' outputs,
    and so does the robot runtime's stateful estimator."""
    w = _weights()
    samples = _windows(rng, 5)[:, 0].repeat(4, 0)  # (20, 6) log
    samples = samples + rng.normal(size=samples.shape).astype(np.float32)

    def body(window, raw):
        return lstm.lstm_step(w, window, raw)

    _, scanned = jax.lax.scan(body, lstm.empty_window(), jnp.asarray(samples))
    padded = np.concatenate([np.zeros((5, 6), np.float32), samples])
    windows = np.stack([padded[i:i + 6] for i in range(samples.shape[0])])
    np.testing.assert_allclose(np.asarray(scanned), np.asarray(lstm.predict(w, windows)),
                               rtol=1e-6, atol=1e-5)
    path = tmp_path / "w.npz"
    lstm.save_weights(path, w)
    robot = LSTMEstimator(path)
    online = np.stack([robot.update(s) for s in samples])
    err = np.abs(online - np.asarray(scanned)) / np.maximum(np.abs(online), 1.0)
    assert err.max() < TWIN_TOLERANCE


def test_gradients_match_central_differences(rng):
    """d estimate / d window and d estimate / d weight, float64, against central differences."""
    with jax.enable_x64(True):
        w = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), _weights())
        x = jnp.asarray(_windows(rng, 1)[0], jnp.float64) * 0.3
        predict = jax.jit(lstm.predict)
        jac = np.asarray(jax.jit(jax.jacrev(lstm.predict, argnums=1))(w, x))  # (3, 6, 6)
        assert np.all(np.isfinite(jac))
        for idx in [(0, 0), (5, 0), (5, 1), (3, 5), (2, 2)]:
            e = np.zeros((6, 6))
            e[idx] = FD_STEP
            fd = (np.asarray(predict(w, x + e)) - np.asarray(predict(w, x - e))) / (2 * FD_STEP)
            for out in range(3):
                assert abs(fd[out] - jac[(out, *idx)]) <= (
                    FD_TOLERANCE * max(1.0, abs(fd[out])) + 1e-7), (out, idx)
        # A recurrent weight, through all six steps.
        f = jax.jit(lambda hk: lstm.predict(w.replace(params={**w.params, "lstm": {
            **w.params["lstm"], "hf": {**w.params["lstm"]["hf"], "kernel": hk}}}), x)[0])
        hk = w.params["lstm"]["hf"]["kernel"]
        g = np.asarray(jax.jit(jax.grad(f))(hk))
        e = np.zeros(hk.shape)
        e[3, 7] = FD_STEP
        fd = (float(f(hk + e)) - float(f(hk - e))) / (2 * FD_STEP)
        assert abs(fd - g[3, 7]) <= FD_TOLERANCE * max(1.0, abs(fd)) + 1e-7
        assert abs(g[3, 7]) > 1e-6  # informative, not vanishing


def test_shape_errors():
    w = _weights()
    with pytest.raises(ValueError, match="window: expected shape"):
        lstm.predict(w, np.zeros((4, 5, 6)))
