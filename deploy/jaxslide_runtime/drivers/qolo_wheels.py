"""Qolo's wheel output: (v, ω) → wheel speeds → motor rpm → DAC millivolts → SPI transfers
(SPEC §1, §10), and the SPI devices that carry the transfers (spidev on the robot, a recording
fake in tests, a UNIX datagram socket for the hardware-in-the-loop harness).

What the robot does (the public Qolo control code, github.com/DrDiegoPaez/qolo_ros at commit
6d11288, ``qolo_package/src/qolo_control_node.py`` and ``qolo_package/src/ADDA/``):

- ``transformTo_Lowevel``: wheel rim speeds v ∓ b ω (b = 0.548/2 m, the half track), motor
  rpm = rim speed / r · 12.64 · 30/π (r = 0.304/2 m), and a *signed* channel value
  ``5000 · rpm / 1200`` [mV] (the zero offsets ``ZERO_LW = ZERO_RW = 0``).
- ``write_DA``: the sign goes to a direction channel (5000 mV forward, including zero speed;
  2500 mV reverse), the magnitude to the speed channel, capped at 4900 mV. Channels 2, 3
  (directions) are written before 0, 1 (speeds). ``exit`` and the emergency branch write 0 mV
  on all four: speed zero and the directions off.
- ``ADDA.SetChannel(k, mV)``: channels 0, 1 are outputs A, B of the DAC8532 on board 0, channels
  2, 3 outputs A, B of the DAC8532 on board 1 (two Waveshare High-Precision AD/DA boards on SPI
  bus 1, device 0, mode 1, 20 kHz; each board's DAC selected by its own GPIO).
- ``DAC8532_Out_Voltage``: code = int(mV · 65535 / 5000), sent as three bytes
  ``[control, code >> 8, code & 0xFF]`` with control 0x10 for output A and 0x24 for output B.
  In the DAC8532 datasheet's 24-bit input word (TI SLAS475), DB23-22 are 0, DB21 = load DAC B,
  DB20 = load DAC A, DB19 don't care, DB18 = buffer select (0 A, 1 B), DB17-16 = power-down
  mode (00 normal), DB15-0 the code, MSB first: 0x10 writes buffer A and loads output A, 0x24
  writes buffer B and loads output B, both in normal operation.

Where this module differs from that code, on purpose:

- Saturation keeps the curvature. The robot caps each speed channel at 4900 mV on its own,
  which changes ω/v (and the path) when one wheel saturates. Here, when the faster wheel needs
  more than :data:`RPM_LIMIT`, both wheels are scaled by the same factor, so v and ω shrink
  together and ω/v is kept. :data:`RPM_LIMIT` is the smaller of the motor limit (1200 rpm) and
  the rpm of the 4900 mV cap (1176 rpm), so the cap never changes a scaled command; it stays as
  the last guard on every speed channel. (1.5 m/s straight needs 1191 rpm: both the robot's
  cap and this scaling give 1176 rpm, 1.481 m/s.)
- Addressed transfers. Each transfer here is four bytes: the board (0 or 1, the chip select),
  then the DAC8532's three bytes. The runtime does not toggle GPIOs: on the robot each board's
  chip select must be a spidev device of its own (``cs-gpios`` of the SPI controller for header
  pins 16 and 32, giving e.g. ``/dev/spidev1.0`` and ``/dev/spidev1.1``); check this before
  relying on it. The harness's datagrams carry the same four bytes, so
  :func:`decode_transfers` needs nothing else to know where each word goes.
- SPI clock: four 24-bit words at the code's 20 kHz take 4.8 ms of the 5 ms period, so
  :class:`SpidevDevice` defaults to :data:`SPI_SPEED_HZ` (250 kHz, 0.4 ms; the Waveshare
  library's value for the same board; the DAC8532 accepts up to 30 MHz). Check on the robot.

Not done here (the robot's code does it with its ADC and GPIOs, outside this module): the MBED
enable handshake (GPIO 36 pulsed, both direction channels at 5000 mV, wait until ADC channel 6
reads above 1500 mV) and the remote e-stop input (ADC channel 7).

Units: v [m/s], ω [rad/s], wheel speeds [rad/s], motor speeds [rpm], channels [mV].
"""

from __future__ import annotations

import enum
import math
import os
import socket
from collections.abc import Sequence
from typing import NamedTuple, Protocol

from jaxslide_runtime import qolo

# ---------------------------------------------------------------------------------------------
# DAC8532 (TI SLAS475): the 24-bit input word's control byte (DB23-DB16)
# ---------------------------------------------------------------------------------------------

_LOAD_B = 1 << 5  # DB21
_LOAD_A = 1 << 4  # DB20
_BUFFER_B = 1 << 2  # DB18 (0 selects buffer A)
#: Control byte of output A and B: write the buffer and load the output, normal operation.
CONTROL_A = _LOAD_A  # 0x10
CONTROL_B = _LOAD_B | _BUFFER_B  # 0x24

#: One DAC code step [mV] (the quantisation of every channel).
DAC_LSB_MV = qolo.DAC_VREF_MV / qolo.DAC_CODE_MAX

#: Where each channel is: (board, control byte), in the order of :data:`qolo.DAC_CHANNELS`.
CHANNEL_ADDRESS = {
    "left_speed": (0, CONTROL_A),
    "right_speed": (0, CONTROL_B),
    "left_direction": (1, CONTROL_A),
    "right_direction": (1, CONTROL_B),
}
_CHANNEL_AT = {address: name for name, address in CHANNEL_ADDRESS.items()}
#: The order of the transfers of one command: directions first, as the robot's ``write_DA``.
WRITE_ORDER = ("left_direction", "right_direction", "left_speed", "right_speed")
#: The order of the transfers of :meth:`QoloWheels.disable`: speeds first, so a transfer that
#: fails half-way has already zeroed what it could of the speed.
DISABLE_ORDER = ("left_speed", "right_speed", "left_direction", "right_direction")
#: Bytes of one addressed transfer: the board, then the DAC8532's 24-bit word.
TRANSFER_SIZE = 4

# ---------------------------------------------------------------------------------------------
# The kinematic chain
# ---------------------------------------------------------------------------------------------

#: Largest |motor rpm| a command may ask for: the motor limit, or the rpm of the speed
#: channels' 4900 mV cap if lower (1176 rpm).
RPM_LIMIT = min(qolo.MAX_MOTOR_RPM,
                (qolo.DAC_MAX_MV - qolo.DAC_SPEED_ZERO_MV) / qolo.DAC_FULL_SCALE_MV
                * qolo.MAX_MOTOR_RPM)
#: Millivolts per motor rpm on a speed channel.
MV_PER_RPM = qolo.DAC_FULL_SCALE_MV / qolo.MAX_MOTOR_RPM
#: A direction channel reads forward at or above this [mV], reverse at or above
#: :data:`DIRECTION_REVERSE_THRESHOLD_MV`, off below (half-way between the levels; how the
#: harness reads the channels back, the MBED's own thresholds are not public).
DIRECTION_FORWARD_THRESHOLD_MV = 0.5 * (qolo.DAC_DIRECTION_FORWARD_MV
                                        + qolo.DAC_DIRECTION_REVERSE_MV)
DIRECTION_REVERSE_THRESHOLD_MV = 0.5 * (qolo.DAC_DIRECTION_REVERSE_MV
                                        + qolo.DAC_DIRECTION_OFF_MV)
#: Wheel speed of one DAC step on a speed channel [rad/s], and the body velocities it moves:
#: v by at most r·q (both wheels off by < q), ω by at most r·q/b.
WHEEL_SPEED_QUANTUM = DAC_LSB_MV / MV_PER_RPM / qolo.RPM_PER_WHEEL_RAD_S
LINEAR_QUANTUM = qolo.WHEEL_RADIUS * WHEEL_SPEED_QUANTUM
ANGULAR_QUANTUM = qolo.WHEEL_RADIUS * WHEEL_SPEED_QUANTUM / qolo.HALF_TRACK


class DacMillivolts(NamedTuple):
    """The four DAC channels [mV] (the order of :data:`qolo.DAC_CHANNELS`)."""

    left_speed: float
    right_speed: float
    left_direction: float
    right_direction: float


#: Every channel at 0 mV: speed zero and the directions off (the drive disabled).
DISABLED = DacMillivolts(qolo.DAC_SPEED_ZERO_MV, qolo.DAC_SPEED_ZERO_MV,
                         qolo.DAC_DIRECTION_OFF_MV, qolo.DAC_DIRECTION_OFF_MV)


def wheel_speeds(linear: float, angular: float) -> tuple[float, float]:
    """Left and right wheel angular speeds [rad/s] of body velocity (v [m/s], ω [rad/s]):
    (v ∓ b ω) / r, no limit applied."""
    return ((linear - qolo.HALF_TRACK * angular) / qolo.WHEEL_RADIUS,
            (linear + qolo.HALF_TRACK * angular) / qolo.WHEEL_RADIUS)


def motor_rpm(linear: float, angular: float) -> tuple[float, float]:
    """Left and right motor speeds [rpm] of (v, ω) through the gear ratio, signed, no limit."""
    left, right = wheel_speeds(linear, angular)
    return left * qolo.RPM_PER_WHEEL_RAD_S, right * qolo.RPM_PER_WHEEL_RAD_S


def saturation_scale(linear: float, angular: float) -> float:
    """The factor in (0, 1] by which both wheels of (v, ω) are scaled so that neither needs
    more than :data:`RPM_LIMIT` (1 when neither does). Scaling both wheels scales v and ω by
    the same factor: the curvature ω/v is kept."""
    fastest = max(abs(rpm) for rpm in motor_rpm(linear, angular))
    return 1.0 if fastest <= RPM_LIMIT else RPM_LIMIT / fastest


def limited_velocity(linear: float, angular: float) -> tuple[float, float]:
    """The body velocity (v, ω) the wheels are commanded for (v, ω): saturation applied, DAC
    quantisation not; (0, 0) for a non-finite input."""
    if not (math.isfinite(linear) and math.isfinite(angular)):
        return 0.0, 0.0
    scale = saturation_scale(linear, angular)
    return linear * scale, angular * scale


def _channel_pair(rpm: float) -> tuple[float, float]:
    """(speed [mV], direction [mV]) of one motor: the robot's ``write_DA``."""
    speed = min(qolo.DAC_SPEED_ZERO_MV + MV_PER_RPM * abs(rpm), qolo.DAC_MAX_MV)
    direction = qolo.DAC_DIRECTION_REVERSE_MV if rpm < 0 else qolo.DAC_DIRECTION_FORWARD_MV
    return speed, direction


def rpm_millivolts(left_rpm: float, right_rpm: float) -> DacMillivolts:
    """The channels for motor speeds [rpm] as the robot writes them: |rpm| on the speed channel
    (5000 mV = 1200 rpm, capped at 4900 mV), the sign on the direction channel (5000 mV
    forward, zero included; 2500 mV reverse)."""
    left_speed, left_direction = _channel_pair(left_rpm)
    right_speed, right_direction = _channel_pair(right_rpm)
    return DacMillivolts(left_speed, right_speed, left_direction, right_direction)


def dac_millivolts(linear: float, angular: float) -> DacMillivolts:
    """The four channels [mV] for body velocity (v [m/s], ω [rad/s]), saturation applied
    (:func:`saturation_scale`). A non-finite input gives zero speed, directions forward (the
    drive enabled and stopped)."""
    return rpm_millivolts(*motor_rpm(*limited_velocity(linear, angular)))


def dac_code(millivolts: float) -> int:
    """The DAC8532 code of a channel value [mV], truncated like the robot's ``int(...)`` and
    kept in [0, 65535] (a non-finite value gives 0)."""
    if not math.isfinite(millivolts):
        return 0
    code = int(millivolts * qolo.DAC_CODE_MAX / qolo.DAC_VREF_MV)
    return min(max(code, 0), qolo.DAC_CODE_MAX)


def _transfer(name: str, millivolts: float) -> bytes:
    board, control = CHANNEL_ADDRESS[name]
    code = dac_code(millivolts)
    return bytes((board, control, code >> 8, code & 0xFF))


def encode_transfers(millivolts: DacMillivolts, order: Sequence[str] = WRITE_ORDER
                     ) -> list[bytes]:
    """The addressed SPI transfers that set the channels, in ``order`` (directions first by
    default): each ``[board, control, code >> 8, code & 0xFF]`` (see the module docstring)."""
    values = millivolts._asdict()
    return [_transfer(name, values[name]) for name in order]


def decode_transfers(transfers: Sequence[bytes],
                     previous: DacMillivolts = DISABLED) -> DacMillivolts:
    """What the channels hold [mV] after ``transfers`` (the inverse of
    :func:`encode_transfers`, exact up to :data:`DAC_LSB_MV`), starting from ``previous``
    (channels no transfer writes keep their value). Raises ``ValueError`` naming the transfer
    and the reason for a transfer that is not one :func:`encode_transfers` can produce."""
    values = previous._asdict()
    for index, data in enumerate(transfers):
        data = bytes(data)
        if len(data) != TRANSFER_SIZE:
            raise ValueError(f"transfer {index}: {len(data)} bytes, expected {TRANSFER_SIZE}")
        name = _CHANNEL_AT.get((data[0], data[1]))
        if name is None:
            raise ValueError(f"transfer {index}: board {data[0]} with control byte "
                             f"0x{data[1]:02x} is no Qolo DAC channel (boards 0, 1; control "
                             f"0x{CONTROL_A:02x} or 0x{CONTROL_B:02x})")
        values[name] = ((data[2] << 8) | data[3]) * DAC_LSB_MV
    return DacMillivolts(**values)


def _wheel_from_channels(speed_mv: float, direction_mv: float) -> float:
    """Wheel speed [rad/s] the drive reads from one (speed, direction) pair [mV]."""
    if direction_mv >= DIRECTION_FORWARD_THRESHOLD_MV:
        sign = 1.0
    elif direction_mv >= DIRECTION_REVERSE_THRESHOLD_MV:
        sign = -1.0
    else:
        return 0.0  # direction off: the drive is disabled
    rpm = max(speed_mv - qolo.DAC_SPEED_ZERO_MV, 0.0) / MV_PER_RPM
    return sign * rpm / qolo.RPM_PER_WHEEL_RAD_S


def body_velocity_from_millivolts(millivolts: DacMillivolts) -> tuple[float, float]:
    """The body velocity (v [m/s], ω [rad/s]) the channels [mV] command: the inverse of
    :func:`dac_millivolts` for the harness's fake DAC (a direction channel off stops its
    wheel). v = r (ω_R + ω_L) / 2, ω = r (ω_R − ω_L) / (2 b)."""
    left = _wheel_from_channels(millivolts.left_speed, millivolts.left_direction)
    right = _wheel_from_channels(millivolts.right_speed, millivolts.right_direction)
    return (qolo.WHEEL_RADIUS * (right + left) / 2.0,
            qolo.WHEEL_RADIUS * (right - left) / (2.0 * qolo.HALF_TRACK))


# ---------------------------------------------------------------------------------------------
# SPI devices
# ---------------------------------------------------------------------------------------------

#: Default SPI clock of :class:`SpidevDevice` [Hz] (see the module docstring).
SPI_SPEED_HZ = 250_000


class SpiDevice(Protocol):
    """Qolo's DAC bus: addressed transfers out, nothing read back.

    ``xfer(data)`` clocks ``data[1:]`` out (MSB first) with the chip select of board ``data[0]``
    asserted, and returns whether it went out: a failure is a value (False, with the device's
    ``failed`` count and ``last_error`` updated), never an exception. ``close()`` releases the
    device; it never raises.
    """

    def xfer(self, data: bytes) -> bool: ...

    def close(self) -> None: ...


class RecordingSpi:
    """A fake bus that records every transfer's bytes (in ``transfers``), for tests.

    Set ``fail`` to an ``OSError`` to make every following transfer fail (recorded in
    ``failed`` and ``last_error``, not in ``transfers``)."""

    def __init__(self) -> None:
        self.transfers: list[bytes] = []
        self.fail: OSError | None = None
        self.failed = 0
        self.last_error: str | None = None
        self.closed = False

    def xfer(self, data: bytes) -> bool:
        if self.fail is not None or self.closed:
            self.failed += 1
            self.last_error = str(self.fail) if self.fail is not None else "closed"
            return False
        self.transfers.append(bytes(data))
        return True

    def close(self) -> None:
        self.closed = True


class SpidevDevice:
    """The DAC boards through Linux spidev: board k is ``/dev/spidev{bus}.{device}`` for
    ``(bus, device) = devices[k]`` (mode, bits and clock set on each).

    Imports ``spidev`` when constructed (the ``spi`` extra). Raises ``OSError`` if a device
    cannot be opened: construction runs during configuration, before the loop is active.
    """

    def __init__(self, devices: Sequence[tuple[int, int]] = ((qolo.DAC_SPI_BUS, 0),
                                                             (qolo.DAC_SPI_BUS, 1)),
                 max_speed_hz: int = SPI_SPEED_HZ, mode: int = qolo.DAC_SPI_MODE) -> None:
        try:
            import spidev
        except ImportError as error:
            raise ImportError("SpidevDevice needs the spidev package: "
                              "pip install jaxslide-runtime[spi]") from error
        self.failed = 0
        self.last_error: str | None = None
        self._devices = []
        try:
            for bus, device in devices:
                handle = spidev.SpiDev()
                self._devices.append(handle)
                handle.open(bus, device)
                handle.mode = mode
                handle.bits_per_word = 8
                handle.max_speed_hz = max_speed_hz
        except OSError:
            self.close()
            raise

    def xfer(self, data: bytes) -> bool:
        try:
            self._devices[data[0]].xfer2(list(data[1:]))
        except (OSError, IndexError, ValueError) as error:
            self.failed += 1
            self.last_error = repr(error)
            return False
        return True

    def close(self) -> None:
        for handle in self._devices:
            try:
                handle.close()
            except OSError:
                pass
        self._devices = []


class DatagramSpi:
    """The bus as datagrams: each transfer is sent as one datagram to the UNIX datagram socket
    at ``path`` (bound by the hardware-in-the-loop harness, which decodes the transfers with
    :func:`decode_transfers`). Non-blocking: a missing receiver, a full buffer or any other
    socket error drops the transfer and is counted (``failed``, ``last_error``), never raised.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        self.sent = 0
        self.failed = 0
        self.last_error: str | None = None
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._socket.setblocking(False)

    def xfer(self, data: bytes) -> bool:
        try:
            self._socket.sendto(bytes(data), self.path)
        except OSError as error:
            self.failed += 1
            self.last_error = repr(error)
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        self._socket.close()


def _spidev_name(text: str) -> tuple[int, int] | None:
    bus, dot, device = text.partition(".")
    return (int(bus), int(device)) if dot and bus.isdigit() and device.isdigit() else None


def open_spi(spec: str) -> SpiDevice:
    """The bus named by ``spec``: ``spidev:B0.D0,B1.D1`` (board k on ``/dev/spidevBk.Dk``,
    e.g. ``spidev:1.0,1.1``), ``socket:PATH`` (:class:`DatagramSpi`) or ``record``
    (:class:`RecordingSpi`). Raises ``ValueError`` for anything else."""
    kind, _, rest = spec.partition(":")
    if kind == "record" and not rest:
        return RecordingSpi()
    if kind == "socket" and rest:
        return DatagramSpi(rest)
    if kind == "spidev":
        devices = [_spidev_name(part) for part in rest.split(",")]
        if len(devices) == 2 and None not in devices:
            return SpidevDevice(devices)
        raise ValueError(f"SPI spec {spec!r}: expected spidev:BUS.DEV,BUS.DEV (one spidev "
                         f"device per DAC board, e.g. spidev:1.0,1.1)")
    raise ValueError(f"SPI spec {spec!r}: expected spidev:BUS.DEV,BUS.DEV, socket:PATH or "
                     f"record")


# ---------------------------------------------------------------------------------------------
# The wheel output
# ---------------------------------------------------------------------------------------------


class WheelFault(enum.IntFlag):
    """What went wrong in the latest :class:`QoloWheels` call (several may be set)."""

    NONE = 0
    #: A non-finite (v, ω) was replaced by zero speed.
    NONFINITE_COMMAND = enum.auto()
    #: A transfer failed (the bus's error, or an exception from a foreign device).
    SPI = enum.auto()
    #: Called after :meth:`QoloWheels.close`: nothing was sent.
    CLOSED = enum.auto()


class QoloWheels:
    """The WheelOutput of Qolo (interfaces.py): (v, ω) → the four DAC channels over ``spi``.

    ``fault`` holds the :class:`WheelFault` of the latest call; ``millivolts`` the channels of
    the latest fully sent command (None before the first, or after a failed one: the DAC may
    hold a mix); ``scale`` the saturation factor of the latest command; ``errors`` counts
    failed calls. No method raises.
    """

    def __init__(self, spi: SpiDevice) -> None:
        self._spi = spi
        self._closed = False
        self.fault = WheelFault.NONE
        self.millivolts: DacMillivolts | None = None
        self.scale = 1.0
        self.errors = 0

    def _send(self, millivolts: DacMillivolts, order: Sequence[str], stop_on_error: bool
              ) -> bool:
        ok = True
        for data in encode_transfers(millivolts, order):
            try:
                sent = bool(self._spi.xfer(data))
            except Exception:  # noqa: BLE001 - a foreign device raising must not reach the loop
                sent = False
            if not sent:
                ok = False
                if stop_on_error:
                    break
        if not ok:
            self.fault |= WheelFault.SPI
            self.errors += 1
        self.millivolts = millivolts if ok else None
        return ok

    def write(self, linear: float, angular: float) -> None:
        """Command body velocity (v [m/s], ω [rad/s]). A non-finite input sends zero speed
        (``NONFINITE_COMMAND``). A failed transfer stops the command's remaining transfers, so
        no speed goes out after a direction that may not have (``SPI``)."""
        self.fault = WheelFault.NONE
        if self._closed:
            self.fault = WheelFault.CLOSED
            return
        try:
            linear, angular = float(linear), float(angular)
        except (TypeError, ValueError):
            linear = angular = math.nan
        if not (math.isfinite(linear) and math.isfinite(angular)):
            self.fault |= WheelFault.NONFINITE_COMMAND
            linear = angular = 0.0
        self.scale = saturation_scale(linear, angular)
        self._send(dac_millivolts(linear, angular), WRITE_ORDER, stop_on_error=True)

    def disable(self) -> None:
        """Every channel at 0 mV: speed zero and the directions off, speeds first; each
        transfer is tried even if an earlier one failed. Safe to repeat and after a failure."""
        self.fault = WheelFault.NONE
        if self._closed:
            self.fault = WheelFault.CLOSED
            return
        self.scale = 1.0
        self._send(DISABLED, DISABLE_ORDER, stop_on_error=False)

    def close(self) -> None:
        """Disable, then release the bus. Safe to repeat."""
        if self._closed:
            return
        self.disable()
        self._closed = True
        try:
            self._spi.close()
        except Exception:  # noqa: BLE001 - releasing a broken device must not reach the loop
            self.fault |= WheelFault.SPI
