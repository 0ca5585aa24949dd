"""The runtime replays closed-loop simulations step by step (issue 12 §3).

Recorded ``simulate(..., record=True)`` runs (every behaviour, the ``lstm`` and ``ideal``
estimators, in float64) are fed, period by period, through
:class:`jaxslide_runtime.runtime.Runtime`: the sensor reading (offset included) and the
planner's nominal command in, the wheel command out. Each command must equal the simulator's to
:data:`REPLAY_ATOL`. The float32 difference (the precision tuning runs in) is measured by
``benchmarks/replay_parity.py``.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from jaxslide import replay
from jaxslide.model.scenarios import BEHAVIOURS, ScenarioConfig, generate_scenarios
from jaxslide.simulate import SimConfig, SimParams
from jaxslide.tune.sensitivity import as_float64
from tests.conftest import reference_dir

#: Largest difference of a runtime command from the float64 simulator's [m/s, rad/s].
REPLAY_ATOL = 1e-9
#: 24 scenarios × 2.5 s at 200 Hz = 12,000 control steps per estimator.
SCENARIOS = 24
HORIZON = 2.5


def lstm_weights():
    """The paper's published estimator where ../shared/reference has it, else random weights
    scaled to contact forces (the parity holds for any weights)."""
    path = reference_dir() / "qolo_bumper_lstm.tflite"
    if path.is_file():
        from jaxslide.estimation.tflite_import import import_tflite
        return import_tflite(path)
    from jaxslide.estimation.lstm import init_weights
    return init_weights(jax.random.PRNGKey(3), input_scale=np.full(6, 40.0),
                        output_scale=np.array([80.0, 80.0, 8.0]))


@pytest.mark.parametrize("estimator", ["ideal", "lstm"])
def test_replay_matches_float64_simulation(estimator):
    scenarios = generate_scenarios(ScenarioConfig(count=SCENARIOS, seed=11, speeds=(0.5, 0.75, 1.0, 1.25),
                                                  behaviour_weights=(1.0, 1.0, 1.0)))
    behaviours = set(np.asarray(scenarios.behaviour).tolist())
    assert behaviours == set(range(len(BEHAVIOURS))), "every behaviour in the batch"
    params = SimParams()
    if estimator == "lstm":
        params = dataclasses.replace(params, estimator=lstm_weights())
    config = SimConfig(horizon=HORIZON, estimator=estimator)
    with jax.enable_x64(True):
        scenarios64 = as_float64(scenarios)
        trajectory = replay.record(params, scenarios64, config)
    bundle = replay.runtime_bundle(params, estimator)
    offsets = replay.sensor_offsets(params, scenarios64)
    replayed = replay.replay(bundle, trajectory, offsets,
                             sensor_wrench="raw" if estimator == "lstm" else "estimated")
    stats = replay.compare(trajectory, replayed)
    assert stats["steps"] >= 10_000
    assert stats["faults"] == 0
    # The law acted on contacts in a good share of the steps: the parity covers the sliding.
    assert stats["active_steps"] > 0.1 * stats["steps"], stats
    worst = np.unravel_index(np.argmax(np.abs(replayed["command"] - trajectory.command).max(-1)),
                             trajectory.time.shape)
    assert stats["max_abs_difference"] <= REPLAY_ATOL, (stats, worst)
