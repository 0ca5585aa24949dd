"""The paper's Table I for our estimators: error mean ± std per axis, model and split.

The error is ``estimate − applied`` per sample, for F_x [N], F_y [N] and M_z [N·m], over
every sample of a split (train, validation and each per-profile test set; ``test`` pools the
test sets, the paper's test column). Models:

- ``raw``: the sensor's own (F_x, F_y, M_z), the baseline without an estimator;
- ``svr``: the three ν-SVRs on the current sample (5 inputs, F_z dropped), as the paper's;
- ``lstm``: the paper's LSTM over the 6-sample window (zeros before each recording starts).

Computation time per sample is the median wall time of one jitted single-sample call
(the on-board situation: one sample every 5 ms), on this machine.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.estimation import dataset as ds
from jaxslide.estimation import lstm

AXES = ("F_x", "F_y", "M_z")
UNITS = ("N", "N", "N·m")
#: The paper's Table I (error mean, std) and on-board computation times [ms].
PAPER_TABLE_I = {
    ("svr", "train"): ((-0.81, 15.82), (21.68, 42.53), (0.06, 20.20)),
    ("lstm", "train"): ((-0.19, 8.25), (-0.95, 13.08), (-0.06, 1.01)),
    ("svr", "test"): ((-3.93, 31.67), (36.55, 46.55), (-1.09, 16.10)),
    ("lstm", "test"): ((-0.16, 9.99), (-4.36, 14.99), (0.10, 0.82)),
}
PAPER_TIME_MS = {"svr": 10.63, "lstm": 0.383}
#: Samples per jitted evaluation call (bounds memory: the SVR kernel matrix is
#: chunk × support vectors).
EVAL_CHUNK = 2048
TIMING_REPEATS = 300


def _chunked(fn, x, chunk=EVAL_CHUNK):
    jitted = jax.jit(fn)
    n = x.shape[0]
    out = []
    for start in range(0, n, chunk):
        part = x[start:start + chunk]
        pad = chunk - part.shape[0]
        if pad and n > chunk:  # one compiled shape
            part = np.concatenate([part, np.zeros((pad,) + part.shape[1:], part.dtype)])
        out.append(np.asarray(jitted(jnp.asarray(part)))[:chunk - pad])
    return np.concatenate(out) if out else np.zeros((0, 3), np.float32)


def model_functions(lstm_weights=None, svr_estimator=None) -> dict:
    """name → function of windows (n, 6, 6) → estimates (n, 3)."""
    models = {"raw": lambda w: w[:, -1][:, jnp.array([0, 1, 5])]}
    if svr_estimator is not None:
        from jaxslide.estimation import svr
        models["svr"] = lambda w: svr.predict(svr_estimator, w[:, -1])
    if lstm_weights is not None:
        models["lstm"] = lambda w: lstm.predict(lstm_weights, w)
    return models


def time_per_sample_ms(fn, repeats=TIMING_REPEATS) -> float:
    """Median wall time [ms] of one jitted call on a single (1, 6, 6) window."""
    jitted = jax.jit(fn)
    x = jnp.zeros((1, lstm.WINDOW, lstm.CHANNELS), jnp.float32)
    jitted(x).block_until_ready()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jitted(x).block_until_ready()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def evaluate(splits: dict, models: dict, timing: bool = True) -> list[dict]:
    """Table I rows: one per (model, split, axis) with the error's ``mean`` and ``std``, the
    sample count and the model's ``time_per_sample_ms`` (None for ``raw``)."""
    splits = dict(splits)
    tests = [k for k in splits if k.startswith("test_")]
    if len(tests) > 1:
        splits["test"] = ds.concatenate([splits[k] for k in tests])
    rows = []
    for name, fn in models.items():
        ms = time_per_sample_ms(fn) if timing and name != "raw" else None
        for split, data in splits.items():
            windows = np.asarray(ds.windows(data.measured, data.sequence, lstm.WINDOW), np.float32)
            error = _chunked(fn, windows) - np.asarray(data.applied)
            for k, axis in enumerate(AXES):
                rows.append({"model": name, "split": split, "axis": axis,
                             "mean": float(error[:, k].mean()), "std": float(error[:, k].std()),
                             "samples": int(error.shape[0]), "time_per_sample_ms": ms})
    return rows


def format_table(rows: list[dict]) -> str:
    """Rows: split and axis; columns: each model's error mean ± std, then the paper's."""
    models = list(dict.fromkeys(r["model"] for r in rows))
    splits = list(dict.fromkeys(r["split"] for r in rows))
    index = {(r["model"], r["split"], r["axis"]): r for r in rows}
    head = ["split", "axis"] + [f"{m}" for m in models] + ["paper SVR", "paper RNN"]
    lines = []
    for split in splits:
        for k, axis in enumerate(AXES):
            cells = [split, f"{axis} [{UNITS[k]}]"]
            for m in models:
                r = index.get((m, split, axis))
                cells.append("" if r is None else f"{r['mean']:+.2f} ± {r['std']:.2f}")
            for m in ("svr", "lstm"):
                paper = PAPER_TABLE_I.get((m, "train" if split == "train" else "test"))
                cells.append("" if paper is None or split not in ("train", "test")
                             else f"{paper[k][0]:+.2f} ± {paper[k][1]:.2f}")
            lines.append(cells)
    timing = ["time/sample [ms]", ""]
    for m in models:
        r = next(r for r in rows if r["model"] == m)
        timing.append("-" if r["time_per_sample_ms"] is None else f"{r['time_per_sample_ms']:.3f}")
    timing += [f"{PAPER_TIME_MS['svr']:.2f} (robot)", f"{PAPER_TIME_MS['lstm']:.3f} (robot)"]
    lines.append(timing)
    widths = [max(len(str(c)) for c in col) for col in zip(head, *lines)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    out = [fmt.format(*head), fmt.format(*["-" * w for w in widths])]
    out += [fmt.format(*cells) for cells in lines]
    return "\n".join(out)


def write_json(path, rows: list[dict]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows, indent=1) + "\n")
