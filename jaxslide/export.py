"""``jaxslide export``: a tuning run's gains and an estimator as one bundle for the robot.

Reads ``RUN/gains.json`` (the tuned SPEC §4 gains) and, where they sit beside it, the run's
``config.json`` (the controller's kind, speed bound and hysteresis; the estimator the gains were
tuned with; the seed) and ``report.json`` (the held-out objective before and after tuning), and
writes one bundle file in :mod:`jaxslide_runtime.bundle`'s format, which the runtime loads and
checks. The estimator is the run's unless given: ``--estimator ideal|raw`` (the sensor's own
reading), ``--estimator FILE.npz`` (LSTM weights from ``jaxslide estimator train`` or
``import-tflite``) or ``--tflite FILE`` (the published model, imported on the way).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from jaxslide_runtime import bundle as rt_bundle
from jaxslide_runtime import sliding_ds as rt

from jaxslide.config import ConfigError, check_gains, controller_from_dict
from jaxslide.config.read import read_json_object
from jaxslide.control.sliding_ds import SlidingDSGains

#: Estimator names ``--estimator`` takes besides a weights file.
NAMED_ESTIMATORS = ("ideal", "raw")


def read_gains(path: Path) -> SlidingDSGains:
    """The gains of ``gains.json`` (every SPEC §4 gain by name), checked against their ranges."""
    table = read_json_object(path, "gains file (gains.json from jaxslide tune)")
    known = {f.name for f in dataclasses.fields(SlidingDSGains)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{path}: unknown gain(s) {unknown}; gains are {sorted(known)}")
    for name, value in table.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: {name} = {value!r}: expected a number")
    return check_gains(SlidingDSGains(**{k: float(v) for k, v in table.items()}), str(path))


def git_commit(where: Path) -> str | None:
    """The commit of the git checkout holding ``where`` (with ``-dirty`` if it has local
    changes), or None outside one."""
    try:
        head = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        if head.returncode:
            return None
        dirty = subprocess.run(["git", "-C", str(where), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10)
        return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def runtime_params(controller) -> rt.ControllerParams:
    """The runtime's :class:`~jaxslide_runtime.sliding_ds.ControllerParams` (plain floats) of
    the simulator's (``jaxslide.control.sliding_ds.ControllerParams``, exact mode)."""
    def floats(tree, cls):
        return cls(**{f.name: float(getattr(tree, f.name)) for f in dataclasses.fields(cls)})

    return rt.ControllerParams(
        sliding=floats(controller.sliding, rt.SlidingDSGains),
        admittance=floats(controller.admittance, rt.AdmittanceGains),
        limits=floats(controller.limits, rt.RobotLimits),
        geometry=floats(controller.geometry, rt.BumperGeometry),
        kind=controller.kind, speed_bound=controller.speed_bound,
        hysteresis=bool(controller.hysteresis), time_step=float(controller.time_step))


def _estimator_arrays(estimator: str | None, tflite: str | None, run_estimator: str):
    """(kind, arrays, source) of the bundle's estimator."""
    if tflite is not None:
        from jaxslide.estimation.tflite_import import import_tflite
        from jaxslide.estimation.lstm import to_arrays
        return "lstm", to_arrays(import_tflite(tflite)), f"tflite:{Path(tflite).name}"
    if estimator is None:
        if run_estimator in NAMED_ESTIMATORS:
            return run_estimator, {}, "the tuning run's"
        raise ConfigError(f"the gains were tuned with estimator {run_estimator!r}; give the "
                          f"estimator to export with --estimator FILE.npz (LSTM weights), "
                          f"--tflite FILE, or --estimator ideal|raw")
    if estimator in NAMED_ESTIMATORS:
        return estimator, {}, "named"
    path = Path(estimator)
    if not path.is_file():
        raise ConfigError(f"--estimator {estimator}: expected {' or '.join(NAMED_ESTIMATORS)} or "
                          f"an LSTM weights file (.npz), and no such file exists")
    from jaxslide.estimation.lstm import load_weights, to_arrays
    return "lstm", to_arrays(load_weights(path)), f"weights:{path.name}"


def export(gains: str, out: str, estimator: str | None = None, tflite: str | None = None,
           log=print) -> str:
    """Write the bundle for ``gains`` (a gains.json) to ``out``; returns its SHA-256."""
    gains_path = Path(gains)
    if not gains_path.is_file():
        raise FileNotFoundError(f"--gains {gains}: no such file (a tuning run's gains.json)")
    if estimator is not None and tflite is not None:
        raise ConfigError("give --estimator or --tflite, not both")
    sliding = read_gains(gains_path)
    run = gains_path.parent
    config = (read_json_object(run / "config.json", "tuning config")
              if (run / "config.json").is_file() else None)
    report = (read_json_object(run / "report.json", "tuning report")
              if (run / "report.json").is_file() else None)
    source = (config or {}).get("source", {})
    controller = controller_from_dict(source.get("controller", {}))
    run_estimator = source.get("simulation", {}).get("estimator", "ideal")
    kind, arrays, est_source = _estimator_arrays(estimator, tflite, run_estimator)

    params = runtime_params(controller.replace(sliding=sliding))
    from jaxslide.cli import version

    provenance = {
        "jaxslide_version": version(),
        "git_commit": git_commit(Path(__file__).resolve().parent),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "gains_file": str(gains_path),
        "estimator_source": est_source,
        "tuned_with_estimator": run_estimator,
        "tuning_config": source or None,
        "seed": source.get("tune", {}).get("seed") if source else None,
        "objective_before": (report or {}).get("before", {}).get("objective"),
        "objective_after": (report or {}).get("after", {}).get("objective"),
        "tuning_method": (report or {}).get("method"),
    }
    provenance = json.loads(json.dumps(provenance, default=str))
    manifest = rt_bundle.build_manifest(params, kind, arrays, provenance,
                                        loop_rate=1.0 / params.time_step)
    digest = rt_bundle.write_bundle(out, manifest, {k: np.asarray(v) for k, v in arrays.items()})
    log(f"wrote {out}: {controller.kind} with {kind} estimator, sha256 {digest}")
    if config is None:
        log(f"note: no config.json beside {gains_path}: controller settings are the defaults "
            f"and the bundle records no tuning config")
    return digest
