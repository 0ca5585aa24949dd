"""The planar backend's physics (SPEC §6) against hand-derived and closed-form cases.

Each test sets up one scenario by hand (no batch axis: the functions of
``jaxslide.model.planar`` work on one scenario), drives the public functions
(``contact_forces``, ``physics_step``, ``anchor``, ``bumper_bypass``, ``bumper_transmission``,
``sensor_lag``) and compares with numbers worked out from the model's equations in the
comments: the values are never recomputed with the code under test.

Robot at the origin heading +x: the bumper centre is b = (l, 0) = (0.2425, 0) m with
r_b = 0.33 m; a pedestrian of radius r_p whose centre sits at b + (r_b + r_p - δ) n(γ)
overlaps the bumper by δ at contact angle γ. The wheel servo is tested through
``physics_step`` with the pedestrian 100 m away (no contact force at all).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.geometry import BumperGeometry
from jaxslide.model import planar
from jaxslide.model.params import BumperSensor, ContactModel, PlantParams, RobotBody, WheelServo
from jaxslide.model.scenarios import Scenarios

#: float32 contact geometry: |p - b| ≈ 0.5 m is rounded to ~3e-8 m, 1.5e-6 of a 2 cm overlap;
#: the onset smoothing adds w·ln(1 + e^(-δ/w)) ≈ 2e-12 m at δ = 20 w. Relative.
CONTACT_RTOL = 1e-5
#: A handful of float32 operations on O(1) values (ε = 6e-8 each). Relative.
ARITHMETIC_RTOL = 1e-6
#: Lengths, angles and velocities [m, rad, m/s] that are exactly 0 or at a closed-form value
#: of O(1) computed in float32 from positions near 0.5 m (ulp 6e-8).
GEOMETRY_ATOL = 1e-6
#: At δ = 0 the overlap is rounded to ~3e-8 m = 3e-5 w, which moves softplus(δ / w) by
#: 3e-5 / (2 ln 2) ≈ 2e-5 relative.
ONSET_RTOL = 5e-5
#: One physics sub-step in float32, including the cancellation e - u / k_v inside the
#: integral's update (~1e-6 relative). Relative.
SINGLE_STEP_RTOL = 1e-4
#: Forces [N] that should vanish analytically (tangential force of a head-on contact, the
#: pull of a separating contact, 75 N · 0.05 softplus(-40) ≈ 2e-17 N): float32 rounding of ~100 N.
FORCE_ATOL = 1e-4
#: Explicit-Euler error of the servo's linear step response at the simulator's sub-step
#: dt = 1.25 ms: for a mode e^(st) the global error is ≈ s² dt t e^(st) / 2, at most
#: s² dt / (2 |s| e) · amplitude ≈ 0.004 of the step for s = -11.5 1/s (amplitude 1.43).
STEP_RESPONSE_ATOL = 0.01
#: Explicit Euler shifts the (flat) velocity peak of the step response by about one to two
#: sub-steps [s].
PEAK_TIME_ATOL = 5e-3
#: The saturated ramp: the error stays ≥ 1 m/s, so u ≥ 15 a_max and tanh(u / a_max) is 1 to
#: 1e-12; what is left is float32 rounding of 800 velocity sums (≤ 800 · 6e-8 ≈ 5e-5).
#: Relative to the velocity step [-].
RAMP_ATOL = 1e-4
#: The anti-windup integral obeys İ = a/k_p - (k_i/k_p) I; explicit Euler with
#: κ = k_i / k_p = 2.67 1/s errs by ≈ κ dt / 2 · max(κt e^(-κt)) = 1.7e-3 · 1/e. Relative to
#: the limit a_max / k_i.
WINDUP_RTOL = 2e-3
#: Momentum is exchanged through one force applied with opposite signs to both bodies in the
#: same step, so it is conserved to float32 rounding: ~6e-8 per step on |p| ≈ 45 kg·m/s
#: over 800 steps (random walk ≈ 2e-6, worst case 5e-5). Relative.
MOMENTUM_RTOL = 1e-4
#: With β = 0 the contact force is the gradient of a potential of the overlap, and symplectic
#: Euler (velocities first, then positions, as physics_step does) conserves a modified
#: energy whose corrections all vanish where the force does: once the bodies have separated
#: the elastic velocities are recovered to float32 rounding (800 steps · ~6e-8) [m/s].
ELASTIC_ATOL = 1e-4
#: A position of a few metres advanced by 800 float32 sums of ~1 mm: each rounds by up to
#: half an ulp (1.2e-7 m at 2-4 m), which can add up over the run [m].
POSITION_ATOL = 1e-4
#: Explicit Euler of the braced stance's free response (modes -1.46 and -8.54 1/s at
#: dt = 1.25 ms: error ≈ s² dt / (2 |s| e) ≈ 2e-3 of the release distance). Relative to it.
STANCE_ATOL = 5e-3
#: A walker's relaxation to its pace, e^(-κt) with κ = D / m = 10 1/s, by explicit Euler:
#: error ≤ κ dt / 2 · max(κt e^(-κt)) = 6.25e-3 / e = 2.3e-3 of the walking speed. Relative.
WALKER_RELAXATION_ATOL = 3e-3
#: float32 rounding of up to 100 lag updates of a value ≤ 1 (relative to the input): 100 ·
#: 6e-8; small against the 1.8e-3 first-order error the test resolves.
LAG_ATOL = 1e-5

#: The simulator's physics sub-step: 200 Hz control, 4 sub-steps [s].
DT = 1.25e-3
#: Sub-steps of every rollout below: 1 s (one compilation, shared by all tests).
STEPS = 800
#: A pedestrian this far ahead [m] exerts exactly zero contact force (softplus(-10⁵) = 0).
FAR = 100.0

GEOMETRY_OFFSET = 0.2425  # l [m]
GEOMETRY_RADIUS = 0.33  # r_b [m]
PED_RADIUS = 0.18  # r_p [m]
#: Series stiffness of the ISO shin (60 N/mm) and the padding (4 N/mm):
#: k = 60e3 · 4e3 / (60e3 + 4e3) = 3750 N/m; with the thigh (50 N/mm): 3703.70 N/m.
SHIN_SERIES_STIFFNESS = 3750.0
THIGH_SERIES_STIFFNESS = 3703.7037

#: The contact parameters the hand-worked numbers use (equal to the defaults, spelled out so
#: a change of default does not silently change what these tests check).
CONTACT = ContactModel(padding_stiffness=4.0e3, damping_ratio=3.0, onset_width=1e-3,
                       friction_speed=0.02)
SENSOR = BumperSensor(bypass_base=0.10, bypass_side=0.20, bypass_stiffening=0.15,
                      stiffening_force=150.0, bypass_moment=0.3, lag=0.01)
#: A servo that is off: no integral, no anti-windup, and a proportional gain so small that
#: the drive force k_v m e ≤ 1e-12 · 45 kg · 1 m/s is nil. (Zero gains are not usable: the
#: back-calculation divides by k_v.)
SERVO_OFF = WheelServo(speed_bandwidth=1e-12, turn_bandwidth=1e-12, speed_integral_gain=0.0,
                       turn_integral_gain=0.0, windup_gain=0.0)
#: Linear-regime servo: the force limits are so high that F_max tanh(m u / F_max) = m u.
#: Different gains per axis, so that an axis mix-up changes the response.
SERVO_LINEAR = WheelServo(speed_bandwidth=15.0, speed_integral_gain=40.0, turn_bandwidth=10.0,
                          turn_integral_gain=20.0, max_drive_force=1e7, max_drive_torque=1e7,
                          windup_gain=1.0)
ROBOT = RobotBody(mass=45.0, rider_mass=0.0, yaw_inertia=4.0)
GEOMETRY = BumperGeometry(radius=GEOMETRY_RADIUS, offset=GEOMETRY_OFFSET)


def plant(**changes) -> PlantParams:
    """The hand-worked plant (servo off unless ``servo`` is given)."""
    base = dict(robot=ROBOT, servo=SERVO_OFF, contact=CONTACT, sensor=SENSOR, geometry=GEOMETRY)
    base.update(changes)
    return PlantParams(**base)


def scenario(position=(FAR, 0.0), velocity=(0.0, 0.0), *, body_stiffness=60e3,
             stance_stiffness=0.0, stance_damping=0.0, max_force=1e9, mass=80.0,
             step=(0.0, 0.0), step_time=0.0, step_duration=0.5, friction=0.3) -> Scenarios:
    """One scenario (no batch axis) with one pedestrian."""
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Scenarios(
        nominal_speed=f(0.0), impact_angle=f(0.0), robot_pose=f([0.0, 0.0, 0.0]),
        attractor=f([10.0, 0.0]), ped_position=f([position]), ped_velocity=f([velocity]),
        ped_radius=f([PED_RADIUS]), ped_mass=f([mass]), ped_body_stiffness=f([body_stiffness]),
        ped_stance_stiffness=f([stance_stiffness]), ped_stance_damping=f([stance_damping]),
        ped_max_force=f([max_force]), ped_step=f([step]), ped_step_time=f([step_time]),
        ped_step_duration=f([step_duration]), ped_visible=f([1.0]), ped_type=jnp.zeros(1, jnp.int32),
        behaviour=jnp.zeros((), jnp.int32), friction=f(friction), sensor_offset=f(np.zeros(6)),
        key=jnp.zeros(2, jnp.uint32))


def at_contact(angle, depth):
    """Pedestrian centre overlapping the bumper by ``depth`` [m] at contact angle ``angle``."""
    reach = GEOMETRY_RADIUS + PED_RADIUS - depth
    return (GEOMETRY_OFFSET + reach * math.cos(angle), reach * math.sin(angle))


def state(sc: Scenarios, velocity=(0.0, 0.0), x=0.0) -> planar.PlantState:
    """Robot at (x, 0) heading +x with body velocity (v, ω); the pedestrian as placed."""
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return planar.PlantState(pose=f([x, 0.0, 0.0]), velocity=f(velocity),
                             ped_position=sc.ped_position, ped_velocity=sc.ped_velocity,
                             sensor=f(np.zeros(3)), servo_integral=f([0.0, 0.0]), time=f(0.0))


@jax.jit
def rollout(params, sc, s0, command):
    """STEPS physics sub-steps of DT under a constant wheel command (2,); the states after
    each step, stacked (leading axis: step 1 … STEPS)."""
    def body(s, _):
        s = planar.physics_step(params, sc, s, command, DT)
        return s, s
    return jax.lax.scan(body, s0, None, length=STEPS)[1]


def contact(sc, velocity=(0.0, 0.0)):
    return planar.contact_forces(plant(), sc, state(sc, velocity))


# --- contact force ----------------------------------------------------------------------------


@pytest.mark.parametrize("body_stiffness, series", [(60e3, SHIN_SERIES_STIFFNESS),
                                                    (50e3, THIGH_SERIES_STIFFNESS)])
def test_static_preload_is_the_series_stiffness_times_the_overlap(body_stiffness, series):
    """At rest (δ̇ = 0), depth δ = 20 w ≫ w: f_n = k δ with k = k_body k_pad / (k_body + k_pad)
    (shin: 3750 N/m · 0.02 m = 75 N), pushing the robot back along -n = -x; no friction."""
    for depth in (0.02, 0.04):
        c = contact(scenario(at_contact(0.0, depth), body_stiffness=body_stiffness))
        np.testing.assert_allclose(float(c.normal_force[0]), series * depth, rtol=CONTACT_RTOL)
        np.testing.assert_allclose(float(c.penetration[0]), depth, rtol=CONTACT_RTOL)
        np.testing.assert_allclose(np.asarray(c.force_world[0]), [-series * depth, 0.0],
                                   rtol=CONTACT_RTOL, atol=FORCE_ATOL)
        np.testing.assert_allclose(float(c.friction_force[0]), 0.0, atol=FORCE_ATOL)
        # The contact point c(0) = (l + r_b, 0) relative to the axle, γ = 0, on the arc.
        np.testing.assert_allclose(np.asarray(c.point_robot[0]), [0.5725, 0.0],
                                   atol=GEOMETRY_ATOL)
        assert abs(float(c.angle[0])) < GEOMETRY_ATOL
        assert float(c.on_arc[0]) > 1 - GEOMETRY_ATOL


def test_onset_smoothing():
    """δ_s = w softplus(δ / w): at first touch (δ = 0) f_n = k w ln 2 = 3750 · 1e-3 · 0.6931
    = 2.5993 N; 2 cm out of contact f_n = k w softplus(-20) = 3.75 · 2.06e-9 ≈ 7.7e-9 N."""
    touch = contact(scenario(at_contact(0.0, 0.0)))
    np.testing.assert_allclose(float(touch.normal_force[0]), 2.5993019, rtol=ONSET_RTOL)
    apart = contact(scenario(at_contact(0.0, -0.02)))
    assert 0.0 <= float(apart.normal_force[0]) < FORCE_ATOL


@pytest.mark.parametrize("robot_speed, ped_speed, factor", [
    (0.1, 0.0, 1.3),    # closing at δ̇ = 0.1 m/s: 1 + β δ̇ = 1 + 3 · 0.1
    (0.0, -0.1, 1.3),   # the same closing rate from the pedestrian walking into the bumper
    (-0.1, 0.0, 0.7),   # separating: 1 - 0.3
    (-1.0, 0.0, 0.0),   # separating fast: 1 + β δ̇ = -2 < 0, the force is 0, never pulling
])
def test_hunt_crossley_damping_sign(robot_speed, ped_speed, factor):
    """f_n = k δ (1 + β δ̇)_+ with δ̇ = (v_point - v_ped)·n > 0 closing: 75 N at rest
    becomes 97.5 N closing at 0.1 m/s and 52.5 N separating (the smooth (·)_+ of width 0.05
    deviates by 0.05 e^(-26) ≈ 3e-13 there)."""
    c = contact(scenario(at_contact(0.0, 0.02), (ped_speed, 0.0)), (robot_speed, 0.0))
    np.testing.assert_allclose(float(c.normal_force[0]), 75.0 * factor, rtol=CONTACT_RTOL,
                               atol=FORCE_ATOL)


@pytest.mark.parametrize("slip, tanh_value", [
    (0.01, 0.46211716),   # v_t / ε = 0.5: tanh 0.5 = 0.46211716
    (-0.01, -0.46211716),
    (0.2, 1.0),           # v_t / ε = 10: tanh 10 = 1 - 4e-9, the Coulomb limit μ f_n
])
def test_regularised_coulomb_friction(slip, tanh_value):
    """f_t = -μ f_n tanh(v_t / ε), v_t = (v_point - v_ped)·t with t = (-n_y, n_x) = +y at
    γ = 0. The pedestrian moving at -slip along y makes the bumper slip at +slip past it;
    friction on the robot opposes that: with the scenario's μ = 0.4, f_t = -0.4 · 75 N ·
    tanh(slip / 0.02) (-13.864 N at 1 cm/s, -30 N at the limit), along +y in W, and f_n stays
    75 N (δ̇ = 0). μ is the scenario's (drawn per scenario): 0.4 here, not the generator's
    default range."""
    c = contact(scenario(at_contact(0.0, 0.02), (0.0, -slip), friction=0.4))
    expected = -0.4 * 75.0 * tanh_value
    np.testing.assert_allclose(float(c.normal_force[0]), 75.0, rtol=CONTACT_RTOL)
    np.testing.assert_allclose(float(c.friction_force[0]), expected, rtol=CONTACT_RTOL)
    np.testing.assert_allclose(np.asarray(c.force_world[0]), [-75.0, expected],
                               rtol=CONTACT_RTOL, atol=FORCE_ATOL)


def test_contact_angle_and_the_rigid_hull():
    """A contact at γ = π/6 is on the sensed arc (weight σ((π/2 - π/6) / 0.05) = 1 - 8e-10)
    and acts along -n(γ) = -(0.8660, 0.5) with the same 75 N; at γ = 2 rad (beyond π/2) it
    is on the hull: σ((π/2 - 2) / 0.05) = σ(-8.58407) = 1.8702645e-4."""
    c = contact(scenario(at_contact(math.pi / 6, 0.02)))
    np.testing.assert_allclose(float(c.angle[0]), math.pi / 6, rtol=CONTACT_RTOL)
    np.testing.assert_allclose(float(c.normal_force[0]), 75.0, rtol=CONTACT_RTOL)
    np.testing.assert_allclose(np.asarray(c.force_world[0]), [-64.951905, -37.5],
                               rtol=CONTACT_RTOL)
    assert float(c.on_arc[0]) > 1 - GEOMETRY_ATOL
    hull = contact(scenario(at_contact(2.0, 0.02)))
    np.testing.assert_allclose(float(hull.on_arc[0]), 1.8702645e-4, rtol=CONTACT_RTOL)


# --- the PI wheel servo -----------------------------------------------------------------------


def pi_step_error(kp, ki, t):
    """Closed-form tracking error e(t) / e(0) of v̇ = k_p e + k_i ∫e after a command step at
    t = 0 from rest (e = v_cmd - v): ë + k_p ė + k_i e = 0 with e(0) = 1, ė(0) = -k_p.
    Overdamped (k_p² > 4 k_i): e = A e^(s₁t) + B e^(s₂t), s = (-k_p ± √(k_p² - 4k_i)) / 2,
    A + B = 1, s₁A + s₂B = -k_p → A = (-k_p - s₂) / (s₁ - s₂)."""
    root = math.sqrt(kp * kp - 4.0 * ki)
    s1, s2 = (-kp + root) / 2.0, (-kp - root) / 2.0
    a = (-kp - s2) / (s1 - s2)
    return a * np.exp(s1 * t) + (1.0 - a) * np.exp(s2 * t)


@pytest.mark.parametrize("axis, kp, ki", [(0, 15.0, 40.0), (1, 10.0, 20.0)])
def test_servo_step_response_in_the_linear_regime(axis, kp, ki):
    """Small-signal step of the (v, ω) servo, robot alone, far below the force limits: the
    PI loop's closed-form second-order response. Speed (k_v = 15, k_i = 40): s = -3.469,
    -11.531 1/s, A = -0.4303, so the velocity overshoots by 10.70 % at t = 0.2980 s; yaw
    (k_ω = 10, k_iω = 20): s = -2.764, -7.236, overshoot 11.62 % at 0.4304 s."""
    step = 0.3  # [m/s] or [rad/s]
    command = np.zeros(2, np.float32)
    command[axis] = step
    sc = scenario()
    traj = rollout(plant(servo=SERVO_LINEAR), sc, state(sc), jnp.asarray(command))
    t = DT * np.arange(1, STEPS + 1)
    expected = step * (1.0 - pi_step_error(kp, ki, t))
    np.testing.assert_allclose(np.asarray(traj.velocity[:, axis]), expected, rtol=0,
                               atol=STEP_RESPONSE_ATOL * step)
    np.testing.assert_allclose(np.asarray(traj.velocity[:, 1 - axis]), 0.0, atol=GEOMETRY_ATOL)
    # The overshoot, by hand (see the docstring).
    peak_time, overshoot = [(0.29799, 0.10700), (0.43041, 0.11625)][axis]
    peak = int(np.argmax(np.asarray(traj.velocity[:, axis])))
    assert abs(t[peak] - peak_time) < PEAK_TIME_ATOL
    np.testing.assert_allclose(float(traj.velocity[peak, axis]), step * (1 + overshoot),
                               atol=STEP_RESPONSE_ATOL * step)


@pytest.mark.parametrize("ratio, tanh_ratio", [(0.5, 0.46211716), (1.0, 0.76159416),
                                               (2.0, 0.96402758)])
def test_servo_force_limit_is_a_smooth_tanh(ratio, tanh_ratio):
    """Where the demand u = k_v e is comparable with a_max = F_max / m (45 N / 45 kg =
    1 m/s²), the drive delivers a_max tanh(u / a_max), below the hard clip min(u, a_max):
    one sub-step from rest under the command v_c = ratio · a_max / k_v gives
    v₁ = dt a_max tanh(ratio); the back-calculation sets
    I₁ = dt (e + (a - u) / k_v) = dt a_max tanh(ratio) / k_v."""
    servo = WheelServo(speed_bandwidth=15.0, speed_integral_gain=40.0, max_drive_force=45.0,
                       windup_gain=1.0)
    sc = scenario()
    after = planar.physics_step(plant(servo=servo), sc, state(sc),
                                jnp.array([ratio / 15.0, 0.0]), DT)
    np.testing.assert_allclose(float(after.velocity[0]), DT * tanh_ratio, rtol=SINGLE_STEP_RTOL)
    np.testing.assert_allclose(float(after.servo_integral[0]), DT * tanh_ratio / 15.0,
                               rtol=SINGLE_STEP_RTOL)


@pytest.mark.parametrize("windup_gain", [1.0, 0.0])
def test_servo_saturates_smoothly_with_anti_windup(windup_gain):
    """A 2 m/s step with F_max = 45 N on 45 kg (a_max = 1 m/s²): u = 30 m/s² ≫ a_max, so the
    drive delivers F_max tanh(m u / F_max) ≈ F_max, and v(t) = a_max t: the error stays
    ≥ 1 m/s over the 1 s run, so u ≥ 15 a_max throughout. The integral obeys
    İ = e + c_aw (a - u) / k_v; with c_aw = 1 the error cancels: İ = a / k_v - (k_i / k_v) I,
    so k_i I = a_max (1 - e^(-k_i t / k_v)) → a_max, never above (the documented
    back-calculation). With c_aw = 0 the integral winds
    up as ∫e = v_c t - a_max t² / 2 (1.5 m at t = 1 s, i.e. k_i I = 60 a_max)."""
    servo = WheelServo(speed_bandwidth=15.0, speed_integral_gain=40.0, max_drive_force=45.0,
                       windup_gain=windup_gain)
    sc = scenario()
    traj = rollout(plant(servo=servo), sc, state(sc), jnp.array([2.0, 0.0]))
    t = DT * np.arange(1, STEPS + 1)
    a_max = 1.0
    np.testing.assert_allclose(np.asarray(traj.velocity[:, 0]), a_max * t, rtol=0,
                               atol=RAMP_ATOL * 2.0)
    integral = np.asarray(traj.servo_integral[:, 0])
    if windup_gain == 1.0:
        expected = a_max / 40.0 * (1.0 - np.exp(-40.0 / 15.0 * t))
        np.testing.assert_allclose(integral, expected, rtol=0, atol=WINDUP_RTOL * a_max / 40.0)
        assert 40.0 * integral.max() <= a_max
    else:
        # Explicit Euler of İ = e with v_n = a_max n dt: I_n = dt Σ_{j<n} (v_c - a_max j dt).
        n = np.arange(1, STEPS + 1)
        expected = DT * (2.0 * n - a_max * DT * n * (n - 1) / 2.0)
        np.testing.assert_allclose(integral, expected, rtol=RAMP_ATOL)


# --- impact ---------------------------------------------------------------------------------


def central_impact(damping_ratio):
    """Robot (45 kg) at 1 m/s straight at a free pedestrian (80 kg, no stance, at rest) 5 cm
    ahead of the bumper, frictionless, servo off; 1 s of sub-steps."""
    params = plant(contact=CONTACT.replace(damping_ratio=damping_ratio))
    sc = scenario(at_contact(0.0, -0.05), friction=0.0)
    return rollout(params, sc, state(sc, (1.0, 0.0)), jnp.zeros(2))


@pytest.mark.parametrize("damping_ratio", [0.0, 3.0])
def test_frictionless_central_impact_conserves_momentum(damping_ratio):
    """Along the impact line x the only horizontal forces are the contact's, equal and
    opposite: m_r v + m_p v_p = 45 kg · 1 m/s at every step. The contact ends within the run
    (half a period π / ω = 0.28 s at ω = √(k / μ) = √(3750 / 28.8) = 11.4 rad/s) and leaves
    the bodies separating. No yaw and no lateral motion: the force passes through the axle's
    line. Hunt–Crossley damping only dissipates: the kinetic energy ends at most at 22.5 J."""
    traj = central_impact(damping_ratio)
    v_robot = np.asarray(traj.velocity[:, 0], np.float64)
    v_ped = np.asarray(traj.ped_velocity[:, 0, 0], np.float64)
    momentum = 45.0 * v_robot + 80.0 * v_ped
    np.testing.assert_allclose(momentum, 45.0, rtol=MOMENTUM_RTOL)
    assert v_ped[-1] > v_robot[-1] > -1.0 and v_robot.min() < 0.9  # an impact happened
    np.testing.assert_allclose(np.asarray(traj.velocity[:, 1]), 0.0, atol=GEOMETRY_ATOL)
    np.testing.assert_allclose(np.asarray(traj.pose[:, 1:]), 0.0, atol=GEOMETRY_ATOL)
    np.testing.assert_allclose(np.asarray(traj.ped_velocity[:, 0, 1]), 0.0, atol=GEOMETRY_ATOL)
    energy = 0.5 * 45.0 * v_robot[-1] ** 2 + 0.5 * 80.0 * v_ped[-1] ** 2
    assert energy <= 22.5 * (1 + MOMENTUM_RTOL)
    if damping_ratio > 0:
        assert energy < 0.9 * 22.5  # β = 3 s/m at 1 m/s: a markedly inelastic impact


def test_undamped_impact_is_elastic():
    """With β = 0 the contact force depends on the overlap only (a potential), so the impact
    is elastic: v_r' = (m_r - m_p) / (m_r + m_p) v₀ = -35/125 = -0.28 m/s and
    v_p' = 2 m_r / (m_r + m_p) v₀ = 90/125 = 0.72 m/s once they have separated."""
    traj = central_impact(0.0)
    np.testing.assert_allclose(float(traj.velocity[-1, 0]), -0.28, atol=ELASTIC_ATOL)
    np.testing.assert_allclose(float(traj.ped_velocity[-1, 0, 0]), 0.72, atol=ELASTIC_ATOL)


# --- the pedestrian ---------------------------------------------------------------------------


def test_braced_stance_free_response():
    """A braced adult (m = 80 kg, K = 1000 N/m, D = 800 N·s/m, no saturation) released 2 cm
    off its anchor, robot far away: m ẍ = -K x - D ẋ, i.e. ẍ + 10 ẋ + 12.5 x = 0, roots
    s = -5 ± √12.5 = -1.4645, -8.5355 1/s; x(0) = x₀, ẋ(0) = 0:
    x = x₀ (s₂ e^(s₁t) - s₁ e^(s₂t)) / (s₂ - s₁)."""
    x0 = 0.02
    sc = scenario((0.0, 0.0), stance_stiffness=1000.0, stance_damping=800.0)
    # The robot stands FAR behind: no contact. The pedestrian's anchor is the origin, where
    # float32 resolves its millimetre motion.
    s0 = state(sc, x=-FAR).replace(ped_position=jnp.asarray([[x0, 0.0]], jnp.float32))
    traj = rollout(plant(), sc, s0, jnp.zeros(2))
    t = DT * np.arange(1, STEPS + 1)
    s1, s2 = -5.0 + math.sqrt(12.5), -5.0 - math.sqrt(12.5)
    expected = x0 * (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s2 - s1)
    np.testing.assert_allclose(np.asarray(traj.ped_position[:, 0, 0]), expected, rtol=0,
                               atol=STANCE_ATOL * x0)
    np.testing.assert_allclose(np.asarray(traj.ped_position[:, 0, 1]), 0.0, atol=GEOMETRY_ATOL)


def test_walking_anchor_and_a_walker_keeps_its_pace():
    """Walking: the anchor moves at the walking velocity, p(t) = p₀ + v t (at t = 2 s from
    (3, 1) at (-0.8, 0.3) m/s: (1.4, 1.6)). A walker (no stance spring, damping 800 N·s/m)
    starting at its walking velocity keeps it, so after 1 s it is at (2.2, 1.3); starting at
    rest it relaxes to it as v(t) = v_w (1 - e^(-D t / m)), D / m = 10 1/s."""
    walk = (-0.8, 0.3)
    sc = scenario((3.0, 1.0), walk, stance_damping=800.0)
    position, velocity = planar.anchor(sc, jnp.float32(2.0))
    np.testing.assert_allclose(np.asarray(position), [[1.4, 1.6]], rtol=ARITHMETIC_RTOL)
    np.testing.assert_allclose(np.asarray(velocity), [[-0.8, 0.3]], rtol=ARITHMETIC_RTOL)
    traj = rollout(plant(), sc, state(sc, x=-FAR), jnp.zeros(2))
    np.testing.assert_allclose(np.asarray(traj.ped_position[-1, 0]), [2.2, 1.3], rtol=0,
                               atol=POSITION_ATOL)
    np.testing.assert_allclose(np.asarray(traj.ped_velocity[:, 0]),
                               np.broadcast_to(walk, (STEPS, 2)), rtol=ARITHMETIC_RTOL)
    # From rest: first-order relaxation, explicit Euler (1 - 10 dt)^n against e^(-10 t).
    traj = rollout(plant(), sc, state(sc, x=-FAR).replace(ped_velocity=jnp.zeros((1, 2))),
                   jnp.zeros(2))
    t = DT * np.arange(1, STEPS + 1)
    expected = np.asarray(walk) * (1.0 - np.exp(-10.0 * t))[:, None]
    np.testing.assert_allclose(np.asarray(traj.ped_velocity[:, 0]), expected, rtol=0,
                               atol=WALKER_RELAXATION_ATOL * np.linalg.norm(walk))


@pytest.mark.parametrize("u, shape, rate", [
    (-0.5, 0.0, 0.0),     # before the step
    (0.0, 0.0, 0.0),      # start: at rest in place
    (0.25, 0.15625, 1.125),  # u² (3 - 2u) = 0.0625 · 2.5;  6 u (1 - u) = 1.125
    (0.5, 0.5, 1.5),      # mid: half-way at the peak speed 1.5 |step| / T
    (1.0, 1.0, 0.0),      # end: arrived, at rest
    (2.0, 1.0, 0.0),      # after the step
])
def test_adversarial_cubic_step(u, shape, rate):
    """Adversarial anchor: a smooth cubic step s(u) = u² (3 - 2u), u = (t - t_s) / T clipped
    to [0, 1], of the displacement Δ = (0.2, -1) m from (2, 1) m, starting at t_s = 0.5 s and
    lasting T = 0.5 s; velocity Δ s'(u) / T with s' = 6 u (1 - u). At mid-step the anchor is
    at (2.1, 0.5) m moving at (0.6, -3) m/s."""
    step, start, t_s, duration = np.array([0.2, -1.0]), np.array([2.0, 1.0]), 0.5, 0.5
    sc = scenario(tuple(start), step=tuple(step), step_time=t_s, step_duration=duration,
                  stance_stiffness=1000.0, stance_damping=800.0)
    position, velocity = planar.anchor(sc, jnp.float32(t_s + u * duration))
    np.testing.assert_allclose(np.asarray(position[0]), start + shape * step,
                               rtol=ARITHMETIC_RTOL, atol=GEOMETRY_ATOL)
    np.testing.assert_allclose(np.asarray(velocity[0]), rate / duration * step,
                               rtol=ARITHMETIC_RTOL, atol=GEOMETRY_ATOL)


@pytest.mark.parametrize("offset, magnitude", [
    (0.02, 19.93631),  # 20 / √(1 + (20 / 250)²) = 20 / 1.003195
    (1.0, 242.5356),   # 1000 / √(1 + 16) = 1000 / 4.1231
    (10.0, 249.9219),  # 10⁴ / √(1 + 1600): below, and approaching, the 250 N cap
])
def test_stance_force_saturates_smoothly_at_ped_max_force(offset, magnitude):
    """The stance force F = K (home - x) + D (v_home - v) is applied as F / √(1 + |F|² / F_max²)
    (braced adult, K = 1000 N/m, F_max = 250 N). One sub-step from rest, no contact, gives the
    pedestrian Δv = dt |F_applied| / m towards home; the force is never above F_max."""
    sc = scenario((0.0, 0.0), stance_stiffness=1000.0, stance_damping=800.0, max_force=250.0)
    # Displaced along (0.6, -0.8): the cap acts on the magnitude, not per axis.
    direction = np.array([0.6, -0.8])
    s0 = state(sc, x=-FAR).replace(ped_position=jnp.asarray([offset * direction], jnp.float32))
    after = planar.physics_step(plant(), sc, s0, jnp.zeros(2), DT)
    expected = -direction * DT * magnitude / 80.0
    np.testing.assert_allclose(np.asarray(after.ped_velocity[0]), expected,
                               rtol=SINGLE_STEP_RTOL)
    assert np.linalg.norm(np.asarray(after.ped_velocity[0])) < DT * 250.0 / 80.0


# --- the bumper's passive compliance and the sensor lag ---------------------------------------


@pytest.mark.parametrize("angle, force, alpha", [
    (0.0, 0.0, 0.10),                  # α_0 alone
    (math.pi / 2, 0.0, 0.30),          # + α_side sin²(π/2)
    (math.pi / 6, 150.0, 0.26423912),  # 0.1 + 0.2 · 0.25 + 0.15 tanh(1) = 0.15 + 0.1142391
    (-math.pi / 6, 150.0, 0.26423912),  # symmetric in γ
    (0.0, 1e4, 0.25),                  # the stiffening saturates at α_0 + α_stiff
])
def test_bypass_fraction(angle, force, alpha):
    """α(γ, f) = α_0 + α_side sin²γ + α_stiff tanh(f / f_stiff), α_0 = 0.1, α_side = 0.2,
    α_stiff = 0.15, f_stiff = 150 N."""
    np.testing.assert_allclose(float(planar.bumper_bypass(SENSOR, angle, force)), alpha,
                               rtol=ARITHMETIC_RTOL)


def test_transmission_at_a_side_contact():
    """γ = π/6, f_n = 150 N, f_t = -20 N. The rigid wrench (SPEC §2):
    F_xS = f_n sin γ - f_t cos γ = 75 + 17.3205 = 92.3205 N,
    F_yS = f_n cos γ + f_t sin γ = 129.9038 - 10 = 119.9038 N,  M_zS = -r_b f_t = 6.6 N·m;
    the sensor gets (1 - α) = 0.7357609 of the forces and 1 - α - α_moment sin²γ =
    0.6607609 of the moment: (67.92582, 88.22053, 4.361022)."""
    out = np.asarray(planar.bumper_transmission(SENSOR, GEOMETRY, math.pi / 6, 150.0, -20.0))
    np.testing.assert_allclose(out, [67.92582, 88.22053, 4.361022], rtol=CONTACT_RTOL)


def test_sensor_lag_is_backward_euler_of_the_first_order_response():
    """τ ẏ = u - y by backward Euler: y_n = u (1 - (τ / (τ + dt))^n) from rest. One step of
    dt = τ/4 gives y₁ = u / 5 (the exact response 1 - e^(-1/4) = 0.2212 u); at t = τ the
    error against 1 - e^(-1) is (1 + 1/N)^(-N) - e^(-1) ≈ e^(-1) / (2N) for N steps (first
    order): 0.017664 u at N = 10, 0.0018318 u at N = 100."""
    tau = SENSOR.lag
    u = jnp.array([100.0, -50.0, 4.0])
    y1 = np.asarray(planar.sensor_lag(SENSOR, jnp.zeros(3), u, tau / 4))
    np.testing.assert_allclose(y1, np.asarray(u) / 5.0, rtol=ARITHMETIC_RTOL)
    for n, error in ((10, 0.017664), (100, 0.0018318)):
        y = jnp.zeros(3)
        for _ in range(n):
            y = planar.sensor_lag(SENSOR, y, u, tau / n)
        # BE lags the exact response: y_BE = u (1 - (1 + 1/N)^(-N)) < u (1 - e^(-1)).
        np.testing.assert_allclose(np.asarray(y) / np.asarray(u), 1 - math.exp(-1) - error,
                                   rtol=0, atol=LAG_ATOL)


def test_physics_step_feeds_the_lagged_transmitted_wrench_to_the_sensor():
    """A 75 N head-on preload (γ = 0, f_t = 0) transmits F_yS = (1 - α) 75 N with α = 0.1 +
    0.15 tanh(75 / 150) = 0.1693176: 62.30118 N. One sub-step of dt = 1.25 ms from a zero
    sensor state passes dt / (τ + dt) = 1/9 of it: 6.922354 N; a second step
    (1/9)(62.30118 - 6.922354) more: 13.07556 N. F_xS and M_zS stay 0. Both bodies weigh
    10⁹ kg here, so the preload does not move them apart between the two steps."""
    sc = scenario(at_contact(0.0, 0.02), mass=1e9)
    params = plant(robot=RobotBody(mass=1e9, yaw_inertia=1e9))
    s = state(sc)
    for expected in (6.922354, 13.07556):
        s = planar.physics_step(params, sc, s, jnp.zeros(2), DT)
        np.testing.assert_allclose(np.asarray(s.sensor), [0.0, expected, 0.0],
                                   rtol=SINGLE_STEP_RTOL, atol=FORCE_ATOL)
