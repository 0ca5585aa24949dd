"""The Rokubi serial driver (SPEC §10, issue 12 §3-4): the CRC against its standard check value
and two independent implementations, the frame codec, the resynchronising parser on
hand-built streams and under hypothesis, the fuzz helper at a small count, and the driver
against the byte-level fake over a real pseudo-terminal (and ``loop://``)."""

from __future__ import annotations

import contextlib
import os
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jaxslide_runtime.drivers import rokubi
from jaxslide_runtime.drivers.rokubi import (
    CORRUPTION_KINDS,
    FRAME_SIZE,
    STATUS_APP_TOOK_TOO_LONG,
    STATUS_INVALID_MEASUREMENTS,
    STATUS_OVERRANGE,
    STATUS_RAW_MEASUREMENTS,
    FakeRokubi,
    FrameParser,
    RokubiSerial,
    corrupt_frame,
    crc16_x25,
    decode_frame,
    encode_frame,
    open_pty,
)
from jaxslide_runtime.interfaces import SensorFault

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from fuzz_frames import fuzz_frames

#: The standard check value of CRC-16/X-25 (the CRC catalogue: CRC of b"123456789").
X25_CHECK = 0x906E
PERIOD_US = 2500  # 400 Hz
#: Seconds allowed for a pty round trip in the driver tests (generous: a shared 2-core CPU).
IO_TIMEOUT = 2.0
#: Lower bound on the share of good frames the fuzz stream gets through: a good frame is lost
#: only next to a corrupted one (while the parser re-confirms sync); ~93 % measured.
FUZZ_GOOD_FRACTION = 0.85
HYPOTHESIS = settings(deadline=None, max_examples=200)


def crc_bitwise(data: bytes) -> int:
    """CRC-16/X-25 from its definition: reflected poly 0x1021 (0x8408), init and xorout 0xFFFF."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
    return crc ^ 0xFFFF


def crc_bota(data: bytes) -> int:
    """bota_driver's ``calcCrc16X25`` / ``crcCcittUpdate`` (byte-wise, no table)."""
    crc = 0xFFFF
    for byte in data:
        byte ^= crc & 0xFF
        byte = (byte ^ (byte << 4)) & 0xFF
        crc = ((byte << 8) | (crc >> 8)) ^ (byte >> 4) ^ (byte << 3)
        crc &= 0xFFFF
    return ~crc & 0xFFFF


def frames_at(timestamps, seed=0, temperature=25.0):
    """Good frames (random contact wrenches, temperature with 0.05 °C of noise) at the given
    µs timestamps."""
    rng = np.random.default_rng(seed)
    return [
        encode_frame(rng.normal(size=6) * [40, 40, 20, 3, 3, 3], int(t), 0, temperature + 0.05 * rng.normal())
        for t in timestamps
    ]


def clean(n, start=1000, seed=0):
    return frames_at(start + PERIOD_US * np.arange(n), seed)


def parse(stream, parser=None):
    parser = parser or FrameParser()
    out = parser.feed(stream)
    return [f.raw for f in out], parser.take_faults(), parser, out


# ---------------------------------------------------------------------------------------------
# CRC and codec
# ---------------------------------------------------------------------------------------------


def test_crc_check_value():
    assert crc16_x25(b"123456789") == X25_CHECK
    assert crc_bitwise(b"123456789") == X25_CHECK
    assert crc_bota(b"123456789") == X25_CHECK


@HYPOTHESIS
@given(st.binary(max_size=80))
def test_crc_matches_two_references(data):
    assert crc16_x25(data) == crc_bitwise(data) == crc_bota(data)


def test_crc_detects_every_error_within_its_guarantee():
    """Every 1- and 2-bit error (exhaustive), and sampled 3-bit errors and bursts of up to 16
    bits in transmission order, make a frame fail its header or CRC: the classes the fuzz
    requires to be rejected without exception (``DETECTED_KINDS``)."""
    frame = clean(1)[0]
    bits = FRAME_SIZE * 8
    value = int.from_bytes(frame, "little")

    def rejected(error: int) -> bool:
        with pytest.raises(ValueError, match="header|CRC"):
            decode_frame((value ^ error).to_bytes(FRAME_SIZE, "little"))
        return True

    for i in range(bits):
        for j in range(i, bits):
            assert rejected((1 << i) | (1 << j))
    rng = np.random.default_rng(7)
    for _ in range(3000):
        i, j, k = rng.choice(bits, size=3, replace=False)
        assert rejected((1 << int(i)) | (1 << int(j)) | (1 << int(k)))
        assert corrupt_frame(frame, rng, "burst") != frame
        length = int(rng.integers(2, 17))
        pattern = (1 << (length - 1)) | 1 | (int(rng.integers(0, 1 << 16)) & ((1 << (length - 1)) - 2))
        assert rejected(pattern << int(rng.integers(0, bits - length + 1)))


@HYPOTHESIS
@given(
    st.lists(st.floats(width=32, allow_nan=False), min_size=6, max_size=6),
    st.integers(0, 2**32 - 1),
    st.integers(0, 0xFFFF),
    st.floats(width=32, allow_nan=False),
)
def test_encode_decode_round_trip(wrench, timestamp, status, temperature):
    frame = encode_frame(wrench, timestamp, status, temperature)
    assert len(frame) == FRAME_SIZE and frame[0] == 0xAA
    # The layout of SPEC §10, field by field, and the CRC little-endian over bytes 1..34.
    assert struct.unpack_from("<H", frame, 1)[0] == status
    assert list(struct.unpack_from("<6f", frame, 3)) == wrench
    assert struct.unpack_from("<I", frame, 27)[0] == timestamp
    assert struct.unpack_from("<f", frame, 31)[0] == temperature
    assert frame[35:] == crc_bitwise(frame[1:35]).to_bytes(2, "little")
    decoded = decode_frame(frame)
    assert decoded == (status, tuple(wrench), timestamp, temperature)


def test_encode_rounds_to_float32_and_wraps_the_counter():
    wrench = [0.1, -1.0 / 3.0, 1e-3, 123.456, -7.7, 2.0**-20]
    decoded = decode_frame(encode_frame(wrench, 2**32 + 5))
    assert decoded.wrench == tuple(float(np.float32(v)) for v in wrench)
    assert decoded.timestamp_us == 5


def test_decode_names_the_reason():
    frame = encode_frame([0.0] * 6, 1)
    with pytest.raises(ValueError, match="37 bytes"):
        decode_frame(frame[:-1])
    with pytest.raises(ValueError, match="header"):
        decode_frame(b"\x55" + frame[1:])
    with pytest.raises(ValueError, match="CRC"):
        decode_frame(frame[:5] + bytes([frame[5] ^ 1]) + frame[6:])
    with pytest.raises(ValueError, match="6 values"):
        encode_frame([0.0] * 5, 1)


# ---------------------------------------------------------------------------------------------
# Parser on hand-built streams
# ---------------------------------------------------------------------------------------------


def test_clean_stream():
    frames = clean(10)
    raws, faults, parser, out = parse(b"".join(frames))
    assert raws == frames and faults == SensorFault.NONE
    assert [f.sensor_time for f in out] == pytest.approx([(1000 + PERIOD_US * i) * 1e-6 for i in range(10)])
    assert [f.wrench for f in out] == [decode_frame(f).wrench for f in frames]
    assert parser.skipped_bytes == 0 and parser.rejected == 0 and parser.synced


def test_first_frame_waits_for_its_confirmation():
    frames = clean(3)
    parser = FrameParser()
    assert parser.feed(frames[0]) == []
    assert [f.raw for f in parser.feed(frames[1])] == frames[:2]
    assert [f.raw for f in parser.feed(frames[2])] == frames[2:]


def test_garbage_before_the_first_frame_is_skipped_without_a_fault():
    frames = clean(4)
    garbage = b"App Init\r\nr,0,R,0\xaa\x00\x13"
    raws, faults, parser, _ = parse(garbage + b"".join(frames))
    assert raws == frames and faults == SensorFault.NONE
    assert parser.skipped_bytes == len(garbage)


def test_garbage_between_frames():
    frames = clean(6)
    garbage = bytes(np.random.default_rng(1).integers(0, 256, size=50, dtype=np.uint8)) + b"\xaa" * 3
    raws, faults, parser, _ = parse(b"".join(frames[:3]) + garbage + b"".join(frames[3:]))
    assert raws == frames
    assert faults & SensorFault.RESYNC and not faults & SensorFault.CRC
    assert parser.skipped_bytes == len(garbage)


@pytest.mark.parametrize("offset", [0, 1, 10, 36])
def test_dropped_byte_loses_only_that_frame(offset):
    frames = clean(8)
    damaged = frames[3][:offset] + frames[3][offset + 1 :]
    raws, faults, _, _ = parse(b"".join(frames[:3]) + damaged + b"".join(frames[4:]))
    assert raws == frames[:3] + frames[4:]
    assert faults & SensorFault.RESYNC
    # Header kept: the frame slot fails its CRC; header dropped: the slot has no header.
    assert bool(faults & SensorFault.CRC) == (offset != 0)


#: (field, its first byte) in the frame layout.
FIELDS = [("header", 0), ("status", 1), ("F_x", 3), ("F_y", 7), ("F_z", 11), ("M_x", 15),
          ("M_y", 19), ("M_z", 23), ("timestamp", 27), ("temperature", 31), ("crc", 35)]


@pytest.mark.parametrize("field,offset", FIELDS)
@pytest.mark.parametrize("bit", [0, 7])
def test_flipped_bit_in_each_field(field, offset, bit):
    frames = clean(8)
    damaged = bytearray(frames[4])
    damaged[offset] ^= 1 << bit
    raws, faults, parser, _ = parse(b"".join(frames[:4]) + bytes(damaged) + b"".join(frames[5:]))
    assert raws == frames[:4] + frames[5:]
    assert faults & SensorFault.RESYNC
    assert bool(faults & SensorFault.CRC) == (field != "header")
    assert parser.crc_errors == (field != "header")


def test_truncated_frame_then_good_ones():
    frames = clean(8)
    raws, faults, _, _ = parse(b"".join(frames[:2]) + frames[2][:20] + b"".join(frames[3:]))
    assert raws == frames[:2] + frames[3:]
    assert faults & SensorFault.CRC and faults & SensorFault.RESYNC


@pytest.mark.parametrize("bit", [STATUS_OVERRANGE, STATUS_INVALID_MEASUREMENTS, STATUS_RAW_MEASUREMENTS])
def test_status_error_bits_withhold_the_frame_in_sync(bit):
    ts = 1000 + PERIOD_US * np.arange(6)
    frames = clean(6)
    frames[3] = encode_frame([1.0] * 6, int(ts[3]), status=bit)
    raws, faults, parser, _ = parse(b"".join(frames))
    assert raws == frames[:3] + frames[4:]
    assert faults == SensorFault.STATUS  # no resync: the frame was genuine
    assert parser.status_frames == 1 and parser.skipped_bytes == 0


def test_app_took_too_long_is_delivered_with_a_status_fault():
    ts = 1000 + PERIOD_US * np.arange(4)
    frames = clean(4)
    frames[2] = encode_frame([1.0] * 6, int(ts[2]), status=STATUS_APP_TOOK_TOO_LONG)
    raws, faults, _, out = parse(b"".join(frames))
    assert raws == frames and faults == SensorFault.STATUS
    assert out[2].status == STATUS_APP_TOOK_TOO_LONG


def test_reserved_status_bit_is_rejected():
    ts = 1000 + PERIOD_US * np.arange(5)
    frames = clean(5)
    frames[2] = encode_frame([1.0] * 6, int(ts[2]), status=1 << 9)
    raws, faults, _, _ = parse(b"".join(frames))
    assert raws == frames[:2] + frames[3:] and faults == SensorFault.STATUS


@pytest.mark.parametrize(
    "wrench,temperature",
    [([np.nan, 0, 0, 0, 0, 0], 25.0), ([0, np.inf, 0, 0, 0, 0], 25.0), ([0, 0, -3e4, 0, 0, 0], 25.0),
     ([0, 0, 0, 0, 0, 500.0], 25.0), ([0.0] * 6, np.nan), ([0.0] * 6, 300.0)],
)
def test_crc_valid_frame_with_bad_values(wrench, temperature):
    ts = 1000 + PERIOD_US * np.arange(5)
    frames = clean(5)
    frames[2] = encode_frame(wrench, int(ts[2]), 0, temperature)
    raws, faults, parser, _ = parse(b"".join(frames))
    assert raws == frames[:2] + frames[3:] and faults == SensorFault.BAD_VALUE
    assert parser.bad_value_frames == 1


def test_temperature_jump_needs_confirmation():
    ts = 1000 + PERIOD_US * np.arange(8)
    frames = clean(8)
    lone = list(frames)
    lone[3] = encode_frame([1.0] * 6, int(ts[3]), 0, 30.0)  # CRC-valid, 5 °C off, alone
    raws, faults, _, _ = parse(b"".join(lone))
    assert raws == frames[:3] + frames[4:] and faults == SensorFault.RESYNC
    step = frames[:3] + frames_at(ts[3:], seed=1, temperature=30.0)  # a lasting step
    raws, faults, _, _ = parse(b"".join(step))
    assert raws == step and faults == SensorFault.NONE


#: A frame at t = 8500 µs with F_x = 10 N and this temperature [°C] (found by search) whose
#: byte 33 (in the temperature) dropped, followed by the next header, passes the CRC with the
#: timestamp intact: only the temperature step (24.79 °C → -0.0007 °C) gives it away.
COLLIDING_TEMPERATURE = 24.79375696429455


def test_crc_collision_behind_the_timestamp_is_caught():
    ts = 1000 + PERIOD_US * np.arange(7)
    frames = frames_at(ts, temperature=COLLIDING_TEMPERATURE)
    frames[3] = encode_frame([10.0, 0, 0, 0, 0, 0], int(ts[3]), 0, COLLIDING_TEMPERATURE)
    window = frames[3][:33] + frames[3][34:] + frames[4][:1]
    assert decode_frame(window).timestamp_us == ts[3]  # the premise: CRC and timestamp pass
    stream = b"".join(frames[:3]) + frames[3][:33] + frames[3][34:] + b"".join(frames[4:])
    raws, faults, _, _ = parse(stream)
    assert window not in raws and raws == frames[:3] + frames[4:]
    assert faults & SensorFault.RESYNC


def test_timestamp_gap():
    ts = np.concatenate([1000 + PERIOD_US * np.arange(4), 1_000_000 + PERIOD_US * np.arange(4)])
    frames = frames_at(ts)
    raws, faults, parser, out = parse(b"".join(frames))
    assert raws == frames and faults == SensorFault.TIMESTAMP_GAP and parser.gaps == 1
    assert [f.sensor_time for f in out] == pytest.approx(ts * 1e-6)


def test_sensor_reset_restarts_the_time_base():
    ts = np.concatenate([5_000_000 + PERIOD_US * np.arange(4), 300 + PERIOD_US * np.arange(4)])
    frames = frames_at(ts)
    raws, faults, parser, out = parse(b"".join(frames[:4]) + rokubi.BOOT_TEXT + b"".join(frames[4:]))
    assert raws == frames
    assert faults & SensorFault.SENSOR_RESET and parser.resets == 1
    assert out[4].sensor_time == pytest.approx(300e-6)


def test_reset_is_accepted_only_once_confirmed():
    ts = np.concatenate([5_000_000 + PERIOD_US * np.arange(3), [300, 300 + PERIOD_US]])
    frames = frames_at(ts)
    parser = FrameParser()
    assert [f.raw for f in parser.feed(b"".join(frames[:4]))] == frames[:3]
    assert parser.take_faults() == SensorFault.NONE
    assert [f.raw for f in parser.feed(frames[4])] == frames[3:]
    assert parser.take_faults() == SensorFault.SENSOR_RESET


def test_timestamp_wrap_is_unwrapped():
    start = 2**32 - 3 * PERIOD_US - 17
    frames = frames_at(start + PERIOD_US * np.arange(8))
    raws, faults, _, out = parse(b"".join(frames))
    assert raws == frames and faults == SensorFault.NONE
    assert out[4].timestamp_us < out[3].timestamp_us  # the raw counter wrapped
    assert np.diff([f.sensor_time for f in out]) == pytest.approx(PERIOD_US * 1e-6)
    parser = FrameParser()  # frame by frame: the wrap costs no confirmation delay
    assert [len(parser.feed(f)) for f in frames] == [0, 2, 1, 1, 1, 1, 1, 1]


@pytest.mark.parametrize("back", [1, 3, 7])
def test_replayed_frame_is_not_accepted(back):
    frames = clean(12)
    stream = b"".join(frames[:8]) + frames[8 - back] + b"".join(frames[8:])
    raws, faults, _, _ = parse(stream)
    assert raws == frames
    assert not faults & (SensorFault.SENSOR_RESET | SensorFault.TIMESTAMP_GAP)


def test_buffer_stays_bounded():
    parser = FrameParser()
    rng = np.random.default_rng(2)
    for _ in range(50):
        parser.feed(rng.bytes(3000) + b"\xaa" * 40)
        assert parser.pending_bytes < 2 * FRAME_SIZE


# ---------------------------------------------------------------------------------------------
# Parser properties
# ---------------------------------------------------------------------------------------------


@HYPOTHESIS
@given(st.binary(max_size=600))
def test_arbitrary_bytes_never_raise(data):
    parser = FrameParser()
    for f in parser.feed(data):  # a frame from garbage would need a CRC-valid, plausible pair
        assert encode_frame(f.wrench, f.timestamp_us, f.status, f.temperature) == f.raw
    assert parser.pending_bytes < 2 * FRAME_SIZE


@HYPOTHESIS
@given(st.lists(st.tuples(st.booleans(), st.binary(max_size=60)), min_size=1, max_size=30))
def test_garbage_interleaved_with_known_frames_yields_only_known_frames(layout):
    known = clean(len(layout), seed=3)
    stream = b"".join(frame + (garbage if put else b"") for frame, (put, garbage) in zip(known, layout))
    raws, _, _, _ = parse(stream)
    index = {raw: i for i, raw in enumerate(known)}
    assert all(raw in index for raw in raws)
    assert [index[raw] for raw in raws] == sorted({index[raw] for raw in raws})  # in order, once


@HYPOTHESIS
@given(
    st.lists(st.sampled_from(("good",) * 3 + CORRUPTION_KINDS), min_size=2, max_size=25),
    st.lists(st.integers(1, 120), min_size=1, max_size=40),
    st.integers(0, 2**32 - 1),
)
def test_chunking_does_not_change_the_result(kinds, cuts, seed):
    rng = np.random.default_rng(seed % 2**32)
    frames = clean(len(kinds), start=int(rng.integers(0, 2**32)), seed=seed % 1000)
    stream = b"".join(f if k == "good" else corrupt_frame(f, rng, k) for f, k in zip(frames, kinds))
    whole, whole_faults, whole_parser, _ = parse(stream)
    parser = FrameParser()
    pieces, lo = [], 0
    for cut in cuts:
        pieces.append(stream[lo : lo + cut])
        lo += cut
    pieces.append(stream[lo:])
    chunked = [f.raw for piece in pieces for f in parser.feed(piece)]
    assert chunked == whole
    assert parser.take_faults() == whole_faults
    assert parser.counters() == whole_parser.counters()


@pytest.mark.parametrize("kind", CORRUPTION_KINDS)
def test_corrupt_frame_changes_the_frame(kind):
    rng = np.random.default_rng(4)
    frame = clean(1)[0]
    for _ in range(20):
        damaged = corrupt_frame(frame, rng, kind)
        assert damaged != frame and frame not in damaged


def test_fuzz_small_count():
    result = fuzz_frames(2000, seed=5)
    assert result["corrupted_accepted"] == 0
    assert result["out_of_order_accepted"] == 0
    assert result["exceptions"] == 0
    assert result["frames_corrupted_sent"] >= 2000 and result["beyond_crc_sent"] > 0
    assert all(n > 0 for n in result["corrupted_by_kind"].values())
    assert result["good_accepted_fraction"] > FUZZ_GOOD_FRACTION


# ---------------------------------------------------------------------------------------------
# Driver against the fake, over a pseudo-terminal
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def pty_pair():
    master, slave, path = open_pty()
    fds = {"master": master, "slave": slave}
    yield fds, path
    for fd in fds.values():
        with contextlib.suppress(OSError):
            os.close(fd)


@contextlib.contextmanager
def serviced(fake):
    """The device answering from a thread while the test's thread runs ``open`` (the fake
    itself is not threaded)."""
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            fake.service(timeout=0.005)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(IO_TIMEOUT)


def opened(pty_pair, **fake_args):
    fds, path = pty_pair
    fake = FakeRokubi(fds["master"], **fake_args)
    sensor = RokubiSerial(path, ack_timeout=IO_TIMEOUT)
    with serviced(fake):
        sensor.open()
    return fake, sensor


def test_configuration_exchange(pty_pair):
    fake, sensor = opened(pty_pair)
    try:
        assert fake.commands == sensor.commands == [b"C", b"c,0,1,0,4", b"f,128,0,0,1", b"R"]
        assert fake.mode == "run" and fake.comm == (0, 1, 0, 4) and fake.filter == (128, 0, 0, 1)
        assert sensor.period == pytest.approx(PERIOD_US * 1e-6)
    finally:
        sensor.close()


def test_settings_are_constructor_arguments():
    commands = RokubiSerial("loop://", 115200, sinc_length=512, chop_enable=True,
                            temperature_compensation=True).commands
    assert commands == [b"C", b"c,1,1,0,2", b"f,512,1,0,1", b"R"]
    with pytest.raises(ValueError, match="sinc_length"):
        RokubiSerial("loop://", sinc_length=100)
    with pytest.raises(ValueError, match="baudrate"):
        RokubiSerial("loop://", 1234)


def test_streaming_lockstep_and_non_blocking(pty_pair):
    fake, sensor = opened(pty_pair)
    try:
        empty = sensor.read(0.5)
        assert empty.sample is None and empty.faults == SensorFault.NONE and empty.frames == 0
        wrenches = np.random.default_rng(6).normal(size=(3, 6)) * 30
        for i, w in enumerate(wrenches):
            fake.emit(w, 10_000 + PERIOD_US * i)
        got = sensor.read(1.25, expect_bytes=3 * FRAME_SIZE, timeout=IO_TIMEOUT)
        assert got.frames == 3 and got.faults == SensorFault.NONE
        assert got.sample.wrench.dtype == np.float64 and got.sample.wrench.shape == (6,)
        np.testing.assert_array_equal(got.sample.wrench, wrenches[2].astype(np.float32))
        assert got.sample.sensor_time == pytest.approx((10_000 + 2 * PERIOD_US) * 1e-6)
        assert got.sample.received == 1.25
        fake.send(b"\x00garbage\xaa")
        fake.emit(wrenches[0], 10_000 + 3 * PERIOD_US)
        fake.emit(wrenches[1], 10_000 + 4 * PERIOD_US)
        got = sensor.read(1.5, expect_bytes=2 * FRAME_SIZE + 9, timeout=IO_TIMEOUT)
        assert got.faults == SensorFault.RESYNC and got.frames == 2
    finally:
        sensor.close()
    assert fake.service(timeout=IO_TIMEOUT) == [b"C"] and fake.mode == "config"


def test_missing_acknowledgement_names_the_command(pty_pair):
    fds, path = pty_pair
    fake = FakeRokubi(fds["master"], silent={"f"})
    sensor = RokubiSerial(path, ack_timeout=0.2)
    with serviced(fake), pytest.raises(TimeoutError, match="'f,128,0,0,1'"):
        sensor.open()
    assert sensor.port is None


def test_error_acknowledgement_raises(pty_pair):
    fds, path = pty_pair
    fake = FakeRokubi(fds["master"], error_codes={"c": 2})
    sensor = RokubiSerial(path, ack_timeout=IO_TIMEOUT)
    with serviced(fake), pytest.raises(OSError, match="'c,0,1,0,4'.*error code 2"):
        sensor.open()


def test_fake_refuses_settings_outside_configuration_mode(pty_pair):
    fds, _ = pty_pair
    fake = FakeRokubi(fds["master"], run_mode=True)
    os.write(fds["slave"], b"f,128,0,0,1C")
    assert fake.service(timeout=IO_TIMEOUT) == [b"f,128,0,0,1", b"C"]
    expected = b"r,0,f,1r,0,C,0"
    slave = rokubi._FdEndpoint(fds["slave"])  # the fake's two replies may arrive in two reads
    got, deadline = b"", time.monotonic() + IO_TIMEOUT  # on a loaded machine
    while len(got) < len(expected) and time.monotonic() < deadline:
        got += slave.read_available(deadline - time.monotonic())
    assert got == expected
    assert fake.emit([0.0] * 6, 1) == b""  # configuration mode: no streaming


def test_closed_port_is_a_link_fault(pty_pair):
    _, sensor = opened(pty_pair)
    sensor.close()
    sensor.close()  # twice: still no exception
    got = sensor.read(2.0)
    assert got.faults == SensorFault.LINK and got.sample is None


def test_hung_up_device_is_a_link_fault(pty_pair):
    fds, _ = pty_pair
    _, sensor = opened(pty_pair)
    try:
        os.close(fds.pop("master"))
        os.close(fds.pop("slave"))
        got = sensor.read(3.0, expect_bytes=FRAME_SIZE, timeout=0.2)
        assert got.faults & SensorFault.LINK and got.sample is None
    finally:
        sensor.close()


def test_loop_url_without_configuration():
    sensor = RokubiSerial("loop://", configure=False)
    sensor.open()
    try:
        frames = clean(3)
        sensor.port.write(b"".join(frames))
        got = sensor.read(0.1)
        assert got.frames == 3 and got.sample.sensor_time == pytest.approx((1000 + 2 * PERIOD_US) * 1e-6)
    finally:
        sensor.close()
    assert sensor.read(0.2).faults == SensorFault.LINK
