"""The nominal command (v_u, ω_u) that the sliding DS modulates (SPEC §5), and the robot's
odometry that feeds it: a constant command, the simulator's linear DS to an attractor, or an
operator over UDP. Each source implements ``NominalSource`` (interfaces.py): its ``command``
never raises and always returns a finite (2,) array.

The runtime has no wheel-encoder driver: the pose comes from :class:`DeadReckoning`, the
issued command integrated over each period. It drifts with wheel slip and with any difference
between the command and what the drive does (acceleration limits inside the MBED, the DAC's
quantisation, a wheel held by a contact), so a linear DS driven by it reaches the attractor
only as well as the robot followed its commands.

Units: SI (m, s, rad); poses (x, y, θ) in the world frame W of the start pose.
"""

from __future__ import annotations

import enum
import math
import socket
import struct
from collections.abc import Sequence

import numpy as np

from jaxslide_runtime import qolo

_ZERO = (0.0, 0.0)


def _as_float(source: str, field: str, value, unit: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: {field} = {value!r} is not a number [{unit}]") from None


def _check_range(source: str, field: str, value: float, low: float, high: float,
                 unit: str) -> float:
    """``value`` as a float if finite and in [low, high]; ``ValueError`` naming the field,
    the value and the range otherwise."""
    value = _as_float(source, field, value, unit)
    if not (math.isfinite(value) and low <= value <= high):
        raise ValueError(f"{source}: {field} = {value!r} {unit} is outside "
                         f"[{low:g}, {high:g}] {unit}")
    return value


def _check_positive(source: str, field: str, value: float, unit: str) -> float:
    value = _as_float(source, field, value, unit)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{source}: {field} = {value!r} {unit} must be finite and positive")
    return value


def clamp_to_limits(linear: float, angular: float) -> tuple[float, float]:
    """(v, ω) clamped to Qolo's user-level limits: v ∈ [MIN_SPEED, MAX_SPEED] [m/s],
    |ω| ≤ MAX_TURN_RATE [rad/s]."""
    return (min(max(linear, qolo.MIN_SPEED), qolo.MAX_SPEED),
            min(max(angular, -qolo.MAX_TURN_RATE), qolo.MAX_TURN_RATE))


# ---------------------------------------------------------------------------------------------
# Constant
# ---------------------------------------------------------------------------------------------


class ConstantCommand:
    """The same (v [m/s], ω [rad/s]) every period, checked against Qolo's limits when made."""

    def __init__(self, linear: float, angular: float = 0.0) -> None:
        self.linear = _check_range("constant command", "linear", linear, qolo.MIN_SPEED,
                                   qolo.MAX_SPEED, "m/s")
        self.angular = _check_range("constant command", "angular", angular,
                                    -qolo.MAX_TURN_RATE, qolo.MAX_TURN_RATE, "rad/s")

    def command(self, now: float, pose: np.ndarray) -> np.ndarray:
        return np.array([self.linear, self.angular])


# ---------------------------------------------------------------------------------------------
# Linear DS to an attractor (jaxslide.control.linear_ds in NumPy)
# ---------------------------------------------------------------------------------------------

#: Defaults of the simulator's planner (``jaxslide.control.linear_ds.LinearDS``): gain K
#: [1/s] and the tracked point's distance ahead of the axle [m].
LINEAR_DS_GAIN = 1.0
LINEAR_DS_LOOK_AHEAD = 0.3
#: Default nominal speed [m/s]: the paper's safe operational velocity (Experiment B, 0.65 m/s).
LINEAR_DS_SPEED = 0.65
#: Below this velocity norm the DS's velocity counts as zero (``smooth.safe_norm``'s eps).
_NORM_EPS = 1e-12


class LinearDSCommand:
    """The simulator's Experiment A planner (SPEC §5): the point ``look_ahead`` ahead of the
    axle follows ẋ = −K (p − x*), limited to |ẋ| ≤ ``max_speed``, converted to the unicycle's
    (v, ω) by inverting ṗ = [[cos θ, −d sin θ], [sin θ, d cos θ]] (v, ω)ᵀ. The float64 twin of
    ``jaxslide.control.linear_ds.nominal_command``.

    attractor: (2,) x* in W [m]; max_speed [m/s]; gain K [1/s]; look_ahead d [m].
    The command is not limited here (ω may exceed Qolo's turn rate far off the heading): the
    runtime's step applies the limits, as the simulator's controller does. A non-finite pose
    gives (0, 0).
    """

    def __init__(self, attractor: Sequence[float], max_speed: float = LINEAR_DS_SPEED,
                 gain: float = LINEAR_DS_GAIN, look_ahead: float = LINEAR_DS_LOOK_AHEAD
                 ) -> None:
        attractor = np.asarray(attractor, dtype=np.float64)
        if attractor.shape != (2,) or not np.all(np.isfinite(attractor)):
            raise ValueError(f"linear DS: attractor = {attractor.tolist()!r} must be two "
                             f"finite numbers (x, y) [m]")
        self.attractor = attractor
        self.max_speed = _check_range("linear DS", "max_speed", max_speed, 0.0,
                                      qolo.MAX_SPEED, "m/s")
        if self.max_speed == 0.0:
            raise ValueError("linear DS: max_speed = 0.0 m/s must be positive")
        self.gain = _check_positive("linear DS", "gain", gain, "1/s")
        self.look_ahead = _check_positive("linear DS", "look_ahead", look_ahead, "m")

    def tracked_point(self, pose: np.ndarray) -> np.ndarray:
        """The look-ahead point (2,) [m] of pose (3,)."""
        return pose[:2] + self.look_ahead * np.array([math.cos(pose[2]), math.sin(pose[2])])

    def velocity(self, point: np.ndarray) -> np.ndarray:
        """The DS's world-frame velocity (2,) [m/s] at ``point``, |ẋ| ≤ max_speed."""
        velocity = -self.gain * (point - self.attractor)
        square = float(velocity @ velocity)
        norm = math.sqrt(square) if square > _NORM_EPS * _NORM_EPS else 0.0
        return velocity * (self.max_speed / max(norm, self.max_speed))

    def command(self, now: float, pose: np.ndarray) -> np.ndarray:
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            return np.array(_ZERO)
        velocity = self.velocity(self.tracked_point(pose))
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return np.array([c * velocity[0] + s * velocity[1],
                         (-s * velocity[0] + c * velocity[1]) / self.look_ahead])


# ---------------------------------------------------------------------------------------------
# Odometry
# ---------------------------------------------------------------------------------------------


class DeadReckoning:
    """Odometry from the issued command: each period's (v, ω) integrated exactly along its arc
    (the command is held for the period), starting from ``pose`` (3,) (x, y, θ) [m, m, rad].

    The runtime has no encoder driver, so this is the pose the linear DS sees; see the module
    docstring for what it misses. A non-finite (v, ω, dt) or dt ≤ 0 leaves the pose unchanged
    and is counted in ``rejected``.
    """

    def __init__(self, pose: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self.reset(pose)

    def reset(self, pose: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"dead reckoning: pose = {pose.tolist()!r} must be three finite "
                             f"numbers (x [m], y [m], θ [rad])")
        self._pose = pose.copy()
        self.rejected = 0

    @property
    def pose(self) -> np.ndarray:
        """(3,) (x, y, θ), θ in (−π, π]; a copy."""
        return self._pose.copy()

    def update(self, linear: float, angular: float, dt: float) -> None:
        """Advance by (v [m/s], ω [rad/s]) held for dt [s]. The arc's chord: with Δ = ω dt,
        (Δx, Δy) = v dt · sinc(Δ/2) · (cos(θ + Δ/2), sin(θ + Δ/2)), exact for any Δ."""
        if not (math.isfinite(linear) and math.isfinite(angular) and math.isfinite(dt)
                and dt > 0.0):
            self.rejected += 1
            return
        x, y, theta = self._pose
        turn = angular * dt
        chord = linear * dt * float(np.sinc(turn / (2.0 * math.pi)))  # sin(Δ/2) / (Δ/2)
        mid = theta + 0.5 * turn
        theta = math.remainder(theta + turn, 2.0 * math.pi)
        if theta == -math.pi:
            theta = math.pi
        self._pose = np.array([x + chord * math.cos(mid), y + chord * math.sin(mid), theta])


# ---------------------------------------------------------------------------------------------
# Operator over UDP
# ---------------------------------------------------------------------------------------------

#: Operator datagram: magic b"QNOM", seq uint32, v float64 [m/s], ω float64 [rad/s], flags
#: uint32, little-endian, 28 bytes.
OPERATOR_FORMAT = struct.Struct("<4sIddI")
OPERATOR_MAGIC = b"QNOM"
#: Default age [s] on the loop clock after which the operator's command is stale.
OPERATOR_TIMEOUT = 0.2
#: Most datagrams read in one :meth:`UdpOperator.command` (bounds its time in the loop).
OPERATOR_MAX_DRAIN = 256
_SEQ_MODULUS = 1 << 32


class OperatorFlag(enum.IntFlag):
    """Flag bits of an operator datagram."""

    NONE = 0
    ESTOP = 1
    RESET = 2
    ACTIVATE = 4


_KNOWN_FLAGS = int(OperatorFlag.ESTOP | OperatorFlag.RESET | OperatorFlag.ACTIVATE)


def pack_operator(seq: int, linear: float, angular: float,
                  flags: OperatorFlag | int = OperatorFlag.NONE) -> bytes:
    """One operator datagram (28 bytes)."""
    return OPERATOR_FORMAT.pack(OPERATOR_MAGIC, seq % _SEQ_MODULUS, linear, angular, int(flags))


def send_operator(sock: socket.socket, address, seq: int, linear: float, angular: float,
                  flags: OperatorFlag | int = OperatorFlag.NONE) -> int:
    """Send one operator datagram on UDP socket ``sock`` to ``address`` (host, port); returns
    the bytes sent. For tests and the hardware-in-the-loop harness."""
    return sock.sendto(pack_operator(seq, linear, angular, flags), address)


def _seq_newer(seq: int, last: int) -> bool:
    """Serial-number order (RFC 1982) on uint32: ``seq`` is newer than ``last``."""
    return 0 < (seq - last) % _SEQ_MODULUS < _SEQ_MODULUS // 2


class UdpOperator:
    """Operator input over UDP: datagrams :data:`OPERATOR_FORMAT` on a non-blocking socket
    bound to (bind_host, port).

    Each :meth:`command` reads every datagram that has arrived (at most
    :data:`OPERATOR_MAX_DRAIN`) and keeps the newest by sequence number (uint32, compared with
    wrap-around); an older or repeated one counts in ``out_of_order``. A datagram of the wrong
    size or magic, with a non-finite value or an unknown flag bit counts in ``malformed``;
    both are ignored. Out-of-limit commands are clamped to Qolo's limits (``clamped``).

    The command is the newest datagram's, received (on the loop clock ``now``) at most
    ``timeout`` [s] ago; (0, 0) when stale, before the first datagram, or when its ESTOP flag
    is set. Once the newest is stale any sequence number is accepted (a restarted sender).

    ``flags``: the newest datagram's :class:`OperatorFlag`; ``flags_seen``: the OR of the flags
    of every well-formed datagram read in the latest call, out-of-order ones included, so an
    ESTOP followed within one period by a datagram without it is not missed.
    """

    def __init__(self, bind_host: str, port: int, timeout: float = OPERATOR_TIMEOUT) -> None:
        self.timeout = _check_positive("UDP operator", "timeout", timeout, "s")
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socket.setblocking(False)
        try:
            self._socket.bind((bind_host, port))
        except OSError:
            self._socket.close()
            raise
        self.address = self._socket.getsockname()
        self.flags = OperatorFlag.NONE
        self.flags_seen = OperatorFlag.NONE
        self.seq: int | None = None
        self.received_at: float | None = None
        self._command = _ZERO
        self.received = 0
        self.accepted = 0
        self.malformed = 0
        self.out_of_order = 0
        self.clamped = 0
        self.socket_errors = 0

    def _stale(self, now: float) -> bool:
        return self.received_at is None or not (now - self.received_at <= self.timeout)

    def _take(self, data: bytes, now: float) -> None:
        self.received += 1
        if len(data) != OPERATOR_FORMAT.size:
            self.malformed += 1
            return
        magic, seq, linear, angular, flags = OPERATOR_FORMAT.unpack(data)
        if (magic != OPERATOR_MAGIC or not (math.isfinite(linear) and math.isfinite(angular))
                or flags & ~_KNOWN_FLAGS):
            self.malformed += 1
            return
        self.flags_seen |= OperatorFlag(flags)
        if self.seq is not None and not self._stale(now) and not _seq_newer(seq, self.seq):
            self.out_of_order += 1
            return
        limited = clamp_to_limits(linear, angular)
        if limited != (linear, angular):
            self.clamped += 1
        self.accepted += 1
        self.seq = seq
        self.received_at = now
        self.flags = OperatorFlag(flags)
        self._command = limited

    def command(self, now: float, pose: np.ndarray) -> np.ndarray:
        self.flags_seen = OperatorFlag.NONE
        for _ in range(OPERATOR_MAX_DRAIN):
            try:
                data = self._socket.recv(OPERATOR_FORMAT.size + 1)
            except BlockingIOError:
                break
            except OSError:
                self.socket_errors += 1
                break
            self._take(data, now)
        if self._stale(now) or OperatorFlag.ESTOP in self.flags:
            return np.array(_ZERO)
        return np.array(self._command)

    def close(self) -> None:
        self._socket.close()


# ---------------------------------------------------------------------------------------------
# From a command-line spec
# ---------------------------------------------------------------------------------------------


def _numbers(spec: str, text: str, count: Sequence[int]) -> list[float]:
    parts = text.split(",")
    try:
        values = [float(part) for part in parts]
    except ValueError:
        values = None
    if values is None or len(values) not in count:
        raise ValueError(f"nominal spec {spec!r}: expected {' or '.join(map(str, count))} "
                         f"comma-separated numbers after the colon")
    return values


def open_nominal(spec: str, *, timeout: float = OPERATOR_TIMEOUT,
                 gain: float = LINEAR_DS_GAIN, look_ahead: float = LINEAR_DS_LOOK_AHEAD):
    """The nominal source named by ``spec``: ``constant:V,W`` (:class:`ConstantCommand`),
    ``linear-ds:X,Y[,SPEED]`` (:class:`LinearDSCommand`, speed default
    :data:`LINEAR_DS_SPEED`) or ``udp:HOST:PORT`` (:class:`UdpOperator`). Raises
    ``ValueError`` naming what is wrong (``OSError`` if the UDP port cannot be bound)."""
    kind, _, rest = spec.partition(":")
    if kind == "constant":
        linear, angular = _numbers(spec, rest, (2,))
        return ConstantCommand(linear, angular)
    if kind == "linear-ds":
        values = _numbers(spec, rest, (2, 3))
        speed = values[2] if len(values) == 3 else LINEAR_DS_SPEED
        return LinearDSCommand(values[:2], speed, gain, look_ahead)
    if kind == "udp":
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"nominal spec {spec!r}: expected udp:HOST:PORT with PORT in "
                             f"0..65535")
        return UdpOperator(host, int(port), timeout)
    raise ValueError(f"nominal spec {spec!r}: expected constant:V,W, linear-ds:X,Y[,SPEED] "
                     f"or udp:HOST:PORT")
