"""The one validated boundary from config files (TOML) to pytrees (STYLE.md rule 4).

Every config file of every job is read here and nowhere else, and each bad value fails here,
before anything is traced, as one :class:`ConfigError` line naming the file, the field, the
value and the allowed range or choices:

- :mod:`.read` — the one reader (:func:`read_toml`): a missing file, a directory, unreadable
  or binary bytes, a TOML syntax error (with its line) each become one line naming the file;
- :mod:`.run` — run configs (``jaxslide simulate``, ``sensitivity``; ``configs/default.toml``);
- :mod:`.tune` — tune configs (``jaxslide tune``) and the command line's overrides;
- :mod:`.train` — estimator training configs (``jaxslide estimator train``);
- :mod:`.calibration` — calibration configs (``jaxslide estimator generate``).

Where the dataclasses live: the run config's parts (``SimConfig``, ``ScenarioConfig``,
``ControllerParams``, ``SlidingDSGains``) are the simulator's own inputs, built in code far
more often than from a file (experiments, tests, benchmarks), so they stay beside the code
they configure and only their parsing is here. The job configs (``TuneSettings``,
``TuneConfig``, ``TrainingConfig``, ``SVRConfig``, ``EstimatorTrainConfig``,
``CalibrationConfig``) exist to describe a job read from a file, so they live here with
their parser, and the jobs import them.

The allowed ranges are in :mod:`jaxslide.ranges`, one table per section, which the parser,
the dataclasses' ``__post_init__`` checks and the overrides all read.
"""

from jaxslide.config.calibration import (PROFILES, CalibrationConfig,
                                         calibration_config_from_dict, config_to_dict,
                                         load_calibration_config)
from jaxslide.config.read import read_toml
from jaxslide.config.run import (RunConfig, check_gains, controller_from_dict, gains_from_dict,
                                 load_run_config, run_config_from_dict,
                                 scenario_config_from_dict, simulation_from_dict)
from jaxslide.config.train import (DATA_SOURCES, EstimatorTrainConfig, SVRConfig,
                                   TrainingConfig, load_train_config, train_config_from_dict)
from jaxslide.config.tune import (METHODS, SCHEDULES, TuneConfig, TuneSettings,
                                  load_tune_config, tune_config_from_dict, with_overrides)
from jaxslide.validate import ConfigError

__all__ = [
    "ConfigError", "read_toml",
    "RunConfig", "run_config_from_dict", "load_run_config", "check_gains", "gains_from_dict",
    "controller_from_dict", "simulation_from_dict", "scenario_config_from_dict",
    "TuneConfig", "TuneSettings", "METHODS", "SCHEDULES", "tune_config_from_dict",
    "load_tune_config", "with_overrides",
    "TrainingConfig", "SVRConfig", "EstimatorTrainConfig", "DATA_SOURCES",
    "train_config_from_dict", "load_train_config",
    "CalibrationConfig", "PROFILES", "calibration_config_from_dict", "load_calibration_config",
    "config_to_dict",
]
