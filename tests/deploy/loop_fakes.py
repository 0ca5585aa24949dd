"""Protocol-level fakes for the loop tests (a runtime, a sensor, wheels, a nominal source, a log
kept in memory), sharing one timeline so a test can check what happened in which order."""

from __future__ import annotations

import enum
import os
from typing import NamedTuple

import numpy as np

from jaxslide_runtime.interfaces import SensorFault, SensorRead, SensorSample
from jaxslide_runtime.sliding_ds import RobotLimits, apply_limits, safe_command

PERIOD = 0.005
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

    def __init__(self, timeline=None, limits: RobotLimits = RobotLimits(), period=PERIOD,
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
