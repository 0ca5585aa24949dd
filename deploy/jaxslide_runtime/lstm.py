"""The LSTM contact estimator on the robot: NumPy only (SPEC §8).

Reads the weights file that ``jaxslide estimator train`` or ``jaxslide estimator
import-tflite`` writes (``.npz``, Keras layout: see ``jaxslide/estimation/lstm.py``) and runs
the paper's network on the last 6 raw F/T samples:

    LSTM(12) over the window (gates i, f, c, o) → heads
    F_x: 22 tanh → 18 sigmoid → 24 relu → 1;  F_y: 26 sigmoid → 24 sigmoid → 1;
    M_z: 16 relu → 16 relu → 1;  estimate = output_scale · net(window / input_scale)

:class:`LSTMEstimator` keeps the window (zeros before the first sample, as the published
runtime) and is fed one offset-removed sample per 5 ms control period.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

WINDOW = 6
CHANNELS = 6
UNITS = 12
FORMAT = "jaxslide-lstm-estimator"
VERSION = 1
HEADS = {
    "fx": ("tanh", "sigmoid", "relu", None),
    "fy": ("sigmoid", "sigmoid", None),
    "mz": ("relu", "relu", None),
}


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # overflow-free logistic


_ACTIVATIONS = {"tanh": np.tanh, "sigmoid": _sigmoid, "relu": lambda x: np.maximum(x, 0.0),
                None: lambda x: x}


def load_lstm_arrays(path) -> dict[str, np.ndarray]:
    """The arrays of a weights file, checked for format, version and finiteness (float64)."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    if str(arrays.get("format", "")) != FORMAT or int(arrays.get("version", -1)) != VERSION:
        raise ValueError(f"{path}: not a {FORMAT} version {VERSION} file")
    out = {}
    for key, value in arrays.items():
        if key in ("format", "version", "source"):
            continue
        value = np.asarray(value, np.float64)
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{path}: {key} is not finite")
        out[key] = value
    return out


def lstm_forward(arrays: dict[str, np.ndarray], window: np.ndarray) -> np.ndarray:
    """(..., 6, 6) raw windows, oldest first → (..., 3) (F_x, F_y, M_z) [N, N, N·m]."""
    x = np.asarray(window, np.float64) / arrays["input_scale"]
    batch = x.shape[:-2]
    h = np.zeros(batch + (UNITS,))
    c = np.zeros(batch + (UNITS,))
    for k in range(x.shape[-2]):
        z = x[..., k, :] @ arrays["lstm/kernel"] + h @ arrays["lstm/recurrent_kernel"] \
            + arrays["lstm/bias"]
        i, f, g, o = (z[..., j * UNITS:(j + 1) * UNITS] for j in range(4))
        c = _sigmoid(f) * c + _sigmoid(i) * np.tanh(g)
        h = _sigmoid(o) * np.tanh(c)
    outputs = []
    for head, activations in HEADS.items():
        y = h
        for k, activation in enumerate(activations):
            y = _ACTIVATIONS[activation](y @ arrays[f"{head}/dense_{k}/kernel"]
                                         + arrays[f"{head}/dense_{k}/bias"])
        outputs.append(y[..., 0])
    return np.stack(outputs, -1) * arrays["output_scale"]


class LSTMEstimator:
    """Stateful 200 Hz estimator: ``update(raw (6,)) -> (3,)`` estimate."""

    def __init__(self, path):
        self.arrays = load_lstm_arrays(path)
        self.window = np.zeros((WINDOW, CHANNELS))

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "LSTMEstimator":
        """An estimator from already-checked weights (an export bundle's)."""
        self = cls.__new__(cls)
        self.arrays = {k: np.asarray(v, np.float64) for k, v in arrays.items()}
        self.window = np.zeros((WINDOW, CHANNELS))
        return self

    def reset(self) -> None:
        self.window[:] = 0.0

    def update(self, raw) -> np.ndarray:
        self.window[:-1] = self.window[1:]
        self.window[-1] = raw
        return lstm_forward(self.arrays, self.window)
