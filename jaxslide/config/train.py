"""An estimator training config (``configs/estimator.toml``) → :class:`EstimatorTrainConfig`.

Three tables, every field optional::

    [data]       # where the calibration data comes from (one of):
    calibration = "calibration.toml"   # generate it with this calibration config (default)
    directory = "results/calibration"  # or read train.npz, validation.npz, test_*.npz
    matlab = ["tests.mat"]             # or the paper's MATLAB files (split 9:1 by test)

    [training]   # TrainingConfig (ranges: jaxslide.ranges.TRAINING)
    [svr]        # SVRConfig (ranges: jaxslide.ranges.SVR; 0 max_samples: no SVR)

Paths are relative to the config file. What the job does with them:
:mod:`jaxslide.estimation.train`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from jaxslide.config.read import as_float, load, sub_table
from jaxslide.ranges import SVR, TRAINING
from jaxslide.validate import ConfigError, check_entries, check_numbers, check_unknown

DATA_SOURCES = ("calibration", "directory", "matlab")


@dataclasses.dataclass(frozen=True)
class TrainingConfig:
    """LSTM training settings (see :mod:`jaxslide.estimation.train`)."""

    seed: int = 0
    epochs: int = 8
    batch_size: int = 256
    learning_rate: float = 3e-3
    final_learning_rate: float = 1e-4
    huber_delta: float = 1.0
    gradient_clip: float = 1.0
    steps_per_call: int = 200
    checkpoint_every: int = 1
    #: Validation share of the MATLAB tests (split by test, seeded); generated calibration
    #: data brings its own validation split.
    validation_fraction: float = 0.1


@dataclasses.dataclass(frozen=True)
class SVRConfig:
    """ν-SVR baseline settings: fit on ``max_samples`` random training samples (ν-SVR
    training is O(n²): 15–50 s for 3 × 5,000 samples on 2 CPU cores, depending on the kernel
    scale). For each output the kernel scale κ is chosen among ``kernel_scales`` by the error
    std on ``validation_samples`` random validation samples (the published models use
    κ = 0.56, MATLAB's heuristic on the paper's data). Box constraint ``c`` (absent: MATLAB
    ``fitrsvm``'s default, IQR(target) / 1.349, which the published models' α suggest)."""

    max_samples: int = 5000
    nu: float = 0.5
    c: float | None = None
    kernel_scales: tuple[float, ...] = (0.56, 1.0, 2.0, 4.0)
    validation_samples: int = 20000


@dataclasses.dataclass(frozen=True)
class EstimatorTrainConfig:
    source: str = "calibration"
    #: A path (calibration config or directory) or a tuple of MATLAB files; None for the
    #: built-in default calibration config.
    path: Any = None
    training: TrainingConfig = TrainingConfig()
    svr: SVRConfig = SVRConfig()

    def to_dict(self) -> dict:
        path = self.path
        if isinstance(path, tuple):
            path = [str(p) for p in path]
        elif path is not None:
            path = str(path)
        table = {"data": {"source": self.source, "path": path},
                 "training": dataclasses.asdict(self.training), "svr": dataclasses.asdict(self.svr)}
        return json.loads(json.dumps(table))  # JSON types: compares equal to a re-read file


def _data_source(data: dict[str, Any], base: Path):
    """(source, path) of the [data] table."""
    check_unknown("data", data, DATA_SOURCES)
    if len(data) > 1:
        raise ConfigError(f"data: give one of {list(DATA_SOURCES)}, got {sorted(data)}")
    if not data:
        return "calibration", None
    source, value = next(iter(data.items()))
    if source == "matlab":
        files = [value] if isinstance(value, str) else value
        if not isinstance(files, list) or not files or not all(isinstance(f, str) for f in files):
            raise ConfigError(f"data.matlab: expected a file name or a list of them, "
                              f"got {value!r}")
        return source, tuple(base / f for f in files)
    if not isinstance(value, str):
        raise ConfigError(f"data.{source}: expected a path, got {value!r}")
    return source, base / value


def train_config_from_dict(table: dict, base: Path | None = None) -> EstimatorTrainConfig:
    """Validated config; relative paths are resolved against ``base`` (the config's folder)."""
    check_unknown("estimator config", table, ("data", "training", "svr"))
    base = Path(".") if base is None else base
    source, path = _data_source(sub_table(table, "data", ""), base)
    training = TrainingConfig(**check_numbers("training", sub_table(table, "training", ""),
                                              TRAINING))
    if training.final_learning_rate > training.learning_rate:
        raise ConfigError(f"training.final_learning_rate = {training.final_learning_rate} must "
                          f"not exceed learning_rate = {training.learning_rate}")
    svr_table = sub_table(table, "svr", "")
    scales = svr_table.pop("kernel_scales", None)
    svr_kwargs = check_numbers("svr", svr_table, {k: r for k, r in SVR.items()
                                                  if k != "kernel_scales"})
    if scales is not None:
        r = SVR["kernel_scales"]
        if not isinstance(scales, list) or not scales:
            raise ConfigError(f"svr.kernel_scales: expected a non-empty list of numbers in "
                              f"{[r.lo, r.hi]}, got {scales!r}")
        check_entries("svr", "kernel_scales", scales, *r)
        svr_kwargs["kernel_scales"] = tuple(float(as_float(v)) for v in scales)
    return EstimatorTrainConfig(source=source, path=path, training=training,
                                svr=SVRConfig(**svr_kwargs))


def load_train_config(path) -> EstimatorTrainConfig:
    """Read and validate an estimator training config file; errors name the file."""
    return load(path, train_config_from_dict, base=Path(path).parent)
