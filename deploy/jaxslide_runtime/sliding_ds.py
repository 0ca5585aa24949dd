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
    contact_force, contact_angle: the last step's F_c [N] (0 without a contact) and γ [rad],
        as the law used them; runtime only (the log reports them)
    """

    command: np.ndarray
    active: bool = False
    frozen: bool = False
    normal_speed: float = 0.0
    fault: bool = False
    contact_force: float = 0.0
    contact_angle: float = 0.0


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


_TWO_PI = 2.0 * math.pi


def wrap_angle(angle: float) -> float:
    """Wrap to (-π, π] (the floor-modulo form of the JAX code, so both land on the same side).

    Python's float ``%`` is the same floor modulo as ``np.mod`` (``fmod``, then shifted by the
    divisor where the signs differ), bit for bit, at a fraction of a NumPy call's cost.
    """
    return float(math.pi - (math.pi - angle) % _TWO_PI)


def _wrench_fx_fy_mz(wrench) -> tuple[float, float, float, list[float]]:
    """(F_xS, F_yS, M_zS) of a (3,) wrench or a (6,) raw sample, and all its values (floats)."""
    wrench = np.asarray(wrench, dtype=np.float64)
    values = wrench.tolist()
    if wrench.shape[-1] == 6:
        return values[0], values[1], values[5], values
    return values[0], values[1], values[2], values


def _contact(a: float, b: float, moment: float, radius: float,
             force_threshold: float) -> tuple[float, float, bool, bool]:
    """:func:`estimate_contact` on Python floats: (γ, F_mag, valid, consistent)."""
    c = moment / radius
    sq = a * a + b * b
    valid = sq > force_threshold * force_threshold
    consistent = sq >= c * c
    if valid:
        ratio = min(max(c / math.sqrt(sq), -1.0), 1.0)
        gamma = wrap_angle(math.acos(ratio) - math.atan2(b, a))
    else:
        gamma = 0.0
    magnitude = a * math.sin(gamma) + b * math.cos(gamma)
    return gamma, magnitude, bool(valid), bool(consistent)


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
    a, b, moment, _ = _wrench_fx_fy_mz(wrench)
    return ContactEstimate(*_contact(a, b, moment, geometry.radius, force_threshold))


# ---------------------------------------------------------------------------------------------
# The sliding DS law (SPEC §4)
#
# The hot path works on Python floats with the 2 x 2 algebra written out: a NumPy call on a
# (2,) array costs about as much as the whole law in floats. Each written-out product is the
# one NumPy computed (J ξ = (ξ_0 - c_y ξ_1, c_x ξ_1), J⁻¹ ξ = (ξ_0 + (c_y / c_x) ξ_1, ξ_1 / c_x)
# with 1 · x and 0 · x dropped, which are exact), every comparison and min / max is the same
# one in the same order, and overflow gives inf / NaN as NumPy under ``errstate(all="ignore")``
# did (Python float arithmetic never raises on overflow), so the fault checks see the same
# values.
# ---------------------------------------------------------------------------------------------


def _bound(x0: float, x1: float, max_speed: float) -> tuple[float, float]:
    """ξ · ξ_max / max(|ξ|, ξ_max) on floats: ξ scaled down to norm ξ_max if it is longer.

    ξ_max > 0, so this is defined at ξ = 0 without the JAX code's safe-norm guard (which only
    exists to keep the gradient finite there).
    """
    scale = max_speed / max(math.hypot(x0, x1), max_speed)
    return x0 * scale, x1 * scale


def _sliding_xi(gains: SlidingDSGains, cos_g: float, sin_g: float, contact_force: float,
                xn0: float, xn1: float, xp0: float, xp1: float, time_step: float,
                speed_bound: str) -> tuple[float, float]:
    """:func:`sliding_ds_velocity` on floats: n = (cos γ, sin γ), t = (-sin γ, cos γ)."""
    t0, t1 = -sin_g, cos_g
    if speed_bound == "input":
        xn0, xn1 = _bound(xn0, xn1, gains.max_contact_speed)
    kt = gains.tangential_damping * (t0 * xp0 + t1 * xp1)
    kn = gains.normal_damping * (cos_g * xp0 + sin_g * xp1)
    k = time_step / gains.virtual_mass
    f = gains.force_limit - contact_force
    x0 = k * (f * cos_g - (kt * t0 + kn * cos_g))
    x1 = k * (f * sin_g - (kt * t1 + kn * sin_g))
    tn = t0 * xn0 + t1 * xn1
    x0, x1 = x0 + tn * t0, x1 + tn * t1
    # Release: max(-⟨n, ξ̇_u⟩, 0), the same hard ramp as the JAX exact mode.
    release = max(-(cos_g * xn0 + sin_g * xn1), 0.0)
    x0, x1 = x0 - release * cos_g, x1 - release * sin_g
    if speed_bound == "output":
        x0, x1 = _bound(x0, x1, gains.max_contact_speed)
    return x0, x1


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
    xn0, xn1 = np.asarray(xi_nominal, dtype=np.float64).reshape(2).tolist()
    xp0, xp1 = np.asarray(xi_previous, dtype=np.float64).reshape(2).tolist()
    return np.array(_sliding_xi(gains, math.cos(gamma), math.sin(gamma), contact_force,
                                xn0, xn1, xp0, xp1, time_step, speed_bound))


def _limits(v: float, w: float, v_prev: float, w_prev: float, limits: RobotLimits,
            time_step: float) -> tuple[float, float]:
    """:func:`apply_limits` on floats.

    Each clamp ``min(max(x, lo), hi)`` is written as the two comparisons the builtins make
    (``max`` keeps its first argument unless the second is greater, ``min`` unless the second
    is smaller), so the results, NaN included, are those of the builtins.
    """
    lo, hi = limits.min_speed, limits.max_speed
    v_prev = lo if lo > v_prev else v_prev
    v_prev = hi if hi < v_prev else v_prev
    v = lo if lo > v else v
    v = hi if hi < v else v
    hi = limits.max_turn_rate
    lo = -hi
    w_prev = lo if lo > w_prev else w_prev
    w_prev = hi if hi < w_prev else w_prev
    w = lo if lo > w else w
    w = hi if hi < w else w
    hi = limits.max_acceleration * time_step
    lo = -hi
    dv = v - v_prev
    dv = lo if lo > dv else dv
    dv = hi if hi < dv else dv
    hi = limits.max_angular_acceleration * time_step
    lo = -hi
    dw = w - w_prev
    dw = lo if lo > dw else dw
    dw = hi if hi < dw else dw
    return v_prev + dv, w_prev + dw


def apply_limits(command: np.ndarray, previous: np.ndarray, limits: RobotLimits,
                 time_step: float) -> np.ndarray:
    """Qolo's limits: the speed and turn-rate ranges first, then the acceleration limits.

    command, previous: (2,) (v, ω) [m/s, rad/s] → (2,), always inside the ranges.

    `previous` is first clamped into the ranges (it is there already unless a limit changed
    or the state was corrupted), so the output is in range and within max_acceleration · T_s
    and max_angular_acceleration · T_s of the clamped previous command — as in the JAX code.
    """
    return np.array(_limits(float(command[0]), float(command[1]), float(previous[0]),
                            float(previous[1]), limits, time_step))


def safe_command(previous, limits: RobotLimits, time_step: float) -> np.ndarray:
    """Decelerate toward (0, 0) within the acceleration limits (:func:`apply_limits` of zero).

    previous: (2,) last command (v, ω) [m/s, rad/s]; a non-finite component counts as 0.
    """
    previous = np.asarray(previous, dtype=np.float64)
    previous = np.where(np.isfinite(previous), previous, 0.0)
    return apply_limits(np.zeros(2), previous, limits, time_step)


def _pair(x) -> list[float]:
    """A (2,) array-like as two Python floats (a (2,) float64 array without a copy)."""
    return np.asarray(x, dtype=np.float64).reshape(2).tolist()


def _fail(params: ControllerParams, state: ControllerState):
    """The safe command, latches and admittance state kept, ``fault`` set."""
    previous = np.asarray(state.command, dtype=np.float64).reshape(2)
    command = safe_command(previous, params.limits, params.time_step)
    normal_speed = state.normal_speed if math.isfinite(state.normal_speed) else 0.0
    return dataclasses.replace(state, command=command, normal_speed=normal_speed,
                               fault=True), command.copy()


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
    a, b, moment, values = _wrench_fx_fy_mz(wrench)
    u0, u1 = _pair(nominal)
    o0, o1 = (0.0, 0.0) if obstacle_velocity is None else _pair(obstacle_velocity)
    p0, p1 = _pair(state.command)
    isfinite = math.isfinite
    if not (all(map(isfinite, values)) and isfinite(u0) and isfinite(u1) and isfinite(o0)
            and isfinite(o1) and isfinite(p0) and isfinite(p1)
            and isfinite(state.normal_speed)):
        return _fail(params, state)

    gamma, magnitude, valid, _ = _contact(a, b, moment, geometry.radius,
                                          LOCATION_FORCE_THRESHOLD)
    contact_force = magnitude if valid else 0.0
    if not (isfinite(gamma) and isfinite(contact_force)):
        return _fail(params, state)  # a finite wrench so large that the estimate overflowed
    # Strict comparisons, as the JAX exact mode's step(F_c - F_a) = H(F_c - F_a > 0).
    switch_on = contact_force > g.activation_force
    if params.hysteresis:
        active = switch_on or (bool(state.active) and contact_force > g.release_force)
    else:
        active = switch_on

    # J(γ) and J⁻¹(γ) (:func:`jacobian`, :func:`jacobian_inverse`) written out.
    cos_g, sin_g = math.cos(gamma), math.sin(gamma)
    cx = geometry.offset + geometry.radius * cos_g
    cy = geometry.radius * sin_g
    cx_safe = max(cx, qolo.CX_FLOOR_FRACTION * geometry.offset)
    cy_over_cx, one_over_cx = cy / cx_safe, 1.0 / cx_safe
    xn0, xn1 = (u0 - cy * u1) - o0, cx * u1 - o1  # ξ̇_u = J [v_u, ω_u]ᵀ - v_o
    frozen, normal_speed = bool(state.frozen), float(state.normal_speed)

    kind = params.kind
    v, w = u0, u1
    if kind == "sliding_ds":
        if active:
            xp0, xp1 = (p0 - cy * p1) - o0, cx * p1 - o1
            x0, x1 = _sliding_xi(g, cos_g, sin_g, contact_force, xn0, xn1, xp0, xp1, ts,
                                 params.speed_bound)
            x0, x1 = x0 + o0, x1 + o1
            v, w = x0 + cy_over_cx * x1, one_over_cx * x1
    elif kind == "freeze":
        # Stop and stay stopped once a contact exceeds F_a (no hysteresis: it never unlatches).
        frozen = frozen or switch_on
        if frozen:
            v, w = 0.0, 0.0
    elif kind == "admittance":
        if active:
            adm = params.admittance
            normal_speed = normal_speed + (ts / adm.mass) * (
                g.force_limit - contact_force - adm.damping * normal_speed)
            x0, x1 = normal_speed * cos_g + o0, normal_speed * sin_g + o1
            v, w = x0 + cy_over_cx * x1, one_over_cx * x1
        else:
            # Bumpless transfer: outside contact the state tracks the nominal normal speed.
            normal_speed = cos_g * xn0 + sin_g * xn1

    v, w = _limits(v, w, p0, p1, params.limits, ts)
    if not (isfinite(v) and isfinite(w) and isfinite(normal_speed)):
        return _fail(params, state)
    command = np.array((v, w))
    new_state = ControllerState(command=command, active=bool(active), frozen=bool(frozen),
                                normal_speed=normal_speed, fault=False,
                                contact_force=contact_force, contact_angle=gamma)
    return new_state, command.copy()
