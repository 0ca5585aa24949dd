"""The sliding-DS controller as it runs on Qolo at 200 Hz: plain NumPy, float64, no JAX.

This is the runtime twin of the *exact* mode of :func:`jaxslide.control.sliding_ds.controller_step`
(SPEC §1–4). Every branch uses the same comparison operator as the JAX code, so on finite inputs
the two agree to float tolerance (``tests/test_runtime_parity.py``). The smooth surrogates, the
temperature and differentiability are training-time concerns and do not exist here. The one
place where float agreement is looser is the tangency c / A = ±1 (pure friction): there γ is a
square-root function of the wrench, and two correct implementations agree only to ~√ε ≈ 1.5e-8
rad.

One step, in the paper's notation (Paez-Granados, Gupta, Billard, ICRA 2022):

    γ, F_c     ← sensor wrench (contact location estimation, eq. damper_transform_theta)
    ξ̇_u = J(γ) [v_u, ω_u]ᵀ,  ξ̇_d = J(γ) [v_prev, ω_prev]ᵀ,  D = Q diag(λ_t, λ_n) Qᵀ,  Q = [t n]
    ξ̇_{d+1} = (T_s / M) ((F_n - F_c) n - D ξ̇_d) + (tᵀ ξ̇_u) t                   (eq. vel_cnt)
    ξ̇'_{d+1} = ξ̇_{d+1} + (nᵀ ξ̇_u) n   if ⟨n, ξ̇_u⟩ < 0                      (releasing contact)
    |ξ̇'_{d+1}| ≤ ξ_max                                                   (velocity magnitude)
    (v, ω) = J⁻¹ ξ̇'_{d+1} while F_c > F_a, else (v_u, ω_u); then Qolo's limits (speed
    ranges, then acceleration).

The paper prints ``(F_n + F_c)`` with a signed contact force; with F_c ≥ 0 the measured push
magnitude the consistent sign is ``F_n - F_c`` (SPEC §4).

Every command is within the acceleration limits of the previous one and, whenever the previous
one was in range, within the speed and turn-rate ranges (see :func:`apply_limits`).

What the runtime adds to the JAX law (and the JAX law does not promise): it never returns a
NaN or an infinity. If the wrench, the nominal command, the obstacle velocity or the controller
state holds a non-finite value — or if a finite but absurd input overflows inside the law — the
step returns the *safe command*: decelerate toward ``(0, 0)`` within the acceleration limits.
The latches are left as they were and ``ControllerState.fault`` is set, so the caller can log
it.

Units: SI (m, s, kg, N, N·m, rad). Frames as in SPEC §1: robot frame R (origin at the axle
midpoint, x forward, y left) and sensor frame S (``x_S = -y_R``, ``y_S = -x_R``, ``z_S = -z_R``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from jaxslide_runtime import qolo

CONTROLLERS = ("sliding_ds", "freeze", "none", "admittance")
SPEED_BOUNDS = ("output", "input")

#: Qolo's constants (:mod:`jaxslide_runtime.qolo`, shared with the JAX package) under the
#: names this module has always exported.
CONTROL_PERIOD = qolo.CONTROL_PERIOD
QOLO_BUMPER_RADIUS = qolo.BUMPER_RADIUS
QOLO_BUMPER_OFFSET = qolo.BUMPER_OFFSET
LOCATION_FORCE_THRESHOLD = qolo.LOCATION_FORCE_THRESHOLD


# ---------------------------------------------------------------------------------------------
# Parameters and state (same field names and defaults as jaxslide.control.*)
# ---------------------------------------------------------------------------------------------


def _check(name: str, value: float, lo: float = -math.inf, hi: float = math.inf,
           lo_open: bool = False) -> None:
    ok = math.isfinite(value) and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        bracket = "(" if lo_open else "["
        raise ValueError(f"{name} = {value!r} is outside the allowed range {bracket}{lo}, {hi}]")


@dataclasses.dataclass(frozen=True)
class BumperGeometry:
    """Bumper shape, in robot frame R (SPEC §1).

    radius: bumper arc radius r_b [m]
    offset: x-position l of the bumper centre (and the F/T sensor) in R [m]
    """

    radius: float = QOLO_BUMPER_RADIUS
    offset: float = QOLO_BUMPER_OFFSET

    def __post_init__(self):
        _check("geometry.radius", self.radius, 0.0, lo_open=True)
        _check("geometry.offset", self.offset, 0.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class SlidingDSGains:
    """Tunable gains of the sliding DS (SPEC §4 table; defaults are the paper's).

    virtual_mass: M, virtual mass [kg]                                 range 0.2–20
    tangential_damping: λ_t, damping along the surface [kg/s]          range 0–10
    normal_damping: λ_n, damping along the normal [kg/s]               range 0–10
    force_limit: F_n, contact force set-point / limit [N]              range 10–65
    activation_force: F_a, the law acts while F_c > F_a [N]            range 5–40
    max_contact_speed: ξ_max, speed bound during contact [m/s]         range 0.1–1.0
    release_force: F_r ≤ F_a, with hysteresis the law stays on while F_c > F_r [N]

    Only finiteness and the signs the law needs are checked here (M > 0, ξ_max > 0); the tunable
    ranges are enforced where configs are loaded, as in the JAX package.
    """

    virtual_mass: float = qolo.PAPER_GAINS["virtual_mass"]
    tangential_damping: float = qolo.PAPER_GAINS["tangential_damping"]
    normal_damping: float = qolo.PAPER_GAINS["normal_damping"]
    force_limit: float = qolo.PAPER_GAINS["force_limit"]
    activation_force: float = qolo.PAPER_GAINS["activation_force"]
    max_contact_speed: float = qolo.PAPER_GAINS["max_contact_speed"]
    release_force: float = qolo.PAPER_GAINS["release_force"]

    def __post_init__(self):
        _check("sliding.virtual_mass", self.virtual_mass, 0.0, lo_open=True)
        _check("sliding.max_contact_speed", self.max_contact_speed, 0.0, lo_open=True)
        for name in ("tangential_damping", "normal_damping", "force_limit",
                     "activation_force", "release_force"):
            _check(f"sliding.{name}", getattr(self, name))


@dataclasses.dataclass(frozen=True)
class AdmittanceGains:
    """Admittance baseline: M_a v̇_n = (F_n - F_c) - D_a v_n along the contact normal.

    mass: M_a [kg];  damping: D_a [N·s/m]. The set-point is the sliding gains' F_n.
    """

    mass: float = qolo.ADMITTANCE_MASS
    damping: float = qolo.ADMITTANCE_DAMPING

    def __post_init__(self):
        _check("admittance.mass", self.mass, 0.0, lo_open=True)
        _check("admittance.damping", self.damping)


@dataclasses.dataclass(frozen=True)
class RobotLimits:
    """Qolo's command limits (SPEC §1, public Qolo control code).

    min_speed, max_speed: linear speed range [m/s]
    max_turn_rate: |ω| bound [rad/s] (user level: 4.124 / 3.5)
    max_acceleration: |v̇| bound [m/s²];  max_angular_acceleration: |ω̇| bound [rad/s²]
    """

    min_speed: float = qolo.MIN_SPEED
    max_speed: float = qolo.MAX_SPEED
    max_turn_rate: float = qolo.MAX_TURN_RATE
    max_acceleration: float = qolo.MAX_ACCELERATION
    max_angular_acceleration: float = qolo.MAX_ANGULAR_ACCELERATION

    def __post_init__(self):
        _check("limits.min_speed", self.min_speed, hi=0.0)
        _check("limits.max_speed", self.max_speed, 0.0)
        _check("limits.max_turn_rate", self.max_turn_rate, 0.0)
        _check("limits.max_acceleration", self.max_acceleration, 0.0)
        _check("limits.max_angular_acceleration", self.max_angular_acceleration, 0.0)


@dataclasses.dataclass(frozen=True)
class ControllerParams:
    """Everything a controller step needs (the JAX ``ControllerParams`` without the smooth mode).

    kind: controller name, one of CONTROLLERS
    speed_bound: "output" bounds |ξ̇'_{d+1}| (the public code, default), "input" bounds |ξ̇_u|
    hysteresis: the law switches off below F_r instead of F_a
    time_step: T_s [s], fixed by the loop
    """

    sliding: SlidingDSGains = SlidingDSGains()
    admittance: AdmittanceGains = AdmittanceGains()
    limits: RobotLimits = RobotLimits()
    geometry: BumperGeometry = BumperGeometry()
    kind: str = "sliding_ds"
    speed_bound: str = "output"
    hysteresis: bool = False
    time_step: float = CONTROL_PERIOD

    def __post_init__(self):
        if self.kind not in CONTROLLERS:
            raise ValueError(f"controller kind must be one of {CONTROLLERS}, got {self.kind!r}")
        if self.speed_bound not in SPEED_BOUNDS:
            raise ValueError(f"speed_bound must be one of {SPEED_BOUNDS}, got {self.speed_bound!r}")
        _check("time_step", self.time_step, 0.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class ControllerState:
    """Controller memory between steps.

    command: (2,) previous output (v, ω) after limits [m/s, rad/s]
    active: sliding-DS activation latch (only remembered with hysteresis; JAX: 0.0 / 1.0)
    frozen: freeze-baseline latch (JAX: 0.0 / 1.0)
    normal_speed: admittance-baseline normal speed state [m/s]
    fault: the last step saw a non-finite input (or overflowed) and returned the safe command;
        runtime only, the JAX state has no such field
    """

    command: np.ndarray
    active: bool = False
    frozen: bool = False
    normal_speed: float = 0.0
    fault: bool = False


def init_controller_state(command) -> ControllerState:
    """State for a robot that is already following `command` (2,) (v, ω) [m/s, rad/s]."""
    return ControllerState(command=np.array(command, dtype=np.float64).reshape(2))


# ---------------------------------------------------------------------------------------------
# Geometry (SPEC §1, §3)
# ---------------------------------------------------------------------------------------------


def contact_normal(gamma: float) -> np.ndarray:
    """Outward surface normal n = (cos γ, sin γ) in R. gamma [rad] → (2,)."""
    return np.array([math.cos(gamma), math.sin(gamma)])


def contact_tangent(gamma: float) -> np.ndarray:
    """Surface tangent t = (-sin γ, cos γ) in R (counter-clockwise). gamma [rad] → (2,)."""
    return np.array([-math.sin(gamma), math.cos(gamma)])


def contact_point(gamma: float, geometry: BumperGeometry) -> np.ndarray:
    """Contact point c(γ) = (l + r_b cos γ, r_b sin γ) relative to the axle, in R [m] → (2,).

    The paper writes c from the bumper centre; the Jacobian needs it from the axle (SPEC §1).
    """
    return np.array([geometry.offset + geometry.radius * math.cos(gamma),
                     geometry.radius * math.sin(gamma)])


def jacobian(gamma: float, geometry: BumperGeometry) -> np.ndarray:
    """Control-point Jacobian J(γ) = [[1, -c_y], [0, c_x]] (SPEC §3): ξ̇ = J [v, ω]ᵀ → (2, 2)."""
    cx, cy = contact_point(gamma, geometry)
    return np.array([[1.0, -cy], [0.0, cx]])


def jacobian_inverse(gamma: float, geometry: BumperGeometry) -> np.ndarray:
    """J⁻¹ = [[1, c_y / c_x], [0, 1 / c_x]] (SPEC §3): [v, ω]ᵀ = J⁻¹ ξ̇ → (2, 2).

    c_x = l + r_b cos γ > 0 for |γ| < acos(-l / r_b) ≈ 137°, which contains the bumper arc; the
    floor c_x ≥ 0.05 l (``qolo.CX_FLOOR_FRACTION``) keeps the inverse finite for a corrupted γ instead of emitting inf.
    """
    cx, cy = contact_point(gamma, geometry)
    cx = max(cx, qolo.CX_FLOOR_FRACTION * geometry.offset)
    return np.array([[1.0, cy / cx], [0.0, 1.0 / cx]])


# ---------------------------------------------------------------------------------------------
# Contact location and force (SPEC §2, paper eq. damper_transform_theta and F_mag)
# ---------------------------------------------------------------------------------------------


class ContactEstimate(NamedTuple):
    """Output of :func:`estimate_contact`.

    contact_angle: γ in (-π, π] [rad] (0 where not valid)
    force_magnitude: F_mag, normal push force (positive into the bumper) [N]
    valid: A > force_threshold, a location is defined
    consistent: a² + b² ≥ c², a single point contact can produce this wrench
    """

    contact_angle: float
    force_magnitude: float
    valid: bool
    consistent: bool


def wrap_angle(angle: float) -> float:
    """Wrap to (-π, π] (the floor-modulo form of the JAX code, so both land on the same side)."""
    return math.pi - float(np.mod(math.pi - angle, 2.0 * math.pi))


def estimate_contact(wrench, geometry: BumperGeometry,
                     force_threshold: float = LOCATION_FORCE_THRESHOLD) -> ContactEstimate:
    """Contact angle γ and normal-force magnitude F_mag from one sensor wrench (SPEC §2).

    wrench: (3,) (F_xS, F_yS, M_zS) in sensor frame S [N, N, N·m] — or (6,) raw
        (F_x, F_y, F_z, M_x, M_y, M_z), of which F_x, F_y and M_z are used.

    With a = F_xS, b = F_yS, c = M_zS / r_b, A = √(a² + b²), the paper's
    γ = -i log((c + i √(A² - c²)) / (a + i b)) is γ = acos(c / A) - atan2(b, a), wrapped to
    (-π, π], and F_mag = F_xS sin γ + F_yS cos γ.

    Inconsistent wrench (a² + b² < c², a moment no single contact on the arc produces): the
    reference code's real part of the same expression, i.e. acos(clip(c / A, -1, 1)); flagged
    ``consistent=False``. Zero force (A ≤ force_threshold): γ = 0 and ``valid=False``, never NaN.
    """
    wrench = np.asarray(wrench, dtype=np.float64)
    if wrench.shape[-1] == 6:
        wrench = wrench[[0, 1, 5]]
    a, b = float(wrench[0]), float(wrench[1])
    c = float(wrench[2]) / geometry.radius
    sq = a * a + b * b
    valid = sq > force_threshold * force_threshold
    consistent = sq >= c * c
    if valid:
        ratio = min(max(c / math.sqrt(sq), -1.0), 1.0)
        gamma = wrap_angle(math.acos(ratio) - math.atan2(b, a))
    else:
        gamma = 0.0
    magnitude = a * math.sin(gamma) + b * math.cos(gamma)
    return ContactEstimate(gamma, magnitude, bool(valid), bool(consistent))


# ---------------------------------------------------------------------------------------------
# The sliding DS law (SPEC §4)
# ---------------------------------------------------------------------------------------------


def _bound_speed(xi: np.ndarray, max_speed: float) -> np.ndarray:
    """ξ · ξ_max / max(|ξ|, ξ_max): scales ξ (2,) [m/s] down to norm ξ_max if it is longer.

    ξ_max > 0, so this is defined at ξ = 0 without the JAX code's safe-norm guard (which only
    exists to keep the gradient finite there).
    """
    return xi * (max_speed / max(math.hypot(xi[0], xi[1]), max_speed))


def sliding_ds_velocity(gains: SlidingDSGains, gamma: float, contact_force: float,
                        xi_nominal: np.ndarray, xi_previous: np.ndarray, time_step: float,
                        speed_bound: str = "output") -> np.ndarray:
    """Contact-point velocity ξ̇'_{d+1} of the sliding DS (paper eq. vel_cnt + release + bound).

    gamma: contact angle γ [rad];  contact_force: F_c ≥ 0 [N]
    xi_nominal: (2,) ξ̇_u, xi_previous: (2,) ξ̇_d, contact-point velocities in R [m/s]
    returns (2,) ξ̇'_{d+1} in R [m/s]

    ξ̇_{d+1} = (T_s / M) ((F_n - F_c) n - D ξ̇_d) + (tᵀ ξ̇_u) t, with D ξ̇_d written out as
    λ_t (tᵀ ξ̇_d) t + λ_n (nᵀ ξ̇_d) n (= Q diag(λ_t, λ_n) Qᵀ ξ̇_d). The release term
    (nᵀ ξ̇_u) n is added only where ⟨n, ξ̇_u⟩ < 0, i.e. the planner points away from the contact.
    The speed bound ξ_max acts on the output (default, the public code) or on ξ̇_u ("input", the
    paper's wording).
    """
    n, t = contact_normal(gamma), contact_tangent(gamma)
    if speed_bound == "input":
        xi_nominal = _bound_speed(xi_nominal, gains.max_contact_speed)
    damping = (gains.tangential_damping * float(t @ xi_previous) * t
               + gains.normal_damping * float(n @ xi_previous) * n)
    xi = (time_step / gains.virtual_mass) * ((gains.force_limit - contact_force) * n - damping)
    xi = xi + float(t @ xi_nominal) * t
    # Release: max(-⟨n, ξ̇_u⟩, 0), the same hard ramp as the JAX exact mode.
    xi = xi - max(-float(n @ xi_nominal), 0.0) * n
    if speed_bound == "output":
        xi = _bound_speed(xi, gains.max_contact_speed)
    return xi


def apply_limits(command: np.ndarray, previous: np.ndarray, limits: RobotLimits,
                 time_step: float) -> np.ndarray:
    """Qolo's limits: the speed and turn-rate ranges first, then the acceleration limits.

    command, previous: (2,) (v, ω) [m/s, rad/s] → (2,), always inside the ranges.

    `previous` is first clamped into the ranges (it is there already unless a limit changed
    or the state was corrupted), so the output is in range and within max_acceleration · T_s
    and max_angular_acceleration · T_s of the clamped previous command — as in the JAX code.
    """
    dv_max = limits.max_acceleration * time_step
    dw_max = limits.max_angular_acceleration * time_step
    v_prev = min(max(previous[0], limits.min_speed), limits.max_speed)
    w_prev = min(max(previous[1], -limits.max_turn_rate), limits.max_turn_rate)
    v = min(max(command[0], limits.min_speed), limits.max_speed)
    w = min(max(command[1], -limits.max_turn_rate), limits.max_turn_rate)
    v = v_prev + min(max(v - v_prev, -dv_max), dv_max)
    w = w_prev + min(max(w - w_prev, -dw_max), dw_max)
    return np.array([v, w])


def safe_command(previous, limits: RobotLimits, time_step: float) -> np.ndarray:
    """Decelerate toward (0, 0) within the acceleration limits (:func:`apply_limits` of zero).

    previous: (2,) last command (v, ω) [m/s, rad/s]; a non-finite component counts as 0.
    """
    previous = np.asarray(previous, dtype=np.float64)
    previous = np.where(np.isfinite(previous), previous, 0.0)
    return apply_limits(np.zeros(2), previous, limits, time_step)


def _all_finite(*arrays) -> bool:
    return all(bool(np.all(np.isfinite(x))) for x in arrays)


def controller_step(params: ControllerParams, state: ControllerState, wrench, nominal,
                    obstacle_velocity=None):
    """One 200 Hz control step of the chosen controller (SPEC §4).

    wrench: (3,) estimated contact wrench (F_xS, F_yS, M_zS) in S [N, N, N·m] (or (6,) raw)
    nominal: (2,) planner command (v_u, ω_u) [m/s, rad/s]
    obstacle_velocity: (2,) velocity v_o of the contacted obstacle in R [m/s], if known (moving
        target: the law acts on the velocity relative to it and adds it back); default 0.
    returns (new state, (2,) command (v, ω) after Qolo's limits [m/s, rad/s])

    Non-finite input (wrench, nominal, obstacle velocity or state), or a finite input so large
    that the law overflows: the command is :func:`safe_command` (decelerate toward zero within
    the acceleration limit), the latches and the admittance state are kept and ``fault`` is set.
    This is a runtime-only behaviour; the JAX controller does not define one.
    """
    g, geometry, ts = params.sliding, params.geometry, params.time_step
    wrench = np.asarray(wrench, dtype=np.float64)
    nominal = np.asarray(nominal, dtype=np.float64).reshape(2)
    obstacle_velocity = (np.zeros(2) if obstacle_velocity is None
                         else np.asarray(obstacle_velocity, dtype=np.float64).reshape(2))
    previous = np.asarray(state.command, dtype=np.float64).reshape(2)

    def fail():
        command = safe_command(previous, params.limits, ts)
        normal_speed = state.normal_speed if math.isfinite(state.normal_speed) else 0.0
        return dataclasses.replace(state, command=command, normal_speed=normal_speed,
                                   fault=True), command.copy()

    if not _all_finite(wrench, nominal, obstacle_velocity, previous, state.normal_speed):
        return fail()

    with np.errstate(all="ignore"):  # an overflow is caught below, not raised
        estimate = estimate_contact(wrench, geometry)
        contact_force = estimate.force_magnitude if estimate.valid else 0.0
        gamma = estimate.contact_angle
        if not (math.isfinite(gamma) and math.isfinite(contact_force)):
            return fail()  # a finite wrench so large that the estimate overflowed
        # Strict comparisons, as the JAX exact mode's step(F_c - F_a) = H(F_c - F_a > 0).
        switch_on = contact_force > g.activation_force
        if params.hysteresis:
            active = switch_on or (bool(state.active) and contact_force > g.release_force)
        else:
            active = switch_on

        J, J_inv = jacobian(gamma, geometry), jacobian_inverse(gamma, geometry)
        xi_nominal = J @ nominal - obstacle_velocity
        frozen, normal_speed = bool(state.frozen), float(state.normal_speed)

        if params.kind == "sliding_ds":
            if active:
                xi_previous = J @ previous - obstacle_velocity
                xi = sliding_ds_velocity(g, gamma, contact_force, xi_nominal, xi_previous, ts,
                                         params.speed_bound)
                command = J_inv @ (xi + obstacle_velocity)
            else:
                command = nominal
        elif params.kind == "freeze":
            # Stop and stay stopped once a contact exceeds F_a (no hysteresis: it never unlatches).
            frozen = frozen or switch_on
            command = np.zeros(2) if frozen else nominal
        elif params.kind == "admittance":
            n = contact_normal(gamma)
            if active:
                a = params.admittance
                normal_speed = normal_speed + (ts / a.mass) * (
                    g.force_limit - contact_force - a.damping * normal_speed)
                command = J_inv @ (normal_speed * n + obstacle_velocity)
            else:
                # Bumpless transfer: outside contact the state tracks the nominal normal speed.
                normal_speed = float(n @ xi_nominal)
                command = nominal
        else:  # "none"
            command = nominal

        command = apply_limits(command, previous, params.limits, ts)

    if not (_all_finite(command) and math.isfinite(normal_speed)):
        return fail()
    new_state = ControllerState(command=command, active=bool(active), frozen=bool(frozen),
                                normal_speed=normal_speed, fault=False)
    return new_state, command.copy()
