"""Calibration data of the learned contact estimator (SPEC §8): the in-memory format, its
``.npz`` files, the estimator's input windows and a loader for the paper's MATLAB files.

A calibration recording pairs the on-board F/T sensor's raw reading with the wrench applied
through a second, reference F/T sensor, at 200 Hz. Many recordings (sequences) make one
:class:`CalibrationData`; samples of a sequence are contiguous and in time order.

File format (one ``.npz`` per split, written by :func:`save_dataset` with
``np.savez_compressed``; no pickled objects):

=============  ==========  =======  ==========================================================
key            shape       dtype    meaning
=============  ==========  =======  ==========================================================
``format``     ()          str      ``"jaxslide-calibration"``
``version``    ()          int      1
``metadata``   ()          str      JSON object (free-form: generator config, split name, …)
``measured``   (N, 6)      float32  raw on-board reading (F_x, F_y, F_z, M_x, M_y, M_z) in S,
                                    offset removed [N, N, N, N·m, N·m, N·m]
``applied``    (N, 3)      float32  applied (F_x, F_y, M_z) in S, reference sensor [N, N, N·m]
``sequence``   (N,)        int32    recording of each sample: 0 … S-1, non-decreasing
``profile``    (S,)        str      force profile of each recording (``slow``, ``fast``,
                                    ``impulse``, ``pull``; ``matlab`` when loaded from .mat)
``point``      (S, 2)      int32    calibration grid point (angle index, height index); -1:
                                    unknown
``angle``      (S,)        float32  contact angle γ of the grid point [rad]; NaN: unknown
``height``     (S,)        float32  contact height above the sensor origin [m]; NaN: unknown
=============  ==========  =======  ==========================================================
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from jaxslide.validate import read_npz

#: ``format`` and ``version`` of a calibration ``.npz`` file.
DATASET_FORMAT = "jaxslide-calibration"
DATASET_VERSION = 1
#: Sample rate of the calibration data and of the estimator's input [Hz] (SPEC §8).
SAMPLE_RATE = 200.0
#: The estimator's input window: the last 6 raw samples (SPEC §8).
WINDOW_LENGTH = 6

#: Fields of the MATLAB layout (SPEC §8): a struct array ``training_data_struct`` of tests.
MATLAB_STRUCT = "training_data_struct"
MATLAB_MEASURED = ("Fx_measured", "Fy_measured", "Fz_measured", "Mx_measured", "My_measured",
                   "Mz_measured")
MATLAB_APPLIED = ("Fx_applied", "Fy_applied", "Mz_applied")


class DatasetError(ValueError):
    """A calibration file or array is missing, malformed or inconsistent."""


class CalibrationData(NamedTuple):
    """Calibration samples (N of them) from S recordings; see the module docstring.

    measured: (N, 6) float32 raw reading (F_x, F_y, F_z, M_x, M_y, M_z) in S, offset removed
        [N, N·m]
    applied: (N, 3) float32 applied (F_x, F_y, M_z) in S, from the reference sensor [N, N·m]
    sequence: (N,) int32 recording id 0 … S-1 of each sample; a recording's samples are
        contiguous and in time order at 200 Hz
    profile: (S,) str force profile of each recording
    point: (S, 2) int32 grid indices (angle index, height index); -1 where unknown
    angle: (S,) float32 contact angle γ [rad]; NaN where unknown
    height: (S,) float32 contact height above the sensor origin [m]; NaN where unknown
    """

    measured: np.ndarray
    applied: np.ndarray
    sequence: np.ndarray
    profile: np.ndarray
    point: np.ndarray
    angle: np.ndarray
    height: np.ndarray

    @property
    def num_sequences(self) -> int:
        return int(self.profile.shape[0])


#: Per-sample and per-sequence fields with their trailing shape and dtype kind.
_SAMPLE_FIELDS = {"measured": ((6,), "f"), "applied": ((3,), "f"), "sequence": ((), "i")}
_SEQUENCE_FIELDS = {"profile": ((), "U"), "point": ((2,), "i"), "angle": ((), "f"),
                    "height": ((), "f")}
_DTYPES = {"measured": np.float32, "applied": np.float32, "sequence": np.int32,
           "point": np.int32, "angle": np.float32, "height": np.float32}


def _as_dataset(arrays: dict[str, np.ndarray]) -> CalibrationData:
    out = {}
    for name in CalibrationData._fields:
        a = np.asarray(arrays[name])
        out[name] = a.astype(str) if name == "profile" else a.astype(_DTYPES[name])
    return CalibrationData(**out)


def validate_dataset(data: CalibrationData, where: str = "dataset") -> CalibrationData:
    """Check shapes, dtypes, finiteness and sequence ids; returns ``data`` cast to the
    documented dtypes. Errors (:class:`DatasetError`) name ``where``, the field, the offending
    value or shape and what is allowed."""
    arrays = {name: np.asarray(getattr(data, name)) for name in CalibrationData._fields}
    n = arrays["measured"].shape[0] if arrays["measured"].ndim else -1
    s = arrays["profile"].shape[0] if arrays["profile"].ndim else -1
    for fields, count, label in ((_SAMPLE_FIELDS, n, "N"), (_SEQUENCE_FIELDS, s, "S")):
        for name, (trailing, kind) in fields.items():
            a = arrays[name]
            if a.shape != (count, *trailing):
                want = ", ".join([label, *map(str, trailing)])
                raise DatasetError(f"{where}: field {name!r} has shape {a.shape}, expected "
                                   f"({want}{',' if not trailing else ''}) with N = {n} "
                                   f"samples and S = {s} sequences")
            allowed, what = {"U": ("US", "a string"), "i": ("iu", "an integer"),
                             "f": ("fiu", "a real")}[kind]
            if a.dtype.kind not in allowed:
                raise DatasetError(f"{where}: field {name!r} has dtype {a.dtype}, expected "
                                   f"{what} array")
    for name in ("measured", "applied"):
        bad = ~np.isfinite(arrays[name])
        if bad.any():
            row, col = np.argwhere(bad)[0]
            raise DatasetError(f"{where}: field {name!r} has a non-finite value "
                               f"{arrays[name][row, col]} at sample {row}, column {col}; "
                               f"all values must be finite")
    seq = arrays["sequence"]
    if n == 0 and s == 0:  # an empty split (e.g. no validation recordings) is valid
        return _as_dataset(arrays)
    if n == 0 or s == 0:
        raise DatasetError(f"{where}: N = {n} samples but S = {s} sequences; every sequence "
                           f"needs at least one sample and every sample a sequence")
    jumps = np.flatnonzero((np.diff(seq) != 0) & (np.diff(seq) != 1)) + 1
    bad = 0 if seq[0] != 0 else jumps[0] if jumps.size else n - 1 if seq[-1] != s - 1 else None
    if bad is not None:
        raise DatasetError(f"{where}: field 'sequence' = {seq[bad]} at sample {bad} breaks the "
                           f"layout: ids must run 0, 0, …, 1, 1, …, S-1 = {s - 1} (each "
                           f"sequence contiguous and in order, none skipped)")
    return _as_dataset(arrays)


def save_dataset(path: str | Path, data: CalibrationData, metadata: dict[str, Any]) -> Path:
    """Write one split to ``path`` (``.npz``, see the module docstring); returns the path.

    metadata: JSON-serialisable dict stored with the arrays.
    """
    path = Path(path)
    data = validate_dataset(data, where=str(path))
    arrays = {name: getattr(data, name) for name in CalibrationData._fields}
    np.savez_compressed(path, format=np.array(DATASET_FORMAT), version=np.array(DATASET_VERSION),
                        metadata=np.array(json.dumps(metadata)), **arrays)
    return path


def load_dataset(path: str | Path) -> tuple[CalibrationData, dict[str, Any]]:
    """Read and validate a split written by :func:`save_dataset`: (data, metadata)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"calibration file not found: {path}")
    contents = read_npz(path, "a readable .npz file", DatasetError)
    for key in ("format", "version"):
        if key not in contents:
            raise DatasetError(f"{path}: missing key {key!r}; a calibration file has "
                               f"format = {DATASET_FORMAT!r} and version = {DATASET_VERSION}")
    fmt, version = contents["format"], contents["version"]
    if fmt.shape != () or str(fmt) != DATASET_FORMAT:
        raise DatasetError(f"{path}: format = {fmt!r}, expected {DATASET_FORMAT!r}")
    if version.shape != () or version.dtype.kind not in "iu" or int(version) != DATASET_VERSION:
        raise DatasetError(f"{path}: version = {version!r}, this reader supports "
                           f"version {DATASET_VERSION}")
    missing = [k for k in ("metadata", *CalibrationData._fields) if k not in contents]
    if missing:
        raise DatasetError(f"{path}: missing key(s) {missing}; expected "
                           f"{['metadata', *CalibrationData._fields]}")
    try:
        metadata = json.loads(str(contents["metadata"]))
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: field 'metadata' is not valid JSON ({e})") from None
    if not isinstance(metadata, dict):
        raise DatasetError(f"{path}: field 'metadata' must be a JSON object, got "
                           f"{type(metadata).__name__}")
    data = CalibrationData(**{k: contents[k] for k in CalibrationData._fields})
    return validate_dataset(data, where=str(path)), metadata


def sequence_starts(sequence: np.ndarray) -> np.ndarray:
    """(N,) index of the first sample of each sample's sequence (a sequence is a run of
    equal ids)."""
    sequence = np.asarray(sequence)
    index = np.arange(sequence.shape[0])
    is_start = np.ones(sequence.shape[0], bool)
    is_start[1:] = sequence[1:] != sequence[:-1]
    return np.maximum.accumulate(np.where(is_start, index, 0))


def windows(measured: np.ndarray, sequence: np.ndarray, length: int = WINDOW_LENGTH) -> np.ndarray:
    """The estimator's input window at every sample: (N, C), (N,) → (N, length, C).

    Window i holds the last ``length`` samples of sample i's own sequence, oldest first,
    ending with sample i; before the sequence's first sample it is zero-padded, as the
    robot runtime fills its buffer at start-up (zeros, then one sample per period).
    """
    measured = np.asarray(measured)
    if measured.ndim != 2 or np.shape(sequence) != measured.shape[:1]:
        raise DatasetError(f"windows: measured must be (N, C) and sequence (N,), got "
                           f"{measured.shape} and {np.shape(sequence)}")
    if length < 1:
        raise DatasetError(f"windows: length = {length}, must be at least 1")
    n = measured.shape[0]
    index = np.arange(n)[:, None] - (length - 1) + np.arange(length)[None, :]  # (N, length)
    valid = index >= sequence_starts(sequence)[:, None]
    taken = measured[np.maximum(index, 0)]
    return np.where(valid[..., None], taken, np.zeros((), measured.dtype))


def _matlab_vector(test, index: int, name: str, path: Path) -> np.ndarray:
    if name not in (test.dtype.names or ()):
        raise DatasetError(f"{path}: {MATLAB_STRUCT}({index + 1}) has no field {name!r}; "
                           f"each test needs {list(MATLAB_MEASURED + MATLAB_APPLIED)}")
    value = test[name]
    # loadmat wraps each struct field in a (1, 1) object array (struct_as_record=True).
    while isinstance(value, np.ndarray) and value.dtype == object and value.size == 1:
        value = value.reshape(-1)[0]
    value = np.asarray(value)
    if value.dtype.kind not in "biuf":
        raise DatasetError(f"{path}: {MATLAB_STRUCT}({index + 1}).{name} is not numeric "
                           f"(dtype {value.dtype}); expected a real vector")
    if value.ndim > 2 or (value.ndim == 2 and min(value.shape) > 1):
        raise DatasetError(f"{path}: {MATLAB_STRUCT}({index + 1}).{name} has shape "
                           f"{value.shape}; expected a row or column vector")
    value = value.reshape(-1).astype(np.float64)
    if not np.all(np.isfinite(value)):
        k = int(np.flatnonzero(~np.isfinite(value))[0])
        raise DatasetError(f"{path}: {MATLAB_STRUCT}({index + 1}).{name}({k + 1}) = "
                           f"{value[k]}; all values must be finite")
    return value


def load_matlab(path: str | Path) -> CalibrationData:
    """Load the paper's MATLAB calibration layout (SPEC §8).

    The ``.mat`` file holds a struct array ``training_data_struct``; each element (a test)
    has the fields ``Fx_measured … Mz_measured`` and ``Fx_applied, Fy_applied, Mz_applied``,
    row or column vectors of one length. Each test becomes one sequence, in file order, with
    profile ``"matlab"`` and an unknown grid point (-1) angle and height (NaN). The values are
    taken as they are: frame S, offset removed, 200 Hz. Needs scipy (``scipy.io.loadmat``;
    MATLAB v7.3 files are HDF5 and must be re-saved with ``save(..., '-v7')``).
    """
    import scipy.io  # optional dependency: only this loader needs it

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"MATLAB calibration file not found: {path}")
    try:
        contents = scipy.io.loadmat(path, squeeze_me=False, struct_as_record=True)
    except NotImplementedError as e:  # v7.3 (HDF5)
        raise DatasetError(f"{path}: {e}; re-save it in MATLAB with save(..., '-v7')") from None
    except (ValueError, TypeError, OSError) as e:
        raise DatasetError(f"{path}: not a readable MATLAB .mat file ({e})") from None
    if MATLAB_STRUCT not in contents:
        found = sorted(k for k in contents if not k.startswith("__"))
        raise DatasetError(f"{path}: no variable {MATLAB_STRUCT!r}; found {found}")
    tests = contents[MATLAB_STRUCT]
    if not isinstance(tests, np.ndarray) or tests.dtype.names is None:
        raise DatasetError(f"{path}: {MATLAB_STRUCT} must be a struct array, got "
                           f"{type(tests).__name__} of dtype {getattr(tests, 'dtype', None)}")
    if tests.size == 0:
        raise DatasetError(f"{path}: {MATLAB_STRUCT} holds no tests")
    measured, applied, lengths = [], [], []
    for i, test in enumerate(tests.reshape(-1, order="F")):  # MATLAB's linear index order
        columns = {name: _matlab_vector(test, i, name, path)
                   for name in MATLAB_MEASURED + MATLAB_APPLIED}
        sizes = {name: c.size for name, c in columns.items()}
        if len(set(sizes.values())) != 1 or 0 in sizes.values():
            raise DatasetError(f"{path}: {MATLAB_STRUCT}({i + 1}) has fields of unequal or "
                               f"zero length {sizes}; all nine must have one length ≥ 1")
        measured.append(np.stack([columns[k] for k in MATLAB_MEASURED], -1))
        applied.append(np.stack([columns[k] for k in MATLAB_APPLIED], -1))
        lengths.append(sizes[MATLAB_MEASURED[0]])
    s = len(lengths)
    return validate_dataset(CalibrationData(
        measured=np.concatenate(measured).astype(np.float32),
        applied=np.concatenate(applied).astype(np.float32),
        sequence=np.repeat(np.arange(s, dtype=np.int32), lengths),
        profile=np.full(s, "matlab"),
        point=np.full((s, 2), -1, np.int32),
        angle=np.full(s, np.nan, np.float32),
        height=np.full(s, np.nan, np.float32)), where=str(path))


def load_splits(directory: str | Path) -> dict[str, CalibrationData]:
    """Every split of a calibration directory (``train.npz``, ``validation.npz``,
    ``test_<profile>.npz``, any other ``*.npz``), by file stem: train, validation, then the
    rest in name order."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DatasetError(f"calibration directory not found: {directory}")
    order = {"train": 0, "validation": 1}
    files = sorted(directory.glob("*.npz"), key=lambda p: (order.get(p.stem, 2), p.stem))
    if not files:
        raise DatasetError(f"{directory}: no .npz calibration files (expected train.npz, "
                           f"validation.npz, test_<profile>.npz)")
    return {p.stem: load_dataset(p)[0] for p in files}


def select_sequences(data: CalibrationData, keep) -> CalibrationData:
    """The sequences where ``keep`` (S,) bool is true, renumbered 0 … in their order."""
    keep = np.asarray(keep, bool)
    if keep.shape != data.profile.shape:
        raise DatasetError(f"select_sequences: keep has shape {keep.shape}, expected "
                           f"({data.num_sequences},), one flag per sequence")
    rows = keep[data.sequence]
    renumber = np.cumsum(keep).astype(np.int32) - 1
    return CalibrationData(measured=data.measured[rows], applied=data.applied[rows],
                           sequence=renumber[data.sequence[rows]], profile=data.profile[keep],
                           point=data.point[keep], angle=data.angle[keep],
                           height=data.height[keep])


def concatenate(datasets: list[CalibrationData]) -> CalibrationData:
    """Join datasets into one, renumbering the sequences (e.g. all test sets together)."""
    if not datasets:
        raise DatasetError("concatenate: no datasets given")
    offsets = np.cumsum([0] + [d.num_sequences for d in datasets[:-1]])
    joined = {name: np.concatenate([getattr(d, name) for d in datasets])
              for name in CalibrationData._fields if name != "sequence"}
    joined["sequence"] = np.concatenate([d.sequence + o for d, o in zip(datasets, offsets)])
    return validate_dataset(CalibrationData(**joined))
