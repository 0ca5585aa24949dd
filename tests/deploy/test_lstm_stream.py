"""The robot's streaming LSTM (``jaxslide_runtime.lstm.StreamingLSTM``, behind
``LSTMEstimator.update``) against the reference ``lstm_forward`` over the zero-padded window.

The reference is the window forward pass the runtime used to run each control period: the last
6 samples, zeros before the first sample (as the published runtime's window), from a zero LSTM
state. The stream computes the same function with its arithmetic rearranged (batched chains,
fused heads, sigmoids through tanh with the affine folded into the next layer, the input scale
folded into the kernel), so it agrees to rounding, not bit for bit:

    |stream - reference| ≤ STREAM_RTOL · max(|reference|, OUTPUT_FLOOR)

per output, at every step of long random streams, through resets. OUTPUT_FLOOR (1 N or N·m)
makes the bound absolute below 1, where a relative bound on a value near 0 is meaningless for
a sum of O(1) terms. The measured gap is at most 2.6e-13 on random weights scaled to saturate
every unit (six seeds) and 3e-14 on the published weights; STREAM_RTOL leaves a margin of
about 4 over the worst and is far below anything the control law could see (its parity
tolerance is 1e-9).

The checks can fail: a one-sample shift of the window, or a stream that forgets the zero
padding, is told apart from the reference by many orders of magnitude more than STREAM_RTOL.
With the published model present (``JAXSLIDE_REFERENCE`` or ``../shared/reference``) the
stream also runs the paper's weights, and is compared with the LiteRT interpreter running the
published file (float32, LITERT_RTOL as in ``tests/test_tflite_import.py``).
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxslide_runtime.lstm import (CHANNELS, HEADS, UNITS, WINDOW, LSTMEstimator,
                                   StreamingLSTM, lstm_forward)

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_lstm_stream")

#: Stream against the window forward pass, relative (see the module docstring).
STREAM_RTOL = 1e-12
#: Below this magnitude the bound is absolute [N, N, N·m].
OUTPUT_FLOOR = 1.0
#: Stream (float64) against LiteRT (float32) on the published model, relative to max(|·|, 1).
LITERT_RTOL = 1e-4
#: The widths of the paper's heads (SPEC §8): F_x 22-18-24-1, F_y 26-24-1, M_z 16-16-1.
HEAD_WIDTHS = {"fx": (22, 18, 24, 1), "fy": (26, 24, 1), "mz": (16, 16, 1)}
#: Steps of each random stream: many ring cycles (6 steps each), and every family of input.
STREAM_STEPS = 3000


def random_arrays(rng, weight_scale=0.7) -> dict[str, np.ndarray]:
    """Random weights of the paper's shapes, large enough to drive every gate and head unit
    through its saturated and linear ranges, and non-trivial input and output scales."""
    a = {"input_scale": np.array([50, 50, 5, 5, 5, 10.0]),
         "output_scale": np.array([40.0, 30.0, 8.0]),
         "lstm/kernel": rng.normal(0, weight_scale, (CHANNELS, 4 * UNITS)),
         "lstm/recurrent_kernel": rng.normal(0, weight_scale, (UNITS, 4 * UNITS)),
         "lstm/bias": rng.normal(0, 1, 4 * UNITS)}
    for head, widths in HEAD_WIDTHS.items():
        n = UNITS
        for k, w in enumerate(widths):
            a[f"{head}/dense_{k}/kernel"] = rng.normal(0, 1, (n, w))
            a[f"{head}/dense_{k}/bias"] = rng.normal(0, 1, w)
            n = w
    return a


def sample_stream(rng, n) -> np.ndarray:
    """(n, 6) raw samples like a bumper log: quiet stretches (zeros and sensor noise), contact
    ramps, sharp impacts and sign flips, so the window mixes every magnitude."""
    scale = np.array([100, 100, 10, 10, 10, 20.0])
    x = rng.normal(size=(n, CHANNELS)) * scale
    level = rng.choice([0.0, 1e-3, 0.01, 0.3, 1.0, 3.0], size=(n // 25 + 1, 1)).repeat(25, 0)[:n]
    ramp = np.linspace(0.0, 1.0, 25)[None].repeat(n // 25 + 1, 0).reshape(-1, 1)[:n]
    return x * level * np.where(rng.random((n, 1)) < 0.5, ramp, 1.0)


def padded_windows(samples) -> np.ndarray:
    """(n, 6, 6): the window at every step, zeros before the first sample, oldest first."""
    padded = np.concatenate([np.zeros((WINDOW - 1, CHANNELS)), samples])
    return np.stack([padded[k:k + WINDOW] for k in range(len(samples))])


def relative_gap(stream, reference) -> float:
    return float(np.max(np.abs(stream - reference)
                        / np.maximum(np.abs(reference), OUTPUT_FLOOR)))


def run_stream(estimator, samples) -> np.ndarray:
    return np.stack([estimator.update(s) for s in samples])


@pytest.fixture(scope="module")
def published_arrays():
    from conftest import reference_dir
    path = reference_dir() / "qolo_bumper_lstm.tflite"
    if not path.is_file():
        pytest.skip(f"published model {path} not found (set JAXSLIDE_REFERENCE)")
    pytest.importorskip("tflite", reason="the `tflite` flatbuffer parser is not installed")
    from jaxslide.estimation.tflite_import import import_tflite_arrays
    return path, {k: np.asarray(v, np.float64) for k, v in import_tflite_arrays(path).items()}


def test_heads_layout_is_the_papers():
    """The fused heads assume the paper's architecture; the reference reads the same table."""
    assert {h: len(a) for h, a in HEADS.items()} == {h: len(w) for h, w in HEAD_WIDTHS.items()}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stream_equals_window_forward_at_every_step(seed):
    rng = np.random.default_rng(seed)
    arrays = random_arrays(rng)
    samples = sample_stream(rng, STREAM_STEPS)
    reference = lstm_forward(arrays, padded_windows(samples))
    stream = StreamingLSTM(arrays)
    out = run_stream(stream, samples)
    # The first 5 steps (window partly zeros) on their own, then the whole stream.
    assert relative_gap(out[:WINDOW - 1], reference[:WINDOW - 1]) <= STREAM_RTOL
    assert relative_gap(out, reference) <= STREAM_RTOL
    np.testing.assert_array_equal(stream.window, padded_windows(samples)[-1])


def test_reset_restarts_from_a_zero_window():
    rng = np.random.default_rng(3)
    arrays = random_arrays(rng)
    stream = StreamingLSTM(arrays)
    first = sample_stream(rng, 17)   # 17: the reset lands mid-cycle of the 6-slot ring
    run_stream(stream, first)
    stream.reset()
    np.testing.assert_array_equal(stream.window, np.zeros((WINDOW, CHANNELS)))
    second = sample_stream(rng, 500)
    assert relative_gap(run_stream(stream, second),
                        lstm_forward(arrays, padded_windows(second))) <= STREAM_RTOL
    # A fresh stream gives the same numbers as the reset one, bit for bit.
    fresh = StreamingLSTM(arrays)
    stream.reset()
    np.testing.assert_array_equal(run_stream(stream, second[:40]), run_stream(fresh, second[:40]))


def test_tolerance_tells_a_shifted_or_unpadded_window_apart():
    """The comparison can fail: off-by-one windows and a missing zero padding are caught."""
    rng = np.random.default_rng(4)
    arrays = random_arrays(rng)
    samples = sample_stream(rng, 300)
    out = run_stream(StreamingLSTM(arrays), samples)
    windows = padded_windows(samples)
    shifted = lstm_forward(arrays, windows[:-1])      # the window one sample behind
    assert relative_gap(out[1:], shifted) > 1e6 * STREAM_RTOL
    # Only the first five windows differ without padding: the 1..5-sample windows instead.
    short = np.stack([lstm_forward(arrays, samples[:k + 1]) for k in range(WINDOW - 1)])
    assert relative_gap(out[:WINDOW - 1], short) > 1e6 * STREAM_RTOL


def test_estimator_runs_the_stream_from_a_file_or_arrays(tmp_path):
    rng = np.random.default_rng(5)
    arrays = random_arrays(rng)
    path = tmp_path / "w.npz"
    np.savez(path, format=np.array("jaxslide-lstm-estimator"), version=np.array(1), **arrays)
    samples = sample_stream(rng, 200)
    reference = lstm_forward(arrays, padded_windows(samples))
    for source in (path, arrays):
        estimator = LSTMEstimator(source)
        out = run_stream(estimator, samples)
        assert relative_gap(out, reference) <= STREAM_RTOL
        np.testing.assert_array_equal(estimator.window, padded_windows(samples)[-1])
        estimator.reset()
        assert relative_gap(run_stream(estimator, samples[:30]), reference[:30]) <= STREAM_RTOL


def test_output_is_a_new_array_and_inputs_may_be_lists():
    rng = np.random.default_rng(6)
    stream = StreamingLSTM(random_arrays(rng))
    a = stream.update([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    b = stream.update(np.zeros(CHANNELS))
    assert a.shape == (3,) and a is not b and not np.shares_memory(a, b)
    first = a.copy()
    stream.update(np.ones(CHANNELS))
    np.testing.assert_array_equal(a, first)


def test_bad_weights_are_refused():
    rng = np.random.default_rng(7)
    arrays = random_arrays(rng)
    with pytest.raises(ValueError, match="lstm/recurrent_kernel"):
        StreamingLSTM({**arrays, "lstm/recurrent_kernel": np.zeros((12, 44))})
    with pytest.raises(ValueError, match="fy/dense_1"):
        StreamingLSTM({k: v for k, v in arrays.items() if k != "fy/dense_1/bias"})
    with pytest.raises(ValueError, match="not finite"):
        StreamingLSTM({**arrays, "mz/dense_0/bias": np.full(16, np.nan)})


def test_published_weights_stream_equals_window_forward(published_arrays):
    _, arrays = published_arrays
    rng = np.random.default_rng(8)
    samples = sample_stream(rng, STREAM_STEPS)
    reference = lstm_forward(arrays, padded_windows(samples))
    assert relative_gap(run_stream(StreamingLSTM(arrays), samples), reference) <= STREAM_RTOL


def test_published_stream_matches_litert(published_arrays):
    litert = pytest.importorskip("ai_edge_litert.interpreter",
                                 reason="the LiteRT interpreter (ai-edge-litert) is not installed")
    from jaxslide.estimation import lstm as jlstm
    from jaxslide.estimation.tflite_import import OUTPUT_TENSORS
    path, arrays = published_arrays
    interpreter = litert.Interpreter(model_path=str(path))
    interpreter.allocate_tensors()
    (inp,) = interpreter.get_input_details()
    index = {d["name"]: d["index"] for d in interpreter.get_output_details()}
    order = [index[OUTPUT_TENSORS[h]] for h in jlstm.OUTPUTS]
    rng = np.random.default_rng(9)
    # float32-representable samples, so both sides see the same input
    samples = sample_stream(rng, 120).astype(np.float32).astype(np.float64)
    out = run_stream(StreamingLSTM(arrays), samples)
    ref = np.empty_like(out)
    for k, window in enumerate(padded_windows(samples)):
        interpreter.set_tensor(inp["index"], window.astype(np.float32).reshape(1, 36))
        interpreter.invoke()
        ref[k] = [interpreter.get_tensor(i).reshape(()) for i in order]
    assert np.max(np.abs(out - ref) / np.maximum(np.abs(ref), 1.0)) <= LITERT_RTOL


def test_a_non_finite_sample_spoils_only_its_six_windows():
    """As with the window: the estimates whose window holds the NaN are NaN, and the stream
    recovers, exactly as the reference, once it has left the window."""
    rng = np.random.default_rng(10)
    arrays = random_arrays(rng)
    samples = sample_stream(rng, 60)
    samples[20, 3] = np.nan
    out = run_stream(StreamingLSTM(arrays), samples)
    spoiled = np.zeros(len(samples), bool)
    spoiled[20:20 + WINDOW] = True
    assert np.all(np.isnan(out[spoiled])) and np.all(np.isfinite(out[~spoiled]))
    reference = lstm_forward(arrays, padded_windows(samples))
    assert relative_gap(out[~spoiled], reference[~spoiled]) <= STREAM_RTOL
