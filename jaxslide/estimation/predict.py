"""Offline estimation on recorded robot logs (``jaxslide estimator predict``).

A log is N × 6 raw F/T samples (F_x, F_y, F_z, M_x, M_y, M_z) in S, 200 Hz, offset removed,
as ``.npy`` or CSV (comma-separated, an optional header line, ``#`` comments). The estimate
for sample i uses the window of samples i−5 … i, with zeros before the log starts — the
published runtime's buffer at start-up — so the output has one row per input row. The output
(``.npy`` or CSV with header ``fx,fy,mz``, chosen by the file suffix) holds (F_x, F_y, M_z)
[N, N, N·m].
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.estimation import dataset as ds
from jaxslide.estimation import lstm
from jaxslide.validate import load_failure

LOG_SUFFIXES = (".npy", ".csv")
CHUNK = 8192


class LogError(ValueError):
    """A sensor log that cannot be read as N × 6 finite samples."""


def read_log(path) -> np.ndarray:
    """(N, 6) float32 samples; errors name the file, the row and what was wrong."""
    path = Path(path)
    if path.suffix not in LOG_SUFFIXES:
        raise LogError(f"{path}: expected a {' or '.join(LOG_SUFFIXES)} file")
    if not path.is_file():
        raise LogError(f"{path}: no such file")
    if path.suffix == ".npy":
        try:
            log = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise LogError(f"{path}: not a NumPy array file{load_failure(e)}") from None
    else:
        lines = [ln.split("#")[0].strip() for ln in path.read_text().splitlines()]
        rows = [(i + 1, ln) for i, ln in enumerate(lines) if ln]
        if rows and _is_header(rows[0][1]):
            rows = rows[1:]
        values = []
        for number, ln in rows:
            cells = [c.strip() for c in ln.split(",")]
            if len(cells) != lstm.CHANNELS:
                raise LogError(f"{path}:{number}: expected {lstm.CHANNELS} comma-separated "
                               f"values (Fx, Fy, Fz, Mx, My, Mz), got {len(cells)}")
            try:
                values.append([float(c) for c in cells])
            except ValueError:
                raise LogError(f"{path}:{number}: not a number in {ln!r}") from None
        log = np.asarray(values, np.float64).reshape(-1, lstm.CHANNELS)
    if log.ndim != 2 or log.shape[1] != lstm.CHANNELS:
        raise LogError(f"{path}: expected shape (N, {lstm.CHANNELS}), got {log.shape}")
    if not np.issubdtype(log.dtype, np.number):
        raise LogError(f"{path}: expected numbers, got dtype {log.dtype}")
    bad = np.flatnonzero(~np.all(np.isfinite(log), axis=1))
    if bad.size:
        raise LogError(f"{path}: sample {bad[0]} (row index from 0) is not finite: {log[bad[0]]}"
                       f" ({bad.size} such samples)")
    if log.shape[0] == 0:
        raise LogError(f"{path}: the log is empty")
    return log.astype(np.float32)


def _is_header(line: str) -> bool:
    """A header line has no number in it (e.g. ``fx,fy,fz,mx,my,mz``); a line with some
    numbers is a sample, and a bad value in it is reported as such."""
    for cell in line.split(","):
        try:
            float(cell)
            return False
        except ValueError:
            pass
    return True


def predict_log(weights: lstm.LSTMWeights, log) -> np.ndarray:
    """(N, 6) log → (N, 3) estimates, with the robot's zero-padded windows."""
    log = np.asarray(log, np.float32)
    windows = ds.windows(log, np.zeros(log.shape[0], np.int32), lstm.WINDOW)
    fn = jax.jit(lstm.predict)
    out = [np.asarray(fn(weights, jnp.asarray(windows[s:s + CHUNK])))
           for s in range(0, windows.shape[0], CHUNK)]
    return np.concatenate(out)


def write_estimates(path, estimates) -> None:
    path = Path(path)
    if path.suffix not in LOG_SUFFIXES:
        raise LogError(f"{path}: the output must be a {' or '.join(LOG_SUFFIXES)} file")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".npy":
        np.save(path, np.asarray(estimates, np.float32))
    else:
        np.savetxt(path, estimates, delimiter=",", header="fx,fy,mz", comments="", fmt="%.6g")
