"""The paper's LSTM contact estimator in Flax (SPEC §8) and its weights file.

Architecture (the paper's training notebook): the last 6 raw F/T samples (F_x, F_y, F_z,
M_x, M_y, M_z; offset removed; 200 Hz; oldest first) go through ``LSTM(12, tanh, sigmoid
recurrent)``; the final hidden state feeds three heads

- F_x: Dense 22 tanh → Dense 18 sigmoid → Dense 24 relu → Dense 1
- F_y: Dense 26 sigmoid → Dense 24 sigmoid → Dense 1
- M_z: Dense 16 relu → Dense 16 relu → Dense 1

Our one addition is a fixed per-channel scaling around the network,
``estimate = output_scale · net(window / input_scale)``, which keeps the tanh and sigmoid
units of a freshly trained model out of saturation at forces of hundreds of newtons. The
published model was trained on raw units: imported, both scales are 1 and the function is
exactly the published one.

Three interfaces: :func:`predict` on windows ``(..., 6, 6)`` or flattened ``(..., 36)`` (the
published model's ``[1, 36]`` input), and :func:`push_sample` + :func:`predict` as a step
function whose state is the window, carried through a simulation ``lax.scan`` exactly as the
robot runtime fills its buffer (zeros before the first sample); and their fused forms
:func:`predict_fused` and :func:`lstm_step_fused` (what the simulation runs), the same
function up to float rounding at about half the cost (see :func:`predict_fused`).

Weights file (``.npz``, :func:`save_weights` / :func:`load_weights`), in the Keras layout
that the paper's notebook produced, so that a lab can map its own model onto it:

==============================  ==========  ================================================
key                             shape       meaning
==============================  ==========  ================================================
``format``                      ()          ``"jaxslide-lstm-estimator"``
``version``                     ()          1
``source``                      ()          where the weights come from (free text)
``input_scale``                 (6,)        divides the raw window per channel [N, N·m]
``output_scale``                (3,)        multiplies (F_x, F_y, M_z) [N, N, N·m]
``lstm/kernel``                 (6, 48)     input kernel, gates i, f, c, o (12 units each)
``lstm/recurrent_kernel``       (12, 48)    recurrent kernel, same gate order
``lstm/bias``                   (48,)       bias, same gate order
``<head>/dense_<k>/kernel``     (in, out)   head ``fx``, ``fy`` or ``mz``, layer k
``<head>/dense_<k>/bias``       (out,)
==============================  ==========  ================================================
"""

from __future__ import annotations

import math
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.pytree import pytree_dataclass
from jaxslide.validate import read_npz

#: Samples per window and channels per sample (the published model's [1, 36] input).
WINDOW = 6
CHANNELS = 6
UNITS = 12
GATES = ("i", "f", "c", "o")  # Keras order; Flax names them i, f, g, o
_FLAX_GATE = {"i": "i", "f": "f", "c": "g", "o": "o"}
#: Head layers as (features, activation); the last layer of each head is linear.
HEADS = {
    "fx": ((22, "tanh"), (18, "sigmoid"), (24, "relu"), (1, None)),
    "fy": ((26, "sigmoid"), (24, "sigmoid"), (1, None)),
    "mz": ((16, "relu"), (16, "relu"), (1, None)),
}
OUTPUTS = ("fx", "fy", "mz")
FORMAT = "jaxslide-lstm-estimator"
VERSION = 1
_ACTIVATIONS = {"tanh": jnp.tanh, "sigmoid": jax.nn.sigmoid, "relu": jax.nn.relu, None: None}


class BumperLSTM(nn.Module):
    """LSTM(12) over the window, then the three heads. (..., 6, 6) → (..., 3)."""

    units: int = UNITS

    @nn.compact
    def __call__(self, window):
        cell = nn.LSTMCell(self.units, name="lstm")
        batch = window.shape[:-2]
        carry = (jnp.zeros(batch + (self.units,), window.dtype),) * 2
        for k in range(window.shape[-2]):  # 6 steps, unrolled: no loop overhead on the robot
            carry, hidden = cell(carry, window[..., k, :])
        outputs = []
        for head in OUTPUTS:
            x = hidden
            for k, (features, activation) in enumerate(HEADS[head]):
                x = nn.Dense(features, name=f"{head}_{k}")(x)
                if _ACTIVATIONS[activation] is not None:
                    x = _ACTIVATIONS[activation](x)
            outputs.append(x[..., 0])
        return jnp.stack(outputs, -1)


MODEL = BumperLSTM()


@pytree_dataclass
class LSTMWeights:
    """Parameters of the estimator; every field is a leaf (gradients reach all of them).

    params: Flax parameter tree of :class:`BumperLSTM` (float32)
    input_scale: (6,) raw-window scale per channel [N, N·m]
    output_scale: (3,) output scale (F_x, F_y, M_z) [N, N, N·m]
    """

    params: dict
    input_scale: jnp.ndarray
    output_scale: jnp.ndarray


def init_weights(key, input_scale=None, output_scale=None) -> LSTMWeights:
    """Fresh weights (Flax initialisers; the forget-gate bias starts at 1 as in Keras)."""
    # One compiled initialiser (op by op, Flax's init compiles each of its ~100 operations).
    params = jax.jit(MODEL.init)(key, jnp.zeros((1, WINDOW, CHANNELS), jnp.float32))["params"]
    params = jax.tree_util.tree_map(lambda x: x, params)  # plain nested dicts
    params["lstm"]["hf"]["bias"] = params["lstm"]["hf"]["bias"] + 1.0
    return LSTMWeights(
        params=params,
        input_scale=jnp.ones(CHANNELS, jnp.float32) if input_scale is None
        else jnp.asarray(input_scale, jnp.float32),
        output_scale=jnp.ones(3, jnp.float32) if output_scale is None
        else jnp.asarray(output_scale, jnp.float32))


def predict(weights: LSTMWeights, window) -> jnp.ndarray:
    """Estimated (F_x, F_y, M_z) in S [N, N, N·m], shape (..., 3).

    window: (..., 6, 6) the last 6 raw samples, oldest first, or the flattened (..., 36).
    """
    x = _as_window(window) / weights.input_scale
    return MODEL.apply({"params": weights.params}, x) * weights.output_scale


def _as_window(window) -> jnp.ndarray:
    """(..., 6, 6) windows from (..., 6, 6) or the flattened (..., 36); a clear error else."""
    window = jnp.asarray(window)
    if window.shape[-1] == WINDOW * CHANNELS:
        window = window.reshape(window.shape[:-1] + (WINDOW, CHANNELS))
    if window.shape[-2:] != (WINDOW, CHANNELS):
        raise ValueError(f"window: expected shape (..., {WINDOW}, {CHANNELS}) or "
                         f"(..., {WINDOW * CHANNELS}), got {window.shape}")
    return window


def empty_window(dtype=jnp.float32) -> jnp.ndarray:
    """(6, 6) window before the first sample: zeros, as the published runtime starts."""
    return jnp.zeros((WINDOW, CHANNELS), dtype)


def push_sample(window, raw) -> jnp.ndarray:
    """Drop the oldest sample, append raw (6,): (6, 6) → (6, 6)."""
    return jnp.concatenate([window[1:], jnp.asarray(raw, window.dtype)[None]], 0)


def lstm_step(weights: LSTMWeights, window, raw):
    """One estimator period: (window (6, 6), raw (6,)) → (new window, estimate (3,))."""
    window = push_sample(window, raw)
    return window, predict(weights, window)


# ---------------------------------------------------------------------------------------
# Fused forward (the simulation's estimator stage)


def fused_cell(params) -> tuple:
    """The LSTM cell's eight Flax dense layers as one input kernel (6, 48), one recurrent
    kernel (12, 48) and one bias (48,), gates i, f, g, o (the file's Keras layout)."""
    cell = params["lstm"]
    gates = [_FLAX_GATE[g] for g in GATES]
    return (jnp.concatenate([cell["i" + g]["kernel"] for g in gates], 1),
            jnp.concatenate([cell["h" + g]["kernel"] for g in gates], 1),
            jnp.concatenate([cell["h" + g]["bias"] for g in gates], 0))


def _project(weights: LSTMWeights, samples) -> jnp.ndarray:
    """Input projections (..., 48) of raw samples (..., 6): (x / input_scale) @ W_in + b
    (for a window (..., 6, 6), all six samples in one matmul)."""
    kernel, _, bias = fused_cell(weights.params)
    return (samples / weights.input_scale) @ kernel + bias


def _column_activation(activations):
    """Per-column constants that apply mixed activations (names of :data:`HEADS`, one per
    column) in one pass over a row: y = tanh(z · inner) · outer + offset, where relu or
    linear columns select max(z, 0) or z instead. sigmoid(z) = tanh(z / 2) / 2 + 1 / 2: one
    vectorised tanh over all columns, where per-slice activations would each loop over a
    row piece of 12 to 26 columns (XLA:CPU vectorises rows, not such pieces)."""
    table = {"tanh": (1.0, 1.0, 0.0), "sigmoid": (0.5, 0.5, 0.5), "relu": (0.0, 0.0, 0.0),
             None: (0.0, 0.0, 0.0)}
    inner, outer, offset = (np.array(c) for c in zip(*(table[a] for a in activations)))
    relu = np.array([a == "relu" for a in activations])
    linear = np.array([a is None for a in activations])
    return inner, outer, offset, relu, linear


def _activate(z, columns):
    """The activations of :func:`_column_activation` on z (..., columns)."""
    inner, outer, offset, relu, linear = columns
    y = jnp.tanh(z * inner.astype(z.dtype)) * outer.astype(z.dtype) + offset.astype(z.dtype)
    if relu.any():
        y = jnp.where(relu, jax.nn.relu(z), y)
    if linear.any():
        y = jnp.where(linear, z, y)
    return y


#: The cell's gate columns i, f, g, o: sigmoid, sigmoid, tanh, sigmoid.
_GATE_COLUMNS = _column_activation(("sigmoid",) * 2 * UNITS + ("tanh",) * UNITS
                                   + ("sigmoid",) * UNITS)


def _cell(z, c=None):
    """One LSTM step from the gate pre-activations z (..., 48) = x W_in + h W_h + b and the
    cell state c (..., 12) (None: the window's first step, c = 0): (new c, new h)."""
    a = _activate(z, _GATE_COLUMNS)
    i, f, g, o = (a[..., k * UNITS:(k + 1) * UNITS] for k in range(4))
    c = i * g if c is None else f * c + i * g
    return c, o * jnp.tanh(c)


def _head_levels():
    """The heads as levels of one wide layer each: level 0 is every head's first layer (one
    input, the hidden state: the kernels side by side); level k > 0 the k-th layers of the
    heads that have one, as a block-diagonal kernel on the previous level's output columns
    (a head that has ended keeps its output column there). Per level: (head, layer, rows,
    columns) blocks, the level's output width and its columns' activations; and where each
    head's output is: (level, column)."""
    levels, rows, ends = [], {}, {}
    for k in range(max(len(layers) for layers in HEADS.values())):
        blocks, acts, width = [], [], 0
        for head in OUTPUTS:
            layers = HEADS[head]
            if k >= len(layers):
                continue
            features, activation = layers[k]
            r = (0, UNITS) if k == 0 else rows[head]
            blocks.append((head, k, r, (width, width + features)))
            rows[head] = (width, width + features)
            if k == len(layers) - 1:
                ends[head] = (k, width)
            width += features
            acts += [activation] * features
        levels.append((blocks, width, _column_activation(acts)))
    return levels, ends


_HEAD_LEVELS, _HEAD_ENDS = _head_levels()


def _heads(params, hidden) -> jnp.ndarray:
    """The three heads on the final hidden state (..., 12) → (..., 3), one matmul per level
    of :func:`_head_levels` (4 instead of 10; the zero blocks add exact zeros)."""
    x, outputs = hidden, []
    for blocks, width, columns in _HEAD_LEVELS:
        kernel = jnp.zeros((x.shape[-1], width), params[blocks[0][0] + "_0"]["kernel"].dtype)
        bias = []
        for head, k, (r0, r1), (c0, c1) in blocks:
            kernel = kernel.at[r0:r1, c0:c1].set(params[f"{head}_{k}"]["kernel"])
            bias.append(params[f"{head}_{k}"]["bias"])
        x = _activate(x @ kernel + jnp.concatenate(bias), columns)
        outputs.append(x)
    return jnp.stack([outputs[level][..., column] for level, column in
                      (_HEAD_ENDS[head] for head in OUTPUTS)], -1)


def predict_fused(weights: LSTMWeights, window) -> jnp.ndarray:
    """:func:`predict` on windows (..., 6, 6) up to float rounding, in fewer and wider
    operations: the six samples' input projections in one matmul, the four gates in one
    (12, 48) matmul, no recurrent matmul in the first step (h = c = 0), the heads in one
    matmul per level (:func:`_heads`), and each matmul's activations in one pass over its
    output row with the sigmoids as tanh(x / 2) / 2 + 1 / 2 (:func:`_column_activation`).

    window: (..., 6, 6) the last 6 raw samples, oldest first, or the flattened (..., 36).
    """
    z = _project(weights, _as_window(window))
    _, recurrent, _ = fused_cell(weights.params)
    c, h = _cell(z[..., 0, :])
    for k in range(1, WINDOW):  # 5 steps, unrolled
        c, h = _cell(z[..., k, :] + h @ recurrent, c)
    return _heads(weights.params, h) * weights.output_scale


def lstm_step_fused(weights: LSTMWeights, window, raw):
    """:func:`lstm_step` with :func:`predict_fused`: (window (6, 6), raw (6,)) → (new
    window, estimate (3,))."""
    window = push_sample(window, raw)
    return window, predict_fused(weights, window)

# ---------------------------------------------------------------------------------------
# Weights file


def weight_shapes() -> dict[str, tuple]:
    """The weights file's arrays and their shapes: Keras layout name → shape."""
    shapes = {"input_scale": (CHANNELS,), "output_scale": (3,),
              "lstm/kernel": (CHANNELS, 4 * UNITS), "lstm/recurrent_kernel": (UNITS, 4 * UNITS),
              "lstm/bias": (4 * UNITS,)}
    for head, layers in HEADS.items():
        width = UNITS
        for k, (features, _) in enumerate(layers):
            shapes[f"{head}/dense_{k}/kernel"] = (width, features)
            shapes[f"{head}/dense_{k}/bias"] = (features,)
            width = features
    return shapes


def to_arrays(weights: LSTMWeights) -> dict[str, np.ndarray]:
    """The weights in the file's Keras layout (see the module docstring)."""
    p = jax.tree_util.tree_map(np.asarray, weights.params)
    cell = p["lstm"]
    out = {
        "input_scale": np.asarray(weights.input_scale, np.float32),
        "output_scale": np.asarray(weights.output_scale, np.float32),
        "lstm/kernel": np.concatenate([cell["i" + _FLAX_GATE[g]]["kernel"] for g in GATES], 1),
        "lstm/recurrent_kernel": np.concatenate(
            [cell["h" + _FLAX_GATE[g]]["kernel"] for g in GATES], 1),
        "lstm/bias": np.concatenate([cell["h" + _FLAX_GATE[g]]["bias"] for g in GATES], 0),
    }
    for head, layers in HEADS.items():
        for k in range(len(layers)):
            out[f"{head}/dense_{k}/kernel"] = p[f"{head}_{k}"]["kernel"]
            out[f"{head}/dense_{k}/bias"] = p[f"{head}_{k}"]["bias"]
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


def from_arrays(arrays: dict, where: str = "weights") -> LSTMWeights:
    """Validated inverse of :func:`to_arrays`; errors name the key, its shape and the
    expected one."""
    expected = weight_shapes()
    missing = sorted(set(expected) - set(arrays))
    if missing:
        raise ValueError(f"{where}: missing array(s) {missing}")
    a = {}
    for key, shape in expected.items():
        value = np.asarray(arrays[key])
        if value.shape != shape:
            raise ValueError(f"{where}: {key} has shape {value.shape}, expected {shape}")
        if not np.issubdtype(value.dtype, np.number) or not np.all(np.isfinite(value)):
            raise ValueError(f"{where}: {key} must hold finite numbers")
        a[key] = jnp.asarray(value, jnp.float32)
    for key in ("input_scale", "output_scale"):
        if not np.all(np.asarray(a[key]) > 0):
            raise ValueError(f"{where}: {key} must be positive, got {np.asarray(a[key])}")
    cell = {}
    for j, g in enumerate(GATES):
        cols = slice(j * UNITS, (j + 1) * UNITS)
        cell["i" + _FLAX_GATE[g]] = {"kernel": a["lstm/kernel"][:, cols]}
        cell["h" + _FLAX_GATE[g]] = {"kernel": a["lstm/recurrent_kernel"][:, cols],
                                      "bias": a["lstm/bias"][cols]}
    params = {"lstm": cell}
    for head, layers in HEADS.items():
        for k in range(len(layers)):
            params[f"{head}_{k}"] = {"kernel": a[f"{head}/dense_{k}/kernel"],
                                     "bias": a[f"{head}/dense_{k}/bias"]}
    return LSTMWeights(params=params, input_scale=a["input_scale"],
                       output_scale=a["output_scale"])


def save_weights(path, weights: LSTMWeights, source: str = "") -> None:
    """Write the weights file (see the module docstring)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:  # an open file: np.savez would otherwise append ".npz"
        np.savez(f, format=np.array(FORMAT), version=np.array(VERSION),
                 source=np.array(source), **to_arrays(weights))


def load_weights(path) -> LSTMWeights:
    """Read and validate a weights file written by :func:`save_weights` (or by
    ``jaxslide estimator import-tflite``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"LSTM weights file {path} does not exist")
    arrays = read_npz(path, "a jaxslide LSTM weights file (.npz)")
    fmt = str(arrays.get("format", ""))
    if fmt != FORMAT:
        raise ValueError(f"{path}: format is {fmt!r}, expected {FORMAT!r}")
    version = int(arrays.get("version", -1))
    if version != VERSION:
        raise ValueError(f"{path}: version {version} is not supported (this jaxslide reads "
                         f"version {VERSION})")
    return from_arrays(arrays, where=str(path))


def weights_source(path) -> str:
    """The ``source`` note of a weights file."""
    with np.load(path, allow_pickle=False) as data:
        return str(data["source"]) if "source" in data.files else ""


def parameter_count(weights: LSTMWeights) -> int:
    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(weights.params))
