"""The loop's clocks: monotonic (the robot), stepped (tests) and lockstep (hardware in the loop).

Each implements :class:`jaxslide_runtime.interfaces.Clock` (``now``, ``sleep_until``) and the
few extras the 200 Hz loop asks of its clock (:class:`LoopClock`): ``cycle_done(seq)`` after a
cycle's wheel output is written, ``take_sensor_bytes()`` (bytes the sensor has been sent and the
loop should wait for), ``seq`` (the tick of the current cycle), ``ended`` (no more time will
come) and ``interrupt()`` (a signal handler asks ``sleep_until`` to return early).

Only :class:`MonotonicClock` reads the operating system's clock; nothing else in the runtime
sleeps or reads wall time (STYLE.md rule 10).
"""

from __future__ import annotations

import math
import socket
import struct
import time
from typing import Protocol

from jaxslide_runtime.interfaces import Clock

#: How long before a deadline :meth:`MonotonicClock.sleep_until` stops sleeping and spins [s].
#:
#: Measured on the development machine (Linux, 2 shared cores, CPython 3): ``time.sleep(4 ms)``
#: overshoots by 103 µs at the median and 264 µs at the 99th percentile (timer slack and
#: scheduling). Sleeping to 0.5 ms before each 5 ms deadline and spinning on
#: ``time.monotonic()`` for the rest brought the median wake-up lateness from 104 µs to 0.2 µs;
#: the tail (p99 0.34 ms there) is the other users' load, which no spin removes. The cost is
#: at most 0.5 ms of busy CPU per 5 ms period (10 % of one core), acceptable on the robot's
#: computer, where the loop is the main job. A larger margin (1 ms: p99 19 µs) buys a smaller
#: tail for twice the CPU; set ``spin`` to taste, 0 disables spinning.
SPIN_MARGIN = 0.5e-3

#: A lockstep tick at time ≥ deadline − LOCKSTEP_EPSILON ends ``sleep_until`` [s]: the harness
#: computes tick times as t_0 + k·T in float64 as the loop does, and may round differently.
LOCKSTEP_EPSILON = 1e-9

#: The lockstep tick: (seq uint64, time float64 [s], sensor_bytes uint32, flags uint32).
TICK = struct.Struct("<QdII")
#: The lockstep acknowledgement: (seq uint64) of the cycle whose wheel output was written.
ACK = struct.Struct("<Q")

#: How often a lockstep wait checks for an interrupt (a signal) while no tick comes [s].
LOCKSTEP_POLL = 0.05


class LoopClock(Clock, Protocol):
    """What :class:`jaxslide_runtime.loop.ControlLoop` uses of its clock beyond ``Clock``."""

    seq: int
    ended: bool

    def cycle_done(self, seq: int) -> None:
        """The cycle started at tick ``seq`` has written its wheel output."""

    def take_sensor_bytes(self) -> int:
        """Bytes sent to the sensor since the last call (0 when the clock does not know)."""

    def interrupt(self) -> None:
        """Make a pending or the next ``sleep_until`` return early (async-signal safe)."""


class MonotonicClock:
    """The production clock: ``time.monotonic`` and absolute-deadline sleeping.

    ``sleep_until(deadline)`` sleeps until ``spin`` seconds before the deadline, then spins on
    ``time.monotonic()`` (see :data:`SPIN_MARGIN` for the measurement behind the default).
    Absolute deadlines keep the loop on t_k = t_0 + k·T: a late wake-up does not shift the
    following ones.
    """

    def __init__(self, spin: float = SPIN_MARGIN):
        if not (math.isfinite(spin) and spin >= 0.0):
            raise ValueError(f"spin = {spin!r} must be a finite number of seconds ≥ 0")
        self.spin = spin
        self.seq = 0
        self.ended = False
        self._interrupted = False

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline: float) -> None:
        remaining = deadline - time.monotonic()
        if remaining > self.spin:
            # A signal handler runs during the sleep (PEP 475 resumes it afterwards); the
            # remaining wait is below one period, so the loop sees the signal's flag in time.
            time.sleep(remaining - self.spin)
        while time.monotonic() < deadline and not self._interrupted:
            pass
        self._interrupted = False
        self.seq += 1

    def cycle_done(self, seq: int) -> None:
        """Nothing to acknowledge on the robot."""

    def take_sensor_bytes(self) -> int:
        return 0

    def interrupt(self) -> None:
        self._interrupted = True


class SteppedClock:
    """A clock that moves only when told: ``advance(dt)``, or ``sleep_until`` jumping to the
    deadline (tests; deterministic and instantaneous).

    A test makes a cycle late by advancing the clock from inside a fake device (a sensor read
    that "takes" 12 ms).
    """

    def __init__(self, start: float = 0.0):
        self._time = float(start)
        self.seq = 0
        self.ended = False

    def now(self) -> float:
        return self._time

    def advance(self, dt: float) -> None:
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt = {dt!r} must be a finite number of seconds ≥ 0")
        self._time += dt

    def sleep_until(self, deadline: float) -> None:
        self._time = max(self._time, float(deadline))
        self.seq += 1

    def cycle_done(self, seq: int) -> None:
        """Nothing to acknowledge."""

    def take_sensor_bytes(self) -> int:
        return 0

    def interrupt(self) -> None:
        """Nothing blocks."""


class LockstepClock:
    """Time from a hardware-in-the-loop harness over a UNIX stream socket.

    The harness listens on ``path``; this clock connects to it. Protocol (little-endian):

    - harness → loop, one tick per loop period: :data:`TICK` = (seq, time [s], sensor_bytes,
      flags = 0), ``sensor_bytes`` being the bytes the harness wrote to the sensor's
      pseudo-terminal since its previous tick;
    - loop → harness: :data:`ACK` = (seq) once the cycle started by tick ``seq`` has written its
      wheel output (``cycle_done``). A tick that ``sleep_until`` passes over without starting a
      cycle (its time is before the deadline) is acknowledged at once, so a harness that waits
      for every acknowledgement never stalls.

    ``now()`` is the last tick's time (the first tick is read when it is first needed);
    ``take_sensor_bytes()`` returns the bytes announced by the ticks read since the previous
    call, which the loop asks the sensor driver to wait for (the pty delivers asynchronously).
    End of file on the socket (the harness ended) sets ``ended``; ``sleep_until`` then returns
    at once and ``now()`` stays at the last tick.
    """

    def __init__(self, path: str, epsilon: float = LOCKSTEP_EPSILON, connect_timeout: float = 5.0):
        self.path = path
        self.epsilon = epsilon
        self.seq = 0
        self.ended = False
        self._time = math.nan
        self._pending_bytes = 0
        self._acked = True  # no tick yet
        self._buffer = b""
        self._interrupted = False
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.settimeout(connect_timeout)
        try:
            self._sock.connect(path)
        except OSError:
            self._sock.close()
            raise
        # A finite timeout lets a wait notice interrupt() while the harness sends nothing.
        self._sock.settimeout(LOCKSTEP_POLL)

    def _read_tick(self) -> bool:
        """Read one tick into the clock's state; False on end of file or an interrupt."""
        while len(self._buffer) < TICK.size:
            if self._interrupted:
                return False
            try:
                chunk = self._sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                chunk = b""
            if not chunk:
                self.ended = True
                return False
            self._buffer += chunk
        seq, t, sensor_bytes, _flags = TICK.unpack_from(self._buffer)
        self._buffer = self._buffer[TICK.size:]
        self.seq, self._time = int(seq), float(t)
        self._acked = False
        self._pending_bytes += int(sensor_bytes)
        return True

    def now(self) -> float:
        if math.isnan(self._time) and not self.ended:
            self._read_tick()
        return self._time

    def sleep_until(self, deadline: float) -> None:
        # The interrupt flag is not cleared on entry: a signal that came just before this call
        # must still end the wait (the loop checks its flags right after).
        if math.isnan(self._time) and not self._read_tick():
            return
        while self._time < deadline - self.epsilon and not self.ended:
            if not self._acked:
                self._send_ack(self.seq)  # a tick without a cycle of its own
            if not self._read_tick():
                break
        self._interrupted = False

    def _send_ack(self, seq: int) -> None:
        if seq == self.seq:
            self._acked = True
        if self.ended:
            return
        try:
            self._sock.sendall(ACK.pack(seq))
        except OSError:
            self.ended = True

    def cycle_done(self, seq: int) -> None:
        self._send_ack(seq)

    def take_sensor_bytes(self) -> int:
        pending, self._pending_bytes = self._pending_bytes, 0
        return pending

    def interrupt(self) -> None:
        self._interrupted = True

    def close(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass
