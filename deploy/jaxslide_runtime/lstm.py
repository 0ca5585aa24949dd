"""The LSTM contact estimator on the robot: NumPy only (SPEC §8).

Reads the weights file that ``jaxslide estimator train`` or ``jaxslide estimator
import-tflite`` writes (``.npz``, Keras layout: see ``jaxslide/estimation/lstm.py``) and runs
the paper's network on the last 6 raw F/T samples:

    LSTM(12) over the window (gates i, f, c, o) → heads
    F_x: 22 tanh → 18 sigmoid → 24 relu → 1;  F_y: 26 sigmoid → 24 sigmoid → 1;
    M_z: 16 relu → 16 relu → 1;  estimate = output_scale · net(window / input_scale)

:class:`LSTMEstimator` keeps the window (zeros before the first sample, as the published
runtime) and is fed one offset-removed sample per 5 ms control period. It runs
:class:`StreamingLSTM`, which gives the numbers :func:`lstm_forward` gives on the window (to
a few ulp, ``tests/deploy/test_lstm_stream.py``) at a fraction of its cost; :func:`lstm_forward`
stays the reference.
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


#: The gates of the Keras layout (columns of the LSTM kernels, in this order).
GATES = ("i", "f", "c", "o")


def _check_arrays(arrays) -> dict[str, np.ndarray]:
    """The arrays as float64, each present, finite and of the shape the network needs."""
    out = {k: np.asarray(v, np.float64) for k, v in arrays.items()}
    expected = {"input_scale": (CHANNELS,), "output_scale": (len(HEADS),),
                "lstm/kernel": (CHANNELS, 4 * UNITS),
                "lstm/recurrent_kernel": (UNITS, 4 * UNITS), "lstm/bias": (4 * UNITS,)}
    for key, shape in expected.items():
        if key not in out or out[key].shape != shape:
            got = out[key].shape if key in out else "missing"
            raise ValueError(f"LSTM weights: {key} is {got}, expected shape {shape}")
    width = UNITS
    for head, activations in HEADS.items():
        for k in range(len(activations)):
            kernel, bias = out.get(f"{head}/dense_{k}/kernel"), out.get(f"{head}/dense_{k}/bias")
            if kernel is None or bias is None or kernel.ndim != 2 or kernel.shape[0] != width \
                    or bias.shape != kernel.shape[1:]:
                raise ValueError(f"LSTM weights: {head}/dense_{k} is missing or of the wrong "
                                 f"shape (its input has {width} units)")
            width = kernel.shape[1]
        if width != 1:
            raise ValueError(f"LSTM weights: head {head} ends in {width} units, expected 1")
        width = UNITS
    for key, value in out.items():
        if not np.all(np.isfinite(value)):
            raise ValueError(f"LSTM weights: {key} is not finite")
    return out


def _pack_heads(arrays: dict[str, np.ndarray]) -> list[tuple]:
    """The three heads as one chain of fused layers.

    Returns stages ``(W, squash, relu)``: W is (inputs + 1, outputs), its last row the biases
    (each stage's input vector ends in a constant 1), ``squash`` and ``relu`` the column slices
    that get tanh and max(·, 0) (or None); other columns are linear. Stage 0 holds every head's
    first layer side by side (all read h); stage k > 0 is block-diagonal, a head that is already
    finished passing its output through (identity). Each stage's columns are ordered
    tanh-type, relu, linear, so each activation is one NumPy call.

    A sigmoid is computed as σ(z) = ½ + ½ tanh(z / 2): its column (kernel and bias) is scaled by
    ½ (exact) so the stage's tanh gives t = tanh(z / 2), and the affine ½ + ½ t is folded into
    the layer that reads it (W ← ½ W, b ← b + ½ Σ_rows W). The last stage gives the outputs in
    HEADS order, scaled by ``output_scale``.
    """
    heads = list(HEADS)
    depth = max(len(a) for a in HEADS.values())
    kind_rank = {"tanh": 0, "sigmoid": 0, "relu": 1, "linear": 2}
    # Each head's current output: where it sits in the previous stage's columns, its width
    # and kind ("sigmoid": the stored value is t = tanh(z / 2)); stage 0 reads h.
    inputs = {head: (0, UNITS, "linear") for head in heads}
    n_in = UNITS
    stages = []
    for k in range(depth):
        last = k == depth - 1
        blocks = {}
        for head in heads:
            _, width, kind_in = inputs[head]
            if k < len(HEADS[head]):
                kernel = arrays[f"{head}/dense_{k}/kernel"]
                bias = arrays[f"{head}/dense_{k}/bias"]
                kind = HEADS[head][k] or "linear"
            else:
                kernel, bias, kind = np.eye(width), np.zeros(width), "linear"
            if kind_in == "sigmoid":
                kernel, bias = 0.5 * kernel, bias + 0.5 * kernel.sum(0)
            if kind == "sigmoid":
                kernel, bias = 0.5 * kernel, 0.5 * bias
            if last:
                scale = arrays["output_scale"][heads.index(head)]
                kernel, bias = kernel * scale, bias * scale
            blocks[head] = (kernel, bias, kind)
        order = heads if last else sorted(heads, key=lambda h: kind_rank[blocks[h][2]])
        n_out = sum(blocks[h][0].shape[1] for h in heads)
        W = np.zeros((n_in + 1, n_out))
        spans = {"squash": [n_out, 0], "relu": [n_out, 0]}
        col, outputs = 0, {}
        for head in order:
            kernel, bias, kind = blocks[head]
            row, w = inputs[head][0], kernel.shape[1]
            W[row:row + kernel.shape[0], col:col + w] = kernel
            W[n_in, col:col + w] = bias
            span = {"tanh": "squash", "sigmoid": "squash", "relu": "relu"}.get(kind)
            if span is not None:
                lo, hi = spans[span]
                spans[span] = [min(lo, col), max(hi, col + w)]
            outputs[head] = (col, w, kind)
            col += w
        stages.append((W, *(slice(lo, hi) if hi > lo else None
                             for lo, hi in (spans["squash"], spans["relu"]))))
        inputs, n_in = outputs, n_out
    return stages


class StreamingLSTM:
    """The window LSTM run as a stream: ``update(sample (6,)) -> (3,)`` in ~20 small NumPy calls.

    Each control period the estimate is the LSTM over the last 6 samples from a zero state.
    Those windows overlap, so the 6 chains in flight at any time (started 0 … 5 samples ago)
    all read the same newest sample: they are kept as one batch, advanced together by one
    matmul per sample; the chain started 5 samples ago has then read its 6 samples and goes
    through the heads, and its slot is zeroed to start the next chain. Before the first sample
    the chains hold the states of a window of zeros, as the published runtime's zero-filled
    window.

    The arithmetic of :func:`lstm_forward`, rearranged (so equal to a few ulp, not bit for
    bit): the step is one product [R; b; K / input_scale]ᵀ [h; 1; x] for the 6 chains at once
    (bias and input projection inside the matmul), the gates reordered (i, f, o, c) with
    σ(z) = ½ + ½ tanh(z / 2), so one tanh covers all four (the i, f, o rows pre-scaled by ½,
    which is exact), and the heads fused (:func:`_pack_heads`). The batch is stored transposed,
    (units, chains), so that every gate block is contiguous: NumPy's per-call cost on a strided
    view is about three times that on a contiguous block. Buffers are preallocated and written
    with ``out=``; the returned (3,) array is new each call.
    """

    def __init__(self, arrays):
        a = _check_arrays(arrays)
        self.arrays = a
        u = UNITS
        cols = {g: slice(j * u, (j + 1) * u) for j, g in enumerate(GATES)}
        order = ("i", "f", "o", "c")
        gate_scale = np.concatenate([np.full(u, 1.0 if g == "c" else 0.5) for g in order])

        def gates(m):
            return np.concatenate([m[..., cols[g]] for g in order], -1) * gate_scale

        # Operand rows: h (12), the constant 1 (bias), x (6); one column per chain.
        self._lstm_w = np.ascontiguousarray(np.concatenate([
            gates(a["lstm/recurrent_kernel"]), gates(a["lstm/bias"])[None],
            gates(a["lstm/kernel"]) / a["input_scale"][:, None]]).T)   # (48, 19)
        self._operand = np.zeros((u + 1 + CHANNELS, WINDOW))
        self._operand[u] = 1.0
        self._z = np.zeros((4 * u, WINDOW))
        self._cell = np.zeros((u, WINDOW))
        self._samples = np.zeros((WINDOW, CHANNELS))  # ring of the raw samples (the window)
        z = self._z
        self._sigmoids, self._i, self._f, self._o, self._g = (
            z[:3 * u], z[:u], z[u:2 * u], z[2 * u:3 * u], z[3 * u:])
        # Constants as arrays of the operands' shapes: a Python scalar costs a conversion
        # per call, about half the cost of the operation itself at these sizes.
        self._half = np.full(self._sigmoids.shape, 0.5)
        self._h = self._operand[:u]
        self._x = self._operand[u + 1:]
        # Per ring slot: where the sample goes, it as a column, the chain's [h; 1], h and c.
        self._slots = [(self._samples[r], self._samples[r][:, None], self._operand[:u + 1, r],
                        self._operand[:u, r], self._cell[:, r]) for r in range(WINDOW)]
        self._stages = []
        for W, squash, relu in _pack_heads(a):
            buf = np.zeros(W.shape[1] + 1)
            buf[-1] = 1.0
            self._stages.append((W, buf, buf[:-1],
                                 None if squash is None else buf[squash],
                                 None if relu is None else buf[relu],
                                 None if relu is None else np.zeros(relu.stop - relu.start)))
        self._head_stages, self._head_out = self._stages[:-1], self._stages[-1][0]
        # The chains of a window of zeros: 5 zero samples fed from a zero state.
        self._next = 0
        for _ in range(WINDOW - 1):
            self.update(np.zeros(CHANNELS))
        self._initial = (self._h.copy(), self._cell.copy(), self._next)
        self._samples[:] = 0.0

    @property
    def window(self) -> np.ndarray:
        """(6, 6) the raw samples the last estimate saw, oldest first (zeros before the first)."""
        return np.roll(self._samples, -self._next, axis=0)

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "LSTMEstimator":
        """An estimator from already-checked weights (an export bundle's)."""
        self = cls.__new__(cls)
        self.arrays = {k: np.asarray(v, np.float64) for k, v in arrays.items()}
        self.window = np.zeros((WINDOW, CHANNELS))
        return self

    def reset(self) -> None:
        """Forget every sample: the next update sees a window of zeros and its sample."""
        h, c, slot = self._initial
        self._h[:] = h
        self._cell[:] = c
        self._next = slot
        self._samples[:] = 0.0

    def update(self, raw) -> np.ndarray:
        """Feed one offset-removed sample (6,) [N, N·m]; the (3,) estimate over the window."""
        e = self._next
        sample, column, y, h_slot, c_slot = self._slots[e]
        sample[:] = raw
        self._x[...] = column
        z = self._z
        np.dot(self._lstm_w, self._operand, out=z)
        np.tanh(z, out=z)
        s, half = self._sigmoids, self._half
        np.multiply(s, half, out=s)
        np.add(s, half, out=s)
        c, h, i = self._cell, self._h, self._i
        np.multiply(c, self._f, out=c)
        np.multiply(i, self._g, out=i)
        np.add(c, i, out=c)
        np.tanh(c, out=h)
        np.multiply(h, self._o, out=h)
        # The chain in slot e has now read 6 samples: through the heads, then restart it.
        self._next = e + 1 if e < WINDOW - 1 else 0
        for W, buf, values, squash, relu, zero in self._head_stages:
            np.dot(y, W, out=values)
            if squash is not None:
                np.tanh(squash, out=squash)
            if relu is not None:
                np.maximum(relu, zero, out=relu)
            y = buf
        out = np.dot(y, self._head_out)
        h_slot.fill(0.0)
        c_slot.fill(0.0)
        return out


class LSTMEstimator:
    """Stateful 200 Hz estimator: ``update(raw (6,)) -> (3,)`` estimate (:class:`StreamingLSTM`).

    source: a weights file (``.npz``, :func:`load_lstm_arrays`) or its arrays (a mapping, e.g.
    a bundle's ``lstm``).
    """

    def __init__(self, source):
        arrays = source if isinstance(source, dict) else load_lstm_arrays(source)
        self._stream = StreamingLSTM(arrays)
        self.arrays = self._stream.arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "LSTMEstimator":
        """The estimator of weights already in memory (a bundle's ``lstm``), checked."""
        return cls(dict(arrays))

    @property
    def window(self) -> np.ndarray:
        """(6, 6) the raw samples of the last estimate, oldest first."""
        return self._stream.window

    def reset(self) -> None:
        self._stream.reset()

    def update(self, raw) -> np.ndarray:
        return self._stream.update(raw)
