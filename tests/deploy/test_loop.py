"""The 200 Hz loop with a stepped clock and Protocol-level fakes: lifecycle, calibration,
watchdog timing, each fault's reaction (logged before it is taken), e-stop latch and reset,
overruns, signals, and the lockstep clock's socket protocol."""

from __future__ import annotations

import enum
import os
import signal
import socket
import threading
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np
import pytest
from jaxslide_runtime.clock import ACK, TICK, LockstepClock, SteppedClock
from jaxslide_runtime.interfaces import SensorFault, SensorRead, SensorSample
from jaxslide_runtime.loop import (
    CALIBRATION_TIME,
    EXIT_ERROR,
    EXIT_NOT_STARTED,
    EXIT_OK,
    FLAG_ACTIVATE,
    FLAG_ESTOP,
    FLAG_RESET,
    OVERRUN_TOLERANCE,
    STOP_MARGIN_PERIODS,
    WATCHDOG_PERIODS,
    ControlLoop,
    LifecycleState,
    stop_periods,
)
from jaxslide_runtime.sliding_ds import RobotLimits, apply_limits, safe_command

# ---------------------------------------------------------------------------------------------
# Protocol-level fakes (a runtime, a sensor, wheels, a nominal source, a log kept in memory),
# sharing one timeline so a test can check what happened in which order; test_runtime_cli
# imports them too.
# ---------------------------------------------------------------------------------------------

PERIOD = 0.005
QOLO_LIMITS = RobotLimits()
#: The fake runtime refuses a calibration whose mean force magnitude exceeds this [N].
TOUCH_THRESHOLD = 3.0


class FakeRuntimeFault(enum.IntFlag):
    NONE = 0
    NONFINITE_INPUT = enum.auto()
    STALE_INPUT = enum.auto()


class Step(NamedTuple):
    linear: float
    angular: float
    faults: FakeRuntimeFault
    active: bool
    contact_force: float
    contact_angle: float
    estimate: np.ndarray


class Calibration(NamedTuple):
    ok: bool
    offset: np.ndarray
    reason: str


class FakeRuntime:
    """Follows the nominal command within Qolo's limits; NaN input → the safe command."""

    def __init__(self, timeline=None, limits: RobotLimits = QOLO_LIMITS, period=PERIOD,
                 bundle=None):
        self.limits, self.period = limits, period
        if bundle is not None:  # the loop reads its period, limits and header from it
            self.bundle = bundle
        self.command = np.zeros(2)
        self.offset = np.zeros(6)
        self.timeline = timeline if timeline is not None else []
        self.calibrations = []
        self.resets = []
        self.steps = 0

    def calibrate(self, samples):
        samples = np.asarray(samples)
        self.calibrations.append(samples)
        mean = samples.mean(axis=0)
        if np.linalg.norm(mean[:3]) > TOUCH_THRESHOLD:
            return Calibration(False, self.offset, f"touched: |F| = {np.linalg.norm(mean[:3]):.1f} N")
        self.offset = mean
        return Calibration(True, mean, "")

    def reset(self, command=(0.0, 0.0)):
        self.resets.append(tuple(command))
        self.command = np.asarray(command, dtype=np.float64)

    def step(self, raw_wrench, nominal, now):
        self.steps += 1
        raw_wrench = np.asarray(raw_wrench, dtype=np.float64)
        if not (np.all(np.isfinite(raw_wrench)) and np.all(np.isfinite(nominal))):
            self.command = safe_command(self.command, self.limits, self.period)
            return Step(*self.command, FakeRuntimeFault.NONFINITE_INPUT, False, 0.0, 0.0, np.zeros(3))
        self.command = apply_limits(np.asarray(nominal, dtype=np.float64), self.command,
                                    self.limits, self.period)
        w = raw_wrench - self.offset
        return Step(*self.command, FakeRuntimeFault.NONE, False, float(np.hypot(w[0], w[1])), 0.0,
                    w[[0, 1, 5]])

    def stop_step(self):
        self.command = safe_command(self.command, self.limits, self.period)
        return Step(*self.command, FakeRuntimeFault.NONE, False, 0.0, 0.0, np.zeros(3))


class FakeSensor:
    """One valid frame per read unless ``silent``; ``faults`` are reported once then cleared;
    ``on_read(n, now)`` runs before each read (to advance a stepped clock, change the script)."""

    def __init__(self, timeline=None, wrench=None, fail_open=None):
        self.timeline = timeline if timeline is not None else []
        self.wrench = np.zeros(6) if wrench is None else np.asarray(wrench, dtype=np.float64)
        self.fail_open = fail_open
        self.silent = False
        self.repeat = False  # the same frame again (sensor timestamp not advancing)
        self.faults = SensorFault.NONE
        self.on_read = None
        self.reads = 0
        self.sensor_time = 0.0
        self.opened = self.closed = 0
        self.expect = []

    def open(self):
        self.opened += 1
        if self.fail_open is not None:
            raise self.fail_open

    def read(self, now, expect_bytes=0):
        if self.on_read is not None:
            self.on_read(self.reads, now)
        self.reads += 1
        self.expect.append(expect_bytes)
        faults, self.faults = self.faults, SensorFault.NONE
        if self.silent:
            return SensorRead(None, faults, 0, 0)
        if not self.repeat:
            self.sensor_time += 0.0025
        sample = SensorSample(self.wrench.copy(), self.sensor_time, now, 0, 25.0)
        return SensorRead(sample, faults, 1, 0)

    def close(self):
        self.closed += 1


class FakeWheels:
    def __init__(self, timeline=None):
        self.timeline = timeline if timeline is not None else []
        self.writes = []
        self.disables = 0
        self.enabled_after_disable = []

    def write(self, linear, angular):
        self.writes.append((linear, angular))
        self.timeline.append(("write", linear, angular))

    def disable(self):
        self.disables += 1
        self.timeline.append(("disable",))

    def close(self):
        self.timeline.append(("close",))


class FakeNominal:
    def __init__(self, command=(0.0, 0.0)):
        self.value = np.asarray(command, dtype=np.float64)
        self.flags = 0
        self.calls = []

    def command(self, now, pose):
        self.calls.append((now, np.asarray(pose).copy()))
        return self.value.copy()


class MemoryLog:
    """The LogWriter interface, in memory, on the shared timeline."""

    def __init__(self, timeline=None):
        self.timeline = timeline if timeline is not None else []
        self.records = []
        self.flushes = 0

    def header(self, **fields):
        self.records.append({"type": "header", **fields})

    def cycle(self, record):
        self.records.append({"type": "cycle", **record})

    def event(self, event, t=None, k=None, **fields):
        record = {"type": "event", "event": event, "t": t, "k": k, **fields}
        self.records.append(record)
        self.timeline.append(("log", event, fields.get("fault")))

    def flush(self, now=None):
        self.flushes += 1

    @property
    def cycles(self):
        return [r for r in self.records if r["type"] == "cycle"]

    def events(self, name=None):
        return [r for r in self.records if r["type"] == "event"
                and (name is None or r["event"] == name)]


class Odometry:
    def __init__(self):
        self.pose = np.zeros(3)
        self.updates = []

    def update(self, v, w, dt):
        self.updates.append((v, w, dt))
        x, y, th = self.pose
        self.pose = np.array([x + v * np.cos(th) * dt, y + v * np.sin(th) * dt, th + w * dt])


class FileWheels:
    """Wheels that append what they are told to a file, one line each with the caller's pid
    (the supervisor and the loop process share it across a fork)."""

    def __init__(self, path):
        self.path = path

    def _append(self, line):
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(f"{os.getpid()} {line}\n")

    def write(self, linear, angular):
        self._append(f"write {linear!r} {angular!r}")

    def disable(self):
        self._append("disable")

    def close(self):
        self._append("close")


def fake_bundle():
    """What the loop and `check` read of a Bundle (bundle.py may not be on this branch)."""
    from types import SimpleNamespace

    from jaxslide_runtime import qolo
    from jaxslide_runtime.sliding_ds import ControllerParams
    return SimpleNamespace(params=ControllerParams(), estimator="raw", lstm=None,
                           loop_rate=qolo.CONTROL_RATE, sensor_frame=qolo.SENSOR_FRAME,
                           provenance={"jaxslide": "test", "seed": 7}, manifest={},
                           sha256="5e" * 32)


S = LifecycleState
#: Times on the stepped clock are sums of PERIOD; compare them to this [s].
TIME_TOL = 1e-9
CALIBRATION_CYCLES = round(CALIBRATION_TIME / PERIOD)


def make(command=(1.0, 0.0), wrench=None):
    tl = []
    p = SimpleNamespace(timeline=tl, runtime=FakeRuntime(tl), sensor=FakeSensor(tl, wrench),
                        wheels=FakeWheels(tl), nominal=FakeNominal(command),
                        clock=SteppedClock(), log=MemoryLog(tl), odometry=Odometry())
    p.loop = ControlLoop(p.runtime, p.sensor, p.wheels, p.nominal, p.clock, p.log,
                         odometry=p.odometry, period=PERIOD)
    return p


def spin(p, n):
    for _ in range(n):
        assert p.loop.spin_once() is None


def make_active(command=(1.0, 0.0), cruise=120):
    """An ACTIVE loop that has ramped up to ``command`` (100 periods to 1 m/s at 2 m/s²)."""
    p = make(command)
    assert p.loop.configure().ok
    assert p.loop.activate().ok
    spin(p, cruise)
    np.testing.assert_allclose(p.runtime.command, command)
    return p


def reference_ramp(start):
    """The stop ramp computed independently: safe_command from ``start`` until zero."""
    out, c = [], np.asarray(start, dtype=np.float64)
    while np.any(c):
        c = safe_command(c, RobotLimits(), PERIOD)
        out.append(tuple(c))
    return out


def fault_events(p, name=None):
    return [e for e in p.log.events("fault") if name is None or e["fault"] == name]


# ---------------------------------------------------------------------------------------------
# Lifecycle
# ---------------------------------------------------------------------------------------------

def test_lifecycle_path_and_refusals():
    p = make()
    loop = p.loop
    assert loop.state is S.UNCONFIGURED
    for refused in (loop.activate, loop.deactivate, loop.reset):
        r = refused()
        assert not r.ok and r.state is S.UNCONFIGURED and "UNCONFIGURED" in r.reason
    assert loop.configure().ok and loop.state is S.INACTIVE and p.sensor.opened == 1
    r = loop.configure()
    assert not r.ok and r.state is S.INACTIVE
    assert loop.activate().ok and loop.state is S.ACTIVE
    spin(p, 10)
    assert loop.deactivate().ok and loop.state is S.INACTIVE
    assert p.wheels.writes[-1] == (0.0, 0.0)
    assert loop.shutdown().ok and loop.state is S.FINALIZED and p.sensor.closed == 1
    assert not loop.shutdown().ok
    transitions = [(e["from"], e["to"], e["ok"]) for e in p.log.events("transition")]
    assert ("INACTIVE", "ACTIVE", True) in transitions
    assert ("UNCONFIGURED", "ACTIVE", False) in transitions
    assert transitions[-1] == ("INACTIVE", "FINALIZED", True)


def test_configure_failure_is_a_value_and_logged():
    p = make()
    p.sensor.fail_open = TimeoutError("no acknowledgement of 'C'")
    r = p.loop.configure()
    assert not r.ok and r.state is S.UNCONFIGURED
    assert "TimeoutError" in r.reason and "acknowledgement" in r.reason
    assert p.log.events("transition")[-1]["reason"] == r.reason
    run = p.loop.run(duration=0.1)
    assert run.exit_code == EXIT_NOT_STARTED and p.loop.state is S.FINALIZED


def test_deactivate_is_a_controlled_stop():
    p = make_active()
    writes_before = len(p.wheels.writes)
    assert p.loop.deactivate().ok
    ramp = p.wheels.writes[writes_before:]
    assert ramp == reference_ramp((1.0, 0.0))
    assert p.timeline[-1] == ("log", "transition", None)
    assert ("disable",) in p.timeline[-4:]


# ---------------------------------------------------------------------------------------------
# Calibration
# ---------------------------------------------------------------------------------------------

def test_calibration_collects_one_second_with_wheels_at_zero():
    p = make(wrench=[1.0, -2.0, 0.5, 0.01, 0.02, 0.03])
    p.loop.configure()
    r = p.loop.activate()
    assert r.ok and r.state is S.ACTIVE
    (samples,) = p.runtime.calibrations
    assert samples.shape == (CALIBRATION_CYCLES, 6)
    np.testing.assert_allclose(samples.mean(axis=0), [1.0, -2.0, 0.5, 0.01, 0.02, 0.03])
    assert p.wheels.writes == [] and p.wheels.disables >= CALIBRATION_CYCLES
    assert p.runtime.resets == [(0.0, 0.0)]
    (event,) = p.log.events("calibration")
    assert event["ok"] and event["samples"] == CALIBRATION_CYCLES
    assert {c["mode"] for c in p.log.cycles} == {"calibrate"}


def test_calibration_refused_when_touched():
    p = make(wrench=[12.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    p.loop.configure()
    r = p.loop.activate()
    assert not r.ok and r.state is S.INACTIVE and "touched" in r.reason
    (event,) = p.log.events("calibration")
    assert not event["ok"] and "touched" in event["reason"]
    assert p.runtime.resets == [] and p.wheels.writes == []


def test_calibration_refused_without_frames():
    p = make()
    p.sensor.silent = True
    p.loop.configure()
    r = p.loop.activate()
    assert not r.ok and r.state is S.INACTIVE and f"0 of {CALIBRATION_CYCLES}" in r.reason


# ---------------------------------------------------------------------------------------------
# Schedule
# ---------------------------------------------------------------------------------------------

def test_cycles_run_on_absolute_deadlines():
    p = make_active()
    times = np.array([c["t"] for c in p.log.cycles])
    np.testing.assert_allclose(np.diff(times), PERIOD, atol=TIME_TOL)
    assert all(c["late"] == pytest.approx(0.0, abs=TIME_TOL) for c in p.log.cycles)
    # Odometry integrated the commanded v over each period.
    assert p.odometry.updates[-1] == pytest.approx((1.0, 0.0, PERIOD))


# ---------------------------------------------------------------------------------------------
# (a) Watchdog
# ---------------------------------------------------------------------------------------------

def test_watchdog_trips_at_the_third_missed_period_and_ramps_to_zero():
    p = make_active()
    first_silent = p.loop.cycle
    n_writes = len(p.wheels.writes)
    p.sensor.silent = True
    spin(p, WATCHDOG_PERIODS - 1)
    # Missed periods 1 and 2: the previous command is held, no fault yet.
    assert p.wheels.writes[n_writes:] == [(1.0, 0.0)] * (WATCHDOG_PERIODS - 1)
    assert p.loop.state is S.ACTIVE and not fault_events(p)
    spin(p, 1)
    (fault,) = fault_events(p, "loop.WATCHDOG")
    assert fault["k"] == first_silent + WATCHDOG_PERIODS - 1
    assert p.loop.state is S.ERROR
    assert "100 periods" in fault["reaction"]
    # The stop ramp starts in the tripping period and follows the acceleration limit.
    spin(p, 150)
    ramp = p.wheels.writes[n_writes + WATCHDOG_PERIODS - 1:]
    assert ramp == reference_ramp((1.0, 0.0))
    assert len(ramp) in (stop_periods((1.0, 0.0), RobotLimits(), PERIOD),
                         stop_periods((1.0, 0.0), RobotLimits(), PERIOD) + 1)
    # The fault is logged before the first stop command is written.
    i_log = p.timeline.index(("log", "fault", "loop.WATCHDOG"))
    i_write = p.timeline.index(("write",) + ramp[0])
    assert i_log < i_write
    # Then outputs disabled and ERROR latched (no more writes, frames or not).
    p.sensor.silent = False
    spin(p, 20)
    assert p.wheels.writes[-1] == (0.0, 0.0) and len(p.wheels.writes) == n_writes + 2 + len(ramp)
    assert p.loop.state is S.ERROR
    assert p.log.events("stopped")[0]["periods"] == len(ramp)


def test_a_late_frame_or_two_is_not_a_fault():
    p = make_active()
    for _ in range(5):
        p.sensor.silent = True
        spin(p, WATCHDOG_PERIODS - 1)
        p.sensor.silent = False
        spin(p, 1)
    assert p.loop.state is S.ACTIVE and not fault_events(p)


def test_a_repeated_frame_is_not_fresh():
    p = make_active()
    p.sensor.repeat = True
    spin(p, WATCHDOG_PERIODS)
    assert [e["fault"] for e in fault_events(p)] == ["loop.WATCHDOG"]


def test_stop_from_near_rest_is_within_three_periods():
    """The "zero within 3 more periods" case: |v| ≤ 3 · a · T."""
    p = make_active(command=(0.03, 0.0), cruise=10)
    p.sensor.silent = True
    spin(p, WATCHDOG_PERIODS + 3)
    assert p.wheels.writes[-3:] == reference_ramp((0.03, 0.0))[-3:]
    assert p.wheels.writes[-1] == (0.0, 0.0)
    assert stop_periods((0.03, 0.0), RobotLimits(), PERIOD) == 3


# ---------------------------------------------------------------------------------------------
# (b) Runtime faults
# ---------------------------------------------------------------------------------------------

def test_single_runtime_faults_give_that_steps_safe_command():
    p = make_active()
    p.sensor.wrench = np.full(6, np.nan)
    spin(p, 2)
    assert p.wheels.writes[-2:] == [(0.99, 0.0), (0.98, 0.0)]
    p.sensor.wrench = np.zeros(6)
    spin(p, 3)
    assert p.loop.state is S.ACTIVE and not fault_events(p)
    assert p.log.cycles[-4]["faults"] == ["runtime.NONFINITE_INPUT"]
    assert p.log.cycles[-1]["faults"] == []


def test_persistent_runtime_faults_stop_like_the_watchdog():
    p = make_active()
    n = len(p.wheels.writes)
    p.sensor.wrench = np.full(6, np.nan)
    spin(p, 3)
    (fault,) = fault_events(p, "loop.RUNTIME_FAULT")
    assert p.loop.state is S.ERROR and fault["k"] == p.loop.cycle - 1
    p.sensor.wrench = np.zeros(6)
    spin(p, 120)
    assert p.wheels.writes[n:] == reference_ramp((1.0, 0.0))


# ---------------------------------------------------------------------------------------------
# (c) Sensor faults
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("flag", [SensorFault.SENSOR_RESET, SensorFault.STATUS, SensorFault.LINK])
def test_serious_sensor_faults_stop_and_latch(flag):
    p = make_active()
    n = len(p.wheels.writes)
    p.sensor.faults = flag
    spin(p, 1)
    (fault,) = fault_events(p, "loop.SENSOR_FAULT")
    assert flag.name in fault["detail"] and p.loop.state is S.ERROR
    assert p.wheels.writes[n:] == [(0.99, 0.0)]
    assert f"sensor.{flag.name}" in p.log.cycles[-1]["faults"]
    assert p.timeline.index(("log", "fault", "loop.SENSOR_FAULT")) < \
        p.timeline.index(("write", 0.99, 0.0))


@pytest.mark.parametrize("flag", [SensorFault.CRC, SensorFault.RESYNC,
                                  SensorFault.CRC | SensorFault.RESYNC])
def test_frame_faults_are_counted_only(flag):
    p = make_active()
    for _ in range(4):
        p.sensor.faults = flag
        spin(p, 1)
    assert p.loop.state is S.ACTIVE and not fault_events(p)
    for single in (SensorFault.CRC, SensorFault.RESYNC):
        if single in flag:
            assert p.loop.counts[f"sensor.{single.name}"] == 4


def test_a_sensor_read_that_raises_is_a_link_fault():
    p = make_active()

    def boom(n, now):
        raise OSError("device disconnected")

    p.sensor.on_read = boom
    spin(p, 1)
    (fault,) = fault_events(p, "loop.SENSOR_FAULT")
    assert "device disconnected" in fault["detail"] and p.loop.state is S.ERROR


def test_serious_sensor_fault_while_inactive_latches_error_without_motion():
    p = make()
    p.loop.configure()
    p.sensor.faults = SensorFault.SENSOR_RESET
    spin(p, 1)
    assert p.loop.state is S.ERROR and p.wheels.writes == []
    assert "already disabled" in fault_events(p)[0]["reaction"]


# ---------------------------------------------------------------------------------------------
# (d) Overruns
# ---------------------------------------------------------------------------------------------

def _make_slow(p, at_read, how_long):
    def slow(n, now):
        if n == at_read:
            p.clock.advance(how_long)
    p.sensor.on_read = slow


def test_overrun_is_counted_and_deadlines_are_skipped_not_caught_up():
    p = make_active()
    t_start = p.log.cycles[-1]["t"] + PERIOD
    _make_slow(p, p.sensor.reads, 2.5 * PERIOD)  # the next cycle works for 2.5 periods
    spin(p, 4)
    late = [c["late"] for c in p.log.cycles[-3:]]
    assert late[0] == pytest.approx(1.5 * PERIOD)
    assert late[1:] == [pytest.approx(0.0, abs=TIME_TOL)] * 2
    assert p.loop.overruns == 1 and p.loop.skipped == 1
    assert p.log.cycles[-3]["faults"] == ["loop.OVERRUN"]
    # After the late cycle, the schedule is back on the grid t_0 + k·T, one deadline skipped.
    times = [c["t"] for c in p.log.cycles[-4:]]
    np.testing.assert_allclose(times, [t_start, t_start + 2.5 * PERIOD,
                                       t_start + 3 * PERIOD, t_start + 4 * PERIOD], atol=TIME_TOL)
    assert p.loop.state is S.ACTIVE


def test_small_lateness_is_not_an_overrun():
    p = make_active()
    _make_slow(p, p.sensor.reads, PERIOD + 0.9 * OVERRUN_TOLERANCE)
    spin(p, 2)
    assert p.loop.overruns == 0
    _make_slow(p, p.sensor.reads, PERIOD + 1.1 * OVERRUN_TOLERANCE)
    spin(p, 2)
    assert p.loop.overruns == 1


def test_a_cycle_more_than_two_periods_late_stops_the_robot():
    p = make_active()
    n = len(p.wheels.writes)
    _make_slow(p, p.sensor.reads, 3.5 * PERIOD)
    spin(p, 2)
    (fault,) = fault_events(p, "loop.LATE")
    assert p.loop.state is S.ERROR and "12.5 ms late" in fault["detail"]
    assert p.wheels.writes[n:] == [(1.0, 0.0), (0.99, 0.0)]


# ---------------------------------------------------------------------------------------------
# (e) E-stop
# ---------------------------------------------------------------------------------------------

def test_estop_flag_zeroes_at_once_latches_and_needs_reset_then_activate():
    p = make_active()
    p.nominal.flags = FLAG_ESTOP
    spin(p, 1)
    assert p.loop.state is S.ERROR
    i_log = p.timeline.index(("log", "fault", "loop.ESTOP"))
    assert p.timeline[i_log + 1:i_log + 3] == [("write", 0.0, 0.0), ("disable",)]
    n = len(p.wheels.writes)
    spin(p, 10)
    assert len(p.wheels.writes) == n  # latched: outputs stay disabled
    r = p.loop.reset()
    assert not r.ok and "still asserted" in r.reason
    # Operator releases the e-stop: still latched until an explicit reset.
    p.nominal.flags = 0
    spin(p, 5)
    assert p.loop.state is S.ERROR
    p.nominal.flags = FLAG_RESET
    spin(p, 1)
    assert p.loop.state is S.INACTIVE
    p.nominal.flags = 0
    spin(p, 5)
    assert p.loop.state is S.INACTIVE and set(p.wheels.writes[n:]) <= {(0.0, 0.0)}
    assert p.loop.activate().ok and p.loop.state is S.ACTIVE


def test_estop_overrides_a_controlled_stop():
    p = make_active()
    p.sensor.silent = True
    spin(p, WATCHDOG_PERIODS + 5)
    assert p.wheels.writes[-1][0] > 0.9
    p.loop.estop()
    spin(p, 1)
    assert p.wheels.writes[-1] == (0.0, 0.0)
    assert [e["fault"] for e in fault_events(p)] == ["loop.WATCHDOG", "loop.ESTOP"]


def test_activate_flag_in_run_and_estop_by_sigusr1():
    p = make(command=(0.2, 0.0))
    p.loop.configure()
    p.nominal.flags = FLAG_ACTIVATE

    def script(n, now):
        if n == 3:
            p.nominal.flags = 0
        if n == CALIBRATION_CYCLES + 60:
            os.kill(os.getpid(), signal.SIGUSR1)

    p.sensor.on_read = script
    p.loop.install_signal_handlers()
    try:
        result = p.loop.run(duration=2.0)
    finally:
        p.loop.restore_signal_handlers()
    assert result.exit_code == EXIT_ERROR and result.state is S.ERROR
    (fault,) = fault_events(p)
    assert fault["fault"] == "loop.ESTOP" and "SIGUSR1" in fault["detail"]
    assert max(v for v, _ in p.wheels.writes) == pytest.approx(0.2)
    assert p.loop.state is S.FINALIZED


# ---------------------------------------------------------------------------------------------
# (f) Termination signals, (h) the supervisor gone, the stop's own bound
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_termination_signal_zeroes_at_once_and_finalizes(signum):
    p = make_active()
    start_reads = p.sensor.reads
    p.sensor.on_read = lambda n, now: os.kill(os.getpid(), signum) if n == start_reads + 3 else None
    p.loop.install_signal_handlers()
    try:
        result = p.loop.run(duration=5.0)
    finally:
        p.loop.restore_signal_handlers()
    assert result.exit_code == 128 + signum
    assert p.wheels.writes[-1] == (0.0, 0.0) and p.timeline[-1][0] == "log"
    assert ("disable",) in p.timeline[-6:]
    assert p.loop.state is S.FINALIZED and p.sensor.closed == 1
    assert fault_events(p, "loop.SIGNAL")[0]["detail"] == signal.Signals(signum).name
    # Zero at once: after the last cruise command only zeros, no ramp.
    last_cruise = max(i for i, w in enumerate(p.wheels.writes) if w == (1.0, 0.0))
    assert p.wheels.writes[last_cruise + 1:] and \
        set(p.wheels.writes[last_cruise + 1:]) == {(0.0, 0.0)}


def test_supervisor_lost_stops_the_robot():
    p = make_active()
    p.loop.supervisor_pid = os.getppid() + 1_000_000  # not our parent
    spin(p, 1)
    assert fault_events(p)[0]["fault"] == "loop.SUPERVISOR_LOST" and p.loop.state is S.ERROR


def test_stop_timeout_forces_zero():
    p = make_active()
    p.runtime.stop_step = lambda: _stuck()  # a runtime whose stop does not decelerate
    p.sensor.silent = True
    bound = stop_periods((1.0, 0.0), RobotLimits(), PERIOD)
    spin(p, WATCHDOG_PERIODS + bound + STOP_MARGIN_PERIODS + 2)
    (timeout,) = fault_events(p, "loop.STOP_TIMEOUT")
    assert p.wheels.writes[-1] == (0.0, 0.0)
    assert timeout["k"] == p.log.events("fault")[0]["k"] + bound + STOP_MARGIN_PERIODS


def _stuck():
    return Step(1.0, 0.0, FakeRuntimeFault.NONE, False, 0.0, 0.0, np.zeros(3))


def test_run_ends_with_controlled_stop_and_exit_code():
    p = make()
    result = p.loop.run(duration=1.5, activate=True)
    assert result.exit_code == EXIT_OK and result.state is S.INACTIVE
    assert p.wheels.writes[-1] == (0.0, 0.0) and p.loop.state is S.FINALIZED
    assert p.log.events()[-1]["to"] == "FINALIZED"


# ---------------------------------------------------------------------------------------------
# Lockstep clock
# ---------------------------------------------------------------------------------------------

def test_lockstep_clock_drives_the_loop_and_ends_on_eof(tmp_path):
    path = str(tmp_path / "hil.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(path)
    server.listen(1)
    n_ticks = CALIBRATION_CYCLES + 40
    acks = []

    def harness():
        conn, _ = server.accept()
        with conn:
            for seq in range(n_ticks):
                conn.sendall(TICK.pack(seq, 10.0 + seq * PERIOD, 37 * (seq % 3), 0))
                data = b""
                while len(data) < ACK.size:
                    chunk = conn.recv(ACK.size - len(data))
                    if not chunk:
                        return
                    data += chunk
                acks.append(ACK.unpack(data)[0])

    thread = threading.Thread(target=harness)
    thread.start()
    try:
        clock = LockstepClock(path)
        p = make(command=(0.5, 0.0))
        p.clock = clock
        p.loop = ControlLoop(p.runtime, p.sensor, p.wheels, p.nominal, clock, p.log,
                             period=PERIOD)
        result = p.loop.run(activate=True)
    finally:
        thread.join(timeout=10)
        server.close()
    assert acks == list(range(n_ticks))
    assert p.sensor.expect == [37 * (seq % 3) for seq in range(n_ticks)]
    assert [c["t"] for c in p.log.cycles] == pytest.approx([10.0 + s * PERIOD
                                                            for s in range(n_ticks)])
    assert "clock ended" in result.reason and result.exit_code == EXIT_OK
    assert p.wheels.writes[-1] == (0.0, 0.0) and p.loop.state is S.FINALIZED
    assert p.wheels.writes[-2] == pytest.approx((0.4, 0.0))  # zeroed at once, not ramped


def test_lockstep_wait_is_interrupted_by_sigterm(tmp_path):
    """A harness that stops ticking must not keep the loop from handling SIGTERM."""
    path = str(tmp_path / "hil.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(path)
    server.listen(1)
    accepted = []
    thread = threading.Thread(target=lambda: accepted.append(server.accept()[0]))
    thread.start()
    clock = LockstepClock(path)
    thread.join(timeout=5)
    p = make()
    loop = ControlLoop(p.runtime, p.sensor, p.wheels, p.nominal, clock, p.log, period=PERIOD)
    timer = threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM))
    loop.install_signal_handlers()
    try:
        timer.start()
        result = loop.run()
    finally:
        loop.restore_signal_handlers()
        timer.cancel()
        for conn in accepted:
            conn.close()
        server.close()
    assert result.exit_code == 128 + signal.SIGTERM and loop.state is S.FINALIZED
    assert p.log.cycles == [] and p.wheels.disables >= 1


# ---------------------------------------------------------------------------------------------
# Monotonic clock
# ---------------------------------------------------------------------------------------------

#: Generous bound on a wake-up's lateness on a shared test machine [s]; the measured median
#: is ~0.2 µs with the spin, the bound only catches a sleep that ignores the deadline.
WAKE_TOL = 0.02


@pytest.mark.parametrize("spin", [0.0, 0.5e-3])
def test_monotonic_clock_wakes_at_absolute_deadlines(spin):
    from jaxslide_runtime.clock import MonotonicClock
    clock = MonotonicClock(spin=spin)
    t0 = clock.now()
    for k in range(1, 11):
        deadline = t0 + k * PERIOD
        clock.sleep_until(deadline)
        now = clock.now()
        assert deadline <= now < deadline + WAKE_TOL
    before = clock.now()
    clock.sleep_until(before - 1.0)  # a passed deadline returns at once
    assert clock.now() - before < WAKE_TOL
    with pytest.raises(ValueError, match="spin"):
        MonotonicClock(spin=-1.0)


# ---------------------------------------------------------------------------------------------
# (i) The wheel output's own fault value; an operator's e-stop pulse within one period
# ---------------------------------------------------------------------------------------------

class FaultFlag(enum.IntFlag):
    NONE = 0
    SPI = 2


def test_wheel_output_fault_value_disables_and_latches():
    p = make_active()
    p.wheels.fault = FaultFlag.SPI  # QoloWheels reports a failed transfer as a value
    spin(p, 1)
    (fault,) = fault_events(p, "loop.WHEEL_OUTPUT")
    assert "wheels.SPI" in fault["detail"] and p.loop.state is S.ERROR
    i = p.timeline.index(("log", "fault", "loop.WHEEL_OUTPUT"))
    assert p.timeline[i - 1] == ("write", 1.0, 0.0)
    assert p.timeline[i + 1:i + 3] == [("disable",), ("log", "transition", None)]
    n = len(p.wheels.writes)
    spin(p, 5)
    assert len(p.wheels.writes) == n


def test_estop_seen_only_within_the_period_still_stops():
    """UdpOperator: ESTOP in a datagram followed, within the period, by one without it."""
    p = make_active()
    p.nominal.flags_seen = FLAG_ESTOP
    spin(p, 1)
    assert p.loop.state is S.ERROR and fault_events(p)[0]["fault"] == "loop.ESTOP"
    assert p.wheels.writes[-1] == (0.0, 0.0)
