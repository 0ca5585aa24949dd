"""Nominal-command sources: constant validation, the linear DS against the JAX planner (float64),
dead reckoning against closed-form arcs, and the UDP operator on real sockets on 127.0.0.1."""

import math
import socket

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxslide_runtime import nominal, qolo
from jaxslide_runtime.nominal import (
    ConstantCommand,
    DeadReckoning,
    LinearDSCommand,
    OperatorFlag,
    UdpOperator,
    pack_operator,
    send_operator,
)

#: The NumPy linear DS against JAX in float64 (same operations, different libraries).
PARITY_TOL = 1e-12
#: Closed-form arcs against the integrated pose (float64 rounding over ≤ 1000 steps).
ARC_TOL = 1e-12
ZERO = (0.0, 0.0)
POSE = np.zeros(3)


# ---------------------------------------------------------------------------------------------
# Constant
# ---------------------------------------------------------------------------------------------


def test_constant_command():
    source = ConstantCommand(0.5, -0.2)
    out = source.command(0.0, POSE)
    assert out.shape == (2,) and tuple(out) == (0.5, -0.2)
    out[0] = 9.0  # the caller's copy
    assert tuple(source.command(1.0, POSE)) == (0.5, -0.2)
    assert tuple(ConstantCommand(qolo.MIN_SPEED, qolo.MAX_TURN_RATE).command(0.0, POSE)) == (
        qolo.MIN_SPEED, qolo.MAX_TURN_RATE)


@pytest.mark.parametrize("linear, angular, field, shown", [
    (2.0, 0.0, "linear", r"2\.0 m/s is outside \[-0\.7, 1\.5\] m/s"),
    (-0.8, 0.0, "linear", r"-0\.8 m/s"),
    (0.5, 1.5, "angular", r"1\.5 rad/s is outside \[-1\.17829, 1\.17829\] rad/s"),
    (math.nan, 0.0, "linear", "nan"),
    (0.0, -math.inf, "angular", "-inf"),
    ("fast", 0.0, "linear", "'fast' is not a number"),
])
def test_constant_command_out_of_limits_names_field_value_and_range(linear, angular, field,
                                                                    shown):
    with pytest.raises(ValueError, match=f"constant command: {field} = {shown}"):
        ConstantCommand(linear, angular)


# ---------------------------------------------------------------------------------------------
# Linear DS
# ---------------------------------------------------------------------------------------------


def test_linear_ds_matches_the_jax_planner_in_float64():
    jax = pytest.importorskip("jax")
    import jax.numpy as jnp

    from jaxslide.control import linear_ds
    from jaxslide.control.planner import PlannerView

    rng = np.random.default_rng(7)
    n = 400
    poses = np.column_stack([rng.uniform(-6, 6, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    attractors = rng.uniform(-6, 6, (n, 2))
    # A few tracked points exactly on the attractor (zero velocity) and near it (unsaturated).
    for i, gap in enumerate((0.0, 1e-3, 0.05, 0.2)):
        d = 0.3
        poses[i, 2] = 0.4 * i
        attractors[i] = poses[i, :2] + d * np.array([math.cos(poses[i, 2]),
                                                     math.sin(poses[i, 2])]) + gap
    speeds = rng.uniform(0.1, qolo.MAX_SPEED, n)
    gains = rng.uniform(0.2, 3.0, n)
    look_aheads = rng.uniform(0.1, 1.0, n)
    look_aheads[:4] = 0.3

    def reference(gain, look_ahead, pose, attractor, speed):
        planner = linear_ds.LinearDS(gain=gain, lookahead=look_ahead)
        view = PlannerView(attractor=attractor, max_speed=speed, ped_position=jnp.zeros((1, 2)),
                           ped_velocity=jnp.zeros((1, 2)), ped_radius=jnp.zeros(1),
                           ped_visible=jnp.ones(1))
        return (linear_ds.nominal_command(planner, pose, 0.0, view),
                linear_ds.tracked_point(planner, pose))

    with jax.enable_x64(True):
        expected, points = jax.jit(jax.vmap(reference))(gains, look_aheads, poses, attractors,
                                                        speeds)
        expected, points = np.asarray(expected), np.asarray(points)
    assert expected.dtype == np.float64
    for i in range(n):
        source = LinearDSCommand(attractors[i], speeds[i], gains[i], look_aheads[i])
        got = source.command(float(i), poses[i])
        np.testing.assert_allclose(got, expected[i], rtol=0, atol=PARITY_TOL)
        np.testing.assert_allclose(source.tracked_point(poses[i]), points[i], rtol=0,
                                   atol=PARITY_TOL)
    assert np.all(expected[0] == 0.0)  # on the attractor: no motion


def test_linear_ds_hand_worked():
    # Facing the attractor 4.5 m ahead: the tracked point at 0.3 m, velocity saturated at 0.65.
    source = LinearDSCommand((4.5, 0.0))
    assert source.command(0.0, POSE) == pytest.approx((nominal.LINEAR_DS_SPEED, 0.0))
    # Facing +y, the attractor along +x: the tracked point (0, 0.3) moves at 0.65 m/s towards
    # (4.5, 0); for θ = π/2, v = ẋ_y and ω = -ẋ_x / d (a right turn).
    out = source.command(0.0, np.array([0.0, 0.0, math.pi / 2]))
    direction = np.array([4.5, -0.3]) / math.hypot(4.5, -0.3)
    assert out == pytest.approx((0.65 * direction[1], -0.65 * direction[0] / 0.3))
    # Unsaturated: tracked point 0.2 m short of the attractor with K = 2 → 0.4 m/s.
    near = LinearDSCommand((0.5, 0.0), max_speed=1.0, gain=2.0)
    assert near.command(0.0, POSE) == pytest.approx((0.4, 0.0))


def test_linear_ds_non_finite_pose_is_zero_and_validation():
    source = LinearDSCommand((1.0, 2.0))
    for pose in ([math.nan, 0, 0], [0, 0, math.inf], [0, 0]):
        assert tuple(source.command(0.0, np.array(pose, float))) == ZERO
    for kwargs, message in [
        ({"attractor": (1.0,)}, "attractor"), ({"attractor": (1.0, math.nan)}, "attractor"),
        ({"attractor": (1, 0), "max_speed": 0.0}, "max_speed"),
        ({"attractor": (1, 0), "max_speed": 2.0}, r"max_speed = 2\.0 m/s is outside"),
        ({"attractor": (1, 0), "gain": 0.0}, "gain"),
        ({"attractor": (1, 0), "look_ahead": -0.1}, "look_ahead"),
    ]:
        with pytest.raises(ValueError, match=f"linear DS: {message}"):
            LinearDSCommand(**kwargs)


def test_linear_ds_driven_by_dead_reckoning_reaches_the_attractor():
    # The closed loop of the runtime without the contact: the look-ahead point converges on x*.
    source, odometry = LinearDSCommand((3.0, 1.0)), DeadReckoning()
    for step in range(3000):
        v, w = source.command(step * qolo.CONTROL_PERIOD, odometry.pose)
        odometry.update(v, w, qolo.CONTROL_PERIOD)
    assert np.linalg.norm(source.tracked_point(odometry.pose) - (3.0, 1.0)) < 1e-3


# ---------------------------------------------------------------------------------------------
# Dead reckoning
# ---------------------------------------------------------------------------------------------


def test_dead_reckoning_straight_and_arcs():
    odometry = DeadReckoning((1.0, -2.0, 0.0))
    for _ in range(100):
        odometry.update(1.0, 0.0, 0.01)
    np.testing.assert_allclose(odometry.pose, (2.0, -2.0, 0.0), atol=ARC_TOL)
    # A quarter circle of radius R = v/ω in 100 steps: (R, R, π/2) from the origin.
    odometry = DeadReckoning()
    v, w = 0.5, math.pi / 2
    for _ in range(100):
        odometry.update(v, w, 0.01)
    radius = v / w
    np.testing.assert_allclose(odometry.pose, (radius, radius, math.pi / 2), atol=ARC_TOL)
    # One step of half a turn is exact too (no small-step assumption): (0, 2R, π).
    odometry = DeadReckoning()
    odometry.update(v, math.pi, 1.0)
    np.testing.assert_allclose(odometry.pose, (0.0, 2 * v / math.pi, math.pi), atol=ARC_TOL)
    # Turning on the spot moves nothing; the heading wraps into (-π, π].
    odometry = DeadReckoning((0.0, 0.0, 3.0))
    odometry.update(0.0, 1.0, 0.5)
    np.testing.assert_allclose(odometry.pose, (0.0, 0.0, 3.5 - 2 * math.pi), atol=ARC_TOL)


def test_dead_reckoning_full_circle_returns_and_rejects_bad_input():
    odometry = DeadReckoning()
    for _ in range(1000):
        odometry.update(0.7, 2 * math.pi / 10.0, 0.01)  # 10 s per turn
    np.testing.assert_allclose(odometry.pose, (0.0, 0.0, 0.0), atol=1e-11)
    before = odometry.pose
    for args in [(math.nan, 0.0, 0.01), (0.1, math.inf, 0.01), (0.1, 0.0, 0.0),
                 (0.1, 0.0, -0.01), (0.1, 0.0, math.nan)]:
        odometry.update(*args)
    assert odometry.rejected == 5 and np.array_equal(odometry.pose, before)
    with pytest.raises(ValueError, match="dead reckoning: pose"):
        DeadReckoning((0.0, math.nan, 0.0))


# ---------------------------------------------------------------------------------------------
# UDP operator
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def operator():
    source = UdpOperator("127.0.0.1", 0, timeout=0.2)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        yield source, sender
    finally:
        sender.close()
        source.close()


def send(pair, seq, v, w, flags=OperatorFlag.NONE):
    source, sender = pair
    send_operator(sender, source.address, seq, v, w, flags)


def raw(pair, data):
    source, sender = pair
    sender.sendto(data, source.address)


def test_operator_fresh_and_stale(operator):
    source = operator[0]
    assert tuple(source.command(10.0, POSE)) == ZERO  # nothing yet
    send(operator, 1, 0.5, 0.1)
    assert tuple(source.command(10.0, POSE)) == (0.5, 0.1)
    assert tuple(source.command(10.19, POSE)) == (0.5, 0.1)  # no new datagram, still fresh
    assert tuple(source.command(10.21, POSE)) == ZERO  # older than the timeout
    send(operator, 2, 0.3, 0.0)
    assert tuple(source.command(10.3, POSE)) == (0.3, 0.0)
    assert (source.received, source.accepted, source.seq) == (2, 2, 2)


def test_operator_malformed_datagrams_are_counted_and_ignored(operator):
    source = operator[0]
    send(operator, 1, 0.4, 0.0)
    good = pack_operator(2, 0.9, 0.2)
    for data in [good[:10], good + b"\x00", b"XNOM" + good[4:],
                 pack_operator(3, math.nan, 0.0), pack_operator(4, 0.1, math.inf),
                 pack_operator(5, 0.1, 0.0, 8), b""]:
        raw(operator, data)
    assert tuple(source.command(1.0, POSE)) == (0.4, 0.0)
    assert source.malformed == 7 and source.accepted == 1 and source.seq == 1


def test_operator_keeps_the_newest_sequence_number(operator):
    source = operator[0]
    send(operator, 5, 0.5, 0.0)
    send(operator, 3, 0.3, 0.0)  # reordered, same drain
    assert tuple(source.command(1.0, POSE)) == (0.5, 0.0)
    send(operator, 5, 0.9, 0.0)  # repeated
    send(operator, 4, 0.4, 0.0)  # late
    assert tuple(source.command(1.01, POSE)) == (0.5, 0.0)
    assert source.out_of_order == 3
    send(operator, 7, 0.7, 0.0)
    send(operator, 6, 0.6, 0.0)
    assert tuple(source.command(1.02, POSE)) == (0.7, 0.0)
    # Serial-number order on uint32: within half the range ahead is newer, beyond it older.
    send(operator, 2**32 - 1, 0.8, 0.0)  # 7 - 8 (mod 2³²): older
    assert tuple(source.command(1.025, POSE)) == (0.7, 0.0)
    send(operator, 2**31 + 5, 0.3, 0.0)  # 2³¹ - 2 ahead of 7: newer
    send(operator, 2**32 - 1, 0.2, 0.0)
    assert tuple(source.command(1.03, POSE)) == (0.2, 0.0)
    assert source.out_of_order == 5
    send(operator, 0, 0.1, 0.0)
    assert tuple(source.command(1.04, POSE)) == (0.1, 0.0)
    # A restarted sender (seq back from 1000 to 1) is heard once the newest is stale.
    send(operator, 1000, 0.1, 0.0)
    assert tuple(source.command(1.05, POSE)) == (0.1, 0.0)
    send(operator, 1, 0.25, 0.0)
    assert tuple(source.command(1.06, POSE)) == (0.1, 0.0)
    send(operator, 1, 0.25, 0.0)
    assert tuple(source.command(2.0, POSE)) == (0.25, 0.0) and source.seq == 1


def test_operator_flags(operator):
    source = operator[0]
    send(operator, 1, 0.5, 0.0, OperatorFlag.ACTIVATE)
    assert tuple(source.command(1.0, POSE)) == (0.5, 0.0)
    assert source.flags == OperatorFlag.ACTIVATE
    send(operator, 2, 0.5, 0.0, OperatorFlag.ESTOP)
    assert tuple(source.command(1.01, POSE)) == ZERO  # an e-stop commands nothing
    assert OperatorFlag.ESTOP in source.flags
    send(operator, 3, 0.5, 0.0, OperatorFlag.ESTOP)
    send(operator, 4, 0.5, 0.0, OperatorFlag.RESET)
    assert tuple(source.command(1.02, POSE)) == (0.5, 0.0)
    assert source.flags == OperatorFlag.RESET
    assert source.flags_seen == OperatorFlag.ESTOP | OperatorFlag.RESET  # not missed
    send(operator, 2, 0.5, 0.0, OperatorFlag.ESTOP)  # out of order, still heard
    source.command(1.03, POSE)
    assert source.flags == OperatorFlag.RESET and OperatorFlag.ESTOP in source.flags_seen
    source.command(1.04, POSE)
    assert source.flags_seen == OperatorFlag.NONE
    assert [int(f) for f in (OperatorFlag.ESTOP, OperatorFlag.RESET,
                             OperatorFlag.ACTIVATE)] == [1, 2, 4]


def test_operator_clamps_to_the_limits(operator):
    source = operator[0]
    send(operator, 1, 3.0, -5.0)
    assert tuple(source.command(1.0, POSE)) == (qolo.MAX_SPEED, -qolo.MAX_TURN_RATE)
    send(operator, 2, -1.0, 5.0)
    assert tuple(source.command(1.0, POSE)) == (qolo.MIN_SPEED, qolo.MAX_TURN_RATE)
    assert source.clamped == 2


def test_operator_datagram_layout():
    data = pack_operator(258, 0.5, -0.25, OperatorFlag.ESTOP | OperatorFlag.ACTIVATE)
    assert len(data) == 28 and data[:4] == b"QNOM"
    assert data[4:8] == (258).to_bytes(4, "little")
    assert data[8:16] == np.float64(0.5).tobytes() and data[16:24] == np.float64(-0.25).tobytes()
    assert data[24:] == (5).to_bytes(4, "little")


@settings(deadline=None, max_examples=200)
@given(st.one_of(st.binary(max_size=40),
                 st.builds(pack_operator, st.integers(0, 2**32 - 1), st.floats(), st.floats(),
                           st.integers(0, 7))))
def test_operator_any_datagram_gives_a_finite_command_in_limits(data):
    source = UdpOperator("127.0.0.1", 0)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sender.sendto(data, source.address)
        v, w = source.command(0.0, POSE)
        assert math.isfinite(v) and math.isfinite(w)
        assert qolo.MIN_SPEED <= v <= qolo.MAX_SPEED and abs(w) <= qolo.MAX_TURN_RATE
        assert source.received == 1 and source.accepted + source.malformed == 1
    finally:
        sender.close()
        source.close()


# ---------------------------------------------------------------------------------------------
# Specs
# ---------------------------------------------------------------------------------------------


def test_open_nominal_specs():
    constant = nominal.open_nominal("constant:0.5,-0.1")
    assert isinstance(constant, ConstantCommand) and (constant.linear, constant.angular) == (
        0.5, -0.1)
    ds = nominal.open_nominal("linear-ds:4.5,0")
    assert isinstance(ds, LinearDSCommand) and ds.max_speed == nominal.LINEAR_DS_SPEED
    assert tuple(ds.attractor) == (4.5, 0.0)
    assert nominal.open_nominal("linear-ds:4.5,0,1.0", gain=2.0).gain == 2.0
    udp = nominal.open_nominal("udp:127.0.0.1:0", timeout=0.5)
    assert isinstance(udp, UdpOperator) and udp.timeout == 0.5
    udp.close()
    for bad, message in [("constant:1", "expected 2"), ("constant:a,b", "expected 2"),
                         ("linear-ds:1", "expected 2 or 3"), ("udp:127.0.0.1", "udp:HOST:PORT"),
                         ("udp::80", "udp:HOST:PORT"), ("udp:localhost:99999", "0..65535"),
                         ("joystick:0", "expected constant"), ("", "expected constant"),
                         ("constant:2.0,0", "linear = 2.0 m/s is outside")]:
        with pytest.raises(ValueError, match=message):
            nominal.open_nominal(bad)
