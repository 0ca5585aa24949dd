"""The imported LSTM (Flax) against the LiteRT interpreter running the published file.

Tolerance: |ours − litert| ≤ RELATIVE_TOLERANCE · max(|litert|, 1). The outputs are forces
[N] and a moment [N·m]; below 1 N (or N·m) the bound becomes absolute (1e-4 N), since a
relative bound on a value near 0 would ask float32 for more than it has: both sides run the
same float32 maths in a different order (XNNPACK fuses and reorders the dot products), and
the measured gap is about 2e-5 of max(|F|, 1).
"""

import struct
from pathlib import Path

import jax
import numpy as np
import pytest

tflite = pytest.importorskip("tflite", reason="the `tflite` flatbuffer parser is not installed")
litert = pytest.importorskip("ai_edge_litert.interpreter",
                             reason="the LiteRT interpreter (ai-edge-litert) is not installed")

from conftest import reference_dir  # noqa: E402
from jaxslide.estimation import lstm, tflite_import  # noqa: E402

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_tflite_import")

RELATIVE_TOLERANCE = 1e-4
#: README values for an all-zero window, and how many digits it gives.
ZERO_WINDOW_OUTPUT = (0.14901, 0.38629, -0.02719)
ZERO_WINDOW_TOLERANCE = 1e-5
FILE_NAME = "qolo_bumper_lstm.tflite"


@pytest.fixture(scope="module")
def tflite_path():
    path = reference_dir() / FILE_NAME
    if not path.is_file():
        pytest.skip(f"published model {path} not found (set JAXSLIDE_REFERENCE to the "
                    "reference folder)")
    return path


@pytest.fixture(scope="module")
def weights(tflite_path):
    return tflite_import.import_tflite(tflite_path)


@pytest.fixture(scope="module")
def litert_predict(tflite_path):
    interpreter = litert.Interpreter(model_path=str(tflite_path))
    interpreter.allocate_tensors()
    (inp,) = interpreter.get_input_details()
    assert tuple(inp["shape"]) == (1, 36)
    outputs = {d["name"]: d["index"] for d in interpreter.get_output_details()}
    order = [outputs[tflite_import.OUTPUT_TENSORS[h]] for h in lstm.OUTPUTS]

    def run(windows):
        windows = np.asarray(windows, np.float32).reshape(-1, 36)
        out = np.empty((len(windows), 3), np.float32)
        for n, w in enumerate(windows):
            interpreter.set_tensor(inp["index"], w[None])
            interpreter.invoke()
            out[n] = [interpreter.get_tensor(k).reshape(()) for k in order]
        return out
    return run


predict = jax.jit(lstm.predict)


def realistic_wrenches(rng, n):
    """(n, 6) raw samples like a bumper contact: F_x ∈ [-50, 300] N, F_y ±150 N,
    M_z ±30 N·m; F_z, M_x, M_y small."""
    w = np.zeros((n, 6))
    w[:, 0] = rng.uniform(-50, 300, n)
    w[:, 1] = rng.uniform(-150, 150, n)
    w[:, 2] = rng.uniform(-20, 20, n)
    w[:, 3:5] = rng.uniform(-5, 5, (n, 2))
    w[:, 5] = rng.uniform(-30, 30, n)
    return w


def make_windows(seed=0):
    """≥ 1,000 (6, 6) windows, oldest sample first: (name, windows) groups."""
    rng = np.random.default_rng(seed)
    scale_pairs = {"unit normal": (1, 1), "x10": (10, 10), "x100 N, x10 N·m": (100, 10)}
    groups = {}
    for name, (force, moment) in scale_pairs.items():
        scale = np.array([force] * 3 + [moment] * 3, float)
        groups[name] = rng.normal(size=(200, 6, 6)) * scale
    groups["zeros"] = np.zeros((1, 6, 6))
    groups["constant push"] = np.repeat(realistic_wrenches(rng, 100)[:, None], 6, 1)
    ramp = np.linspace(0, 1, 6)[None, :, None]
    groups["ramp"] = np.concatenate([ramp * realistic_wrenches(rng, 50)[:, None],
                                     ramp[:, ::-1] * realistic_wrenches(rng, 50)[:, None]])
    impulses = np.zeros((6, 20, 6, 6))
    for k in range(6):
        impulses[k, :, k] = realistic_wrenches(rng, 20)
    groups["impulse"] = impulses.reshape(-1, 6, 6)
    # A contact that builds up: a realistic wrench with per-sample drift and sensor noise.
    start = realistic_wrenches(rng, 300)
    drift = realistic_wrenches(rng, 300) * 0.05
    noise = rng.normal(size=(300, 6, 6)) * np.array([1, 1, 1, 0.1, 0.1, 0.1])
    groups["realistic"] = start[:, None] + np.arange(6)[None, :, None] * drift[:, None] + noise
    return {k: v.astype(np.float32) for k, v in groups.items()}


def parity_error(ours, reference):
    """max over samples of |ours − reference| / max(|reference|, 1), per output."""
    return np.max(np.abs(ours - reference) / np.maximum(np.abs(reference), 1.0), axis=0)


def test_import_shapes_and_scales(weights):
    arrays = lstm.to_arrays(weights)
    assert set(arrays) == set(lstm.weight_shapes())
    np.testing.assert_array_equal(arrays["input_scale"], 1.0)
    np.testing.assert_array_equal(arrays["output_scale"], 1.0)
    assert all(v.dtype == np.float32 for v in arrays.values())


def test_zero_window_matches_readme(weights, litert_predict):
    zero = np.zeros((1, 36), np.float32)
    np.testing.assert_allclose(litert_predict(zero)[0], ZERO_WINDOW_OUTPUT,
                               atol=ZERO_WINDOW_TOLERANCE)
    np.testing.assert_allclose(np.asarray(predict(weights, zero))[0], ZERO_WINDOW_OUTPUT,
                               atol=ZERO_WINDOW_TOLERANCE)


def test_parity_with_litert(weights, litert_predict):
    groups = make_windows()
    total = sum(len(v) for v in groups.values())
    assert total >= 1000
    windows = np.concatenate(list(groups.values()))  # one batch: one compilation
    ours = np.asarray(predict(weights, windows))
    assert ours.dtype == np.float32
    reference = litert_predict(windows)
    start = 0
    for name, group in groups.items():
        err = parity_error(ours[start:start + len(group)], reference[start:start + len(group)])
        assert np.all(err <= RELATIVE_TOLERANCE), (name, err)
        start += len(group)
    # The flattened [..., 36] input of the published model gives the same numbers.
    np.testing.assert_array_equal(np.asarray(predict(weights, windows.reshape(-1, 36))), ours)


def test_parity_check_can_fail(weights, litert_predict):
    """Swapping the input and forget gates of the imported weights breaks the parity."""
    arrays = lstm.to_arrays(weights)
    u = lstm.UNITS
    for key in ("lstm/kernel", "lstm/recurrent_kernel", "lstm/bias"):
        a = arrays[key].copy()
        a[..., :u], a[..., u:2 * u] = arrays[key][..., u:2 * u], arrays[key][..., :u]
        arrays[key] = a
    swapped = lstm.from_arrays(arrays)
    windows = make_windows()["realistic"]
    err = parity_error(np.asarray(predict(swapped, windows)), litert_predict(windows))
    assert np.max(err) > 100 * RELATIVE_TOLERANCE


def test_weights_file_round_trip(weights, tflite_path, tmp_path):
    out = tflite_import.import_tflite_to_file(tflite_path, tmp_path / "lstm.npz")
    loaded = lstm.load_weights(out)
    assert lstm.weights_source(out) == (f"tflite:{FILE_NAME} "
                                        f"sha256:{tflite_import.PUBLISHED_SHA256}")
    windows = make_windows()["realistic"]
    np.testing.assert_array_equal(np.asarray(predict(loaded, windows)),
                                  np.asarray(predict(weights, windows)))


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.tflite"):
        tflite_import.import_tflite(tmp_path / "nothing.tflite")


def test_not_a_flatbuffer(tmp_path):
    path = tmp_path / "garbage.tflite"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ValueError, match="garbage.tflite: not a TensorFlow Lite flatbuffer"):
        tflite_import.import_tflite(path)


@pytest.mark.parametrize("keep", [0.5, 0.99])
def test_truncated_file(tflite_path, tmp_path, keep):
    data = tflite_path.read_bytes()
    path = tmp_path / "truncated.tflite"
    path.write_bytes(data[:int(len(data) * keep)])
    with pytest.raises(ValueError, match="truncated.tflite: damaged TensorFlow Lite"):
        tflite_import.import_tflite(path)


def _patched(tflite_path, tmp_path, old: bytes, new: bytes) -> Path:
    data = tflite_path.read_bytes()
    assert data.count(old) == 1 and len(old) == len(new)
    path = tmp_path / "patched.tflite"
    path.write_bytes(data.replace(old, new))
    return path


def _string(s: bytes) -> bytes:  # a flatbuffer string: length, bytes, NUL
    return struct.pack("<I", len(s)) + s + b"\0"


def test_corrupted_weights_warn_on_sha256(tflite_path, tmp_path, litert_predict):
    """A damaged weight still parses: the sha256 check is what tells (a warning), and the
    parity is gone."""
    kernel = tflite_import.import_tflite_arrays(tflite_path)["lstm/kernel"]
    first = kernel.T[0, :2].astype("<f4").tobytes()  # MatMul[0, 0:2] as stored
    path = _patched(tflite_path, tmp_path, first, first[4:] + first[:4])
    with pytest.warns(UserWarning, match="sha256"):
        damaged = tflite_import.import_tflite(path)
    windows = make_windows()["realistic"]
    err = parity_error(np.asarray(predict(damaged, windows)), litert_predict(windows))
    assert np.max(err) > 100 * RELATIVE_TOLERANCE


def test_missing_lstm_tensor(tflite_path, tmp_path):
    path = _patched(tflite_path, tmp_path, _string(b"MatMul_1"), _string(b"MatMul_X"))
    with pytest.warns(UserWarning, match="sha256"), \
            pytest.raises(ValueError, match="patched.tflite: no LSTM tensor 'MatMul_1'"):
        tflite_import.import_tflite(path)


def test_missing_output(tflite_path, tmp_path):
    path = _patched(tflite_path, tmp_path, _string(b"Identity_2"), _string(b"Identity_X"))
    with pytest.warns(UserWarning, match="sha256"), \
            pytest.raises(ValueError, match="no output tensor 'Identity_2' \\(head mz\\)"):
        tflite_import.import_tflite(path)


def test_wrong_activation(tflite_path, tmp_path):
    """Turn every TANH op of the file into LOGISTIC (the opcode table holds each op type
    once): F_x's first layer no longer matches the paper."""
    from tflite.BuiltinOperator import BuiltinOperator

    data = bytearray(tflite_path.read_bytes())
    model = tflite.Model.GetRootAsModel(data, 0)
    for i in range(model.OperatorCodesLength()):
        code = model.OperatorCodes(i)
        if max(code.BuiltinCode(), code.DeprecatedBuiltinCode()) == BuiltinOperator.TANH:
            tab = code._tab
            data[tab.Pos + tab.Offset(4)] = BuiltinOperator.LOGISTIC  # deprecated int8 code
            if tab.Offset(10):
                struct.pack_into("<i", data, tab.Pos + tab.Offset(10), BuiltinOperator.LOGISTIC)
    path = tmp_path / "logistic.tflite"
    path.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match="sha256"), \
            pytest.raises(ValueError, match=r"head fx has layers .*\(22, 'sigmoid'\)"):
        tflite_import.import_tflite(path)


def test_wrong_architecture(tflite_path, monkeypatch):
    heads = dict(lstm.HEADS, fy=((26, "sigmoid"), (1, None)))
    monkeypatch.setattr(tflite_import.lstm, "HEADS", heads)
    with pytest.raises(ValueError, match="head fy has layers"):
        tflite_import.import_tflite_arrays(tflite_path)


def test_graph_summary(tflite_path):
    main = tflite_import.graph_summary(tflite_path)["main"]
    assert main.count("FULLY_CONNECTED") == 10 and main.count("WHILE") == 1
