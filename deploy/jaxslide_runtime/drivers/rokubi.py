"""Bota Systems Rokubi F/T sensor over serial: the frame codec, a resynchronising frame parser,
the pyserial driver (a ``ForceSensor``) and a byte-level fake of the device (SPEC §10).

Data frame (37 bytes, little-endian, struct ``<BHffffffIfH``)::

    offset  0     header 0xAA
            1     uint16 status
            3     float32 F_x, F_y, F_z [N], M_x, M_y, M_z [N·m] in S
            27    uint32 timestamp [µs] (the sensor's counter; wraps every 2³² µs ≈ 71.6 min)
            31    float32 temperature [°C]
            35    uint16 CRC-16/X-25 over bytes 1..34 (status to temperature), little-endian

Configuration is an ASCII exchange. Each command is written without a terminator and the
sensor answers ``r,<d>,<letter>,<code>``, ``code`` 0 meaning success::

    C                       configuration mode (stops streaming)      ack  r,0,C,0
    c,<tc>,<cal>,<fmt>,<b>  temperature compensation 0/1, calibration matrix 0/1,
                            data format (0 binary, 1 CSV), baud code  ack  r,0,c,0
    f,<sinc>,<chop>,<fast>,<fir_disable>   the ADC filter             ack  r,0,f,0
    R                       run mode (streaming)                      ack  r,0,R,0

What was found, and where (public sources read through the code search index):

- Bota's Python serial example (``bota_serial_example.py`` of gitlab.com/botasys/legacy/
  python_interface; read in a public copy, a CSV-logging variant that names that origin):
  the four commands and their order (C, c, f, R), the acknowledgements ``r,0,C,0``,
  ``r,0,c,0``, ``r,0,f,0``, ``r,0,R,0`` (waited for with ``read_until``), the defaults
  ``c,0,1,0,4`` (temperature compensation off, "recommended"; calibration on; binary; 460800
  baud) and ``f,<sinc>,0,0,1``, the baud codes 0..4 = 9600, 57600, 115200, 230400, 460800,
  the output period 1.953125e-5 s × sinc length, the frame offsets above, and the CRC as
  ``crc.Configuration(16, 0x1021, 0xFFFF, 0xFFFF, True, True)`` (= CRC-16/X-25) over the 34
  data bytes, compared with ``struct.unpack('<H', ...)`` of the two bytes after them (so the
  CRC is little-endian). Its parser resynchronises by reading byte by byte until a 0xAA whose
  CRC checks.
- Bota's ROS driver ``rokubimini_serial`` (gitlab.com/botasys/bota_driver,
  ``RokubiminiSerialImpl.cpp`` and ``RokubiminiSerialCommunication.hpp``; read as indexed,
  without the hosting repository's name): the acknowledgement pattern ``r,\\d,\\w,\\d`` with a
  non-zero last digit an error code, the command formats ``c,%u,%u,%u,%u`` and
  ``f,%u,%u,%u,%u``, the input buffer flushed before each command, the CRC computed by
  ``crc_ccitt_update`` from 0xFFFF and inverted (the same CRC-16/X-25), and the status word
  as bit fields from bit 0: ``app_took_too_long`` (the sensor skips measurements; a warning),
  ``overrange``, ``invalid_measurements`` (an error), ``raw_measurements`` (uncalibrated gauge
  values), bits 4..15 reserved. The ROS documentation there lists the sinc lengths
  51, 64, 128, 205, 256, 512 (1000, 800, 400, 250, 200, 100 Hz).
- Bota's MATLAB examples (github.com/BOTAsys/matlab, ``bota_serial/configSerial.m``,
  ``readSerialFrame.m``): the same C / f / R sequence and the same frame layout.

Not found: the Rokubi's measuring range (the bounds below are named constants with a wide
margin: the largest range seen, Bota's bigger SensONE, is 1800 N and 60 N·m), the bytes (if
any) that terminate an acknowledgement (the driver searches for the pattern and passes what
follows to the parser; the fake sends none), and whether the sensor accepts ``c``/``f`` in run
mode (the driver always sends ``C`` first; the fake refuses them outside configuration mode).

Robustness beyond the CRC: a 16-bit CRC lets about 1 in 65 536 random candidates through, so
``FrameParser`` accepts a frame only if, in addition, the reserved status bits are clear, the
six values and the temperature lie inside plausible bounds (which also excludes NaN and ±inf),
the timestamp continues the previous accepted frame (0 < step ≤ ``max_step``) and so does the
temperature (|step| ≤ ``max_temperature_step``: a board's temperature cannot jump between two
frames, and damage after the timestamp field lands in the temperature). After any
loss of synchronisation (and at start) two back-to-back frames that pass every check and
whose timestamps are consistent are required before anything is accepted again. Hence:
in-place errors within the CRC's guarantee (up to 3 bits, any odd number of bits, a burst of
up to 16 bits) are always rejected; misaligned damage (dropped or inserted bytes, garbage,
truncation) need a CRC collision (2⁻¹⁶) *and* a timestamp that lands within ``max_step`` of
the expected one (≈ 1e-5), or, when the damage is behind the timestamp, a temperature within
``max_temperature_step`` of the previous one (≈ 1e-3), *and* plausible values; CRC-valid
frames with impossible contents are rejected by the checks. What no parser of this format can
catch: an in-place error of 4 or more bits (or a longer burst) that passes the CRC (≈ 2⁻¹⁶ of
them) while leaving status, values and timestamp plausible, e.g. flips in float mantissas.
``benchmarks/fuzz_frames.py`` measures both classes separately.

The driver does not sleep and reads no clock: ``read`` never blocks unless the caller asks for
lockstep bytes, and the configuration timeouts in ``open`` are pyserial's own read timeouts.
"""

from __future__ import annotations

import binascii
import contextlib
import os
import re
import select
import struct
from typing import NamedTuple

import numpy as np
import serial
from serial import serialutil

from jaxslide_runtime.interfaces import SensorFault, SensorRead, SensorSample

# ---------------------------------------------------------------------------------------------
# Frame format
# ---------------------------------------------------------------------------------------------

FRAME_HEADER = 0xAA
FRAME_STRUCT = struct.Struct("<BHffffffIfH")
FRAME_SIZE = FRAME_STRUCT.size  # 37
#: Bytes covered by the CRC: status .. temperature (offsets 1..34).
CRC_SPAN = slice(1, FRAME_SIZE - 2)

#: Status word bits (bota_driver's ``DataStatus``; bit 0 first).
STATUS_APP_TOOK_TOO_LONG = 1 << 0  # sensor skipped measurements (warning; values valid)
STATUS_OVERRANGE = 1 << 1  # measuring range exceeded
STATUS_INVALID_MEASUREMENTS = 1 << 2  # measurements invalid
STATUS_RAW_MEASUREMENTS = 1 << 3  # raw gauge values, not calibrated forces
STATUS_DEFINED_MASK = 0x000F
STATUS_RESERVED_MASK = 0xFFF0
#: Frames with any of these bits are genuine but their wrench is not delivered.
STATUS_REJECT_MASK = STATUS_OVERRANGE | STATUS_INVALID_MEASUREMENTS | STATUS_RAW_MEASUREMENTS

#: Plausibility bounds on a frame's values. The Rokubi's range was not found; these are above
#: the largest Bota range seen (SensONE: 1800 N, 60 N·m) so no real reading is cut, while a
#: random float32 passes with probability ≈ 1/2 per value (which, with the other checks,
#: keeps CRC-colliding garbage out).
FORCE_LIMIT = 2000.0  # [N]
MOMENT_LIMIT = 100.0  # [N·m]
#: Temperature bounds [°C]: the industrial electronics range; outside it a reading is garbage.
TEMPERATURE_RANGE = (-40.0, 125.0)
#: Largest timestamp step [s] between consecutive accepted frames counted as continuous:
#: 5 periods at the slowest configurable rate (sinc 512, 100 Hz), 20 at 400 Hz. A larger
#: forward step is a TIMESTAMP_GAP, a backward one a SENSOR_RESET (both confirmed first).
MAX_TIMESTAMP_STEP = 0.05

#: Largest temperature change [°C] between consecutive accepted frames (≤ 50 ms apart): far
#: above what a sensor board does (its temperature drifts over seconds to minutes), far below
#: what a misaligned or damaged temperature field reads. A larger change needs confirmation.
MAX_TEMPERATURE_STEP = 1.0

_U32 = 0xFFFFFFFF
_HALF_U32 = 1 << 31

# CRC-16/X-25 is the reflected CCITT CRC (poly 0x1021, init 0xFFFF, xorout 0xFFFF). binascii's
# crc_hqx is the non-reflected one; on bit-reversed bytes it yields the bit-reversed register,
# so the whole CRC runs in C.
_REVERSE_BITS = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
#: crc_hqx register after payload + its little-endian X-25 CRC (the HDLC "good FCS" residue
#: 0xF0B8, bit-reversed): a frame's CRC checks iff this is the result over bytes 1..36.
_X25_RESIDUE_REVERSED = 0x1D0F


def crc16_x25(data: bytes) -> int:
    """CRC-16/X-25 of ``data`` (poly 0x1021 reflected, init 0xFFFF, xorout 0xFFFF); the check
    value of b"123456789" is 0x906E."""
    c = binascii.crc_hqx(bytes(data).translate(_REVERSE_BITS), 0xFFFF)
    return ((_REVERSE_BITS[c & 0xFF] << 8) | _REVERSE_BITS[c >> 8]) ^ 0xFFFF


def encode_frame(wrench6, timestamp_us: int, status: int = 0, temperature: float = 25.0) -> bytes:
    """The 37 bytes the sensor sends for ``wrench6`` (6,) [N, N·m] (rounded to float32),
    ``timestamp_us`` [µs] (taken modulo 2³², as the sensor's counter wraps), ``status`` (uint16)
    and ``temperature`` [°C]. Raises ValueError for a wrong shape or status."""
    values = [float(v) for v in np.asarray(wrench6, dtype=np.float64).reshape(-1)]
    if len(values) != 6:
        raise ValueError(f"wrench6 must have 6 values, got {len(values)}")
    if not 0 <= int(status) <= 0xFFFF:
        raise ValueError(f"status must be a uint16, got {status}")
    body = FRAME_STRUCT.pack(
        FRAME_HEADER, int(status), *values, int(timestamp_us) & _U32, float(temperature), 0
    )
    return body[:-2] + struct.pack("<H", crc16_x25(body[CRC_SPAN]))


class DecodedFrame(NamedTuple):
    """The fields of one frame, as sent (no plausibility checks)."""

    status: int
    wrench: tuple  # (6,) float32 values as floats [N, N·m]
    timestamp_us: int  # raw uint32 counter [µs]
    temperature: float  # [°C]


def decode_frame(frame: bytes) -> DecodedFrame:
    """Decode exactly one 37-byte frame; ValueError naming the reason for a wrong length,
    header or CRC. (Tools and tests; the loop uses ``FrameParser``.)"""
    if len(frame) != FRAME_SIZE:
        raise ValueError(f"a frame has {FRAME_SIZE} bytes, got {len(frame)}")
    f = FRAME_STRUCT.unpack(bytes(frame))
    if f[0] != FRAME_HEADER:
        raise ValueError(f"header 0x{f[0]:02X}, expected 0x{FRAME_HEADER:02X}")
    crc = crc16_x25(frame[CRC_SPAN])
    if crc != f[10]:
        raise ValueError(f"CRC 0x{f[10]:04X} in the frame, 0x{crc:04X} computed")
    return DecodedFrame(f[1], f[2:8], f[8], f[9])


# ---------------------------------------------------------------------------------------------
# Parser
# ---------------------------------------------------------------------------------------------


class Frame(NamedTuple):
    """One accepted frame.

    status: the status word (0, or STATUS_APP_TOOK_TOO_LONG: rejected bits are never here)
    wrench: (6,) tuple of floats (F_x, F_y, F_z, M_x, M_y, M_z) [N, N·m], float32-exact
    timestamp_us: the raw uint32 counter [µs]
    sensor_time: the counter unwrapped across 2³² µs wraps [s] (restarts at a SENSOR_RESET)
    temperature: [°C]
    raw: the frame's 37 bytes
    """

    status: int
    wrench: tuple
    timestamp_us: int
    sensor_time: float
    temperature: float
    raw: bytes


_OK, _BAD_HEADER, _BAD_CRC, _BAD_STATUS, _BAD_VALUE = range(5)


class FrameParser:
    """Resynchronising state machine over the byte stream of a Rokubi (SPEC §10).

    ``feed(data)`` returns the frames accepted from the bytes so far, oldest first. Between
    calls it keeps at most 2·37 − 1 bytes (an incomplete frame, or a candidate waiting for its
    confirming successor), so memory is bounded whatever arrives.

    States: *synced* (the next frame is expected right after the last one) and *searching*
    (scan with ``bytes.find`` for the next 0xAA). In sync a frame is accepted when its header,
    CRC, reserved status bits, values, temperature, timestamp step (0 < step ≤ max_step) and
    temperature step (≤ max_temperature_step) all check. A CRC-valid frame whose values or
    status are implausible is rejected in place (BAD_VALUE / STATUS) without losing sync. A wrong header or CRC (RESYNC, and CRC) loses
    sync; so does a timestamp or temperature step outside its bound, because such a frame is
    accepted only once confirmed. Searching, a candidate A is confirmed by the frame B right
    behind it: both pass every check, 0 < t_B − t_A ≤ max_step and |T_B − T_A| ≤
    max_temperature_step. Then, against the last accepted frame L:
    A continues L (normal), or B continues L while A does not (A is a stray: a duplicate or
    replay; A is dropped), or A is behind L (SENSOR_RESET: the unwrapped time restarts at t_A),
    or A is more than max_step ahead (TIMESTAMP_GAP). Bytes skipped are counted; RESYNC is
    raised for bytes skipped after the first sync (garbage before the first frame is not a
    fault).

    Faults accumulate until ``take_faults()``. Counters (cumulative): ``accepted``,
    ``rejected`` (CRC-valid frames or in-sync frame slots not accepted), ``crc_errors``
    (in sync), ``status_frames``, ``bad_value_frames``, ``skipped_bytes``, ``resyncs`` (losses
    of sync), ``gaps``, ``resets``.
    """

    def __init__(
        self,
        max_step: float = MAX_TIMESTAMP_STEP,
        force_limit: float = FORCE_LIMIT,
        moment_limit: float = MOMENT_LIMIT,
        temperature_range: tuple[float, float] = TEMPERATURE_RANGE,
        max_temperature_step: float = MAX_TEMPERATURE_STEP,
    ):
        if not 0.0 < max_step < _HALF_U32 * 1e-6:
            raise ValueError(f"max_step must be in (0, {_HALF_U32 * 1e-6:.0f}) s, got {max_step}")
        self.max_step_us = round(max_step * 1e6)
        self.force_limit = float(force_limit)
        self.moment_limit = float(moment_limit)
        self.temperature_range = (float(temperature_range[0]), float(temperature_range[1]))
        self.max_temperature_step = float(max_temperature_step)
        self._buf = bytearray()
        self._synced = False
        self._ever_synced = False
        self._last_ts = 0  # raw counter of the last accepted (or in-sync status) frame
        self._last_temperature = 0.0  # its temperature [°C]
        self._unwrapped_us = 0
        self._faults = SensorFault.NONE
        self.accepted = 0
        self.rejected = 0
        self.crc_errors = 0
        self.status_frames = 0
        self.bad_value_frames = 0
        self.skipped_bytes = 0
        self.resyncs = 0
        self.gaps = 0
        self.resets = 0

    @property
    def synced(self) -> bool:
        """Whether the next frame is expected right after the last one."""
        return self._synced

    @property
    def pending_bytes(self) -> int:
        """Bytes held for the next ``feed`` (< 2·37)."""
        return len(self._buf)

    def take_faults(self) -> SensorFault:
        """The faults seen since the previous call (then cleared)."""
        faults, self._faults = self._faults, SensorFault.NONE
        return faults

    def counters(self) -> dict[str, int]:
        return {
            "accepted": self.accepted,
            "rejected": self.rejected,
            "crc_errors": self.crc_errors,
            "status_frames": self.status_frames,
            "bad_value_frames": self.bad_value_frames,
            "skipped_bytes": self.skipped_bytes,
            "resyncs": self.resyncs,
            "gaps": self.gaps,
            "resets": self.resets,
        }

    def _inspect(self, buf, rev, pos):
        """(verdict, fields) of the candidate frame at ``pos`` (37 bytes must be there)."""
        if buf[pos] != FRAME_HEADER:
            return _BAD_HEADER, None
        if binascii.crc_hqx(rev[pos + 1 : pos + FRAME_SIZE], 0xFFFF) != _X25_RESIDUE_REVERSED:
            return _BAD_CRC, None
        f = FRAME_STRUCT.unpack_from(buf, pos)
        if f[1] & STATUS_RESERVED_MASK:
            return _BAD_STATUS, f
        fl = self.force_limit
        ml = self.moment_limit
        t_lo, t_hi = self.temperature_range
        # Chained comparisons are False for NaN, so they also reject non-finite values.
        if not (
            -fl <= f[2] <= fl
            and -fl <= f[3] <= fl
            and -fl <= f[4] <= fl
            and -ml <= f[5] <= ml
            and -ml <= f[6] <= ml
            and -ml <= f[7] <= ml
            and t_lo <= f[9] <= t_hi
        ):
            return _BAD_VALUE, f
        return _OK, f

    def _reject_implausible(self, verdict) -> None:
        self.rejected += 1
        if verdict == _BAD_STATUS:
            self.status_frames += 1
            self._faults |= SensorFault.STATUS
        else:
            self.bad_value_frames += 1
            self._faults |= SensorFault.BAD_VALUE

    def _skip(self, count: int) -> None:
        if count > 0:
            self.skipped_bytes += count
            if self._ever_synced:
                self._faults |= SensorFault.RESYNC

    def _deliver(self, f, buf, pos, out) -> None:
        """A frame in sequence: stamp it, and hand it out unless its status rejects it."""
        status = f[1]
        if status & STATUS_DEFINED_MASK:
            self._faults |= SensorFault.STATUS
            if status & STATUS_REJECT_MASK:
                self.status_frames += 1
                self.rejected += 1
                return
        self.accepted += 1
        out.append(
            Frame(status, f[2:8], f[8], self._unwrapped_us * 1e-6, f[9], bytes(buf[pos : pos + FRAME_SIZE]))
        )

    def feed(self, data: bytes) -> list[Frame]:
        """Parse ``data`` (appended to what is pending); never raises for any bytes."""
        buf = self._buf
        buf += data
        rev = buf.translate(_REVERSE_BITS)
        n = len(buf)
        pos = 0
        out: list[Frame] = []
        max_step = self.max_step_us
        max_dt = self.max_temperature_step
        inspect = self._inspect
        while True:
            if self._synced:
                if n - pos < FRAME_SIZE:
                    break
                verdict, f = inspect(buf, rev, pos)
                if verdict == _OK:
                    step = (f[8] - self._last_ts) & _U32
                    if 0 < step <= max_step and -max_dt <= f[9] - self._last_temperature <= max_dt:
                        self._unwrapped_us += step
                        self._last_ts = f[8]
                        self._last_temperature = f[9]
                        self._deliver(f, buf, pos, out)
                        pos += FRAME_SIZE
                        continue
                    # A discontinuity is accepted only once confirmed: search from here.
                    self._synced = False
                    self.resyncs += 1
                    continue
                if verdict >= _BAD_STATUS:
                    self._reject_implausible(verdict)
                    pos += FRAME_SIZE
                    continue
                self.rejected += 1
                self.resyncs += 1
                self._faults |= SensorFault.RESYNC
                if verdict == _BAD_CRC:
                    self.crc_errors += 1
                    self._faults |= SensorFault.CRC
                self._synced = False
                self._skip(1)
                pos += 1
                continue

            p = buf.find(FRAME_HEADER, pos)
            if p < 0:
                self._skip(n - pos)
                pos = n
                break
            self._skip(p - pos)
            pos = p
            if n - p < FRAME_SIZE:
                break
            verdict_a, fa = inspect(buf, rev, p)
            if verdict_a != _OK:
                if verdict_a >= _BAD_STATUS:
                    self._reject_implausible(verdict_a)
                self._skip(1)
                pos = p + 1
                continue
            if n - p < 2 * FRAME_SIZE:
                break  # wait for the confirming frame
            q = p + FRAME_SIZE
            verdict_b, fb = inspect(buf, rev, q)
            step_ab = (fb[8] - fa[8]) & _U32 if verdict_b == _OK else 0
            if not (0 < step_ab <= max_step and -max_dt <= fb[9] - fa[9] <= max_dt):
                self.rejected += 1
                self._skip(1)
                pos = p + 1
                continue
            self._confirm(fa, fb, buf, p, q, out)
            pos = q + FRAME_SIZE
        del buf[:pos]
        return out

    def _confirm(self, fa, fb, buf, p, q, out) -> None:
        """A and B (back to back) confirmed: place A against the last accepted frame."""
        max_step = self.max_step_us
        accept_a = True
        if not self._ever_synced:
            self._unwrapped_us = fa[8]
        else:
            step_a = (fa[8] - self._last_ts) & _U32
            step_b = (fb[8] - self._last_ts) & _U32
            if 0 < step_a <= max_step:
                self._unwrapped_us += step_a
            elif 0 < step_b <= max_step:
                # B continues the old time base and A does not: A is a duplicate or a replay.
                accept_a = False
                self.rejected += 1
            elif step_a >= _HALF_U32:
                self._faults |= SensorFault.SENSOR_RESET
                self.resets += 1
                self._unwrapped_us = fa[8]
            else:
                self._faults |= SensorFault.TIMESTAMP_GAP
                self.gaps += 1
                self._unwrapped_us += step_a
        if accept_a:
            self._last_ts = fa[8]
            self._deliver(fa, buf, p, out)
        self._unwrapped_us += (fb[8] - self._last_ts) & _U32
        self._last_ts = fb[8]
        self._last_temperature = fb[9]
        self._deliver(fb, buf, q, out)
        self._synced = True
        self._ever_synced = True


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

#: Baud rate → the code of the ``c`` command (Bota's Python example).
BAUD_CODES = {9600: 0, 57600: 1, 115200: 2, 230400: 3, 460800: 4}
#: Sinc filter lengths the Rokubi accepts (bota_driver documentation).
SINC_LENGTHS = (51, 64, 128, 205, 256, 512)
#: Output period per unit of sinc length [s] (Bota's Python example: 128 → 2.5 ms, 400 Hz).
SINC_PERIOD_PER_TAP = 1.953125e-5
_ACK_PATTERN = rb"r,(\d),%s,(\d)"
_READ_CHUNK = 4096


def sensor_period(sinc_length: int) -> float:
    """The sensor's output period [s] for a sinc filter length."""
    return SINC_PERIOD_PER_TAP * sinc_length


def configuration_commands(
    baudrate: int = 460800,
    sinc_length: int = 128,
    chop_enable: bool = False,
    fast_enable: bool = False,
    fir_disable: bool = True,
    temperature_compensation: bool = False,
    calibration: bool = True,
) -> list[bytes]:
    """The commands ``open`` sends, in order: C, c (binary frames, the port's own baud rate
    so the link speed never changes under us), f, R. ValueError for an unsupported baud rate
    or sinc length."""
    if baudrate not in BAUD_CODES:
        raise ValueError(f"baudrate must be one of {sorted(BAUD_CODES)}, got {baudrate}")
    if sinc_length not in SINC_LENGTHS:
        raise ValueError(f"sinc_length must be one of {SINC_LENGTHS}, got {sinc_length}")
    comm = b"c,%d,%d,0,%d" % (bool(temperature_compensation), bool(calibration), BAUD_CODES[baudrate])
    filt = b"f,%d,%d,%d,%d" % (sinc_length, bool(chop_enable), bool(fast_enable), bool(fir_disable))
    return [b"C", comm, filt, b"R"]


# ---------------------------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------------------------

_LINK_ERRORS = (OSError, serial.SerialException, ValueError)


class RokubiSerial:
    """The Rokubi as a ``ForceSensor`` over pyserial (a device path, a pty, or any pyserial URL).

    port_or_url: ``/dev/ttyUSB0``, a pty slave path, ``loop://``, ... (``serial_for_url``)
    baudrate: 460800 (Bota's default); also sets the baud code of the ``c`` command
    sinc_length: 128 → 400 Hz, the rate of the paper's calibration data (SPEC §10)
    chop_enable, fast_enable: False; fir_disable: True (Bota's example)
    temperature_compensation: False ("recommended" in Bota's example); calibration: True
      (forces in N and N·m, not raw gauge values)
    configure: send the configuration exchange in ``open`` (False: the sensor already streams
      with a saved configuration, or a ``loop://`` test)
    ack_timeout: [s] per acknowledgement (and per command write)
    max_step, force_limit, moment_limit, temperature_range, max_temperature_step: the
      parser's checks (FrameParser)
    """

    def __init__(
        self,
        port_or_url: str,
        baudrate: int = 460800,
        *,
        sinc_length: int = 128,
        chop_enable: bool = False,
        fast_enable: bool = False,
        fir_disable: bool = True,
        temperature_compensation: bool = False,
        calibration: bool = True,
        configure: bool = True,
        ack_timeout: float = 1.0,
        max_step: float = MAX_TIMESTAMP_STEP,
        force_limit: float = FORCE_LIMIT,
        moment_limit: float = MOMENT_LIMIT,
        temperature_range: tuple[float, float] = TEMPERATURE_RANGE,
        max_temperature_step: float = MAX_TEMPERATURE_STEP,
    ):
        self.url = port_or_url
        self.baudrate = baudrate
        self.commands = configuration_commands(
            baudrate, sinc_length, chop_enable, fast_enable, fir_disable,
            temperature_compensation, calibration,
        )
        self.period = sensor_period(sinc_length)
        self.configure = configure
        if not ack_timeout > 0.0:
            raise ValueError(f"ack_timeout must be positive, got {ack_timeout}")
        self.ack_timeout = float(ack_timeout)
        self._parser_args = (max_step, force_limit, moment_limit, temperature_range, max_temperature_step)
        self.parser = FrameParser(*self._parser_args)
        self._ser = None
        self._timeout = None
        self._pending = b""

    @property
    def port(self):
        """The pyserial object (None when closed)."""
        return self._ser

    def _set_timeout(self, timeout: float) -> None:
        # pyserial reconfigures the tty on every assignment: only when it changes.
        if timeout != self._timeout:
            self._ser.timeout = timeout
            self._timeout = timeout

    def open(self) -> None:
        """Open the port, run the configuration exchange (when ``configure``) and leave the
        sensor streaming. Raises OSError (port, or an acknowledgement with an error code) or
        TimeoutError naming the command that was not acknowledged; the port is closed then."""
        self.close()
        self.parser = FrameParser(*self._parser_args)
        self._pending = b""
        self._ser = serial.serial_for_url(
            self.url, baudrate=self.baudrate, timeout=0, write_timeout=self.ack_timeout
        )
        self._timeout = 0
        if not self.configure:
            return
        try:
            for command in self.commands:
                self._pending = self._command(command)
        except BaseException:
            self._release()
            raise

    def _command(self, command: bytes) -> bytes:
        """Send one command and wait for its acknowledgement; the bytes after it."""
        name = command.decode("ascii")
        ser = self._ser
        ser.reset_input_buffer()
        try:
            ser.write(command)
        except serial.SerialTimeoutException as exc:
            raise TimeoutError(f"Rokubi: writing command {name!r} timed out") from exc
        pattern = re.compile(_ACK_PATTERN % re.escape(command[:1]))
        deadline = serialutil.Timeout(self.ack_timeout)
        got = bytearray()
        while True:
            self._set_timeout(max(deadline.time_left(), 0.0))
            got += ser.read(max(1, ser.in_waiting))
            match = pattern.search(got)
            if match is not None:
                self._set_timeout(0)
                code = int(match.group(2))
                if code != 0:
                    raise OSError(
                        f"Rokubi refused command {name!r}: acknowledgement "
                        f"{match.group(0).decode()!r} (error code {code})"
                    )
                return bytes(got[match.end() :])
            if deadline.expired():
                self._set_timeout(0)
                raise TimeoutError(
                    f"Rokubi did not acknowledge command {name!r} within {self.ack_timeout} s "
                    f"(expected r,0,{name[0]},0; last bytes {bytes(got[-24:])!r})"
                )
            if len(got) > _READ_CHUNK:
                del got[:-16]  # streaming frames: keep only a tail an ack can still start in

    def read(self, now: float, expect_bytes: int = 0, timeout: float = 1.0) -> SensorRead:
        """Drain what has arrived and return the newest valid frame, stamped ``received=now``.

        Never blocks when ``expect_bytes`` is 0. With ``expect_bytes > 0`` (lockstep HIL) it
        first waits until that many bytes arrive in this call or ``timeout`` [s] passes. Never
        raises: a port error (closed, unplugged, an OS error) is SensorFault.LINK."""
        faults = SensorFault.NONE
        data = self._pending
        self._pending = b""
        ser = self._ser
        if ser is None:
            faults |= SensorFault.LINK
        else:
            try:
                if expect_bytes > 0:
                    self._set_timeout(max(float(timeout), 0.0))
                    data += ser.read(int(expect_bytes))
                    self._set_timeout(0)
                while True:
                    chunk = ser.read(_READ_CHUNK)
                    data += chunk
                    if len(chunk) < _READ_CHUNK:
                        break
            except _LINK_ERRORS:
                faults |= SensorFault.LINK
        parser = self.parser
        rejected_before = parser.rejected
        frames = parser.feed(data) if data else []
        faults |= parser.take_faults()
        sample = None
        if frames:
            f = frames[-1]
            sample = SensorSample(
                np.array(f.wrench, dtype=np.float64), f.sensor_time, float(now), f.status, f.temperature
            )
        return SensorRead(sample, faults, len(frames), parser.rejected - rejected_before)

    def _release(self) -> None:
        ser, self._ser = self._ser, None
        self._timeout = None
        if ser is not None:
            with contextlib.suppress(Exception):  # close() never raises
                ser.close()

    def close(self) -> None:
        """Stop streaming (``C``: configuration mode) and release the port. Never raises."""
        ser = self._ser
        if ser is not None and self.configure:
            with contextlib.suppress(Exception):  # a dead port is closed all the same
                ser.write(b"C")
        self._release()


# ---------------------------------------------------------------------------------------------
# The device side, at the byte level (tests and HIL)
# ---------------------------------------------------------------------------------------------

#: Text Bota's Python example waits for after the sensor boots (its terminator is assumed).
BOOT_TEXT = b"App Init\r\n"
_COMMAND_RE = re.compile(rb"[CRs]|c,(\d),(\d),(\d),(\d)|f,(\d+),(\d),(\d),(\d)")
_COMMAND_PREFIX_RE = re.compile(rb"c(?:,\d){0,3},?|f(?:,\d+(?:,\d){0,2})?,?")


def open_pty() -> tuple[int, int, str]:
    """A pseudo-terminal pair for the fake: (master fd, slave fd, slave path), the slave in
    raw mode (no echo, no line discipline) before anyone opens it. The driver opens the slave
    path; the fake uses the master; keep the slave fd open while the pair is in use (without
    an open slave the master reads EIO)."""
    import tty  # POSIX only, like pseudo-terminals themselves

    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


class _FdEndpoint:
    """A file descriptor (a pty master) made non-blocking: a full buffer drops bytes, as a
    UART that is not read overflows, instead of stalling the device."""

    def __init__(self, fd: int):
        self.fd = fd
        os.set_blocking(fd, False)
        self.dropped = 0

    def read_available(self, timeout: float) -> bytes:
        try:
            ready, _, _ = select.select([self.fd], [], [], max(timeout, 0.0))
            return os.read(self.fd, _READ_CHUNK) if ready else b""
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:  # EIO: no process holds the slave open
            return b""

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
            except OSError:
                self.dropped += len(view)
                return
            view = view[n:]


class _SerialEndpoint:
    """A pyserial-like object (``read``, ``write``, ``in_waiting``, ``timeout``)."""

    def __init__(self, port):
        self.port = port
        self.dropped = 0

    def read_available(self, timeout: float) -> bytes:
        port = self.port
        data = b""
        if timeout > 0 and not port.in_waiting:
            saved = port.timeout
            port.timeout = timeout
            try:
                data = port.read(1)
            finally:
                port.timeout = saved
        waiting = port.in_waiting
        return data + port.read(waiting) if waiting else data

    def write(self, data: bytes) -> None:
        self.port.write(data)


def corrupt_frame(frame: bytes, rng: np.random.Generator, kind: str) -> bytes:
    """What a damaged link (or a faulty sensor) delivers instead of ``frame``; never ``frame``.

    Damage the frame format detects by design (``DETECTED_KINDS``):

    - "bitflip": 1..3 distinct bits flipped (CRC-16/X-25 has Hamming distance 4 over a frame)
    - "burst": a burst of 2..16 bits in transmission order (LSB first; the CRC detects every
      burst up to 16 bits)
    - "drop": 1..3 bytes removed; "insert": 1..5 random bytes inside the frame;
      "garbage": 1..74 random bytes instead of the frame; "truncate": the first 1..36 bytes
      (misaligned: the CRC and then the timestamp continuity reject them)
    - "bad_value": a CRC-valid frame with a NaN, ±inf or absurd value; "reserved_status": a
      CRC-valid frame with a reserved status bit set (the plausibility checks reject them)

    In-place damage beyond the CRC's guarantee (``BEYOND_CRC_KINDS``): "multibit" (4..8 bits
    flipped) and "noise" (3..16 consecutive bytes XORed with non-zero noise). A CRC-16 misses
    about 2⁻¹⁶ of these; where the timestamp, status and values stay plausible (bits in a
    float's mantissa) no check in the frame can tell, so they are measured apart.
    """
    data = bytearray(frame)
    size = len(data)
    if kind in ("bitflip", "multibit"):
        low, high = (1, 3) if kind == "bitflip" else (4, 8)
        for bit in rng.choice(size * 8, size=int(rng.integers(low, high + 1)), replace=False):
            data[bit >> 3] ^= 1 << (bit & 7)
    elif kind == "burst":
        length = int(rng.integers(2, 17))
        pattern = (1 << (length - 1)) | 1 | (int(rng.integers(0, 1 << 16)) & ((1 << (length - 1)) - 2))
        start = int(rng.integers(0, size * 8 - length + 1))
        value = int.from_bytes(data, "little") ^ (pattern << start)
        data = bytearray(value.to_bytes(size, "little"))
    elif kind == "noise":
        length = int(rng.integers(3, 17))
        start = int(rng.integers(0, size - length + 1))
        noise = rng.integers(1, 256, size=length, dtype=np.uint8)
        for i in range(length):
            data[start + i] ^= int(noise[i])
    elif kind == "drop":
        for _ in range(int(rng.integers(1, 4))):
            del data[int(rng.integers(0, len(data)))]
    elif kind == "insert":
        at = int(rng.integers(1, size))
        data[at:at] = rng.bytes(int(rng.integers(1, 6)))
    elif kind == "garbage":
        return rng.bytes(int(rng.integers(1, 2 * size + 1)))
    elif kind == "truncate":
        return bytes(data[: int(rng.integers(1, size))])
    elif kind in ("bad_value", "reserved_status"):
        f = list(FRAME_STRUCT.unpack(bytes(frame)))
        if kind == "bad_value":
            which = int(rng.integers(0, 7))
            bad = (float("nan"), float("inf"), -float("inf"), 3.0e38, -1.0e6)[int(rng.integers(0, 5))]
            f[2 + which if which < 6 else 9] = bad
        else:
            f[1] |= 1 << int(rng.integers(4, 16))
        return encode_frame(f[2:8], f[8], f[1], f[9])
    else:
        raise ValueError(f"unknown corruption kind {kind!r}; one of {CORRUPTION_KINDS}")
    return bytes(data)


DETECTED_KINDS = (
    "bitflip", "burst", "drop", "insert", "garbage", "truncate", "bad_value", "reserved_status"
)
BEYOND_CRC_KINDS = ("multibit", "noise")
CORRUPTION_KINDS = DETECTED_KINDS + BEYOND_CRC_KINDS


class FakeRokubi:
    """The sensor's side of the link, at the byte level, driven by the caller (no thread).

    endpoint: a file descriptor (the master of ``open_pty()``; made non-blocking) or a
      pyserial-like object.
    run_mode: start streaming (a booted sensor does) or in configuration mode.
    silent: command letters never acknowledged (a missing-ack fault).
    error_codes: {letter: code}: acknowledge with this non-zero code instead of 0.

    ``service(timeout)`` reads pending command bytes and answers each complete command with
    ``r,0,<letter>,<code>`` (C → configuration mode, R → run mode; ``c`` and ``f`` only in
    configuration mode, else code 1; an unknown sinc length is code 1); ``commands`` records
    every command received, ``comm`` and ``filter`` the last settings. ``emit`` writes one
    real frame in run mode; ``send`` writes arbitrary bytes (faults); ``reboot`` writes the
    boot text and streams again.
    """

    corrupt = staticmethod(corrupt_frame)

    def __init__(self, endpoint, *, run_mode: bool = True, silent=(), error_codes=None):
        self._io = _FdEndpoint(endpoint) if isinstance(endpoint, int) else _SerialEndpoint(endpoint)
        self.mode = "run" if run_mode else "config"
        self.silent = frozenset(silent)
        self.error_codes = dict(error_codes or {})
        self.commands: list[bytes] = []
        self.comm: tuple[int, int, int, int] | None = None  # (temp. comp., calibration, format, baud code)
        self.filter: tuple[int, int, int, int] | None = None  # (sinc, chop, fast, fir disable)
        self._inbuf = bytearray()

    @property
    def dropped_bytes(self) -> int:
        """Bytes the endpoint could not take (nobody reading)."""
        return self._io.dropped

    def service(self, timeout: float = 0.0) -> list[bytes]:
        """Answer the complete commands received so far (waiting up to ``timeout`` [s] for the
        first byte); the commands handled."""
        self._inbuf += self._io.read_available(timeout)
        handled = []
        buf = self._inbuf
        while buf:
            match = _COMMAND_RE.match(buf)
            if match is None:
                if _COMMAND_PREFIX_RE.fullmatch(buf):
                    break  # the rest of a command is still on its way
                del buf[:1]  # not a command: a real device ignores it
                continue
            command = bytes(match.group(0))
            fields = tuple(int(g) for g in match.groups() if g is not None)
            del buf[: match.end()]  # (the match reads the buffer: take its fields first)
            handled.append(command)
            self.commands.append(command)
            self._answer(command, fields)
        return handled

    def _answer(self, command: bytes, fields: tuple[int, ...]) -> None:
        letter = command[:1]
        if letter.decode() in self.silent:
            return
        code = self.error_codes.get(letter.decode(), 0)
        if code == 0:
            if letter == b"C":
                self.mode = "config"
            elif letter == b"R":
                self.mode = "run"
            elif letter in (b"c", b"f") and self.mode != "config":
                code = 1
            elif letter == b"c":
                self.comm = fields
            elif letter == b"f":
                if fields[0] in SINC_LENGTHS:
                    self.filter = fields
                else:
                    code = 1
        self._io.write(b"r,0,%s,%d" % (letter, code))

    def emit(self, wrench6, timestamp_us: int, status: int = 0, temperature: float = 25.0) -> bytes:
        """Write one frame (run mode only); the bytes written (b"" in configuration mode)."""
        if self.mode != "run":
            return b""
        frame = encode_frame(wrench6, timestamp_us, status, temperature)
        self._io.write(frame)
        return frame

    def send(self, data: bytes) -> None:
        """Write arbitrary bytes (garbage, a corrupted frame), whatever the mode."""
        self._io.write(bytes(data))

    def reboot(self) -> None:
        """A sensor reset: the boot text, then streaming (its counter restarts: the caller's
        next ``emit`` timestamps)."""
        self._io.write(BOOT_TEXT)
        self.mode = "run"
