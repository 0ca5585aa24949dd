"""Replay recorded simulations through the robot's runtime: the parity check of the deploy path.

``simulate(..., record=True)`` keeps, per control period, the raw F/T reading (offset included),
the planner's nominal command and the controller's output. :func:`replay` feeds the reading
and the nominal command of every period to a fresh :class:`jaxslide_runtime.runtime.Runtime`
per scenario (offset set to the simulated sensor's, as the runtime's start-up calibration
would measure it) and returns the runtime's commands, which :func:`compare` puts beside the
simulator's step by step. The runtime computes in float64; against a float64 simulation the
two agree to float rounding (``tests/deploy/test_replay_parity.py``), against the float32
simulation that tuning uses they differ by float32 rounding, amplified where a branch flips.
"""

from __future__ import annotations

import numpy as np
from jaxslide_runtime import bundle as rt_bundle
from jaxslide_runtime.runtime import Runtime, RuntimeFault

from jaxslide.export import runtime_params
from jaxslide.simulate import SimConfig, SimParams, simulate


def runtime_bundle(params: SimParams, estimator: str) -> rt_bundle.Bundle:
    """The bundle (in memory, checked like a file) of ``params``' controller and estimator."""
    arrays = {}
    if estimator == "lstm":
        from jaxslide.estimation.lstm import to_arrays
        arrays = to_arrays(params.estimator)
    elif estimator not in rt_bundle.ESTIMATORS:
        raise ValueError(f"the runtime runs estimators {list(rt_bundle.ESTIMATORS)}, "
                         f"got {estimator!r}")
    controller = runtime_params(params.controller)
    manifest = rt_bundle.build_manifest(controller, estimator, arrays, {"source": "replay"},
                                        loop_rate=1.0 / controller.time_step)
    manifest["content_sha256"] = rt_bundle.content_hash(manifest, arrays)
    return rt_bundle.check_manifest(manifest, arrays, where="replay bundle")


def sensor_offsets(params: SimParams, scenarios) -> np.ndarray:
    """(N, 6) the simulated sensor's offset per scenario [N, N·m]."""
    return (np.asarray(params.plant.sensor.offset_scale, np.float64)
            * np.asarray(scenarios.sensor_offset, np.float64))


def record(params: SimParams, scenarios, config: SimConfig):
    """The recorded trajectories (NumPy, float64) of ``simulate`` with ``record=True``."""
    import dataclasses

    import jax

    result = simulate(params, scenarios, dataclasses.replace(config, record=True))
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), result.trajectory)


def replay(bundle: rt_bundle.Bundle, trajectory, offsets: np.ndarray,
           sensor_wrench: str = "raw") -> dict[str, np.ndarray]:
    """Run the runtime over every recorded period of every scenario.

    trajectory: a recorded :class:`jaxslide.simulate.Trajectory` (N, T, ...);  offsets: (N, 6)
    sensor_wrench: "raw" feeds the F/T reading; "estimated" feeds the simulator's estimate as a
        reading (with the offset added back), for the ``ideal`` estimator, whose output is the
        true wrench plus noise, which no real reading holds
    Returns command (N, T, 2), faults (N, T) and active (N, T).
    """
    n, t = trajectory.time.shape
    commands = np.zeros((n, t, 2))
    faults = np.zeros((n, t), np.int64)
    active = np.zeros((n, t), bool)
    for i in range(n):
        runtime = Runtime(bundle)
        runtime.set_offset(offsets[i])
        runtime.reset(trajectory.nominal[i, 0])
        if sensor_wrench == "raw":
            wrench = trajectory.raw_wrench[i]
        else:
            wrench = np.zeros((t, 6))
            wrench[:, [0, 1, 5]] = trajectory.estimated_wrench[i]
            wrench = wrench + offsets[i]
        for k in range(t):
            out = runtime.step(wrench[k], trajectory.nominal[i, k], trajectory.time[i, k])
            commands[i, k] = out.linear, out.angular
            faults[i, k] = int(out.faults)
            active[i, k] = out.active
    return {"command": commands, "faults": faults, "active": active}


def compare(trajectory, replayed: dict[str, np.ndarray]) -> dict:
    """Step-by-step differences of the runtime's commands from the simulator's."""
    diff = np.abs(replayed["command"] - trajectory.command)
    return {"steps": int(diff.shape[0] * diff.shape[1]),
            "max_abs_difference": float(diff.max()),
            "median_abs_difference": float(np.median(diff)),
            "p999_abs_difference": float(np.quantile(diff, 0.999)),
            "steps_over_1e-6": int(np.sum(diff.max(-1) > 1e-6)),
            "faults": int(np.sum(replayed["faults"] != int(RuntimeFault.NONE))),
            "active_steps": int(np.sum(replayed["active"]))}
