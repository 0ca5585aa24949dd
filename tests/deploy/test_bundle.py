"""The export bundle: written by ``jaxslide export``, checked by the runtime's loader (issue 12 §2).

Every damaged or invalid bundle must be refused with one BundleError naming the field and the
reason; a bundle is accepted only if every value the runtime uses is what was exported.
"""

from __future__ import annotations

import json
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
from jaxslide_runtime import bundle as rt_bundle
from jaxslide_runtime import qolo
from jaxslide_runtime.bundle import BundleError, content_hash, load_bundle

from jaxslide.cli import main
from jaxslide.estimation.lstm import init_weights, save_weights, to_arrays

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_bundle")

#: Random single-bit flips anywhere in the file, per test run.
BIT_FLIPS = 300

TUNED = {"virtual_mass": 0.5, "tangential_damping": 0.0, "normal_damping": 3.0,
         "force_limit": 30.0, "activation_force": 15.0, "max_contact_speed": 0.8,
         "release_force": 10.0}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A tuning run's outputs: gains.json, config.json and report.json, and LSTM weights."""
    import jax

    d = tmp_path_factory.mktemp("run")
    (d / "gains.json").write_text(json.dumps(TUNED))
    (d / "config.json").write_text(json.dumps({"source": {
        "controller": {"hysteresis": True, "gains": {"force_limit": 45.0}},
        "simulation": {"estimator": "ideal"}, "tune": {"method": "adam", "seed": 7}}}))
    (d / "report.json").write_text(json.dumps({"method": "adam", "before": {"objective": 2.5},
                                               "after": {"objective": 1.25}}))
    save_weights(d / "lstm.npz", init_weights(jax.random.PRNGKey(0)), source="test")
    return d


@pytest.fixture(scope="module")
def lstm_bundle(run_dir):
    out = run_dir / "bundle.npz"
    assert main(["export", "--gains", str(run_dir / "gains.json"), "--estimator",
                 str(run_dir / "lstm.npz"), "--out", str(out)]) == 0
    return out


def test_export_round_trip(run_dir, lstm_bundle):
    b = load_bundle(lstm_bundle)
    for name, value in TUNED.items():
        assert getattr(b.params.sliding, name) == value
    assert b.params.hysteresis is True  # from the tuning config
    assert b.estimator == "lstm" and b.loop_rate == qolo.CONTROL_RATE
    import jax

    expected = to_arrays(init_weights(jax.random.PRNGKey(0)))
    assert set(b.lstm) == set(expected)
    for k, v in expected.items():
        np.testing.assert_array_equal(b.lstm[k], v)
    p = b.provenance
    assert p["seed"] == 7 and p["objective_before"] == 2.5 and p["objective_after"] == 1.25
    assert p["tuning_method"] == "adam" and p["tuning_config"]["tune"]["seed"] == 7
    assert p["jaxslide_version"] and "created" in p
    assert b.sensor_frame == qolo.SENSOR_FRAME
    assert b.params.limits.max_speed == qolo.MAX_SPEED


def test_export_named_estimators_and_defaults(run_dir, tmp_path):
    for name in ("ideal", "raw"):
        out = tmp_path / f"{name}.npz"
        assert main(["export", "--gains", str(run_dir / "gains.json"), "--estimator", name,
                     "--out", str(out)]) == 0
        b = load_bundle(out)
        assert b.estimator == name and b.lstm is None
    # No --estimator: the tuning run's (ideal here).
    out = tmp_path / "default.npz"
    assert main(["export", "--gains", str(run_dir / "gains.json"), "--out", str(out)]) == 0
    assert load_bundle(out).estimator == "ideal"


def test_export_refuses_bad_inputs(run_dir, tmp_path, capsys):
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps(dict(TUNED, force_limit=99.0)))
    assert main(["export", "--gains", str(gains), "--out", str(tmp_path / "b.npz")]) == 2
    err = capsys.readouterr().err
    assert "force_limit" in err and "99" in err
    assert not (tmp_path / "b.npz").exists()
    assert main(["export", "--gains", str(run_dir / "gains.json"), "--estimator", "svr",
                 "--out", str(tmp_path / "b.npz")]) == 2
    assert "--estimator svr" in capsys.readouterr().err
    assert main(["export", "--gains", str(tmp_path / "nope.json"),
                 "--out", str(tmp_path / "b.npz")]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.skipif(not (Path(__file__).parents[2].parent / "shared" / "reference" /
                         "qolo_bumper_lstm.tflite").is_file(),
                    reason="../shared/reference/qolo_bumper_lstm.tflite is absent")
def test_export_tflite(run_dir, tmp_path):
    tflite = Path(__file__).parents[2].parent / "shared" / "reference" / "qolo_bumper_lstm.tflite"
    out = tmp_path / "published.npz"
    assert main(["export", "--gains", str(run_dir / "gains.json"), "--tflite", str(tflite),
                 "--out", str(out)]) == 0
    b = load_bundle(out)
    assert b.estimator == "lstm" and b.provenance["estimator_source"].startswith("tflite:")


# ---------------------------------------------------------------------------------------------
# Refusals
# ---------------------------------------------------------------------------------------------


def _read(path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    manifest = json.loads(arrays.pop("manifest").tobytes())
    return manifest, arrays


def _write(path, manifest, arrays, rehash=True, **extra):
    if rehash:
        manifest = dict(manifest, content_sha256=content_hash(manifest, arrays))
    raw = np.frombuffer(json.dumps(manifest).encode(), np.uint8)
    with open(path, "wb") as f:
        np.savez(f, manifest=raw, **arrays, **extra)
    return path


def _set(manifest, dotted, value):
    m = json.loads(json.dumps(manifest))
    *parents, leaf = dotted.split(".")
    node = m
    for p in parents:
        node = node[p]
    if value is _DELETE:
        del node[leaf]
    else:
        node[leaf] = value
    return m


_DELETE = object()

# (what is changed, the change, words the refusal must contain).
MANIFEST_CASES = [
    ("wrong schema", ("schema", "something-else"), "schema"),
    ("wrong version", ("schema_version", 2), "schema_version = 2"),
    ("version as text", ("schema_version", "1"), "schema_version"),
    ("missing gains", ("controller.gains", _DELETE), "controller.gains: missing"),
    ("missing one gain", ("controller.gains.force_limit", _DELETE), "force_limit: missing"),
    ("missing limits", ("limits", _DELETE), "limits: missing"),
    ("gain out of range", ("controller.gains.virtual_mass", 0.1), "virtual_mass = 0.1"),
    ("gain too large", ("controller.gains.max_contact_speed", 1.5), "max_contact_speed = 1.5"),
    ("gain as text", ("controller.gains.normal_damping", "0.5"), "normal_damping"),
    ("gain as bool", ("controller.gains.normal_damping", True), "normal_damping"),
    ("F_n not above F_a", ("controller.gains.force_limit", 15.0), "F_a < F_n"),
    ("F_r above F_a", ("controller.gains.release_force", 20.0), "F_r ≤ F_a"),
    ("negative limit", ("limits.max_acceleration", -1.0), "max_acceleration = -1.0"),
    ("zero limit", ("limits.max_speed", 0.0), "max_speed = 0.0"),
    ("limit beyond Qolo", ("limits.max_speed", 3.0), "max_speed = 3.0"),
    ("min speed positive", ("limits.min_speed", 0.2), "min_speed = 0.2"),
    ("geometry", ("geometry.radius", -0.3), "geometry.radius"),
    ("loop rate", ("loop.rate_hz", 0.0), "loop.rate_hz"),
    ("sensor frame", ("sensor.frame", "x_S = x_R"), "sensor.frame"),
    ("controller kind", ("controller.kind", "pid"), "controller.kind = 'pid'"),
    ("estimator kind", ("estimator.kind", "svr"), "estimator.kind = 'svr'"),
    ("unknown field", ("surprise", 1), "unknown field"),
    ("unknown gain", ("controller.gains.gain_x", 1.0), "unknown field"),
    ("wrong declared shape", ("estimator.arrays.lstm/bias", {"shape": [47], "dtype": "float32"}),
     "estimator.arrays.lstm/bias"),
]


@pytest.mark.parametrize("what, change, words", MANIFEST_CASES, ids=[c[0] for c in MANIFEST_CASES])
def test_refuses_invalid_manifest_even_with_a_valid_hash(lstm_bundle, tmp_path, what, change, words):
    manifest, arrays = _read(lstm_bundle)
    bad = _write(tmp_path / "bad.npz", _set(manifest, *change), arrays)
    with pytest.raises(BundleError, match=None) as e:
        load_bundle(bad)
    assert words in str(e.value), str(e.value)
    assert str(bad) in str(e.value)


ARRAY_CASES = [
    ("NaN weight", lambda a: a.__setitem__("lstm/kernel", _with(a["lstm/kernel"], 0, np.nan)),
     "lstm/kernel: holds 1 non-finite"),
    ("inf weight", lambda a: a.__setitem__("fx/dense_0/bias", _with(a["fx/dense_0/bias"], 3, np.inf)),
     "fx/dense_0/bias: holds 1 non-finite"),
    ("wrong LSTM shape", lambda a: a.__setitem__("lstm/recurrent_kernel",
                                                 np.zeros((12, 40), np.float32)),
     "lstm/recurrent_kernel: shape (12, 40), expected (12, 48)"),
    ("missing array", lambda a: a.pop("mz/dense_2/kernel"), "missing array(s) ['mz/dense_2/kernel']"),
    ("extra array", lambda a: a.__setitem__("evil", np.zeros(3, np.float32)), "unexpected array"),
    ("integer weights", lambda a: a.__setitem__("lstm/bias", np.zeros(48, np.int32)), "dtype int32"),
    ("zero scale", lambda a: a.__setitem__("input_scale", np.zeros(6, np.float32)),
     "input_scale: must be positive"),
]


def _with(a, index, value):
    a = a.copy()
    a.flat[index] = value
    return a


@pytest.mark.parametrize("what, change, words", ARRAY_CASES, ids=[c[0] for c in ARRAY_CASES])
def test_refuses_invalid_arrays_even_with_a_valid_hash(lstm_bundle, tmp_path, what, change, words):
    manifest, arrays = _read(lstm_bundle)
    change(arrays)
    manifest = _set(manifest, "estimator.arrays", {k: {"shape": list(v.shape), "dtype": str(v.dtype)}
                                                    for k, v in arrays.items()})
    bad = _write(tmp_path / "bad.npz", manifest, arrays)
    with pytest.raises(BundleError) as e:
        load_bundle(bad)
    assert words in str(e.value), str(e.value)


def test_refuses_tampering_and_wrong_hashes(lstm_bundle, tmp_path):
    manifest, arrays = _read(lstm_bundle)
    # A gain edited in range, hash left as it was.
    edited = _set(manifest, "controller.gains.force_limit", 60.0)
    with pytest.raises(BundleError, match="content_sha256: the contents hash to"):
        load_bundle(_write(tmp_path / "a.npz", edited, arrays, rehash=False))
    # A weight edited, hash left as it was.
    arrays2 = dict(arrays, **{"lstm/bias": arrays["lstm/bias"] + np.float32(1e-3)})
    with pytest.raises(BundleError, match="content_sha256"):
        load_bundle(_write(tmp_path / "b.npz", manifest, arrays2, rehash=False))
    # Hash recomputed wrongly: over the old contents, over the manifest alone, or garbage.
    for wrong in (manifest["content_sha256"], content_hash(edited, {}), "0" * 64, 42):
        with pytest.raises(BundleError, match="content_sha256"):
            load_bundle(_write(tmp_path / "c.npz", dict(edited, content_sha256=wrong), arrays,
                               rehash=False))
    # No hash at all.
    bare = {k: v for k, v in edited.items() if k != "content_sha256"}
    with pytest.raises(BundleError, match="content_sha256: missing"):
        load_bundle(_write(tmp_path / "d.npz", bare, arrays, rehash=False))


def test_refuses_truncated_files(lstm_bundle, tmp_path):
    data = lstm_bundle.read_bytes()
    bad = tmp_path / "t.npz"
    for size in (0, 1, 10, 100, len(data) // 3, len(data) // 2, len(data) - 22, len(data) - 1):
        bad.write_bytes(data[:size])
        with pytest.raises(BundleError) as e:
            load_bundle(bad)
        assert str(bad) in str(e.value)


def test_bit_flips_are_refused_or_change_nothing(lstm_bundle, tmp_path):
    """A flipped bit in the data (the manifest, an array) is refused; one in the zip's own
    bookkeeping (a timestamp, a version field) either breaks the archive (refused) or leaves
    every value as exported (accepted as the same bundle). Never a different bundle."""
    data = bytearray(lstm_bundle.read_bytes())
    good = load_bundle(lstm_bundle)
    rng = np.random.default_rng(0)
    bad = tmp_path / "f.npz"
    refused = same = 0
    with zipfile.ZipFile(lstm_bundle) as z:
        members = z.infolist()
    data_ranges = []
    for i in members:  # the data follows the local header (its own name and extra lengths)
        name_len, extra_len = struct.unpack_from("<HH", data, i.header_offset + 26)
        start = i.header_offset + 30 + name_len + extra_len
        data_ranges.append((start, start + i.compress_size))
    positions = rng.integers(0, len(data), BIT_FLIPS)
    # Half of the flips land in member data, where every one must be refused.
    in_data = np.concatenate([rng.integers(lo, hi, BIT_FLIPS // (2 * len(data_ranges)) + 1)
                              for lo, hi in data_ranges])
    for k, pos in enumerate(np.concatenate([positions, in_data])):
        flipped = bytearray(data)
        flipped[pos] ^= 1 << int(rng.integers(0, 8))
        bad.write_bytes(bytes(flipped))
        try:
            b = load_bundle(bad)
        except BundleError as e:
            assert str(bad) in str(e)
            refused += 1
            continue
        assert k < len(positions), f"a flip at byte {pos}, in member data, was accepted"
        assert b.sha256 == good.sha256 and b.manifest == good.manifest
        for name in good.lstm:
            np.testing.assert_array_equal(b.lstm[name], good.lstm[name])
        same += 1
    assert refused >= len(in_data)


def test_refuses_pickles_and_other_files(lstm_bundle, tmp_path):
    manifest, arrays = _read(lstm_bundle)
    obj = tmp_path / "pickle.npz"
    with open(obj, "wb") as f:
        np.savez(f, manifest=np.frombuffer(json.dumps(manifest).encode(), np.uint8),
                 payload=np.array([{"a": 1}], dtype=object), **arrays)
    with pytest.raises(BundleError, match="object"):
        load_bundle(obj)
    other = tmp_path / "weights.npz"
    save_weights(other, init_weights(__import__("jax").random.PRNGKey(1)))
    with pytest.raises(BundleError, match="manifest: missing"):
        load_bundle(other)
    text = tmp_path / "gains.json"
    text.write_text("{}")
    with pytest.raises(BundleError, match="not a readable bundle"):
        load_bundle(text)
    with pytest.raises(BundleError, match="no such file"):
        load_bundle(tmp_path / "absent.npz")
    raw = np.frombuffer(b"[1, 2]", np.uint8)
    listy = tmp_path / "list.npz"
    with open(listy, "wb") as f:
        np.savez(f, manifest=raw)
    with pytest.raises(BundleError, match="expected a JSON object"):
        load_bundle(listy)
    nan = tmp_path / "nan.npz"
    with open(nan, "wb") as f:
        np.savez(f, manifest=np.frombuffer(b'{"schema": NaN}', np.uint8))
    with pytest.raises(BundleError, match="not valid JSON"):
        load_bundle(nan)


def test_paper_bundle():
    b = rt_bundle.paper_bundle()
    assert b.estimator == "raw"
    assert b.params.sliding.force_limit == qolo.PAPER_GAINS["force_limit"]


def test_the_two_packages_share_qolo_constants():
    """The JAX package reads the runtime's constants: defaults and shapes agree by construction
    and are checked here against the SPEC §1 / §4 values."""
    from jaxslide import geometry
    from jaxslide.control import sliding_ds as jsds
    from jaxslide.estimation import lstm
    from jaxslide.ranges import GAIN_RANGES

    assert (geometry.QOLO_BUMPER_RADIUS, geometry.QOLO_BUMPER_OFFSET) == (0.33, 0.2425)
    assert jsds.RobotLimits().max_turn_rate == pytest.approx(4.124 / 3.5)
    assert jsds.SlidingDSGains().force_limit == 45.0 and jsds.CONTROL_PERIOD == 1 / 200
    assert GAIN_RANGES is qolo.GAIN_RANGES
    assert rt_bundle.lstm_weight_shapes() == lstm.weight_shapes()
