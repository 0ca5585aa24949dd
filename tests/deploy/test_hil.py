"""Hardware in the loop without hardware (issue 12 §6): the runtime as its own process, its
real Rokubi driver on a pseudo-terminal and its real DAC encoding, around the planar plant or
(``--plant mujoco``, issue 13) MuJoCo's C engine.

Lockstep mode (deterministic). With the paper's gains, Experiment A collisions slide at
F_n ± 20 N after the transient and pass the pedestrian, as the JAX simulation of the same
scenario does; with the gains of the H100 tuning run (benchmarks/results/tune_gpu_h100,
exported) the robot passes and the HIL run reproduces the JAX simulation, which for those gains
does not hold F_n ± 20 N in these head-on collisions (README, "Deploying on Qolo"). Each
injected fault ends in a stopped robot within the stated periods, with the fault in the log and
the cycles logged before it intact. On MuJoCo the robot runs, contacts and slides with its
commands inside Qolo's limits, and the run differs from the MJX simulation of the same model as
the planar run differs from the planar simulation: by the start from rest.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from jaxslide_runtime import qolo
from jaxslide_runtime.drivers import qolo_wheels
from jaxslide_runtime.log import read_log

from jaxslide.export import export
from jaxslide.hil import FAULTS, HilScenario, run_hil

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_hil")

#: The sliding force band of the issue: F_n ± this [N], after the transient.
BAND = 20.0
#: The HIL run and the JAX simulation of the same scenario: largest differences accepted in the
#: peak force [N] and the mean sliding force [N]. They differ by design: the HIL robot starts
#: from rest (the simulator's scenarios start already driving), frames carry float32, the
#: offset is the runtime's own calibration and the DAC quantises the command.
PEAK_DIFFERENCE = 25.0
MEAN_DIFFERENCE = 10.0
#: Faults end in a zero command within: detection (3 periods for a silent or garbled sensor),
#: then the controlled stop at the acceleration limits from the command at the fault, then the
#: loop's force-zero margin (3 periods).
DETECTION_PERIODS = 3
MARGIN_PERIODS = 3
#: Faults answered by zero at once (e-stop, SIGTERM, SIGKILL): periods to a zero command.
IMMEDIATE_PERIODS = 2
#: Periods of cycles a SIGKILL may lose (the log's flush interval, 0.5 s, plus scheduling).
KILL_LOSS_PERIODS = 150

#: HIL on MuJoCo C against the MJX simulation (Experiment A, paper gains, 1 m/s, lockstep).
#: Measured on the 2-core CPU (seeds 0 and 1; 0.75 and 1.25 m/s in brackets): peak +0.57 N
#: (+0.11, +1.5), mean sliding force -3.6 and -3.9 N (+0.1, -6.3), transient within one
#: period, contact later by 0.280 s (0.215, 0.345). The planar HIL run differs from the planar
#: simulation by as much (README), so these are the start from rest, not the engine: the
#: contact comes later by the lost ramp v / (2 a) (0.25 s at 1 m/s, a the runtime's 2 m/s²)
#: plus the command latency and the servos' lag (0.03 s); the mean moves with it because the
#: robot turns for less time before the pedestrian's centre. The bounds: a few times what was
#: measured, well under the quantities themselves (a 375 N peak, a 45 N sliding force).
MUJOCO_PEAK_DIFFERENCE = 5.0  # [N]
MUJOCO_MEAN_DIFFERENCE = 6.0  # [N]
MUJOCO_TRANSIENT_DIFFERENCE = 2 * qolo.CONTROL_PERIOD  # [s]
#: Latest contact beyond the lost ramp [s] (measured 0.030 s).
MUJOCO_ONSET_SLACK = 0.06

#: The gains of a real tuning run (the H100 run of configs/tune_gpu.toml).
TUNED_GAINS = Path(__file__).parents[2] / "benchmarks/results/tune_gpu_h100/gains.json"


@pytest.fixture(scope="module")
def tuned_bundle(tmp_path_factory):
    out = tmp_path_factory.mktemp("tuned") / "tuned.npz"
    export(str(TUNED_GAINS), str(out), estimator="raw", log=lambda *_: None)
    return str(out)


@pytest.mark.parametrize("gains, speed", [
    ("paper", 0.75), pytest.param("paper", 1.25, marks=pytest.mark.slow),
    pytest.param("tuned", 1.0, marks=pytest.mark.slow)])
def test_hil_reproduces_the_simulated_sliding(gains, speed, tuned_bundle, tmp_path):
    bundle = "paper" if gains == "paper" else tuned_bundle
    summary = run_hil(bundle, HilScenario(speed=speed, horizon=6.0), tmp_path)
    hil, ref = summary["hil"], summary["jax"]
    assert summary["runtime_exit_code"] == 0, (tmp_path / "runtime.stderr").read_text()
    for run in (hil, ref):
        assert run["settled"] == 1.0 and run["passed"], run
        if gains == "paper":
            assert abs(run["mean_force"] - qolo.PAPER_GAINS["force_limit"]) <= BAND, run
    diff = summary["differences"]
    assert abs(diff["peak_force"]) <= PEAK_DIFFERENCE, diff
    assert abs(diff["mean_force"]) <= MEAN_DIFFERENCE, diff
    log = read_log(tmp_path / "runtime.jsonl")
    assert log.skipped == 0 and not [e for e in log.events if e["event"] == "fault"]


def _stop_bound(command) -> int:
    """Periods of a controlled stop from ``command`` (v, ω) at Qolo's acceleration limits."""
    v, w = command
    return math.ceil(max(abs(v) / (qolo.MAX_ACCELERATION * qolo.CONTROL_PERIOD),
                         abs(w) / (qolo.MAX_ANGULAR_ACCELERATION * qolo.CONTROL_PERIOD)))


EXPECTED = {"silent": "loop.WATCHDOG", "nan": "loop.WATCHDOG", "bitflip": "loop.WATCHDOG",
            "garbage": "loop.WATCHDOG", "reset": "loop.SENSOR_FAULT", "overrun": "loop.LATE",
            "estop": "loop.ESTOP", "sigterm": "SIGTERM", "sigkill": "SIGKILL"}


@pytest.mark.parametrize("fault", [f for f in FAULTS if f != "none"])
def test_each_fault_ends_in_a_stopped_robot(fault, tmp_path):
    fault_at = 2.0  # in the sliding phase of the 1 m/s collision
    summary = run_hil("paper", HilScenario(speed=1.0, horizon=3.5), tmp_path, fault=fault,
                      fault_at=fault_at, compare=False)
    import numpy as np

    trace = np.load(tmp_path / "trace.npz")
    at = int(np.argmax(trace["time"] >= summary["fault_time"]))
    before = trace["command"][at - 1]
    assert summary["command_zero_to_end"], summary
    if fault in ("estop", "sigterm", "sigkill"):
        assert summary["periods_to_zero_command"] <= IMMEDIATE_PERIODS, summary
    else:
        bound = DETECTION_PERIODS + _stop_bound(before) + MARGIN_PERIODS
        assert summary["periods_to_zero_command"] <= bound, (summary, bound)
    assert summary["periods_to_stopped"] is not None
    log = read_log(tmp_path / "runtime.jsonl")
    text = json.dumps(log.events)
    assert EXPECTED[fault] in text, log.events
    # Nothing logged before the fault is lost: every cycle from the start up to the fault (up
    # to the flush interval before a SIGKILL) is in the log, in order.
    ks = [c["k"] for c in log.cycles]
    assert ks == sorted(ks) and ks[0] == 0
    fault_cycle = summary["fault_step"]
    last_needed = fault_cycle - (KILL_LOSS_PERIODS if fault == "sigkill" else 0)
    assert set(range(last_needed)) <= set(ks), (last_needed, ks[-1])
    expected_exit = {"sigterm": 143, "sigkill": 137}.get(fault, 3)
    assert summary["runtime_exit_code"] == expected_exit, summary


def test_hil_flags_are_checked_before_any_work(tmp_path, capsys):
    from jaxslide.cli import main

    cases = [(["--speed", "9"], "--speed 9"), (["--angle", "3"], "--angle 3"),
             (["--behaviour", "dancing"], "--behaviour 'dancing'"),
             (["--fault-at", "99"], "--fault-at 99"), (["--horizon", "0.1"], "--horizon 0.1"),
             (["--plant", "bullet"], "--plant 'bullet': expected one of ['planar', 'mujoco']")]
    for extra, words in cases:
        assert main(["hil", "--bundle", "paper", "--out", str(tmp_path / "o"), *extra]) == 2
        assert words in capsys.readouterr().err
    assert main(["hil", "--bundle", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "o" / "runtime.jsonl").exists()


@pytest.mark.slow
def test_hil_on_mujoco_runs_contacts_and_agrees_with_mjx(tmp_path):
    speed = 1.0
    summary = run_hil("paper", HilScenario(speed=speed, horizon=3.5), tmp_path, plant="mujoco")
    assert summary["runtime_exit_code"] == 0, (tmp_path / "runtime.stderr").read_text()
    saved = json.loads((tmp_path / "hil.json").read_text())
    assert saved["plant"] == "mujoco" and saved["jax_backend"] == "mjx"
    assert saved["loop_compilations"] == 0  # warmed up before the runtime started
    trace = np.load(tmp_path / "trace.npz")
    run = trace["time"] >= 0
    # From rest, at the scenario's start pose; then it drives up to the approach speed.
    velocity, pose = trace["velocity"][run], trace["pose"][run]
    assert np.all(velocity[0] == 0.0) and np.all(trace["pose"][0] == pose[0])
    assert velocity[:, 0].max() >= 0.95 * speed
    # Contact on the sensed arc, and the law slides: the runtime's force estimate is the plant's.
    hil, ref = summary["hil"], summary["jax"]
    assert trace["on_arc"][run].any() and hil["peak_force"] > qolo.PAPER_GAINS["force_limit"]
    for result in (hil, ref):
        assert result["settled"] == 1.0 and result["passed"], result
        assert abs(result["mean_force"] - qolo.PAPER_GAINS["force_limit"]) <= BAND, result
    # The runtime's commands (as the DAC carried them) within Qolo's limits, up to one DAC step
    # per wheel (each value, and each change between periods).
    command = trace["command"]
    quantum = np.array([qolo_wheels.LINEAR_QUANTUM, qolo_wheels.ANGULAR_QUANTUM])
    assert np.all(np.abs(command) <= np.array([qolo.MAX_SPEED, qolo.MAX_TURN_RATE]) + quantum)
    rate = np.array([qolo.MAX_ACCELERATION, qolo.MAX_ANGULAR_ACCELERATION])
    assert np.all(np.abs(np.diff(command, axis=0)) <= rate * qolo.CONTROL_PERIOD + 2 * quantum)
    # Against the MJX simulation of the same model.
    diff = summary["differences"]
    assert abs(diff["peak_force"]) <= MUJOCO_PEAK_DIFFERENCE, diff
    assert abs(diff["mean_force"]) <= MUJOCO_MEAN_DIFFERENCE, diff
    assert abs(diff["transient_time"]) <= MUJOCO_TRANSIENT_DIFFERENCE, diff
    ramp = speed / (2 * qolo.MAX_ACCELERATION)
    assert ramp <= diff["onset_time"] <= ramp + MUJOCO_ONSET_SLACK, diff
    log = read_log(tmp_path / "runtime.jsonl")
    assert log.skipped == 0 and not [e for e in log.events if e["event"] == "fault"]


@pytest.mark.parametrize("plant", ["planar", "mujoco"])
def test_both_hil_plants_apply_the_pedestrian_table_once(plant):
    """A plant file's pedestrian factors reach the HIL plant's scenario once (the rollout,
    the planar HIL plant and MujocoPlant each apply them to the generated scenario)."""
    import dataclasses

    import jax

    from jaxslide.hil import _make_plant, sim_params
    from jaxslide.model.plant_file import apply_plant
    from jaxslide.simulate import SimConfig
    from jaxslide_runtime.bundle import paper_bundle

    params, _ = sim_params(paper_bundle())
    params = params.replace(plant=apply_plant({"pedestrian": {"stance_stiffness": 2.0}}))
    scenario = HilScenario(speed=1.0, horizon=1.0)
    generated = jax.tree_util.tree_map(lambda x: x[0], scenario.scenarios())
    made = _make_plant(plant, params, scenario, dataclasses.replace(SimConfig(), horizon=1.0))
    seen = made.engine.scenario if plant == "mujoco" else made._look.args[1]
    np.testing.assert_allclose(np.asarray(seen.ped_stance_stiffness),
                               2.0 * np.asarray(generated.ped_stance_stiffness), rtol=1e-6)
