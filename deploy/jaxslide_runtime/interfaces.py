"""The seams of the robot runtime: what a sensor, a wheel output, a nominal-command source and a
clock offer the 200 Hz loop (STYLE.md, "Code that touches hardware").

Each device sits behind one of these small interfaces, with a real implementation (pyserial,
spidev, UDP, the monotonic clock) and a fake that works at the same level as the device (bytes
on a pseudo-terminal, bytes of SPI transfers, datagrams, a stepped clock), so the tests run the
real parser and the real encoder. A device method never raises into the loop during operation:
a fault is a value (the flags below), and the loop decides the reaction.

Units: SI (m, s, N, N·m, rad); wrenches in sensor frame S (SPEC §1).
"""

from __future__ import annotations

import enum
from typing import NamedTuple, Protocol

import numpy as np


class SensorFault(enum.IntFlag):
    """What went wrong with the sensor stream since the last read (several may be set)."""

    NONE = 0
    #: Bytes were skipped to find the next frame (garbage, a dropped byte, a bad CRC).
    RESYNC = enum.auto()
    #: A frame's CRC did not match.
    CRC = enum.auto()
    #: A frame's status word had an error, over-range or invalid bit set.
    STATUS = enum.auto()
    #: The sensor's timestamp jumped forward by more than the allowed gap.
    TIMESTAMP_GAP = enum.auto()
    #: The sensor's timestamp went backwards (or restarted): the sensor reset.
    SENSOR_RESET = enum.auto()
    #: A frame with a valid CRC held a non-finite or out-of-range value.
    BAD_VALUE = enum.auto()
    #: The serial port failed (closed, unplugged, an OS error).
    LINK = enum.auto()


class SensorSample(NamedTuple):
    """One valid frame of the F/T sensor.

    wrench: (6,) float64 (F_x, F_y, F_z, M_x, M_y, M_z) in S [N, N·m], offset not removed
    sensor_time: the sensor's own timestamp [s] (its µs counter, unwrapped)
    received: loop-clock time at which the frame was read [s]
    status: the frame's status word (0 when healthy)
    temperature: [°C]
    """

    wrench: np.ndarray
    sensor_time: float
    received: float
    status: int
    temperature: float


class SensorRead(NamedTuple):
    """What one non-blocking read of the sensor returns.

    sample: the newest valid frame read this time, or None
    faults: every SensorFault seen since the previous read
    frames: valid frames parsed this time;  rejected: frames (or frame candidates) rejected
    """

    sample: SensorSample | None
    faults: SensorFault
    frames: int
    rejected: int


class ForceSensor(Protocol):
    """A 6-axis F/T sensor streaming frames (the Rokubi over serial, or a fake)."""

    def open(self) -> None:
        """Configure the sensor and start streaming. The one method allowed to raise
        (``OSError``, ``TimeoutError`` with the command that was not acknowledged): it runs
        during configuration, before the loop is active."""

    def read(self, now: float) -> SensorRead:
        """Drain the bytes that have arrived (never blocks) and return the newest valid
        frame; ``now`` [s] is the loop clock, stamped on the sample."""

    def close(self) -> None:
        """Stop streaming and release the port. Never raises."""


class WheelOutput(Protocol):
    """The drive: (v, ω) in, motor commands out (Qolo's DAC over SPI, or a fake)."""

    def write(self, linear: float, angular: float) -> None:
        """Command body velocity (v [m/s], ω [rad/s]); the caller has applied the limits."""

    def disable(self) -> None:
        """Zero speed on every channel and the outputs disabled. Never raises; safe to call
        repeatedly and after a failure."""

    def close(self) -> None:
        """Disable, then release the device. Never raises."""


class NominalSource(Protocol):
    """The high-level command (v_u, ω_u) the sliding DS modulates (SPEC §5)."""

    def command(self, now: float, pose: np.ndarray) -> np.ndarray:
        """(2,) (v_u, ω_u) [m/s, rad/s] at loop time ``now`` [s] with the robot at ``pose``
        (3,) (x, y, θ) from odometry. Always finite; (0, 0) when the source has nothing
        fresh (an operator who stopped sending)."""


class Clock(Protocol):
    """Time for the loop: monotonic in production, stepped (lockstep) in tests and HIL."""

    def now(self) -> float:
        """Seconds on a monotonic scale."""

    def sleep_until(self, deadline: float) -> None:
        """Return at or after ``deadline`` [s] (immediately if it has passed)."""
