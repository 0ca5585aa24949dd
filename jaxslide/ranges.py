"""The allowed range of every numeric config field, each defined once (STYLE.md rule 4).

One table per config section (the TOML table's name), field → :class:`Range`. The config
parser (:mod:`jaxslide.config`), the dataclasses' own checks (``SimConfig``,
``ScenarioConfig``, ``CalibrationConfig``) and the command-line overrides
(:func:`jaxslide.config.with_overrides`) all read these tables, so a bound changed here
changes everywhere. A field holding a list or a ``[low, high]`` pair has the range of each of
its entries.

This module imports nothing from jaxslide (only the robot runtime's constants), so that the simulator's dataclasses can check
against it without importing the parser (which imports them). Choice lists are not here:
each is the key set of the code that dispatches on it (``CONTROLLERS``, ``MODES``,
``ESTIMATORS``, ``BEHAVIOURS``, ...) or sits beside its config dataclass in
:mod:`jaxslide.config` (tune methods, data sources, calibration profiles).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from jaxslide_runtime import qolo


class Range(NamedTuple):
    """Closed interval [lo, hi] of a field; ``integer``: the field is an int."""

    lo: float
    hi: float
    integer: bool = False


#: [simulation] (``SimConfig``).
SIMULATION = {
    "horizon": Range(0.01, 600.0),  # [s]
    "substeps": Range(1, 64, True),
    "latency_steps": Range(0, 100, True),
    "unroll": Range(1, 64, True),  # control periods per loop iteration
}

#: [controller] (``ControllerParams``); its gains are :data:`GAIN_RANGES`.
CONTROLLER = {
    "temperature": Range(1e-4, 100.0),
}

#: [controller.gains]: the tunable range of each sliding-DS gain (SPEC §4), used by config
#: validation and as the tuner's and the sensitivity study's bounds. (lo, hi) pairs, all
#: floats. On top of these: F_r ≤ F_a ≤ F_n (:func:`jaxslide.config.check_gains`).
#: Defined in :mod:`jaxslide_runtime.qolo`, whose loader checks exported gains against them.
GAIN_RANGES = qolo.GAIN_RANGES

#: [scenarios] (``ScenarioConfig``).
SCENARIOS = {
    "count": Range(1, 1_000_000, True),
    "seed": Range(0, 2**31 - 1, True),
    "bystanders": Range(0, 16, True),
    "speeds": Range(0.05, 1.5),  # [m/s], each entry
    "speed_range": Range(0.05, 1.5),  # [m/s]
    "impact_angle_range": Range(-math.pi / 2, math.pi / 2),  # [rad]
    "pedestrian_weights": Range(0.0, 1e6),  # each entry
    "behaviour_weights": Range(0.0, 1e6),  # each entry
    "walking_speed_range": Range(0.0, 2.5),  # [m/s]
    "adversarial_step_speed": Range(0.5, 5.0),  # [m/s]
    "attractor_distance": Range(1.0, 50.0),  # [m]
    "approach_time": Range(0.2, 10.0),  # [s]
    "friction_range": Range(0.0, 1.5),
    "jitter": Range(0.0, 0.5),
    # The crowd family (family = "crowd").
    "crowd_size": Range(1, 63, True),  # pedestrians beside the target
    "adversary_fraction": Range(0.0, 1.0),
    "contact_distance_range": Range(1.5, 20.0),  # [m] driven before the target meets the bumper
}

#: [tune] (``TuneSettings``).
TUNE = {
    "steps": Range(1, 100_000, True),
    "learning_rate": Range(1e-6, 10.0),
    "gradient_clip": Range(1e-6, 1e6),
    "eval_count": Range(1, 1_000_000, True),
    "eval_every": Range(1, 100_000, True),
    "checkpoint_every": Range(1, 100_000, True),
    "seed": Range(0, 2**31 - 1, True),
    "population": Range(2, 1024, True),
    "sigma": Range(1e-3, 10.0),
    "scenario_clip": Range(0.01, 1.0),
    "screen": Range(0, 4096, True),
    "patience": Range(0, 100_000, True),
    "tolerance": Range(0.0, 1.0),
}

#: [objective] (``Objective``).
OBJECTIVE = {
    "cvar_fraction": Range(1e-3, 1.0),
}
#: Every entry of [objective.weights] (``ObjectiveWeights``).
OBJECTIVE_WEIGHT = Range(0.0, 1e6)

#: [training] of the estimator training config (``TrainingConfig``).
TRAINING = {
    "seed": Range(0, 2**31 - 1, True),
    "epochs": Range(1, 100_000, True),
    "batch_size": Range(1, 1 << 20, True),
    "learning_rate": Range(1e-7, 1.0),
    "final_learning_rate": Range(0.0, 1.0),
    "huber_delta": Range(1e-4, 1e4),
    "gradient_clip": Range(1e-6, 1e6),
    "steps_per_call": Range(1, 100_000, True),
    "checkpoint_every": Range(1, 100_000, True),
    "validation_fraction": Range(0.01, 0.5),
}

#: [svr] of the estimator training config (``SVRConfig``).
SVR = {
    "max_samples": Range(0, 200_000, True),
    "nu": Range(1e-3, 1.0),
    "c": Range(1e-6, 1e9),
    "validation_samples": Range(1, 10_000_000, True),
    "kernel_scales": Range(1e-3, 1e3),  # each entry
}

#: A calibration config's top-level fields (``CalibrationConfig``).
CALIBRATION = {
    "angle_count": Range(1, 64, True),
    # [rad]; the upper bound is the sensed arc, jaxslide.model.planar.ARC_HALF_WIDTH (a test
    # keeps the two equal: this module cannot import the model).
    "angle_half_width": Range(0.0, math.pi / 2),
    "heights": Range(-0.3, 0.3),  # [m], each entry
    "duration": Range(1.0, 600.0),  # [s]
    "repetitions": Range(1, 100, True),
    "test_repetitions": Range(1, 100, True),
    "validation_fraction": Range(0.01, 0.5),
    "seed": Range(0, 2**31 - 1, True),
    "push_force": Range(1.0, 2000.0),  # [N]
    "pull_force": Range(1.0, 2000.0),  # [N]
    "impulse_magnitudes": Range(1.0, 2000.0),  # [N], each entry
    "tangential_ratio": Range(0.0, 1.0),
    "reference_force_noise": Range(0.0, 100.0),  # [N]
    "reference_moment_noise": Range(0.0, 10.0),  # [N·m]
    "lag_substeps": Range(1, 64, True),
}
#: How many entries a calibration list field may have.
CALIBRATION_LENGTHS = {
    "heights": Range(1, 16, True),
    "impulse_magnitudes": Range(1, 16, True),
}

#: [sensor] of a calibration config (``BumperSensor``).
SENSOR = {
    "shell_mass": Range(0.0, 10.0), "bypass_base": Range(0.0, 1.0),
    "bypass_side": Range(0.0, 1.0), "bypass_stiffening": Range(0.0, 1.0),
    "stiffening_force": Range(1.0, 1e4), "bypass_moment": Range(0.0, 1.0),
    "lag": Range(0.0, 1.0), "crosstalk": Range(0.0, 1.0), "force_noise": Range(0.0, 100.0),
    "moment_noise": Range(0.0, 10.0), "offset_scale": Range(0.0, 1000.0),
    "contact_height": Range(-0.5, 0.5),
}

#: [geometry] of a calibration config (``BumperGeometry``) [m].
GEOMETRY = {
    "radius": Range(0.05, 2.0),
    "offset": Range(-2.0, 2.0),
}

#: [plant.robot] (``RobotBody``): a wheelchair-sized platform, with or without its rider.
ROBOT = {
    "mass": Range(5.0, 500.0),  # [kg]
    "rider_mass": Range(0.0, 200.0),  # [kg]
    "yaw_inertia": Range(0.05, 200.0),  # [kg·m²]
}

#: [plant.servo] (``WheelServo``).
SERVO = {
    "speed_bandwidth": Range(0.1, 500.0),  # k_v [1/s]
    "turn_bandwidth": Range(0.1, 500.0),  # k_ω [1/s]
    "max_drive_force": Range(1.0, 5000.0),  # F_max [N]
    "max_drive_torque": Range(0.1, 2000.0),  # τ_max [N·m]
    "speed_integral_gain": Range(0.0, 5000.0),  # k_i [1/s²]
    "turn_integral_gain": Range(0.0, 5000.0),  # k_iω [1/s²]
    "windup_gain": Range(0.0, 100.0),  # c_aw [-]
}

#: [plant.contact] (``ContactModel``).
CONTACT = {
    "padding_stiffness": Range(10.0, 1e7),  # [N/m]
    "damping_ratio": Range(0.0, 100.0),  # β [s/m]
    "onset_width": Range(1e-6, 0.05),  # w [m]
    "friction_speed": Range(1e-5, 1.0),  # ε [m/s]
}

#: [plant.pedestrian] (``PedestrianModel``): factors on the generator's pedestrians [-]; a
#: decade either way covers the spread of human stance and tissue properties.
PEDESTRIAN = {
    "stance_stiffness": Range(0.1, 10.0),
    "stance_damping": Range(0.1, 10.0),
    "max_force": Range(0.1, 10.0),
    "body_stiffness": Range(0.1, 10.0),
    "friction": Range(0.0, 5.0),
}

#: The plant file's tables (``PlantParams``'s fields) and their fields' ranges: a plant file,
#: a config's [plant] tables and ``--plant`` are all checked against these.
PLANT = {"robot": ROBOT, "servo": SERVO, "contact": CONTACT, "sensor": SENSOR,
         "geometry": GEOMETRY, "pedestrian": PEDESTRIAN}

#: [plant.loop] of a plant file: the control loop's properties that are the real robot's
#: rather than the controller's (applied to ``SimConfig``).
LOOP = {
    "latency_steps": SIMULATION["latency_steps"],  # command latency [5 ms control periods]
}
