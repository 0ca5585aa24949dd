"""Qolo's wheel output: the kinematic chain against hand-worked numbers (written with the public
Qolo code's literals, not the module's constants), the DAC8532 words against the datasheet's
bit layout, encode/decode round trips, and the SPI devices (a recording fake, a real UNIX
datagram socket with and without a receiver)."""

import math
import os
import socket
import tempfile

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxslide_runtime import qolo
from jaxslide_runtime.drivers import qolo_wheels as qw
from jaxslide_runtime.drivers.qolo_wheels import (
    DISABLED,
    DacMillivolts,
    DatagramSpi,
    QoloWheels,
    RecordingSpi,
    WheelFault,
)

#: Float rounding of the chain (a few operations on numbers ≤ 5000).
FLOAT_TOL = 1e-9
#: The robot code's numbers (qolo_control_node.py): r, b, gear, 1200 rpm, 5000 mV, 4900 mV.
R, B, GEAR, RPM_MAX, FULL_MV, CAP_MV = 0.304 / 2, 0.548 / 2, 12.64, 1200.0, 5000.0, 4900.0
FORWARD_MV, REVERSE_MV = 5000.0, 2500.0
PROPERTY = settings(deadline=None, max_examples=300)


def rpm_of_wheel(rad_s):
    """Wheel [rad/s] → motor [rpm], as transformTo_Lowevel writes it."""
    return rad_s * GEAR * 60.0 / (2.0 * math.pi)


def mv_of_rpm(rpm):
    return abs(rpm) / RPM_MAX * FULL_MV


def test_constants_match_the_public_qolo_code():
    assert (qolo.WHEEL_RADIUS, qolo.HALF_TRACK, qolo.GEAR_RATIO) == (R, B, GEAR)
    assert qolo.DAC_FULL_SCALE_MV == FULL_MV and qolo.DAC_MAX_MV == CAP_MV
    assert qw.RPM_LIMIT == pytest.approx(CAP_MV / FULL_MV * RPM_MAX, abs=FLOAT_TOL)  # 1176
    assert qw.DAC_LSB_MV == 5000.0 / 65535
    # DAC8532 input word, control byte = DB23..DB16: DB20 load A, DB21 load B, DB18 buffer B.
    assert qw.CONTROL_A == 0b0001_0000  # 0x10, as the robot's DAC8532.py
    assert qw.CONTROL_B == 0b0010_0100  # 0x24


def test_straight_one_metre_per_second():
    wheel = 1.0 / 0.152
    assert qw.wheel_speeds(1.0, 0.0) == pytest.approx((wheel, wheel), abs=FLOAT_TOL)
    rpm = wheel * 12.64 * 60.0 / (2.0 * math.pi)  # 794.10 rpm
    assert qw.motor_rpm(1.0, 0.0) == pytest.approx((rpm, rpm), abs=FLOAT_TOL)
    mv = rpm / 1200.0 * 5000.0  # 3308.8 mV
    assert qw.dac_millivolts(1.0, 0.0) == pytest.approx((mv, mv, FORWARD_MV, FORWARD_MV),
                                                        abs=FLOAT_TOL)
    back = mv_of_rpm(rpm_of_wheel(0.5 / R))
    assert qw.dac_millivolts(-0.5, 0.0) == pytest.approx((back, back, REVERSE_MV, REVERSE_MV),
                                                         abs=FLOAT_TOL)


def test_pure_rotation_turns_the_wheels_opposite_ways():
    wheel = 0.274 * 1.0 / 0.152  # rim speed b ω over r
    assert qw.wheel_speeds(0.0, 1.0) == pytest.approx((-wheel, wheel), abs=FLOAT_TOL)
    mv = mv_of_rpm(rpm_of_wheel(wheel))
    assert qw.dac_millivolts(0.0, 1.0) == pytest.approx((mv, mv, REVERSE_MV, FORWARD_MV),
                                                        abs=FLOAT_TOL)


@pytest.mark.parametrize("linear, angular, directions", [
    (1.0, 0.0, (FORWARD_MV, FORWARD_MV)),  # both forward
    (0.0, -1.0, (FORWARD_MV, REVERSE_MV)),  # turning right on the spot
    (0.0, 1.0, (REVERSE_MV, FORWARD_MV)),  # turning left on the spot
    (-0.5, 0.0, (REVERSE_MV, REVERSE_MV)),  # both backwards
    (0.0, 0.0, (FORWARD_MV, FORWARD_MV)),  # zero counts as forward (write_DA's else branch)
])
def test_direction_channels_for_every_sign_combination(linear, angular, directions):
    mv = qw.dac_millivolts(linear, angular)
    assert (mv.left_direction, mv.right_direction) == directions
    assert qw.body_velocity_from_millivolts(mv) == pytest.approx((linear, angular),
                                                                 abs=FLOAT_TOL)


def test_saturation_keeps_the_curvature():
    linear, angular = 1.5, 1.0
    fast = rpm_of_wheel((linear + B * angular) / R)  # 1440.6 rpm > 1176
    assert fast > qw.RPM_LIMIT
    scale = CAP_MV / FULL_MV * RPM_MAX / fast
    assert qw.saturation_scale(linear, angular) == pytest.approx(scale, rel=FLOAT_TOL)
    v, w = qw.limited_velocity(linear, angular)
    assert (v, w) == pytest.approx((linear * scale, angular * scale), rel=FLOAT_TOL)
    assert w / v == pytest.approx(angular / linear, rel=FLOAT_TOL)
    mv = qw.dac_millivolts(linear, angular)
    # The faster wheel lands exactly on the cap, the slower one keeps its ratio to it.
    assert mv.right_speed == pytest.approx(CAP_MV, abs=FLOAT_TOL)
    ratio = (linear - B * angular) / (linear + B * angular)
    assert mv.left_speed == pytest.approx(ratio * CAP_MV, abs=FLOAT_TOL)
    assert qw.body_velocity_from_millivolts(mv) == pytest.approx((v, w), abs=FLOAT_TOL)


def test_full_speed_straight_is_scaled_to_the_cap_like_the_robot():
    assert rpm_of_wheel(1.5 / R) > qw.RPM_LIMIT  # 1191 rpm
    mv = qw.dac_millivolts(1.5, 0.0)
    assert mv == pytest.approx((CAP_MV, CAP_MV, FORWARD_MV, FORWARD_MV), abs=FLOAT_TOL)
    # The robot's per-channel cap gives the same for a straight command.
    assert min(mv_of_rpm(rpm_of_wheel(1.5 / R)), CAP_MV) == pytest.approx(mv.left_speed)


def test_the_4900_mv_cap_guards_each_speed_channel():
    mv = qw.rpm_millivolts(1190.0, -1500.0)
    assert mv == (CAP_MV, CAP_MV, FORWARD_MV, REVERSE_MV)
    assert qw.rpm_millivolts(600.0, -600.0) == pytest.approx((2500.0, 2500.0, FORWARD_MV,
                                                              REVERSE_MV), abs=FLOAT_TOL)


@pytest.mark.parametrize("linear, angular", [(math.nan, 0.0), (0.3, math.inf),
                                             (-math.inf, math.nan)])
def test_non_finite_input_is_zero_speed(linear, angular):
    assert qw.limited_velocity(linear, angular) == (0.0, 0.0)
    assert qw.dac_millivolts(linear, angular) == (0.0, 0.0, FORWARD_MV, FORWARD_MV)
    spi = RecordingSpi()
    wheels = QoloWheels(spi)
    wheels.write(linear, angular)
    assert wheels.fault == WheelFault.NONFINITE_COMMAND
    assert spi.transfers == qw.encode_transfers(qw.dac_millivolts(0.0, 0.0))


def test_transfer_bytes_against_the_datasheet_word():
    mv = DacMillivolts(left_speed=2500.0, right_speed=4900.0, left_direction=5000.0,
                       right_direction=2500.0)
    # int(mV · 65535 / 5000): 2500 → 32767 = 0x7FFF, 4900 → 64224 = 0xFAE0, 5000 → 0xFFFF.
    # Each: board (chip select), control byte, code MSB, code LSB; directions first.
    assert qw.encode_transfers(mv) == [
        bytes([1, 0x10, 0xFF, 0xFF]),  # board 1 output A: left direction, forward
        bytes([1, 0x24, 0x7F, 0xFF]),  # board 1 output B: right direction, reverse
        bytes([0, 0x10, 0x7F, 0xFF]),  # board 0 output A: left speed
        bytes([0, 0x24, 0xFA, 0xE0]),  # board 0 output B: right speed
    ]
    # v = 1 m/s: 3308.75 mV → int(43367.75) = 43367 = 0xA967 on both speed channels.
    assert qw.encode_transfers(qw.dac_millivolts(1.0, 0.0))[2:] == [
        bytes([0, 0x10, 0xA9, 0x67]), bytes([0, 0x24, 0xA9, 0x67])]


def test_codes_are_truncated_and_kept_in_range():
    assert qw.dac_code(qw.DAC_LSB_MV * 0.999) == 0
    assert qw.dac_code(-10.0) == 0 and qw.dac_code(6000.0) == 65535
    assert qw.dac_code(math.nan) == 0


def test_decode_keeps_unwritten_channels_and_rejects_foreign_words():
    previous = DacMillivolts(1.0, 2.0, 3.0, 4.0)
    one = qw.encode_transfers(DacMillivolts(0.0, 4000.0, 0.0, 0.0), order=("right_speed",))
    decoded = qw.decode_transfers(one, previous)
    assert decoded[0] == 1.0 and decoded[2:] == (3.0, 4.0)
    assert decoded.right_speed == pytest.approx(4000.0, abs=qw.DAC_LSB_MV)
    assert qw.decode_transfers([]) == DISABLED
    for bad, reason in [(b"\x00\x10\x00", "3 bytes"), (b"\x02\x10\x00\x00", "board 2"),
                        (b"\x00\x30\x00\x00", "0x30")]:
        with pytest.raises(ValueError, match=reason):
            qw.decode_transfers([bad])


speeds = st.floats(qolo.MIN_SPEED, qolo.MAX_SPEED)
turns = st.floats(-qolo.DRIVE_MAX_TURN_RATE, qolo.DRIVE_MAX_TURN_RATE)


@PROPERTY
@given(speeds, turns)
def test_round_trip_within_the_quantisation(linear, angular):
    mv = qw.dac_millivolts(linear, angular)
    decoded = qw.decode_transfers(qw.encode_transfers(mv))
    for sent, back in zip(mv, decoded):
        assert -FLOAT_TOL <= sent - back < qw.DAC_LSB_MV + FLOAT_TOL  # truncation
    limited = qw.limited_velocity(linear, angular)
    # Without the DAC the inverse is exact; through it, within one code step per wheel.
    assert qw.body_velocity_from_millivolts(mv) == pytest.approx(limited, abs=FLOAT_TOL)
    v, w = qw.body_velocity_from_millivolts(decoded)
    assert abs(v - limited[0]) <= qw.LINEAR_QUANTUM + FLOAT_TOL
    assert abs(w - limited[1]) <= qw.ANGULAR_QUANTUM + FLOAT_TOL
    assert max(mv.left_speed, mv.right_speed) <= CAP_MV


@PROPERTY
@given(st.floats(-10.0, 10.0), st.floats(-20.0, 20.0))
def test_any_command_stays_inside_the_motor_limit_with_its_curvature(linear, angular):
    v, w = qw.limited_velocity(linear, angular)
    assert max(abs(rpm) for rpm in qw.motor_rpm(v, w)) <= qw.RPM_LIMIT * (1 + FLOAT_TOL)
    assert v * angular == pytest.approx(w * linear, abs=FLOAT_TOL)  # same ω/v, same sign
    assert abs(v) <= abs(linear) and abs(w) <= abs(angular)


def test_write_sends_the_four_words_directions_first():
    spi = RecordingSpi()
    wheels = QoloWheels(spi)
    wheels.write(0.8, -0.4)
    expected = qw.dac_millivolts(0.8, -0.4)
    assert spi.transfers == qw.encode_transfers(expected)
    assert [t[:2] for t in spi.transfers] == [b"\x01\x10", b"\x01\x24", b"\x00\x10",
                                              b"\x00\x24"]
    assert wheels.fault == WheelFault.NONE and wheels.millivolts == expected
    assert wheels.scale == 1.0


def test_disable_zeroes_every_channel_speeds_first_and_close_releases():
    spi = RecordingSpi()
    wheels = QoloWheels(spi)
    wheels.write(1.0, 0.5)
    spi.transfers.clear()
    wheels.disable()
    assert spi.transfers == [bytes([0, 0x10, 0, 0]), bytes([0, 0x24, 0, 0]),
                             bytes([1, 0x10, 0, 0]), bytes([1, 0x24, 0, 0])]
    assert qw.decode_transfers(spi.transfers, DacMillivolts(9.0, 9.0, 9.0, 9.0)) == DISABLED
    assert qw.body_velocity_from_millivolts(DISABLED) == (0.0, 0.0)
    spi.transfers.clear()
    wheels.close()
    assert len(spi.transfers) == 4 and spi.closed
    wheels.write(0.5, 0.0)
    wheels.disable()
    wheels.close()
    assert len(spi.transfers) == 4 and wheels.fault == WheelFault.CLOSED


def test_spi_failure_is_a_fault_never_an_exception():
    spi = RecordingSpi()
    spi.fail = OSError(5, "Input/output error")
    wheels = QoloWheels(spi)
    wheels.write(0.5, 0.0)
    assert wheels.fault == WheelFault.SPI and wheels.millivolts is None
    assert spi.failed == 1  # the command's remaining words were not sent
    wheels.disable()
    assert wheels.fault == WheelFault.SPI and spi.failed == 5  # disable tries every word
    assert "Input/output error" in spi.last_error
    assert wheels.errors == 2
    spi.fail = None
    wheels.write(0.5, 0.0)
    assert wheels.fault == WheelFault.NONE and len(spi.transfers) == 4


class RaisingSpi:
    """A foreign device that raises instead of returning False, on its ``fail_at``-th word."""

    def __init__(self, fail_at):
        self.fail_at, self.count, self.sent = fail_at, 0, []

    def xfer(self, data):
        self.count += 1
        if self.count == self.fail_at:
            raise OSError("bus gone")
        self.sent.append(data)
        return True

    def close(self):
        raise OSError("bus gone")


def test_a_device_that_raises_is_caught():
    spi = RaisingSpi(fail_at=2)
    wheels = QoloWheels(spi)
    wheels.write(0.5, 0.3)  # the left direction went out, then the bus failed
    assert wheels.fault == WheelFault.SPI and len(spi.sent) == 1
    assert qw.decode_transfers(spi.sent).left_speed == 0.0  # no speed after a lost direction
    wheels.close()
    assert WheelFault.SPI in wheels.fault


@pytest.fixture
def socket_path():
    with tempfile.TemporaryDirectory(prefix="qw") as folder:  # AF_UNIX paths ≤ 107 bytes
        yield os.path.join(folder, "dac.sock")


def test_datagram_spi_delivers_transfers_the_harness_decodes(socket_path):
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(socket_path)
    receiver.setblocking(False)
    try:
        device = DatagramSpi(socket_path)
        wheels = QoloWheels(device)
        wheels.write(0.6, -0.3)
        assert wheels.fault == WheelFault.NONE and device.sent == 4
        datagrams = [receiver.recv(64) for _ in range(4)]
        mv = qw.decode_transfers(datagrams)
        assert mv == pytest.approx(qw.dac_millivolts(0.6, -0.3), abs=qw.DAC_LSB_MV)
        v, w = qw.body_velocity_from_millivolts(mv)
        assert abs(v - 0.6) <= qw.LINEAR_QUANTUM and abs(w + 0.3) <= qw.ANGULAR_QUANTUM
        wheels.close()
    finally:
        receiver.close()


def test_datagram_spi_without_receiver_is_a_fault(socket_path):
    device = DatagramSpi(socket_path)  # nothing bound there
    assert device.xfer(b"\x00\x10\x00\x00") is False
    assert device.failed == 1 and "FileNotFoundError" in device.last_error
    wheels = QoloWheels(device)
    wheels.write(0.5, 0.0)
    assert wheels.fault == WheelFault.SPI
    # A receiver that bound and went away leaves the file: refused, also a fault.
    gone = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    gone.bind(socket_path)
    gone.close()
    assert device.xfer(b"\x00\x10\x00\x00") is False
    assert "ConnectionRefusedError" in device.last_error
    wheels.close()


def test_datagram_spi_full_buffer_is_a_fault(socket_path):
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(socket_path)  # bound, never read
    try:
        device = DatagramSpi(socket_path)
        for _ in range(100_000):
            if not device.xfer(b"\x00\x10\x00\x00"):
                break
        assert device.failed == 1 and device.sent > 0
        assert "BlockingIOError" in device.last_error
        device.close()
    finally:
        receiver.close()


def test_open_spi_specs(socket_path):
    assert isinstance(qw.open_spi("record"), RecordingSpi)
    device = qw.open_spi(f"socket:{socket_path}")
    assert isinstance(device, DatagramSpi) and device.path == socket_path
    device.close()
    for bad in ["", "record:x", "socket:", "spidev:1.0", "spidev:1", "spidev:a.0,1.1",
                "spidev:1.0,1", "spidev:1.0,1.1,1.2", "i2c:1.0"]:
        with pytest.raises(ValueError, match="expected"):
            qw.open_spi(bad)


def test_spidev_missing_extra_names_the_install_command():
    try:
        import spidev  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("spidev is installed here")
    with pytest.raises(ImportError, match=r"pip install jaxslide-runtime\[spi\]"):
        qw.open_spi("spidev:1.0,1.1")

