"""The sliding dynamical system (paper eq. vel_cnt, SPEC §4) and its baselines.

One control step maps the sensor wrench, the planner's nominal command and the previous
output to a new wheel command ``(v, ω)``:

    ξ̇_u = J [v_u, ω_u]ᵀ,  ξ̇_d = J [v_prev, ω_prev]ᵀ,  D = Q diag(λ_t, λ_n) Qᵀ,  Q = [t n]
    ξ̇_{d+1} = (T_s / M) ((F_n - F_c) n - D ξ̇_d) + (tᵀ ξ̇_u) t
    ξ̇'_{d+1} = ξ̇_{d+1} + (nᵀ ξ̇_u) n   if ⟨n, ξ̇_u⟩ < 0            (releasing contact)
    ξ̇'_{d+1} ← ξ̇'_{d+1} · ξ_max / max(|ξ̇'_{d+1}|, ξ_max)            (speed bound)
    (v, ω) = J⁻¹ ξ̇'_{d+1}, active only while F_c > F_a, then Qolo's limits (speed ranges,
    then acceleration).

The paper prints ``(F_n + F_c)`` with a signed contact force; with F_c ≥ 0 the push
magnitude, the consistent sign is ``F_n - F_c`` (SPEC §4).

Controllers (static ``kind``): ``sliding_ds`` (the paper), ``freeze`` (stop and stay stopped
once F_c > F_a), ``none`` (ignore contact) and ``admittance`` (a 1-D mass-damper on the
normal force error along the contact normal, no sliding).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxslide_runtime import qolo

from jaxslide.control import smooth
from jaxslide.control.contact import estimate_contact
from jaxslide.geometry import (
    BumperGeometry,
    contact_normal,
    contact_tangent,
    jacobian,
    jacobian_inverse,
)
from jaxslide.pytree import pytree_dataclass, static_field
from jaxslide.ranges import GAIN_RANGES  # noqa: F401  (the gains' SPEC §4 ranges, named here too)

CONTROLLERS = ("sliding_ds", "freeze", "none", "admittance")
SPEED_BOUNDS = ("output", "input")

#: Control period of Qolo's loop, T_s [s] (200 Hz; :mod:`jaxslide_runtime.qolo`).
CONTROL_PERIOD = qolo.CONTROL_PERIOD

#: Width of the smooth surrogates at temperature 1, per quantity.
FORCE_WIDTH = 1.0  # [N]
SPEED_WIDTH = 0.01  # [m/s]
TURN_RATE_WIDTH = 0.01  # [rad/s]


@pytree_dataclass
class SlidingDSGains:
    """Tunable gains of the sliding DS (SPEC §4 table; defaults are the paper's).

    virtual_mass: () M, virtual mass [kg]
    tangential_damping: () λ_t, damping along the surface [kg/s]
    normal_damping: () λ_n, damping along the normal [kg/s]
    force_limit: () F_n ≥ F_a, contact force set-point / limit [N]
    activation_force: () F_a, the law acts while F_c > F_a [N]
    max_contact_speed: () ξ_max, speed bound during contact [m/s]
    release_force: () F_r ≤ F_a, with hysteresis the law stays on until F_c < F_r [N]

    Each gain's range is :data:`jaxslide.ranges.GAIN_RANGES` (SPEC §4); the leaves may be
    traced, so the ranges are checked where gains come from a config file
    (:func:`jaxslide.config.check_gains`), not here.
    """

    virtual_mass: float = qolo.PAPER_GAINS["virtual_mass"]
    tangential_damping: float = qolo.PAPER_GAINS["tangential_damping"]
    normal_damping: float = qolo.PAPER_GAINS["normal_damping"]
    force_limit: float = qolo.PAPER_GAINS["force_limit"]
    activation_force: float = qolo.PAPER_GAINS["activation_force"]
    max_contact_speed: float = qolo.PAPER_GAINS["max_contact_speed"]
    release_force: float = qolo.PAPER_GAINS["release_force"]


@pytree_dataclass
class AdmittanceGains:
    """Admittance baseline: M_a v̇_n = (F_n - F_c) - D_a v_n along the contact normal.

    mass: () M_a [kg];  damping: () D_a [N·s/m]. The set-point is the sliding gains' F_n.
    """

    mass: float = qolo.ADMITTANCE_MASS
    damping: float = qolo.ADMITTANCE_DAMPING


@pytree_dataclass
class RobotLimits:
    """Qolo's command limits (SPEC §1, public Qolo control code).

    min_speed, max_speed: () linear speed range [m/s]
    max_turn_rate: () |ω| bound [rad/s] (user level: 4.124 / 3.5)
    max_acceleration: () |v̇| bound [m/s²];  max_angular_acceleration: () |ω̇| bound [rad/s²]
    """

    min_speed: float = qolo.MIN_SPEED
    max_speed: float = qolo.MAX_SPEED
    max_turn_rate: float = qolo.MAX_TURN_RATE
    max_acceleration: float = qolo.MAX_ACCELERATION
    max_angular_acceleration: float = qolo.MAX_ANGULAR_ACCELERATION


@pytree_dataclass
class ControllerParams:
    """Everything a controller step needs. Leaves are traced (tunable); modes are static.

    kind: controller name, one of CONTROLLERS
    mode: "exact" (hard switches) or "smooth" (surrogates of width temperature × *_WIDTH)
    speed_bound: "output" bounds |ξ̇'| (the public code, default), "input" bounds |ξ̇_u|
    hysteresis: the law switches off below F_r instead of F_a
    time_step: T_s [s], fixed by the loop
    temperature: () smooth-mode width multiplier (ignored in exact mode)
    """

    sliding: SlidingDSGains = SlidingDSGains()
    admittance: AdmittanceGains = AdmittanceGains()
    limits: RobotLimits = RobotLimits()
    geometry: BumperGeometry = BumperGeometry()
    temperature: float = 1.0
    kind: str = static_field("sliding_ds")
    mode: str = static_field("exact")
    speed_bound: str = static_field("output")
    hysteresis: bool = static_field(False)
    time_step: float = static_field(CONTROL_PERIOD)

    def __post_init__(self):
        if self.kind not in CONTROLLERS:
            raise ValueError(f"controller kind must be one of {CONTROLLERS}, got {self.kind!r}")
        smooth.check_mode(self.mode)
        if self.speed_bound not in SPEED_BOUNDS:
            raise ValueError(f"speed_bound must be one of {SPEED_BOUNDS}, got {self.speed_bound!r}")


@pytree_dataclass
class ControllerState:
    """Controller memory between steps.

    command: (2,) previous output (v, ω) after limits [m/s, rad/s]
    active: () sliding-DS activation latch in [0, 1] (only used with hysteresis)
    frozen: () freeze-baseline latch in [0, 1]
    normal_speed: () admittance-baseline normal speed state [m/s]
    """

    command: jnp.ndarray
    active: jnp.ndarray
    frozen: jnp.ndarray
    normal_speed: jnp.ndarray


def init_controller_state(command) -> ControllerState:
    """State for a robot that is already following `command` (2,) [m/s, rad/s]."""
    command = jnp.asarray(command, dtype=jnp.result_type(float))
    zero = jnp.zeros(command.shape[:-1], command.dtype)
    return ControllerState(command=command, active=zero, frozen=zero, normal_speed=zero)


def _bound_speed(xi, max_speed, width, mode):
    """ξ · ξ_max / max(|ξ|, ξ_max): scales ξ (..., 2) down to norm ξ_max if it is longer."""
    norm = smooth.safe_norm(xi)
    return xi * (max_speed / smooth.maximum(norm, max_speed, width, mode))[..., None]


def sliding_ds_velocity(gains: SlidingDSGains, gamma, contact_force, xi_nominal, xi_previous,
                        time_step, mode="exact", temperature=1.0, speed_bound="output"):
    """Contact-point velocity ξ̇'_{d+1} of the sliding DS (paper eq. vel_cnt + release + bound).

    gamma: () contact angle γ [rad];  contact_force: () F_c ≥ 0 [N]
    xi_nominal: (2,) ξ̇_u, xi_previous: (2,) ξ̇_d, contact-point velocities in R [m/s]
    returns (2,) ξ̇'_{d+1} in R [m/s]
    """
    n, t = contact_normal(gamma), contact_tangent(gamma)
    speed_width = temperature * SPEED_WIDTH
    if speed_bound == "input":
        xi_nominal = _bound_speed(xi_nominal, gains.max_contact_speed, speed_width, mode)
    damping = (gains.tangential_damping * jnp.dot(t, xi_previous) * t
               + gains.normal_damping * jnp.dot(n, xi_previous) * n)
    xi = (time_step / gains.virtual_mass) * ((gains.force_limit - contact_force) * n - damping)
    xi = xi + jnp.dot(t, xi_nominal) * t
    # Release: add the planner's normal component only where it points away from the contact.
    xi = xi - smooth.relu(-jnp.dot(n, xi_nominal), speed_width, mode) * n
    if speed_bound == "output":
        xi = _bound_speed(xi, gains.max_contact_speed, speed_width, mode)
    return xi


def apply_limits(command, previous, limits: RobotLimits, time_step, mode="exact", temperature=1.0):
    """Qolo's speed and turn-rate ranges, then the acceleration limits relative to `previous`.

    command, previous: (2,) (v, ω) [m/s, rad/s] → (2,), always inside the ranges.
    `previous` is first clamped into the ranges (it is there already unless a limit changed
    or the state was corrupted); the output then lies between the ranged command and that
    clamped previous (the smooth clip is monotone, zero at zero and never longer than its
    input), so both limits hold exactly in both modes.
    """
    vw, ww = temperature * SPEED_WIDTH, temperature * TURN_RATE_WIDTH
    dv_max = limits.max_acceleration * time_step
    dw_max = limits.max_angular_acceleration * time_step
    v_prev = jnp.clip(previous[0], limits.min_speed, limits.max_speed)
    w_prev = jnp.clip(previous[1], -limits.max_turn_rate, limits.max_turn_rate)
    v = smooth.clip(command[0], limits.min_speed, limits.max_speed, vw, mode)
    w = smooth.clip(command[1], -limits.max_turn_rate, limits.max_turn_rate, ww, mode)
    v = v_prev + smooth.clip(v - v_prev, -dv_max, dv_max, vw * 0.1, mode)
    w = w_prev + smooth.clip(w - w_prev, -dw_max, dw_max, ww * 0.1, mode)
    return jnp.stack([v, w])


def controller_step(params: ControllerParams, state: ControllerState, wrench, nominal,
                    obstacle_velocity=None):
    """One 200 Hz control step of the chosen controller (single robot; `vmap` for batches).

    wrench: (3,) estimated contact wrench (F_xS, F_yS, M_zS) in S [N, N, N·m]
    nominal: (2,) planner command (v_u, ω_u) [m/s, rad/s]
    obstacle_velocity: (2,) velocity of the contacted obstacle in R [m/s], if known (moving
        target: the law acts on the velocity relative to it and adds it back); default 0.
    returns (new state, (2,) command (v, ω) after Qolo's limits)
    """
    g, mode, tau = params.sliding, params.mode, params.temperature
    force_width = tau * FORCE_WIDTH
    estimate = estimate_contact(wrench, params.geometry)
    contact_force = jnp.where(estimate.valid, estimate.force_magnitude, 0.0)
    gamma = estimate.contact_angle
    switch_on = smooth.step(contact_force - g.activation_force, force_width, mode)
    if params.hysteresis:
        stay_on = smooth.step(contact_force - g.release_force, force_width, mode)
        active = switch_on + (1.0 - switch_on) * state.active * stay_on
    else:
        active = switch_on
    if obstacle_velocity is None:
        obstacle_velocity = jnp.zeros(2, nominal.dtype)

    J, J_inv = jacobian(gamma, params.geometry), jacobian_inverse(gamma, params.geometry)
    xi_nominal = J @ nominal - obstacle_velocity
    frozen, normal_speed = state.frozen, state.normal_speed

    if params.kind == "sliding_ds":
        xi_previous = J @ state.command - obstacle_velocity
        xi = sliding_ds_velocity(g, gamma, contact_force, xi_nominal, xi_previous,
                                 params.time_step, mode, tau, params.speed_bound)
        command = active * (J_inv @ (xi + obstacle_velocity)) + (1.0 - active) * nominal
    elif params.kind == "freeze":
        frozen = 1.0 - (1.0 - state.frozen) * (1.0 - switch_on)
        command = (1.0 - frozen) * nominal
    elif params.kind == "admittance":
        a = params.admittance
        n = contact_normal(gamma)
        # Bumpless transfer: outside contact the state tracks the nominal normal speed.
        speed = state.normal_speed + (params.time_step / a.mass) * (
            g.force_limit - contact_force - a.damping * state.normal_speed)
        normal_speed = active * speed + (1.0 - active) * jnp.dot(n, xi_nominal)
        xi = normal_speed * n + obstacle_velocity
        command = active * (J_inv @ xi) + (1.0 - active) * nominal
    else:  # "none"
        command = nominal

    command = apply_limits(command, state.command, params.limits, params.time_step, mode, tau)
    new_state = ControllerState(command=command, active=active, frozen=frozen,
                                normal_speed=normal_speed)
    return new_state, command
