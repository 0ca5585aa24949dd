"""The sliding DS law (SPEC §4): hand-worked cases, modes, baselines, limits, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.control.contact import estimate_contact
from jaxslide.geometry import BumperGeometry, contact_wrench, jacobian
from jaxslide.control.sliding_ds import (ControllerParams, RobotLimits, SlidingDSGains,
                                         apply_limits, controller_step, init_controller_state,
                                         sliding_ds_velocity)

GEO = BumperGeometry()
TS = 1.0 / 200.0
HAND_ATOL = 1e-6
SMOOTH_TO_EXACT_ATOL = 1e-3  # at temperature 1e-4, away from the switches
LIMIT_ATOL = 1e-5  # float32 rounding of prev ± a·T_s
FREE = RobotLimits(max_acceleration=1e3, max_angular_acceleration=1e3)


def wrench(gamma, f_n, f_t=0.0):
    return contact_wrench(jnp.asarray(gamma, jnp.float32), jnp.asarray(f_n, jnp.float32),
                          jnp.asarray(f_t, jnp.float32), GEO)


def test_hand_worked_frontal_contact_below_the_force_limit():
    # γ = 0: n = (1, 0), t = (0, 1). F_c = 25 N < F_n = 45 N, ξ̇_u = ξ̇_d = (0.5, 0).
    # ξ̇ = (T_s / M)((45 - 25) n - λ_n (n·ξ̇_d) n) + (t·ξ̇_u) t = 0.0025 (20 - 0.25) n.
    g = SlidingDSGains()
    xi = sliding_ds_velocity(g, 0.0, 25.0, jnp.array([0.5, 0.0]), jnp.array([0.5, 0.0]), TS)
    np.testing.assert_allclose(xi, [0.0025 * 19.75, 0.0], atol=HAND_ATOL)


def test_hand_worked_oblique_contact_slides_along_the_tangent():
    # γ = π/6, F_c = F_n: no normal push; ξ̇_u = (0.4, 0) → t·ξ̇_u = -0.2, n·ξ̇_u > 0 (no release).
    # ξ̇_d = 0 → ξ̇ = -0.2 t = (0.1, -0.1732).
    g = SlidingDSGains()
    xi = sliding_ds_velocity(g, np.pi / 6, 45.0, jnp.array([0.4, 0.0]), jnp.zeros(2), TS)
    t = np.array([-np.sin(np.pi / 6), np.cos(np.pi / 6)])
    np.testing.assert_allclose(xi, -0.2 * t, atol=HAND_ATOL)


def test_hand_worked_damping_uses_both_directions():
    # γ = 0, F_c = F_n, ξ̇_u = 0, ξ̇_d = (0.2, 0.1), λ_t = 4, λ_n = 2, M = 1:
    # ξ̇ = -(T_s / M)(λ_n 0.2 n + λ_t 0.1 t) = -0.005 (0.4, 0.4).
    g = SlidingDSGains(virtual_mass=1.0, tangential_damping=4.0, normal_damping=2.0)
    xi = sliding_ds_velocity(g, 0.0, 45.0, jnp.zeros(2), jnp.array([0.2, 0.1]), TS)
    np.testing.assert_allclose(xi, [-0.002, -0.002], atol=HAND_ATOL)


def test_release_term_added_only_when_the_planner_points_away():
    g = SlidingDSGains()
    away = jnp.array([-0.3, 0.1])  # γ = 0: n·ξ̇_u = -0.3 < 0
    xi = sliding_ds_velocity(g, 0.0, 45.0, away, jnp.zeros(2), TS)
    np.testing.assert_allclose(xi, [-0.3, 0.1], atol=HAND_ATOL)  # normal part passes through
    towards = jnp.array([0.3, 0.1])
    xi = sliding_ds_velocity(g, 0.0, 45.0, towards, jnp.zeros(2), TS)
    np.testing.assert_allclose(xi, [0.0, 0.1], atol=HAND_ATOL)


def test_speed_bound_scales_the_output_to_xi_max():
    g = SlidingDSGains(max_contact_speed=0.3)
    xi = sliding_ds_velocity(g, 0.0, 45.0, jnp.array([0.0, 0.8]), jnp.zeros(2), TS)
    np.testing.assert_allclose(xi, [0.0, 0.3], atol=HAND_ATOL)
    # Input bound: ξ̇_u is bounded before the law; the normal force term comes on top.
    xi = sliding_ds_velocity(g, 0.0, 25.0, jnp.array([0.0, 0.8]), jnp.zeros(2), TS,
                             speed_bound="input")
    np.testing.assert_allclose(xi, [0.0025 * 20, 0.3], atol=HAND_ATOL)


def _step(params, gamma, force, nominal, previous, f_t=0.0, state=None):
    state = state or init_controller_state(jnp.asarray(previous, jnp.float32))
    return controller_step(params, state, wrench(gamma, force, f_t),
                           jnp.asarray(nominal, jnp.float32))


def test_below_activation_the_nominal_command_passes_through():
    params = ControllerParams()
    _, cmd = _step(params, 0.3, 10.0, [0.5, 0.1], [0.5, 0.1])
    np.testing.assert_allclose(cmd, [0.5, 0.1], atol=HAND_ATOL)


def test_active_output_is_the_inverse_jacobian_of_the_law():
    params = ControllerParams(limits=FREE)
    gamma, force, nominal, previous = 0.4, 30.0, jnp.array([0.5, 0.0]), jnp.array([0.3, 0.05])
    _, cmd = _step(params, gamma, force, nominal, previous)
    J = jacobian(jnp.float32(gamma), GEO)
    xi = sliding_ds_velocity(params.sliding, gamma, force, J @ nominal, J @ previous, TS)
    np.testing.assert_allclose(J @ cmd, xi, atol=1e-5)


def test_moving_target_acts_on_relative_velocity():
    params = ControllerParams(limits=FREE)
    v_o = jnp.array([0.2, -0.1])
    gamma, force = 0.2, 30.0
    nominal, previous = jnp.array([0.5, 0.0]), jnp.array([0.4, 0.0])
    state = init_controller_state(previous)
    _, cmd = controller_step(params, state, wrench(gamma, force), nominal, v_o)
    J = jacobian(jnp.float32(gamma), GEO)
    xi = sliding_ds_velocity(params.sliding, gamma, force, J @ nominal - v_o,
                             J @ previous - v_o, TS) + v_o
    np.testing.assert_allclose(J @ cmd, xi, atol=1e-5)


def test_hysteresis_keeps_the_law_on_between_release_and_activation():
    params = ControllerParams(hysteresis=True)
    state, _ = _step(params, 0.0, 30.0, [0.5, 0.0], [0.5, 0.0])  # F_c > F_a: on
    assert float(state.active) == 1.0
    state, _ = _step(params, 0.0, 12.0, [0.5, 0.0], [0.5, 0.0], state=state)  # F_r < F_c < F_a
    assert float(state.active) == 1.0
    state, _ = _step(params, 0.0, 5.0, [0.5, 0.0], [0.5, 0.0], state=state)  # below F_r: off
    assert float(state.active) == 0.0
    no_hyst = ControllerParams()
    state, _ = _step(no_hyst, 0.0, 12.0, [0.5, 0.0], [0.5, 0.0], state=state)
    assert float(state.active) == 0.0


def test_freeze_latches_and_brakes_within_the_acceleration_limit():
    params = ControllerParams(kind="freeze")
    state, cmd = _step(params, 0.0, 30.0, [1.0, 0.0], [1.0, 0.0])
    np.testing.assert_allclose(cmd, [1.0 - 2.0 * TS, 0.0], atol=HAND_ATOL)
    for _ in range(200):  # the contact is gone, the robot stays stopped
        state, cmd = controller_step(params, state, jnp.zeros(3), jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(cmd, [0.0, 0.0], atol=HAND_ATOL)


def test_none_ignores_contact():
    _, cmd = _step(ControllerParams(kind="none"), 0.0, 300.0, [0.7, 0.2], [0.7, 0.2])
    np.testing.assert_allclose(cmd, [0.7, 0.2], atol=HAND_ATOL)


def test_admittance_converges_to_the_damped_normal_speed():
    # Constant F_c at γ = 0: v_n → (F_n - F_c) / D_a, and no sliding.
    params = ControllerParams(kind="admittance")
    state = init_controller_state(jnp.array([0.0, 0.0]))
    for _ in range(2000):
        state, cmd = controller_step(params, state, wrench(0.0, 30.0), jnp.array([0.5, 0.0]))
    np.testing.assert_allclose(cmd, [15.0 / params.admittance.damping, 0.0], atol=1e-4)


def test_limits_bound_every_command(rng):
    limits = RobotLimits()
    for _ in range(200):
        prev = jnp.asarray(rng.uniform([-0.7, -1.1], [1.5, 1.1]), jnp.float32)
        cmd = jnp.asarray(rng.uniform(-10, 10, 2), jnp.float32)
        for mode in ("exact", "smooth"):
            out = np.asarray(apply_limits(cmd, prev, limits, TS, mode))
            assert limits.min_speed - LIMIT_ATOL <= out[0] <= limits.max_speed + LIMIT_ATOL
            assert abs(out[1]) <= limits.max_turn_rate + LIMIT_ATOL
            assert abs(out[0] - prev[0]) <= limits.max_acceleration * TS + LIMIT_ATOL
            assert abs(out[1] - prev[1]) <= limits.max_angular_acceleration * TS + LIMIT_ATOL


def _random_inputs(rng, n):
    gamma = rng.uniform(-1.4, 1.4, n)
    force = rng.uniform(0.0, 120.0, n)
    f_t = rng.uniform(-0.3, 0.3, n) * force
    nominal = rng.uniform([-0.5, -1.0], [1.4, 1.0], (n, 2))
    previous = rng.uniform([-0.5, -1.0], [1.4, 1.0], (n, 2))
    return (jnp.asarray(gamma, jnp.float32), jnp.asarray(force, jnp.float32),
            jnp.asarray(f_t, jnp.float32), jnp.asarray(nominal, jnp.float32),
            jnp.asarray(previous, jnp.float32))


def _batched(params):
    def one(gamma, force, f_t, nominal, previous):
        state = init_controller_state(previous)
        return controller_step(params, state, contact_wrench(gamma, force, f_t, GEO), nominal)[1]

    return jax.jit(jax.vmap(one))


@pytest.mark.parametrize("kind", ["sliding_ds", "freeze", "admittance"])
def test_smooth_mode_converges_to_exact_mode(rng, kind):
    gamma, force, f_t, nominal, previous = _random_inputs(rng, 2000)
    exact = _batched(ControllerParams(kind=kind))(gamma, force, f_t, nominal, previous)
    # Keep samples away from the activation threshold, where the switch itself moves.
    est = estimate_contact(contact_wrench(gamma, force, f_t, GEO), GEO)
    far = np.abs(np.asarray(est.force_magnitude) - 15.0) > 1.0
    errors = []
    for tau in (1.0, 1e-1, 1e-2, 1e-4):
        smooth = _batched(ControllerParams(kind=kind, mode="smooth", temperature=tau))(
            gamma, force, f_t, nominal, previous)
        errors.append(float(np.max(np.abs(np.asarray(smooth - exact))[far])))
    assert errors[-1] < SMOOTH_TO_EXACT_ATOL, errors
    assert errors[-1] <= errors[0]


def test_jit_matches_no_jit(rng):
    gamma, force, f_t, nominal, previous = _random_inputs(rng, 20)
    params = ControllerParams(mode="smooth", temperature=0.5)
    jitted = _batched(params)(gamma, force, f_t, nominal, previous)
    with jax.disable_jit():
        plain = jnp.stack([_batched(params)(gamma[i:i + 1], force[i:i + 1], f_t[i:i + 1],
                                            nominal[i:i + 1], previous[i:i + 1])[0]
                           for i in range(20)])
    np.testing.assert_allclose(jitted, plain, atol=1e-6)


def _command_of_gains(gains, mode, force, gamma=0.3, tau=1.0):
    # Free acceleration limits: a saturated ramp would hide the law's own gradient.
    params = ControllerParams(sliding=gains, mode=mode, temperature=tau, limits=FREE)
    state = init_controller_state(jnp.array([0.4, 0.0]))
    _, cmd = controller_step(params, state, wrench(gamma, force), jnp.array([0.5, 0.0]))
    return jnp.sum(cmd * jnp.array([1.0, 0.3]))


@pytest.mark.parametrize("mode", ["exact", "smooth"])
def test_gradients_finite_at_zero_force_and_at_activation(mode):
    gains = SlidingDSGains()
    for force in (0.0, gains.activation_force):
        g = jax.grad(_command_of_gains)(gains, mode, force)
        leaves = jax.tree_util.tree_leaves(g)
        assert all(bool(jnp.isfinite(x)) for x in leaves), (force, g)
    # With respect to the wrench itself, at zero force.
    params = ControllerParams(mode=mode)
    state = init_controller_state(jnp.array([0.4, 0.0]))
    gw = jax.grad(lambda w: jnp.sum(controller_step(params, state, w, jnp.array([0.5, 0.0]))[1]))(
        jnp.zeros(3))
    assert bool(jnp.all(jnp.isfinite(gw)))


def test_smooth_gradients_are_informative_at_activation_and_saturation():
    gains = SlidingDSGains()
    # At F_c = F_a the smooth switch gives the activation force a non-zero gradient.
    g = jax.grad(_command_of_gains)(gains, "smooth", gains.activation_force)
    assert abs(float(g.activation_force)) > 1e-4
    # At the speed bound (|ξ̇'| ≈ ξ_max) the bound's gain has a non-zero gradient.
    def speed(xi_max):
        g2 = SlidingDSGains(max_contact_speed=xi_max)
        xi = sliding_ds_velocity(g2, 0.0, 45.0, jnp.array([0.0, 0.5]), jnp.zeros(2), TS,
                                 mode="smooth", temperature=1.0)
        return jnp.linalg.norm(xi)
    assert float(jax.grad(speed)(0.5)) > 0.1


def test_controller_params_reject_unknown_modes():
    with pytest.raises(ValueError, match="kind"):
        ControllerParams(kind="brake")
    with pytest.raises(ValueError, match="mode"):
        ControllerParams(mode="fuzzy")
    with pytest.raises(ValueError, match="speed_bound"):
        ControllerParams(speed_bound="both")
