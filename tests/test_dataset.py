"""Calibration dataset format (SPEC §8): .npz round trip and validation, the estimator's
input windows against a plain loop, and the MATLAB loader."""

import json

import numpy as np
import pytest
import scipy.io

from jaxslide.estimation.dataset import (DATASET_FORMAT, MATLAB_APPLIED, MATLAB_MEASURED,
                                         CalibrationData, DatasetError, concatenate,
                                         load_dataset, load_matlab, load_splits, save_dataset,
                                         select_sequences, windows)

SEED = 31
#: float32 → float64 → float32 through the MATLAB file is exact; values survive bit for bit.
MATLAB_ATOL = 0.0


def _random_data(rng, lengths, profiles=None):
    n, s = int(sum(lengths)), len(lengths)
    return CalibrationData(
        measured=rng.normal(0, 30, (n, 6)).astype(np.float32),
        applied=rng.normal(0, 30, (n, 3)).astype(np.float32),
        sequence=np.repeat(np.arange(s, dtype=np.int32), lengths),
        profile=np.array(profiles or ["slow", "fast", "impulse", "pull"] * s)[:s],
        point=rng.integers(0, 9, (s, 2)).astype(np.int32),
        angle=rng.uniform(-1.4, 1.4, s).astype(np.float32),
        height=rng.choice([-0.05, 0.0, 0.05, 0.1], s).astype(np.float32))


def _assert_same(a: CalibrationData, b: CalibrationData):
    for name in CalibrationData._fields:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_round_trip(tmp_path, rng):
    data = _random_data(rng, [5, 1, 40, 7])
    meta = {"split": "train", "config": {"seed": 3, "heights": [0.0, 0.1]}}
    path = save_dataset(tmp_path / "train.npz", data, meta)
    loaded, loaded_meta = load_dataset(path)
    _assert_same(loaded, data)
    assert loaded_meta == meta
    assert loaded.measured.dtype == np.float32 and loaded.sequence.dtype == np.int32
    assert loaded.num_sequences == 4


def _write_raw(path, **changes):
    """A calibration file with some keys changed (None: removed)."""
    rng = np.random.default_rng(SEED)
    data = _random_data(rng, [4, 6])
    arrays = dict(format=np.array(DATASET_FORMAT), version=np.array(1),
                  metadata=np.array(json.dumps({})), **data._asdict())
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("changes, expected", [
    (dict(applied=None), "missing key(s) ['applied']"),
    (dict(format=None), "missing key 'format'"),
    (dict(format=np.array("something-else")), "format = "),
    (dict(version=np.array(2)), "version = "),
    (dict(applied=np.zeros((10, 2), np.float32)), "'applied' has shape (10, 2), expected (N, 3)"),
    (dict(angle=np.zeros(3, np.float32)), "'angle' has shape (3,), expected (S,)"),
    (dict(measured=np.full((10, 6), np.nan, np.float32)), "'measured' has a non-finite value nan"),
    (dict(sequence=np.array([0, 0, 1, 1, 0, 0, 1, 1, 1, 1], np.int32)),
     "'sequence' = 0 at sample 4"),
    (dict(sequence=np.array([0] * 4 + [2] * 6, np.int32)), "'sequence' = 2 at sample 4"),
    (dict(sequence=np.zeros(10, np.int32)), "S-1 = 1"),
    (dict(measured=np.zeros((0, 6), np.float32), applied=np.zeros((0, 3), np.float32),
          sequence=np.zeros(0, np.int32)), "N = 0 samples but S = 2 sequences"),
    (dict(profile=np.array([1, 2])), "'profile' has dtype"),
    (dict(metadata=np.array("{not json")), "'metadata' is not valid JSON"),
])
def test_load_errors_name_file_and_field(tmp_path, changes, expected):
    path = _write_raw(tmp_path / "bad.npz", **changes)
    with pytest.raises(DatasetError) as e:
        load_dataset(path)
    assert expected in str(e.value)
    assert str(path) in str(e.value)


def test_load_errors_missing_and_garbage_file(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        load_dataset(tmp_path / "absent.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip file")
    with pytest.raises(DatasetError, match="not a readable .npz"):
        load_dataset(garbage)


def test_save_refuses_invalid_data(tmp_path, rng):
    data = _random_data(rng, [3, 3])
    bad = data._replace(applied=data.applied.copy())
    bad.applied[2, 1] = np.inf
    with pytest.raises(DatasetError, match="'applied' has a non-finite value inf at sample 2"):
        save_dataset(tmp_path / "x.npz", bad, {})
    assert not (tmp_path / "x.npz").exists()


def _windows_loop(measured, sequence, length):
    out = np.zeros((measured.shape[0], length, measured.shape[1]), measured.dtype)
    for i in range(measured.shape[0]):
        for k in range(length):
            j = i - (length - 1) + k
            if j >= 0 and all(sequence[m] == sequence[i] for m in range(j, i + 1)):
                out[i, k] = measured[j]
    return out


@pytest.mark.parametrize("length", [1, 3, 6])
def test_windows_match_loop(rng, length):
    lengths = [1, 2, 5, 6, 7, 13, 3, 1, 9]  # several shorter than the window
    data = _random_data(rng, lengths)
    got = windows(data.measured, data.sequence, length)
    assert got.shape == (sum(lengths), length, 6) and got.dtype == np.float32
    np.testing.assert_array_equal(got, _windows_loop(data.measured, data.sequence, length))


def test_windows_start_with_zeros_and_end_with_the_sample(rng):
    data = _random_data(rng, [4, 8])
    w = windows(data.measured, data.sequence)
    np.testing.assert_array_equal(w[:, -1], data.measured)  # newest last
    # Sample 5 is the 2nd of sequence 1: four zero rows, then samples 4, 5 (oldest first).
    np.testing.assert_array_equal(w[5, :4], 0.0)
    np.testing.assert_array_equal(w[5, 4:], data.measured[4:6])
    np.testing.assert_array_equal(w[11], data.measured[6:12])


def test_select_sequences_and_empty_splits(tmp_path, rng):
    data = _random_data(rng, [3, 2, 4, 1])
    part = select_sequences(data, [False, True, False, True])
    np.testing.assert_array_equal(part.sequence, [0, 0, 1])
    np.testing.assert_array_equal(part.measured, data.measured[[3, 4, 9]])
    np.testing.assert_array_equal(part.point, data.point[[1, 3]])
    empty = select_sequences(data, np.zeros(4, bool))
    assert empty.measured.shape == (0, 6) and empty.num_sequences == 0
    assert windows(empty.measured, empty.sequence).shape == (0, 6, 6)
    loaded, _ = load_dataset(save_dataset(tmp_path / "empty.npz", empty, {}))
    _assert_same(loaded, empty)
    with pytest.raises(DatasetError, match="one flag per sequence"):
        select_sequences(data, [True, False])


def test_load_splits(tmp_path, rng):
    splits = {name: _random_data(rng, [2, 3]) for name in ("test_slow", "validation", "train")}
    for name, d in splits.items():
        save_dataset(tmp_path / f"{name}.npz", d, {"split": name})
    loaded = load_splits(tmp_path)
    assert list(loaded) == ["train", "validation", "test_slow"]
    for name, d in loaded.items():
        _assert_same(d, splits[name])
    with pytest.raises(DatasetError, match="no .npz calibration files"):
        load_splits(_empty_dir(tmp_path))
    with pytest.raises(DatasetError, match="directory not found"):
        load_splits(tmp_path / "absent")


def _empty_dir(tmp_path):
    path = tmp_path / "empty"
    path.mkdir()
    return path


def test_concatenate_renumbers_sequences(rng):
    a, b = _random_data(rng, [3, 2]), _random_data(rng, [4])
    c = concatenate([a, b])
    np.testing.assert_array_equal(c.sequence, [0, 0, 0, 1, 1, 2, 2, 2, 2])
    np.testing.assert_array_equal(c.measured, np.concatenate([a.measured, b.measured]))


# --- MATLAB layout -----------------------------------------------------------------------------


def _tests_struct(tests, column):
    """A MATLAB struct array (1, K) of tests, each field a row or column vector."""
    names = MATLAB_MEASURED + MATLAB_APPLIED
    struct = np.empty((1, len(tests)), dtype=[(n, object) for n in names])
    for i, test in enumerate(tests):
        for n in names:
            v = test[n]
            struct[0, i][n] = v.reshape(-1, 1) if column and isinstance(v, np.ndarray) else v
    return struct


def _matlab_tests(rng, lengths):
    names = MATLAB_MEASURED + MATLAB_APPLIED
    return [{n: rng.normal(0, 50, k).astype(np.float32).astype(np.float64) for n in names}
            for k in lengths]


@pytest.mark.parametrize("lengths", [[25], [7, 1, 30]])
@pytest.mark.parametrize("column", [False, True])
def test_matlab_round_trip(tmp_path, rng, lengths, column):
    tests = _matlab_tests(rng, lengths)
    path = tmp_path / "calib.mat"
    if len(tests) == 1:  # a plain dict saves as a 1 × 1 struct
        one = {n: (v.reshape(-1, 1) if column else v) for n, v in tests[0].items()}
        scipy.io.savemat(path, {"training_data_struct": one})
    else:
        scipy.io.savemat(path, {"training_data_struct": _tests_struct(tests, column)})
    data = load_matlab(path)
    assert data.num_sequences == len(lengths)
    np.testing.assert_array_equal(data.sequence, np.repeat(np.arange(len(lengths)), lengths))
    expected_m = np.concatenate([np.stack([t[n] for n in MATLAB_MEASURED], -1) for t in tests])
    expected_a = np.concatenate([np.stack([t[n] for n in MATLAB_APPLIED], -1) for t in tests])
    np.testing.assert_allclose(data.measured, expected_m, rtol=0, atol=MATLAB_ATOL)
    np.testing.assert_allclose(data.applied, expected_a, rtol=0, atol=MATLAB_ATOL)
    assert list(data.profile) == ["matlab"] * len(lengths)
    np.testing.assert_array_equal(data.point, -1)
    assert np.all(np.isnan(data.angle)) and np.all(np.isnan(data.height))
    # A MATLAB-loaded set saves and loads like any other (NaN grid metadata allowed).
    loaded, _ = load_dataset(save_dataset(tmp_path / "m.npz", data, {"source": "matlab"}))
    _assert_same(loaded, data)


def test_matlab_errors(tmp_path, rng):
    with pytest.raises(DatasetError, match="not found"):
        load_matlab(tmp_path / "absent.mat")

    other = tmp_path / "other.mat"
    scipy.io.savemat(other, {"something": np.ones(3)})
    with pytest.raises(DatasetError,
                       match=r"no variable 'training_data_struct'; found \['something'\]"):
        load_matlab(other)

    def write(tests, name):
        path = tmp_path / name
        scipy.io.savemat(path, {"training_data_struct": _tests_struct(tests, column=False)})
        return path

    tests = _matlab_tests(rng, [5, 6])
    names = MATLAB_MEASURED + MATLAB_APPLIED
    missing = np.empty((1, 2), dtype=[(n, object) for n in names if n != "Mz_applied"])
    for i in range(2):
        for n in missing.dtype.names:
            missing[0, i][n] = tests[i][n]
    path = tmp_path / "missing.mat"
    scipy.io.savemat(path, {"training_data_struct": missing})
    with pytest.raises(DatasetError, match=r"training_data_struct\(1\) has no field 'Mz_applied'"):
        load_matlab(path)

    unequal = [dict(t) for t in tests]
    unequal[1]["Fy_applied"] = unequal[1]["Fy_applied"][:4]
    with pytest.raises(DatasetError, match=r"training_data_struct\(2\) has fields of unequal"):
        load_matlab(write(unequal, "unequal.mat"))

    text = [dict(t) for t in tests]
    text[0]["Fz_measured"] = "abc"
    with pytest.raises(DatasetError, match=r"training_data_struct\(1\).Fz_measured is not numeric"):
        load_matlab(write(text, "text.mat"))

    nan = [dict(t) for t in tests]
    nan[1]["Mx_measured"] = nan[1]["Mx_measured"].copy()
    nan[1]["Mx_measured"][3] = np.nan
    with pytest.raises(DatasetError, match=r"training_data_struct\(2\).Mx_measured\(4\) = nan"):
        load_matlab(write(nan, "nan.mat"))

    matrix = [dict(t) for t in tests]
    matrix[0]["Fx_measured"] = np.ones((5, 2))
    with pytest.raises(DatasetError, match=r"Fx_measured has shape \(5, 2\)"):
        load_matlab(write(matrix, "matrix.mat"))

    not_struct = tmp_path / "cell.mat"
    scipy.io.savemat(not_struct, {"training_data_struct": np.ones((3, 3))})
    with pytest.raises(DatasetError, match="must be a struct array"):
        load_matlab(not_struct)
