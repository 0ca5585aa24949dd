"""Import the paper's published LSTM estimator from its TensorFlow Lite file (SPEC §8).

``reference/qolo_bumper_lstm.tflite`` is parsed with the ``tflite`` flatbuffer package (no
TensorFlow) into the Keras-layout arrays of :mod:`jaxslide.estimation.lstm`. The file is the
only boundary: everything is checked here, before anything is traced, and every error names
the file and what did not match.

What the graph holds (checked by :func:`import_tflite_arrays`, not assumed):

- input ``[1, 36]`` float32, reshaped time-major to ``[6, 1, 6]`` (6 samples, oldest first);
- the LSTM is a ``WHILE`` loop whose weights are constant tensors of the main subgraph, found
  by the names in ``reference/README.md`` (:data:`LSTM_TENSORS`) and checked by shape and by
  their use in the loop body: ``MatMul`` is the input kernel ``[4·units, in]`` (it multiplies
  the ``GATHER``-ed time step), ``MatMul_1`` the recurrent kernel ``[4·units, units]`` (it
  multiplies the carried hidden state), the bias is added before the gate ``SPLIT``. The
  gate order is read off the body: the four ``SPLIT`` outputs go through LOGISTIC, LOGISTIC,
  TANH, LOGISTIC, the first sigmoid multiplies the TANH candidate (input gate i), the second
  multiplies the carried cell state (forget gate f), the last multiplies ``tanh(c)`` (output
  gate o): Keras order i, f, c, o, the order of :data:`lstm.GATES`;
- the last hidden state (``STRIDED_SLICE`` of the loop's output sequence) feeds three chains of
  ``FULLY_CONNECTED`` ops with ``[out, in]`` weights (transposed here to Keras ``[in, out]``).
  Each chain is found by walking backwards from its output tensor (``Identity`` = F_x,
  ``Identity_1`` = F_y, ``Identity_2`` = M_z, the README's interface) through the main
  subgraph; a layer's activation is either fused in the FC options (RELU in the published file)
  or a following LOGISTIC / TANH / RELU op, and each head must match :data:`lstm.HEADS`.

The published file's ops, main subgraph, in order: STRIDED_SLICE, PACK, FILL, RESHAPE,
STRIDED_SLICE, RESHAPE, CONCATENATION, FILL, WHILE, SHAPE, RESHAPE, STRIDED_SLICE, then the
heads FC, TANH, FC, LOGISTIC, FC(RELU), FC (F_x); FC, LOGISTIC, FC, LOGISTIC, FC (F_y);
FC(RELU), FC(RELU), FC (M_z).
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np

from jaxslide.estimation import lstm

#: sha256 of the published ``qolo_bumper_lstm.tflite`` (reference/README.md).
PUBLISHED_SHA256 = "abe25879b8b1995e558f06ebdae1855c71a884fe3351dc0b9936e9c8894167f7"
#: Keras key → (tensor name in the published graph, shape in the file).
LSTM_TENSORS = {
    "lstm/kernel": ("MatMul", (4 * lstm.UNITS, lstm.CHANNELS)),
    "lstm/recurrent_kernel": ("MatMul_1", (4 * lstm.UNITS, lstm.UNITS)),
    "lstm/bias": ("Func/Bumper/lstm_2/StatefulPartitionedCall/input/_6", (4 * lstm.UNITS,)),
}
#: Head → name of its output tensor in the main subgraph.
OUTPUT_TENSORS = {"fx": "Identity", "fy": "Identity_1", "mz": "Identity_2"}
INPUT_SHAPE = (1, lstm.WINDOW * lstm.CHANNELS)

_FLOAT32 = 0  # tflite TensorType.FLOAT32
# Activation ops that may follow a FULLY_CONNECTED, and fused activation codes
# (tflite ActivationFunctionType) → the names used in lstm.HEADS.
_ACTIVATION_OPS = {"LOGISTIC": "sigmoid", "TANH": "tanh", "RELU": "relu"}
_FUSED = {0: None, 1: "relu", 4: "tanh"}
_FUSED_NAMES = {2: "RELU_N1_TO_1", 3: "RELU6", 5: "SIGN_BIT"}
# Ops allowed between the WHILE loop's output sequence and the heads' input (last step).
_SEQUENCE_TO_LAST = {"STRIDED_SLICE", "RESHAPE", "SQUEEZE", "GATHER"}


class _Op:
    __slots__ = ("name", "inputs", "outputs", "options")

    def __init__(self, name, inputs, outputs, options):
        self.name, self.inputs, self.outputs, self.options = name, inputs, outputs, options


class _Subgraph:
    """Plain-Python copy of one flatbuffer subgraph: tensors, ops, producers, consumers."""

    def __init__(self, model, index, opcode_names):
        import tflite

        g = model.Subgraphs(index)
        self.name = (g.Name() or b"").decode("utf-8", "replace")
        self.inputs = [int(i) for i in g.InputsAsNumpy()] if g.InputsLength() else []
        self.outputs = [int(i) for i in g.OutputsAsNumpy()] if g.OutputsLength() else []
        self.tensors = []
        for t in range(g.TensorsLength()):
            tensor = g.Tensors(t)
            shape = tuple(int(s) for s in tensor.ShapeAsNumpy()) if tensor.ShapeLength() else ()
            buffer = model.Buffers(tensor.Buffer())
            if buffer is not None and buffer.DataLength() > 0:
                data = buffer.DataAsNumpy().tobytes()
            else:
                data = None
            self.tensors.append({"name": tensor.Name().decode("utf-8", "replace"),
                                 "shape": shape, "type": tensor.Type(), "data": data})
        self.ops = []
        for o in range(g.OperatorsLength()):
            op = g.Operators(o)
            name = opcode_names[op.OpcodeIndex()]
            options = None
            table = op.BuiltinOptions()
            if name == "FULLY_CONNECTED" and table is not None:
                fc = tflite.FullyConnectedOptions()
                fc.Init(table.Bytes, table.Pos)
                options = {"activation": fc.FusedActivationFunction(),
                           "weights_format": fc.WeightsFormat()}
            elif name == "WHILE" and table is not None:
                wo = tflite.WhileOptions()
                wo.Init(table.Bytes, table.Pos)
                options = {"cond": wo.CondSubgraphIndex(), "body": wo.BodySubgraphIndex()}
            self.ops.append(_Op(
                name, [int(i) for i in op.InputsAsNumpy()] if op.InputsLength() else [],
                [int(i) for i in op.OutputsAsNumpy()] if op.OutputsLength() else [], options))
        self.producer = {t: op for op in self.ops for t in op.outputs}
        self.consumers: dict[int, list[_Op]] = {}
        for op in self.ops:
            for t in op.inputs:
                self.consumers.setdefault(t, []).append(op)
        self.by_name = {}
        for t, tensor in enumerate(self.tensors):
            self.by_name.setdefault(tensor["name"], t)

    def op_names(self) -> list[str]:
        return [op.name for op in self.ops]


def _opcode_names(model) -> list[str]:
    from tflite.BuiltinOperator import BuiltinOperator

    names = {v: k for k, v in vars(BuiltinOperator).items() if not k.startswith("_")}
    out = []
    for i in range(model.OperatorCodesLength()):
        code = model.OperatorCodes(i)
        # Schema v3a moved codes above 127 to BuiltinCode; older files only set the
        # deprecated int8 field, so take the larger of the two.
        builtin = max(code.BuiltinCode(), code.DeprecatedBuiltinCode())
        out.append(names.get(builtin, f"CUSTOM/{builtin}"))
    return out


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _read_graph(path: Path):
    """(bytes, [subgraph, ...]) or a clear error naming the file."""
    if not path.is_file():
        raise FileNotFoundError(f"TensorFlow Lite file {path} does not exist")
    try:
        import tflite
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(f"reading {path} needs the `tflite` package (pip install tflite)"
                          ) from e
    data = path.read_bytes()
    if len(data) < 8 or not tflite.Model.ModelBufferHasIdentifier(data, 0):
        raise ValueError(f"{path}: not a TensorFlow Lite flatbuffer (no 'TFL3' identifier at "
                         f"bytes 4-8; {len(data)} bytes)")
    try:
        model = tflite.Model.GetRootAsModel(data, 0)
        names = _opcode_names(model)
        subgraphs = [_Subgraph(model, i, names) for i in range(model.SubgraphsLength())]
    except Exception as e:  # noqa: BLE001 - flatbuffers raises anything on a damaged file
        raise ValueError(f"{path}: damaged TensorFlow Lite flatbuffer (truncated or "
                         f"corrupted; {type(e).__name__}: {e})") from None
    if not subgraphs:
        raise ValueError(f"{path}: the flatbuffer has no subgraph")
    return data, subgraphs


def _constant(path, g: _Subgraph, t: int, what: str, shape=None) -> np.ndarray:
    tensor = g.tensors[t]
    if tensor["type"] != _FLOAT32:
        raise ValueError(f"{path}: {what} (tensor {tensor['name']!r}) has tflite type "
                         f"{tensor['type']}, expected FLOAT32 (quantised models are not "
                         "supported)")
    if tensor["data"] is None:
        raise ValueError(f"{path}: {what} (tensor {tensor['name']!r}) is not a constant")
    value = np.frombuffer(tensor["data"], "<f4")
    if value.size != int(np.prod(tensor["shape"])):
        raise ValueError(f"{path}: {what} (tensor {tensor['name']!r}) holds {value.size} "
                         f"values for shape {tensor['shape']}")
    value = value.reshape(tensor["shape"]).astype(np.float32)
    if shape is not None and value.shape != tuple(shape):
        raise ValueError(f"{path}: {what} (tensor {tensor['name']!r}) has shape "
                         f"{value.shape}, expected {tuple(shape)}")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{path}: {what} (tensor {tensor['name']!r}) holds non-finite values")
    return value


def _head_chain(path, g: _Subgraph, output: int, head: str):
    """Walk back from a head's output: ([(kernel [out, in], bias, activation), ...] in
    forward order, the head's input tensor)."""
    layers, after = [], []  # `after`: activation ops seen after the FC being looked for
    t = output
    for _ in range(len(g.ops) + 1):  # a damaged file may hold a cycle
        op = g.producer.get(t)
        if op is not None and op.name in _ACTIVATION_OPS:
            after.append(_ACTIVATION_OPS[op.name])
            t = op.inputs[0]
            continue
        if op is None or op.name != "FULLY_CONNECTED":
            if after:
                raise ValueError(f"{path}: head {head}: activation {after} is applied to the "
                                 "LSTM output, not to a dense layer")
            break
        code = op.options["activation"] if op.options else 0
        if code not in _FUSED:
            raise ValueError(f"{path}: head {head}: dense layer has fused activation "
                             f"{_FUSED_NAMES.get(code, code)}, which the paper's model "
                             "does not use")
        activations = ([_FUSED[code]] if _FUSED[code] else []) + after[::-1]
        if len(activations) > 1:
            raise ValueError(f"{path}: head {head}: dense layer followed by several "
                             f"activations {activations}")
        if op.options and op.options["weights_format"] != 0:
            raise ValueError(f"{path}: head {head}: dense layer has a shuffled weights "
                             "format (not supported)")
        if len(op.inputs) < 3 or op.inputs[2] < 0:
            raise ValueError(f"{path}: head {head}: dense layer has no bias")
        kernel = _constant(path, g, op.inputs[1], f"head {head} dense kernel")
        bias = _constant(path, g, op.inputs[2], f"head {head} dense bias")
        if kernel.ndim != 2 or bias.shape != (kernel.shape[0],):
            raise ValueError(f"{path}: head {head}: dense kernel {kernel.shape} and bias "
                             f"{bias.shape} do not fit together")
        layers.append((kernel, bias, activations[0] if activations else None))
        after = []
        t = op.inputs[0]
    else:
        raise ValueError(f"{path}: head {head}: the graph holds a cycle")
    return layers[::-1], t


def _check_head(path, head: str, layers) -> None:
    expected = lstm.HEADS[head]
    found = [(k.shape[0], act) for k, _, act in layers]
    if found != list(expected):
        raise ValueError(f"{path}: head {head} has layers (features, activation) {found}, "
                         f"the paper's architecture is {list(expected)}")
    width = lstm.UNITS
    for k, (kernel, _, _) in enumerate(layers):
        if kernel.shape[1] != width:
            raise ValueError(f"{path}: head {head} layer {k} takes {kernel.shape[1]} inputs, "
                             f"expected {width}")
        width = kernel.shape[0]


def _find_while(path, g: _Subgraph, head_input: int) -> _Op:
    """The WHILE op whose output sequence the heads read (through the last-step slice)."""
    t = head_input
    for _ in range(len(g.ops) + 1):
        op = g.producer.get(t)
        if op is None:
            break
        if op.name == "WHILE":
            return op
        if op.name not in _SEQUENCE_TO_LAST:
            raise ValueError(f"{path}: the heads' input comes from a {op.name} op, expected "
                             "the last step of the LSTM WHILE loop")
        t = op.inputs[0]
    raise ValueError(f"{path}: the heads' input does not come from a WHILE loop (the LSTM)")


def _check_cell(path, body: _Subgraph, roles: dict[str, int]) -> None:
    """Check the LSTM cell in the loop body: which weight multiplies what, and the gate
    order i, f, c, o. roles: Keras key → index of the body input that carries it."""
    def consumers(t, name):
        return [op for op in body.consumers.get(t, []) if op.name == name]

    body_inputs = set(body.inputs)
    fc_in = consumers(roles["lstm/kernel"], "FULLY_CONNECTED")
    fc_rec = consumers(roles["lstm/recurrent_kernel"], "FULLY_CONNECTED")
    if len(fc_in) != 1 or fc_in[0].inputs[1] != roles["lstm/kernel"] or \
            getattr(body.producer.get(fc_in[0].inputs[0]), "name", None) != "GATHER":
        raise ValueError(f"{path}: LSTM body: {LSTM_TENSORS['lstm/kernel'][0]!r} does not "
                         "multiply the current time step")
    if len(fc_rec) != 1 or fc_rec[0].inputs[1] != roles["lstm/recurrent_kernel"] or \
            fc_rec[0].inputs[0] not in body_inputs:
        raise ValueError(f"{path}: LSTM body: {LSTM_TENSORS['lstm/recurrent_kernel'][0]!r} "
                         "does not multiply the carried hidden state")
    if not consumers(roles["lstm/bias"], "ADD"):
        raise ValueError(f"{path}: LSTM body: the bias is not added")
    splits = [op for op in body.ops if op.name == "SPLIT" and len(op.outputs) == 4]
    if len(splits) != 1:
        raise ValueError(f"{path}: LSTM body: expected one 4-way SPLIT of the gates, found "
                         f"{len(splits)}")
    gate_act = []
    for t in splits[0].outputs:
        ops = [op for op in body.consumers.get(t, []) if op.name in ("LOGISTIC", "TANH")]
        if len(ops) != 1:
            raise ValueError(f"{path}: LSTM body: a gate has no single activation")
        gate_act.append(ops[0])
    kinds = [op.name for op in gate_act]
    if kinds != ["LOGISTIC", "LOGISTIC", "TANH", "LOGISTIC"]:
        raise ValueError(f"{path}: LSTM body: gate activations {kinds}, expected "
                         "LOGISTIC, LOGISTIC, TANH, LOGISTIC (gates i, f, c, o)")
    i, f, c, o = (op.outputs[0] for op in gate_act)
    muls = [set(op.inputs) for op in body.ops if op.name == "MUL"]
    forget = [m for m in muls if f in m and (m - {f}) <= body_inputs]
    candidate = {i, c} in muls
    new_cell = [op.outputs[0] for op in body.ops if op.name == "TANH" and op is not gate_act[2]]
    output = any({o, t} in muls for t in new_cell)
    if not (forget and candidate and output):
        raise ValueError(f"{path}: LSTM body: the gates are not in the order i, f, c, o "
                         f"(forget·c {bool(forget)}, input·candidate {candidate}, "
                         f"output·tanh(c) {output})")


def import_tflite_arrays(path) -> dict[str, np.ndarray]:
    """The published estimator's weights in the Keras layout of :mod:`lstm` (float32;
    ``input_scale`` and ``output_scale`` are 1). Warns if the file's sha256 is not the
    published one; raises a ValueError naming the file if the graph is not the paper's
    architecture."""
    path = Path(path)
    data, subgraphs = _read_graph(path)
    digest = _sha256(data)
    if digest != PUBLISHED_SHA256:
        warnings.warn(f"{path}: sha256 {digest} is not the published model's "
                      f"{PUBLISHED_SHA256}; importing it anyway", stacklevel=2)
    main = subgraphs[0]
    if len(main.inputs) != 1 or main.tensors[main.inputs[0]]["shape"] != INPUT_SHAPE:
        shapes = [main.tensors[t]["shape"] for t in main.inputs]
        raise ValueError(f"{path}: input shapes {shapes}, expected one {INPUT_SHAPE}")
    out_names = {main.tensors[t]["name"]: t for t in main.outputs}
    arrays = {"input_scale": np.ones(lstm.CHANNELS, np.float32),
              "output_scale": np.ones(len(lstm.OUTPUTS), np.float32)}
    head_inputs = set()
    for head, name in OUTPUT_TENSORS.items():
        if name not in out_names:
            raise ValueError(f"{path}: no output tensor {name!r} (head {head}); outputs are "
                             f"{sorted(out_names)}")
        layers, head_input = _head_chain(path, main, out_names[name], head)
        _check_head(path, head, layers)
        head_inputs.add(head_input)
        for k, (kernel, bias, _) in enumerate(layers):
            arrays[f"{head}/dense_{k}/kernel"] = np.ascontiguousarray(kernel.T)  # → [in, out]
            arrays[f"{head}/dense_{k}/bias"] = bias
    if len(head_inputs) != 1:
        raise ValueError(f"{path}: the three heads read different tensors {sorted(head_inputs)}"
                         ", expected the LSTM's last hidden state")
    loop = _find_while(path, main, head_inputs.pop())
    if not loop.options or not (0 < loop.options["body"] < len(subgraphs)):
        raise ValueError(f"{path}: the WHILE loop names no valid body subgraph")
    body = subgraphs[loop.options["body"]]
    roles = {}
    for key, (name, shape) in LSTM_TENSORS.items():
        if name not in main.by_name:
            raise ValueError(f"{path}: no LSTM tensor {name!r} ({key})")
        t = main.by_name[name]
        value = _constant(path, main, t, f"LSTM {key}", shape)
        if t not in loop.inputs:
            raise ValueError(f"{path}: LSTM tensor {name!r} ({key}) is not an input of the "
                             "WHILE loop")
        position = loop.inputs.index(t)
        if position >= len(body.inputs):
            raise ValueError(f"{path}: the WHILE body has fewer inputs than the loop")
        roles[key] = body.inputs[position]
        arrays[key] = np.ascontiguousarray(value.T) if value.ndim == 2 else value
    _check_cell(path, body, roles)
    return arrays


def import_tflite(path) -> lstm.LSTMWeights:
    """The published estimator as :class:`lstm.LSTMWeights` (see :func:`import_tflite_arrays`)."""
    return lstm.from_arrays(import_tflite_arrays(path), where=str(path))


def graph_summary(path) -> dict[str, list[str]]:
    """Op names per subgraph, for reports and error hunting."""
    _, subgraphs = _read_graph(Path(path))
    return {g.name: g.op_names() for g in subgraphs}


def import_tflite_to_file(path, out) -> Path:
    """Import ``path`` and write it as a jaxslide weights file ``out``; returns ``out``."""
    path, out = Path(path), Path(out)
    weights = import_tflite(path)
    source = f"tflite:{path.name} sha256:{_sha256(path.read_bytes())}"
    lstm.save_weights(out, weights, source=source)
    return out
