"""The export bundle: one versioned, pickle-free file that carries a tuned controller to the robot.

``jaxslide export`` writes it; :func:`load_bundle` reads it on the robot and refuses anything it
cannot vouch for. The file is a NumPy ``.npz`` archive (a zip of ``.npy`` arrays, read with
``allow_pickle=False``) holding:

- ``manifest``: the UTF-8 bytes of a JSON object (uint8 array): the schema and its version, the
  controller (kind, speed bound, hysteresis, the SPEC §4 gains, the admittance gains), Qolo's
  command limits and bumper geometry, the loop rate, the sensor frame convention, the estimator
  (kind and the name, shape and dtype of each of its arrays), the provenance (jaxslide version,
  git commit, the tuning config, its seed, the tuning report's before/after objective) and
  ``content_sha256``;
- the estimator's arrays under their names (``lstm/kernel``, ...; :mod:`jaxslide_runtime.lstm`).

``content_sha256`` is the SHA-256 of the canonical manifest without that key (JSON with sorted
keys and no spaces) followed by every array in name order (its name, dtype, shape and C-order
bytes, each length-prefixed): it covers every value the runtime uses. It is an integrity check
(a truncated, corrupted or hand-edited file is refused), not a signature: whoever can write the
file can recompute it, so a tampered file with a recomputed hash is caught only by the range and
shape checks below.

Checks (each refusal is one :class:`BundleError` naming the field and the reason): a readable
archive with nothing but ``manifest`` and the declared arrays; schema name and version; the
hash; every manifest field present, of its type, finite and in range — the gains in their SPEC
§4 ranges with F_r ≤ F_a < F_n, the limits positive (min_speed ≤ 0) and inside Qolo's drive
limits, the geometry and the loop rate positive and plausible; the estimator's arrays of the
right shapes, float32 or float64, finite, with positive input and output scales.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import struct
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from jaxslide_runtime import lstm, qolo
from jaxslide_runtime.sliding_ds import (
    CONTROLLERS,
    SPEED_BOUNDS,
    AdmittanceGains,
    BumperGeometry,
    ControllerParams,
    RobotLimits,
    SlidingDSGains,
)

SCHEMA = "jaxslide-bundle"
SCHEMA_VERSION = 1
#: Estimators the runtime runs. ``ideal`` and ``raw`` both use the offset-removed sensor
#: reading's (F_x, F_y, M_z) as the contact wrench: on the robot there is no true wrench, so the
#: simulator's ideal estimator means "trust the sensor" (the name the tuning used is kept).
ESTIMATORS = ("lstm", "ideal", "raw")
#: The sensor frame convention the gains and the estimator assume (SPEC §1).
SENSOR_FRAME = qolo.SENSOR_FRAME

#: Plausible ranges of the fields that are not gains: (lo, hi), lo exclusive for those > 0.
GEOMETRY_RANGES = {"radius": (0.05, 1.0), "offset": (0.0, 1.0)}  # [m]
LOOP_RATE_RANGE = (10.0, 2000.0)  # [Hz]
#: Limits may be tightened by a bundle but never widened past Qolo's own (SPEC §1).
LIMIT_RANGES = {
    "min_speed": (qolo.MIN_SPEED, 0.0),
    "max_speed": (0.0, qolo.MAX_SPEED),
    "max_turn_rate": (0.0, qolo.MAX_TURN_RATE),
    "max_acceleration": (0.0, qolo.MAX_ACCELERATION),
    "max_angular_acceleration": (0.0, qolo.MAX_ANGULAR_ACCELERATION),
}
ADMITTANCE_RANGES = {"mass": (0.0, 1000.0), "damping": (0.0, 10000.0)}
#: The largest manifest accepted [bytes] (a tuning config is a few kB).
MAX_MANIFEST_BYTES = 4 * 1024 * 1024

_FLOAT_DTYPES = ("float32", "float64")

#: The widths of the paper's estimator (SPEC §8): the LSTM's units and each head's layers.
LSTM_UNITS = 12
LSTM_HEAD_WIDTHS = {"fx": (22, 18, 24, 1), "fy": (26, 24, 1), "mz": (16, 16, 1)}


def lstm_weight_shapes() -> dict[str, tuple]:
    """The LSTM's arrays (Keras layout, :mod:`jaxslide_runtime.lstm`) and their shapes."""
    channels, units = lstm.CHANNELS, LSTM_UNITS
    shapes = {"input_scale": (channels,), "output_scale": (3,),
              "lstm/kernel": (channels, 4 * units), "lstm/recurrent_kernel": (units, 4 * units),
              "lstm/bias": (4 * units,)}
    for head, widths in LSTM_HEAD_WIDTHS.items():
        width = units
        for k, features in enumerate(widths):
            shapes[f"{head}/dense_{k}/kernel"] = (width, features)
            shapes[f"{head}/dense_{k}/bias"] = (features,)
            width = features
    return shapes


class BundleError(ValueError):
    """A bundle the runtime refuses: the message names the file, the field and the reason."""


@dataclasses.dataclass(frozen=True)
class Bundle:
    """A loaded, checked bundle (see the module docstring).

    params: the controller (gains, limits, geometry, kind, speed bound, hysteresis, T_s)
    estimator: one of ESTIMATORS;  lstm: its weights (lstm.py layout, float64) or None
    loop_rate: [Hz];  sensor_frame: the frame convention;  provenance: where it came from
    manifest: the whole manifest;  sha256: ``content_sha256``
    """

    params: ControllerParams
    estimator: str
    lstm: dict[str, np.ndarray] | None
    loop_rate: float
    sensor_frame: str
    provenance: dict
    manifest: dict
    sha256: str


# ---------------------------------------------------------------------------------------------
# Hash and writing
# ---------------------------------------------------------------------------------------------


def canonical_json(value) -> bytes:
    """The manifest's hashed form: sorted keys, no spaces, UTF-8, no NaN."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False).encode("utf-8")


def content_hash(manifest: dict, arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 (hex) of the manifest without ``content_sha256`` and of every array."""
    h = hashlib.sha256()

    def chunk(data: bytes):
        h.update(struct.pack("<Q", len(data)))
        h.update(data)

    chunk(canonical_json({k: v for k, v in manifest.items() if k != "content_sha256"}))
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        chunk(name.encode("utf-8"))
        chunk(a.dtype.str.encode("ascii"))
        chunk(json.dumps(list(a.shape)).encode("ascii"))
        chunk(a.tobytes())
    return h.hexdigest()


def build_manifest(params: ControllerParams, estimator: str, arrays: dict[str, np.ndarray],
                   provenance: dict, loop_rate: float = qolo.CONTROL_RATE) -> dict:
    """The manifest for a controller, an estimator and its arrays (hash not yet set)."""
    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "controller": {
            "kind": params.kind,
            "speed_bound": params.speed_bound,
            "hysteresis": bool(params.hysteresis),
            "gains": {f.name: float(getattr(params.sliding, f.name))
                      for f in dataclasses.fields(SlidingDSGains)},
            "admittance": {f.name: float(getattr(params.admittance, f.name))
                           for f in dataclasses.fields(AdmittanceGains)},
        },
        "limits": {f.name: float(getattr(params.limits, f.name))
                   for f in dataclasses.fields(RobotLimits)},
        "geometry": {f.name: float(getattr(params.geometry, f.name))
                     for f in dataclasses.fields(BumperGeometry)},
        "loop": {"rate_hz": float(loop_rate)},
        "sensor": {"frame": SENSOR_FRAME, "channels": list(qolo.WRENCH_CHANNELS),
                   "location_force_threshold": qolo.LOCATION_FORCE_THRESHOLD},
        "estimator": {"kind": estimator,
                      "arrays": {k: {"shape": list(np.shape(v)), "dtype": str(np.asarray(v).dtype)}
                                 for k, v in sorted(arrays.items())}},
        "provenance": provenance,
    }


def write_bundle(path, manifest: dict, arrays: dict[str, np.ndarray]) -> str:
    """Write the bundle file (the hash is computed and stored here); returns the hash.

    The file is checked by :func:`load_bundle` before this returns, so a bundle that the
    runtime would refuse is never left behind: the error names the field, and the file is
    removed.
    """
    path = Path(path)
    arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    manifest = dict(manifest, content_sha256=content_hash(manifest, arrays))
    encoded = np.frombuffer(canonical_json(manifest), dtype=np.uint8)
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as f:  # an open file: np.savez would otherwise append ".npz"
        np.savez(f, manifest=encoded, **arrays)
    try:
        load_bundle(tmp)
    except BundleError as e:
        tmp.unlink()
        raise BundleError(str(e).replace(str(tmp), str(path))) from None
    tmp.replace(path)
    return manifest["content_sha256"]


# ---------------------------------------------------------------------------------------------
# Loading and checks
# ---------------------------------------------------------------------------------------------


def _read_archive(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    where = str(path)
    if not path.is_file():
        raise BundleError(f"{where}: no such file")
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()  # every member's CRC-32: a flipped bit in the data fails here
            if bad is not None:
                raise BundleError(f"{where}: member {bad!r} is corrupted (CRC mismatch)")
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except BundleError:
        raise
    except Exception as e:  # noqa: BLE001 - an untrusted file: zipfile and np.load raise
        # BadZipFile, ValueError, OSError, EOFError, KeyError, NotImplementedError (a flipped
        # version field), struct.error, zlib.error, ... and every one means "refused".
        reason = str(e).split("\n")[0] or type(e).__name__
        if "allow_pickle" in reason:
            reason = "it holds an object (pickled) array"
        raise BundleError(f"{where}: not a readable bundle ({reason})") from None
    if "manifest" not in arrays:
        raise BundleError(f"{where}: manifest: missing (not a {SCHEMA} file)")
    raw = arrays.pop("manifest")
    if raw.dtype != np.uint8 or raw.ndim != 1 or raw.size > MAX_MANIFEST_BYTES:
        raise BundleError(f"{where}: manifest: expected UTF-8 JSON bytes (uint8, 1-D, at most "
                          f"{MAX_MANIFEST_BYTES} bytes), got {raw.dtype} of shape {raw.shape}")
    try:
        manifest = json.loads(raw.tobytes().decode("utf-8"),
                              parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    except (UnicodeDecodeError, ValueError) as e:
        raise BundleError(f"{where}: manifest: not valid JSON ({e})") from None
    if not isinstance(manifest, dict):
        raise BundleError(f"{where}: manifest: expected a JSON object, got "
                          f"{type(manifest).__name__}")
    return manifest, arrays


def _field(where: str, table: Any, key: str, kind: type, section: str):
    if not isinstance(table, dict):
        raise BundleError(f"{where}: {section}: expected an object, got {type(table).__name__}")
    name = f"{section}.{key}" if section else key
    if key not in table:
        raise BundleError(f"{where}: {name}: missing")
    value = table[key]
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BundleError(f"{where}: {name} = {value!r}: expected a number")
        value = float(value)
        if not math.isfinite(value):
            raise BundleError(f"{where}: {name} = {value!r}: not finite")
    elif not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise BundleError(f"{where}: {name} = {value!r}: expected {kind.__name__}")
    return value


def _in_range(where: str, name: str, value: float, lo: float, hi: float,
              lo_open: bool = False) -> None:
    ok = (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        raise BundleError(f"{where}: {name} = {value!r} is outside the allowed range "
                          f"{'(' if lo_open else '['}{lo}, {hi}]")


def _numbers(where, table, ranges: dict, section: str, open_low=()) -> dict[str, float]:
    out = {}
    for key, (lo, hi) in ranges.items():
        value = _field(where, table, key, float, section)
        _in_range(where, f"{section}.{key}", value, lo, hi, lo_open=key in open_low)
        out[key] = value
    extra = sorted(set(table) - set(ranges))
    if extra:
        raise BundleError(f"{where}: {section}: unknown field(s) {extra}")
    return out


def _check_arrays(where: str, estimator: dict, kind: str, arrays: dict) -> dict | None:
    declared = _field(where, estimator, "arrays", dict, "estimator")
    expected = lstm_weight_shapes() if kind == "lstm" else {}
    if set(declared) != set(arrays):
        raise BundleError(f"{where}: estimator.arrays: declares {sorted(declared)} but the file "
                          f"holds {sorted(arrays)}")
    missing = sorted(set(expected) - set(arrays))
    if missing:
        raise BundleError(f"{where}: estimator {kind!r}: missing array(s) {missing}")
    extra = sorted(set(arrays) - set(expected))
    if extra:
        raise BundleError(f"{where}: estimator {kind!r}: unexpected array(s) {extra}")
    out = {}
    for name, shape in expected.items():
        a = arrays[name]
        spec = declared[name]
        if (not isinstance(spec, dict) or spec.get("shape") != list(a.shape)
                or spec.get("dtype") != str(a.dtype)):
            raise BundleError(f"{where}: estimator.arrays.{name}: declared {spec!r}, the file "
                              f"holds shape {list(a.shape)} dtype {a.dtype}")
        if str(a.dtype) not in _FLOAT_DTYPES:
            raise BundleError(f"{where}: {name}: dtype {a.dtype}, expected one of "
                              f"{list(_FLOAT_DTYPES)}")
        if a.shape != shape:
            raise BundleError(f"{where}: {name}: shape {a.shape}, expected {shape}")
        if not np.all(np.isfinite(a)):
            raise BundleError(f"{where}: {name}: holds {int(np.sum(~np.isfinite(a)))} "
                              f"non-finite value(s)")
        out[name] = np.asarray(a, np.float64)
    for name in ("input_scale", "output_scale"):
        if name in out and not np.all(out[name] > 0):
            raise BundleError(f"{where}: {name}: must be positive, got {out[name].tolist()}")
    return out or None


def check_manifest(manifest: dict, arrays: dict[str, np.ndarray], where: str = "bundle") -> Bundle:
    """The checks of :func:`load_bundle` on an already-read manifest and arrays."""
    schema = manifest.get("schema")
    if schema != SCHEMA:
        raise BundleError(f"{where}: schema = {schema!r}: not a {SCHEMA} file")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise BundleError(f"{where}: schema_version = {version!r}: this runtime reads version "
                          f"{SCHEMA_VERSION} (export the bundle again with a matching jaxslide)")
    stored = manifest.get("content_sha256")
    if not isinstance(stored, str):
        raise BundleError(f"{where}: content_sha256: missing")
    actual = content_hash(manifest, arrays)
    if stored != actual:
        raise BundleError(f"{where}: content_sha256: the contents hash to {actual[:16]}…, the "
                          f"file says {stored[:16]}… (corrupted or edited)")
    known = {"schema", "schema_version", "content_sha256", "controller", "limits", "geometry",
             "loop", "sensor", "estimator", "provenance"}
    extra = sorted(set(manifest) - known)
    if extra:
        raise BundleError(f"{where}: unknown field(s) {extra}")

    controller = _field(where, manifest, "controller", dict, "")
    kind = _field(where, controller, "kind", str, "controller")
    if kind not in CONTROLLERS:
        raise BundleError(f"{where}: controller.kind = {kind!r}: expected one of {list(CONTROLLERS)}")
    speed_bound = _field(where, controller, "speed_bound", str, "controller")
    if speed_bound not in SPEED_BOUNDS:
        raise BundleError(f"{where}: controller.speed_bound = {speed_bound!r}: expected one of "
                          f"{list(SPEED_BOUNDS)}")
    hysteresis = _field(where, controller, "hysteresis", bool, "controller")
    gains = _numbers(where, _field(where, controller, "gains", dict, "controller"),
                     qolo.GAIN_RANGES, "controller.gains")
    if gains["virtual_mass"] <= 0 or gains["max_contact_speed"] <= 0:
        raise BundleError(f"{where}: controller.gains: M and ξ_max must be positive")
    if not gains["release_force"] <= gains["activation_force"] < gains["force_limit"]:
        raise BundleError(
            f"{where}: controller.gains: need F_r ≤ F_a < F_n, got release_force = "
            f"{gains['release_force']}, activation_force = {gains['activation_force']}, "
            f"force_limit = {gains['force_limit']}")
    admittance = _numbers(where, _field(where, controller, "admittance", dict, "controller"),
                          ADMITTANCE_RANGES, "controller.admittance", open_low=("mass",))
    extra = sorted(set(controller) - {"kind", "speed_bound", "hysteresis", "gains", "admittance"})
    if extra:
        raise BundleError(f"{where}: controller: unknown field(s) {extra}")
    limits = _numbers(where, _field(where, manifest, "limits", dict, ""), LIMIT_RANGES, "limits",
                      open_low=("max_speed", "max_turn_rate", "max_acceleration",
                                "max_angular_acceleration"))
    geometry = _numbers(where, _field(where, manifest, "geometry", dict, ""), GEOMETRY_RANGES,
                        "geometry", open_low=("radius", "offset"))
    loop = _field(where, manifest, "loop", dict, "")
    rate = _field(where, loop, "rate_hz", float, "loop")
    _in_range(where, "loop.rate_hz", rate, *LOOP_RATE_RANGE)
    sensor = _field(where, manifest, "sensor", dict, "")
    frame = _field(where, sensor, "frame", str, "sensor")
    if frame != SENSOR_FRAME:
        raise BundleError(f"{where}: sensor.frame = {frame!r}: this runtime reads wrenches in "
                          f"{SENSOR_FRAME!r}")
    channels = _field(where, sensor, "channels", list, "sensor")
    if channels != list(qolo.WRENCH_CHANNELS):
        raise BundleError(f"{where}: sensor.channels = {channels!r}: expected "
                          f"{list(qolo.WRENCH_CHANNELS)}")
    estimator = _field(where, manifest, "estimator", dict, "")
    est_kind = _field(where, estimator, "kind", str, "estimator")
    if est_kind not in ESTIMATORS:
        raise BundleError(f"{where}: estimator.kind = {est_kind!r}: the runtime runs "
                          f"{list(ESTIMATORS)}")
    weights = _check_arrays(where, estimator, est_kind, arrays)
    provenance = _field(where, manifest, "provenance", dict, "")

    try:
        params = ControllerParams(
            sliding=SlidingDSGains(**gains), admittance=AdmittanceGains(**admittance),
            limits=RobotLimits(**limits), geometry=BumperGeometry(**geometry), kind=kind,
            speed_bound=speed_bound, hysteresis=hysteresis, time_step=1.0 / rate)
    except ValueError as e:  # the dataclasses' own checks (already implied by the above)
        raise BundleError(f"{where}: {e}") from None
    return Bundle(params=params, estimator=est_kind, lstm=weights, loop_rate=rate,
                  sensor_frame=frame, provenance=provenance, manifest=manifest, sha256=stored)


def load_bundle(path) -> Bundle:
    """Read and check a bundle file; raises :class:`BundleError` (see the module docstring)."""
    path = Path(path)
    manifest, arrays = _read_archive(path)
    return check_manifest(manifest, arrays, where=str(path))


def paper_bundle() -> Bundle:
    """The paper's gains (SPEC §4, §9) with the raw sensor as estimator, without a file: what
    the HIL and a first test on the robot run before any tuning."""
    manifest = build_manifest(ControllerParams(), "raw", {},
                              {"source": "the paper's gains (SPEC §4), built in"})
    manifest["content_sha256"] = content_hash(manifest, {})
    return check_manifest(manifest, {}, where="paper")
